"""VPNet training: behaviour cloning plus DAgger (paper Eq. 9-10) in one explicit loop, CleanRL style.

Each iteration draws a batch of episodes (train, mixed with aug_in / aug_out at the configured ratios), draws
its view-level augmentation (one prompt rotation per episode, a random initial heading), and runs two rollouts
of every episode side by side in one environment, sharing the episode's encoded prompt:

- BC (teacher forcing): the agent walks the reference path; at step t the label is the next reference
  viewpoint, at its end stop.
- DAgger: the agent moves by actions sampled from the policy; at every step the label is the environment's
  pseudo label (the known node minimising d(current, n) + d(n, goal); stop once at the goal).

Each step's loss is the cross-entropy of the fused logits against the label (optionally plus the global and
local logits, DUET's ``loss_nav_3``, weighted by ``branch_loss_weight``); a rollout's loss is the sum over its
steps (Eq. 9-10), averaged over episodes, and L = lambda L_BC + (1 - lambda) L_DAG. A label the model cannot
choose (every seen node already visited, so the pseudo label is a visited one) is left out.

The route reader (optional, ``model.route_tokens`` > 0) is taught with the drawn waypoints of each prompt
(``PromptImage.points``): its loss, weighted by ``route_loss_weight``, is the cross-entropy of the start cell of
every floor image and of each move (the next waypoint's cell, next floor or end) with its steps standing at the
drawn waypoints moved by N(0, ``route_jitter``) px (teacher forcing), with Gaussian soft labels over the cells
(sigma = one cell). The rollouts navigate with the route as the reader decodes it, as at inference.
Route pretraining (``route_pretrain_iters`` > 0): the first iterations train only the prompt encoder and the
route reader on the prompts of ``route_pretrain_batch`` episodes each (no rollout). Reading the arrows is what a
model trained from scratch learns slowest, and a prompt costs far less than a rollout. With ``schedule=phases``
the navigation layers, which route pretraining leaves untouched, warm up and decay on their own from the end of
route pretraining while the prompt encoder and reader keep one decay over the run (log.csv's ``lr`` is the
prompt encoder's).

Run folder RUN: config.json, log.csv, curves.png, last.pt (every ``ckpt_every`` iterations, for --resume),
best.pt (best SPL on val_unseen, greedy decoding, every ``val_every`` iterations).

Reproducibility. Everything random derives from the seed: the data order (one permutation per pool and
epoch, from (seed, pool, epoch)), each iteration's augmentation (from (seed, iteration)), each rank's action
sampling (from (seed, iteration, rank)). A checkpoint stores the model, the optimiser, the schedule, how many
episodes each pool has handed out, the torch / CUDA / Python random states of every rank (dropout) and the
log, so a resumed run continues exactly as if it had not stopped.

Several processes: the same code under ``torchrun`` (DistributedDataParallel over the module that computes an
iteration's loss, so one forward and one backward per iteration; gloo on CPU, nccl on GPU). Every rank draws
the same global batch and rolls out its own shard ``batch[rank::world]``; rank 0 validates and writes files.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import os
import random
import time
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn
from tqdm import tqdm

from vpnav.agents.vpnet_agent import Navigator, VPNetAgent, prompt_tensors
from vpnav.data.episodes import Episode, load_episodes, validate_episodes
from vpnav.data.features import FeatureStore
from vpnav.data.maps import MapStore
from vpnav.data.prompts import ROTATIONS, DrawnPrompts, PromptImage
from vpnav.env.discrete import Action, DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.eval.metrics import THRESHOLD
from vpnav.eval.runner import FEATURES_FILE, run_agent, score
from vpnav.fileio import atomic_path, remove_temporaries, write_json
from vpnav.models.vpnet import (
    MOVE_ARROW,
    MOVE_END,
    MOVE_NEXT_FLOOR,
    RouteQueries,
    RouteReader,
    RouteReading,
    VPNet,
    load_pretrained_vit,
)
from vpnav.train.checkpoint import check_config, load_checkpoint, load_weights, save_checkpoint
from vpnav.train.config import TrainConfig, apply_overrides, config_differences

POOLS = ("train", "aug_in", "aug_out")
RESUMABLE_KEYS = ("iters", "val_every", "val_episodes", "ckpt_every", "log_every", "threads",
                  "model.grad_checkpoint")
"""Config keys a resumed run may change (they do not change what an iteration computes)."""
LOG_COLUMNS = ("iteration", "loss", "loss_bc", "loss_dag", "loss_route", "train_sr", "lr", "val_sr", "val_spl",
               "val_ne", "val_route", "elapsed_s")
IGNORE = -100  # cross-entropy target of a step left out


# --------------------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------------------


@dataclass
class TrainData:
    """What training reads from a dataset folder (VPN-Synth layout)."""

    graphs: Any  # GraphStore
    features: FeatureStore | None
    maps: MapStore
    pools: dict[str, list[Episode]]  # "train", "aug_in", "aug_out"
    val: list[Episode]  # the val_unseen episodes validation scores

    @property
    def feature_dim(self) -> int:
        return 0 if self.features is None else self.features.dim


def _usable(episodes: list[Episode]) -> list[Episode]:
    """Episodes a teacher-forced rollout can follow: at least two viewpoints, none repeated."""
    return [e for e in episodes if len(e.path) >= 2 and len(set(e.path)) == len(e.path)]


def load_train_data(data_dir: str | os.PathLike, cfg: TrainConfig) -> TrainData:
    """Graphs, features, maps and episode pools of a dataset folder; a VpnavError naming what is missing."""
    from vpnav.world.graph import GraphStore

    root = Path(data_dir)
    if not root.is_dir():
        raise VpnavError(f"data folder not found: {root}")
    for needed in ("connectivity", "maps", "R2R_train.json", "R2R_val_unseen.json"):
        if not (root / needed).exists():
            raise VpnavError(f"{root} is not a VPN dataset folder: {needed} is missing")
    graphs = GraphStore(root / "connectivity")
    pools: dict[str, list[Episode]] = {}
    ratios = {"train": 1.0, "aug_in": cfg.aug_in_ratio, "aug_out": cfg.aug_out_ratio}
    for name in POOLS:
        if ratios[name] <= 0:
            pools[name] = []
            continue
        path = root / f"R2R_{name}.json"
        if not path.is_file():
            raise VpnavError(f"{name}_ratio is {ratios[name]} but {path} is missing")
        pools[name] = _usable(load_episodes(path))
        if not pools[name]:
            raise VpnavError(f"{path} holds no usable episode")
    val = load_episodes(root / "R2R_val_unseen.json")
    for name, episodes in [*pools.items(), ("val_unseen", val)]:
        problems = validate_episodes(episodes, graphs)
        if problems:
            raise VpnavError(f"invalid {name} episodes in {root}: {'; '.join(problems[:3])}")
    features = FeatureStore(root / FEATURES_FILE) if (root / FEATURES_FILE).is_file() else None
    return TrainData(graphs, features, MapStore(root / "maps"), pools, val)


class EpisodeSampler:
    """Batches from the episode pools: each element's pool drawn by the ratios, then the pool's next episode in
    an order that is a fresh permutation every epoch. The state is how many episodes each pool has handed out."""

    def __init__(self, pools: dict[str, list[Episode]], ratios: dict[str, float], seed: int):
        self.names = [name for name in POOLS if ratios.get(name, 0) > 0 and pools.get(name)]
        weights = np.array([ratios[name] for name in self.names])
        self.probs = weights / weights.sum()
        self.pools, self.seed = pools, seed
        self.taken = {name: 0 for name in self.names}
        self._orders: dict[tuple[str, int], np.ndarray] = {}

    def _next(self, name: str) -> Episode:
        pool = self.pools[name]
        epoch, position = divmod(self.taken[name], len(pool))
        key = (name, epoch)
        if key not in self._orders:
            self._orders = {k: v for k, v in self._orders.items() if k[0] != name}
            self._orders[key] = np.random.default_rng([self.seed, POOLS.index(name), epoch]).permutation(len(pool))
        self.taken[name] += 1
        return pool[self._orders[key][position]]

    def draw(self, size: int, rng: np.random.Generator) -> list[Episode]:
        choice = rng.choice(len(self.names), size=size, p=self.probs)
        return [self._next(self.names[k]) for k in choice]

    def state_dict(self) -> dict[str, int]:
        return dict(self.taken)

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.taken = {name: int(state.get(name, 0)) for name in self.names}


@dataclass
class Batch:
    """One iteration's episodes with their view-level augmentation (headings set on the episodes)."""

    episodes: list[Episode]
    rotations: list[int]

    def shard(self, rank: int, world: int) -> Batch:
        """The part of the batch rank ``rank`` of ``world`` rolls out (disjoint across ranks)."""
        return Batch(self.episodes[rank::world], self.rotations[rank::world])


