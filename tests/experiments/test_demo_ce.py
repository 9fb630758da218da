"""The continuous demo runs every stage on a tiny world and reports the waypoint and navigation tables."""

from __future__ import annotations

import os
import shutil

import torch

from vpnav.cli import main
from vpnav.experiments.demo import continued
from vpnav.experiments.demo_ce import ContinuousDemoConfig, run_continuous_demo
from vpnav.experiments.synth import SynthConfig, build_synth
from vpnav.fileio import read_json
from vpnav.train.checkpoint import load_checkpoint, run_finished
from vpnav.train.config import TrainConfig
from vpnav.train.loop import train

WORLD = dict(seed=5, train_scenes=1, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=0, view_size=16,
             episodes_per_scene={"train": 3, "val_seen": 1, "val_unseen": 4, "aug_in": 2})
TINY = ("model.hidden=32", "model.n_heads=2", "model.image_size=32", "model.prompt_layers=1", "model.pano_layers=1",
        "model.graph_layers=1", "model.local_layers=1", "batch_size=2", "val_episodes=2", "route_pretrain_batch=4")


def test_the_continuous_demo_writes_its_report(tmp_path):
    build_synth(tmp_path / "world", SynthConfig(**WORLD), workers=1)  # the discrete demo's world, reused
    cfg = ContinuousDemoConfig(waypoint_iters=2, iters=3, route_pretrain_iters=1, bc_only_iters=2,
                               train_overrides=TINY + ("aug_in_ratio=0",), waypoint_samples=8)
    report, rows = run_continuous_demo(tmp_path, cfg, command=main)
    text = report.read_text()
    assert set(rows) == {"random", "oracle", "teacher", "vpnet_geometric", "vpnet_truth"} or \
        set(rows) == {"random", "oracle", "teacher", "vpnet_predicted", "vpnet_truth"}
    assert rows["oracle"]["SR"] == 100.0 and all(row["episodes"] == 4 for row in rows.values())
    assert "## Waypoints" in text and "geometric baseline" in text and "vpnet_truth" in text
    assert "vpnav train --setting ce" in text and (tmp_path / "curves_ce.png").exists()
    assert "--set view_size=32" in text  # VPNet-CE trains and runs on 32-pixel views, and so does its teacher
    assert f"--processes {cfg.train_processes}" in text  # two ranks on a machine of two cores or more
    assert "--view-size 32" in next(line for line in text.splitlines() if line.startswith("| evaluate teacher"))
    assert "--view-size 32" in next(line for line in text.splitlines() if line.startswith("| score the waypoint"))
    assert "| build the world (continuous files) | done before |" in text  # the world was there: reused

    again, rows_again = run_continuous_demo(tmp_path, cfg, command=main)  # everything done: only the report
    assert rows_again == rows
    assert all(f"| evaluate {label} on val_unseen | done before |" in again.read_text() for label in rows)
    best = tmp_path / "ce" / "vpnet" / "best.pt"
    os.utime(best)  # now: a checkpoint newer than the scores, evaluated again
    text = run_continuous_demo(tmp_path, cfg, command=main)[0].read_text()
    assert "| evaluate random on val_unseen | done before |" not in text
    assert "| train VPNet-CE small | done before |" in text

    # A demo interrupted after its training's first iteration goes on with that run (not with its best.pt).
    run = tmp_path / "ce" / "vpnet"
    saved = TrainConfig.from_dict(read_json(run / "config.json", "config"))
    shutil.rmtree(run)
    threads = torch.get_num_threads()
    try:
        train(saved, tmp_path / "world", run, stop_after=1, progress=False)
    finally:
        torch.set_num_threads(threads)
    assert not run_finished(run) and continued(run) == ["--resume"]
    text = run_continuous_demo(tmp_path, cfg, command=main)[0].read_text()
    line = next(line for line in text.splitlines() if line.startswith("| train VPNet-CE small"))
    assert "| done before |" not in line and "--resume" in line
    assert load_checkpoint(run / "last.pt")["iteration"] == cfg.iters
    assert run_finished(run) and not run_finished(run, iters=cfg.iters + 1)
