"""Training configs: the presets as they were, the bare config is `small`, Literal choices, finite numbers and
ranges checked before any work, and the configs of older checkpoint format versions."""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass, replace
from typing import Literal

import pytest
import torch

from vpnav.checks import check_field_kinds, literal_values
from vpnav.cli import main
from vpnav.errors import VpnavError
from vpnav.models.vpnet import VPNet, VPNetConfig
from vpnav.train.checkpoint import FORMAT, VERSION, load_checkpoint, load_model, migrate_config, save_checkpoint
from vpnav.train.config import PRESETS, TrainConfig, apply_overrides, preset, setting_overrides

# The presets' every value on main before the bare config became `small` (commit b34a1da): nothing may drift.
SMALL_ON_MAIN = {
    "preset": "small",
    "model": {"hidden": 128, "n_heads": 4, "mlp_ratio": 4.0, "dropout": 0.0, "prompt_dropout": 0.0, "image_size": 112,
              "patch_size": 16, "prompt_layers": 3, "pano_layers": 1, "graph_layers": 2, "local_layers": 1,
              "view_feature_dim": 256, "max_floors": None, "max_floor_positions": 8, "max_steps": 100,
              "distance_scale": 30.0, "prompt_stem": "conv", "route_tokens": 7, "route_cells": 4,
              "route_refine_start": False, "grad_checkpoint": "none"},
    "iters": 1300, "batch_size": 16, "lr": 0.003, "weight_decay": 0.01, "schedule": "phases", "warmup_iters": 50,
    "grad_clip": 5.0, "bc_weight": 0.5, "bc_only_iters": 1200, "branch_loss_weight": 0.0, "route_loss_weight": 1.0,
    "route_pretrain_iters": 900, "route_pretrain_batch": 64, "route_jitter": 3.0, "route_pretrain_rotation": True,
    "max_steps": 15, "compass": True, "prompt_form": "e", "prompt_rotation": False, "random_heading": True,
    "aug_in_ratio": 0.5, "aug_out_ratio": 0.0, "val_every": 250, "val_episodes": 200, "ckpt_every": 100,
    "log_every": 10, "seed": 0, "threads": 2, "amp": False, "prompt_weights": None,
}
PAPER_ON_MAIN = {
    "preset": "paper",
    "model": {"hidden": 768, "n_heads": 12, "mlp_ratio": 4.0, "dropout": 0.1, "prompt_dropout": 0.0, "image_size": 224,
              "patch_size": 16, "prompt_layers": 12, "pano_layers": 2, "graph_layers": 4, "local_layers": 4,
              "view_feature_dim": 768, "max_floors": None, "max_floor_positions": 8, "max_steps": 100,
              "distance_scale": 30.0, "prompt_stem": "patch", "route_tokens": 0, "route_cells": 4,
              "route_refine_start": False, "grad_checkpoint": "prompt"},
    "iters": 400000, "batch_size": 10, "lr": 1.5e-05, "weight_decay": 0.01, "schedule": "constant", "warmup_iters": 0,
    "grad_clip": 40.0, "bc_weight": 0.5, "bc_only_iters": 0, "branch_loss_weight": 0.0, "route_loss_weight": 0.0,
    "route_pretrain_iters": 0, "route_pretrain_batch": 64, "route_jitter": 3.0, "route_pretrain_rotation": True,
    "max_steps": 15, "compass": False, "prompt_form": "e", "prompt_rotation": True, "random_heading": True,
    "aug_in_ratio": 0.0, "aug_out_ratio": 0.0, "val_every": 2000, "val_episodes": 0, "ckpt_every": 2000,
    "log_every": 100, "seed": 0, "threads": 0, "amp": True, "prompt_weights": None,
}
# main's bare TrainConfig(): what a field left out of a version-1 checkpoint's config stood for.
BARE_ON_MAIN = {**SMALL_ON_MAIN, "iters": 700, "lr": 1e-3, "schedule": "cosine", "bc_only_iters": 500,
                "route_loss_weight": 0.0, "route_pretrain_iters": 0, "compass": False, "prompt_rotation": True,
                "aug_in_ratio": 0.0, "threads": 1, "amp": True}
