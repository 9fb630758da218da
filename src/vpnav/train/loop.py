"""Training a navigation policy (VPNet unless ``model.kind`` names another): behaviour cloning plus DAgger
(paper Eq. 9-10) in one explicit loop, CleanRL style.

``train`` reads top to bottom: ``set_up`` (data, policy, optimiser and the ``RunState``, resumed from last.pt or
freshly seeded), then per iteration ``run_iteration`` (a batch, its BC and DAgger rollouts in ``RolloutLoss``,
one update), ``log_row``, ``validate_row`` and ``save_last``. The loop talks to the policy only through
vpnav.models.policy. Run folder RUN: config.json, log.csv, curves.png, last.pt (for --resume), best.pt (best
SPL on val_unseen). The recipe, the reproducibility rules and the DDP layout: docs/architecture.md, "Training
and the policy interface".
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import math
import os
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn
from tqdm import tqdm

from vpnav.agents.topo_env import TopoEnv, WaypointSource
from vpnav.agents.vpnet_agent import TopologicalAgent, VPNetAgent
from vpnav.data.episodes import (
    ContinuousEpisode,
    Episode,
    GroundTruth,
    load_continuous_episodes,
    load_episodes,
    load_ground_truth,
    validate_episodes,
)
from vpnav.data.features import Encoder, FeatureStore, world_encoder
from vpnav.data.maps import MapStore
from vpnav.data.prompts import ROTATIONS, DrawnPrompts, SeededNoise, episode_prompt
from vpnav.env.continuous import ContinuousEnv, SceneWorld
from vpnav.env.discrete import Action, DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.eval.metrics import THRESHOLD, average_metrics
from vpnav.eval.metrics_ce import ContinuousPredictions, occupancy_geodesics, score_ce_predictions
from vpnav.eval.runner import FEATURES_FILE, run_agent, score
from vpnav.eval.runner_ce import run_continuous_agent
from vpnav.fileio import atomic_path, remove_temporaries, write_json
from vpnav.models.policy import IGNORE, ROUTE_READING, NavigationPolicy, build_policy, device_of
from vpnav.models.precision import autocast_for
from vpnav.render.raycast import set_render_threads
from vpnav.train.checkpoint import check_config, load_checkpoint, load_weights, save_checkpoint, take_weights
from vpnav.train.config import TrainConfig, resumed_config
from vpnav.train.rng import rng_state, seed_of, set_rng_state

POOLS = ("train", "aug_in", "aug_out")
ORIGIN_FILE = "origin.json"  # in the folder of a run started from another's pretrained.pt: that file's path
RESUMABLE_KEYS = ("iters", "val_every", "val_episodes", "ckpt_every", "log_every", "threads",
                  "model.grad_checkpoint")
"""Config keys a resumed run may change (they do not change what an iteration computes)."""
AFTER_PRETRAINING_KEYS = ("batch_size", "random_heading", "prompt_rotation", "compass", "max_steps",
                          "bc_weight", "bc_only_iters", "branch_loss_weight", "prompt_lr_in_navigation", "view_size")
"""Config keys that act only after route pretraining (on rollouts): a run that differs from another only in these
computes the same route-pretraining iterations, so it may start from that run's RUN/pretrained.pt (``start_from``
of ``train``)."""
FREE_AFTER_PRETRAINING = tuple(k for k in (*RESUMABLE_KEYS, *AFTER_PRETRAINING_KEYS) if k != "iters")
"""The config keys in which a run may differ from the run whose pretrained.pt it starts from."""
NOISE_STREAM = 1  # a batch's prompt noises come from the generator seeded [seed, iteration, NOISE_STREAM]
STATS = {"loss": 5, "loss_bc": 5, "loss_dag": 5, "loss_route": 5, "train_sr": 2}
"""The statistics of every iteration (RolloutLoss's results), in the order the statistics window of a checkpoint
holds them, with the digits log.csv rounds their means to."""
LOG_COLUMNS = ("iteration", *STATS, "lr", "val_sr", "val_spl", "val_ne", "val_route", "elapsed_s")


# --------------------------------------------------------------------------------------------------------------
# Data
# --------------------------------------------------------------------------------------------------------------


@dataclass
class TrainData:
    """What training reads from a dataset folder (VPN-Synth layout): the discrete setting's graphs and features,
    or the continuous setting's scenes and image encoder; the maps and episode pools of both."""

    graphs: Any  # GraphStore
    features: FeatureStore | None
    maps: MapStore
    pools: dict[str, list[Any]]  # "train", "aug_in", "aug_out": Episodes, or ContinuousEpisodes (ce)
    val: list[Any]  # the val_unseen episodes validation scores
    root: Path = Path(".")
    world: SceneWorld | None = None  # ce: the scenes, their renderers and occupancy grids
    encoder: Encoder | None = None  # ce: the view encoder of the world's features (its manifest's)
    ground_truth: dict[str, GroundTruth] = field(default_factory=dict)  # ce: val_unseen's, for its metrics

    @property
    def feature_dim(self) -> int:
        if self.encoder is not None:
            return int(self.encoder.dim)
        return 0 if self.features is None else self.features.dim


def _usable(episodes: list[Episode]) -> list[Episode]:
    """Episodes a teacher-forced rollout can follow: at least two viewpoints, none repeated."""
    return [e for e in episodes if len(e.path) >= 2 and len(set(e.path)) == len(e.path)]


def _check_dataset(root: Path, needed: Sequence[str]) -> None:
    if not root.is_dir():
        raise VpnavError(f"data folder not found: {root}")
    for name in needed:
        if not (root / name).exists():
            raise VpnavError(f"{root} is not a VPN dataset folder: {name} is missing")


def _read_pools(cfg: TrainConfig, path_of: Callable[[str], Path], read: Callable[[Path], list]) -> dict[str, list]:
    """The episode pools the config's ratios ask for (empty when a ratio is 0)."""
    pools: dict[str, list] = {}
    ratios = {"train": 1.0, "aug_in": cfg.aug_in_ratio, "aug_out": cfg.aug_out_ratio}
    for name in POOLS:
        if ratios[name] <= 0:
            pools[name] = []
            continue
        path = path_of(name)
        if not path.is_file():
            raise VpnavError(f"{name}_ratio is {ratios[name]} but {path} is missing")
        pools[name] = read(path)
        if not pools[name]:
            raise VpnavError(f"{path} holds no usable episode")
    return pools


def load_train_data(data_dir: str | os.PathLike, cfg: TrainConfig) -> TrainData:
    """Graphs, features, maps and episode pools of a dataset folder (scenes and R2R-CE episodes in the
    continuous setting); a VpnavError naming what is missing."""
    from vpnav.world.graph import GraphStore

    root = Path(data_dir)
    if cfg.setting == "ce":
        return _load_continuous_train_data(root, cfg)
    _check_dataset(root, ("connectivity", "maps", "R2R_train.json", "R2R_val_unseen.json"))
    graphs = GraphStore(root / "connectivity")
    pools = _read_pools(cfg, lambda name: root / f"R2R_{name}.json", lambda path: _usable(load_episodes(path)))
    val = load_episodes(root / "R2R_val_unseen.json")
    for name, episodes in [*pools.items(), ("val_unseen", val)]:
        problems = validate_episodes(episodes, graphs)
        if problems:
            raise VpnavError(f"invalid {name} episodes in {root}: {'; '.join(problems[:3])}")
    features = FeatureStore(root / FEATURES_FILE) if (root / FEATURES_FILE).is_file() else None
    return TrainData(graphs, features, MapStore(root / "maps"), pools, val, root)


def _load_continuous_train_data(root: Path, cfg: TrainConfig) -> TrainData:
    """The continuous setting's data: scenes, maps, R2R-CE pools, val_unseen with its ground truth, and the
    world's view encoder (manifest.json's, so that the features are those the world was built with)."""
    _check_dataset(root, ("scenes", "maps", "R2R-CE_train.json.gz", "R2R-CE_val_unseen.json.gz",
                          "val_unseen_gt.json.gz"))
    pools = _read_pools(cfg, lambda name: root / f"R2R-CE_{name}.json.gz", load_continuous_episodes)
    val = load_continuous_episodes(root / "R2R-CE_val_unseen.json.gz")
    scans = {e.scan for episodes in (*pools.values(), val) for e in episodes}
    world = SceneWorld(root, cache_size=len(scans))  # every batch mixes scenes: each loads once per run
    return TrainData(None, None, MapStore(root / "maps"), pools, val, root, world, world_encoder(root),
                     load_ground_truth(root / "val_unseen_gt.json.gz"))


@functools.lru_cache(maxsize=4)  # training validates with the source it trains with: read its checkpoint once
def waypoint_source(spec: str) -> WaypointSource:
    """The waypoint source a config names: "geometric", "truth" (the grid's navigable points at the true pose, for
    evaluation), or the predictor of a `vpnav train waypoints` checkpoint."""
    from vpnav.eval.waypoints import TrueWaypoints
    from vpnav.models.waypoints import GeometricWaypoints
    from vpnav.train.waypoints import load_waypoint_predictor

    if spec == "geometric":
        return GeometricWaypoints()
    if spec == "truth":
        return TrueWaypoints()
    return load_waypoint_predictor(spec)


def make_env(data: TrainData, cfg: TrainConfig, validation: bool = False,
             waypoints: WaypointSource | None = None) -> DiscreteEnv | TopoEnv:
    """The environment of training rollouts (or, with ``validation``, of validation: no teleport, unrotated)."""
    prompts = DrawnPrompts(data.maps, cfg.prompt_form, cfg.model.image_size)
    if cfg.setting == "discrete":
        return DiscreteEnv(data.graphs, data.features, prompts, max_steps=cfg.max_steps, compass=cfg.compass,
                           seed=cfg.seed)
    assert data.world is not None, "the continuous setting's data has its world"
    env = ContinuousEnv(data.world, prompts, encoder=data.encoder, compass=cfg.compass, view_size=cfg.view_size)
    return TopoEnv(env, waypoints or waypoint_source(cfg.waypoints), max_steps=cfg.max_steps,
                   teleport=cfg.teleport and not validation)


class EpisodeSampler:
    """Batches from the episode pools: each element's pool drawn by the ratios, then the pool's next episode in
    an order that is a fresh permutation every epoch. The state is how many episodes each pool has handed out."""

    def __init__(self, pools: dict[str, list[Any]], ratios: dict[str, float], seed: int):
        self.names = [name for name in POOLS if ratios.get(name, 0) > 0 and pools.get(name)]
        weights = np.array([ratios[name] for name in self.names])
        self.probs = weights / weights.sum()
        self.pools, self.seed = pools, seed
        self.taken = {name: 0 for name in self.names}
        self._orders: dict[tuple[str, int], np.ndarray] = {}

    def _next(self, name: str) -> Any:
        pool = self.pools[name]
        epoch, position = divmod(self.taken[name], len(pool))
        key = (name, epoch)
        if key not in self._orders:
            self._orders = {k: v for k, v in self._orders.items() if k[0] != name}
            self._orders[key] = np.random.default_rng([self.seed, POOLS.index(name), epoch]).permutation(len(pool))
        self.taken[name] += 1
        return pool[self._orders[key][position]]

    def draw(self, size: int, rng: np.random.Generator) -> list[Any]:
        choice = rng.choice(len(self.names), size=size, p=self.probs)
        return [self._next(self.names[k]) for k in choice]

    def state_dict(self) -> dict[str, int]:
        return dict(self.taken)

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.taken = {name: int(state.get(name, 0)) for name in self.names}


@dataclass
class Batch:
    """One iteration's episodes with their view-level augmentation (headings set on the episodes)."""

    episodes: list[Any]  # Episodes, or ContinuousEpisodes in the continuous setting
    rotations: list[int]
    noises: list[SeededNoise | None]  # each episode's prompt noise (noise augmentation), None: clean

    @classmethod
    def clean(cls, episodes: list[Any]) -> Batch:
        """The episodes unaugmented: prompts unrotated and clean."""
        return cls(episodes, [0] * len(episodes), [None] * len(episodes))

    def shard(self, rank: int, world: int) -> Batch:
        """The part of the batch rank ``rank`` of ``world`` rolls out (disjoint across ranks)."""
        return Batch(self.episodes[rank::world], self.rotations[rank::world], self.noises[rank::world])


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
        episodes = [_with_heading(e, float(h)) for e, h in zip(episodes, headings, strict=True)]
    noises: list[SeededNoise | None] = [None] * len(episodes)
    if cfg.noise_ratio > 0:  # a stream of its own: the same noises whether headings were drawn or not
        noise_rng = np.random.default_rng([cfg.seed, iteration, NOISE_STREAM])
        choices = cfg.noise_choices()
        noised = noise_rng.random(len(episodes)) < cfg.noise_ratio
        kinds = noise_rng.integers(len(choices), size=len(episodes))
        seeds = noise_rng.integers(2 ** 31, size=len(episodes))
        noises = [SeededNoise(choices[k], int(seed)) if on else None
                  for on, k, seed in zip(noised, kinds, seeds, strict=True)]
    return Batch(episodes, [int(r) for r in rotations], noises)


def _with_heading(episode: Episode | ContinuousEpisode, heading: float) -> Episode | ContinuousEpisode:
    if isinstance(episode, ContinuousEpisode):
        return replace(episode, start_heading=heading)
    return replace(episode, heading=heading)


# --------------------------------------------------------------------------------------------------------------
# One iteration's loss: BC and DAgger rollouts, or prompt-only pretraining
# --------------------------------------------------------------------------------------------------------------


class RolloutLoss(nn.Module):
    """The forward pass of one iteration: rollouts of a batch in the environment -> losses by name (the STATS).

    Wrapping this module (not the policy) in DistributedDataParallel gives one forward and one backward per
    iteration, however many steps the rollouts take.
    """

    def __init__(self, policy: NavigationPolicy, env: DiscreteEnv | TopoEnv, branch_loss_weight: float = 0.0,
                 route_loss_weight: float = 0.0, route_jitter: float = 0.0):
        super().__init__()
        self.policy = policy
        self.env = env
        self.branch_loss_weight = branch_loss_weight
        self.auxiliary_weights = {ROUTE_READING: route_loss_weight}  # the config's weight of each auxiliary task
        self.route_jitter = route_jitter

    def forward(self, batch: Batch, bc_weight: float, generator: torch.Generator,
                prompts_only: bool = False) -> dict[str, Tensor]:
        if prompts_only:
            return self.pretraining_loss(batch, generator)
        return self.rollout_loss(batch, bc_weight, generator)

    def pretraining_loss(self, batch: Batch, generator: torch.Generator) -> dict[str, Tensor]:
        """A route-pretraining iteration's loss: the auxiliary tasks' losses from the batch's prompts alone."""
        source = self.env.prompts
        if source is None:
            raise VpnavError("route pretraining needs an environment with a prompt source")
        prompts = [episode_prompt(source, e, r, n)
                   for e, r, n in zip(batch.episodes, batch.rotations, batch.noises, strict=True)]
        supervision = self.policy.auxiliary_supervision(prompts, self.route_jitter, generator)
        auxiliary = self.policy.pretraining_losses(prompts, supervision)
        loss = functools.reduce(torch.add, auxiliary.values())
        absent = loss.new_tensor(math.nan).detach()
        return {"loss": loss, "loss_bc": absent, "loss_dag": absent, **self._auxiliary_stats(auxiliary, absent),
                "train_sr": absent}

    def rollout_loss(self, batch: Batch, bc_weight: float, generator: torch.Generator) -> dict[str, Tensor]:
        """The iteration's loss L = lambda L_BC + (1 - lambda) L_DAG (lambda = ``bc_weight``) plus the weighted
        auxiliary losses, from a teacher-forced and a sampled rollout of every episode side by side."""
        B = len(batch.episodes)
        modes = (["bc"] if bc_weight > 0 else []) + (["dag"] if bc_weight < 1 else [])
        copies = len(modes)
        env = self.env
        observations = env.reset(batch.episodes * copies, prompt_rotations=batch.rotations * copies,
                                 prompt_noises=batch.noises * copies)
        device = device_of(self.policy)
        # The auxiliary tasks learn from the prompts as drawn (their waypoints), the first copy's.
        supervision = self.policy.auxiliary_supervision([env.drawn_prompts(i) for i in range(B)],
                                                        self.route_jitter, generator)
        context = self.policy.start(observations, copies=copies, supervision=supervision)
        slot_loss = torch.zeros(B * copies, device=device)
        teacher = [k < B and modes[0] == "bc" for k in range(B * copies)]
        active = list(range(B * copies))
        while active:
            scores = self.policy.step(context, observations, active)
            labels = [self._label(i, teacher[i]) for i in active]
            indices = [context.logit_index(i, label) for i, label in zip(active, labels, strict=True)]
            targets = torch.tensor([IGNORE if k is None else k for k in indices], device=device)
            known = targets != IGNORE
            choosable = known & torch.isfinite(scores.logits.gather(1, targets.clamp(min=0)[:, None])).squeeze(1)
            targets = torch.where(choosable, targets, IGNORE)
            step_loss = F.cross_entropy(scores.logits.float(), targets, ignore_index=IGNORE, reduction="none")
            if self.branch_loss_weight > 0:
                for logits in scores.branch_logits:
                    step_loss = step_loss + self.branch_loss_weight * F.cross_entropy(
                        logits.float(), targets, ignore_index=IGNORE, reduction="none")
            slot_loss = slot_loss.index_add(0, torch.tensor(active, device=device), step_loss)
            probs = scores.logits.detach().float().softmax(-1).cpu()
            sampled = torch.multinomial(probs, 1, generator=generator).squeeze(1).tolist()
            actions: list[Action | None] = [None] * len(observations)
            for r, i in enumerate(active):
                label = labels[r]
                actions[i] = (Action.stop() if label is None else Action.move(label)) if teacher[i] \
                    else context.action(i, sampled[r])
            observations, _, _ = env.step(actions)
            active = [i for i, obs in enumerate(observations) if not obs.done]
        losses = {mode: slot_loss[k * B:(k + 1) * B].sum() / B for k, mode in enumerate(modes)}
        loss = sum(weight * losses[mode] for mode, weight in (("bc", bc_weight), ("dag", 1.0 - bc_weight))
                   if mode in losses)
        assert isinstance(loss, Tensor), "a bc_weight in [0, 1] rolls out one mode at least"
        absent = slot_loss.new_tensor(math.nan)  # a loss this iteration did not compute (logged as empty)
        weighted = {task: weight for task, weight in self.auxiliary_weights.items() if weight > 0}
        auxiliary = self.policy.auxiliary_losses(context, supervision) if weighted else {}
        for task, weight in weighted.items():
            loss = loss + weight * auxiliary[task]
        explored = [i for i in range(B * copies) if not teacher[i]]
        success = [env.distance_to_goal(i) < THRESHOLD for i in explored]
        return {"loss": loss, "loss_bc": losses.get("bc", absent).detach(),
                "loss_dag": losses.get("dag", absent).detach(), **self._auxiliary_stats(auxiliary, absent),
                "train_sr": torch.tensor(100.0 * float(np.mean(success)) if success else math.nan, device=device)}

    def _auxiliary_stats(self, auxiliary: dict[str, Tensor], absent: Tensor) -> dict[str, Tensor]:
        """loss_<task> of every auxiliary task the config weighs (absent when not computed)."""
        return {f"loss_{task}": auxiliary.get(task, absent).detach() for task in self.auxiliary_weights}

    def _label(self, i: int, teacher: bool) -> str | None:
        """The supervised action of slot i now: the environment's reference action (BC: the next viewpoint of the
        path; in the continuous setting its teacher's place) or its pseudo label (DAgger)."""
        return self.env.reference_next(i) if teacher else self.env.pseudo_label(i)


# --------------------------------------------------------------------------------------------------------------
# Validation, logs, distributed helpers
# --------------------------------------------------------------------------------------------------------------


def validation_episodes(episodes: list[Episode], count: int, seed: int) -> list[Episode]:
    """A fixed seeded subset of ``count`` episodes (all when count is 0 or larger), in file order."""
    if count == 0 or count >= len(episodes):
        return list(episodes)
    chosen = np.sort(np.random.default_rng(seed).permutation(len(episodes))[:count])
    return [episodes[k] for k in chosen]


def validate(policy: NavigationPolicy, data: TrainData, episodes: list, cfg: TrainConfig,
             device: torch.device, batch: int = 32, waypoints: WaypointSource | None = None,
             ddp: Distributed | None = None) -> dict[str, float]:
    """The greedy policy on ``episodes`` (their own headings, unrotated prompts): the averaged R2R metrics, or
    VLN-CE's in the continuous setting (walking with the low-level actions). In a process group (``ddp``) every
    rank runs and scores the episodes ``episodes[rank::world]`` and returns the averages over all of them."""
    ddp = ddp or Distributed()
    shard = episodes[ddp.rank::ddp.world]
    env = make_env(data, cfg, validation=True, waypoints=waypoints)
    was_training = policy.training
    agent = VPNetAgent(policy)
    try:
        with autocast_for(device, cfg.amp):
            if shard and isinstance(env, TopoEnv):
                runs = run_continuous_agent(env.env, TopologicalAgent(agent, env.waypoints, cfg.max_steps),
                                            shard, batch, desc="validation")
            elif shard and isinstance(env, DiscreteEnv):
                predictions = run_agent(env, agent, shard, batch, desc="validation")
    finally:
        policy.train(was_training)
    mine: tuple[list[dict], list[str]] = ([], [])  # this rank's per-episode rows and the names of their metrics
    if shard:
        if isinstance(env, TopoEnv):
            predictions_ce = ContinuousPredictions(runs, {}, [run.episode_id for run in runs])
            scores = score_ce_predictions(shard, data.ground_truth, predictions_ce, occupancy_geodesics(data.root))
        else:
            scores = score(shard, predictions, data.graphs)
        mine = (scores.per_episode, [key for key in scores.averages if key != "episodes"])
    parts = _gather(mine, ddp.world)
    keys: list[str] = next((names for _, names in parts if names), [])
    return average_metrics([row for rows, _ in parts for row in rows], keys)


def auxiliary_accuracy(policy: NavigationPolicy, data: TrainData, episodes: list[Episode], cfg: TrainConfig,
                       device: torch.device, batch: int = 64) -> dict[str, float]:
    """Per auxiliary task of the policy, the percentage of what ``episodes``' drawn prompts (unrotated) ask that
    it gets right (ROUTE_READING: the moves of the drawn routes the route reader decodes right)."""
    source = DrawnPrompts(data.maps, cfg.prompt_form, cfg.model.image_size)
    counts: dict[str, tuple[int, int]] = {}
    was_training = policy.training
    policy.eval()
    try:
        for first in range(0, len(episodes), batch):
            prompts = [source.get(e) for e in episodes[first:first + batch]]
            with torch.no_grad(), autocast_for(device, cfg.amp):
                scored = policy.auxiliary_accuracy(prompts)
            for task, per_episode in scored.items():
                before = counts.get(task, (0, 0))
                counts[task] = (before[0] + sum(r for r, _ in per_episode), before[1] + sum(t for _, t in per_episode))
    finally:
        policy.train(was_training)
    return {task: 100.0 * right / max(total, 1) for task, (right, total) in counts.items()}


def write_log(path: Path, rows: list[dict[str, Any]], columns: Sequence[str] = LOG_COLUMNS) -> None:
    """RUN/log.csv, rewritten atomically with every row so far (None as an empty cell)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(columns))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if row.get(k) is None else row[k] for k in columns})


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


def _rounded(value: float, digits: int) -> float | None:
    """A logged number; None (an empty CSV cell) for NaN, a quantity the iterations did not measure."""
    return None if math.isnan(value) else round(value, digits)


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


# --------------------------------------------------------------------------------------------------------------
# The optimiser and its learning-rate schedule
# --------------------------------------------------------------------------------------------------------------


def make_optimizer(policy: NavigationPolicy, cfg: TrainConfig
                   ) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW with weight decay on matrices only (the fused kernel: 15 % faster than the default for `paper` on a
    CPU), and the learning-rate schedule: warm-up, then constant or cosine decay to 0 over the run; the groups that
    prompt-only pretraining trains (VPNet: the prompt encoder and route reader) at lr * prompt_lr_scale. With
    ``phases`` the policy's parameter groups that prompt-only pretraining trains (VPNet: the prompt encoder and
    route reader) decay over the whole run, while the others, which it leaves untouched, get their own warm-up
    and cosine from the end of route pretraining."""
    sides: list[tuple[list[nn.Parameter], int, float, float]] = [(list(policy.parameters()), 0, 1.0, 1.0)]
    if cfg.schedule == "phases" or cfg.prompt_lr_scale != 1.0 or cfg.prompt_lr_in_navigation != 1.0:
        sides = [(group.params,
                  cfg.route_pretrain_iters if cfg.schedule == "phases" and not group.learns_in_pretraining else 0,
                  cfg.prompt_lr_scale if group.learns_in_pretraining else 1.0,
                  cfg.prompt_lr_in_navigation if group.learns_in_pretraining else 1.0)
                 for group in policy.parameter_groups()]
    groups: list[dict[str, Any]] = []
    schedules: list[Callable[[int], float]] = []
    for params, begin, scale, in_navigation in sides:
        for decayed in (True, False):
            chosen = [p for p in params if (p.dim() >= 2) == decayed]
            groups.append({"params": chosen, "weight_decay": cfg.weight_decay if decayed else 0.0,
                           "lr": cfg.lr * scale})
            schedules.append(functools.partial(_lr_factor, cfg, begin, in_navigation))
    optimizer = torch.optim.AdamW(groups, lr=cfg.lr, fused=True)
    return optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, schedules)


