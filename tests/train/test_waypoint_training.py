"""The waypoint trainer: a tiny run that resumes exactly, and checkpoints of another kind refused in one line."""

from __future__ import annotations

import pytest
import torch

from tests.eval.waypoint_world import build_world
from vpnav.cli import main
from vpnav.errors import VpnavError
from vpnav.train.checkpoint import save_checkpoint
from vpnav.train.config import apply_overrides
from vpnav.train.waypoints import load_waypoint_checkpoint, preset, train_waypoints


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("wp_world"))


def tiny(*overrides: str):
    return apply_overrides(preset("small"), ["model.hidden=16", "model.heads=2", "model.channels=4",
                                             "model.view_size=16", "model.layers=1", "render_size=32",
                                             "train_per_scene=8", "val_per_scene=4", "batch_size=4",
                                             "warmup_iters=2", "iters=6", "ckpt_every=3", "val_every=3",
                                             "log_every=2", *overrides])


def test_a_tiny_run_resumes_exactly(world, tmp_path):
    cache = tmp_path / "cache"
    whole = train_waypoints(tiny(), world, tmp_path / "whole", cache=cache, progress=False)
    first = train_waypoints(tiny(), world, tmp_path / "parts", cache=cache, stop_after=3, progress=False)
    assert first.iteration == 3
    with pytest.raises(VpnavError, match="already holds a run"):
        train_waypoints(tiny(), world, tmp_path / "parts", cache=cache, progress=False)
    second = train_waypoints(tiny(), world, tmp_path / "parts", resume=True, cache=cache, progress=False)
    assert first.losses + second.losses == whole.losses
    for a, b in zip(whole.model.parameters(), second.model.parameters(), strict=True):
        assert torch.equal(a, b)
    timeless = [[{k: v for k, v in row.items() if k != "elapsed_s"} for row in run.history] for run in (whole, second)]
    assert timeless[0] == timeless[1] and (tmp_path / "parts" / "best.pt").is_file()
    assert load_waypoint_checkpoint(tmp_path / "parts" / "last.pt")["iteration"] == 6


def test_the_commands_refuse_a_checkpoint_of_another_kind(world, tmp_path, capsys):
    vpnet = tmp_path / "vpnet.pt"
    save_checkpoint(vpnet, {"config": {}, "model": {}, "iteration": 0})
    code = main(["eval", "waypoints", "--data", str(world), "--ckpt", str(vpnet), "--out", str(tmp_path / "e")])
    assert code == 2
    assert capsys.readouterr().err.strip() == (f"vpnav eval: error: {vpnet} is not a vpnav waypoint predictor "
                                               f"checkpoint (it is a VPNet checkpoint)")
    train_waypoints(tiny("iters=1"), world, tmp_path / "run", cache=tmp_path / "cache", progress=False)
    code = main(["eval", "--agent", "vpnet", "--data", str(world), "--split", "val_unseen",
                 "--ckpt", str(tmp_path / "run" / "last.pt"), "--out", str(tmp_path / "e2")])
    assert code == 2
    assert capsys.readouterr().err.strip().endswith("is not a vpnav VPNet checkpoint (it is a waypoint predictor "
                                                    "checkpoint)")
