"""The waypoint predictor of the continuous setting (Hong et al. 2022, "Bridging the Gap Between Learning in
Discrete and Continuous Environments"; ETPNav's), its decoding and the geometric baseline.

From the 12-view depth panorama of ``ContinuousEnv`` (view k faces k * 30 degrees to the right of the agent's
heading, 90 degree field of view; RGB optional by config) the network predicts a heatmap of ANGLE_BINS = 120
directions (3 degrees each, bin a at a * 3 degrees to the right of the heading) by DISTANCE_BINS = 12 distances
(bin d at 0.25 * (d + 1) metres): where nearby navigable points are. A small CNN encodes each depth view into one
token; a transformer in which each view attends only to itself and its ``neighbours`` views on either side (a
banded attention mask with a learned bias per relative offset) contextualises them; each view's token then
scores the 10 angle bins it faces by the 12 distances. Without a position embedding the network is equivariant
to rotating the panorama by whole views.

``decode_heatmap`` (pure numpy) turns heatmaps into waypoints: the best distance of every direction, greedy
non-maximum suppression over the directions (``angular_nms``: peaks at least ``min_separation_deg`` apart, at
most ``max_waypoints``, score at least ``threshold``). A waypoint is (angle, distance): radians relative to the
agent's heading in vpnav's convention (clockwise seen from above, in (-pi, pi]) and metres on the floor.

``GeometricWaypoints`` is the baseline: the free distance of every direction measured in the depth panorama
(``depth_free_distance``), its open peaks (``free_space_peaks``, the rule the free-space training targets use on
the occupancy grid). Both predictors offer ``predict_waypoints(rgb, depth)`` for the topological map builder.

Shapes: P panoramas, V = 12 views, S pixels per view side, A = ANGLE_BINS, D = DISTANCE_BINS, H hidden width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from scipy import ndimage
from torch import Tensor, nn

from vpnav.checks import check_field_kinds, first_failure
from vpnav.errors import VpnavError

NUM_VIEWS = 12
VIEW_FOV = math.radians(90.0)
CAMERA_HEIGHT = 1.25  # metres above the floor (vpnav.env.continuous.CAMERA_HEIGHT)
ANGLE_BINS = 120
DISTANCE_BINS = 12
BIN_ANGLE = 2 * math.pi / ANGLE_BINS
BINS_PER_VIEW = ANGLE_BINS // NUM_VIEWS
BIN_DISTANCES = 0.25 * np.arange(1, DISTANCE_BINS + 1)  # (D,) metres: 0.25 .. 3.0
MAX_DISTANCE = float(BIN_DISTANCES[-1])

# What counts as open space (the free-space targets and the geometric baseline share it).
BODY_RADIUS = 0.1  # the continuous agent's radius (vpnav.env.occupancy.AgentShape)
OBSTACLE_LOW, OBSTACLE_HIGH = 0.2, 1.5  # heights above the floor the body occupies (max_climb .. height)
PROBE_RANGE = 5.0  # free distances are measured up to this far (metres)
MAX_CLIMB = OBSTACLE_LOW  # the highest step the body climbs (vpnav.env.occupancy.AgentShape.max_climb)
STEP_FACE = 0.05  # metres beyond a bin's first obstacle that count as its face
STAIR_SLOPE = 0.7  # the floor may rise this much per metre unseen (VPN-Synth's flights: 0.58 .. 0.67)
MIN_FLIGHT = 0.35  # metres a floor must rise over seen steps to count as a flight (two risers)
CLIMB_CELL = 0.05  # metres: the cells a climb walks through (the occupancy grid's)
_SEGMENT, _HEIGHT_OFFSET = 100.0, 20.0  # sort keys: segment * _SEGMENT + height + _HEIGHT_OFFSET
MIN_OPEN = 1.0  # a direction leads somewhere when at least this much is free (metres)
PEAK_HALF_WIDTH = 5  # bins: an open peak is the farthest direction within +-15 degrees ...
PROMINENCE_HALF_WIDTH = 20  # bins: ... and reaches PROMINENCE farther than the nearest wall within +-60 degrees
PROMINENCE = 0.5  # metres
PEAK_SEPARATION = 10  # bins (30 degrees) between two open peaks
MAX_WAYPOINTS = 5


def bin_angles() -> np.ndarray:
    """(A,) the angle of every heatmap bin relative to the heading, in (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.arange(ANGLE_BINS) * BIN_ANGLE, 2 * np.pi)


