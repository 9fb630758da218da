"""`vpnav bench train`: VPNet training episodes per second (small and paper), peak memory, matmul fraction.

The synthetic world of `vpnav bench infer` (a 6 x 7 viewpoint grid, random features and prompts, episodes of
``--steps`` viewpoints) feeds the real training iteration of ``vpnav.train.loop``: a BC rollout and a DAgger
rollout of every episode (lambda 0.5, at most ``--steps`` steps each), the backward pass and an AdamW step.
Training episodes per second = batch / iteration time. A preset with a route reader also times one
route-pretraining iteration (``route_pretrain_batch`` prompts, the reader's loss only, backward and AdamW step).

The fraction of the machine is the iteration's floating-point rate against a large matmul measured in the same
run (same threads, same device) in the precision the preset trains in: fp32, or bf16 where the preset enables
autocast and bf16 is fast (GPUs, CPUs with AMX; see vpnav.models.precision.bf16_is_fast); the fp32 rate is always
printed too. The iteration's FLOPs are counted with torch.utils.flop_counter (matmuls, convolutions and
attention, forward and backward).

For `paper` the comparison with the official model follows. Its reference figures (issue 18) were measured with
the unmodified official model (random weights, batch 10, 7 steps, 2 threads, fp32) on an AMD EPYC without
AVX-512 or AMX whose fp32 matmul rate was 82.9 GFLOP/s: 5.84 s to encode 10 single-floor prompts, 1.34 s per
step, 15.2 s for encoding plus 7 steps without gradients, 50.4 s and 7.50 GiB for one behaviour-cloning
iteration. Times scale with the machine, so each reference time is scaled by the ratio of that machine's fp32
matmul rate to this one's, measured in the same run; memory is compared as it is. Targets: inference at most
0.5 x, a BC iteration at most 0.6 x, its peak memory at most 0.6 x.
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, TypedDict

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from vpnav.bench.infer import (
    GIB,
    PeakMemory,
    SyntheticWorld,
    autocast,
    bench_config,
    bench_model,
    best_time,
    configs_of,
    measure_inference,
    start_bench,
    uses_bf16,
)
from vpnav.bench.infer import add_arguments as add_inference_arguments
from vpnav.train.loop import Batch, RolloutLoss, make_optimizer

REFERENCE = {"encode_s": 5.84, "step_s": 1.34, "episode_s": 15.2, "bc_iteration_s": 50.4, "bc_peak_gib": 7.50}
REFERENCE_FP32_GFLOPS = 82.9  # the fp32 matmul rate of the machine the reference figures come from
TARGETS = {"episode_s": 0.5, "bc_iteration_s": 0.6, "bc_peak_gib": 0.6}  # the rest is shown without a target
SCALED = ("encode_s", "step_s", "episode_s", "bc_iteration_s")  # times; memory does not scale with the machine


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_inference_arguments(parser)
    parser.add_argument("--matmul", type=int, default=2048, help="side of the reference matmul (default 2048)")
    parser.add_argument("--profile", type=int, default=0, metavar="ROWS",
                        help="also profile one training iteration and, for a preset with a route reader, one "
                             "route-pretraining iteration (torch.profiler), printing their ROWS costliest operators "
                             "by self time")


def matmul_flops_per_s(device: torch.device, side: int = 2048, repeats: int = 5,
                       dtype: torch.dtype = torch.float32) -> float:
    """Floating-point operations per second of a (side x side) @ (side x side) matmul in ``dtype``."""
    generator = torch.Generator().manual_seed(0)
    a = torch.randn(side, side, generator=generator).to(device, dtype)
    b = torch.randn(side, side, generator=generator).to(device, dtype)
    seconds = best_time(lambda: a @ b, repeats, device)
    return 2.0 * side**3 / seconds


class TrainingNumbers(TypedDict):
    """What `measure_training` measures of one preset (times in seconds; NaN route pretraining without a reader)."""

    config: str
    parameters: int
    precision: Literal["bf16", "fp32"]
    batch: int
    steps: int
    episodes_per_s: float
    iteration_s: float
    peak_gib: float
    gflop: float
    gflops_per_s: float
    fp32_matmul_gflops_per_s: float
    matmul_gflops_per_s: float
    fraction: float
    bc_iteration_s: float
    bc_peak_gib: float
    route_pretrain_iteration_s: float
    profile: list[str]  # the markdown table of profile_table (empty unless asked for)
    route_pretrain_profile: list[str]  # the same of a route-pretraining iteration (empty without a reader)


def profile_table(work: Callable[[], None], device: torch.device, rows: int) -> list[str]:
    """A markdown table of the ``rows`` operators with the most self time in one call of ``work`` (torch.profiler;
    CPU time, and CUDA time on a GPU), with their share of the whole and their call counts."""
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device.type == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=activities) as profiler:
        work()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    events = profiler.key_averages()
    attribute = "self_device_time_total" if device.type == "cuda" else "self_cpu_time_total"
    total = sum(getattr(e, attribute) for e in events) or 1.0
    lines = [f"| operator | self {'GPU' if device.type == 'cuda' else 'CPU'} time (ms) | share | calls |",
             "|---|---:|---:|---:|"]
    for event in sorted(events, key=lambda e: getattr(e, attribute), reverse=True)[:rows]:
        share = getattr(event, attribute) / total
        lines.append(f"| `{event.key}` | {getattr(event, attribute) / 1e3:.1f} | {100 * share:.1f} % | {event.count} |")
    return lines


def measure_training(config: str, batch: int, steps: int, repeats: int, device: torch.device, seed: int = 0,
                     matmul_side: int = 2048, overrides: Sequence[str] = (), profile_rows: int = 0
                     ) -> TrainingNumbers:
    """Training numbers of one preset (see the module docstring)."""
    cfg = bench_config(config, overrides)
    model = bench_model(cfg, device, seed).train()
    world = SyntheticWorld(model.cfg.view_feature_dim, model.cfg.image_size, seed)
    loss_module = RolloutLoss(model, world.env(max_steps=steps), cfg.branch_loss_weight, route_jitter=cfg.route_jitter)
    optimizer, _ = make_optimizer(model, cfg)
    episodes = world.episodes(batch, steps)
    generator = torch.Generator().manual_seed(seed)

    def iteration(bc_weight: float) -> None:  # as vpnav.train.loop.train runs one
        optimizer.zero_grad(set_to_none=True)
        with autocast(cfg, device):
            loss = loss_module(Batch.clean(episodes), bc_weight, generator)["loss"]
        loss.backward()
        optimizer.step()

    with PeakMemory(device) as bc_memory:
        bc_s = best_time(lambda: iteration(1.0), repeats, device)
    with PeakMemory(device) as memory:
        iteration_s = best_time(lambda: iteration(cfg.bc_weight), repeats, device)
    counter = FlopCounterMode(display=False)
    with counter:
        iteration(cfg.bc_weight)
    flops = float(counter.get_total_flops())
    pretrain_s, pretrain_profile = math.nan, []
    if model.route_reader is not None:
        prompts = Batch.clean(world.episodes(cfg.route_pretrain_batch, steps))

        def pretrain_iteration() -> None:
            optimizer.zero_grad(set_to_none=True)
            with autocast(cfg, device):
                loss = loss_module(prompts, 1.0, generator, prompts_only=True)["loss"]
            loss.backward()
            optimizer.step()

        pretrain_s = best_time(pretrain_iteration, repeats, device)
        if profile_rows:
            pretrain_profile = profile_table(pretrain_iteration, device, profile_rows)
    bf16 = uses_bf16(cfg, device)
    fp32_rate = matmul_flops_per_s(device, matmul_side)
    peak_rate = matmul_flops_per_s(device, matmul_side, dtype=torch.bfloat16) if bf16 else fp32_rate
    return {"config": config, "parameters": model.num_parameters(), "precision": "bf16" if bf16 else "fp32",
            "batch": batch, "steps": steps, "episodes_per_s": batch / iteration_s, "iteration_s": iteration_s,
            "peak_gib": memory.peak_bytes / GIB, "gflop": flops / 1e9, "gflops_per_s": flops / iteration_s / 1e9,
            "fp32_matmul_gflops_per_s": fp32_rate / 1e9, "matmul_gflops_per_s": peak_rate / 1e9,
            "fraction": flops / iteration_s / peak_rate, "bc_iteration_s": bc_s,
            "bc_peak_gib": bc_memory.peak_bytes / GIB, "route_pretrain_iteration_s": pretrain_s,
            "profile": profile_table(lambda: iteration(cfg.bc_weight), device, profile_rows) if profile_rows else [],
            "route_pretrain_profile": pretrain_profile}


def _seconds(value: float) -> str:
    return "-" if math.isnan(value) else f"{value:.3f}"


def _verdict(value: float, reference: float, share: float | None) -> str:
    if share is None:
        return f"{value / reference:.2f} x"
    return f"{value / reference:.2f} x ({'meets' if value <= share * reference else 'misses'} the {share} x target)"


def official_comparison(training: Mapping[str, Any], inference: Mapping[str, Any], batch: int, steps: int
                        ) -> list[str]:
    """The table against the official model's figures, its times scaled to this machine's fp32 matmul rate."""
    scale = REFERENCE_FP32_GFLOPS / training["fp32_matmul_gflops_per_s"]
    lines = [f"Against the official model (issue 18): its times measured on a machine of {REFERENCE_FP32_GFLOPS} fp32 "
             f"matmul GFLOP/s, scaled here by {REFERENCE_FP32_GFLOPS} / {training['fp32_matmul_gflops_per_s']:.1f} = "
             f"{scale:.3f} (this machine's rate, same run); memory unscaled. Batch {batch}, steps {steps}, "
             f"{training['precision']}:",
             "| quantity | here | official, scaled | here / official |", "|---|---:|---:|---|"]
    rows = [(f"encode {batch} single-floor prompts (s)", inference["encode_s"], "encode_s"),
            ("one navigation step, no gradients (s)", inference["step_s"], "step_s"),
            (f"prompt encoding + {steps} steps, no gradients (s)", inference["episode_s"], "episode_s"),
            ("one behaviour-cloning iteration (s)", training["bc_iteration_s"], "bc_iteration_s"),
            ("peak memory of a BC iteration (GiB)", training["bc_peak_gib"], "bc_peak_gib")]
    for label, value, key in rows:
        reference = REFERENCE[key] * (scale if key in SCALED else 1.0)
        lines.append(f"| {label} | {value:.3f} | {reference:.3f} | {_verdict(value, reference, TARGETS.get(key))} |")
    return lines


def run(args: argparse.Namespace) -> int:
    device = start_bench(args)
    started = time.perf_counter()
    results = []
    print("| config | parameters | precision | batch | steps | training episodes/s | iteration (s) "
          "| peak memory (GiB) | GFLOP / iteration | GFLOP/s | fp32 matmul GFLOP/s | matmul GFLOP/s in its precision "
          "| fraction of that | route-pretraining iteration (s) |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for config in configs_of(args.config):
        t = measure_training(config, args.batch, args.steps, args.repeats, device, args.seed, args.matmul,
                             args.overrides, args.profile)
        i = measure_inference(config, args.batch, args.steps, args.repeats, device, args.seed, args.overrides)
        results.append((t, i))
        print(f"| {config} | {t['parameters'] / 1e6:.1f} M | {t['precision']} | {t['batch']} | {t['steps']} "
              f"| {t['episodes_per_s']:.2f} | {t['iteration_s']:.3f} | {t['peak_gib']:.2f} | {t['gflop']:.1f} "
              f"| {t['gflops_per_s']:.1f} | {t['fp32_matmul_gflops_per_s']:.1f} | {t['matmul_gflops_per_s']:.1f} "
              f"| {100 * t['fraction']:.1f} % | {_seconds(t['route_pretrain_iteration_s'])} |", flush=True)
    print()
    for t, _ in results:
        if t["profile"]:
            print(f"Profile of one {t['config']} training iteration (BC + DAgger, batch {t['batch']}):",
                  *t["profile"], "", sep="\n")
        if t["route_pretrain_profile"]:
            print(f"Profile of one {t['config']} route-pretraining iteration:", *t["route_pretrain_profile"], "",
                  sep="\n")
    for t, i in results:
        if t["config"] == "paper":
            print("\n".join(official_comparison(t, i, args.batch, args.steps)))
    print(f"\n(benchmark took {time.perf_counter() - started:.0f} s; {np.__name__} {np.__version__}, "
          f"torch {torch.__version__})")
    return 0
