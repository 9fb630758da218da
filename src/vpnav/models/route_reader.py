"""The route reader: reads the route drawn on the prompt as a chain of waypoints (beyond the paper; off in
`paper`), its supervision from the drawn waypoints, its loss and its reading accuracy.

Shapes: B episodes, K floor images, G^2 patches per image, C position cells per image, R moves, H hidden width.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor, nn

from vpnav.data.prompts import PromptImage
from vpnav.errors import VpnavError
from vpnav.models.policy import IGNORE
from vpnav.models.vit import LN_EPS

if TYPE_CHECKING:
    from vpnav.models.vpnet import VPNetConfig

MOVE_ARROW, MOVE_NEXT_FLOOR, MOVE_END = 0, 1, 2  # what move r of the drawn route is
ROUTE_FREQS = 4  # Fourier frequencies of a patch's offset from the reading point
GLIMPSE = (-8.0, 0.0, 8.0)  # sample offsets (px, both axes) of the reader's look at the stem's fine map
DIRECTION_BINS = 8  # the patch head's directions of a move (45 degrees each)
TURNS = {1: (0,), 2: (0, 2), 4: (0, 1, 2, 3)}  # model.route_turns -> the quarter turns the route is read in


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
    patch_logits: Tensor | None = None  # (B, K, G^2, R + 1 + DIRECTION_BINS) the patch head's: which move crosses
    # each patch (R: none), then that move's direction

    def select(self, index: Tensor) -> RouteReading:
        """The episodes at ``index`` (a (B',) long tensor); index_select, whose backward is a fast index_add."""
        refined, patches = (None if t is None else t.index_select(0, index)
                            for t in (self.refined_start_logits, self.patch_logits))
        start_logits, move_logits, moves, tokens = (t.index_select(0, index) for t in (
            self.start_logits, self.move_logits, self.moves, self.tokens))
        return RouteReading(start_logits, move_logits, moves, tokens, refined, patches)


class RouteReader(nn.Module):
    """Reads the drawn route from the prompt as a chain of waypoints (beyond the paper; off in `paper`).

    Positions are a row-major grid of C cells per image, ``route_cells`` per patch side. A start head scores every
    cell of every floor image for the first waypoint drawn on it (from the patch tokens). Step r stands at
    waypoint r (pixel p on image k) and scores every patch j of image k with MLP(W_t token_j + W_o fourier(c_j -
    p) + query_r) -> its cells as waypoint r + 1, plus "next floor image" and "the route ends" from the
    max-pooled pair features; query_r = step embedding + a linear look at the convolutional stem's stride-8 map on
    a 3 x 3 grid around p (the ViT's tokens are too coarse to tell where a 2 px stroke leaves p); with the plain
    patch embedding (``vpnav pretrain prompt``) the look samples the patch tokens themselves. Training
    teacher-forces p with the drawn waypoints (RouteQueries); inference decodes greedily from the start head's
    argmax. With ``route_refine_start`` one more pointer step (its own query) stands at the start head's argmax
    and points at the start cell: a patch token places a stroke's end only roughly, the pointer with its glimpse
    of the fine map places it to the cell (its input is the argmax in training too, so it learns the start
    head's real errors). Each move becomes a token for the navigation encoders: MLP(kind, dx, dy, unit direction,
    length) + the step's pooled features.
    """

    patch_xy: Tensor  # (G^2, 2) buffers: patch centres, cell centres and the glimpse's pixel offsets
    cell_xy: Tensor  # (C, 2)
    glimpse_offsets: Tensor  # (9, 2)
    turned_cells: Tensor  # (4, C) each cell's index in the image turned 0 to 3 quarter turns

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
        self.patch_head = nn.Linear(H, cfg.route_tokens + 1 + DIRECTION_BINS) if cfg.route_patch_head else None
        patch = torch.arange(self.grid ** 2)
        self.register_buffer("patch_xy", torch.stack([patch % self.grid, patch // self.grid], -1).float()
                             * cfg.patch_size + (cfg.patch_size - 1) / 2, persistent=False)  # (G^2, 2) centres
        cell = torch.arange(self.num_cells)
        cell_size = cfg.image_size / self.side
        self.register_buffer("cell_xy", (torch.stack([cell % self.side, cell // self.side], -1).float() + 0.5)
                             * cell_size - 0.5, persistent=False)  # (C, 2) cell centres, pixel centres at integers
        offsets = torch.tensor([(dx, dy) for dy in GLIMPSE for dx in GLIMPSE])
        self.register_buffer("glimpse_offsets", offsets, persistent=False)  # (9, 2)
        turned = [self.cell_of(self.turn_points(self.cell_xy, k)) for k in range(4)]  # the grid turns onto itself
        self.register_buffer("turned_cells", torch.stack(turned), persistent=False)  # (4, C) cell in turned image

    def turn_points(self, xy: Tensor, quarter_turns: int) -> Tensor:
        """Pixel positions (..., 2) -> their positions in the image turned counter-clockwise ``quarter_turns``
        times (torch.rot90 over the image's (height, width) axes moves pixel (x, y) to (y, S - 1 - x))."""
        for _ in range(quarter_turns % 4):
            xy = torch.stack([xy[..., 1], self.size - 1 - xy[..., 0]], dim=-1)
        return xy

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

    def forward(self, patches: Tensor, fine: Tensor, queries: RouteQueries | None = None,
                turned: Sequence[tuple[int, Tensor, Tensor]] = (), floors: Tensor | None = None) -> RouteReading:
        """patches (B, K, G^2, H) patch tokens, fine (B, K, H, S/8, S/8) stem maps -> RouteReading; with
        ``queries`` the steps stand at the given waypoints (teacher forcing), else at the decoded ones. ``turned``
        holds (k, patches, fine) of the same prompts turned k quarter turns: decoding then stands all of them at
        the same waypoints and chooses every start and move by their log-softmax scores averaged over the
        turns (the tokens' pooled features stay those of the prompts as drawn). ``floors`` (B,) long, each
        prompt's number of real images (all K without it): decoding moves to the next image only before the
        last one, and ends only on the last (the images hold the route's floors in traversal order)."""
        B, K = patches.shape[:2]
        R = self.moves
        rows = torch.arange(B, device=patches.device)
        tokens, fine = self._per_image(patches, fine)  # (B*K, G^2, H), (B*K, s, s, H)
        start_logits, refined, starts = self._starts(patches, tokens, fine)  # (B, K, C), ..., (B, K, 2)
        views = [] if queries is not None else [(k, *self._per_image(p, f)) for k, p, f in turned]
        if views:
            if refined is not None:
                raise ValueError("reading turned prompts needs the start head's start (route_refine_start=False)")
            turned_starts = [(k, self._to_cells(self.start_head(p))) for k, p, _ in turned]  # (B, K, C) each
            start_logits = self._mean_scores(start_logits, turned_starts)
            starts = self.cell_xy[start_logits.argmax(-1)]
        steps = self.step_query(torch.arange(R, device=patches.device))  # (R, H)
        patch_logits = None if self.patch_head is None else self.patch_head(patches)  # (B, K, G^2, R + 1 + 8)
        if queries is not None:
            image = (rows[:, None] * K + queries.image.clamp(max=K - 1)).flatten()  # (B*R,)
            logits, pooled = self._step(tokens, fine, image, queries.xy.flatten(0, 1),
                                        steps.repeat(B, 1))  # (B*R, C + 2), (B*R, H)
            moves = self._moves(logits, queries.xy.flatten(0, 1), ~queries.valid.flatten())
            move_tokens = self._tokens(moves, pooled).view(B, R, -1)
            return RouteReading(start_logits, logits.view(B, R, -1), moves.view(B, R, 3), move_tokens, refined,
                                patch_logits)
        image = torch.zeros(B, dtype=torch.long, device=patches.device)
        last = (torch.full_like(image, K) if floors is None else floors.to(image.device).clamp(1, K)) - 1  # (B,)
        point, done = starts[:, 0], torch.zeros(B, dtype=torch.bool, device=patches.device)
        all_logits, all_moves, all_tokens = [], [], []
        for r in range(R):
            logits, pooled = self._step(tokens, fine, rows * K + image, point, steps[r].expand(B, -1))
            if views:
                logits = self._mean_scores(logits, [(k, self._step(t, f, rows * K + image, self.turn_points(point, k),
                                                                   steps[r].expand(B, -1))[0]) for k, t, f in views])
            move = self._moves(self._possible(logits, image == last), point, done)
            all_logits.append(logits)
            all_moves.append(move)
            all_tokens.append(self._tokens(move, pooled))
            kind = move[:, 0].long()
            done = done | (kind == MOVE_END) | ((kind == MOVE_NEXT_FLOOR) & (image == last))
            image = torch.where(kind == MOVE_NEXT_FLOOR, torch.minimum(image + 1, last), image)
            point = torch.where((kind == MOVE_NEXT_FLOOR)[:, None], starts[rows, image], point + move[:, 1:])
        return RouteReading(start_logits, torch.stack(all_logits, 1), torch.stack(all_moves, 1),
                            torch.stack(all_tokens, 1), refined, patch_logits)

    def _possible(self, logits: Tensor, on_last: Tensor) -> Tensor:
        """(M, C + 2) move logits with the impossible special move ruled out: "next floor image" on the last image
        (``on_last`` (M,) bool), "end" before it."""
        C = self.num_cells
        impossible = torch.stack([on_last, ~on_last], dim=1)  # (M, 2): next floor, end
        return torch.cat([logits[:, :C], logits[:, C:].masked_fill(impossible, float("-inf"))], dim=1)

    def _mean_scores(self, own: Tensor, turned: Sequence[tuple[int, Tensor]]) -> Tensor:
        """The log-softmax scores (..., C + extra) averaged over ``own`` and the ``turned`` readings, (k, logits)
        of the image turned k quarter turns, their cells brought back to the image as drawn."""
        C = self.num_cells
        scores = [own.log_softmax(-1)]
        for k, logits in turned:
            scores.append(torch.cat([logits[..., :C][..., self.turned_cells[k]], logits[..., C:]], -1).log_softmax(-1))
        return torch.stack(scores).mean(0)

    def cell_of(self, xy: Tensor) -> Tensor:
        """(...) long cell index of pixel positions (..., 2), clamped to the image."""
        col, row = ((xy + 0.5) * (self.side / self.size)).floor().long().clamp(0, self.side - 1).unbind(-1)
        return row * self.side + col


@dataclass
class RouteSupervision:
    """Teacher forcing and targets of the route reader for a batch of episodes (see ``route_supervision``)."""

    queries: RouteQueries
    moves: Tensor  # (B, R) long: cell of waypoint r + 1, C = next floor image, C + 1 = end; IGNORE past the end
    starts: Tensor  # (B, K) long: cell of the first waypoint of each floor image; IGNORE for padding images
    patch_moves: Tensor | None = None  # (B, K, G^2) long, with a patch head: the first move r < R whose segment
    # crosses each patch, R where none does; IGNORE for padding images and for patches only later moves cross
    patch_directions: Tensor | None = None  # (B, K, G^2) long: that move's direction bin, IGNORE off the route


def route_supervision(prompts: Sequence[Sequence[PromptImage]], reader: RouteReader,
                      device: torch.device | str = "cpu", jitter: float = 0.0,
                      rng: np.random.Generator | None = None) -> RouteSupervision:
    """The route reader's teacher forcing and targets from the waypoints drawn on each episode's prompt images
    (their ``points``, rescaled to the model's image size). ``jitter`` > 0 moves every teacher-forced point by
    N(0, jitter) px (drawn from ``rng``) while the targets stay the drawn waypoints: decoding stands at points
    a few pixels off the drawing (its own earlier guesses), and a reader taught only at exact points drifts."""
    R, size, C = reader.moves, reader.size, reader.num_cells
    B, K = len(prompts), max(len(p) for p in prompts)
    image, xy = np.zeros((B, R), np.int64), np.zeros((B, R, 2), np.float32)
    valid = np.zeros((B, R), bool)
    next_xy, kind = np.zeros((B, R, 2), np.float32), np.full((B, R), IGNORE, np.int64)
    start_xy, has_start = np.zeros((B, K, 2), np.float32), np.zeros((B, K), bool)
    for b, episode in enumerate(prompts):
        waypoints: list[tuple[int, np.ndarray]] = []
        for k, prompt in enumerate(episode):
            points = model_points(prompt, size)
            waypoints += [(k, point) for point in points]
            start_xy[b, k], has_start[b, k] = points[0], True
        for r in range(min(len(waypoints), R)):
            (k, point), valid[b, r] = waypoints[r], True
            image[b, r], xy[b, r] = k, point
            if r + 1 == len(waypoints):
                kind[b, r] = C + 1
            elif waypoints[r + 1][0] != k:
                kind[b, r] = C
            else:
                kind[b, r], next_xy[b, r] = 0, waypoints[r + 1][1]
    if jitter > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        xy = np.clip(xy + rng.normal(0.0, jitter, xy.shape), 0, size - 1).astype(np.float32)
    cells = reader.cell_of(torch.from_numpy(next_xy).to(device))
    kind_t = torch.from_numpy(kind).to(device)
    moves = torch.where(kind_t == 0, cells, kind_t)
    starts = torch.where(torch.from_numpy(has_start).to(device), reader.cell_of(torch.from_numpy(start_xy).to(device)),
                         IGNORE)
    queries = RouteQueries(torch.from_numpy(image).to(device), torch.from_numpy(xy).to(device),
                           torch.from_numpy(valid).to(device))
    if reader.patch_head is None:
        return RouteSupervision(queries, moves, starts)
    patch_moves, patch_directions = patch_targets(prompts, reader)
    return RouteSupervision(queries, moves, starts, torch.from_numpy(patch_moves).to(device),
                            torch.from_numpy(patch_directions).to(device))


def model_points(prompt: PromptImage, size: int) -> np.ndarray:
    """The waypoints a prompt image was drawn with, (P, 2) pixel positions at the model's image size (pixel
    centres at integers); a prompt without them (read back from a PNG) raises VpnavError."""
    if prompt.points is None:
        raise VpnavError("the route reader learns from drawn prompts (they know their waypoints); prompts "
                         "read back from PNG files do not")
    return (np.asarray(prompt.points, np.float64) + 0.5) * (size / prompt.image.shape[1]) - 0.5


def patch_targets(prompts: Sequence[Sequence[PromptImage]], reader: RouteReader) -> tuple[np.ndarray, np.ndarray]:
    """The patch head's targets (B, K, G^2) of each episode's drawn route: the first move r < R whose segment
    (waypoint r to r + 1 on one image, sampled every half pixel) crosses a patch, and its direction bin in the
    image frame; see RouteSupervision.patch_moves."""
    R, size, grid = reader.moves, reader.size, reader.grid
    B, K = len(prompts), max(len(p) for p in prompts)
    moves = np.full((B, K, grid * grid), IGNORE, np.int64)
    directions = np.full((B, K, grid * grid), IGNORE, np.int64)
    for b, episode in enumerate(prompts):
        moves[b, :len(episode)] = R
        r = 0
        for k, prompt in enumerate(episode):
            points = model_points(prompt, size)
            for start, end in zip(points[:-1], points[1:], strict=True):
                steps = max(2, int(np.ceil(2 * np.linalg.norm(end - start))) + 1)
                xy = np.clip(start + np.linspace(0.0, 1.0, steps)[:, None] * (end - start), 0, size - 1)
                col, row = (xy // (size / grid)).astype(int).T
                cells = np.unique(row * grid + col)
                free = cells[moves[b, k, cells] == R]
                moves[b, k, free] = r if r < R else IGNORE
                if r < R:
                    angle = math.atan2(end[1] - start[1], end[0] - start[0])
                    directions[b, k, free] = round(angle / (2 * math.pi / DIRECTION_BINS)) % DIRECTION_BINS
                r += 1
            r += 1  # the move to the next floor image
    return moves, directions


def soft_cell_loss(logits: Tensor, targets: Tensor, cell_xy: Tensor, sigma: float) -> Tensor:
    """Cross-entropy of logits (M, C + extra) against targets (M,): a cell target spreads over the cells as a
    Gaussian of ``sigma`` px around its centre, an extra class (>= C) is one-hot; IGNORE targets are left out."""
    keep = targets != IGNORE
    logits, targets = logits[keep].float(), targets[keep]
    C = cell_xy.shape[0]
    is_cell = targets < C
    d2 = (cell_xy[targets.clamp(max=C - 1)][:, None] - cell_xy[None]).square().sum(-1)  # (M, C)
    spread = torch.exp(-d2 / (2.0 * sigma ** 2))
    spread = F.pad(spread / spread.sum(-1, keepdim=True), (0, logits.shape[1] - C))
    soft = torch.where(is_cell[:, None], spread, F.one_hot(targets, logits.shape[1]).float())
    return -(soft * logits.log_softmax(-1)).sum(-1).mean()


def route_loss(reading: RouteReading, supervision: RouteSupervision, reader: RouteReader) -> Tensor:
    """The route reader's loss: soft-cell cross-entropy of every move and of every floor image's start (the
    start head's and, with ``route_refine_start``, the refined one); with the patch head, the cross-entropy of
    the move crossing each patch and of its direction."""
    sigma = float(reader.cell_xy[1, 0] - reader.cell_xy[0, 0])  # one cell
    starts = supervision.starts.flatten()
    loss = soft_cell_loss(reading.move_logits.flatten(0, 1), supervision.moves.flatten(), reader.cell_xy, sigma)
    loss = loss + soft_cell_loss(reading.start_logits.flatten(0, 1), starts, reader.cell_xy, sigma)
    if reading.refined_start_logits is not None:
        loss = loss + soft_cell_loss(reading.refined_start_logits.flatten(0, 1), starts, reader.cell_xy, sigma)
    if reading.patch_logits is not None and supervision.patch_moves is not None:
        assert supervision.patch_directions is not None, "route_supervision gives both patch targets"
        logits = reading.patch_logits.flatten(0, 2).float()  # (B*K*G^2, R + 1 + 8)
        loss = loss + F.cross_entropy(logits[:, :reader.moves + 1], supervision.patch_moves.flatten(),
                                      ignore_index=IGNORE)
        on_route = supervision.patch_directions.flatten()
        if bool((on_route != IGNORE).any()):
            loss = loss + F.cross_entropy(logits[:, reader.moves + 1:], on_route, ignore_index=IGNORE)
    return loss



def reading_accuracy(moves: Tensor, truth: RouteSupervision, reader: RouteReader) -> list[tuple[int, int]]:
    """Per episode, how many moves of its drawn route the decoded ``moves`` (B, R, 3) read right, and how many were
    compared: the kind (arrow, next floor image, end) and, for an arrow, a direction within 22.5 degrees of the
    drawn one. ``truth`` is ``route_supervision`` of the same prompts, on the CPU like ``moves``. Compared in fp32
    whatever autocast the caller runs under."""
    counts = [[0, 0] for _ in range(moves.shape[0])]
    C, R = reader.num_cells, reader.moves
    with torch.autocast("cpu", enabled=False):
        for b, r in zip(*np.nonzero(truth.queries.valid.numpy()), strict=True):
            target = int(truth.moves[b, r])
            kind = MOVE_END if target == C + 1 else MOVE_NEXT_FLOOR if target == C else MOVE_ARROW
            if kind == MOVE_ARROW and r + 1 >= R:
                continue  # the route goes on past the reader's last move: no drawn end point to compare
            good = int(moves[b, r, 0]) == kind
            if good and kind == MOVE_ARROW:
                drawn = truth.queries.xy[b, r + 1] - truth.queries.xy[b, r]
                turn = torch.atan2(drawn[0] * moves[b, r, 2] - drawn[1] * moves[b, r, 1], drawn @ moves[b, r, 1:])
                good = abs(float(turn)) < math.pi / 8
            counts[b][0] += int(good)
            counts[b][1] += 1
    return [(right, total) for right, total in counts]
