"""Transformer building blocks and a plain-torch Vision Transformer (pre-norm, the layout of HF's ViTModel).

Shapes: B batch, L query tokens, S context tokens, D width, h heads, d = D / h per-head width.
Attention goes through torch.nn.functional.scaled_dot_product_attention (fused kernels), except on a CPU while
autograd records in bf16 or with dropout: there the fused CPU kernel's backward (bf16) and its dropout fallback
are 1.6 to 4 times slower than the two batched matmuls and a softmax of ``explicit_attention`` at VPNet's
sequence lengths (25 to 197 tokens), while in fp32 the fused kernel is 1.05 to 1.6 times faster
(docs/benchmarks.md).
The ViT keeps the parameter layout of ``transformers.ViTModel`` closely enough that
``load_hf_vit_state`` can copy a Hugging Face checkpoint (e.g. google/vit-base-patch16-224-in21k) into it.
"""

from __future__ import annotations

import contextlib
import math
import os
import typing
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from vpnav.fileio import replace_dir, staging_dir

LN_EPS = 1e-6


class Attention(nn.Module):
    """Multi-head attention of ``x`` over ``context`` (itself when None).

    ``mask`` is broadcastable to (B, h, L, S): bool (True = may attend) or float (added to the logits).
    ``kv`` = ``self.kv(context)`` precomputed (B, S, 2D) replaces ``context`` when a context is reused across
    calls (VPNet's prompt tokens at every navigation step).
    """

    def __init__(self, dim: int, n_heads: int, dropout: float = 0.0, context_dim: int | None = None):
        super().__init__()
        if dim % n_heads:
            raise ValueError(f"width {dim} is not divisible by {n_heads} heads")
        self.n_heads = n_heads
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(context_dim or dim, 2 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, context: Tensor | None = None, mask: Tensor | None = None,
                kv: Tensor | None = None) -> Tensor:
        B, L, D = x.shape
        if kv is None:
            kv = self.kv(x if context is None else context)  # (B, S, 2D)
        S = kv.shape[1]
        h = self.n_heads
        q = self.q(x).view(B, L, h, D // h).transpose(1, 2)  # (B, h, L, d)
        k, v = kv.view(B, S, 2, h, D // h).permute(2, 0, 3, 1, 4)  # 2 x (B, h, S, d)
        if mask is not None and mask.dtype != torch.bool:
            mask = mask.to(q.dtype)  # SDPA wants an additive mask in the query's dtype (bf16 under autocast)
        dropout = self.dropout if self.training else 0.0
        if q.device.type == "cpu" and torch.is_grad_enabled() and (q.dtype != torch.float32 or dropout > 0):
            out = explicit_attention(q, k, v, mask, dropout)
        else:
            out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout)
        return self.proj(out.transpose(1, 2).reshape(B, L, D))  # (B, L, D)


def run_layer(layer: nn.Module, checkpointed: bool, *args: Tensor | None) -> Tensor:
    """``layer(*args)``; with ``checkpointed`` while autograd records, under gradient checkpointing: the layer's
    activations are recomputed in the backward pass instead of kept (same dropout masks and autocast, so the
    same loss and gradients, for about one more forward pass of the layer)."""
    if checkpointed and torch.is_grad_enabled():
        return checkpoint(layer, *args, use_reentrant=False)
    return layer(*args)


def explicit_attention(q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None, dropout: float = 0.0) -> Tensor:
    """softmax(q k^T / sqrt(d) + mask) v with SDPA's arguments ((B, h, L, d) queries, (B, h, S, d) keys and
    values, a bool or additive mask broadcastable to (B, h, L, S) in the queries' dtype, dropout on the weights).
    The softmax runs in the scores' dtype (its kernels accumulate in fp32), so autograd keeps one bf16 copy of the
    weights under autocast instead of an fp32 and a bf16 one."""
    scores = (q * (1.0 / math.sqrt(q.shape[-1]))) @ k.transpose(-2, -1)  # (B, h, L, S)
    if mask is not None:
        scores = scores.masked_fill(~mask, -math.inf) if mask.dtype == torch.bool else scores + mask
    return F.dropout(scores.softmax(-1), dropout) @ v


class MLP(nn.Module):
    """Position-wise feed-forward network: Linear -> GELU -> Linear."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.drop(self.fc2(F.gelu(self.fc1(x))))


class TransformerBlock(nn.Module):
    """Pre-norm self-attention block: x + Attn(LN(x)), then x + MLP(LN(x))."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0):
        super().__init__()
        self.ln_attn = nn.LayerNorm(dim, eps=LN_EPS)
        self.attn = Attention(dim, n_heads, dropout)
        self.ln_mlp = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        x = x + self.drop(self.attn(self.ln_attn(x), mask=mask))
        return x + self.mlp(self.ln_mlp(x))


class TransformerEncoder(nn.Module):
    """A stack of pre-norm blocks with a final LayerNorm; ``checkpoint``: each block under gradient
    checkpointing (see run_layer)."""

    def __init__(self, dim: int, n_layers: int, n_heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0,
                 checkpoint: bool = False):
        super().__init__()
        self.blocks = nn.ModuleList(TransformerBlock(dim, n_heads, mlp_ratio, dropout) for _ in range(n_layers))
        self.ln_out = nn.LayerNorm(dim, eps=LN_EPS)
        self.checkpoint = checkpoint

    def forward(self, x: Tensor, mask: Tensor | None = None) -> Tensor:
        for block in self.blocks:
            x = run_layer(block, self.checkpoint, x, mask)
        return self.ln_out(x)


Stem = Literal["patch", "conv"]  # ViTConfig.stem
STEMS: tuple[str, ...] = typing.get_args(Stem)


class ConvStem(nn.Module):
    """A convolutional patch embedding (Xiao et al. 2021, "Early convolutions help transformers see better"):
    three 3x3 stride-2 convolutions (widths D/4, D/2, D, each GroupNorm + GELU) to a stride-8 map, then a
    (p/8)-stride convolution to the patch grid. (M, 3, S, S) -> tokens (M, D, S/p, S/p) and the stride-8 map
    (M, D, S/8, S/8), which readers of fine detail can sample."""

    def __init__(self, dim: int, patch_size: int):
        super().__init__()
        if patch_size % 8 or dim % 4:
            raise ValueError(f"a convolutional stem needs a patch size divisible by 8 and a width by 4, got "
                             f"{patch_size} and {dim}")
        layers: list[nn.Module] = []
        width = 3
        for out in (dim // 4, dim // 2, dim):
            layers += [nn.Conv2d(width, out, 3, stride=2, padding=1), nn.GroupNorm(1, out, eps=LN_EPS), nn.GELU()]
            width = out
        self.fine = nn.Sequential(*layers)
        self.coarse = nn.Conv2d(dim, dim, patch_size // 8, stride=patch_size // 8)

    def forward(self, images: Tensor) -> tuple[Tensor, Tensor]:
        fine = self.fine(images)  # (M, D, S/8, S/8)
        return self.coarse(fine), fine


@dataclass
class ViTConfig:
    image_size: int = 224
    patch_size: int = 16
    dim: int = 768
    n_layers: int = 12
    n_heads: int = 12
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    grad_checkpoint: bool = False  # gradient checkpointing of every block (memory for compute)
    stem: Stem = "patch"  # patch embedding: "patch" (one p x p convolution, as ViT-B/16) or "conv" (ConvStem)

    @property
    def n_tokens(self) -> int:
        """Tokens per image: one class token plus the patch grid."""
        return 1 + (self.image_size // self.patch_size) ** 2


class ViT(nn.Module):
    """Vision Transformer over (M, 3, S, S) images in [0, 1] -> (M, T, D) tokens (class token first, final LN).

    Pixels are normalised with mean 0.5 and std 0.5 per channel, as the in21k ViT checkpoints expect. The class
    token and position embeddings start at zero: the owning model initialises its weights (see VPNet) or copies
    them from a checkpoint (``load_hf_vit_state``). ``forward_with_fine`` also returns the convolutional stem's
    stride-8 map (None with the plain patch embedding).
    """

    def __init__(self, cfg: ViTConfig):
        super().__init__()
        if cfg.image_size % cfg.patch_size:
            raise ValueError(f"image size {cfg.image_size} is not a multiple of patch size {cfg.patch_size}")
        if cfg.stem not in STEMS:
            raise ValueError(f"unknown ViT stem {cfg.stem!r} (expected one of {', '.join(STEMS)})")
        self.cfg = cfg
        self.patch = (ConvStem(cfg.dim, cfg.patch_size) if cfg.stem == "conv"
                      else nn.Conv2d(3, cfg.dim, kernel_size=cfg.patch_size, stride=cfg.patch_size))
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.n_tokens, cfg.dim))
        self.drop = nn.Dropout(cfg.dropout)
        self.encoder = TransformerEncoder(cfg.dim, cfg.n_layers, cfg.n_heads, cfg.mlp_ratio, cfg.dropout,
                                          cfg.grad_checkpoint)

    def forward(self, images: Tensor) -> Tensor:
        return self.forward_with_fine(images)[0]  # (M, T, D)

    def forward_with_fine(self, images: Tensor) -> tuple[Tensor, Tensor | None]:
        """Tokens (M, T, D) and the stem's stride-8 map (M, D, S/8, S/8) or None."""
        M, _, S, _ = images.shape
        if S != self.cfg.image_size or images.shape[-1] != S:
            raise ValueError(f"expected {self.cfg.image_size} px square images, got {tuple(images.shape[-2:])}")
        x, fine = self.patch(images * 2.0 - 1.0), None  # (M, D, S/p, S/p)
        if isinstance(x, tuple):
            x, fine = x
        x = x.flatten(2).transpose(1, 2)  # (M, P, D)
        x = torch.cat([self.cls_token.expand(M, -1, -1).to(x.dtype), x], dim=1) + self.pos_embed.to(x.dtype)
        return self.encoder(self.drop(x)), fine


# Per-layer parameter names of transformers.ViTModel: transformers 4.x, then the 5.x layout.
_HF_LAYER_LAYOUTS = (
    dict(layer="encoder.layer.{i}.", q="attention.attention.query", k="attention.attention.key",
         v="attention.attention.value", proj="attention.output.dense", ln_attn="layernorm_before",
         ln_mlp="layernorm_after", fc1="intermediate.dense", fc2="output.dense"),
    dict(layer="layers.{i}.", q="attention.q_proj", k="attention.k_proj", v="attention.v_proj",
         proj="attention.o_proj", ln_attn="layernorm_before", ln_mlp="layernorm_after", fc1="mlp.fc1", fc2="mlp.fc2"),
)

# (layout role, our module) pairs copied as they are.
_SAME_SHAPE_MODULES = (("proj", "attn.proj"), ("ln_attn", "ln_attn"), ("ln_mlp", "ln_mlp"), ("fc1", "mlp.fc1"),
                       ("fc2", "mlp.fc2"))


def _hf_key_pairs(vit: ViT, names: dict[str, str]) -> list[tuple[str, tuple[str, ...]]]:
    """Each parameter of ``vit`` beside the ``transformers.ViTModel`` parameters it holds, in the layout
    ``names`` (one of _HF_LAYER_LAYOUTS); ``attn.kv`` holds the key and the value projections, concatenated."""
    pairs: list[tuple[str, tuple[str, ...]]] = [
        ("patch.weight", ("embeddings.patch_embeddings.projection.weight",)),
        ("patch.bias", ("embeddings.patch_embeddings.projection.bias",)),
        ("cls_token", ("embeddings.cls_token",)),
        ("pos_embed", ("embeddings.position_embeddings",)),
        ("encoder.ln_out.weight", ("layernorm.weight",)),
        ("encoder.ln_out.bias", ("layernorm.bias",)),
    ]
    for i in range(vit.cfg.n_layers):
        hf, ours = names["layer"].format(i=i), f"encoder.blocks.{i}."
        for part in ("weight", "bias"):
            pairs.append((ours + f"attn.q.{part}", (hf + names["q"] + f".{part}",)))
            pairs.append((ours + f"attn.kv.{part}", (hf + names["k"] + f".{part}", hf + names["v"] + f".{part}")))
            pairs += [(ours + f"{module}.{part}", (hf + names[role] + f".{part}",))
                      for role, module in _SAME_SHAPE_MODULES]
    return pairs


def _hf_layout(keys: typing.Collection[str]) -> dict[str, str] | None:
    """The layout (of _HF_LAYER_LAYOUTS) of a ViTModel state dict's keys, None when it has no encoder layers."""
    return next((n for n in _HF_LAYER_LAYOUTS if n["layer"].format(i=0) + n["q"] + ".weight" in keys), None)


def _check_plain_stem(vit: ViT) -> None:
    if vit.cfg.stem != "patch":
        raise ValueError(f"Hugging Face ViT weights need the plain patch embedding, not the {vit.cfg.stem!r} stem")


def load_hf_vit_state(vit: ViT, hf_state: dict[str, Tensor]) -> None:
    """Copy a ``transformers.ViTModel`` state dict (4.x or 5.x parameter names, optional ``vit.`` prefix) into
    ``vit``. Raises KeyError for a missing key and ValueError for another depth, image or patch size."""
    _check_plain_stem(vit)
    src = {k.removeprefix("vit."): v for k, v in hf_state.items()}
    names = _hf_layout(src)
    if names is None:
        raise KeyError("no ViT encoder layers in the checkpoint")
    extra = names["layer"].format(i=vit.cfg.n_layers) + names["q"] + ".weight"
    if extra in src:
        raise ValueError(f"the checkpoint has more than the model's {vit.cfg.n_layers} layers")
    mapping = {ours: torch.cat([src[key] for key in theirs], 0) for ours, theirs in _hf_key_pairs(vit, names)}
    own = vit.state_dict()
    for key, value in mapping.items():
        if own[key].shape != value.shape:
            raise ValueError(f"{key}: checkpoint shape {tuple(value.shape)} != model shape {tuple(own[key].shape)}")
    vit.load_state_dict(mapping)


def save_hf_vit(vit: ViT, folder: str | os.PathLike) -> None:
    """Write ``vit`` as a ``transformers.ViTModel`` folder (``save_pretrained``: config.json and the weights, in
    the installed transformers' layout), which ``load_hf_vit_state`` and ``ViTModel.from_pretrained`` read back.
    The folder appears whole or not at all. Raises ValueError for the convolutional stem."""
    from transformers import ViTConfig as HFViTConfig  # imported here: only this path needs transformers
    from transformers import ViTModel

    _check_plain_stem(vit)
    cfg = vit.cfg
    hf = ViTModel(HFViTConfig(hidden_size=cfg.dim, num_hidden_layers=cfg.n_layers, num_attention_heads=cfg.n_heads,
                              intermediate_size=int(cfg.dim * cfg.mlp_ratio), image_size=cfg.image_size,
                              patch_size=cfg.patch_size, hidden_act="gelu", layer_norm_eps=LN_EPS, qkv_bias=True,
                              hidden_dropout_prob=cfg.dropout, attention_probs_dropout_prob=cfg.dropout),
                  add_pooling_layer=False)
    names = _hf_layout(hf.state_dict())
    assert names is not None, "a ViTModel has encoder layers"
    own = vit.state_dict()
    state: dict[str, Tensor] = {}
    for ours, theirs in _hf_key_pairs(vit, names):
        state.update(zip(theirs, own[ours].detach().cpu().chunk(len(theirs), 0), strict=True))
    hf.load_state_dict({key: value.contiguous() for key, value in state.items()})
    with without_hf_progress_bars(), staging_dir(folder) as staging:
        hf.save_pretrained(str(staging))
        replace_dir(staging, folder)


@contextlib.contextmanager
def without_hf_progress_bars() -> Iterator[None]:
    """transformers' own progress bars off (reading or writing one small ViT needs none amid vpnav's)."""
    from transformers.utils import logging as hf_logging

    shown = hf_logging.is_progress_bar_enabled()
    hf_logging.disable_progress_bar()
    try:
        yield
    finally:
        if shown:
            hf_logging.enable_progress_bar()