def angle_bin(angles: np.ndarray) -> np.ndarray:
    """The heatmap bin of each relative angle (radians)."""
    return np.mod(np.round(np.asarray(angles) / BIN_ANGLE), ANGLE_BINS).astype(np.int64)


# --------------------------------------------------------------------------------------------------------------
# Decoding: non-maximum suppression over directions
# --------------------------------------------------------------------------------------------------------------


def angular_nms(scores: np.ndarray, separation: int, max_count: int, min_score: float) -> np.ndarray:
    """(P, max_count) bins of the greedy peaks of circular score profiles ``scores`` (P, A): repeatedly the best
    remaining bin scoring at least ``min_score``, after which the bins closer than ``separation`` bins to it are
    suppressed (so peaks are at least ``separation`` bins apart). -1 pads rows with fewer peaks. Ties go to
    the lowest bin."""
    scores = np.array(scores, np.float64)
    p, a = scores.shape
    offsets = np.arange(a)
    chosen = np.full((p, max_count), -1, np.int64)
    for k in range(max_count):
        best = scores.argmax(1)
        ok = scores[np.arange(p), best] >= min_score
        chosen[:, k] = np.where(ok, best, -1)
        gap = np.abs(offsets[None, :] - best[:, None])
        near = np.minimum(gap, a - gap) < separation
        scores[near & ok[:, None]] = -np.inf
    return chosen


def decode_heatmap(heatmaps: np.ndarray, threshold: float = 0.5, max_waypoints: int = MAX_WAYPOINTS,
                   min_separation_deg: float = 15.0) -> list[np.ndarray]:
    """Waypoints of heatmaps (P, A, D) of probabilities: per panorama a (K, 2) array of (angle, distance), K <=
    ``max_waypoints``, best first. A direction scores its best distance bin; peaks come from ``angular_nms``
    with ``min_separation_deg`` between them and scores of at least ``threshold``. The distance is the
    probability-weighted mean of the best bin and its two neighbours."""
    heatmaps = np.asarray(heatmaps, np.float64)
    if heatmaps.ndim != 3 or heatmaps.shape[1:] != (ANGLE_BINS, DISTANCE_BINS):
        raise VpnavError(f"heatmaps must be (P, {ANGLE_BINS}, {DISTANCE_BINS}), not {heatmaps.shape}")
    separation = max(1, int(math.ceil(math.radians(min_separation_deg) / BIN_ANGLE - 1e-9)))
    peaks = angular_nms(heatmaps.max(2), separation, max_waypoints, threshold)
    angles = bin_angles()
    out = []
    for heatmap, bins in zip(heatmaps, peaks, strict=True):
        bins = bins[bins >= 0]
        best = heatmap[bins].argmax(1)
        around = np.clip(best[:, None] + np.arange(-1, 2), 0, DISTANCE_BINS - 1)  # (K, 3), edges repeated
        weights = np.take_along_axis(heatmap[bins], around, 1) * (np.diff(around, prepend=-1, axis=1) != 0)
        distance = (weights * BIN_DISTANCES[around]).sum(1) / np.maximum(weights.sum(1), 1e-12)
        out.append(np.column_stack([angles[bins], distance]))
    return out


# --------------------------------------------------------------------------------------------------------------
# Free space: the geometric baseline (and the rule of the free-space targets)
# --------------------------------------------------------------------------------------------------------------


