"""Random states of a training run: seeds derived from keys, and the torch / CUDA / Python generators' states
that a checkpoint stores so that a resumed run continues exactly."""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch


def seed_of(*key: int) -> int:
    """A 63-bit seed derived from integer ``key`` (numpy's SeedSequence)."""
    return int(np.random.SeedSequence(list(key)).generate_state(1, np.uint64)[0] >> 1)


def rng_state(device: torch.device) -> dict[str, Any]:
    """torch's, Python's and (on a CUDA ``device``) CUDA's generator states."""
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: dict[str, Any], device: torch.device) -> None:
    """Restore the generator states ``rng_state`` captured."""
    torch.set_rng_state(state["torch"].cpu())
    random.setstate(state["python"])
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"].cpu(), device)
