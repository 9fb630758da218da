"""`vpnav bench infer`: VPNet inference episodes per second (small and paper) and peak memory.

The inputs are synthetic but take the real code path (environment, known-graph memory, Navigator, model): a
grid of 6 x 7 viewpoints 2 m apart, each connected to its 8 neighbours, random view features of the model's
dimension, one random prompt image per episode at the model's size, and episodes along random self-avoiding
walks of ``--steps`` viewpoints. An episode is rolled out along its path (``--steps`` - 1 moves and a stop,
so exactly ``--steps`` model steps; the known graph grows to about 25 nodes) without gradients.

Also printed for every config: the time to encode ``--batch`` single-floor prompts, the mean time of one
navigation step and prompt encoding plus ``--steps`` steps, the quantities of the issue's reference
comparison (issue 5: 1.38 s, 0.37 s and 3.86 s for `paper` at batch 10 on a 2-core CPU). A preset that trains
in bf16 (where bf16 is fast) is run with bf16 weights under autocast, as the VPNet agent runs its checkpoints.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Literal, TypedDict

import numpy as np
import torch

from vpnav.cli.args import positive_int
from vpnav.data.episodes import Episode
from vpnav.data.prompts import PromptImage
from vpnav.env.discrete import Action, DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.models.precision import autocast_for, bf16_is_fast, inference_precision
from vpnav.models.vpnet import VPNetConfig
from vpnav.models.vpnet_policy import Navigator, VPNetPolicy
from vpnav.train.config import TrainConfig, apply_overrides, preset
from vpnav.world.graph import NavGraph

GRID = (6, 7)
SPACING = 2.0  # metres between grid neighbours
SCAN = "bench"
GIB = 2.0**30


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", choices=("small", "paper", "both"), default="both")
    parser.add_argument("--batch", type=positive_int, default=10, help="episodes run together (default 10)")
    parser.add_argument("--steps", type=positive_int, default=7, help="model steps per episode (default 7)")
    parser.add_argument("--repeats", type=positive_int, default=3, help="timed repetitions, best kept (default 3)")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default 0: torch's choice)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a field of the preset, e.g. --set model.grad_checkpoint=all (repeatable)")


# --- the synthetic world ------------------------------------------------------------------------------------


class SyntheticWorld:
    """A viewpoint grid with random view features and prompt images (see the module docstring)."""

    def __init__(self, feature_dim: int, image_size: int, seed: int = 0):
        rows, cols = GRID
        rng = np.random.default_rng(seed)
        r, c = np.divmod(np.arange(rows * cols), cols)
        positions = np.stack([c * SPACING, r * SPACING, np.full(rows * cols, 1.5)], axis=1)
        adjacency = (np.abs(r[:, None] - r[None, :]) <= 1) & (np.abs(c[:, None] - c[None, :]) <= 1)
        ids = [f"vp{k:03d}" for k in range(rows * cols)]
        self.graph = NavGraph(SCAN, ids, positions, np.full(rows * cols, 1.5), adjacency)
        self._features = {v: rng.standard_normal((36, feature_dim)).astype(np.float32) for v in ids}
        self.image_size = image_size
        self.rng = rng

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        """View features (the environment's FeatureProvider)."""
        return self._features[viewpoint]

    def prompts(self) -> _RandomPrompts:
        return _RandomPrompts(self.image_size, self.rng)

    def env(self, max_steps: int) -> DiscreteEnv:
        return DiscreteEnv({SCAN: self.graph}, self, self.prompts(), max_steps=max_steps)

    def episodes(self, count: int, length: int) -> list[Episode]:
        """Random self-avoiding walks of ``length`` viewpoints."""
        if length > len(self.graph):
            raise VpnavError(f"--steps {length} is more than the {len(self.graph)} viewpoints of the benchmark grid")
        episodes: list[Episode] = []
        while len(episodes) < count:
            path = [int(self.rng.integers(len(self.graph)))]
            while len(path) < length:
                options = [n for n in self.graph.neighbors(path[-1]) if n not in path]
                if not options:
                    break
                path.append(int(self.rng.choice(options)))
            if len(path) == length:
                episodes.append(Episode(len(episodes), SCAN, [self.graph.ids[k] for k in path],
                                        float(self.rng.uniform(0, 2 * np.pi))))
        return episodes


@dataclass
class _RandomPrompts:
    size: int
    rng: np.random.Generator

    def get(self, episode: Episode, rotation: int = 0) -> list[PromptImage]:
        """Random pixels, and random waypoints for a route reader to be taught with (one per path viewpoint)."""
        image = self.rng.integers(0, 256, (self.size, self.size, 3), dtype=np.uint8)
        return [PromptImage(image, 0, self.rng.uniform(0, self.size - 1, (len(episode.path), 2)))]


# --- measuring ----------------------------------------------------------------------------------------------


class PeakMemory:
    """Peak memory of a block: CUDA max_memory_allocated on GPU; on CPU the process's peak resident set, reset
    before the block through /proc/self/clear_refs (Linux) or else the peak of the whole process so far."""

    def __init__(self, device: torch.device):
        self.device = device
        self.peak_bytes = 0.0

    def __enter__(self) -> PeakMemory:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
        else:
            try:
                with open("/proc/self/clear_refs", "w") as f:
                    f.write("5")
            except OSError:
                pass
        return self

    def __exit__(self, *exc: object) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak_bytes = float(torch.cuda.max_memory_allocated(self.device))
        else:
            self.peak_bytes = _cpu_peak_bytes()


def _cpu_peak_bytes() -> float:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    scale = 1 if sys.platform == "darwin" else 1024  # ru_maxrss is bytes on macOS, KiB on Linux
    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale)