def draw_batch(sampler: EpisodeSampler, cfg: TrainConfig, iteration: int, size: int | None = None,
               rotate: bool | None = None) -> Batch:
    """The global batch of ``iteration`` (the same on every rank), of ``size`` episodes (default: batch_size),
    with prompt rotations when ``rotate`` (default: cfg.prompt_rotation)."""
    rng = np.random.default_rng([cfg.seed, iteration])
    episodes = sampler.draw(cfg.batch_size if size is None else size, rng)
    rotate = cfg.prompt_rotation if rotate is None else rotate
    rotations = rng.choice(ROTATIONS, size=len(episodes)) if rotate else np.zeros(len(episodes), int)
    if cfg.random_heading:
        headings = rng.uniform(0.0, 2.0 * np.pi, size=len(episodes))
        episodes = [replace(e, heading=float(h)) for e, h in zip(episodes, headings, strict=True)]
    return Batch(episodes, [int(r) for r in rotations])


@dataclass
class RouteSupervision:
    """Teacher forcing and targets of the route reader for a batch of episodes (see ``route_supervision``)."""

    queries: RouteQueries
    moves: Tensor  # (B, R) long: cell of waypoint r + 1, C = next floor image, C + 1 = end; IGNORE past the end
    starts: Tensor  # (B, K) long: cell of the first waypoint of each floor image; IGNORE for padding images


