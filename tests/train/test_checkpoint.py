"""Checkpoints: a round trip, and clear refusals of missing, truncated, foreign and mismatched files."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from vpnav.errors import VpnavError
from vpnav.models.vpnet import VPNet
from vpnav.models.vpnet_policy import VPNetPolicy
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


def test_refuses_missing_truncated_and_foreign_files(saved, tmp_path):
    path, _, _ = saved
    with pytest.raises(VpnavError, match="checkpoint not found"):
        load_checkpoint(tmp_path / "nothing.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(VpnavError, match="cannot be read"):
        load_checkpoint(truncated)
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint at all")
    with pytest.raises(VpnavError, match="cannot be read"):
        load_model(text)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, foreign)
    with pytest.raises(VpnavError, match="is not a vpnav VPNet checkpoint"):
        load_checkpoint(foreign)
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


def test_checkpoints_written_before_model_kind_load_as_vpnet(saved, tmp_path):
    path, cfg, model = saved
    config = cfg.to_dict()
    del config["model"]["kind"]  # as every checkpoint before the policy registry
    old = save_checkpoint(tmp_path / "old.pt", {"config": config, "model": model.state_dict(), "iteration": 7})
    loaded = load_model(old)
    assert type(loaded) is VPNetPolicy and loaded.cfg.kind == "vpnet"
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), loaded.state_dict().values(),
                                                 strict=True))