def best_time(fn: Callable[[], object], repeats: int, device: torch.device) -> float:
    """The fastest of ``repeats`` timed calls (after one untimed warm-up call), seconds."""
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return min(times)


def resolve_device(device: str | None) -> torch.device:
    if device == "cuda" and not torch.cuda.is_available():
        raise VpnavError("--device cuda: no CUDA device is available")
    return torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))


def bench_config(config: str, overrides: Sequence[str] = ()) -> TrainConfig:
    """A preset with ``--set`` overrides applied."""
    return apply_overrides(preset(config), list(overrides))


def bench_model(cfg: TrainConfig, device: torch.device, seed: int = 0) -> VPNetPolicy:
    """A freshly initialised VPNet of a config (weights do not change the timings)."""
    return VPNetPolicy(cfg.model, seed=seed).to(device)


def autocast(cfg: TrainConfig, device: torch.device) -> AbstractContextManager[Any]:
    """The precision a config trains and evaluates in on ``device`` (bf16 autocast or full precision)."""
    return autocast_for(device, cfg.amp)


def uses_bf16(cfg: TrainConfig, device: torch.device) -> bool:
    return cfg.amp and bf16_is_fast(device)


def rollout_no_grad(navigator: Navigator, env: DiscreteEnv, episodes: list[Episode],
                    on_step: Callable[[float], None] | None = None) -> None:
    """Encode the prompts, then walk every episode along its path (stop at its end), without gradients."""
    with torch.inference_mode():
        observations = env.reset(episodes)
        navigator.start(observations)
        active = list(range(len(episodes)))
        while active:
            start = time.perf_counter()
            navigator.step(observations, active)
            if on_step is not None:
                if navigator.device.type == "cuda":
                    torch.cuda.synchronize(navigator.device)
                on_step(time.perf_counter() - start)
            actions: list[Action | None] = [None] * len(episodes)
            for i in active:
                path, t = episodes[i].path, observations[i].step
                actions[i] = Action.move(path[t + 1]) if t + 1 < len(path) else Action.stop()
            observations, _, _ = env.step(actions)
            active = [i for i, obs in enumerate(observations) if not obs.done]


