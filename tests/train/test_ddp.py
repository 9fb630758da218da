"""Two-process DistributedDataParallel training on CPU (gloo): ranks stay in sync and match one process."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from vpnav.experiments.synth import SynthConfig, build_synth
from vpnav.train.checkpoint import load_checkpoint
from vpnav.train.config import TrainConfig, apply_overrides, preset
from vpnav.train.loop import train
from vpnav.train.processes import run_processes

WORLD = dict(seed=4, train_scenes=1, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=0, view_size=16,
             episodes_per_scene={"train": 8, "val_seen": 0, "val_unseen": 2, "test": 0, "aug_in": 0, "aug_out": 0})
# Behaviour cloning only and no dropout: the rollouts do not depend on any rank's random draws, so two ranks
# with half a batch each must take the same steps as one process with the whole batch.
CONFIG = ["model.hidden=32", "model.n_heads=2", "model.image_size=32", "model.prompt_layers=1", "model.pano_layers=1",
          "model.graph_layers=1", "model.local_layers=1", "model.dropout=0", "bc_weight=1", "batch_size=4", "iters=3",
          "val_every=3", "val_episodes=2", "ckpt_every=3", "log_every=1", "lr=1e-3", "warmup_iters=0",
          "model.route_tokens=2", "model.prompt_stem=conv", "route_pretrain_iters=1", "route_pretrain_batch=4",
          "route_jitter=0", "aug_in_ratio=0"]
# Iteration 1 is route pretraining (prompts only, through the same DDP module), 2 and 3 roll out. No jitter of
# the route reader's points: each rank would draw its own.


def _worker(config: dict, data: str, out: str, resume: bool = False, stop_after: int | None = None) -> None:
    result = train(TrainConfig.from_dict(config), data, out, resume=resume, device="cpu", progress=False,
                   stop_after=stop_after)
    torch.save({name: p.detach() for name, p in result.model.named_parameters()}, Path(out) / f"rank{result.rank}.pt")
    dist.destroy_process_group()


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp") / "world"
    build_synth(out, SynthConfig(**WORLD), workers=1)
    return out


def test_two_ranks_stay_in_sync_and_match_one_process(world, tmp_path):
    cfg = apply_overrides(preset("small"), CONFIG)
    out = tmp_path / "ddp"
    run_processes(_worker, (cfg.to_dict(), str(world), str(out)), 2)
    ranks = [torch.load(out / f"rank{r}.pt") for r in range(2)]
    for name, value in ranks[0].items():
        assert torch.equal(value, ranks[1][name]), name
    # Rank 0 wrote the run folder.
    assert {p.name for p in out.iterdir()} >= {"config.json", "log.csv", "curves.png", "last.pt", "best.pt"}
    assert load_checkpoint(out / "last.pt")["iteration"] == 3

    threads = torch.get_num_threads()
    try:
        train(cfg, world, tmp_path / "single", device="cpu", progress=False)
    finally:
        torch.set_num_threads(threads)
    # The first update sees the same batch and weights: the loss (the mean of the ranks' shard losses) agrees.
    rows = [load_checkpoint(run / "last.pt")["history"] for run in (out, tmp_path / "single")]
    assert rows[0][0]["loss"] == pytest.approx(rows[1][0]["loss"], rel=1e-5)
    # ... and so do the later ones, after updates of the same averaged gradients (Adam may turn float rounding in
    # near-zero gradients into different steps of up to lr, hence the looser tolerance).
    for k in (1, 2):
        assert rows[0][k]["loss"] == pytest.approx(rows[1][k]["loss"], rel=1e-2)
    assert rows[0][1]["loss_bc"] is not None and rows[0][0]["loss_bc"] is None


def test_two_ranks_train_vpnet_ce_in_sync(world, tmp_path):
    # The continuous setting through the same loop: each rank rolls out its shard on its own topological maps.
    cfg = apply_overrides(preset("small"), [*CONFIG, "setting=ce", "iters=2", "val_every=2", "ckpt_every=2",
                                            "model.view_feature_dim=152", "model.local_branch=false"])
    out = tmp_path / "ddp_ce"
    run_processes(_worker, (cfg.to_dict(), str(world), str(out)), 2)
    ranks = [torch.load(out / f"rank{r}.pt") for r in range(2)]
    for name, value in ranks[0].items():
        assert torch.equal(value, ranks[1][name]), name
    state = load_checkpoint(out / "last.pt")
    assert state["iteration"] == 2 and state["config"].setting == "ce"
    assert state["history"][-1]["val_sr"] is not None  # rank 0 validated by walking


def test_two_ranks_resume_exactly(world, tmp_path):
    # DAgger from the first navigation iteration: each rank samples its own actions, so an exact continuation
    # needs every rank's random state back.
    cfg = apply_overrides(preset("small"), [*CONFIG, "bc_weight=0.5", "bc_only_iters=1", "iters=4", "ckpt_every=1"])
    whole, halves = tmp_path / "whole", tmp_path / "halves"
    run_processes(_worker, (cfg.to_dict(), str(world), str(whole)), 2)
    run_processes(_worker, (cfg.to_dict(), str(world), str(halves), False, 2), 2)
    run_processes(_worker, (cfg.to_dict(), str(world), str(halves), True), 2)
    for rank in range(2):
        straight, resumed = (torch.load(run / f"rank{rank}.pt") for run in (whole, halves))
        for name, value in straight.items():
            assert torch.equal(value, resumed[name]), (rank, name)
    rows = [load_checkpoint(run / "last.pt")["history"] for run in (whole, halves)]
    assert [row["loss"] for row in rows[0]] == [row["loss"] for row in rows[1]]
