"""VPNet: the Visual Prompt Navigation network for the discrete setting (paper section "VPNet" and its appendix).

DUET with the instruction replaced by top-view maps carrying a drawn route, in three stages: ``encode_prompts``
(once per episode), ``encode_panorama`` (once per visit) and ``forward`` (every step, pure tensors: ``StepInputs``
-> ``VPNetOutput``). The episode memory and the policy interface are in vpnav.models.vpnet_policy, the route
reader in vpnav.models.route_reader; the design notes in docs/architecture.md ("VPNet").

Shapes: B episodes, K floor images, T tokens per image, L = K*T prompt tokens, V view tokens per panorama,
N = 1 + nodes (stop first), H hidden width, P = POS_DIM position features, h heads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, cast

import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn

from vpnav.checks import check_field_kinds, first_failure
from vpnav.errors import VpnavError
from vpnav.models.route_reader import TURNS, RouteQueries, RouteReader, RouteReading
from vpnav.models.vit import (
    LN_EPS,
    MLP,
    Attention,
    Stem,
    TransformerEncoder,
    ViT,
    ViTConfig,
    load_hf_vit_state,
    run_layer,
    without_hf_progress_bars,
)

POS_DIM = 6  # node position features: sin/cos heading, sin/cos elevation, straight-line and path distance
ANGLE_DIM = 4  # view direction features: sin/cos heading, sin/cos elevation
NUM_NAV_TYPES = 2  # 0 = the view leads nowhere, 1 = the view sees a navigable neighbour


# --------------------------------------------------------------------------------------------------------------
# Configuration
# --------------------------------------------------------------------------------------------------------------


@dataclass
class VPNetConfig:
    """Sizes of VPNet; ``VPNetConfig.preset("small" | "paper", **overrides)`` gives the two standard ones."""

    hidden: int = 768  # width of every encoder (the paper uses 768 throughout)
    n_heads: int = 12
    mlp_ratio: float = 4.0
    dropout: float = 0.1  # in the panorama, cross-modal and head layers (DUET's 0.1)
    prompt_dropout: float = 0.0  # inside the prompt ViT (0, as the config of google/vit-base-patch16-224-in21k)
    image_size: int = 224  # prompt images are S x S
    patch_size: int = 16
    prompt_layers: int = 12  # visual prompt encoder (ViT)
    pano_layers: int = 2  # panoramic view encoder
    graph_layers: int = 4  # graph-aware cross-modal encoder
    local_layers: int = 4  # local cross-modal encoder
    local_branch: bool = True  # the local branch and the dynamic fusion (Eq. 11-12); VPNet-CE has none (paper)
    view_feature_dim: int = 768  # per-view visual feature size (0: no visual features, geometry only)
    max_floors: int | None = None  # keep only the last k floor images (the paper's code keeps 2); None = all
    max_floor_positions: int = 8  # size of the order embedding table b_k
    max_steps: int = 100  # size of the step embedding table; later steps share the last entry
    distance_scale: float = 30.0  # metres per unit in distance features (DUET divides by 30 m)
    prompt_stem: Stem = "patch"  # the ViT's patch embedding: "patch" (ViT-B/16's) or "conv" (vit.ConvStem)
    route_tokens: int = 0  # route reader (beyond the paper): moves read from the prompt, end included; 0 = off
    route_cells: int = 4  # route reader: position cells per patch side (16 px patches, 4 -> 4 px cells)
    route_refine_start: bool = False  # route reader: one pointer step from the start head's guess places the start
    route_turns: int = 1  # route reader, in eval mode: decode the route from the prompt turned by 1, 2 (0 and 180
    # degrees) or 4 quarter turns, averaging the reader's scores at every step (a reader trained on turned prompts)
    route_patch_head: bool = False  # route reader: a linear head on every patch token names the drawn move
    # crossing it and that move's direction (`vpnav pretrain prompt`: routes readable from the tokens themselves)
    undrawn_start_angle: float = 0.0  # with the route reader and the compass (beyond the paper; inference only):
    # an arrow fits a move when they are this many degrees apart or less; when no neighbour of the start fits the
    # first arrow read, the drawn route is taken to begin at a neighbour (its first arrow missing, drop-first
    # noise), and where it begins is tested on the next arrows as the agent arrives (Navigator); 0 = off
    prompt_repair: bool = False  # mend the prompt's salt-and-pepper pixels before encoding (beyond the paper): in an
    # image with more than 1 % pure white pixels, every pure white or black one takes its 3 x 3 neighbours' mean
    grad_checkpoint: Literal["none", "prompt", "all"] = "none"  # gradient checkpointing: "none", "prompt" (the
    # ViT) or "all" (every encoder)
    kind: str = "vpnet"  # the policy these sizes build (vpnav.models.policy.POLICIES); another one reads the sizes
    # it has (e.g. hidden, view_feature_dim)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> VPNetConfig:
        """A named configuration with field overrides; unknown names or fields raise VpnavError."""
        if name not in PRESETS:
            raise VpnavError(f"unknown VPNet config {name!r}; choose one of {', '.join(PRESETS)}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise VpnavError(f"unknown VPNet config field(s) {', '.join(unknown)}")
        return replace(PRESETS[name], **overrides)

    def __post_init__(self) -> None:
        check_field_kinds(self, "VPNet config")
        first_failure("VPNet config", [
            (self.hidden >= 1 and self.n_heads >= 1 and self.hidden % self.n_heads == 0,
             f"hidden ({self.hidden}) must be a positive multiple of n_heads ({self.n_heads})"),
            (self.mlp_ratio > 0, "mlp_ratio must be positive"),
            (0 <= self.dropout <= 1 and 0 <= self.prompt_dropout <= 1, "dropout and prompt_dropout must lie in [0, 1]"),
            (self.image_size >= 1 and self.patch_size >= 1 and self.image_size % self.patch_size == 0,
             f"image_size ({self.image_size}) must be a positive multiple of patch_size ({self.patch_size})"),
            (self.prompt_stem != "conv" or (self.patch_size % 8 == 0 and self.hidden % 4 == 0),
             "prompt_stem=conv needs a patch_size divisible by 8 and a hidden width divisible by 4"),
            (min(self.prompt_layers, self.pano_layers, self.graph_layers, self.local_layers) >= 0,
             "prompt_layers, pano_layers, graph_layers and local_layers must be >= 0"),
            (self.view_feature_dim >= 0 and self.route_tokens >= 0, "view_feature_dim and route_tokens must be >= 0"),
            (self.max_floors is None or self.max_floors >= 1, "max_floors must be None (all) or at least 1"),
            (min(self.max_floor_positions, self.max_steps, self.route_cells) >= 1,
             "max_floor_positions, max_steps and route_cells must be at least 1"),
            (self.distance_scale > 0, "distance_scale must be positive"),
            (self.route_turns in TURNS, f"route_turns must be one of {', '.join(map(str, TURNS))}"),
            (self.route_turns == 1 or not self.route_refine_start, "route_turns > 1 needs route_refine_start=False"),
            (0 <= self.undrawn_start_angle < 180, "undrawn_start_angle must lie in [0, 180) degrees"),
        ])
        if self.route_tokens > 0 and self.max_floors is not None:
            raise VpnavError("the route reader (route_tokens > 0) needs max_floors=None (it reads every floor image)")

    def vit_config(self) -> ViTConfig:
        return ViTConfig(self.image_size, self.patch_size, self.hidden, self.prompt_layers, self.n_heads,
                         self.mlp_ratio, self.prompt_dropout, self.grad_checkpoint != "none", self.prompt_stem)


PRESETS: dict[str, VPNetConfig] = {
    # Trains from scratch on a 2-core CPU: 112 px prompts in 7 x 7 patches (50 tokens per floor) behind a
    # convolutional stem, and the route reader (up to 6 moves and the end, in 4 px cells), which reads every prompt in
    # its four quarter turns at inference; salt-and-pepper pixels are mended before encoding. Where the drawn route
    # begins (the start, or a neighbour when its first arrow is missing) is searched with 20-degree arrow fits.
    "small": VPNetConfig(hidden=128, n_heads=4, dropout=0.1, image_size=112, patch_size=16, prompt_layers=3,
                         pano_layers=1, graph_layers=2, local_layers=1, view_feature_dim=256, prompt_stem="conv",
                         route_tokens=7, route_turns=4, prompt_repair=True, undrawn_start_angle=20.0),
    # The paper: ViT-B/16 at 224 px, layers 12 / 2 / 4 / 4, hidden 768, DUET's 768-D ViT view features. The
    # ViT's activations are recomputed in the backward pass: 0.35 GiB less at batch 10 on a CPU (5.17 against
    # 5.52 GiB), the time within run-to-run noise (docs/benchmarks.md).
    "paper": VPNetConfig(grad_checkpoint="prompt"),
}


# --------------------------------------------------------------------------------------------------------------
# Inputs and outputs
# --------------------------------------------------------------------------------------------------------------


@dataclass
class PromptMemory:
    """Encoded visual prompts of a batch of episodes (computed once per episode), with every cross-modal layer's
    key/value projection of them, so a navigation step never touches the prompt tokens again."""

    tokens: Tensor  # (B, L, H) floor tokens in traversal order, order embeddings added, then the route tokens
    mask: Tensor  # (B, L) bool, True = a real floor's token
    graph_kv: tuple[Tensor, ...]  # per graph-aware layer: (B, L, 2H) keys and values of the prompt tokens
    local_kv: tuple[Tensor, ...]  # per local layer: (B, L, 2H)
    route: RouteReading | None = None  # what the route reader read, decoding (None without a reader)
    route_taught: RouteReading | None = None  # the reader teacher-forced at given waypoints (training), for its loss

    def select(self, index: Tensor) -> PromptMemory:
        """The episodes at ``index`` (a (B',) long tensor), e.g. those still running. index_select, not indexing:
        its backward is an index_add, several times faster on a CPU than indexing's accumulating index_put."""
        route, taught = (None if r is None else r.select(index) for r in (self.route, self.route_taught))
        return PromptMemory(self.tokens.index_select(0, index), self.mask.index_select(0, index),
                            tuple(kv.index_select(0, index) for kv in self.graph_kv),
                            tuple(kv.index_select(0, index) for kv in self.local_kv), route, taught)


@dataclass
class StepInputs:
    """One navigation step of a batch of episodes (vpnet_policy.collate_steps builds it); node 0 is the stop node."""

    node_feats: Tensor  # (B, N, H) mean contextual view per node (Eq. 5); row 0 is ignored (learned stop)
    node_step_ids: Tensor  # (B, N) long, visit order (1 = start node), 0 = never visited / stop / padding
    node_pos: Tensor  # (B, N, P) position relative to the current node (see relative_position_features)
    node_mask: Tensor  # (B, N) bool, True = a real node (stop included)
    visited_mask: Tensor  # (B, N) bool, True = visited or current (cannot be chosen); False for stop
    pair_dist: Tensor  # (B, N, N) shortest-path distances in the known graph, metres (0 for stop, padding)
    view_embeds: Tensor  # (B, V, H) the current node's contextual view tokens (encode_panorama)
    view_mask: Tensor  # (B, V) bool, True = a real view token
    view_to_node: Tensor  # (B, V) long, node index (>= 1) a navigable view leads to, 0 = not navigable
    route_lag: Tensor | None = None  # (B,) long: moves the drawn route lags the moves made (1: it begins one move
    # after the start, see VPNetConfig.undrawn_start_angle); None = 0


@dataclass
class VPNetOutput:
    """Scores over the global action space (B, N): index 0 = stop, masked actions are -inf."""

    global_logits: Tensor  # (B, N) global branch s^g' (Eq. 8, visited / current / padding masked)
    local_logits: Tensor  # (B, N) local branch mapped to the global space s^l' (Eq. 11)
    fused_logits: Tensor  # (B, N) sigma * global + (1 - sigma) * local (Eq. 12): the policy's logits
    sigma: Tensor  # (B, 1) fusion weight of the global branch
    view_logits: Tensor  # (B, 1 + V) local scores before mapping: stop, then views (non-navigable -inf)
    node_embeds: Tensor = field(repr=False)  # (B, N, H) graph-aware node representations

    def select(self, index: Tensor) -> VPNetOutput:
        """The rows at ``index`` (a (B',) long tensor)."""
        return VPNetOutput(**{f.name: getattr(self, f.name).index_select(0, index) for f in fields(self)})


# --------------------------------------------------------------------------------------------------------------
# Position and direction features
# --------------------------------------------------------------------------------------------------------------


def angle_features(heading: Tensor, elevation: Tensor) -> Tensor:
    """(..., 4) = (sin h, cos h, sin e, cos e) of relative headings and elevations (radians)."""
    return torch.stack([heading.sin(), heading.cos(), elevation.sin(), elevation.cos()], dim=-1)


def relative_position_features(node_xyz: Tensor, current_xyz: Tensor, heading: float | Tensor,
                               path_dist: Tensor) -> Tensor:
    """(..., n, P) position of each node seen from the current node: angle features of its direction relative to
    the agent's heading (heading = atan2(dx, dy), as vpnav.world.geometry), straight-line and path distance (m).
    node_xyz (..., n, 3), current_xyz (..., 1, 3), heading a float or (..., 1), path_dist (..., n)."""
    delta = node_xyz - current_xyz  # (..., n, 3)
    horizontal = torch.linalg.vector_norm(delta[..., :2], dim=-1)
    rel_heading = torch.atan2(delta[..., 0], delta[..., 1]) - heading
    rel_elevation = torch.atan2(delta[..., 2], horizontal)
    straight = torch.linalg.vector_norm(delta, dim=-1)
    return torch.cat([angle_features(rel_heading, rel_elevation), straight[..., None], path_dist[..., None]], dim=-1)


# --------------------------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------------------------


class CrossModalLayer(nn.Module):
    """x + CrossAttn(LN(x), prompt), then x + SelfAttn(LN(x)) (graph-aware when given an additive bias), then
    x + MLP(LN(x))."""

    def __init__(self, dim: int, n_heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.ln_cross = nn.LayerNorm(dim, eps=LN_EPS)
        self.cross = Attention(dim, n_heads, dropout)
        self.ln_self = nn.LayerNorm(dim, eps=LN_EPS)
        self.self_attn = Attention(dim, n_heads, dropout)
        self.ln_mlp = nn.LayerNorm(dim, eps=LN_EPS)
        self.mlp = MLP(dim, int(dim * mlp_ratio), dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, prompt_kv: Tensor, prompt_mask: Tensor, self_mask: Tensor | None) -> Tensor:
        x = x + self.drop(self.cross(self.ln_cross(x), mask=prompt_mask, kv=prompt_kv))  # (B, Q, H) attends L
        x = x + self.drop(self.self_attn(self.ln_self(x), mask=self_mask))  # (B, Q, H)
        return x + self.mlp(self.ln_mlp(x))


class CrossModalEncoder(nn.Module):
    """A stack of CrossModalLayers with a final LayerNorm; ``checkpoint``: each layer under gradient checkpointing
    (vpnav.models.vit.run_layer)."""

    def __init__(self, dim: int, n_layers: int, n_heads: int, mlp_ratio: float, dropout: float,
                 checkpoint: bool = False):
        super().__init__()
        self.layers = nn.ModuleList(CrossModalLayer(dim, n_heads, mlp_ratio, dropout) for _ in range(n_layers))
        self.ln_out = nn.LayerNorm(dim, eps=LN_EPS)
        self.checkpoint = checkpoint

    def project_prompt(self, prompt: Tensor) -> tuple[Tensor, ...]:
        """Each layer's key/value projection (B, L, 2H) of the prompt tokens (B, L, H)."""
        layers = cast("Sequence[CrossModalLayer]", self.layers)  # what __init__ put in the (untyped) ModuleList
        return tuple(layer.cross.kv(prompt) for layer in layers)

    def forward(self, x: Tensor, prompt_kv: Sequence[Tensor], prompt_mask: Tensor,
                self_mask: Tensor | None) -> Tensor:
        for layer, kv in zip(self.layers, prompt_kv, strict=True):
            x = run_layer(layer, self.checkpoint, x, kv, prompt_mask, self_mask)
        return self.ln_out(x)


class ScoreHead(nn.Module):
    """The 2-layer FFN of Eq. 8 (DUET's ClsPrediction): Linear -> ReLU -> LN -> Linear to one score."""

    def __init__(self, dim: int, in_dim: int | None = None):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim or dim, dim), nn.ReLU(), nn.LayerNorm(dim, eps=LN_EPS),
                                 nn.Linear(dim, 1))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x).squeeze(-1)  # (...,)