def free_space_peaks(free: np.ndarray, max_count: int = MAX_WAYPOINTS) -> np.ndarray:
    """(P, max_count) bins of the open directions of free-distance profiles ``free`` (P, A) metres, -1 padded:
    after smoothing over +-3 degrees, a bin is an open peak when it is at least MIN_OPEN, the farthest within
    +-15 degrees, and PROMINENCE farther than the nearest obstacle within +-60 degrees (a doorway, a corridor, a
    far corner, not a gap between two chair legs); peaks at least 30 degrees apart, the farthest first (the
    middle of a plateau)."""
    smooth = ndimage.uniform_filter1d(np.asarray(free, np.float64), 3, axis=1, mode="wrap")
    local_max = smooth >= ndimage.maximum_filter1d(smooth, 2 * PEAK_HALF_WIDTH + 1, axis=1, mode="wrap") - 1e-9
    prominent = smooth - ndimage.minimum_filter1d(smooth, 2 * PROMINENCE_HALF_WIDTH + 1, axis=1, mode="wrap")
    centred = 1e-6 * ndimage.gaussian_filter1d(smooth, PEAK_HALF_WIDTH, axis=1, mode="wrap")  # a plateau's middle
    # wins its ties
    score = np.where(local_max & (prominent >= PROMINENCE) & (smooth >= MIN_OPEN), smooth + centred, -np.inf)
    return angular_nms(score, PEAK_SEPARATION, max_count, MIN_OPEN)


def peak_waypoints(free: np.ndarray, max_count: int = MAX_WAYPOINTS) -> list[np.ndarray]:
    """Per profile of ``free`` (P, A), the (K, 2) waypoints (angle, distance) of its open peaks, each at its free
    distance capped at MAX_DISTANCE."""
    angles = bin_angles()
    out = []
    for row, bins in zip(np.asarray(free), free_space_peaks(free, max_count), strict=True):
        bins = bins[bins >= 0]
        out.append(np.column_stack([angles[bins], np.minimum(row[bins], MAX_DISTANCE)]))
    return out


def depth_free_distance(depth: np.ndarray, max_range: float = PROBE_RANGE) -> np.ndarray:
    """(P, A) the free distance of every direction seen in z-depth panoramas (P, V, S, S): the horizontal distance
    to the nearest point at a height the body occupies (OBSTACLE_LOW .. OBSTACLE_HIGH above the floor under it)
    in that 3 degree bin, less the body radius, at most ``max_range`` (pixels without a hit see nothing). The
    floor starts at the agent's own and rises over steps (``_climb``), so a flight of stairs reads as open."""
    depth = np.asarray(depth, np.float64)
    p, v, s, _ = depth.shape
    focal = (s / 2) / math.tan(VIEW_FOV / 2)
    centres = np.arange(s) + 0.5 - s / 2
    right, down = centres[None, :] / focal, centres[:, None] / focal  # (1, S) and (S, 1): per unit of depth
    angle = np.arange(v)[:, None, None] * (2 * math.pi / v) + np.arctan(right)[None]  # (V, 1, S)
    bins = np.broadcast_to(angle_bin(angle), depth.shape[1:])
    hit = depth > 0
    row = (np.arange(p)[:, None, None, None] * ANGLE_BINS + bins[None])[hit]  # (N,) panorama and bin of a pixel
    reach = (depth * np.sqrt(1.0 + right**2))[hit]  # (N,) horizontal distances
    height = (CAMERA_HEIGHT - depth * down)[hit]  # (N,) above the agent's floor
    obstacle = (height > OBSTACLE_LOW) & (height < OBSTACLE_HIGH)
    nearest = np.full(p * ANGLE_BINS, np.inf)
    np.minimum.at(nearest, row[obstacle], reach[obstacle])
    # A face whose top is a step above the floor (a riser, not a wall or furniture) may lead up a flight.
    face = obstacle & (reach <= nearest[row] + STEP_FACE)
    top = np.zeros(p * ANGLE_BINS)
    np.maximum.at(top, row[face], height[face])
    # Steps closer than a face show as nearer faces, except in the floor the camera does not see, within about
    # its height: only that stretch may hide a flight's treads.
    unseen = np.minimum(nearest, CAMERA_HEIGHT)
    steps = (nearest < max_range + BODY_RADIUS) & (top <= 2 * MAX_CLIMB + STAIR_SLOPE * unseen)
    if steps.any():
        mine = steps[row] & (reach < max_range + BODY_RADIUS)
        nearest[steps] = _climb(row[mine], reach[mine], height[mine], np.flatnonzero(steps), nearest[steps])
    return np.clip(nearest - BODY_RADIUS, 0.0, max_range).reshape(p, ANGLE_BINS)


