"""VPNet: the Visual Prompt Navigation network for the discrete setting (paper section "VPNet" and its appendix).

VPNet follows DUET (Chen et al. 2022, "Think Global, Act Local") with the instruction replaced by top-view maps
carrying a drawn route. One episode step runs in three stages:

1. ``encode_prompts`` (once per episode): a ViT encodes each floor image, the tokens of the k-th floor image
   get an order embedding b_k, and all floors are concatenated (Order-Aware Floor Concatenation, Eq. 1-2)
   -> ``PromptMemory`` (B, L = K*T, H) with a padding mask, plus each cross-modal layer's key/value projection
   of these tokens, so no step projects the prompt again.
2. ``encode_panorama`` (once per visited node): each view token is LN(Linear(feature) + Linear(direction) +
   navigability type embedding) and a small transformer contextualises the node's views (Eq. 3-4).
3. ``forward`` (every step): the node embeddings of the agent's known graph (Eq. 5) go through the
   graph-aware cross-modal encoder (cross-attention to the prompt, then self-attention whose logits add a
   learned function of the pairwise graph distances, Eq. 6-7) and a global score head (Eq. 8); the current
   node's views go through the local cross-modal encoder and a local score head; the local scores are mapped
   into the global action space with the backtrack score (Eq. 11) and fused with sigma = sigmoid(FFN([global
   stop token; local stop token])) (Eq. 12; a 2-layer FFN as in DUET, which gives the reference's 178.7 M).

The agent's known graph lives outside the model: ``NodeFeatureBank`` keeps the Eq. 5 view averages of one
episode, ``EpisodeGraph`` is what a graph memory hands over at a step, and ``collate_steps`` pads a batch of
them into ``StepInputs``, so the model's forward is pure tensors with no Python loop over nodes or episodes.

Conventions. Node index 0 of every per-step tensor is the stop node; nodes 1..n are the known graph. View
tokens are either the 36 views or DUET's layout (``panorama_tokens``: one token per candidate, so two neighbours
seen in the same view keep separate tokens, then the other views), padded with a mask. Angles are radians
relative to the agent's heading; distances are metres. All blocks are pre-norm (LN before attention and MLP, a
final LN per encoder), unlike DUET's post-norm BERT layers: pre-norm is the stabler choice from scratch and is
the layout of the ViT checkpoints. Logits are masked with -inf (not a large negative number)
so that masked actions have probability exactly 0.

Shapes: B episodes, K floor images, T tokens per image, L = K*T prompt tokens, V view tokens per panorama,
N = 1 + nodes (stop first), H hidden width, P = POS_DIM position features, h heads.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn
from torch.nn.utils.rnn import pad_sequence

from vpnav.checks import check_field_kinds, first_failure
from vpnav.errors import VpnavError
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
)

POS_DIM = 6  # node position features: sin/cos heading, sin/cos elevation, straight-line and path distance
ANGLE_DIM = 4  # view direction features: sin/cos heading, sin/cos elevation
NUM_NAV_TYPES = 2  # 0 = the view leads nowhere, 1 = the view sees a navigable neighbour
MOVE_ARROW, MOVE_NEXT_FLOOR, MOVE_END = 0, 1, 2  # route reader: what move r of the drawn route is
ROUTE_FREQS = 4  # route reader: Fourier frequencies of a patch's offset from the reading point
GLIMPSE = (-8.0, 0.0, 8.0)  # route reader: sample offsets (px, both axes) of its look at the stem's fine map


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
    view_feature_dim: int = 768  # per-view visual feature size (0: no visual features, geometry only)
    max_floors: int | None = None  # keep only the last k floor images (the paper's code keeps 2); None = all
    max_floor_positions: int = 8  # size of the order embedding table b_k
    max_steps: int = 100  # size of the step embedding table; later steps share the last entry
    distance_scale: float = 30.0  # metres per unit in distance features (DUET divides by 30 m)
    prompt_stem: Stem = "patch"  # the ViT's patch embedding: "patch" (ViT-B/16's) or "conv" (vit.ConvStem)
    route_tokens: int = 0  # route reader (beyond the paper): moves read from the prompt, end included; 0 = off
    route_cells: int = 4  # route reader: position cells per patch side (16 px patches, 4 -> 4 px cells)
    route_refine_start: bool = False  # route reader: one pointer step from the start head's guess places the start
    grad_checkpoint: Literal["none", "prompt", "all"] = "none"  # gradient checkpointing: "none", "prompt" (the
    # ViT) or "all" (every encoder)

    @classmethod
    def preset(cls, name: str, **overrides: object) -> VPNetConfig:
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
        ])
        if self.route_tokens > 0 and (self.prompt_stem != "conv" or self.max_floors is not None):
            raise VpnavError("the route reader (route_tokens > 0) needs prompt_stem=conv (it looks at the stem's "
                             "stride-8 map) and max_floors=None (it reads every floor image)")

    def vit_config(self) -> ViTConfig:
        return ViTConfig(self.image_size, self.patch_size, self.hidden, self.prompt_layers, self.n_heads,
                         self.mlp_ratio, self.prompt_dropout, self.grad_checkpoint != "none", self.prompt_stem)


PRESETS: dict[str, VPNetConfig] = {
    # Trains from scratch on a 2-core CPU: 112 px prompts in 7 x 7 patches (50 tokens per floor) behind a
    # convolutional stem, and the route reader (up to 6 moves and the end, in 4 px cells).
    "small": VPNetConfig(hidden=128, n_heads=4, dropout=0.1, image_size=112, patch_size=16, prompt_layers=3,
                         pano_layers=1, graph_layers=2, local_layers=1, view_feature_dim=256, prompt_stem="conv",
                         route_tokens=7),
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
        """The episodes at ``index`` (a (B',) long tensor), e.g. those still running."""
        route, taught = (None if r is None else r.select(index) for r in (self.route, self.route_taught))
        return PromptMemory(self.tokens[index], self.mask[index], tuple(kv[index] for kv in self.graph_kv),
                            tuple(kv[index] for kv in self.local_kv), route, taught)


@dataclass
class RouteQueries:
    """Teacher forcing of the route reader: where waypoint r of each episode's drawn route lies (training)."""

    image: Tensor  # (B, R) long, the floor image holding waypoint r
    xy: Tensor  # (B, R, 2) float, its pixel position in the model's image size (pixel centres at integers)
    valid: Tensor  # (B, R) bool, False past the route's last waypoint


@dataclass
class RouteReading:
    """The route reader's output for a batch of episodes (C position cells per image, R moves)."""

    start_logits: Tensor  # (B, K, C) where each floor image's run of waypoints starts
    move_logits: Tensor  # (B, R, C + 2) move r: the cell of waypoint r + 1 on the same image, next floor, end
    moves: Tensor  # (B, R, 3) the moves read: kind (MOVE_*), then dx, dy in pixels (0 unless an arrow)
    tokens: Tensor  # (B, R, H) one token per move, for the navigation encoders
    refined_start_logits: Tensor | None = None  # (B, K, C + 2) the start placed from the start head's guess

    def select(self, index: Tensor) -> RouteReading:
        refined = None if self.refined_start_logits is None else self.refined_start_logits[index]
        return RouteReading(self.start_logits[index], self.move_logits[index], self.moves[index], self.tokens[index],
                            refined)


@dataclass
class StepInputs:
    """One navigation step of a batch of episodes (``collate_steps`` builds it); node 0 is the stop node."""

    node_feats: Tensor  # (B, N, H) mean contextual view per node (Eq. 5); row 0 is ignored (learned stop)
    node_step_ids: Tensor  # (B, N) long, visit order (1 = start node), 0 = never visited / stop / padding
    node_pos: Tensor  # (B, N, P) position relative to the current node (see relative_position_features)
    node_mask: Tensor  # (B, N) bool, True = a real node (stop included)
    visited_mask: Tensor  # (B, N) bool, True = visited or current (cannot be chosen); False for stop
    pair_dist: Tensor  # (B, N, N) shortest-path distances in the known graph, metres (0 for stop, padding)
    view_embeds: Tensor  # (B, V, H) the current node's contextual view tokens (encode_panorama)
    view_mask: Tensor  # (B, V) bool, True = a real view token
    view_to_node: Tensor  # (B, V) long, node index (>= 1) a navigable view leads to, 0 = not navigable


@dataclass
class VPNetOutput:
    """Scores over the global action space (B, N): index 0 = stop, masked actions are -inf."""

    global_logits: Tensor  # (B, N) global branch s^g' (Eq. 8, visited / current / padding masked)
    local_logits: Tensor  # (B, N) local branch mapped to the global space s^l' (Eq. 11)
    fused_logits: Tensor  # (B, N) sigma * global + (1 - sigma) * local (Eq. 12): the policy's logits
    sigma: Tensor  # (B, 1) fusion weight of the global branch
    view_logits: Tensor  # (B, 1 + V) local scores before mapping: stop, then views (non-navigable -inf)
    node_embeds: Tensor = field(repr=False)  # (B, N, H) graph-aware node representations


# --------------------------------------------------------------------------------------------------------------
# The graph-side helpers (outside the model: they prepare per-step tensors)
# --------------------------------------------------------------------------------------------------------------


def angle_features(heading: Tensor, elevation: Tensor) -> Tensor:
    """(..., 4) = (sin h, cos h, sin e, cos e) of relative headings and elevations (radians)."""
    return torch.stack([heading.sin(), heading.cos(), elevation.sin(), elevation.cos()], dim=-1)


def relative_position_features(node_xyz: Tensor, current_xyz: Tensor, heading: float | Tensor,
                               path_dist: Tensor) -> Tensor:
    """(n, P) position of each node seen from the current node: angle features of its direction relative to the
    agent's heading (heading = atan2(dx, dy), as vpnav.world.geometry), straight-line and path distance (m)."""
    delta = node_xyz - current_xyz  # (n, 3)
    horizontal = torch.linalg.vector_norm(delta[:, :2], dim=-1)
    rel_heading = torch.atan2(delta[:, 0], delta[:, 1]) - heading
    rel_elevation = torch.atan2(delta[:, 2], horizontal)
    straight = torch.linalg.vector_norm(delta, dim=-1)
    return torch.cat([angle_features(rel_heading, rel_elevation), straight[:, None], path_dist[:, None]], dim=-1)


class NodeFeatureBank:
    """The Eq. 5 view averages of one episode's known nodes, updated once per visit.

    A visited node's feature is the mean of all its contextual view tokens at the visit; an unvisited node's is
    the mean of the candidate view tokens that pointed at it, from every visit so far. Out-of-place updates keep
    the autograd graph, so a training loop can back-propagate through every stored view.
    """

    def __init__(self, hidden: int):
        self.hidden = hidden
        self._sums: Tensor | None = None  # (n, H) sum of partial views per node
        self._counts: Tensor | None = None  # (n,) number of partial views
        self._visited_feats: Tensor | None = None  # (n, H)
        self._visited: Tensor | None = None  # (n,) bool

    def __len__(self) -> int:
        return 0 if self._sums is None else self._sums.shape[0]

    def _grow(self, num_nodes: int, like: Tensor) -> None:
        if self._sums is None:
            self._sums = like.new_zeros(0, self.hidden)
            self._counts = like.new_zeros(0)
            self._visited_feats = like.new_zeros(0, self.hidden)
            self._visited = torch.zeros(0, dtype=torch.bool, device=like.device)
        extra = num_nodes - len(self)
        if extra > 0:
            self._sums = F.pad(self._sums, (0, 0, 0, extra))
            self._counts = F.pad(self._counts, (0, extra))
            self._visited_feats = F.pad(self._visited_feats, (0, 0, 0, extra))
            self._visited = F.pad(self._visited, (0, extra))

    def visit(self, node: int, view_embeds: Tensor, view_nodes: Tensor, num_nodes: int) -> None:
        """Record a visit to ``node``: ``view_embeds`` (V, H) its real view tokens, ``view_nodes`` (V,) long the
        known-node index each token leads to (-1 = none); ``num_nodes`` the known graph's size after the visit."""
        self._grow(max(num_nodes, node + 1), view_embeds)
        leads = view_nodes >= 0
        targets = view_nodes[leads]
        self._sums = self._sums.index_add(0, targets, view_embeds[leads].to(self._sums.dtype))
        self._counts = self._counts.index_add(0, targets, torch.ones_like(targets, dtype=self._counts.dtype))
        is_node = torch.arange(len(self), device=view_embeds.device) == node
        self._visited_feats = torch.where(is_node[:, None], view_embeds.mean(0).to(self._sums.dtype),
                                          self._visited_feats)
        self._visited = self._visited | is_node

    def features(self) -> Tensor:
        """(n, H) node features: visited -> full panorama mean, others -> mean of partial views (0 if none)."""
        if self._sums is None:
            raise ValueError("no node has been visited yet")
        partial = self._sums / self._counts.clamp(min=1)[:, None]
        return torch.where(self._visited[:, None], self._visited_feats, partial)


@dataclass
class EpisodeGraph:
    """One episode's known graph at one step, as a graph memory hands it over (no stop node; node i = row i)."""

    node_feats: Tensor  # (n, H) e.g. NodeFeatureBank.features()
    node_step_ids: Tensor  # (n,) long visit order (1 = start); the current node is visited, 0 = unvisited
    node_xyz: Tensor  # (n, 3) camera centres
    pair_dist: Tensor  # (n, n) shortest-path distances in the known graph, metres
    current: int  # row of the current node
    heading: float  # the agent's heading in the frame of node_xyz, radians
    view_embeds: Tensor  # (V, H) the current node's contextual view tokens
    view_nodes: Tensor  # (V,) long row of the node each view token leads to, -1 = none


def collate_steps(graphs: Sequence[EpisodeGraph]) -> StepInputs:
    """Pad a batch of episode graphs into StepInputs (stop node prepended at index 0, padding masked).

    All tensors of the graphs are expected on one device (the model's); visited = a step id above 0."""
    if not graphs:
        raise ValueError("collate_steps needs at least one episode")
    sizes = [g.node_feats.shape[0] for g in graphs]
    B, N = len(graphs), 1 + max(sizes)
    ref = graphs[0].node_feats
    node_feats = pad_sequence([F.pad(g.node_feats, (0, 0, 1, 0)) for g in graphs], batch_first=True)
    step_ids = pad_sequence([F.pad(g.node_step_ids.long(), (1, 0)) for g in graphs], batch_first=True)

    def positions(g: EpisodeGraph) -> Tensor:  # (1 + n, P), zeros for the stop node
        xyz = g.node_xyz.to(ref.dtype)
        return F.pad(relative_position_features(xyz, xyz[g.current], g.heading, g.pair_dist[g.current].to(ref.dtype)),
                     (0, 0, 1, 0))

    node_pos = pad_sequence([positions(g) for g in graphs], batch_first=True)
    pair_dist = ref.new_zeros(B, N, N)
    for b, g in enumerate(graphs):
        pair_dist[b, 1:sizes[b] + 1, 1:sizes[b] + 1] = g.pair_dist
    node_mask = torch.arange(N, device=ref.device)[None, :] <= torch.tensor(sizes, device=ref.device)[:, None]
    view_embeds = pad_sequence([g.view_embeds for g in graphs], batch_first=True)
    view_counts = torch.tensor([g.view_embeds.shape[0] for g in graphs], device=ref.device)
    view_mask = torch.arange(view_embeds.shape[1], device=ref.device)[None, :] < view_counts[:, None]
    view_to_node = pad_sequence([g.view_nodes.long() + 1 for g in graphs], batch_first=True)  # -1 -> 0 = none
    return StepInputs(node_feats=node_feats, node_step_ids=step_ids, node_pos=node_pos, node_mask=node_mask,
                      visited_mask=step_ids > 0, pair_dist=pair_dist, view_embeds=view_embeds, view_mask=view_mask,
                      view_to_node=view_to_node)


def panorama_tokens(view_features: np.ndarray, view_headings: np.ndarray, view_elevations: np.ndarray,
                    candidate_views: np.ndarray, candidate_headings: np.ndarray,
                    candidate_elevations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """DUET's view-token layout for one panorama: one token per candidate (the feature of the view it is seen in,
    its exact direction), then the views that see no candidate.

    Returns features (V, F), angle features (V, 4), navigability types (V,) and candidate index per token (V,)
    (-1 for plain views); V = K + 36 - (distinct candidate views).
    """
    candidate_views = np.asarray(candidate_views, dtype=np.int64)
    plain = np.setdiff1d(np.arange(len(view_features)), candidate_views)
    feats = np.concatenate([view_features[candidate_views], view_features[plain]], axis=0)
    heading = np.concatenate([candidate_headings, view_headings[plain]])
    elevation = np.concatenate([candidate_elevations, view_elevations[plain]])
    angles = np.stack([np.sin(heading), np.cos(heading), np.sin(elevation), np.cos(elevation)], -1)
    k = len(candidate_views)
    nav_types = np.concatenate([np.ones(k, np.int64), np.zeros(len(plain), np.int64)])
    candidate_index = np.concatenate([np.arange(k), np.full(len(plain), -1)])
    return feats.astype(np.float32), angles.astype(np.float32), nav_types, candidate_index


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
        return tuple(layer.cross.kv(prompt) for layer in self.layers)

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


class RouteReader(nn.Module):
    """Reads the drawn route from the prompt as a chain of waypoints (beyond the paper; off in `paper`).

    Positions are a row-major grid of C cells per image, ``route_cells`` per patch side. A start head scores every
    cell of every floor image for the first waypoint drawn on it (from the patch tokens). Step r stands at
    waypoint r (pixel p on image k) and scores every patch j of image k with MLP(W_t token_j + W_o fourier(c_j -
    p) + query_r) -> its cells as waypoint r + 1, plus "next floor image" and "the route ends" from the
    max-pooled pair features; query_r = step embedding + a linear look at the convolutional stem's stride-8 map on
    a 3 x 3 grid around p (the ViT's tokens are too coarse to tell where a 2 px stroke leaves p). Training
    teacher-forces p with the drawn waypoints (RouteQueries); inference decodes greedily from the start head's
    argmax. With ``route_refine_start`` one more pointer step (its own query) stands at the start head's argmax
    and points at the start cell: a patch token places a stroke's end only roughly, the pointer with its glimpse
    of the fine map places it to the cell (its input is the argmax in training too, so it learns the start
    head's real errors). Each move becomes a token for the navigation encoders: MLP(kind, dx, dy, unit direction,
    length) + the step's pooled features.
    """

    def __init__(self, cfg: VPNetConfig):
        super().__init__()
        H = cfg.hidden
        self.size, self.moves = cfg.image_size, cfg.route_tokens
        self.grid, self.sub = cfg.image_size // cfg.patch_size, cfg.route_cells  # patches, cells per patch side
        self.side = self.grid * self.sub  # cells per side
        self.num_cells = self.side ** 2
        self.token_in = nn.Linear(H, H)
        self.start_head = nn.Sequential(nn.LayerNorm(H, eps=LN_EPS), nn.Linear(H, H), nn.GELU(),
                                        nn.Linear(H, self.sub ** 2))
        self.offset_in = nn.Linear(2 + 4 * ROUTE_FREQS, H)
        self.step_query = nn.Embedding(cfg.route_tokens, H)
        self.refine_query = nn.Parameter(torch.zeros(H)) if cfg.route_refine_start else None
        self.glimpse = nn.Linear(len(GLIMPSE) ** 2 * H, H)
        self.pair = nn.Sequential(nn.GELU(), nn.Linear(H, H), nn.GELU())
        self.cell_head = nn.Linear(H, self.sub ** 2)
        self.special_head = nn.Linear(H, 2)  # next floor, end
        self.move_embed = nn.Sequential(nn.Linear(8, H), nn.GELU(), nn.Linear(H, H))
        patch = torch.arange(self.grid ** 2)
        self.register_buffer("patch_xy", torch.stack([patch % self.grid, patch // self.grid], -1).float()
                             * cfg.patch_size + (cfg.patch_size - 1) / 2, persistent=False)  # (G^2, 2) centres
        cell = torch.arange(self.num_cells)
        cell_size = cfg.image_size / self.side
        self.register_buffer("cell_xy", (torch.stack([cell % self.side, cell // self.side], -1).float() + 0.5)
                             * cell_size - 0.5, persistent=False)  # (C, 2) cell centres, pixel centres at integers
        offsets = torch.tensor([(dx, dy) for dy in GLIMPSE for dx in GLIMPSE])
        self.register_buffer("glimpse_offsets", offsets, persistent=False)  # (9, 2)

    def _to_cells(self, per_patch: Tensor) -> Tensor:
        """(..., G^2, U^2) scores per patch and cell within it -> (..., C) in the row-major cell grid."""
        g, u = self.grid, self.sub
        x = per_patch.reshape(*per_patch.shape[:-2], g, g, u, u)
        return x.transpose(-3, -2).reshape(*per_patch.shape[:-2], self.num_cells)

    def _offset_features(self, offset: Tensor) -> Tensor:
        """(..., 2) pixel offsets -> (..., 2 + 4F) the offsets in image units and their Fourier features."""
        rel = offset / self.size
        angles = rel[..., None] * (math.pi * 2.0 ** torch.arange(ROUTE_FREQS, device=rel.device))  # (..., 2, F)
        return torch.cat([rel, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)

    def _look(self, fine: Tensor, image: Tensor, points: Tensor) -> Tensor:
        """Bilinear samples (M, P, H) of the channels-last fine maps (N, s, s, H) of N images at pixel positions
        ``points`` (M, P, 2) of images ``image`` (M,) long; zero outside the map (F.grid_sample's zero padding,
        align_corners=False). Gathering only the samples, not a whole map per step, keeps the backward pass
        cheap."""
        N, s, _, H = fine.shape
        grid = (points + 0.5) * (s / self.size) - 0.5  # (M, P, 2) in map cells, cell centres at integers
        low = grid.floor()
        frac = grid - low
        low = low.long()
        flat = fine.reshape(N * s * s, H)
        out = fine.new_zeros(*points.shape[:2], H)
        for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
            x, y = low[..., 0] + dx, low[..., 1] + dy
            weight = (frac[..., 0] if dx else 1 - frac[..., 0]) * (frac[..., 1] if dy else 1 - frac[..., 1])
            weight = weight * ((x >= 0) & (x < s) & (y >= 0) & (y < s))
            index = image[:, None] * (s * s) + y.clamp(0, s - 1) * s + x.clamp(0, s - 1)  # (M, P)
            out = out + flat.index_select(0, index.flatten()).view_as(out) * weight[..., None].to(fine.dtype)
        return out

    def _step(self, tokens: Tensor, fine: Tensor, image: Tensor, point: Tensor, step_query: Tensor
              ) -> tuple[Tensor, Tensor]:
        """Step logits (M, C + 2) and pooled pair features (M, H) of M steps, step m standing at pixel
        ``point[m]`` of image ``image[m]``; ``tokens`` (N, G^2, H) the images' projected patch tokens, ``fine``
        (N, s, s, H) their channels-last stride-8 maps, ``step_query`` (M, H) which step it is."""
        look = self._look(fine, image, point[:, None] + self.glimpse_offsets)  # (M, 9, H)
        query = step_query.to(look.dtype) + self.glimpse(look.flatten(1))  # (M, H)
        offsets = self._offset_features(self.patch_xy[None] - point[:, None]).to(tokens.dtype)  # (M, G^2, 2+4F)
        pairs = self.pair(tokens.index_select(0, image) + self.offset_in(offsets) + query[:, None])  # (M, G^2, H)
        pooled = pairs.amax(1)  # (M, H)
        return torch.cat([self._to_cells(self.cell_head(pairs)), self.special_head(pooled)], dim=1), pooled + query

    def _moves(self, logits: Tensor, point: Tensor, done: Tensor) -> Tensor:
        """(M, 3) kind, dx, dy of the argmax moves from ``point``; ``done`` (M,) bool forces the end."""
        best = logits.argmax(-1)
        kind = torch.where(best < self.num_cells, MOVE_ARROW, torch.where(best == self.num_cells, MOVE_NEXT_FLOOR,
                                                                          MOVE_END))
        kind = torch.where(done, MOVE_END, kind)
        delta = torch.where((kind == MOVE_ARROW)[:, None], self.cell_xy[best.clamp(max=self.num_cells - 1)] - point,
                            0.0)
        return torch.cat([kind[:, None].to(delta.dtype), delta], dim=1)

    def _tokens(self, moves: Tensor, pooled: Tensor) -> Tensor:
        """(M, H) move tokens from moves (M, 3) and the steps' pooled features (M, H)."""
        kind, delta = moves[:, 0].long(), moves[:, 1:] / self.size
        length = torch.linalg.vector_norm(delta, dim=-1, keepdim=True)
        unit = delta / length.clamp(min=1e-6)
        geometry = torch.cat([F.one_hot(kind, 3).to(delta.dtype), delta, unit, length], dim=-1)  # (M, 8)
        return self.move_embed(geometry.to(pooled.dtype)) + pooled

    def place_starts(self, patches: Tensor, fine: Tensor) -> tuple[Tensor, Tensor | None, Tensor]:
        """Where each floor image's run of waypoints starts, from patch tokens (B, K, G^2, H) and fine maps
        (B, K, H, S/8, S/8): the start head's logits (B, K, C), the refined logits (B, K, C + 2) or None without
        ``route_refine_start``, and the start pixels read (B, K, 2)."""
        return self._starts(patches, *self._per_image(patches, fine))

    def _per_image(self, patches: Tensor, fine: Tensor) -> tuple[Tensor, Tensor]:
        """(B, K, G^2, H), (B, K, H, s, s) -> the steps' inputs: projected tokens (B*K, G^2, H), channels-last
        fine maps (B*K, s, s, H)."""
        return self.token_in(patches).flatten(0, 1), fine.flatten(0, 1).permute(0, 2, 3, 1).contiguous()

    def _starts(self, patches: Tensor, tokens: Tensor, fine: Tensor) -> tuple[Tensor, Tensor | None, Tensor]:
        """``place_starts`` with the steps' inputs of ``_per_image`` already made."""
        B, K = patches.shape[:2]
        start_logits = self._to_cells(self.start_head(patches))  # (B, K, C)
        starts = self.cell_xy[start_logits.argmax(-1)]  # (B, K, 2)
        if self.refine_query is None:
            return start_logits, None, starts
        every = torch.arange(B * K, device=patches.device)
        refined, _ = self._step(tokens, fine, every, starts.flatten(0, 1), self.refine_query.expand(B * K, -1))
        refined = refined.view(B, K, -1)  # (B, K, C + 2)
        return start_logits, refined, self.cell_xy[refined[..., :self.num_cells].argmax(-1)]

    def forward(self, patches: Tensor, fine: Tensor, queries: RouteQueries | None = None) -> RouteReading:
        """patches (B, K, G^2, H) patch tokens, fine (B, K, H, S/8, S/8) stem maps -> RouteReading; with
        ``queries`` the steps stand at the given waypoints (teacher forcing), else at the decoded ones."""
        B, K = patches.shape[:2]
        R = self.moves
        rows = torch.arange(B, device=patches.device)
        tokens, fine = self._per_image(patches, fine)  # (B*K, G^2, H), (B*K, s, s, H)
        start_logits, refined, starts = self._starts(patches, tokens, fine)  # (B, K, C), ..., (B, K, 2)
        steps = self.step_query(torch.arange(R, device=patches.device))  # (R, H)
        if queries is not None:
            image = (rows[:, None] * K + queries.image.clamp(max=K - 1)).flatten()  # (B*R,)
            logits, pooled = self._step(tokens, fine, image, queries.xy.flatten(0, 1),
                                        steps.repeat(B, 1))  # (B*R, C + 2), (B*R, H)
            moves = self._moves(logits, queries.xy.flatten(0, 1), ~queries.valid.flatten())
            move_tokens = self._tokens(moves, pooled).view(B, R, -1)
            return RouteReading(start_logits, logits.view(B, R, -1), moves.view(B, R, 3), move_tokens, refined)
        image = torch.zeros(B, dtype=torch.long, device=patches.device)
        point, done = starts[:, 0], torch.zeros(B, dtype=torch.bool, device=patches.device)
        all_logits, all_moves, all_tokens = [], [], []
        for r in range(R):
            logits, pooled = self._step(tokens, fine, rows * K + image, point, steps[r].expand(B, -1))
            move = self._moves(logits, point, done)
            all_logits.append(logits)
            all_moves.append(move)
            all_tokens.append(self._tokens(move, pooled))
            kind = move[:, 0].long()
            done = done | (kind == MOVE_END) | ((kind == MOVE_NEXT_FLOOR) & (image == K - 1))
            image = torch.where(kind == MOVE_NEXT_FLOOR, (image + 1).clamp(max=K - 1), image)
            point = torch.where((kind == MOVE_NEXT_FLOOR)[:, None], starts[rows, image], point + move[:, 1:])
        return RouteReading(start_logits, torch.stack(all_logits, 1), torch.stack(all_moves, 1),
                            torch.stack(all_tokens, 1), refined)

    def cell_of(self, xy: Tensor) -> Tensor:
        """(...) long cell index of pixel positions (..., 2), clamped to the image."""
        col, row = ((xy + 0.5) * (self.side / self.size)).floor().long().clamp(0, self.side - 1).unbind(-1)
        return row * self.side + col


class VPNet(nn.Module):
    """The VPNet policy network; see the module docstring for the data flow."""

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
        # Local branch and dynamic fusion (Eq. 11-12).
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
            route = self.route_reader(tokens[:, :, 1:], fine)
            if route_queries is not None:
                taught = self.route_reader(tokens[:, :, 1:], fine, route_queries)
        tokens = tokens.reshape(B, K * T, H)  # Eq. 2
        mask = floor_mask.repeat_interleave(T, dim=1)  # (B, K*T)
        if route is not None:
            tokens = torch.cat([tokens, route.tokens.to(tokens.dtype)], dim=1)  # (B, K*T + R, H)
            mask = F.pad(mask, (0, self.cfg.route_tokens), value=True)
        return PromptMemory(tokens, mask, self.graph_encoder.project_prompt(tokens),
                            self.local_encoder.project_prompt(tokens), route, taught)

    def read_route(self, images: Tensor, floor_mask: Tensor, route_queries: RouteQueries) -> RouteReading:
        """Only the route reader, teacher-forced at ``route_queries`` (route pretraining): no decoding, no
        projections for the navigation encoders."""
        if self.route_reader is None:
            raise ValueError("this VPNet has no route reader (route_tokens = 0)")
        tokens, fine, _ = self._floor_tokens(images, floor_mask)
        return self.route_reader(tokens[:, :, 1:], fine, route_queries)

    def _floor_tokens(self, images: Tensor, floor_mask: Tensor) -> tuple[Tensor, Tensor | None, Tensor]:
        """The ViT tokens of every kept floor image with its order embedding (Eq. 1), (B, K, T, H); the stem's
        stride-8 maps (B, K, H, S/8, S/8) when the route reader needs them, else None; the kept floor mask."""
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
        if self.route_reader is not None:
            fine = real_fine.new_zeros(B * K, *real_fine.shape[1:])
            fine[flat_mask] = real_fine
            fine = fine.view(B, K, *fine.shape[1:])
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

        blocked = (~step.node_mask | step.visited_mask) & ~is_stop[None, :]  # (B, N): stop is always allowed
        return VPNetOutput(
            global_logits=global_scores.masked_fill(blocked, -math.inf),
            local_logits=local_scores.masked_fill(blocked, -math.inf),
            fused_logits=fused_scores.masked_fill(blocked, -math.inf),
            sigma=sigma,
            view_logits=view_scores.masked_fill(~navigable, -math.inf),
            node_embeds=nodes,
        )

    def _route_now(self, prompt: PromptMemory, step: StepInputs) -> Tensor | float:
        """The route reader's token of the move due now, (B, 1, H), or 0 without a reader. Every action reaches a
        node not visited before (visited nodes are masked), so the moves made so far are the visits minus one."""
        if prompt.route is None:
            return 0.0
        made = (step.node_step_ids.max(1).values - 1).clamp(0, self.cfg.route_tokens - 1)  # (B,)
        rows = torch.arange(made.shape[0], device=made.device)
        return prompt.route.tokens[rows, made][:, None].to(step.node_feats.dtype)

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


def build_vpnet(config: str | VPNetConfig = "small", seed: int = 0, **overrides: object) -> VPNet:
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
        hf = ViTModel.from_pretrained(str(folder), local_files_only=True, add_pooling_layer=False)
    except (OSError, ValueError) as err:
        raise VpnavError(f"cannot read the ViT checkpoint in {folder}: {err}") from err
    try:
        load_hf_vit_state(model.vit, hf.state_dict())
    except (KeyError, ValueError) as err:
        raise VpnavError(f"the ViT checkpoint in {folder} does not fit the prompt encoder: {err}") from err
