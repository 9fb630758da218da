"""The precision a model runs in: bf16 where it is fast, full precision elsewhere (training and inference)."""

from __future__ import annotations

import contextlib
from typing import Any, Protocol, TypeVar

import torch


def bf16_is_fast(device: torch.device) -> bool:
    """Whether bf16 matrix products beat fp32 on ``device``: GPUs, and CPUs with AMX tiles (several times faster
    there); elsewhere bf16 would only add conversions."""
    if device.type == "cuda":
        return True
    probe = getattr(torch.cpu, "_is_amx_tile_supported", None)
    return bool(probe is not None and probe())


def autocast_for(device: torch.device, amp: bool) -> contextlib.AbstractContextManager:
    """bf16 autocast when enabled and fast on ``device`` (see bf16_is_fast); otherwise full precision."""
    if amp and bf16_is_fast(device):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


class _Castable(Protocol):
    """What ``.to(dtype)`` casts: a torch module, or a NavigationPolicy."""

    def to(self, *args: Any, **kwargs: Any) -> Any: ...


ModelT = TypeVar("ModelT", bound=_Castable)


def inference_precision(model: ModelT, amp: bool, device: torch.device | str) -> ModelT:
    """The model in the precision it runs in for inference: with bf16 weights when it was trained in bf16
    autocast (``amp``) and bf16 is fast on ``device`` (no cast of every weight at every step), else as it is."""
    return model.to(torch.bfloat16) if amp and bf16_is_fast(torch.device(device)) else model