def route_supervision(prompts: Sequence[Sequence[PromptImage]], reader: RouteReader,
                      device: torch.device | str = "cpu", jitter: float = 0.0,
                      rng: np.random.Generator | None = None) -> RouteSupervision:
    """The route reader's teacher forcing and targets from the waypoints drawn on each episode's prompt images
    (their ``points``, rescaled to the model's image size). ``jitter`` > 0 moves every teacher-forced point by
    N(0, jitter) px (drawn from ``rng``) while the targets stay the drawn waypoints: decoding stands at points
    a few pixels off the drawing (its own earlier guesses), and a reader taught only at exact points drifts."""
    R, size, C = reader.moves, reader.size, reader.num_cells
    B, K = len(prompts), max(len(p) for p in prompts)
    image, xy = np.zeros((B, R), np.int64), np.zeros((B, R, 2), np.float32)
    valid = np.zeros((B, R), bool)
    next_xy, kind = np.zeros((B, R, 2), np.float32), np.full((B, R), IGNORE, np.int64)
    start_xy, has_start = np.zeros((B, K, 2), np.float32), np.zeros((B, K), bool)
    for b, episode in enumerate(prompts):
        waypoints: list[tuple[int, np.ndarray]] = []
        for k, prompt in enumerate(episode):
            if prompt.points is None:
                raise VpnavError("the route reader learns from drawn prompts (they know their waypoints); prompts "
                                 "read back from PNG files do not")
            points = (np.asarray(prompt.points, np.float64) + 0.5) * (size / prompt.image.shape[1]) - 0.5
            waypoints += [(k, point) for point in points]
            start_xy[b, k], has_start[b, k] = points[0], True
        for r in range(min(len(waypoints), R)):
            (k, point), valid[b, r] = waypoints[r], True
            image[b, r], xy[b, r] = k, point
            if r + 1 == len(waypoints):
                kind[b, r] = C + 1
            elif waypoints[r + 1][0] != k:
                kind[b, r] = C
            else:
                kind[b, r], next_xy[b, r] = 0, waypoints[r + 1][1]
    if jitter > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        xy = np.clip(xy + rng.normal(0.0, jitter, xy.shape), 0, size - 1).astype(np.float32)
    cells = reader.cell_of(torch.from_numpy(next_xy).to(device))
    kind_t = torch.from_numpy(kind).to(device)
    moves = torch.where(kind_t == 0, cells, kind_t)
    starts = torch.where(torch.from_numpy(has_start).to(device), reader.cell_of(torch.from_numpy(start_xy).to(device)),
                         IGNORE)
    queries = RouteQueries(torch.from_numpy(image).to(device), torch.from_numpy(xy).to(device),
                           torch.from_numpy(valid).to(device))
    return RouteSupervision(queries, moves, starts)


def soft_cell_loss(logits: Tensor, targets: Tensor, cell_xy: Tensor, sigma: float) -> Tensor:
    """Cross-entropy of logits (M, C + extra) against targets (M,): a cell target spreads over the cells as a
    Gaussian of ``sigma`` px around its centre, an extra class (>= C) is one-hot; IGNORE targets are left out."""
    keep = targets != IGNORE
    logits, targets = logits[keep].float(), targets[keep]
    C = cell_xy.shape[0]
    is_cell = targets < C
    d2 = (cell_xy[targets.clamp(max=C - 1)][:, None] - cell_xy[None]).square().sum(-1)  # (M, C)
    spread = torch.exp(-d2 / (2.0 * sigma ** 2))
    spread = F.pad(spread / spread.sum(-1, keepdim=True), (0, logits.shape[1] - C))
    soft = torch.where(is_cell[:, None], spread, F.one_hot(targets, logits.shape[1]).float())
    return -(soft * logits.log_softmax(-1)).sum(-1).mean()


def route_loss(reading: RouteReading, supervision: RouteSupervision, reader: RouteReader) -> Tensor:
    """The route reader's loss: soft-cell cross-entropy of every move and of every floor image's start (the
    start head's and, with ``route_refine_start``, the refined one)."""
    sigma = float(reader.cell_xy[1, 0] - reader.cell_xy[0, 0])  # one cell
    starts = supervision.starts.flatten()
    loss = soft_cell_loss(reading.move_logits.flatten(0, 1), supervision.moves.flatten(), reader.cell_xy, sigma)
    loss = loss + soft_cell_loss(reading.start_logits.flatten(0, 1), starts, reader.cell_xy, sigma)
    if reading.refined_start_logits is not None:
        loss = loss + soft_cell_loss(reading.refined_start_logits.flatten(0, 1), starts, reader.cell_xy, sigma)
    return loss


