"""Training the waypoint predictor (vpnav.models.waypoints) on a world's sampled panoramas: ``vpnav train
waypoints``.

``train_waypoints`` reads top to bottom like the VPNet trainer (vpnav.train.loop): ``set_up`` (the samples of
the train and val_unseen scenes, made once and cached, the model, its optimiser and the ``WaypointRun`` state,
resumed from last.pt or freshly seeded), then per iteration ``run_iteration`` (a batch of samples under a random
rotation by whole views and a random mirror image, both exact symmetries of a panorama and its heatmap; the
binary cross-entropy of the heatmap logits against the targets; one AdamW update), a log row, validation and
last.pt. The truth and the scores: vpnav.eval.waypoints.

Run folder RUN: config.json, log.csv, last.pt (for --resume), best.pt (best recall on val_unseen, precision
breaking ties), cache/ (the samples, unless --cache names a shared folder). Everything random derives from the
seed (the sample order: one permutation per epoch from (seed, epoch); the augmentation from (seed, iteration);
the initial weights from the seed), and last.pt holds the weights, the optimiser, the schedule, the iteration,
the random states and the log, so a resumed run continues bit-identically.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from tqdm import tqdm

from vpnav.checks import check_field_kinds, first_failure
from vpnav.errors import VpnavError
from vpnav.eval.waypoints import SampleSpec, WaypointSamples, load_samples, score_waypoints, target_heatmaps
from vpnav.fileio import remove_temporaries, write_json
from vpnav.models.waypoints import (
    ANGLE_BINS,
    BINS_PER_VIEW,
    NUM_VIEWS,
    WaypointConfig,
    WaypointPredictor,
    decode_heatmap,
)
from vpnav.render.raycast import set_render_threads
from vpnav.train.checkpoint import WAYPOINT_FORMAT, read_tagged, save_tagged
from vpnav.train.config import check_field_names, config_differences, resumed_config
from vpnav.train.loop import write_log
from vpnav.train.rng import rng_state, seed_of, set_rng_state

VERSION = 1
RESUMABLE_KEYS = ("iters", "val_every", "ckpt_every", "log_every", "threads")
"""Config keys a resumed run may change (they do not change what an iteration computes)."""
LOG_COLUMNS = ("iteration", "loss", "lr", "val_precision", "val_recall", "val_coverage", "val_waypoints",
               "elapsed_s")


@dataclass
class WaypointTrainConfig:
    """One training run of the waypoint predictor. The defaults are the ``small`` preset (a 2-core CPU: about
    ten minutes, docs/benchmarks.md)."""

    preset: str = "small"
    model: WaypointConfig = field(default_factory=WaypointConfig)
    iters: int = 1200  # optimiser updates
    batch_size: int = 32  # samples per update
    lr: float = 1e-3
    weight_decay: float = 0.01  # AdamW, on matrices only
    warmup_iters: int = 100  # linear warm-up, then cosine decay to 0
    grad_clip: float = 1.0  # max gradient norm, 0 = off
    positive_weight: float = 5.0  # binary cross-entropy weight of a cell: 1 + (positive_weight - 1) * target (the
    # navigable cells are a few percent of the heatmap)
    train_per_scene: int = 64  # samples of every train scene
    val_per_scene: int = 48  # samples of every val_unseen scene
    viewpoint_share: float = 0.3  # of the samples at graph viewpoints (the others at random walkable nodes)
    render_size: int = 64  # the sampled panoramas' views are rendered at this size (ContinuousEnv's default)
    augment: bool = True  # random rotation by whole views and mirror image of every sample
    val_every: int = 200
    ckpt_every: int = 100
    log_every: int = 10
    seed: int = 0
    threads: int = 2  # torch CPU threads (0 = torch default)

    def __post_init__(self) -> None:
        check_field_kinds(self, "waypoint training config")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WaypointTrainConfig:
        if not isinstance(data, dict) or not isinstance(data.get("model"), dict):
            raise VpnavError("not a vpnav waypoint training config (no model)")
        values, model_values = {k: v for k, v in data.items() if k != "model"}, data["model"]
        check_field_names(cls, values, "", skip="model")
        check_field_names(WaypointConfig, model_values, "model.")
        return cls(model=WaypointConfig(**model_values), **values)

    def validate(self) -> WaypointTrainConfig:
        self.model.validate()
        first_failure("waypoint training config", [
            (self.iters >= 1 and self.batch_size >= 1, "iters and batch_size must be at least 1"),
            (self.lr > 0 and self.weight_decay >= 0 and self.grad_clip >= 0,
             "lr must be positive, weight_decay and grad_clip non-negative"),
            (self.warmup_iters >= 0 and self.positive_weight >= 1, "warmup_iters must be >= 0, positive_weight >= 1"),
            (self.train_per_scene >= 1 and self.val_per_scene >= 1, "train_per_scene and val_per_scene must be >= 1"),
            (0.0 <= self.viewpoint_share <= 1.0, "viewpoint_share must lie in [0, 1]"),
            (self.render_size >= 16, "render_size must be at least 16"),
            (min(self.val_every, self.ckpt_every, self.log_every) >= 1,
             "val_every, ckpt_every and log_every must be at least 1"),
            (self.seed >= 0 and self.threads >= 0, "seed and threads must be >= 0"),
        ])
        return self

    def spec(self, split: str) -> SampleSpec:
        per_scene = self.train_per_scene if split == "train" else self.val_per_scene
        return SampleSpec(split, per_scene, self.viewpoint_share, self.seed, self.render_size)


PRESETS: dict[str, WaypointTrainConfig] = {"small": WaypointTrainConfig()}


def preset(name: str) -> WaypointTrainConfig:
    """A copy of a named preset; an unknown name raises VpnavError."""
    if name not in PRESETS:
        raise VpnavError(f"unknown waypoint training config {name!r}; choose one of {', '.join(PRESETS)}")
    return replace(PRESETS[name], model=replace(PRESETS[name].model))


# --------------------------------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------------------------------


def load_waypoint_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint of ``vpnav train waypoints``; its "config" a WaypointTrainConfig. Anything else (a VPNet
    checkpoint included) raises VpnavError naming the file."""
    state = read_tagged(path, WAYPOINT_FORMAT, VERSION, ("config", "model", "iteration"))
    try:
        state["config"] = WaypointTrainConfig.from_dict(state["config"])
    except VpnavError as e:
        raise VpnavError(f"checkpoint {path}: {e}") from None
    return state