TINY_MODEL = {"hidden": 32, "n_heads": 2, "image_size": 32, "prompt_layers": 1, "pano_layers": 1, "graph_layers": 1,
              "local_layers": 1, "view_feature_dim": 8}


def with_kind(config: dict) -> dict:
    """A config of main as this version writes it: the policy registry added model.kind (VPNet's), format
    version 3 the continuous setting's fields (a run of main is a discrete one), version 4 the prompt-noise
    augmentation (off) and prompt_lr_scale, version 5 the route reader's patch head (off), version 6 its reading of
    turned prompts (one turn: as drawn), version 7 the mending of salt-and-pepper pixels (off), version 8 the
    prompt side's learning-rate factor in navigation (1: one rate), version 9 the weights a run starts from (its
    seed's), version 10 the continuous setting's view size (64 pixels), version 11 the undrawn-start rule (off)."""
    return {**config, "setting": "discrete", "waypoints": "geometric", "teleport": True, "noise_ratio": 0.0,
            "prompt_lr_scale": 1.0, "prompt_lr_in_navigation": 1.0, "init_weights": None,
            "view_size": 64,
            "train_noises": "salt-pepper:0.2;drop-first;jitter:2",
            "model": {**config["model"], "kind": "vpnet", "local_branch": True, "route_patch_head": False,
                      "route_turns": 1, "prompt_repair": False, "undrawn_start_angle": 0.0}}


def small_reading_as_drawn() -> TrainConfig:
    """The small preset as a checkpoint of format version 5 or older loads: its reader reads the prompt as drawn,
    and its pixels as they come."""
    small = preset("small")
    return replace(small, model=replace(small.model, route_turns=1, prompt_repair=False))


def test_the_presets_keep_their_values_and_the_bare_config_is_small():
    small = with_kind(SMALL_ON_MAIN)
    since = {"iters": 2200, "route_pretrain_iters": 1500, "bc_only_iters": 2100,  # 700 navigation iterations (were
             "route_pretrain_batch": 32, "prompt_lr_in_navigation": 2.0,  # 400), twice the updates of half the prompts
             "noise_ratio": 0.3}  # noise augmentation
    assert preset("small").to_dict() == {**small, **since, "model": {**small["model"], "route_turns": 4,
                                                                              "prompt_repair": True,  # versions 6, 7
                                                                              "undrawn_start_angle": 20.0}}  # 11
    assert preset("paper").to_dict() == with_kind(PAPER_ON_MAIN)
    assert TrainConfig() == PRESETS["small"] == preset("small")
    assert preset("small") is not PRESETS["small"] and preset("small").model is not PRESETS["small"].model


def test_a_new_run_of_the_continuous_setting_has_no_local_branch():
    ce = apply_overrides(preset("small"), setting_overrides("ce"))
    discrete = apply_overrides(preset("small"), setting_overrides("discrete"))
    assert (ce.setting, ce.model.local_branch) == ("ce", False)
    assert (discrete.setting, discrete.model.local_branch) == ("discrete", True)


