"""Prompt pretraining (`vpnav pretrain prompt`): an exact resume, the saved ViT loading as prompt_weights into the
paper's architecture, the command and its refusals, and the paper's ViT-B/16 for two iterations on a CPU."""

from __future__ import annotations

import json

import pytest
import torch
from tiny_vpnet import build_world

from vpnav.cli import main
from vpnav.errors import VpnavError
from vpnav.models.vit import ViT
from vpnav.models.vpnet import load_pretrained_vit
from vpnav.train.config import apply_overrides
from vpnav.train.loop import train
from vpnav.train.pretrain import VIT_FOLDER, pretrain_config, pretrain_prompt

pytest.importorskip("transformers")

TINY = ["model.hidden=32", "model.n_heads=2", "model.image_size=32", "model.prompt_layers=1", "model.pano_layers=1",
        "model.graph_layers=1", "model.local_layers=1", "route_pretrain_batch=4", "val_episodes=4", "log_every=1",
        "warmup_iters=0"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("pretrain") / "world")


def tiny_pretraining(iters: int, *overrides: str):
    return apply_overrides(pretrain_config("small", iters), [*TINY, "val_every=2", "ckpt_every=2", *overrides])


def vit_state(vit: ViT) -> dict[str, torch.Tensor]:
    return {key: value.detach().clone() for key, value in vit.state_dict().items()}


def test_pretraining_resumes_exactly_and_its_vit_starts_the_papers_architecture(world, tmp_path):
    cfg = tiny_pretraining(4)
    assert cfg.model.prompt_stem == "patch" and cfg.model.route_tokens == 7 and cfg.route_pretrain_iters == 4
    whole = pretrain_prompt(cfg, world, tmp_path / "whole", progress=False)
    first = pretrain_prompt(cfg, world, tmp_path / "parts", stop_after=2, progress=False)
    assert not (tmp_path / "parts" / VIT_FOLDER).exists()  # the ViT is written once the run is done
    second = pretrain_prompt(cfg, world, tmp_path / "parts", resume=True, progress=False)
    assert first.losses + second.losses == whole.losses
    assert all(row["val_sr"] is None and row["loss_bc"] is None for row in whole.history)  # prompts only
    assert [row["val_route"] is not None for row in whole.history] == [False, True, False, True]
    learnt = vit_state(whole.model.vit)
    assert all(torch.equal(value, vit_state(second.model.vit)[key]) for key, value in learnt.items())

    # The paper's architecture at the tiny size (no reader, no route loss) starts from the pretrained ViT.
    paper_arch = apply_overrides(pretrain_config("small", 2), TINY)
    paper_arch = apply_overrides(paper_arch, ["model.route_tokens=0", "route_loss_weight=0", "route_pretrain_iters=0",
                                              f"prompt_weights={tmp_path / 'whole' / VIT_FOLDER}"])
    started = train(paper_arch, world, tmp_path / "nav", stop_after=0, progress=False).model
    assert all(torch.equal(value, started.vit.state_dict()[key]) for key, value in learnt.items())
    fresh = train(apply_overrides(paper_arch, ["prompt_weights=none"]), world, tmp_path / "nav2", stop_after=0,
                  progress=False).model
    assert not torch.equal(fresh.vit.pos_embed, started.vit.pos_embed)
    with pytest.raises(VpnavError, match="does not fit"):
        load_pretrained_vit(train(apply_overrides(paper_arch, ["prompt_weights=none", "model.prompt_layers=2"]),
                                  world, tmp_path / "nav3", stop_after=0, progress=False).model,
                            tmp_path / "whole" / VIT_FOLDER)


def test_pretrain_prompt_command(world, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["pretrain", "prompt", "--data", str(world), "--out", str(run), "--iters", "2",
            *[word for override in TINY for word in ("--set", override)]]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["iterations"] == 2 and 0 <= summary["val_route"] <= 100
    assert (run / VIT_FOLDER / "config.json").is_file() and (run / "log.csv").is_file()
    assert main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert main(["pretrain", "prompt", "--data", str(world), "--out", str(run), "--resume", "--iters", "3"]) == 2
    assert "--iters cannot change" in capsys.readouterr().err
    assert main(["pretrain", "prompt", "--data", str(world), "--out", str(run), "--resume"]) == 0  # already done
    assert main([*args[:5], str(tmp_path / "conv"), *args[6:], "--set", "model.prompt_stem=conv"]) == 2
    assert "needs model.prompt_stem=patch" in capsys.readouterr().err
    assert main([*args[:5], str(tmp_path / "x"), *args[6:], "--set", "route_pretrain_iters=1"]) == 2
    assert "not a prompt-pretraining run" in capsys.readouterr().err
    assert not (tmp_path / "conv").exists() and not (tmp_path / "x").exists()


def test_the_papers_vit_pretrains_on_a_cpu(world, tmp_path):
    # ViT-B/16 at 224 px as the paper's; the navigation layers, which pretraining leaves untouched, made small.
    cfg = apply_overrides(pretrain_config("paper", 2), ["route_pretrain_batch=2", "val_episodes=2", "threads=0",
                                                          "model.pano_layers=1", "model.graph_layers=1",
                                                          "model.local_layers=1", "amp=false"])
    result = pretrain_prompt(cfg, world, tmp_path / "paper", progress=False)
    assert result.iteration == 2 and min(result.losses) > 0
    saved = json.loads((tmp_path / "paper" / VIT_FOLDER / "config.json").read_text())
    assert (saved["hidden_size"], saved["num_hidden_layers"], saved["image_size"], saved["patch_size"]) == (
        768, 12, 224, 16)