def _climb(row: np.ndarray, reach: np.ndarray, height: np.ndarray, rows: np.ndarray, planar: np.ndarray
           ) -> np.ndarray:
    """The distance to the first obstacle of each of ``rows`` (sorted bin ids) over its pixels (``row``, ``reach``,
    ``height``), walked outwards in CLIMB_CELL cells: a floor starts at 0 under the agent; a cell whose pixels
    are all at most MAX_CLIMB above it, plus STAIR_SLOPE per metre unseen since the last floor cell (the camera
    sees no floor within about its height, nor the treads above it), raises it to their highest; a cell with a
    pixel above that but below the floor + OBSTACLE_HIGH stops the walk. A row whose floor rose less than
    MIN_FLIGHT after its first floor cell climbed no flight (a bed's top seen from beside it): its ``planar``
    distance stands."""
    cells = int(np.ceil(reach.max() / CLIMB_CELL)) + 1
    segment = np.searchsorted(rows, row) * cells + (reach / CLIMB_CELL).astype(np.int64)  # (N,) row and cell
    keys = np.sort(segment * _SEGMENT + (height + _HEIGHT_OFFSET))  # heights sorted within each segment
    floor, seen_at, first = np.zeros(len(rows)), np.zeros(len(rows)), np.full(len(rows), np.nan)
    found = np.full(len(rows), np.inf)
    base = np.arange(len(rows)) * cells
    for cell in range(cells):
        start = (base + cell) * _SEGMENT
        near = (cell + 0.5) * CLIMB_CELL
        reachable = floor + MAX_CLIMB + STAIR_SLOPE * np.maximum(near - seen_at - CLIMB_CELL, 0.0)
        lo = np.searchsorted(keys, start)  # the segment's first pixel
        cut = np.searchsorted(keys, start + reachable + _HEIGHT_OFFSET, side="right")  # past the climbable ones
        above = np.where(cut < len(keys), keys[np.minimum(cut, len(keys) - 1)] - start - _HEIGHT_OFFSET, np.inf)
        open_ = np.isinf(found)
        stop = open_ & (above < floor + OBSTACLE_HIGH) & (above < _SEGMENT - _HEIGHT_OFFSET)
        found[stop] = near - CLIMB_CELL / 2
        step = open_ & ~stop & (cut > lo)
        top = keys[np.maximum(cut - 1, 0)] - start - _HEIGHT_OFFSET
        first = np.where(step & np.isnan(first), top, first)
        floor = np.where(step, np.maximum(floor, top), floor)
        seen_at = np.where(step, near, seen_at)
    return np.where(floor - first >= MIN_FLIGHT, found, planar)


class GeometricWaypoints:
    """The baseline predictor: open peaks of the free space measured in the depth panorama."""

    def __init__(self, max_waypoints: int = MAX_WAYPOINTS):
        self.max_waypoints = max_waypoints

    def predict_waypoints(self, rgb: np.ndarray | None, depth: np.ndarray) -> list[np.ndarray]:
        """(K, 2) waypoints (angle, distance) of every panorama of ``depth`` (P, V, S, S); ``rgb`` is unused."""
        return peak_waypoints(depth_free_distance(_batched(depth, 4)), self.max_waypoints)


# --------------------------------------------------------------------------------------------------------------
# The network
# --------------------------------------------------------------------------------------------------------------