def test_choices_are_the_literal_annotations():
    choices = {(cls.__name__, name): literal_values(kind) for cls in (TrainConfig, VPNetConfig)
               for name, kind in typing.get_type_hints(cls).items() if literal_values(kind)}
    assert choices == {("TrainConfig", "schedule"): ("constant", "cosine", "phases"),
                       ("TrainConfig", "prompt_form"): ("a", "b", "c", "d", "e"),
                       ("TrainConfig", "setting"): ("discrete", "ce"),
                       ("VPNetConfig", "prompt_stem"): ("patch", "conv"),
                       ("VPNetConfig", "grad_checkpoint"): ("none", "prompt", "all")}
    with pytest.raises(VpnavError, match=r"bad training config: schedule must be one of constant, cosine, phases, "
                                         r"not 'linear'"):
        TrainConfig(schedule="linear")
    with pytest.raises(VpnavError, match="prompt_form must be one of a, b, c, d, e, not 'f'"):
        TrainConfig(prompt_form="f")
    with pytest.raises(VpnavError, match="bad VPNet config: prompt_stem must be one of patch, conv"):
        VPNetConfig(prompt_stem="resnet")
    with pytest.raises(VpnavError, match=r"--set schedule=linear: expected one of constant, cosine, phases$"):
        apply_overrides(preset("small"), ["schedule=linear"])
    assert apply_overrides(preset("small"), ["model.grad_checkpoint=all"]).model.grad_checkpoint == "all"


def test_the_field_check_reads_every_annotated_kind():
    @dataclass
    class Example:
        mode: Literal["x", "y"] | None = None
        ratio: float | None = 0.5
        count: int = 1
        flag: bool = False

    check_field_kinds(Example(), "example")
    check_field_kinds(Example("y", None, 2, True), "example")
    check_field_kinds(Example(ratio=1), "example")  # an integer is a number
    with pytest.raises(VpnavError, match="bad example: mode must be one of x, y or None, not 'z'"):
        check_field_kinds(Example("z"), "example")
    for value in (math.inf, -math.inf, math.nan, "0.5", True):
        with pytest.raises(VpnavError, match="bad example: ratio must be a finite number or None, not"):
            check_field_kinds(Example(ratio=value), "example")
    for value in (1.0, True, "1"):
        with pytest.raises(VpnavError, match="bad example: count must be an integer, not"):
            check_field_kinds(Example(count=value), "example")
    with pytest.raises(VpnavError, match="bad example: flag must be true or false, not 1"):
        check_field_kinds(Example(flag=1), "example")


def test_a_checkpoint_config_of_wrong_kinds_is_one_line(tmp_path):
    config = TrainConfig().to_dict()
    config["model"]["hidden"] = "wide"
    save_checkpoint(tmp_path / "odd.pt", {"config": config, "model": {}, "iteration": 0})
    with pytest.raises(VpnavError, match="odd.pt: bad VPNet config: hidden must be an integer, not 'wide'"):
        load_checkpoint(tmp_path / "odd.pt")


BAD_VALUES = ["lr=inf", "lr=nan", "lr=-inf", "weight_decay=inf", "grad_clip=inf", "route_jitter=inf", "bc_weight=nan",
              "aug_in_ratio=nan", "route_loss_weight=inf", "branch_loss_weight=-1", "seed=-1", "model.dropout=2",
              "model.prompt_dropout=-0.1", "model.mlp_ratio=inf", "model.mlp_ratio=0", "model.distance_scale=0",
              "model.distance_scale=nan", "model.hidden=0", "model.n_heads=3", "model.patch_size=0",
              "model.image_size=30", "model.max_floor_positions=0", "model.max_steps=0", "model.route_cells=0",
              "model.view_feature_dim=-1", "model.pano_layers=-1", "model.patch_size=12"]