def _lr_factor(cfg: TrainConfig, begin: int, in_navigation: float, step: int) -> float:
    """The learning-rate factor at ``step`` of parameters that start learning at iteration ``begin``, times
    ``in_navigation`` from the end of route pretraining on."""
    phase = in_navigation if step >= cfg.route_pretrain_iters else 1.0
    step -= begin
    if step < 0:
        return 0.0
    if step < cfg.warmup_iters:
        return phase * (step + 1) / cfg.warmup_iters
    if cfg.schedule == "constant":
        return phase
    progress = min(1.0, (step - cfg.warmup_iters) / max(1, cfg.iters - begin - cfg.warmup_iters))
    return phase * 0.5 * (1.0 + math.cos(math.pi * progress))


# --------------------------------------------------------------------------------------------------------------
# The loop: set-up, one iteration, log, validation, checkpoint
# --------------------------------------------------------------------------------------------------------------


@dataclass
class RunState:
    """What a run carries from one iteration to the next: the policy, its optimiser and schedule, the data
    position, the log, the best validation and the statistics since the last log row. ``state_dict`` is what
    last.pt holds of it (every rank's random states included) and ``load_state_dict`` continues from that exactly.
    """

    policy: NavigationPolicy
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    sampler: EpisodeSampler
    ddp: Distributed  # this process's place in the run (not saved)
    iteration: int = 0  # iterations done
    history: list[dict[str, Any]] = field(default_factory=list)  # the log rows
    best: dict[str, Any] = field(default_factory=lambda: {"spl": -1.0, "sr": None, "iteration": None})  # best.pt's
    window: list[Tensor] = field(default_factory=list)  # each iteration's STATS since the last log row
    elapsed_before: float = 0.0  # seconds the run's earlier sessions trained
    clock: float = field(default_factory=time.perf_counter)  # when this session's iterations began

    def elapsed_s(self) -> float:
        return self.elapsed_before + time.perf_counter() - self.clock

    def state_dict(self) -> dict[str, Any]:
        """The fields of last.pt besides the config. Every rank calls it: it gathers their random states and
        statistics windows."""
        rng = _gather(rng_state(self.ddp.device), self.ddp.world)
        windows = _gather(self.window, self.ddp.world)
        return {"model": self.policy.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "iteration": self.iteration,
                "data": self.sampler.state_dict(), "rng": rng, "history": self.history, "best": self.best,
                "window": windows, "elapsed_s": self.elapsed_s()}

    def load_state_dict(self, state: dict[str, Any], path: str | os.PathLike) -> None:
        """Continue from a checkpoint read from ``path`` (a run of as many or of one process)."""
        load_weights(self.policy, state, path)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        # The saved rates are the saved config's; a fork from pretrained.pt (or a resume with another `iters`)
        # takes its next step at this config's schedule, as a run that had trained to here would.
        for group, base, schedule in zip(self.optimizer.param_groups, self.scheduler.base_lrs,
                                         self.scheduler.lr_lambdas, strict=True):
            group["lr"] = base * schedule(self.scheduler.last_epoch)
        self.sampler.load_state_dict(state["data"])
        self.history, self.best, self.iteration = list(state["history"]), dict(state["best"]), int(state["iteration"])
        self.elapsed_before = float(state["elapsed_s"])
        rank, world = self.ddp.rank, self.ddp.world
        windows, ranks = state["window"], state["rng"]
        self.window = list(windows[rank] if len(windows) == world else windows[0])
        set_rng_state(ranks[rank] if len(ranks) == world else ranks[0], self.ddp.device)


