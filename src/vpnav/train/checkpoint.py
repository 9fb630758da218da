"""Checkpoints of VPNet training: written atomically, refused with one clear line when unusable.

A checkpoint is a ``torch.save`` dict with a format tag and version, the training config (``TrainConfig``,
the model's sizes included), the model's weights and, for resuming, the optimiser, the learning-rate schedule,
the iteration, the random states, the data position and the log history. ``load_checkpoint`` is the one reader
of every command (train --resume, eval, the VPNet agent): it reads with ``weights_only=True`` (only tensors and
plain Python values, nothing that executes code) and turns the config of an older format version into one of
this version through ``CONFIG_MIGRATIONS``.

Format versions: 11 adds ``model.undrawn_start_angle``. 10 adds ``view_size``. 9 adds ``init_weights``. 8 adds
``prompt_lr_in_navigation``. 7 adds ``model.prompt_repair``. 6 adds ``model.route_turns``. 5 adds
``model.route_patch_head``. 4 adds the prompt-noise augmentation (``noise_ratio``, ``train_noises``) and
``prompt_lr_scale``. 3 adds the continuous setting's fields (``setting``, ``waypoints``, ``teleport``,
``model.local_branch``). 2 stores every field of the config of its time. 1 could leave fields out, which then took
the defaults of the bare ``TrainConfig()`` of that time (``V1_DEFAULTS``, not the ``small`` preset then), and may
hold ``model.route_layers`` of the retired learned-query route reader.
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import torch

from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path
from vpnav.models.policy import NavigationPolicy, build_policy
from vpnav.models.precision import inference_precision
from vpnav.models.vpnet import VPNetConfig
from vpnav.train.config import EVAL_NOISES, TrainConfig, config_differences

FORMAT = "vpnav-vpnet-checkpoint"
VERSION = 11

V1_DEFAULTS: dict[str, Any] = {
    "preset": "small", "iters": 700, "batch_size": 16, "lr": 1e-3, "weight_decay": 0.01, "schedule": "cosine",
    "warmup_iters": 50, "grad_clip": 5.0, "bc_weight": 0.5, "bc_only_iters": 500, "branch_loss_weight": 0.0,
    "route_loss_weight": 0.0, "route_pretrain_iters": 0, "route_pretrain_batch": 64, "route_jitter": 3.0,
    "route_pretrain_rotation": True, "max_steps": 15, "compass": False, "prompt_form": "e", "prompt_rotation": True,
    "random_heading": True, "aug_in_ratio": 0.0, "aug_out_ratio": 0.0, "val_every": 250, "val_episodes": 200,
    "ckpt_every": 100, "log_every": 10, "seed": 0, "threads": 1, "amp": True, "prompt_weights": None,
    "model": {"hidden": 768, "n_heads": 12, "mlp_ratio": 4.0, "dropout": 0.1, "prompt_dropout": 0.0,
              "image_size": 224, "patch_size": 16, "prompt_layers": 12, "pano_layers": 2, "graph_layers": 4,
              "local_layers": 4, "view_feature_dim": 768, "max_floors": None, "max_floor_positions": 8,
              "max_steps": 100, "distance_scale": 30.0, "prompt_stem": "patch", "route_tokens": 0, "route_cells": 4,
              "route_refine_start": False, "grad_checkpoint": "none", "kind": "vpnet"},
}
"""The value of every field a version-1 config left out (a missing model field took VPNetConfig's default)."""


def _config_from_version_1(config: dict[str, Any]) -> dict[str, Any]:
    """A version-1 config as version 2: the fields it left out at their version-1 defaults, and without
    model.route_layers. That field belonged to the learned-query route reader (replaced on 2026-12-16): a config
    without a reader loads as it was; one with it cannot, its weights do not fit the waypoint reader."""
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        return config  # TrainConfig.from_dict names what is wrong
    model = {**V1_DEFAULTS["model"], **config["model"]}
    if "route_layers" in model:
        if model["route_tokens"] > 0:
            raise VpnavError("a checkpoint of the retired learned-query route reader (route_layers); "
                             "retrain it with this version")
        del model["route_layers"]
    return {**V1_DEFAULTS, **config, "model": model}


def _config_from_version_2(config: dict[str, Any]) -> dict[str, Any]:
    """A version-2 config as version 3: the continuous setting's fields (setting, waypoints, teleport and
    model.local_branch) came in version 3; every older run is a discrete one, with VPNet's local branch."""
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        return config
    return {"setting": "discrete", "waypoints": "geometric", "teleport": True, **config,
            "model": {"local_branch": True, **config["model"]}}


def _config_from_version_3(config: dict[str, Any]) -> dict[str, Any]:
    """A version-3 config as version 4: the prompt-noise augmentation (noise_ratio, train_noises) and
    prompt_lr_scale came in version 4; older runs trained on clean prompts, every part at the same rate."""
    if not isinstance(config, dict):
        return config
    return {"noise_ratio": 0.0, "train_noises": EVAL_NOISES, "prompt_lr_scale": 1.0, **config}


def _config_from_version_4(config: dict[str, Any]) -> dict[str, Any]:
    """A version-4 config as version 5: the route reader's patch head (model.route_patch_head) came in version
    5; older readers have none."""
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        return config
    return {**config, "model": {"route_patch_head": False, **config["model"]}}


def _config_from_version_5(config: dict[str, Any]) -> dict[str, Any]:
    """A version-5 config as version 6: reading the route from turned prompts (model.route_turns) came in version
    6; older readers read the prompt as drawn."""
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        return config
    return {**config, "model": {"route_turns": 1, **config["model"]}}


def _config_from_version_6(config: dict[str, Any]) -> dict[str, Any]:
    """A version-6 config as version 7: mending salt-and-pepper pixels (model.prompt_repair) came in version 7;
    older models read the prompt's pixels as they come."""
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        return config
    return {**config, "model": {"prompt_repair": False, **config["model"]}}


def _config_from_version_7(config: dict[str, Any]) -> dict[str, Any]:
    """A version-7 config as version 8: the prompt side's learning-rate factor in navigation
    (prompt_lr_in_navigation) came in version 8; older runs kept one rate for it."""
    if not isinstance(config, dict):
        return config
    return {"prompt_lr_in_navigation": 1.0, **config}


def _config_from_version_8(config: dict[str, Any]) -> dict[str, Any]:
    """A version-8 config as version 9: starting from another run's trained weights (init_weights) came in
    version 9; older runs started from their seed."""
    if not isinstance(config, dict):
        return config
    return {"init_weights": None, **config}


def _config_from_version_9(config: dict[str, Any]) -> dict[str, Any]:
    """A version-9 config as version 10: the size of the continuous setting's rendered views (view_size) came in
    version 10; older runs saw views of 64 x 64 pixels."""
    if not isinstance(config, dict):
        return config
    return {"view_size": 64, **config}


def _config_from_version_10(config: dict[str, Any]) -> dict[str, Any]:
    """A version-10 config as version 11: the search for where the drawn route begins (model.undrawn_start_angle)
    came in version 11; older models take the drawn route's first move as the agent's first (0: off)."""
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        return config
    return {**config, "model": {"undrawn_start_angle": 0.0, **config["model"]}}


CONFIG_MIGRATIONS: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = {1: _config_from_version_1,
                                                                           2: _config_from_version_2,
                                                                           3: _config_from_version_3,
                                                                           4: _config_from_version_4,
                                                                           5: _config_from_version_5,
                                                                           6: _config_from_version_6,
                                                                           7: _config_from_version_7,
                                                                           8: _config_from_version_8,
                                                                           9: _config_from_version_9,
                                                                           10: _config_from_version_10}
"""Format version v -> the function that turns the config of a version-v checkpoint into one of version v + 1."""


def migrate_config(config: dict[str, Any], version: int) -> dict[str, Any]:
    """The saved config of a checkpoint of format ``version`` as this version saves it."""
    for old in range(version, VERSION):
        config = CONFIG_MIGRATIONS[old](config)
    return config


WAYPOINT_FORMAT = "vpnav-waypoints-checkpoint"  # vpnav.train.waypoints
FORMAT_NAMES = {FORMAT: "VPNet", WAYPOINT_FORMAT: "waypoint predictor"}
"""The format tag of every kind of vpnav checkpoint -> how messages name it."""


def save_tagged(path: str | os.PathLike, tag: str, version: int, state: dict[str, Any]) -> Path:
    """Write ``state`` under the format ``tag`` and ``version`` to ``path`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": tag, "version": version, **state}, tmp)
    return path


def read_tagged(path: str | os.PathLike, tag: str, version: int, required: tuple[str, ...],
                device: torch.device | str = "cpu", mmap: bool = False) -> dict[str, Any]:
    """The dict of a checkpoint of the format ``tag`` (versions 1 to ``version``) holding the keys ``required``;
    a missing, truncated, foreign, other kind of or incomplete file raises VpnavError naming it. With ``mmap``
    its tensors are mapped from the file and read only when used."""
    path = Path(path)
    if not path.is_file():
        raise VpnavError(f"checkpoint not found: {path}")
    not_ours = f"{path} is not a vpnav {FORMAT_NAMES[tag]} checkpoint"
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; a truncated one has lost its directory
        raise VpnavError(f"{not_ours} (not a torch file, or a truncated one)")
    try:
        state = torch.load(path, map_location=device, weights_only=True, mmap=mmap)
    except Exception:  # torch.load of a damaged or foreign file raises errors of many kinds
        raise VpnavError(f"{not_ours} (a damaged torch file, or one holding more than tensors and plain "
                         f"values)") from None
    found = state.get("format") if isinstance(state, dict) else None
    if found in FORMAT_NAMES and found != tag:
        raise VpnavError(f"{not_ours} (it is a {FORMAT_NAMES[found]} checkpoint)")
    if found != tag:
        raise VpnavError(f"{not_ours} (a torch file without vpnav's format tag)")
    saved = state.get("version")
    if not (isinstance(saved, int) and 1 <= saved <= version):
        raise VpnavError(f"checkpoint {path} has format version {saved}; this vpnav reads versions 1 to {version}")
    missing = [key for key in required if key not in state]
    if missing:
        raise VpnavError(f"checkpoint {path} lacks {', '.join(missing)}")
    return state


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Write ``state`` (the fields of a checkpoint, without the tag) to ``path`` atomically."""
    return save_tagged(path, FORMAT, VERSION, state)


def load_checkpoint(path: str | os.PathLike, device: torch.device | str = "cpu", mmap: bool = False
                    ) -> dict[str, Any]:
    """Read a checkpoint written by ``save_checkpoint`` (of this or an older format version); a missing,
    truncated, foreign or incomplete file raises VpnavError naming it. The result's "config" is a TrainConfig;
    with ``mmap`` the tensors stay in the file until used."""
    state = read_tagged(path, FORMAT, VERSION, ("config", "model", "iteration"), device, mmap)
    try:
        state["config"] = TrainConfig.from_dict(migrate_config(state["config"], state["version"]))
    except VpnavError as e:
        raise VpnavError(f"checkpoint {path}: {e}") from None
    return state


def run_finished(out: str | os.PathLike, iters: int | None = None) -> bool:
    """Whether the run folder ``out`` holds a finished run: its last.pt has done ``iters`` iterations (None: the
    iterations of its own config). A run that is not finished but has a last.pt continues with ``--resume``."""
    last = Path(out) / "last.pt"
    if not last.exists():
        return False
    state = load_checkpoint(last, mmap=True)  # two numbers: the weights and optimiser state stay unread
    return int(state["iteration"]) >= (state["config"].iters if iters is None else iters)


def check_config(state: dict[str, Any], expected: TrainConfig, path: str | os.PathLike,
                 may_differ: tuple[str, ...] = ()) -> None:
    """Raise VpnavError when the checkpoint's config differs from ``expected`` outside ``may_differ``."""
    differences = [k for k in config_differences(state["config"], expected) if k not in may_differ]
    if differences:
        raise VpnavError(f"checkpoint {path} was trained with another config (differs in {', '.join(differences)})")


def load_weights(model: NavigationPolicy, state: dict[str, Any], path: str | os.PathLike) -> None:
    """Copy the checkpoint's weights into ``model``; a model of other sizes raises VpnavError."""
    saved = state["config"].model
    if asdict(saved) != asdict(model.cfg):
        differences = [k for k, v in asdict(saved).items() if asdict(model.cfg)[k] != v]
        raise VpnavError(f"checkpoint {path} holds a VPNet with another config (differs in "
                         f"{', '.join(f'model.{k}' for k in differences)})")
    try:
        model.load_state_dict(state["model"])
    except (RuntimeError, TypeError, AttributeError) as e:
        first_line = str(e).strip().splitlines()[0]
        raise VpnavError(f"checkpoint {path}: the weights do not fit the model ({first_line})") from None


def take_weights(model: NavigationPolicy, path: str | os.PathLike) -> None:
    """Start ``model`` from the weights of another run's trained policy (either setting): every tensor of
    ``model`` must be in the checkpoint with its shape; the checkpoint's others (the discrete VPNet's local
    branch) are left out. A VpnavError names the first that does not fit."""
    state = load_checkpoint(path)
    if state["config"].model.kind != model.cfg.kind:
        raise VpnavError(f"checkpoint {path} holds a {state['config'].model.kind} policy, not a {model.cfg.kind}")
    own, saved = model.state_dict(), state["model"]
    misfits = [name for name, tensor in own.items()
               if name not in saved or tuple(saved[name].shape) != tuple(tensor.shape)]
    if misfits:
        raise VpnavError(f"checkpoint {path}: {len(misfits)} of the model's {len(own)} weights are missing there or "
                         f"of another size (the first: {misfits[0]}); start from a policy of the same sizes")
    model.load_state_dict({name: saved[name] for name in own})


def load_trained(path: str | os.PathLike, device: torch.device | str = "cpu", route_turns: int | None = None,
                 prompt_repair: bool | None = None, undrawn_start_angle: float | None = None
                 ) -> tuple[NavigationPolicy, TrainConfig]:
    """The policy of a checkpoint, in eval mode on ``device``, and the training config it was trained with;
    ``route_turns`` overrides how many turns of the prompt its route reader decodes from, ``prompt_repair``
    whether salt-and-pepper pixels are mended before encoding, ``undrawn_start_angle`` the arrow fit of the search
    for where the drawn route begins (none of them changes a weight; None: as trained)."""
    state = load_checkpoint(path, device="cpu")
    changes = {name: value for name, value in (("route_turns", route_turns), ("prompt_repair", prompt_repair),
                                               ("undrawn_start_angle", undrawn_start_angle)) if value is not None}
    reading = sorted(set(changes) & {"route_turns", "undrawn_start_angle"})
    if reading and state["config"].model.route_tokens == 0:
        raise VpnavError(f"checkpoint {path} has no route reader ({', '.join(reading)} needs one)")
    if changes:
        trained = state["config"]
        state["config"] = replace(trained, model=replace(trained.model, **changes))
    cfg: VPNetConfig = state["config"].model
    model = build_policy(cfg)
    load_weights(model, state, path)
    return model.to(device).eval(), state["config"]


def load_for_inference(path: str | os.PathLike, device: torch.device | str = "cpu", route_turns: int | None = None,
                       prompt_repair: bool | None = None, undrawn_start_angle: float | None = None
                       ) -> tuple[NavigationPolicy, TrainConfig]:
    """The policy of a checkpoint ready to act (eval mode, bf16 weights where its config trained with amp and
    bf16 is fast on ``device``) and its training config (the overrides as in ``load_trained``)."""
    policy, cfg = load_trained(path, device, route_turns, prompt_repair, undrawn_start_angle)
    return inference_precision(policy, cfg.amp, device), cfg


def load_model(path: str | os.PathLike, device: torch.device | str = "cpu") -> NavigationPolicy:
    """The policy of a checkpoint (its own config), in eval mode on ``device``."""
    return load_trained(path, device)[0]
