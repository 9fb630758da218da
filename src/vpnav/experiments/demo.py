"""The demo: the whole pipeline on VPN-Synth, from an empty folder to DIR/report.md.

Stages: build the default world, render a panorama, build prompts, train VPNet `small`, evaluate the
baselines and VPNet on val_seen, val_unseen and test, and write a report with the metrics table, the learning
curves and trajectory pictures. Every stage is an ordinary vpnav command, so the report lists the commands
that reproduce it; finished stages are skipped when the demo is run again on the same folder (an evaluation
while its scores are newer than the world and the checkpoint), and an interrupted training goes on with --resume.
"""

from __future__ import annotations

import multiprocessing
import os
import shlex
import shutil
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from vpnav.errors import VpnavError
from vpnav.eval.metrics import PER_EPISODE_FILE
from vpnav.fileio import atomic_path, read_json

SPLITS = ("val_seen", "val_unseen", "test")  # best.pt is chosen on val_unseen: test is the held-out score
BASELINES = ("random", "follower", "oracle")
METRIC_KEYS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")
REPORT_PICTURES = {"val_unseen": 2}  # trajectory pictures per agent and split: the ones the report shows

EVAL_JOBS = 2  # evaluations run two at a time, one torch thread each: the follower's work is one thread's
Command = Callable[[list[str]], int]  # runs `vpnav ARGV` in-process, returns its exit status (vpnav.cli.main)


@dataclass(frozen=True)
class DemoConfig:
    """The demo's options: the world's size and seed, VPNet's iterations (None: the small config's), VPNet or not,
    and how many evaluations run at a time."""

    train_scenes: int = 60
    val_unseen_scenes: int = 10
    iters: int | None = None
    vpnet: bool = True
    seed: int = 0
    eval_jobs: int = EVAL_JOBS


class Stages:
    """Runs vpnav commands in-process, timing each and remembering the command line for the report."""

    def __init__(self, command: Command) -> None:
        self.command = command
        self.log: list[tuple[str, str, float | None]] = []  # seconds, None: done before

    def run(self, name: str, argv: list[str], done: bool = False) -> None:
        command = shlex.join(["vpnav", *argv])
        if done:
            self.log.append((name, command, None))
            return
        print(f"== {name}: {command}", flush=True)
        start = time.perf_counter()
        if self.command(argv) != 0:
            raise VpnavError(f"demo stage '{name}' failed (command: {command})")
        self.log.append((name, command, time.perf_counter() - start))

    def run_together(self, stages: Sequence[tuple[str, list[str]]], jobs: int, order: Sequence[int] | None = None,
                     done: Sequence[bool] | None = None) -> None:
        """Run independent stages ``jobs`` at a time, each in a fresh process with one torch thread (the command
        must be a module-level function), started in ``order`` (indices into ``stages``; default as given) and
        logged as given; a stage whose ``done`` is true is only logged, as ``run`` does."""
        finished = list(done) if done is not None else [False] * len(stages)
        if jobs <= 1:
            for (name, argv), skip in zip(stages, finished, strict=True):
                self.run(name, argv, done=skip)
            return
        with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_one_thread_worker) as pool:
            started = {k: pool.submit(_timed, self.command, stages[k][1]) for k in order or range(len(stages))
                       if not finished[k]}
            for k, (name, argv) in enumerate(stages):
                if finished[k]:
                    self.run(name, argv, done=True)
                    continue
                status, took = started[k].result()
                command = shlex.join(["vpnav", *argv])
                print(f"== {name} ({took:.0f} s): {command}", flush=True)
                if status != 0:
                    raise VpnavError(f"demo stage '{name}' failed (command: {command})")
                self.log.append((name, command, took))


def up_to_date(product: Path, *sources: Path) -> bool:
    """Make's rule: ``product`` exists and is no older than any of ``sources`` (each must exist)."""
    return product.exists() and all(product.stat().st_mtime >= source.stat().st_mtime for source in sources)