@dataclass
class Session:
    """One training session (``set_up`` builds it): the config, the run folder, this process's place, the data,
    the loss module (in DistributedDataParallel with several processes), the validation episodes and the run
    state."""

    cfg: TrainConfig
    out: Path
    ddp: Distributed
    data: TrainData
    loss: nn.Module
    val_episodes: list[Episode]
    state: RunState


@dataclass
class TrainResult:
    model: NavigationPolicy  # the trained policy (this rank's copy)
    iteration: int  # iterations done
    history: list[dict[str, Any]]  # the log rows
    best: dict[str, Any]  # {"spl", "sr", "iteration"} of best.pt (spl -1 before any validation)
    losses: list[float] = dataclasses.field(default_factory=list)  # every iteration's loss of this session
    rank: int = 0  # this process's rank (0 wrote the run folder)


def resume_config(out: str | os.PathLike, overrides: Sequence[str] = (), iters: int | None = None) -> TrainConfig:
    """The config of the run in ``out`` (its last.pt) with overrides of the RESUMABLE_KEYS only."""
    path = Path(out) / "last.pt"
    saved = load_checkpoint(path)["config"]
    return resumed_config(saved, overrides, iters, RESUMABLE_KEYS, out)


def pretrained_state(path: str | os.PathLike, cfg: TrainConfig) -> dict[str, Any]:
    """The run state in ``path``, another run's RUN/pretrained.pt, for a run of ``cfg`` to start from; a
    VpnavError when ``cfg`` would have computed other route-pretraining iterations."""
    checkpoint = load_checkpoint(path)
    saved: TrainConfig = checkpoint["config"]
    if "optimizer" not in checkpoint or not 0 < saved.route_pretrain_iters == int(checkpoint["iteration"]):
        raise VpnavError(f"{path} is not the end of a route pretraining (a run's pretrained.pt)")
    check_config(checkpoint, cfg, path, may_differ=FREE_AFTER_PRETRAINING)
    return checkpoint


