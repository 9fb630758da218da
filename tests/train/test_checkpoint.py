"""Checkpoints: a round trip, and clear refusals of missing, truncated, foreign and mismatched files."""

from __future__ import annotations

import fractions
import zipfile
from dataclasses import replace

import numpy as np
import pytest
import torch

from vpnav.cli import main
from vpnav.errors import VpnavError
from vpnav.models.vpnet import VPNet
from vpnav.train.checkpoint import check_config, load_checkpoint, load_model, load_weights, save_checkpoint
from vpnav.train.config import apply_overrides, preset

TINY_MODEL = ["model.hidden=32", "model.n_heads=2", "model.image_size=32", "model.prompt_layers=1",
              "model.pano_layers=1", "model.graph_layers=1", "model.local_layers=1", "model.view_feature_dim=8"]


@pytest.fixture
def saved(tmp_path):
    cfg = apply_overrides(preset("small"), TINY_MODEL)
    model = VPNet(cfg.model, seed=1)
    path = save_checkpoint(tmp_path / "run" / "best.pt", {"config": cfg.to_dict(), "model": model.state_dict(),
                                                          "iteration": 7})
    return path, cfg, model


def test_round_trip(saved):
    path, cfg, model = saved
    state = load_checkpoint(path)
    assert state["iteration"] == 7 and state["config"] == cfg
    loaded = load_model(path)
    assert not loaded.training
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    assert [p.name for p in path.parent.iterdir()] == ["best.pt"]  # no temporary file left behind


NOT_CHECKPOINTS = {
    "text.pt": b"not a checkpoint at all",
    "csv.pt": b"step,loss\n1,2\n",  # torch.load: IndexError (pop from empty list)
    "hello.pt": b"hello text\n",  # torch.load: KeyError
    "random.pt": np.random.default_rng(0).bytes(5000),  # torch.load: "Re-running with weights_only=False ..."
}


def test_refuses_missing_truncated_and_foreign_files(saved, tmp_path):
    path, _, _ = saved
    with pytest.raises(VpnavError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "nothing.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(VpnavError, match=r"truncated.pt is not a vpnav VPNet checkpoint \(not a torch file"):
        load_checkpoint(truncated)
    for name, content in NOT_CHECKPOINTS.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(VpnavError, match=rf"{name} is not a vpnav VPNet checkpoint \(not a torch file"):
            load_model(tmp_path / name)
    torch.save({"ratio": fractions.Fraction(1, 3)}, tmp_path / "objects.pt")  # weights_only refuses to build it
    with zipfile.ZipFile(tmp_path / "archive.pt", "w") as archive:
        archive.writestr("notes.txt", "a zip archive, not a torch file")
    for name in ("objects.pt", "archive.pt"):
        with pytest.raises(VpnavError, match=rf"{name} is not a vpnav VPNet checkpoint \(a damaged torch file") as e:
            load_checkpoint(tmp_path / name)
        assert "weights_only" not in str(e.value)
    for name, content in (("foreign.pt", {"state_dict": {"w": torch.zeros(2)}}), ("plain.pt", {"a": 1}),
                          ("tensor.pt", torch.zeros(2))):
        torch.save(content, tmp_path / name)
        with pytest.raises(VpnavError, match=rf"{name} is not a vpnav VPNet checkpoint \(a torch file without"):
            load_checkpoint(tmp_path / name)
    old = tmp_path / "old.pt"
    torch.save({"format": "vpnav-vpnet-checkpoint", "version": 0}, old)
    with pytest.raises(VpnavError, match="version 0"):
        load_checkpoint(old)
    partial = tmp_path / "partial.pt"
    save_checkpoint(partial, {"iteration": 1})
    with pytest.raises(VpnavError, match="lacks config, model"):
        load_checkpoint(partial)
    bad_config = tmp_path / "bad_config.pt"
    save_checkpoint(bad_config, {"config": {"lr": 1.0}, "model": {}, "iteration": 1})
    with pytest.raises(VpnavError, match="not a vpnav training config"):
        load_checkpoint(bad_config)


def test_commands_refuse_a_file_that_is_no_checkpoint_in_one_line(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    for content in NOT_CHECKPOINTS.values():
        (run / "last.pt").write_bytes(content)
        for command in (["train", "--data", str(tmp_path), "--out", str(run), "--resume"],
                        ["eval", "--agent", "vpnet", "--ckpt", str(run / "last.pt"), "--out", str(tmp_path / "e")]):
            assert main(command) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert err == [f"vpnav {command[0]}: error: {run / 'last.pt'} is not a vpnav VPNet checkpoint (not a "
                           f"torch file, or a truncated one)"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]


def test_refuses_mismatched_models_and_configs(saved, tmp_path):
    path, cfg, model = saved
    state = load_checkpoint(path)
    wider = VPNet(replace(cfg.model, hidden=64, n_heads=4))
    with pytest.raises(VpnavError, match=r"another config \(differs in model.hidden, model.n_heads\)"):
        load_weights(wider, state, path)
    broken = dict(model.state_dict())
    broken.pop("stop_node")
    save_checkpoint(tmp_path / "broken.pt", {"config": cfg.to_dict(), "model": broken, "iteration": 1})
    with pytest.raises(VpnavError, match="weights do not fit"):
        load_model(tmp_path / "broken.pt")
    with pytest.raises(VpnavError, match=r"another config \(differs in lr\)"):
        check_config(state, replace(cfg, lr=1.0), path)
    check_config(state, replace(cfg, iters=5), path, may_differ=("iters",))
