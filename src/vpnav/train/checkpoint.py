"""Checkpoints of VPNet training: written atomically, refused with one clear line when unusable.

A checkpoint is a ``torch.save`` dict with a format tag and version, the training config (``TrainConfig``,
the model's sizes included), the model's weights and, for resuming, the optimiser, the learning-rate schedule,
the iteration, the random states, the data position and the log history. It is read with
``weights_only=True``: only tensors and plain Python values, nothing that executes code.
"""

from __future__ import annotations

import os
import pickle
import zipfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path
from vpnav.models.policy import NavigationPolicy, build_policy
from vpnav.models.vpnet import VPNetConfig
from vpnav.train.config import TrainConfig, config_differences

FORMAT = "vpnav-vpnet-checkpoint"
VERSION = 1


def save_checkpoint(path: str | os.PathLike, state: dict[str, Any]) -> Path:
    """Write ``state`` (the fields of a checkpoint, without the tag) to ``path`` atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": FORMAT, "version": VERSION, **state}, tmp)
    return path


def load_checkpoint(path: str | os.PathLike, device: torch.device | str = "cpu") -> dict[str, Any]:
    """Read a checkpoint written by ``save_checkpoint``; a missing, truncated, foreign or incomplete file raises
    VpnavError naming it. The result's "config" is a TrainConfig."""
    path = Path(path)
    if not path.is_file():
        raise VpnavError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except (RuntimeError, EOFError, OSError, pickle.UnpicklingError, zipfile.BadZipFile, ValueError) as e:
        first_line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise VpnavError(f"checkpoint {path} cannot be read (truncated or not a torch file): {first_line}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise VpnavError(f"{path} is not a vpnav VPNet checkpoint")
    if state.get("version") != VERSION:
        raise VpnavError(f"checkpoint {path} has version {state.get('version')}; this vpnav reads version {VERSION}")
    missing = [key for key in ("config", "model", "iteration") if key not in state]
    if missing:
        raise VpnavError(f"checkpoint {path} lacks {', '.join(missing)}")
    try:
        state["config"] = TrainConfig.from_dict(state["config"])
    except VpnavError as e:
        raise VpnavError(f"checkpoint {path}: {e}") from None
    return state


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


def load_trained(path: str | os.PathLike, device: torch.device | str = "cpu") -> tuple[NavigationPolicy,
                                                                                      TrainConfig]:
    """The policy of a checkpoint, in eval mode on ``device``, and the training config it was trained with."""
    state = load_checkpoint(path, device="cpu")
    cfg: VPNetConfig = state["config"].model
    model = build_policy(cfg)
    load_weights(model, state, path)
    return model.to(device).eval(), state["config"]


def load_model(path: str | os.PathLike, device: torch.device | str = "cpu") -> NavigationPolicy:
    """The policy of a checkpoint (its own config), in eval mode on ``device``."""
    return load_trained(path, device)[0]