def distributed(loss: nn.Module, cfg: TrainConfig, ddp: Distributed, iteration: int) -> nn.Module:
    """``loss`` (a RolloutLoss, or a DistributedDataParallel around one) wrapped anew in DistributedDataParallel for
    the iterations from ``iteration``: it looks for parameters without a gradient only where some have none, in
    route pretraining (no navigation layers) and in rollouts of a policy whose route reading has no loss."""
    module = loss.module if isinstance(loss, nn.parallel.DistributedDataParallel) else loss
    assert isinstance(module, RolloutLoss)
    unused = iteration < cfg.route_pretrain_iters or (ROUTE_READING in module.policy.auxiliary_tasks
                                                      and cfg.route_loss_weight == 0)
    return nn.parallel.DistributedDataParallel(module, device_ids=[ddp.device.index] if ddp.device.type == "cuda"
                                               else None, find_unused_parameters=unused)


def set_up(cfg: TrainConfig, data_dir: str | os.PathLike, out: str | os.PathLike, resume: bool = False,
           device: str | None = None, start_from: str | os.PathLike | None = None) -> Session:
    """Everything a session needs: the process group, the data, the policy, its optimiser and the run state,
    resumed from out/last.pt (``resume``), taken over from another run's route pretraining (``start_from``, its
    pretrained.pt; see AFTER_PRETRAINING_KEYS) or seeded afresh, then started from ``cfg.init_weights`` when
    given; writes out/config.json."""
    cfg.validate()
    out = Path(out)
    ddp = setup_distributed(device)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    set_render_threads(torch.get_num_threads())  # the continuous setting renders its views
    data = load_train_data(data_dir, cfg)
    if cfg.model.view_feature_dim != data.feature_dim:
        cfg = replace(cfg, model=replace(cfg.model, view_feature_dim=data.feature_dim))
    last_path = out / "last.pt"
    checkpoint: dict[str, Any] | None = None
    if resume:
        checkpoint = load_checkpoint(last_path)
        check_config(checkpoint, cfg, last_path, may_differ=RESUMABLE_KEYS)
    elif last_path.exists():
        raise VpnavError(f"{out} already holds a run (last.pt): pass --resume to continue it or choose a new --out")
    elif start_from is not None:
        checkpoint = pretrained_state(start_from, cfg)
    if ddp.main:
        remove_temporaries(out)  # what an interrupted session was writing

    policy = build_policy(cfg.model, seed=cfg.seed, pretrained=cfg.prompt_weights if checkpoint is None else None)
    if checkpoint is None and cfg.init_weights is not None:
        take_weights(policy, cfg.init_weights)
    _check_auxiliary_tasks(cfg, policy)
    policy = policy.to(ddp.device).train()
    optimizer, scheduler = make_optimizer(policy, cfg)
    sampler = EpisodeSampler(data.pools, {"train": 1.0 - cfg.aug_in_ratio - cfg.aug_out_ratio,
                                          "aug_in": cfg.aug_in_ratio, "aug_out": cfg.aug_out_ratio}, cfg.seed)
    state = RunState(policy, optimizer, scheduler, sampler, ddp)
    if checkpoint is not None:
        state.load_state_dict(checkpoint, last_path)
    else:
        torch.manual_seed(seed_of(cfg.seed, ddp.rank))  # dropout draws from torch's generator
        random.seed(seed_of(cfg.seed, ddp.rank, 1))

    env = make_env(data, cfg)
    loss: nn.Module = RolloutLoss(policy, env, cfg.branch_loss_weight, cfg.route_loss_weight, cfg.route_jitter)
    if ddp.world > 1:
        loss = distributed(loss, cfg, ddp, state.iteration)
    val_episodes = validation_episodes(data.val, cfg.val_episodes, cfg.seed)
    if ddp.main:
        write_json(out / "config.json", cfg.to_dict(), indent=1)
        if start_from is not None and not resume:  # where the run's route-pretraining iterations come from
            write_json(out / ORIGIN_FILE, {"from_pretraining": str(start_from), "iteration": state.iteration})
    return Session(cfg, out, ddp, data, loss, val_episodes, state)