def _load_weights(model: WaypointPredictor, state: dict[str, Any], path: str | os.PathLike) -> None:
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as e:
        first_line = str(e).strip().splitlines()[0]
        raise VpnavError(f"checkpoint {path}: the weights do not fit the model ({first_line})") from None


def load_waypoint_predictor(path: str | os.PathLike, device: torch.device | str = "cpu") -> WaypointPredictor:
    """The trained waypoint predictor of a checkpoint, in eval mode on ``device``."""
    state = load_waypoint_checkpoint(path)
    model = WaypointPredictor(state["config"].model)
    _load_weights(model, state, path)
    return model.to(device).eval()


# --------------------------------------------------------------------------------------------------------------
# Data: samples, their order and augmentation
# --------------------------------------------------------------------------------------------------------------


@dataclass
class SampleOrder:
    """Indices of the training samples, a fresh permutation every epoch; the state is how many were taken."""

    size: int
    seed: int
    taken: int = 0

    def draw(self, count: int) -> np.ndarray:
        out = []
        for _ in range(count):
            epoch, position = divmod(self.taken, self.size)
            out.append(np.random.default_rng([self.seed, epoch]).permutation(self.size)[position])
            self.taken += 1
        return np.array(out, np.int64)


def augment(inputs: torch.Tensor, heatmaps: torch.Tensor, rotations: np.ndarray, mirrored: np.ndarray
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """Panoramas (B, V, C, s, s) and heatmaps (B, A, D) turned right by ``rotations`` (B,) whole views after
    mirroring those ``mirrored`` (B,) left to right: the new view k is the old view (k + r), or -(k + r) seen
    in a mirror; the new bin i the old bin (i + 10 r), or -(i + 10 r)."""
    sign = np.where(mirrored, -1, 1)[:, None]
    views = np.mod(sign * (np.arange(NUM_VIEWS)[None] + rotations[:, None]), NUM_VIEWS)
    bins = np.mod(sign * (np.arange(ANGLE_BINS)[None] + BINS_PER_VIEW * rotations[:, None]), ANGLE_BINS)
    rows = torch.arange(len(rotations))[:, None]
    inputs = inputs[rows, torch.from_numpy(views)]
    flip = torch.from_numpy(mirrored)
    inputs = torch.where(flip[:, None, None, None, None], inputs.flip(-1), inputs)
    return inputs, heatmaps[rows, torch.from_numpy(bins)]


# --------------------------------------------------------------------------------------------------------------
# The run
# --------------------------------------------------------------------------------------------------------------


@dataclass
class WaypointRun:
    """What a run carries from one iteration to the next (last.pt holds it)."""

    model: WaypointPredictor
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    order: SampleOrder
    iteration: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    best: dict[str, Any] = field(default_factory=lambda: {"recall": -1.0, "precision": -1.0, "iteration": None})
    window: list[float] = field(default_factory=list)  # losses since the last log row
    elapsed_before: float = 0.0
    clock: float = field(default_factory=time.perf_counter)

    def elapsed_s(self) -> float:
        return self.elapsed_before + time.perf_counter() - self.clock

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "iteration": self.iteration, "taken": self.order.taken,
                "rng": rng_state(torch.device("cpu")), "history": self.history, "best": self.best,
                "window": self.window, "elapsed_s": self.elapsed_s()}

    def load_state_dict(self, state: dict[str, Any], path: str | os.PathLike) -> None:
        _load_weights(self.model, state, path)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.order.taken = int(state["taken"])
        self.iteration, self.history, self.best = int(state["iteration"]), list(state["history"]), dict(state["best"])
        self.window, self.elapsed_before = list(state["window"]), float(state["elapsed_s"])
        set_rng_state(state["rng"], torch.device("cpu"))