def route_pretrain_loss(model: VPNet, env: DiscreteEnv, batch: Batch, jitter: float = 0.0,
                        rng: np.random.Generator | None = None) -> dict[str, Tensor]:
    """A route-pretraining iteration's loss (see the module docstring): prompts only, no rollout."""
    device = model.stop_node.device
    prompts = [env.prompts.get(e, r) for e, r in zip(batch.episodes, batch.rotations, strict=True)]
    images, floor_mask = prompt_tensors(prompts, model.cfg.image_size, device)
    supervision = route_supervision(prompts, model.route_reader, device, jitter, rng)
    reading = model.read_route(images, floor_mask, supervision.queries)
    loss = route_loss(reading, supervision, model.route_reader)
    absent = loss.new_tensor(math.nan).detach()
    return {"loss": loss, "loss_bc": absent, "loss_dag": absent, "loss_route": loss.detach(), "train_sr": absent}


# --------------------------------------------------------------------------------------------------------------
# One iteration's loss: BC and DAgger rollouts
# --------------------------------------------------------------------------------------------------------------


class RolloutLoss(nn.Module):
    """The forward pass of one iteration: rollouts of a batch in the environment -> losses (see module doc).

    Wrapping this module (not VPNet) in DistributedDataParallel gives one forward and one backward per
    iteration, however many steps the rollouts take.
    """

    def __init__(self, vpnet: VPNet, env: DiscreteEnv, branch_loss_weight: float = 0.0,
                 route_loss_weight: float = 0.0, route_jitter: float = 0.0):
        super().__init__()
        self.vpnet = vpnet
        self.env = env
        self.branch_loss_weight = branch_loss_weight
        self.route_loss_weight = route_loss_weight
        self.route_jitter = route_jitter

    def forward(self, batch: Batch, bc_weight: float, generator: torch.Generator,
                prompts_only: bool = False) -> dict[str, Tensor]:
        # The route reader's jitter draws from the iteration's generator (only models with a reader draw).
        jitter_rng = None if self.vpnet.route_reader is None else np.random.default_rng(
            int(torch.randint(2 ** 62, (1,), generator=generator)))
        if prompts_only:
            return route_pretrain_loss(self.vpnet, self.env, batch, self.route_jitter, jitter_rng)
        B = len(batch.episodes)
        modes = (["bc"] if bc_weight > 0 else []) + (["dag"] if bc_weight < 1 else [])
        copies = len(modes)
        env = self.env
        observations = env.reset(batch.episodes * copies, prompt_rotations=batch.rotations * copies)
        device = self.vpnet.stop_node.device
        navigator = Navigator(self.vpnet, device)
        supervision = None
        if self.vpnet.route_reader is not None:  # its loss: teacher-forced at the drawn waypoints of the prompts
            supervision = route_supervision([obs.prompts for obs in observations[:B]], self.vpnet.route_reader, device,
                                            self.route_jitter, jitter_rng)
        navigator.start(observations, copies=copies, route_queries=supervision and supervision.queries)
        slot_loss = torch.zeros(B * copies, device=device)
        teacher = [k < B and modes[0] == "bc" for k in range(B * copies)]
        active = list(range(B * copies))
        while active:
            out = navigator.step(observations, active)
            labels = [self._label(i, observations[i].step, teacher[i]) for i in active]
            targets = torch.tensor([navigator.memories[i].logit_index(v) for i, v in zip(active, labels, strict=True)],
                                   device=device)
            choosable = torch.isfinite(out.fused_logits.gather(1, targets[:, None])).squeeze(1)
            targets = torch.where(choosable, targets, IGNORE)
            step_loss = F.cross_entropy(out.fused_logits.float(), targets, ignore_index=IGNORE, reduction="none")
            if self.branch_loss_weight > 0:
                for logits in (out.global_logits, out.local_logits):
                    step_loss = step_loss + self.branch_loss_weight * F.cross_entropy(
                        logits.float(), targets, ignore_index=IGNORE, reduction="none")
            slot_loss = slot_loss.index_add(0, torch.tensor(active, device=device), step_loss)
            probs = out.fused_logits.detach().float().softmax(-1).cpu()
            sampled = torch.multinomial(probs, 1, generator=generator).squeeze(1).tolist()
            actions: list[Action | None] = [None] * len(observations)
            for r, i in enumerate(active):
                actions[i] = (Action.stop() if labels[r] is None else Action.move(labels[r])) if teacher[i] \
                    else navigator.action(i, sampled[r])
            observations, _, _ = env.step(actions)
            active = [i for i, obs in enumerate(observations) if not obs.done]
        losses = {mode: slot_loss[k * B:(k + 1) * B].sum() / B for k, mode in enumerate(modes)}
        loss = sum(weight * losses[mode] for mode, weight in (("bc", bc_weight), ("dag", 1.0 - bc_weight))
                   if mode in losses)
        absent = slot_loss.new_tensor(math.nan)  # a loss this iteration did not compute (logged as empty)
        reading = absent
        if self.route_loss_weight > 0:
            reading = route_loss(navigator.prompt.route_taught.select(torch.arange(B, device=device)), supervision,
                                 self.vpnet.route_reader)  # the first copy's prompts
            loss = loss + self.route_loss_weight * reading
        explored = [i for i in range(B * copies) if not teacher[i]]
        success = [env.distance_to_goal(i) < THRESHOLD for i in explored]
        return {"loss": loss, "loss_bc": losses.get("bc", absent).detach(),
                "loss_dag": losses.get("dag", absent).detach(), "loss_route": reading.detach(),
                "train_sr": torch.tensor(100.0 * float(np.mean(success)) if success else math.nan, device=device)}

    def _label(self, i: int, step: int, teacher: bool) -> str | None:
        """The supervised action of slot i at its step: the next reference viewpoint (BC) or the pseudo label."""
        if not teacher:
            return self.env.pseudo_label(i)
        path = self.env.episode(i).path
        return path[step + 1] if step + 1 < len(path) else None