class InferenceNumbers(TypedDict):
    """What `measure_inference` measures of one preset (times in seconds)."""

    config: str
    parameters: int
    batch: int
    steps: int
    episodes_per_s: float
    encode_s: float
    step_s: float
    episode_s: float
    peak_gib: float
    nodes: float
    precision: Literal["bf16", "fp32"]


def measure_inference(config: str, batch: int, steps: int, repeats: int, device: torch.device,
                      seed: int = 0, overrides: Sequence[str] = ()) -> InferenceNumbers:
    """Inference numbers of one preset: episodes/s, prompt encoding, step and episode times, peak memory."""
    train_cfg = bench_config(config, overrides)
    model = inference_precision(bench_model(train_cfg, device, seed).eval(), train_cfg.amp, device)
    cfg: VPNetConfig = model.cfg
    world = SyntheticWorld(cfg.view_feature_dim, cfg.image_size, seed)
    env = world.env(max_steps=steps)
    episodes = world.episodes(batch, steps)
    navigator = Navigator(model, device)
    images = torch.from_numpy(np.random.default_rng(seed).integers(0, 256, (batch, 1, 3, cfg.image_size,
                                                                              cfg.image_size), dtype=np.uint8))
    images, floor_mask = images.to(device), torch.ones(batch, 1, dtype=torch.bool, device=device)

    def encode() -> None:
        with torch.inference_mode(), autocast(train_cfg, device):
            model.encode_prompts(images, floor_mask)

    step_times: list[float] = []

    def episode() -> None:
        step_times.clear()
        with autocast(train_cfg, device):
            rollout_no_grad(navigator, env, episodes, step_times.append)

    with PeakMemory(device) as memory:
        encode_s = best_time(encode, repeats, device)
        episode_s = best_time(episode, repeats, device)
    return {"config": config, "parameters": model.num_parameters(), "batch": batch, "steps": steps,
            "episodes_per_s": batch / episode_s, "encode_s": encode_s, "step_s": float(np.mean(step_times)),
            "episode_s": episode_s, "peak_gib": memory.peak_bytes / GIB,
            "nodes": float(np.mean([len(m) for m in navigator.memories])),
            "precision": "bf16" if uses_bf16(train_cfg, device) else "fp32"}


def configs_of(choice: str) -> list[str]:
    return ["small", "paper"] if choice == "both" else [choice]


def machine_line(device: torch.device) -> str:
    if device.type == "cuda":
        return f"device: {torch.cuda.get_device_name(device)}"
    return f"device: CPU, {os.cpu_count()} cores, torch threads {torch.get_num_threads()}"


def start_bench(args: argparse.Namespace) -> torch.device:
    """The device and thread count the options ask for, announced in one line; shared by bench train. The
    ``--set`` overrides are checked first, so a bad one fails before any output."""
    for config in configs_of(args.config):
        bench_config(config, args.overrides).validate()
    device = resolve_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(machine_line(device))
    return device


def run(args: argparse.Namespace) -> int:
    device = start_bench(args)
    print(f"| config | parameters | precision | batch | steps | inference episodes/s | encode {args.batch} prompts (s) "
          f"| one step (s) | encode + {args.steps} steps (s) | known nodes at the end (mean) | peak memory (GiB) |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for config in configs_of(args.config):
        r = measure_inference(config, args.batch, args.steps, args.repeats, device, args.seed, args.overrides)
        print(f"| {config} | {r['parameters'] / 1e6:.1f} M | {r['precision']} | {r['batch']} | {r['steps']} "
              f"| {r['episodes_per_s']:.2f} | {r['encode_s']:.3f} | {r['step_s']:.3f} | {r['episode_s']:.3f} "
              f"| {r['nodes']:.1f} | {r['peak_gib']:.2f} |", flush=True)
    return 0