def continued(run_dir: Path) -> list[str]:
    """The `vpnav train` arguments that go on with the run in ``run_dir`` (``--resume`` once it has a last.pt): an
    interrupted demo continues its training exactly instead of taking the part-trained best.pt for the result."""
    return ["--resume"] if (run_dir / "last.pt").exists() else []


def _one_thread_worker() -> None:
    """Set up a process of ``Stages.run_together``: one torch thread, no progress bars (they would interleave)."""
    os.environ["TQDM_DISABLE"] = "1"
    import torch

    torch.set_num_threads(1)


def _timed(command: Command, argv: list[str]) -> tuple[int, float]:
    start = time.perf_counter()
    return command(argv), time.perf_counter() - start


def run_demo(out: Path, cfg: DemoConfig, command: Command) -> tuple[Path, dict[tuple[str, str], dict]]:
    """Run every stage into `out` (skipping the finished ones); returns the report's path and the average
    metrics of every (agent, split)."""
    from vpnav.train.checkpoint import run_finished
    from vpnav.world.graph import connectivity_path

    world, evals = out / "world", out / "eval"
    stages = Stages(command)
    start = time.perf_counter()

    manifest = world / "manifest.json"
    built = manifest.exists() and read_json(manifest, "manifest").get("complete", False)
    stages.run("build the world", ["synth", "build", "--out", str(world), "--seed", str(cfg.seed),
                                   "--train-scenes", str(cfg.train_scenes),
                                   "--val-unseen-scenes", str(cfg.val_unseen_scenes), "--no-continuous"],
               done=built)
    scans = read_json(manifest, "manifest")["scenes"]
    scan = scans["val_unseen"][0]
    viewpoint = read_json(connectivity_path(world / "connectivity", scan), "graph")[0]["image_id"]
    stages.run("render a panorama", ["render", "--data", str(world), "--scan", scan, "--viewpoint", viewpoint,
                                     "--out", str(out / "panorama.png")])
    for split in SPLITS:
        stages.run(f"prompts of {split}", ["prompts", "build", "--data", str(world), "--split", split],
                   done=(world / "prompts" / "e_224" / split / "index.json").exists())
    first = read_json(world / "R2R_val_unseen.json", "episodes")[0]["path_id"]
    stages.run("show one prompt", ["prompts", "show", "--data", str(world), "--split", "val_unseen",
                                   "--episode", str(first), "--out", str(out / "prompt.png")])

    agents: list[tuple[str, list[str]]] = [(name, []) for name in BASELINES]
    run_dir = out / "vpnet"
    if cfg.vpnet:
        train = ["train", "--data", str(world), "--config", "small", "--out", str(run_dir)]
        if cfg.iters:  # the preset's phases scale with it
            train += ["--iters", str(cfg.iters)]
        stages.run("train VPNet small", train + continued(run_dir), done=run_finished(run_dir))
        agents.append(("vpnet", ["--ckpt", str(run_dir / "best.pt")]))
    # Every agent gets what VPNet was trained with: the compass when its config has it.
    compass = cfg.vpnet and bool(read_json(run_dir / "config.json", "training config").get("compass"))

    outputs = {(name, split): evals / f"{name}_{split}" for name, _ in agents for split in SPLITS}
    evaluations = [(f"evaluate {name} on {split}", ["eval", "--data", str(world), "--split", split, "--agent", name,
                                                    "--out", str(outputs[name, split]), *extra,
                                                    "--compass" if compass else "--no-compass",
                                                    "--pictures", str(REPORT_PICTURES.get(split, 0))])
                   for name, extra in agents for split in SPLITS]
    # An evaluation is redone when the world or VPNet's checkpoint is newer than its scores.
    sources = [manifest, *([run_dir / "best.pt"] if cfg.vpnet else [])]
    done = [up_to_date(folder / PER_EPISODE_FILE, *sources) for folder in outputs.values()]
    # VPNet's evaluations, the longest, start first
    stages.run_together(evaluations, cfg.eval_jobs, order=range(len(evaluations))[::-1], done=done)
    results = {key: _averages(folder) for key, folder in outputs.items()}
    report = write_report(out, stages, results, run_dir if cfg.vpnet else None, time.perf_counter() - start,
                          compass)
    return report, results