# --------------------------------------------------------------------------------------------------------------
# Validation, logs, distributed helpers
# --------------------------------------------------------------------------------------------------------------


def validation_episodes(episodes: list[Episode], count: int, seed: int) -> list[Episode]:
    """A fixed seeded subset of ``count`` episodes (all when count is 0 or larger), in file order."""
    if count == 0 or count >= len(episodes):
        return list(episodes)
    chosen = np.sort(np.random.default_rng(seed).permutation(len(episodes))[:count])
    return [episodes[k] for k in chosen]


def validate(model: VPNet, data: TrainData, episodes: list[Episode], cfg: TrainConfig, device: torch.device,
             batch: int = 32) -> dict[str, float]:
    """Greedy VPNet on ``episodes`` (their own headings, unrotated prompts): the averaged R2R metrics."""
    prompts = DrawnPrompts(data.maps, cfg.prompt_form, cfg.model.image_size)
    env = DiscreteEnv(data.graphs, data.features, prompts, max_steps=cfg.max_steps, compass=cfg.compass,
                      seed=cfg.seed)
    was_training = model.training
    agent = VPNetAgent(model, device)
    try:
        with autocast_for(device, cfg.amp):
            predictions = run_agent(env, agent, episodes, batch, desc="validation")
    finally:
        model.train(was_training)
    return score(episodes, predictions, data.graphs).averages


def route_reading_accuracy(model: VPNet, data: TrainData, episodes: list[Episode], cfg: TrainConfig,
                           device: torch.device, batch: int = 64) -> float:
    """Percent of the moves of ``episodes``' drawn routes (unrotated prompts) that the route reader decodes right:
    the kind (arrow, next floor image, end) and, for an arrow, a direction within 22.5 degrees of the drawn one."""
    reader = model.route_reader
    source = DrawnPrompts(data.maps, cfg.prompt_form, cfg.model.image_size)
    right = total = 0
    was_training = model.training
    model.eval()
    try:
        for first in range(0, len(episodes), batch):
            prompts = [source.get(e) for e in episodes[first:first + batch]]
            images, floor_mask = prompt_tensors(prompts, cfg.model.image_size, device)
            with torch.no_grad(), autocast_for(device, cfg.amp):
                read = model.encode_prompts(images, floor_mask).route.moves.float().cpu()  # (B, R, 3)
            truth = route_supervision(prompts, reader)
            C, R = reader.num_cells, reader.moves
            for b, r in zip(*np.nonzero(truth.queries.valid.numpy()), strict=True):
                target = int(truth.moves[b, r])
                kind = MOVE_END if target == C + 1 else MOVE_NEXT_FLOOR if target == C else MOVE_ARROW
                if kind == MOVE_ARROW and r + 1 >= R:
                    continue  # the route goes on past the reader's last move: no drawn end point to compare
                good = int(read[b, r, 0]) == kind
                if good and kind == MOVE_ARROW:
                    drawn = truth.queries.xy[b, r + 1] - truth.queries.xy[b, r]
                    turn = torch.atan2(drawn[0] * read[b, r, 2] - drawn[1] * read[b, r, 1], drawn @ read[b, r, 1:])
                    good = abs(float(turn)) < math.pi / 8
                right, total = right + good, total + 1
    finally:
        model.train(was_training)
    return 100.0 * right / max(total, 1)