def _check_auxiliary_tasks(cfg: TrainConfig, policy: NavigationPolicy) -> None:
    """A VpnavError when the config trains an auxiliary task the policy does not have."""
    if (cfg.route_loss_weight > 0 or cfg.route_pretrain_iters > 0) and ROUTE_READING not in policy.auxiliary_tasks:
        raise VpnavError(f"the {cfg.model.kind} policy does not read the drawn route: set route_loss_weight=0 and "
                         f"route_pretrain_iters=0")


def run_iteration(session: Session, iteration: int) -> dict[str, float]:
    """Iteration ``iteration`` (from 0): its batch (the same on every rank, each rolling out its shard), the
    forward pass (rollouts, or prompts only while route pretraining), the backward pass and the update. Returns
    its statistics by name (also kept in the run state's window for the next log row)."""
    cfg, state, ddp = session.cfg, session.state, session.ddp
    pretraining = iteration < cfg.route_pretrain_iters
    batch = (draw_batch(state.sampler, cfg, iteration, cfg.route_pretrain_batch, cfg.route_pretrain_rotation)
             if pretraining else draw_batch(state.sampler, cfg, iteration))
    batch = batch.shard(ddp.rank, ddp.world)
    generator = torch.Generator().manual_seed(seed_of(cfg.seed, iteration, ddp.rank))  # action sampling
    bc_weight = 1.0 if iteration < cfg.bc_only_iters else cfg.bc_weight
    state.optimizer.zero_grad(set_to_none=True)  # before the forward pass: the old gradients never meet activations
    with autocast_for(ddp.device, cfg.amp):
        result = session.loss(batch, bc_weight, generator, prompts_only=pretraining)
    result["loss"].backward()
    if cfg.grad_clip > 0:
        nn.utils.clip_grad_norm_(state.policy.parameters(), cfg.grad_clip)
    state.optimizer.step()
    state.scheduler.step()
    stats = torch.stack([result[name].detach().float() for name in STATS])
    state.window.append(stats)
    state.iteration = iteration + 1
    return dict(zip(STATS, stats.tolist(), strict=True))