class VPNet(nn.Module):
    """The VPNet network (data flow: docs/architecture.md, "VPNet"; its policy: vpnet_policy.VPNetPolicy)."""

    pos_scale: Tensor  # (POS_DIM,) a buffer: the scale of each node position feature

    def __init__(self, cfg: VPNetConfig, seed: int = 0):
        super().__init__()
        self.cfg = cfg
        H = cfg.hidden
        # Visual prompt encoder (Eq. 1-2).
        self.vit = ViT(cfg.vit_config())
        self.floor_order = nn.Embedding(cfg.max_floor_positions, H)
        # Route reader (beyond the paper, off in `paper`): the drawn route as R move tokens.
        self.route_reader = RouteReader(cfg) if cfg.route_tokens > 0 else None
        # Panoramic view encoder (Eq. 3-4).
        self.view_proj = nn.Linear(cfg.view_feature_dim, H) if cfg.view_feature_dim > 0 else None
        self.view_dir = nn.Linear(ANGLE_DIM, H)
        self.nav_type = nn.Embedding(NUM_NAV_TYPES, H)
        self.ln_view = nn.LayerNorm(H, eps=LN_EPS)
        self.drop_view = nn.Dropout(cfg.dropout)
        checkpointed = cfg.grad_checkpoint == "all"
        self.pano_encoder = TransformerEncoder(H, cfg.pano_layers, cfg.n_heads, cfg.mlp_ratio, cfg.dropout,
                                               checkpointed)
        # Node embeddings (Eq. 5) and the graph-aware cross-modal encoder (Eq. 6-8).
        self.stop_node = nn.Parameter(torch.zeros(H))
        self.step_embed = nn.Embedding(cfg.max_steps, H)
        self.node_pos = nn.Sequential(nn.Linear(POS_DIM, H), nn.LayerNorm(H, eps=LN_EPS))
        self.graph_dist = nn.Linear(1, cfg.n_heads)  # E W_d: an affine function of the distance per head
        self.graph_encoder = CrossModalEncoder(H, cfg.graph_layers, cfg.n_heads, cfg.mlp_ratio, cfg.dropout,
                                               checkpointed)
        self.global_head = ScoreHead(H)
        # Local branch and dynamic fusion (Eq. 11-12), unless the global branch acts alone (VPNet-CE).
        self.stop_view: nn.Parameter | None = None
        self.local_encoder: CrossModalEncoder | None = None
        self.local_head: ScoreHead | None = None
        self.fuse_head: ScoreHead | None = None
        if cfg.local_branch:
            self.stop_view = nn.Parameter(torch.zeros(H))
            self.local_encoder = CrossModalEncoder(H, cfg.local_layers, cfg.n_heads, cfg.mlp_ratio, cfg.dropout,
                                                   checkpointed)
            self.local_head = ScoreHead(H)
            self.fuse_head = ScoreHead(H, in_dim=2 * H)
        pos_scale = torch.tensor([1.0] * ANGLE_DIM + [1.0 / cfg.distance_scale] * (POS_DIM - ANGLE_DIM))
        self.register_buffer("pos_scale", pos_scale, persistent=False)
        self.init_weights(seed)

    def init_weights(self, seed: int) -> None:
        """BERT/ViT-style initialisation from ``seed`` (no global random state): weights ~ N(0, 0.02) truncated,
        biases 0, LayerNorms 1 / 0."""
        generator = torch.Generator().manual_seed(seed)
        norm_params = {id(p) for m in self.modules() if isinstance(m, nn.LayerNorm) for p in m.parameters()}
        with torch.no_grad():
            for name, p in self.named_parameters():
                if p.is_meta:
                    continue
                if id(p) in norm_params:
                    p.fill_(1.0 if name.endswith("weight") else 0.0)
                elif name.endswith("bias"):
                    p.zero_()
                else:
                    values = torch.empty(p.shape, dtype=p.dtype)
                    nn.init.trunc_normal_(values, std=0.02, a=-0.04, b=0.04, generator=generator)
                    p.copy_(values)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    # --- stage 1: prompts (once per episode) ---------------------------------------------------------------

    def encode_prompts(self, images: Tensor, floor_mask: Tensor, route_queries: RouteQueries | None = None
                       ) -> PromptMemory:
        """Encode each episode's floor images in traversal order.

        images: (B, K, 3, S, S) float in [0, 1] or uint8; floor_mask: (B, K) bool, True = a real image, real
        images first. With ``cfg.max_floors`` = k only the last k real images of each episode are kept.
        The route tokens always come from decoding the route, as at inference; ``route_queries`` (training) add
        the reader's teacher-forced reading for its loss (``route_taught``).
        """
        tokens, fine, floor_mask = self._floor_tokens(images, floor_mask)  # (B, K, T, H), ..., (B, K)
        B, K, T, H = tokens.shape
        route = taught = None
        if self.route_reader is not None:
            route = self.route_reader(tokens[:, :, 1:], fine, turned=self._turned_floors(images, floor_mask),
                                      floors=floor_mask.sum(1))
            if route_queries is not None:
                taught = self.route_reader(tokens[:, :, 1:], fine, route_queries)
        tokens = tokens.reshape(B, K * T, H)  # Eq. 2
        mask = floor_mask.repeat_interleave(T, dim=1)  # (B, K*T)
        if route is not None:
            tokens = torch.cat([tokens, route.tokens.to(tokens.dtype)], dim=1)  # (B, K*T + R, H)
            mask = F.pad(mask, (0, self.cfg.route_tokens), value=True)
        local_kv = () if self.local_encoder is None else self.local_encoder.project_prompt(tokens)
        return PromptMemory(tokens, mask, self.graph_encoder.project_prompt(tokens), local_kv, route, taught)

    def _turned_floors(self, images: Tensor, floor_mask: Tensor) -> list[tuple[int, Tensor, Tensor]]:
        """(k, patch tokens, fine maps) of the prompts turned by each of ``route_turns``' quarter turns but the
        first, for the reader's decoding (no gradients: they only choose the moves); one ViT pass for all. Only in
        eval mode: training rollouts decode the prompt as drawn (test-time augmentation, no training cost)."""
        turns = TURNS[self.cfg.route_turns][1:]
        if not turns or self.training:
            return []
        with torch.no_grad():
            turned = torch.cat([torch.rot90(images, k, dims=(-2, -1)) for k in turns])  # (n*B, K, 3, S, S)
            tokens, fine, _ = self._floor_tokens(turned, floor_mask.repeat(len(turns), 1))
        assert fine is not None, "a VPNet with a route reader has its fine maps"
        return [(k, t[:, :, 1:], f) for k, t, f in zip(turns, tokens.chunk(len(turns)), fine.chunk(len(turns)),
                                                          strict=True)]

    def read_route(self, images: Tensor, floor_mask: Tensor, route_queries: RouteQueries) -> RouteReading:
        """Only the route reader, teacher-forced at ``route_queries`` (route pretraining): no decoding, no
        projections for the navigation encoders."""
        if self.route_reader is None:
            raise ValueError("this VPNet has no route reader (route_tokens = 0)")
        tokens, fine, _ = self._floor_tokens(images, floor_mask)
        return self.route_reader(tokens[:, :, 1:], fine, route_queries)

    def _floor_tokens(self, images: Tensor, floor_mask: Tensor) -> tuple[Tensor, Tensor | None, Tensor]:
        """The ViT tokens of every kept floor image with its order embedding (Eq. 1), (B, K, T, H); the stem's
        stride-8 maps (B, K, H, S/8, S/8) when the route reader needs them (its patch tokens (B, K, H, S/p, S/p)
        with the plain patch embedding), else None; the kept floor mask."""
        if images.dim() != 5 or images.shape[:2] != floor_mask.shape:
            raise ValueError(f"images {tuple(images.shape)} and floor mask {tuple(floor_mask.shape)} do not match")
        B, K = floor_mask.shape
        floor_mask = floor_mask.bool()
        counts = floor_mask.sum(1)  # (B,)
        positions = torch.arange(K, device=floor_mask.device)
        if not torch.equal(floor_mask, positions[None, :] < counts[:, None]) or bool((counts == 0).any()):
            raise ValueError("every episode needs at least one floor image, real images first in the floor mask")
        if self.cfg.max_floors is not None and K > self.cfg.max_floors:
            K = self.cfg.max_floors
            start = (counts - K).clamp(min=0)  # (B,) first kept image
            keep = start[:, None] + torch.arange(K, device=images.device)[None, :]  # (B, K)
            floor_mask = keep < counts[:, None]
            images = images[torch.arange(B, device=images.device)[:, None], keep.clamp(max=images.shape[1] - 1)]
        if K > self.cfg.max_floor_positions:
            raise ValueError(f"{K} floor images exceed max_floor_positions={self.cfg.max_floor_positions}")
        if images.dtype == torch.uint8:
            images = images.float() / 255.0
        flat_mask = floor_mask.reshape(-1)  # (B*K,)
        real, real_fine = self.vit.forward_with_fine(images.reshape(B * K, *images.shape[2:])[flat_mask])
        T, H = real.shape[1:]  # real: (M, T, H), only the real images
        tokens = real.new_zeros(B * K, T, H)
        tokens[flat_mask] = real
        order = self.floor_order.weight[:K].to(real.dtype)  # (K, H): b_k
        tokens = tokens.view(B, K, T, H) + order[None, :, None, :] * floor_mask[:, :, None, None]  # Eq. 1
        fine = None
        if self.route_reader is not None and real_fine is not None:
            fine = real_fine.new_zeros(B * K, *real_fine.shape[1:])
            fine[flat_mask] = real_fine
            fine = fine.view(B, K, *fine.shape[1:])
        elif self.route_reader is not None:  # the plain patch embedding: the reader looks at the patch tokens
            G = self.cfg.image_size // self.cfg.patch_size
            fine = tokens[:, :, 1:].transpose(2, 3).reshape(B, K, H, G, G)
        return tokens, fine, floor_mask

    # --- stage 2: panoramas (once per visit) ------------------------------------------------------------------

    def encode_panorama(self, view_feats: Tensor, view_angles: Tensor, nav_types: Tensor,
                        view_mask: Tensor | None = None) -> Tensor:
        """Contextual view tokens (B, V, H) of panoramas.

        view_feats: (B, V, F) visual features; view_angles: (B, V, 4) angle_features of each view relative to the
        agent; nav_types: (B, V) long (0 not navigable, 1 navigable); view_mask: (B, V) bool for padded tokens.
        """
        x = self.view_dir(view_angles) + self.nav_type(nav_types)
        if self.view_proj is not None:
            x = x + self.view_proj(view_feats)
        x = self.drop_view(self.ln_view(x))  # Eq. 3
        mask = None if view_mask is None else view_mask[:, None, None, :]
        return self.pano_encoder(x, mask)  # Eq. 4

    # --- stage 3: one navigation step ----------------------------------------------------------------------

    def forward(self, prompt: PromptMemory, step: StepInputs) -> VPNetOutput:
        """Scores of every action (stop or a known unvisited node) for a batch of episodes at one step."""
        B, N, H = step.node_feats.shape
        dtype = step.node_feats.dtype
        is_stop = torch.arange(N, device=step.node_feats.device) == 0  # (N,)
        prompt_mask = prompt.mask[:, None, None, :]  # (B, 1, 1, L)

        # Global branch: node embeddings (Eq. 5), graph-aware cross-modal encoder (Eq. 6-7), scores (Eq. 8).
        steps = step.node_step_ids.clamp(max=self.cfg.max_steps - 1)
        x = torch.where(is_stop[None, :, None], self.stop_node.to(dtype), step.node_feats)  # (B, N, H)
        x = x + self.step_embed(steps) + self.node_pos(step.node_pos * self.pos_scale)
        route_now = self._route_now(prompt, step)  # (B, 1, H) or 0
        x = x + route_now
        dist = (step.pair_dist / self.cfg.distance_scale).unsqueeze(-1)  # (B, N, N, 1)
        graph_bias = self.graph_dist(dist).permute(0, 3, 1, 2)  # (B, h, N, N): E W_d
        graph_bias = graph_bias.masked_fill(~step.node_mask[:, None, None, :], -math.inf)
        nodes = self.graph_encoder(x, prompt.graph_kv, prompt_mask, graph_bias)  # (B, N, H)
        global_scores = self.global_head(nodes)  # (B, N)

        blocked = (~step.node_mask | step.visited_mask) & ~is_stop[None, :]  # (B, N): stop is always allowed
        global_logits = global_scores.masked_fill(blocked, -math.inf)
        if self.local_encoder is None or self.local_head is None or self.fuse_head is None or self.stop_view is None:
            # the global branch alone
            no_views = global_scores.new_full((B, 1 + step.view_embeds.shape[1]), -math.inf)
            return VPNetOutput(global_logits=global_logits, local_logits=global_logits, fused_logits=global_logits,
                               sigma=global_scores.new_ones(B, 1), view_logits=no_views, node_embeds=nodes)

        # Local branch: the current node's views (stop token first) against the prompt.
        views = torch.cat([self.stop_view.to(step.view_embeds.dtype).expand(B, 1, H), step.view_embeds], 1)
        views = views + route_now
        view_valid = F.pad(step.view_mask, (1, 0), value=True)  # (B, 1 + V)
        views = self.local_encoder(views, prompt.local_kv, prompt_mask, view_valid[:, None, None, :])
        view_scores = self.local_head(views)  # (B, 1 + V)
        navigable = F.pad(step.view_to_node > 0, (1, 0), value=True) & view_valid  # (B, 1 + V), stop navigable
        local_scores = self._map_local_to_global(view_scores, step.view_to_node, step.visited_mask, N)  # Eq. 11

        # Dynamic fusion (Eq. 12) from the global and local stop tokens.
        sigma = torch.sigmoid(self.fuse_head(torch.cat([nodes[:, 0], views[:, 0]], dim=-1)))[:, None]  # (B, 1)
        fused_scores = sigma * global_scores + (1.0 - sigma) * local_scores
        return VPNetOutput(
            global_logits=global_logits,
            local_logits=local_scores.masked_fill(blocked, -math.inf),
            fused_logits=fused_scores.masked_fill(blocked, -math.inf),
            sigma=sigma,
            view_logits=view_scores.masked_fill(~navigable, -math.inf),
            node_embeds=nodes,
        )

    def _route_now(self, prompt: PromptMemory, step: StepInputs) -> Tensor | float:
        """The route reader's token of the move due now, (B, 1, H), or 0 without a reader. Every action reaches a
        node not visited before (visited nodes are masked), so the moves made so far are the visits minus one; a
        route that lags them (``route_lag`` k: it begins at the place k moves reach, or the agent made detours) is
        due that much later, its first move due at every step until then."""
        if prompt.route is None:
            return 0.0
        due = step.node_step_ids.max(1).values - 1  # (B,) the moves made
        if step.route_lag is not None:
            due = due - step.route_lag
        due = due.clamp(0, self.cfg.route_tokens - 1)
        rows = torch.arange(due.shape[0], device=due.device)
        return prompt.route.tokens[rows, due][:, None].to(step.node_feats.dtype)

    @staticmethod
    def _map_local_to_global(view_scores: Tensor, view_to_node: Tensor, visited_mask: Tensor, N: int) -> Tensor:
        """Eq. 11 (DUET's fuse): stop -> the local stop score; an unvisited neighbour -> the score of the view
        leading to it (the best one if several); any other node -> the backtrack score, the sum of the scores of
        the views leading to visited neighbours (0 when there are none). (B, 1 + V) -> (B, N), unmasked."""
        stop, scores = view_scores[:, :1], view_scores[:, 1:]  # (B, 1), (B, V)
        leads = view_to_node > 0  # (B, V)
        to_visited = leads & visited_mask.gather(1, view_to_node)
        forward = leads & ~to_visited
        backtrack = torch.where(to_visited, scores, 0.0).sum(1, keepdim=True)  # (B, 1)
        lowest = torch.finfo(scores.dtype).min
        neighbour = scores.new_zeros(scores.shape[0], N).scatter_reduce(
            1, view_to_node, torch.where(forward, scores, lowest), reduce="amax", include_self=False)  # (B, N)
        is_neighbour = scores.new_zeros(scores.shape[0], N).scatter_add(1, view_to_node, forward.to(scores.dtype)) > 0
        mapped = torch.where(is_neighbour, neighbour, backtrack)
        return torch.cat([stop, mapped[:, 1:]], dim=1)