def write_log(path: Path, rows: list[dict[str, Any]]) -> None:
    """RUN/log.csv, rewritten atomically with every row so far."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LOG_COLUMNS)
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row[k] for k in LOG_COLUMNS})


def write_curves(path: Path, rows: list[dict[str, Any]]) -> None:
    """RUN/curves.png: training losses and validation SR / SPL against the iteration."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    it = [r["iteration"] for r in rows]
    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(11, 4))
    for key, label in (("loss", "L"), ("loss_bc", "L_BC"), ("loss_dag", "L_DAG"), ("loss_route", "L_route")):
        values = [math.nan if r.get(key) is None else r[key] for r in rows]
        if not all(math.isnan(v) for v in values):  # a loss this run never computed gets no legend entry
            ax_loss.plot(it, values, label=label)
    ax_loss.set(xlabel="iteration", ylabel="loss (sum over steps)", title="training loss")
    ax_loss.legend()
    for key, label in (("val_sr", "val_unseen SR"), ("val_spl", "val_unseen SPL"),
                       ("val_route", "val_unseen route moves read right")):
        val = [r for r in rows if r.get(key) is not None]
        if val:
            ax_val.plot([r["iteration"] for r in val], [r[key] for r in val], marker="o", label=label)
    ax_val.plot(it, [math.nan if r["train_sr"] is None else r["train_sr"] for r in rows], alpha=0.5,
                label="train SR (DAgger rollouts)")
    ax_val.set(xlabel="iteration", ylabel="%", ylim=(0, 100), title="success")
    ax_val.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


@dataclass
class Distributed:
    """This process's place in a (possibly single-process) run."""

    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str | None) -> Distributed:
    """Join the process group when launched by torchrun (WORLD_SIZE > 1); pick this rank's device."""
    if device not in (None, "cpu", "cuda"):
        raise VpnavError(f"device must be cpu or cuda, got {device!r}")
    use_cuda = torch.cuda.is_available() if device is None else device == "cuda"
    if use_cuda and not torch.cuda.is_available():
        raise VpnavError("--device cuda: no CUDA device is available")
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    target = torch.device("cuda", local) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(target)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return Distributed(rank, world, target)


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bf16 matrix products beat fp32 on ``device``: GPUs, and CPUs with AMX tiles (several times faster
    there); elsewhere bf16 would only add conversions."""
    if device.type == "cuda":
        return True
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return bool(probe is not None and probe())


def autocast_for(device: torch.device, amp: bool):
    """bf16 autocast when enabled and fast on ``device`` (see bf16_is_fast); otherwise full precision."""
    if amp and bf16_is_fast(device):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return nullcontext()


def _rounded(value: float, digits: int) -> float | None:
    """A logged number; None (an empty CSV cell) for NaN, a quantity the iterations did not measure."""
    return None if math.isnan(value) else round(value, digits)


def _seed_of(*key: int) -> int:
    return int(np.random.SeedSequence(list(key)).generate_state(1, np.uint64)[0] >> 1)


def _rng_state(device: torch.device) -> dict[str, Any]:
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"].cpu())
    random.setstate(state["python"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)


def _gather(obj: Any, world: int) -> list[Any]:
    if world == 1:
        return [obj]
    gathered: list[Any] = [None] * world
    dist.all_gather_object(gathered, obj)
    return gathered


def _mean_across_ranks(values: Tensor, world: int) -> Tensor:
    if world > 1:
        values = values.clone()
        dist.all_reduce(values)
        values /= world
    return values


PROMPT_SIDE = ("vit.", "floor_order.", "route_reader.")  # parameter names of the prompt encoder and route reader


def make_optimizer(model: VPNet, cfg: TrainConfig) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW with weight decay on matrices only (the fused kernel: 15 % faster than the default for `paper` on a
    CPU), and the learning-rate schedule: warm-up, then constant or cosine decay to 0 over the run. With
    ``phases`` the prompt encoder and route reader decay over the whole run, while the navigation layers, which
    route pretraining leaves untouched, get their own warm-up and cosine from the end of route pretraining."""
    named = list(model.named_parameters())
    groups: list[dict[str, Any]] = []
    schedules = []
    for side in ("prompt", "navigation") if cfg.schedule == "phases" else ("all",):
        mine = [p for n, p in named if side == "all" or (side == "prompt") == n.startswith(PROMPT_SIDE)]
        begin = cfg.route_pretrain_iters if side == "navigation" else 0
        for decayed in (True, False):
            params = [p for p in mine if (p.dim() >= 2) == decayed]
            groups.append({"params": params, "weight_decay": cfg.weight_decay if decayed else 0.0})
            schedules.append(functools.partial(_lr_factor, cfg, begin))
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, fused=True)
    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedules)