def log_row(session: Session) -> dict[str, Any]:
    """The log row of the iterations since the last row: their mean statistics (over the ranks too), the
    learning rate (the first parameter group's) and the elapsed time; the validation columns empty."""
    state = session.state
    means = _mean_across_ranks(torch.stack(state.window).nanmean(0), session.ddp.world).tolist()
    state.window = []
    row: dict[str, Any] = dict.fromkeys(LOG_COLUMNS)
    row["iteration"] = state.iteration
    for (name, digits), mean in zip(STATS.items(), means, strict=True):
        row[name] = _rounded(mean, digits)
    row["lr"] = state.scheduler.get_last_lr()[0]
    row["elapsed_s"] = round(state.elapsed_s(), 1)
    return row


def validate_row(session: Session, row: dict[str, Any]) -> None:
    """Validation when due (every ``val_every`` iterations and at the end): the policy's auxiliary tasks from the
    start (rank 0), greedy navigation once route pretraining is over (or at the end; every rank its share of the
    episodes); best.pt (rank 0) when the SPL is the best so far. Fills the row's validation columns."""
    cfg, state, ddp = session.cfg, session.state, session.ddp
    done = state.iteration
    if not (done % cfg.val_every == 0 or done == cfg.iters):
        return
    if ddp.main and state.policy.auxiliary_tasks:
        accuracy = auxiliary_accuracy(state.policy, session.data, session.val_episodes, cfg, ddp.device)
        row.update({f"val_{task}": round(value, 2) for task, value in accuracy.items()})
    if done <= cfg.route_pretrain_iters and (done != cfg.iters or cfg.route_pretrain_iters == cfg.iters):
        return  # no navigation yet, or a run of route pretraining alone (`vpnav pretrain prompt`)
    metrics = validate(state.policy, session.data, session.val_episodes, cfg, ddp.device, ddp=ddp)
    row.update(val_sr=round(metrics["SR"], 2), val_spl=round(metrics["SPL"], 2), val_ne=round(metrics["NE"], 3))
    if metrics["SPL"] > state.best["spl"]:
        state.best = {"spl": metrics["SPL"], "sr": metrics["SR"], "iteration": done}
        if ddp.main:
            save_checkpoint(session.out / "best.pt", {"config": cfg.to_dict(), "model": state.policy.state_dict(),
                                                      "iteration": done, "val": metrics})
    if ddp.world > 1:
        dist.barrier()