def build_vpnet(config: str | VPNetConfig = "small", seed: int = 0, **overrides: Any) -> VPNet:
    """A VPNet from a preset name (with field overrides) or a config."""
    cfg = VPNetConfig.preset(config, **overrides) if isinstance(config, str) else replace(config, **overrides)
    return VPNet(cfg, seed=seed)


def load_pretrained_vit(model: VPNet, folder: str | Path) -> None:
    """Copy a local Hugging Face ViT checkpoint (e.g. google/vit-base-patch16-224-in21k saved with
    ``save_pretrained``) into the prompt encoder. Nothing is downloaded; a missing or unfit folder raises
    VpnavError."""
    from transformers import ViTModel  # imported here: only this path needs transformers

    folder = Path(folder)
    if not (folder / "config.json").is_file():
        raise VpnavError(f"no ViT checkpoint in {folder} (config.json missing)")
    try:
        with without_hf_progress_bars():
            hf = ViTModel.from_pretrained(str(folder), local_files_only=True, add_pooling_layer=False)
    except (OSError, ValueError) as err:
        raise VpnavError(f"cannot read the ViT checkpoint in {folder}: {err}") from err
    try:
        load_hf_vit_state(model.vit, hf.state_dict())
    except (KeyError, ValueError) as err:
        raise VpnavError(f"the ViT checkpoint in {folder} does not fit the prompt encoder: {err}") from err