def _lr_factor(cfg: TrainConfig, begin: int, step: int) -> float:
    """The learning-rate factor at ``step`` of parameters that start learning at iteration ``begin``."""
    step -= begin
    if step < 0:
        return 0.0
    if step < cfg.warmup_iters:
        return (step + 1) / cfg.warmup_iters
    if cfg.schedule == "constant":
        return 1.0
    progress = min(1.0, (step - cfg.warmup_iters) / max(1, cfg.iters - begin - cfg.warmup_iters))
    return 0.5 * (1.0 + math.cos(math.pi * progress))


# --------------------------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------------------------


@dataclass
class TrainResult:
    model: VPNet  # the trained model (this rank's copy)
    iteration: int  # iterations done
    history: list[dict[str, Any]]  # the log rows
    best: dict[str, Any]  # {"spl", "sr", "iteration"} of best.pt (spl -1 before any validation)
    losses: list[float] = dataclasses.field(default_factory=list)  # every iteration's loss of this session
    rank: int = 0  # this process's rank (0 wrote the run folder)


def resume_config(out: str | os.PathLike, overrides: list[str] = (), iters: int | None = None) -> TrainConfig:
    """The config of the run in ``out`` (its last.pt) with overrides of the RESUMABLE_KEYS only."""
    path = Path(out) / "last.pt"
    saved = load_checkpoint(path)["config"]
    cfg = apply_overrides(saved, list(overrides))
    if iters is not None:
        cfg = replace(cfg, iters=iters)
    changed = [k for k in config_differences(saved, cfg) if k not in RESUMABLE_KEYS]
    if changed:
        raise VpnavError(f"--resume continues the run in {out} with its config; cannot change {', '.join(changed)} "
                         f"(only {', '.join(RESUMABLE_KEYS)})")
    return cfg