def write_logs(session: Session, row: dict[str, Any]) -> None:
    """Add the row to the history; rank 0 rewrites log.csv, and curves.png after a validation."""
    session.state.history.append(row)
    if session.ddp.main:
        write_log(session.out / "log.csv", session.state.history)
        if any(row[column] is not None for column in LOG_COLUMNS if column.startswith("val_")):
            write_curves(session.out / "curves.png", session.state.history)


def save_last(session: Session, name: str = "last.pt") -> None:
    """RUN/last.pt (or RUN/``name``): the config and the run state (every rank takes part)."""
    snapshot = session.state.state_dict()
    if session.ddp.main:
        save_checkpoint(session.out / name, {"config": session.cfg.to_dict(), **snapshot})
    if session.ddp.world > 1:
        dist.barrier()


def train(cfg: TrainConfig, data_dir: str | os.PathLike, out: str | os.PathLike, resume: bool = False,
          device: str | None = None, stop_after: int | None = None, progress: bool = True,
          start_from: str | os.PathLike | None = None) -> TrainResult:
    """Train the policy ``cfg.model`` names on the dataset in ``data_dir``, writing the run folder ``out``.

    ``resume`` continues from out/last.pt (``cfg`` may differ from the saved config only in RESUMABLE_KEYS).
    A run with route pretraining also writes out/pretrained.pt at its end; ``start_from`` = another run's
    pretrained.pt starts there instead of at iteration 0, exactly as if this run had trained it (``cfg`` may
    differ from that run's config only in AFTER_PRETRAINING_KEYS and RESUMABLE_KEYS, ``iters`` excepted).
    ``stop_after`` ends the session after that iteration (writing last.pt), as an interruption would.
    ``cfg.model.view_feature_dim`` is set to the dataset's feature dimension.
    """
    session = set_up(cfg, data_dir, out, resume, device, start_from)
    cfg, state = session.cfg, session.state
    end = cfg.iters if stop_after is None else min(cfg.iters, stop_after)
    losses: list[float] = []
    latest = {"sr": state.best["sr"], "spl": None if state.best["iteration"] is None else state.best["spl"]}
    bar = tqdm(total=cfg.iters, initial=state.iteration, desc="train", unit="it",
               disable=None if progress and session.ddp.main else True)
    state.clock = time.perf_counter()
    for iteration in range(state.iteration, end):
        stats = run_iteration(session, iteration)
        losses.append(stats["loss"])
        bar.update()
        bar.set_postfix(loss=f"{stats['loss']:.3f}", val_sr=latest["sr"], val_spl=latest["spl"])
        done = state.iteration
        if done % cfg.log_every == 0 or done % cfg.val_every == 0 or done == cfg.iters:
            row = log_row(session)
            validate_row(session, row)
            if row["val_sr"] is not None:
                latest = {"sr": row["val_sr"], "spl": row["val_spl"]}
            write_logs(session, row)
        if done % cfg.ckpt_every == 0 or done == end:
            save_last(session)
        if done == cfg.route_pretrain_iters < cfg.iters:
            save_last(session, "pretrained.pt")
            if session.ddp.world > 1:  # navigation's iterations give every parameter a gradient (see distributed)
                session.loss = distributed(session.loss, cfg, session.ddp, done)
    bar.close()
    return TrainResult(state.policy, state.iteration, state.history, state.best, losses, session.ddp.rank)