@dataclass
class WaypointSession:
    cfg: WaypointTrainConfig
    out: Path
    train: WaypointSamples
    train_heatmaps: torch.Tensor  # (P, A, D)
    val: WaypointSamples
    run: WaypointRun


@dataclass
class WaypointResult:
    model: WaypointPredictor
    iteration: int
    history: list[dict[str, Any]]
    best: dict[str, Any]
    losses: list[float]


def resume_config(out: str | os.PathLike, overrides: Sequence[str] = (), iters: int | None = None
                  ) -> WaypointTrainConfig:
    """The config of the run in ``out`` (its last.pt) with overrides of the RESUMABLE_KEYS only."""
    saved = load_waypoint_checkpoint(Path(out) / "last.pt")["config"]
    return resumed_config(saved, overrides, iters, RESUMABLE_KEYS, out)


def _lr_factor(cfg: WaypointTrainConfig, step: int) -> float:
    if step < cfg.warmup_iters:
        return (step + 1) / cfg.warmup_iters
    progress = min(1.0, (step - cfg.warmup_iters) / max(1, cfg.iters - cfg.warmup_iters))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


def set_up(cfg: WaypointTrainConfig, data_dir: str | os.PathLike, out: str | os.PathLike, resume: bool = False,
           cache: str | os.PathLike | None = None, progress: bool = True) -> WaypointSession:
    """The samples (made or read from ``cache``, default out/cache), the model, its optimiser and the run state,
    resumed from out/last.pt (``resume``) or seeded afresh; writes out/config.json."""
    cfg.validate()
    out = Path(out)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    set_render_threads(torch.get_num_threads())  # the samples' depth panoramas are rendered
    last_path = out / "last.pt"
    checkpoint: dict[str, Any] | None = None
    if resume:
        checkpoint = load_waypoint_checkpoint(last_path)
        differences = [k for k in config_differences(checkpoint["config"], cfg) if k not in RESUMABLE_KEYS]
        if differences:
            raise VpnavError(f"checkpoint {last_path} was trained with another config (differs in "
                             f"{', '.join(differences)})")
    elif last_path.exists():
        raise VpnavError(f"{out} already holds a run (last.pt): pass --resume to continue it or choose a new --out")
    out.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)
    cache = out / "cache" if cache is None else Path(cache)
    samples = {}
    for split in ("train", "val_unseen"):
        with tqdm(desc=f"samples {split}", unit="scene", disable=None if progress else True) as bar:
            samples[split] = load_samples(data_dir, cfg.spec(split), cfg.model, cache,
                                          progress=lambda scan: bar.set_postfix_str(scan, refresh=True))
    torch.manual_seed(seed_of(cfg.seed))
    model = WaypointPredictor(cfg.model).train()
    decayed = [p for p in model.parameters() if p.dim() >= 2]
    others = [p for p in model.parameters() if p.dim() < 2]
    optimizer = torch.optim.AdamW([{"params": decayed, "weight_decay": cfg.weight_decay},
                                   {"params": others, "weight_decay": 0.0}], lr=cfg.lr)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: _lr_factor(cfg, step))
    run = WaypointRun(model, optimizer, scheduler, SampleOrder(len(samples["train"]), cfg.seed))
    if checkpoint is not None:
        run.load_state_dict(checkpoint, last_path)
    train = samples["train"]
    heatmaps = torch.from_numpy(target_heatmaps(train.targets.astype(np.float64), train.free.astype(np.float64)))
    write_json(out / "config.json", cfg.to_dict(), indent=1)
    return WaypointSession(cfg, out, train, heatmaps, samples["val_unseen"], run)