def train(cfg: TrainConfig, data_dir: str | os.PathLike, out: str | os.PathLike, resume: bool = False,
          device: str | None = None, stop_after: int | None = None, progress: bool = True) -> TrainResult:
    """Train VPNet on the dataset in ``data_dir``, writing the run folder ``out`` (see the module docstring).

    ``resume`` continues from out/last.pt (``cfg`` may differ from the saved config only in RESUMABLE_KEYS).
    ``stop_after`` ends the session after that iteration (writing last.pt), as an interruption would.
    ``cfg.model.view_feature_dim`` is set to the dataset's feature dimension.
    """
    cfg.validate()
    out = Path(out)
    ddp = setup_distributed(device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    data = load_train_data(data_dir, cfg)
    if cfg.model.view_feature_dim != data.feature_dim:
        cfg = replace(cfg, model=replace(cfg.model, view_feature_dim=data.feature_dim))
    last_path, best_path = out / "last.pt", out / "best.pt"
    state: dict[str, Any] | None = None
    if resume:
        state = load_checkpoint(last_path)
        check_config(state, cfg, last_path, may_differ=RESUMABLE_KEYS)
    elif last_path.exists():
        raise VpnavError(f"{out} already holds a run (last.pt): pass --resume to continue it or choose a new --out")
    if ddp.main:
        remove_temporaries(out)  # what an interrupted session was writing

    model = VPNet(cfg.model, seed=cfg.seed)
    if cfg.prompt_weights and state is None:
        load_pretrained_vit(model, cfg.prompt_weights)
    model = model.to(ddp.device).train()
    optimizer, scheduler = make_optimizer(model, cfg)
    sampler = EpisodeSampler(data.pools, {"train": 1.0 - cfg.aug_in_ratio - cfg.aug_out_ratio,
                                          "aug_in": cfg.aug_in_ratio, "aug_out": cfg.aug_out_ratio}, cfg.seed)
    history: list[dict[str, Any]] = []
    window: list[Tensor] = []  # per-iteration statistics since the last log row
    best: dict[str, Any] = {"spl": -1.0, "sr": None, "iteration": None}
    start, elapsed_before = 0, 0.0
    if state is not None:
        load_weights(model, state, last_path)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        sampler.load_state_dict(state["data"])
        history, best, start = list(state["history"]), dict(state["best"]), int(state["iteration"])
        elapsed_before = float(state["elapsed_s"])
        windows = state["window"]
        window = list(windows[ddp.rank] if len(windows) == ddp.world else windows[0])
        ranks = state["rng"]
        _set_rng_state(ranks[ddp.rank] if len(ranks) == ddp.world else ranks[0], ddp.device)
    else:
        torch.manual_seed(_seed_of(cfg.seed, ddp.rank))  # dropout draws from torch's generator
        random.seed(_seed_of(cfg.seed, ddp.rank, 1))

    env = DiscreteEnv(data.graphs, data.features, DrawnPrompts(data.maps, cfg.prompt_form, cfg.model.image_size),
                      max_steps=cfg.max_steps, compass=cfg.compass, seed=cfg.seed)
    rollout: nn.Module = RolloutLoss(model, env, cfg.branch_loss_weight, cfg.route_loss_weight, cfg.route_jitter)
    if ddp.world > 1:
        # Iterations that leave parameters without a gradient: route pretraining (no navigation layers), and
        # rollouts of a model whose route head has no loss.
        unused = cfg.route_pretrain_iters > 0 or (cfg.model.route_tokens > 0 and cfg.route_loss_weight == 0)
        rollout = nn.parallel.DistributedDataParallel(
            rollout, device_ids=[ddp.device.index] if ddp.device.type == "cuda" else None,
            find_unused_parameters=unused)
    val_episodes = validation_episodes(data.val, cfg.val_episodes, cfg.seed)
    if ddp.main:
        write_json(out / "config.json", cfg.to_dict(), indent=1)

    end = cfg.iters if stop_after is None else min(cfg.iters, stop_after)
    clock = time.perf_counter()
    losses: list[float] = []
    latest = {"sr": best["sr"], "spl": None if best["iteration"] is None else best["spl"]}
    bar = tqdm(total=cfg.iters, initial=start, desc="train", unit="it", disable=None if progress and ddp.main else True)
    for iteration in range(start, end):
        pretraining = iteration < cfg.route_pretrain_iters
        batch = (draw_batch(sampler, cfg, iteration, cfg.route_pretrain_batch, cfg.route_pretrain_rotation)
                 if pretraining else draw_batch(sampler, cfg, iteration))
        batch = batch.shard(ddp.rank, ddp.world)
        generator = torch.Generator().manual_seed(_seed_of(cfg.seed, iteration, ddp.rank))
        bc_weight = 1.0 if iteration < cfg.bc_only_iters else cfg.bc_weight
        optimizer.zero_grad(set_to_none=True)  # before the forward pass: the old gradients never meet activations
        with autocast_for(ddp.device, cfg.amp):
            result = rollout(batch, bc_weight, generator, prompts_only=pretraining)
        result["loss"].backward()
        if cfg.grad_clip > 0:
            nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
        optimizer.step()
        scheduler.step()
        stats = torch.stack([result["loss"].detach().float(), result["loss_bc"].float(), result["loss_dag"].float(),
                             result["loss_route"].float(), result["train_sr"].float()])
        window.append(stats)
        losses.append(float(stats[0]))
        done = iteration + 1
        bar.update()
        bar.set_postfix(loss=f"{float(stats[0]):.3f}", val_sr=latest["sr"], val_spl=latest["spl"])

        if done % cfg.log_every == 0 or done % cfg.val_every == 0 or done == cfg.iters:
            mean = _mean_across_ranks(torch.stack(window).nanmean(0), ddp.world).tolist()
            window = []
            row = {"iteration": done, "loss": _rounded(mean[0], 5), "loss_bc": _rounded(mean[1], 5),
                   "loss_dag": _rounded(mean[2], 5), "loss_route": _rounded(mean[3], 5),
                   "train_sr": _rounded(mean[4], 2),
                   "lr": scheduler.get_last_lr()[0], "val_sr": None, "val_spl": None, "val_ne": None,
                   "val_route": None, "elapsed_s": round(elapsed_before + time.perf_counter() - clock, 1)}
            validating = done % cfg.val_every == 0 or done == cfg.iters
            if validating and ddp.main and model.route_reader is not None:
                row["val_route"] = round(route_reading_accuracy(model, data, val_episodes, cfg, ddp.device), 2)
            if (validating and done > cfg.route_pretrain_iters) or done == cfg.iters:
                if ddp.main:
                    metrics = validate(model, data, val_episodes, cfg, ddp.device)
                    row.update(val_sr=round(metrics["SR"], 2), val_spl=round(metrics["SPL"], 2),
                               val_ne=round(metrics["NE"], 3))
                    latest = {"sr": row["val_sr"], "spl": row["val_spl"]}
                    if metrics["SPL"] > best["spl"]:
                        best = {"spl": metrics["SPL"], "sr": metrics["SR"], "iteration": done}
                        save_checkpoint(best_path, {"config": cfg.to_dict(), "model": model.state_dict(),
                                                    "iteration": done, "val": metrics})
                if ddp.world > 1:
                    dist.barrier()
            history.append(row)
            if ddp.main:
                write_log(out / "log.csv", history)
                if row["val_sr"] is not None or row["val_route"] is not None:
                    write_curves(out / "curves.png", history)

        if done % cfg.ckpt_every == 0 or done == end:
            rng_states = _gather(_rng_state(ddp.device), ddp.world)
            windows = _gather(window, ddp.world)
            if ddp.main:
                save_checkpoint(last_path, {
                    "config": cfg.to_dict(), "model": model.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(), "iteration": done, "data": sampler.state_dict(),
                    "rng": rng_states, "history": history, "best": best, "window": windows,
                    "elapsed_s": elapsed_before + time.perf_counter() - clock})
            if ddp.world > 1:
                dist.barrier()
    bar.close()
    return TrainResult(model, max(start, end), history, best, losses, ddp.rank)