@dataclass
class WaypointConfig:
    """Sizes and decoding of the waypoint predictor (the defaults are the ``small`` preset)."""

    view_size: int = 32  # pixels per view side the encoder reads (larger views are area-averaged down)
    use_rgb: bool = False  # RGB as three more input channels beside the depth
    channels: int = 16  # the view CNN's first width (doubling twice)
    hidden: int = 128
    layers: int = 2
    heads: int = 4
    neighbours: int = 1  # each view attends to itself and this many views on either side
    max_depth: float = 5.0  # depths are clipped to this (metres); no hit counts as this far
    threshold: float = 0.4  # decoding: least probability of a waypoint
    max_waypoints: int = MAX_WAYPOINTS
    min_separation_deg: float = 15.0

    def __post_init__(self) -> None:
        check_field_kinds(self, "waypoint predictor config")

    def validate(self) -> WaypointConfig:
        first_failure("waypoint predictor config", [
            (self.view_size >= 16 and self.view_size % 16 == 0, "view_size must be a multiple of 16"),
            (self.channels >= 1 and self.hidden >= 1 and self.layers >= 0, "channels, hidden must be >= 1"),
            (self.heads >= 1 and self.hidden % self.heads == 0, "hidden must be a multiple of heads"),
            (0 <= self.neighbours <= NUM_VIEWS // 2, f"neighbours must lie in [0, {NUM_VIEWS // 2}]"),
            (self.max_depth > 0 and 0 < self.threshold < 1, "max_depth must be positive, threshold in (0, 1)"),
            (self.max_waypoints >= 1 and self.min_separation_deg >= 0, "max_waypoints must be at least 1"),
        ])
        return self


def panorama_input(cfg: WaypointConfig, rgb: Tensor | None, depth: Tensor) -> Tensor:
    """The network's input (P, V, C, s, s) from depth (P, V, S, S) metres and rgb (P, V, S, S, 3) uint8: depth
    clipped to ``max_depth`` and scaled to [0, 1] (no hit counts as far), RGB in [0, 1] when ``use_rgb``, views
    area-averaged to ``view_size``."""
    depth = torch.where(depth > 0, depth, cfg.max_depth).clamp(max=cfg.max_depth) / cfg.max_depth
    planes = [depth[:, :, None]]
    if cfg.use_rgb:
        if rgb is None:
            raise VpnavError("this waypoint predictor reads RGB too (use_rgb): pass the panoramas' rgb")
        planes.append(rgb.permute(0, 1, 4, 2, 3).float() / 255.0)
    x = torch.cat(planes, 2)
    p, v = x.shape[:2]
    if x.shape[-1] != cfg.view_size:
        x = F.interpolate(x.flatten(0, 1), size=(cfg.view_size, cfg.view_size), mode="area")
        x = x.reshape(p, v, -1, cfg.view_size, cfg.view_size)
    return x


class BandedLayer(nn.Module):
    """A pre-norm transformer layer over the V view tokens in which view i attends only to the views i - n .. i + n
    around the circle (n = ``neighbours``: a banded attention mask), with a learned bias per head and offset.
    The band is computed directly: the keys and values of each offset are the tokens rolled by it."""

    def __init__(self, hidden: int, heads: int, neighbours: int):
        super().__init__()
        self.heads = heads
        self.offsets = list(range(-neighbours, neighbours + 1))
        self.norm1, self.norm2 = nn.LayerNorm(hidden), nn.LayerNorm(hidden)
        self.qkv = nn.Linear(hidden, 3 * hidden)
        self.proj = nn.Linear(hidden, hidden)
        self.mlp = nn.Sequential(nn.Linear(hidden, 4 * hidden), nn.GELU(), nn.Linear(4 * hidden, hidden))
        self.offset_bias = nn.Parameter(torch.zeros(heads, len(self.offsets)))

    def forward(self, x: Tensor) -> Tensor:  # (P, V, H) -> (P, V, H)
        p, v, hidden = x.shape
        q, k, w = self.qkv(self.norm1(x)).reshape(p, v, 3, self.heads, -1).unbind(2)  # each (P, V, heads, d)
        # Band member j of view i is view i + offsets[j]: roll by -offset brings it to row i.
        keys = torch.stack([torch.roll(k, -o, dims=1) for o in self.offsets], 3)  # (P, V, heads, n, d)
        values = torch.stack([torch.roll(w, -o, dims=1) for o in self.offsets], 3)
        logits = (q[:, :, :, None] * keys).sum(-1) / math.sqrt(q.shape[-1]) + self.offset_bias  # (P, V, heads, n)
        attended = (logits.softmax(-1)[..., None] * values).sum(3).reshape(p, v, hidden)
        x = x + self.proj(attended)
        return x + self.mlp(self.norm2(x))


class WaypointPredictor(nn.Module):
    """Depth (and RGB) panoramas -> heatmap logits (P, A, D); see the module docstring."""

    def __init__(self, cfg: WaypointConfig):
        super().__init__()
        self.cfg = cfg.validate()
        c = cfg.channels
        inputs = 4 if cfg.use_rgb else 1
        self.encoder = nn.Sequential(  # S -> S / 16 per side
            nn.Conv2d(inputs, c, 3, 2, 1), nn.ReLU(), nn.Conv2d(c, 2 * c, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(2 * c, 4 * c, 3, 2, 1), nn.ReLU(), nn.Conv2d(4 * c, 4 * c, 3, 2, 1), nn.ReLU(),
            nn.Flatten(), nn.Linear(4 * c * (cfg.view_size // 16) ** 2, cfg.hidden))
        self.layers = nn.ModuleList(BandedLayer(cfg.hidden, cfg.heads, cfg.neighbours) for _ in range(cfg.layers))
        self.norm = nn.LayerNorm(cfg.hidden)
        self.head = nn.Linear(cfg.hidden, BINS_PER_VIEW * DISTANCE_BINS)

    def forward(self, views: Tensor) -> Tensor:  # (P, V, C, s, s) of ``panorama_input`` -> (P, A, D) logits
        p, v = views.shape[:2]
        if v != NUM_VIEWS:
            raise VpnavError(f"the waypoint predictor reads panoramas of {NUM_VIEWS} views, not {v}")
        x = self.encoder(views.flatten(0, 1)).reshape(p, v, -1)
        for layer in self.layers:
            x = layer(x)
        logits = self.head(self.norm(x)).reshape(p, ANGLE_BINS, DISTANCE_BINS)  # view k's bins 10k .. 10k + 9
        return torch.roll(logits, -(BINS_PER_VIEW // 2), dims=1)  # ... are the directions 10k - 5 .. 10k + 4

    @torch.no_grad()
    def heatmaps(self, rgb: np.ndarray | None, depth: np.ndarray) -> np.ndarray:
        """(P, A, D) probabilities for panoramas of depth (P, V, S, S) and rgb (P, V, S, S, 3)."""
        device = next(self.parameters()).device
        was_training = self.training
        self.eval()
        try:
            depth_t = torch.as_tensor(_batched(depth, 4), device=device).float()
            rgb_t = None if rgb is None or not self.cfg.use_rgb else torch.as_tensor(_batched(rgb, 5), device=device)
            return torch.sigmoid(self(panorama_input(self.cfg, rgb_t, depth_t))).cpu().numpy()
        finally:
            self.train(was_training)

    def predict_waypoints(self, rgb: np.ndarray | None, depth: np.ndarray) -> list[np.ndarray]:
        """(K, 2) waypoints (angle, distance) of every panorama: depth (P, V, S, S) metres and rgb (P, V, S, S, 3)
        (the ContinuousObservation arrays, stacked; one panorama of (V, S, S) is a batch of one), decoded with
        the config's threshold, count and separation."""
        cfg = self.cfg
        return decode_heatmap(self.heatmaps(rgb, depth), cfg.threshold, cfg.max_waypoints, cfg.min_separation_deg)


def _batched(array: np.ndarray, ndim: int) -> np.ndarray:
    """``array`` with a leading batch axis of one when it is a single panorama (ndim - 1 axes)."""
    array = np.asarray(array)
    return array[None] if array.ndim == ndim - 1 else array