def run_iteration(session: WaypointSession, iteration: int) -> float:
    """Iteration ``iteration`` (from 0): its batch and augmentation, the loss, one update. Returns the loss."""
    cfg, run = session.cfg, session.run
    index = run.order.draw(cfg.batch_size)
    inputs = torch.from_numpy(session.train.inputs[index]).float()
    heatmaps = session.train_heatmaps[index]
    if cfg.augment:
        rng = np.random.default_rng([cfg.seed, iteration])
        inputs, heatmaps = augment(inputs, heatmaps, rng.integers(0, NUM_VIEWS, len(index)),
                                   rng.random(len(index)) < 0.5)
    run.optimizer.zero_grad(set_to_none=True)
    weight = 1.0 + (cfg.positive_weight - 1.0) * heatmaps
    loss = F.binary_cross_entropy_with_logits(run.model(inputs), heatmaps, weight=weight)
    loss.backward()
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip)
    run.optimizer.step()
    run.scheduler.step()
    run.iteration = iteration + 1
    run.window.append(loss.item())
    return loss.item()


def predict_samples(model: WaypointPredictor, samples: WaypointSamples, batch: int = 128) -> list[np.ndarray]:
    """The decoded waypoints of every sample, from its stored model input."""
    cfg = model.cfg
    was_training = model.training
    model.eval()
    out: list[np.ndarray] = []
    try:
        with torch.no_grad():
            for first in range(0, len(samples), batch):
                inputs = torch.from_numpy(samples.inputs[first:first + batch]).float()
                heat = torch.sigmoid(model(inputs)).numpy()
                out += decode_heatmap(heat, cfg.threshold, cfg.max_waypoints, cfg.min_separation_deg)
    finally:
        model.train(was_training)
    return out


def validate_row(session: WaypointSession, row: dict[str, Any]) -> None:
    """Scores on the val_unseen samples when due (every val_every iterations and at the end); best.pt when the
    recall is the best so far (precision breaking ties)."""
    cfg, run = session.cfg, session.run
    if not (run.iteration % cfg.val_every == 0 or run.iteration == cfg.iters):
        return
    scores = score_waypoints(predict_samples(run.model, session.val), session.val)
    row.update(val_precision=round(scores["precision"], 2), val_recall=round(scores["recall"], 2),
               val_coverage=round(scores["coverage"], 2), val_waypoints=round(scores["waypoints"], 3))
    if (scores["recall"], scores["precision"]) > (run.best["recall"], run.best["precision"]):
        run.best = {"recall": scores["recall"], "precision": scores["precision"], "iteration": run.iteration}
        save_tagged(session.out / "best.pt", WAYPOINT_FORMAT, VERSION,
                    {"config": cfg.to_dict(), "model": run.model.state_dict(), "iteration": run.iteration,
                     "val": scores})


def save_last(session: WaypointSession) -> None:
    save_tagged(session.out / "last.pt", WAYPOINT_FORMAT, VERSION,
                {"config": session.cfg.to_dict(), **session.run.state_dict()})


def train_waypoints(cfg: WaypointTrainConfig, data_dir: str | os.PathLike, out: str | os.PathLike,
                    resume: bool = False, cache: str | os.PathLike | None = None, stop_after: int | None = None,
                    progress: bool = True) -> WaypointResult:
    """Train the waypoint predictor on the world in ``data_dir`` into the run folder ``out`` (see the module
    docstring). ``stop_after`` ends the session after that iteration (writing last.pt), as an interruption
    would."""
    session = set_up(cfg, data_dir, out, resume, cache, progress)
    cfg, run = session.cfg, session.run
    end = cfg.iters if stop_after is None else min(cfg.iters, stop_after)
    losses: list[float] = []
    bar = tqdm(total=cfg.iters, initial=run.iteration, desc="train waypoints", unit="it",
               disable=None if progress else True)
    run.clock = time.perf_counter()
    recall = None if run.best["iteration"] is None else round(run.best["recall"], 1)
    for iteration in range(run.iteration, end):
        losses.append(run_iteration(session, iteration))
        bar.update()
        bar.set_postfix(loss=f"{losses[-1]:.4f}", val_recall=recall)
        done = run.iteration
        if done % cfg.log_every == 0 or done % cfg.val_every == 0 or done == cfg.iters:
            row: dict[str, Any] = dict.fromkeys(LOG_COLUMNS)
            row.update(iteration=done, loss=round(float(np.mean(run.window)), 5), lr=run.scheduler.get_last_lr()[0])
            run.window = []
            validate_row(session, row)
            row["elapsed_s"] = round(run.elapsed_s(), 1)
            recall = row["val_recall"] if row["val_recall"] is not None else recall
            run.history.append(row)
            write_log(session.out / "log.csv", run.history, LOG_COLUMNS)
        if done % cfg.ckpt_every == 0 or done == end:
            save_last(session)
    bar.close()
    return WaypointResult(run.model, run.iteration, run.history, run.best, losses)