def _averages(eval_dir: Path) -> dict:
    rows = read_json(eval_dir / PER_EPISODE_FILE, "per-episode metrics")
    from vpnav.eval.metrics import average_metrics, reading_averages

    return {**average_metrics(rows), **reading_averages(rows)}


def write_report(out: Path, stages: Stages, results: dict, run_dir: Path | None, seconds: float,
                 compass: bool = False) -> Path:
    """DIR/report.md: the metrics table, pictures and the commands that made them."""
    lines = ["# vpnav demo report", "",
             f"Whole pipeline on VPN-Synth in {seconds / 60:.1f} minutes (stages skipped when already done).", "",
             "## Results", "",
             "| agent | split | " + " | ".join(METRIC_KEYS) + " | episodes |",
             "|---|---|" + "---|" * (len(METRIC_KEYS) + 1)]
    for (name, split), avg in results.items():
        cells = " | ".join(f"{avg[k]:.2f}" for k in METRIC_KEYS)
        lines.append(f"| {name} | {split} | {cells} | {int(avg['episodes'])} |")
    lines += ["", "SR, OSR, SPL, nDTW, SDTW, CLS in percent; TL and NE in metres; success within 3 m. VPNet's "
              "best.pt is the checkpoint of the best val_unseen SPL during training, so test (scenes no split "
              "above has) is its held-out score. Every agent "
              + ("had the compass (its absolute heading), as VPNet `small` trains with it." if compass
                 else "ran without the compass (headings relative to its start)."), ""]
    reading = [(name, split, avg) for (name, split), avg in results.items() if "route_read" in avg]
    if reading:
        lines += ["## Route reading", "", "How much of the drawn route the agent's route reader decodes right (a "
                  "move: its kind, and an arrow's direction within 22.5 degrees), and SR on the routes read wholly "
                  "right and on the others:", "",
                  "| agent | split | routes read wholly right | moves read right | SR read right | SR misread |",
                  "|---|---|---:|---:|---:|---:|"]
        lines += [f"| {name} | {split} | {avg['route_read']:.2f} | {avg['route_moves_read']:.2f} | "
                  f"{avg['SR_read']:.2f} | {avg['SR_misread']:.2f} |" for name, split, avg in reading]
        lines.append("")
    lines += ["## What the agent sees", "", "A 36-view panorama (rows: +30, 0, -30 degrees elevation):", "",
              "![panorama](panorama.png)", "", "A visual prompt (the route drawn on the floor map):", "",
              "![prompt](prompt.png)", ""]
    if run_dir is not None and (run_dir / "curves.png").exists():
        shutil.copyfile(run_dir / "curves.png", out / "curves.png")
        lines += ["## VPNet learning curves", "", "![curves](curves.png)", ""]
    lines += ["## Trajectories", "", "Reference and predicted paths on the floor map, val_unseen:", ""]
    for name in dict.fromkeys(n for n, _ in results):
        pictures = sorted((out / "eval" / f"{name}_val_unseen" / "trajectories").glob("*.png"))
        for picture in pictures[:REPORT_PICTURES["val_unseen"]]:
            lines.append(f"![{name} {picture.stem}]({picture.relative_to(out).as_posix()})")
    return write_markdown(out / "report.md", lines + ["", *commands_table(stages)])


def commands_table(stages: Stages) -> list[str]:
    """A report's "Commands" section: every stage, its seconds ("done before" when skipped) and its command."""
    lines = ["## Commands", "", "| stage | seconds | command |", "|---|---|---|"]
    return lines + [f"| {name} | {'done before' if took is None else f'{took:.0f}'} | `{command}` |"
                    for name, command, took in stages.log]


def write_markdown(path: Path, lines: list[str]) -> Path:
    """Write a report's lines to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    return path