@pytest.mark.parametrize("override", BAD_VALUES)
def test_train_refuses_unusable_numbers_before_any_work(tmp_path, capsys, override):
    """Each of these passed validation or failed only inside the run, with a traceback and a half-written run
    folder; now one line naming the field, before the data is read and before anything is written."""
    data, run = tmp_path / "data", tmp_path / "run"
    data.mkdir()
    assert main(["train", "--data", str(data), "--out", str(run), "--set", override]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    name = override.partition("=")[0].removeprefix("model.")
    assert len(err) == 1 and err[0].startswith("vpnav train: error: bad ") and name in err[0], err
    assert not run.exists()


def test_in_range_edge_values_still_validate():
    cfg = apply_overrides(preset("small"), ["bc_weight=1", "grad_clip=0", "model.dropout=1", "model.pano_layers=0",
                                            "model.view_feature_dim=0", "seed=0", "aug_in_ratio=0"])
    assert cfg.validate() is cfg


def _version_1_checkpoint(path, config: dict, model: VPNet | None = None) -> None:
    """A checkpoint as format version 1 wrote it (main until the bare config became `small`)."""
    state = {"format": FORMAT, "version": 1, "config": config, "iteration": 3}
    state["model"] = model.state_dict() if model is not None else {}
    torch.save(state, path)


def test_checkpoints_of_format_version_1_load(tmp_path):
    assert VERSION == 11
    written_by_main = {**SMALL_ON_MAIN, "model": {**SMALL_ON_MAIN["model"], **TINY_MODEL}}
    model = VPNet(VPNetConfig(**written_by_main["model"]), seed=2)
    _version_1_checkpoint(tmp_path / "main.pt", written_by_main, model)
    assert load_checkpoint(tmp_path / "main.pt")["config"].to_dict() == with_kind(written_by_main)
    loaded = load_model(tmp_path / "main.pt")
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    # Version 1 let fields out; they stood for the bare config of then, not for today's defaults.
    _version_1_checkpoint(tmp_path / "sparse.pt", {"model": dict(SMALL_ON_MAIN["model"])})
    assert load_checkpoint(tmp_path / "sparse.pt")["config"].to_dict() == with_kind(BARE_ON_MAIN)
    assert migrate_config({"model": {}, "lr": 0.5}, 1)["model"] == {**with_kind(PAPER_ON_MAIN)["model"],
                                                                   "grad_checkpoint": "none"}
    # This version writes version 11, whose configs are complete.
    save_checkpoint(tmp_path / "now.pt", {"config": TrainConfig().to_dict(), "model": {}, "iteration": 0})
    assert torch.load(tmp_path / "now.pt", weights_only=True)["version"] == 11
    incomplete = {k: v for k, v in TrainConfig().to_dict().items() if k != "lr"}
    save_checkpoint(tmp_path / "incomplete.pt", {"config": incomplete, "model": {}, "iteration": 0})
    with pytest.raises(VpnavError, match=r"incomplete.pt: not a vpnav training config \(missing lr\)"):
        load_checkpoint(tmp_path / "incomplete.pt")
    extra = TrainConfig().to_dict()
    extra["model"]["width"] = 3
    save_checkpoint(tmp_path / "extra.pt", {"config": extra, "model": {}, "iteration": 0})
    with pytest.raises(VpnavError, match=r"not a vpnav training config \(unknown model.width\)"):
        load_checkpoint(tmp_path / "extra.pt")


def test_checkpoints_of_format_version_2_are_discrete_runs(tmp_path):
    saved = preset("small").to_dict()
    for name in ("setting", "waypoints", "teleport", "noise_ratio", "train_noises", "prompt_lr_scale"):
        del saved[name]
    del saved["model"]["local_branch"], saved["model"]["route_patch_head"], saved["model"]["route_turns"]
    del saved["model"]["prompt_repair"]
    torch.save({"format": FORMAT, "version": 2, "config": saved, "model": {}, "iteration": 0}, tmp_path / "v2.pt")
    cfg = load_checkpoint(tmp_path / "v2.pt")["config"]
    assert (cfg.setting, cfg.waypoints, cfg.teleport) == ("discrete", "geometric", True)
    assert cfg.to_dict() == replace(small_reading_as_drawn(), noise_ratio=0.0).to_dict()


def test_checkpoints_of_format_version_9_saw_views_of_64_pixels(tmp_path):
    saved = apply_overrides(preset("small"), [*setting_overrides("ce"), "view_size=32"]).to_dict()
    del saved["view_size"]
    torch.save({"format": FORMAT, "version": 9, "config": saved, "model": {}, "iteration": 0}, tmp_path / "v9.pt")
    cfg = load_checkpoint(tmp_path / "v9.pt")["config"]
    assert (cfg.setting, cfg.view_size) == ("ce", 64)
    with pytest.raises(VpnavError, match="view_size must be at least 8 pixels"):
        replace(cfg, view_size=4).validate()


def test_checkpoints_of_format_version_10_take_the_drawn_start_as_theirs(tmp_path):
    saved = preset("small").to_dict()
    assert saved["model"]["undrawn_start_angle"] == 20.0  # the preset's now
    del saved["model"]["undrawn_start_angle"]
    torch.save({"format": FORMAT, "version": 10, "config": saved, "model": {}, "iteration": 0}, tmp_path / "v10.pt")
    assert load_checkpoint(tmp_path / "v10.pt")["config"].model.undrawn_start_angle == 0.0
    ce = apply_overrides(preset("small"), setting_overrides("ce"))
    assert ce.model.undrawn_start_angle == 0.0  # measured in the discrete setting only


def test_checkpoints_of_format_version_6_read_the_pixels_as_they_come(tmp_path):
    saved = preset("small").to_dict()
    del saved["model"]["prompt_repair"]
    torch.save({"format": FORMAT, "version": 6, "config": saved, "model": {}, "iteration": 0}, tmp_path / "v6.pt")
    cfg = load_checkpoint(tmp_path / "v6.pt")["config"]
    assert (cfg.model.prompt_repair, cfg.model.route_turns) == (False, 4)


def test_checkpoints_of_format_version_5_read_the_prompt_as_drawn(tmp_path):
    saved = preset("small").to_dict()
    del saved["model"]["route_turns"], saved["model"]["prompt_repair"]
    torch.save({"format": FORMAT, "version": 5, "config": saved, "model": {}, "iteration": 0}, tmp_path / "v5.pt")
    assert load_checkpoint(tmp_path / "v5.pt")["config"] == small_reading_as_drawn()


def test_checkpoints_of_format_version_4_have_no_patch_head(tmp_path):
    saved = preset("small").to_dict()
    del saved["model"]["route_patch_head"], saved["model"]["route_turns"], saved["model"]["prompt_repair"]
    torch.save({"format": FORMAT, "version": 4, "config": saved, "model": {}, "iteration": 0}, tmp_path / "v4.pt")
    assert load_checkpoint(tmp_path / "v4.pt")["config"] == small_reading_as_drawn()


def test_checkpoints_of_format_version_3_trained_on_clean_prompts(tmp_path):
    saved = preset("small").to_dict()
    del saved["noise_ratio"], saved["train_noises"], saved["prompt_lr_scale"], saved["model"]["route_patch_head"]
    del saved["model"]["route_turns"], saved["model"]["prompt_repair"]
    torch.save({"format": FORMAT, "version": 3, "config": saved, "model": {}, "iteration": 0}, tmp_path / "v3.pt")
    assert load_checkpoint(tmp_path / "v3.pt")["config"] == replace(small_reading_as_drawn(), noise_ratio=0.0)


def test_configs_of_the_retired_learned_query_reader(tmp_path):
    saved = preset("small").to_dict()
    saved["model"].update(route_layers=1, route_tokens=0, prompt_stem="patch")
    assert TrainConfig.from_dict(migrate_config(saved, 1)).model.route_tokens == 0  # without a reader: as it was
    with pytest.raises(VpnavError, match="unknown model.route_layers"):  # version 2 has no such field
        TrainConfig.from_dict(migrate_config(saved, 2))
    saved["model"]["route_tokens"] = 3
    _version_1_checkpoint(tmp_path / "reader.pt", saved)
    with pytest.raises(VpnavError, match="reader.pt: a checkpoint of the retired learned-query route reader"):
        load_checkpoint(tmp_path / "reader.pt")
