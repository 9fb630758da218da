"""The continuous demo (VPN-CE): VPN-Synth from a world folder to DIR/report_ce.md, every stage a vpnav command.

Stages: the world (the discrete demo's, which gains the continuous files, or a new one), the waypoint predictor
(a short run of `vpnav train waypoints`, scored beside the geometric baseline), VPNet-CE `small` trained on the
topological maps of the better-scoring of the two, and val_unseen evaluations of the random walker, the oracle,
the topological map's teacher on the same waypoints, VPNet-CE with its waypoints and VPNet-CE with the true
ones (what the policy loses without the predictor's errors). Finished stages are skipped when the demo runs
again on the same folder (an evaluation while its scores are newer than the world and both checkpoints), and an
interrupted training goes on with --resume.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

from vpnav.errors import VpnavError
from vpnav.eval.metrics import PER_EPISODE_FILE, average_metrics
from vpnav.eval.metrics_ce import CE_METRICS, COLLISIONS
from vpnav.eval.waypoints import TRUTH_NOTE, waypoint_table
from vpnav.experiments.demo import (
    EVAL_JOBS,
    Command,
    Stages,
    commands_table,
    continued,
    up_to_date,
    write_markdown,
)
from vpnav.fileio import read_json

SPLIT = "val_unseen"


@dataclass(frozen=True)
class ContinuousDemoConfig:
    """The continuous demo's options: the world's size and seed (as the discrete demo's), the waypoint
    predictor's iterations, and VPNet-CE's recipe (iterations, route pretraining, behaviour cloning only)."""

    train_scenes: int = 60
    val_unseen_scenes: int = 10
    waypoint_iters: int = 300
    # The best VPNet-CE recipe of docs/results.md: 750 iterations of route pretraining on 64 prompts (the `small`
    # preset's until it moved to 1,500 of 32), then 900 of navigation, all in BC + DAgger (each step from the
    # preset's 100 to 300, 500, 700 and 900 raised SR), one learning rate for the prompt side and the rest.
    iters: int = 1650
    route_pretrain_iters: int = 750
    route_pretrain_batch: int = 64
    bc_only_iters: int = 750
    prompt_lr_in_navigation: float = 1.0
    view_size: int = 32  # pixels per side of the rendered views: 32 trains about 1.66 x faster than 64, at the same
    # SR (docs/results.md, "Towards a shorter CE demo")
    seed: int = 0
    # VPNet-CE trains in this many processes, a shard of each batch each (`vpnav train --processes`): its rollouts
    # are mostly Python, so two processes of one thread use two cores where one process uses about 1.2
    train_processes: int = min(2, os.cpu_count() or 1)
    train_overrides: tuple[str, ...] = ()  # more `--set KEY=VALUE` of VPNet-CE's training (tests: a tiny model)
    waypoint_samples: int | None = None  # positions per scene of the waypoint predictor's training and scoring
    # (None: the predictor's config's)
    eval_jobs: int = EVAL_JOBS  # evaluations run at a time, one torch thread each (as the discrete demo's)


def run_continuous_demo(out: Path, cfg: ContinuousDemoConfig, command: Command
                        ) -> tuple[Path, dict[str, dict]]:
    """Run every stage into `out` (skipping the finished ones); the report's path and every row's averages."""
    from vpnav.train.checkpoint import run_finished

    world, ce = out / "world", out / "ce"
    stages = Stages(command)
    start = time.perf_counter()
    manifest = world / "manifest.json"
    built = (manifest.exists() and read_json(manifest, "manifest").get("complete", False)
             and (world / f"R2R-CE_{SPLIT}.json.gz").exists())
    stages.run("build the world (continuous files)", ["synth", "build", "--out", str(world), "--seed", str(cfg.seed),
                                                      "--train-scenes", str(cfg.train_scenes),
                                                      "--val-unseen-scenes", str(cfg.val_unseen_scenes)],
               done=built)

    waypoint_run, waypoint_eval = ce / "waypoints", ce / "eval" / "waypoints"
    samples = [] if cfg.waypoint_samples is None else [str(cfg.waypoint_samples)]
    per_scene = [f"{key}={n}" for n in samples for key in ("train_per_scene", "val_per_scene")]
    stages.run("train the waypoint predictor", ["train", "waypoints", "--data", str(world), "--out",
                                                str(waypoint_run), "--iters", str(cfg.waypoint_iters),
                                                "--cache", str(ce / "waypoint_samples"),
                                                *(word for item in per_scene for word in ("--set", item))],
               done=(waypoint_run / "best.pt").exists())
    # Scored on views of the size navigation renders, so the choice between the two is made on what it will see.
    stages.run("score the waypoint predictors", ["eval", "waypoints", "--data", str(world), "--ckpt",
                                                 str(waypoint_run / "best.pt"), "--out", str(waypoint_eval),
                                                 "--view-size", str(cfg.view_size),
                                                 *(word for n in samples for word in ("--per-scene", n))],
               done=(waypoint_eval / "waypoints.json").exists())
    scored = read_json(waypoint_eval / "waypoints.json", "waypoint scores")["rows"]
    learned = next(name for name in scored if name.startswith("learned"))
    geometric = next(name for name in scored if name.startswith("geometric"))
    source = str(waypoint_run / "best.pt") if _f1(scored[learned]["all"]) >= _f1(scored[geometric]["all"]) \
        else "geometric"

    run_dir = ce / "vpnet"
    stages.run("train VPNet-CE small", ["train", "--setting", "ce", "--data", str(world), "--out", str(run_dir),
                                        "--waypoints", source, "--iters", str(cfg.iters),
                                        "--set", f"route_pretrain_iters={cfg.route_pretrain_iters}",
                                        "--set", f"route_pretrain_batch={cfg.route_pretrain_batch}",
                                        "--set", f"bc_only_iters={cfg.bc_only_iters}",
                                        "--set", f"prompt_lr_in_navigation={cfg.prompt_lr_in_navigation}",
                                        "--set", f"view_size={cfg.view_size}", "--processes", str(cfg.train_processes),
                                        *(word for item in cfg.train_overrides for word in ("--set", item)),
                                        *continued(run_dir)],
               done=run_finished(run_dir))
    compass = bool(read_json(run_dir / "config.json", "training config").get("compass"))
    # The teacher walks on the waypoints the policy trained on: those of the same source at the same view size.
    teacher = ["--waypoints", source, "--view-size", str(cfg.view_size)]
    runs = [("random", "-", []), ("oracle", "-", []), ("teacher", "-", teacher),
            ("vpnet", "predicted" if source != "geometric" else "geometric", ["--ckpt", str(run_dir / "best.pt")]),
            ("vpnet", "truth", ["--ckpt", str(run_dir / "best.pt"), "--waypoints", "truth"])]
    labels = [name if waypoints == "-" else f"{name}_{waypoints}" for name, waypoints, _ in runs]
    scores = {label: ce / "eval" / label / PER_EPISODE_FILE for label in labels}
    evaluations = [(f"evaluate {label} on {SPLIT}", ["eval", "--setting", "ce", "--data", str(world), "--split",
                                                     SPLIT, "--agent", name, "--out", str(scores[label].parent),
                                                     *extra, "--compass" if compass else "--no-compass"])
                   for label, (name, _, extra) in zip(labels, runs, strict=True)]
    # An evaluation is redone when the world, the waypoint predictor or VPNet-CE is newer than its scores.
    sources = [manifest, waypoint_run / "best.pt", run_dir / "best.pt"]
    done = [up_to_date(path, *sources) for path in scores.values()]
    stages.run_together(evaluations, cfg.eval_jobs, order=range(len(evaluations))[::-1], done=done)  # VPNet-CE's first
    rows = {label: average_metrics(read_json(path, "per-episode metrics"), CE_METRICS + (COLLISIONS,))
            for label, path in scores.items()}
    report = write_continuous_report(out, stages, rows, scored, run_dir, time.perf_counter() - start)
    return report, rows


def _f1(row: dict) -> float:
    precision, recall = row["precision"], row["recall"]
    return 0.0 if precision + recall == 0 else 2 * precision * recall / (precision + recall)


def write_continuous_report(out: Path, stages: Stages, rows: dict[str, dict], waypoints: dict[str, dict],
                            run_dir: Path, seconds: float) -> Path:
    """DIR/report_ce.md: the waypoint and navigation tables, the learning curves, trajectories and commands."""
    if not rows:
        raise VpnavError("the continuous demo has no evaluation to report")
    keys = CE_METRICS + (COLLISIONS,)
    lines = ["# vpnav continuous demo report (VPN-CE)", "",
             f"VPN-CE on VPN-Synth in {seconds / 60:.1f} minutes (stages skipped when already done).", "",
             "## Waypoints", "", *waypoint_table(waypoints), "", TRUTH_NOTE]
    lines += ["", f"## Navigation, {SPLIT}", "", "| agent | " + " | ".join(keys) + " | episodes |",
              "|---|" + "---:|" * (len(keys) + 1)]
    for label, avg in rows.items():
        lines.append(f"| {label} | " + " | ".join(f"{avg[k]:.2f}" for k in keys) + f" | {int(avg['episodes'])} |")
    lines += ["", "SR, OSR, SPL, nDTW, SDTW in percent, TL and NE in metres (NE geodesic on the occupancy grid), "
              "success within 3 m; collisions per episode. teacher: the training's teacher walked on the policy's "
              "waypoints (what imitation can reach); vpnet_truth: the policy on the true waypoints.", ""]
    if (run_dir / "curves.png").exists():
        shutil.copyfile(run_dir / "curves.png", out / "curves_ce.png")
        lines += ["## VPNet-CE learning curves", "", "![curves](curves_ce.png)", ""]
    lines += ["## Trajectories", "", f"Reference and metric paths on the floor maps, {SPLIT}:", ""]
    for label in rows:
        for picture in sorted((out / "ce" / "eval" / label / "trajectories").glob("*.png"))[:2]:
            lines.append(f"![{label} {picture.stem}]({picture.relative_to(out).as_posix()})")
    return write_markdown(out / "report_ce.md", lines + ["", *commands_table(stages)])
