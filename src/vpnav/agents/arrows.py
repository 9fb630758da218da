"""Read a drawn trajectory back out of a visual prompt's pixels: green arrows -> ordered waypoints.

The drawing's constants (colour, pull-back, tip, crop margin) are vpnav.data.prompts'; the parser's tuned numbers
are the constants below. Steps: each pixel's greenness (salt-and-pepper pixels re-estimated), stroke components
split into straight arrows, each arrow's ends and head, the arrows chained head to tail, the waypoints solved at
the joints, the scale of a stretched crop estimated per axis (see docs/architecture.md, "The arrow parser").
Coordinates are (x, y) = (column, row) of the S x S image, pixel centres at integers.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from vpnav.data.prompts import (
    ARROW_COLOR,
    ARROW_SHORT_SHARE,
    ARROW_SHORTEN,
    ARROW_TIP,
    CROP_MARGIN,
    fill_holes,
    impulse_pixels,
)

# What the drawing fixes (vpnav.data.prompts), as the parser uses it
STROKE_CHANNEL = int(np.argmax(ARROW_COLOR))  # the arrows are drawn in this pure channel (green) ...
RIVAL_CHANNELS = tuple(c for c in range(3) if c != STROKE_CHANNEL)  # ... and hold none of these
SHORT_CUT = ARROW_SHORT_SHARE / (1 - 2 * ARROW_SHORT_SHARE)  # a short step's cut per length of its drawn arrow
# Tuned on clean and noisy prompts
CORE_EXCESS = 150  # G - max(R, B) of a stroke's core pixels (furniture plants reach about 130)
EDGE_EXCESS = 30  # ... of the faintest rim pixels kept
MIN_MASS = 2.5  # components lighter than this (summed weight) are noise
TAIL_BIAS = 1.25  # the half-mass crossing lies this many map px beyond the true tail (round caps) ...
HEAD_BIAS = 1.7  # ... and beyond the true tip (the wings' caps); measured on clean prompts
JOINT_PULL = 0.05  # weight of the a = b pull on the joints
CUT_PULL = 0.02  # weight of the pull of a joint's cuts towards the width-based guess
ASPECTS = (1.4, 2.0, 2.8, 4.0, 5.6, 8.0)  # axis shrinks tried on stretched prompts
GOOD_SHAPE = 0.02  # a parse whose shape cost is below this is kept without trying the shrinks
NECK_PIECE = 0.2  # a component's solid piece at least this share of its mass may be an arrow of its own
NECK_ANGLE = np.radians(25.0)  # solid pieces within this angle of one line are one stroke
STROKE_WIDTH = 3.3  # an ARROW_THICKNESS anti-aliased stroke's mass per unit length, in map px (measured)
SOLID_WEIGHT = 0.3  # greenness weight of a stroke's solid pixels, on which its width is measured
RIDGE_PERCENTILE = 90  # a stroke's half-width: this percentile of the distance transform on its solid pixels
MIN_HALF_WIDTH = 0.75  # px, the narrowest half-width a stroke is given
FALLBACK_HALF_WIDTH = 1.0  # px, the half-width of a stroke too thin to measure
MAX_RUNS = 12  # straight runs peeled off one component at most
LEFTOVER_MASS = 0.12  # peeling stops when less than this share of the component's mass is left
LINE_BAND = 0.9  # half-widths: a line's pixels lie this close to it
RUN_GAP = 1.5  # half-widths (2 px at least): a longer gap along a line ends its run
RIM_WIDTH = 1.5  # half-widths: the pixels this close to a run are its rims and go with it
MIN_RUN = 2.5  # half-widths: a shorter run is neither an arrow nor a wing
WING_LENGTH = ARROW_TIP + 0.05  # a wing is at most this share of its shaft (the drawn tip, and slack) ...
WING_CAPS = 2.0  # ... plus this many half-widths (its round caps)
WING_REACH = (0.1, 4.0, 1.0)  # a wing's near end lies within 0.1 shaft + 4 half-widths + 1 px of the tip ...
WING_FAR_END = 0.25  # ... and its far end within this share of the shaft more
WING_BACK = -0.3  # a run pointing on past the tip (cosine with the shaft's way back below this) is no wing
RING_ROUNDNESS = 0.5  # a ring's mass spreads evenly: its smaller variance above this share of the larger
RING_HOLLOW = 0.6  # a ring's mean distance from its centre exceeds this share of its radius (an empty centre)
RING_MIN_RADIUS = 2.0  # px
SHAFT_MIDDLE = 0.3  # the shaft: within this share of an arrow's span either side of its middle
PROFILE_BIN = 0.5  # px, bin of the mass profile along an arrow's axis
SCALE_GRID = (0.8, 12.0, 141)  # scales searched: this range times the crop rule's bound, this many log steps
SIGMA_EQUAL_AXES = 0.7  # log units: the weak pull of the two axes' scales to one another ...
SIGMA_BOUND = 1.0  # ... and to the crop rule's bound,
SIGMA_BELOW_BOUND = 0.03  # ... which a scale below it pays for steeply
SIGMA_CUT = (0.7, 0.03)  # a cut of c prompt px measures the scale to 0.7 / c + 0.03 log units ...
SIGMA_DENSITY = 0.12  # ... and a shaft's mass per length to this
MIN_CUT = 0.5  # prompt px: a shorter cut measures nothing ...
MAX_CUT_SHARE = 0.4  # ... nor one longer than this share of its arrow (a short step's: it measures the step)
MIN_DENSITY_LENGTH = 6.0  # prompt px: a shorter arrow's mass per length measures nothing
MIN_SHRUNK_SIZE = 8  # px, the smallest side of a shrunk image
BLOB_RATIO = 1.5  # an arrow is longer than this many times its mass per length (else a blob)
SHRINK_COST = 0.01  # the shape cost of a shrink, times its squared log area
UNCROPPED_LOWER = 0.3  # form a: the scale grid starts at this share of what the strokes' width says
STRETCH_RETRY = 1.2  # a best parse stretched more than this is parsed again at its own stretch


@dataclass(frozen=True)
class Arrow:
    """One parsed arrow: tail and head (x, y) and how clearly its head was seen (-1..1, > 0 agrees)."""

    tail: np.ndarray
    head: np.ndarray
    head_vote: float
    density: float = 0.0  # shaft mass (summed greenness) per prompt pixel of length

    @property
    def length(self) -> float:
        return float(np.hypot(*(self.head - self.tail)))

    @property
    def direction(self) -> np.ndarray:
        d = self.head - self.tail
        return d / max(float(np.hypot(*d)), 1e-9)


@dataclass(frozen=True)
class PromptScale:
    """Prompt pixels per map pixel along the image's x and y axes.

    `xy` is the best estimate; `lower` the bound the crop rule gives (both axes are at least this); `measured`
    tells whether `xy` comes from the arrows' cuts (else it is the crop rule's isotropic value).
    """

    xy: np.ndarray
    lower: float
    measured: bool


@dataclass(frozen=True)
class ParsedPrompt:
    """The trajectory read from one prompt image: waypoints (n, 2) in drawing order, scale, arrows."""

    size: tuple[int, int]  # (height, width)
    waypoints: np.ndarray
    arrows: tuple[Arrow, ...]
    scale: PromptScale
    direction_confidence: float  # mean head vote along the chosen direction, 0..1

    def displacements_map_px(self, scale: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) waypoints relative to the first, in map pixels (x right, y down) under `scale` (x, y)."""
        s = self.scale.xy if scale is None else np.asarray(scale, dtype=np.float64)
        return (self.waypoints - self.waypoints[:1]) / s


def green_weight(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 greenness in [0, 1]: (G - max(R, B)) / 255, with salt-and-pepper pixels re-estimated."""
    rgb = np.asarray(image)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 image, got shape {rgb.shape}")
    rgb16 = rgb.astype(np.int16)
    excess = rgb16[..., STROKE_CHANNEL] - np.maximum(rgb16[..., RIVAL_CHANNELS[0]], rgb16[..., RIVAL_CHANNELS[1]])
    weight = np.clip(excess, 0, 255).astype(np.float32) / 255.0
    holes = impulse_pixels(rgb)
    return weight if holes is None else fill_holes(weight, holes)


def stroke_components(weight: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The green strokes: [(points (k, 2) x, y float, weights (k,))], each a component holding a core pixel."""
    edge = (weight >= EDGE_EXCESS / 255.0).astype(np.uint8)
    count, labels = cv2.connectedComponents(edge, connectivity=8)
    core_labels = np.unique(labels[weight >= CORE_EXCESS / 255.0])
    ys, xs = np.nonzero(labels)
    lab = labels[ys, xs]
    order = np.argsort(lab, kind="stable")
    ys, xs, lab = ys[order], xs[order], lab[order]
    bounds = np.searchsorted(lab, np.arange(1, count + 1))
    out = []
    for k in core_labels[core_labels > 0]:
        sl = slice(bounds[k - 1], bounds[k])
        pts = np.column_stack([xs[sl], ys[sl]]).astype(np.float64)
        w = weight[ys[sl], xs[sl]].astype(np.float64)
        if w.sum() >= MIN_MASS:
            out.append((pts, w))
    return out


def _stroke_half_width(pts: np.ndarray, w: np.ndarray) -> float:
    """Half-width of a component's strokes: the distance transform's high values on its solid pixels."""
    lo = pts.min(0).astype(np.int64)
    size = pts.max(0).astype(np.int64) - lo + 3
    mask = np.zeros((size[1], size[0]), np.uint8)
    ij = pts.astype(np.int64) - lo + 1
    mask[ij[:, 1], ij[:, 0]] = w >= SOLID_WEIGHT
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 3)
    ridge = dist[ij[:, 1], ij[:, 0]]
    measured = float(np.percentile(ridge[ridge > 0], RIDGE_PERCENTILE)) if (ridge > 0).any() else FALLBACK_HALF_WIDTH
    return max(measured, MIN_HALF_WIDTH)


def _split_at_necks(pts: np.ndarray, w: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split a component where only faint rim pixels join its solid parts: two short arrows meeting at a sharp
    turn touch by their anti-aliased rims, and wide strokes leave the line search no room to tell them apart.

    The parts are the component's core pixels' connected pieces, each pixel going to the nearest; a piece
    lighter than NECK_PIECE of the component joins its neighbour (a wing, a stroke's end), and pieces that
    continue one another along one line (a thin stroke whose core breaks) stay together.
    """
    lo = pts.min(0).astype(np.int64)
    size = pts.max(0).astype(np.int64) - lo + 3
    ij = pts.astype(np.int64) - lo + 1
    core = np.zeros((size[1], size[0]), np.uint8)
    core[ij[:, 1], ij[:, 0]] = w >= CORE_EXCESS / 255.0
    count, labels = cv2.connectedComponents(core, connectivity=8)
    if count <= 2:
        return [(pts, w)]
    dist = np.stack([cv2.distanceTransform((labels != k).astype(np.uint8), cv2.DIST_L2, 3)[ij[:, 1], ij[:, 0]]
                     for k in range(1, count)], 1)
    owner = np.argmin(dist, 1)
    mass = np.bincount(owner, weights=w, minlength=count - 1)
    big = np.flatnonzero(mass >= NECK_PIECE * w.sum())
    if len(big) < 2:
        return [(pts, w)]
    owner = big[np.argmin(dist[:, big], 1)]
    pieces = [(pts[owner == k], w[owner == k]) for k in big]
    centres = [np.average(p, axis=0, weights=pw) for p, pw in pieces]
    axes = [_principal_axis(p - c, pw) for (p, pw), c in zip(pieces, centres, strict=True)]
    for i in range(len(pieces)):
        for j in range(i + 1, len(pieces)):
            join = centres[j] - centres[i]
            join = join / max(float(np.hypot(*join)), 1e-9)
            if min(abs(axes[i] @ axes[j]), abs(axes[i] @ join), abs(axes[j] @ join)) > np.cos(NECK_ANGLE):
                return [(pts, w)]
    return pieces


def _split_lines(pts: np.ndarray, w: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Split a component into its arrows (touching or crossing ones), each with its head's wings.

    Straight runs are peeled off one at a time: the weighted Hough peak gives a line, its band of pixels
    (half a stroke width either side) the longest contiguous run along it. A run is a wing, not an arrow,
    when it is short against an arrow found before it and lies beside that arrow's tip without pointing on
    past it; wings and leftover pixels join the nearest arrow.
    """
    half = _stroke_half_width(pts, w)
    angles = np.radians(np.arange(0.0, 180.0, 1.0))
    bin_px = half / 2.0
    normals = np.stack([np.cos(angles), np.sin(angles)], 1)
    remaining = np.ones(len(pts), bool)
    shafts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (pixel mask, end a, end b)
    total = float(w.sum())
    for _ in range(MAX_RUNS):
        if w[remaining].sum() < LEFTOVER_MASS * total:
            break
        idx = np.flatnonzero(remaining)
        rho = pts[idx] @ normals.T  # (k, A)
        offset = rho.min()
        bins = np.floor((rho - offset) / bin_px).astype(np.int64)
        # Votes per (angle, bin) cell, behind two empty bins: each pixel's weight added in turn, as np.add.at
        # would, then a band 3 bins (1.5 half-widths) wide summed as v[j] + v[j - 1] + v[j - 2].
        columns = int(bins.max()) + 6
        cells = (bins + 2 + np.arange(len(angles)) * columns).ravel()
        weights = np.broadcast_to(w[idx, None] ** 2, bins.shape).ravel()
        padded = np.bincount(cells, weights, minlength=len(angles) * columns).reshape(len(angles), columns)
        votes = padded[:, 2:] + padded[:, 1:-1] + padded[:, :-2]
        a, b = np.unravel_index(np.argmax(votes), votes.shape)
        centre = offset + (b - 0.5) * bin_px
        band = np.abs(rho[:, a] - centre) <= LINE_BAND * half
        direction = np.array([-normals[a, 1], normals[a, 0]])
        t = pts[idx] @ direction
        run = _longest_run(t, band, max(2.0, RUN_GAP * half))
        if not run.any():
            break
        members = idx[run]
        tt = t[run]
        end_a, end_b = pts[members[np.argmin(tt)]], pts[members[np.argmax(tt)]]
        length = float(tt.max() - tt.min())
        remaining[members] = False
        remaining &= _segment_distance(pts, end_a, end_b) > RIM_WIDTH * half
        if length < MIN_RUN * half:
            continue
        if not _is_wing(end_a, end_b, length, shafts, half):
            mask = np.zeros(len(pts), bool)
            mask[members] = True
            shafts.append((mask, end_a, end_b))
    if len(shafts) <= 1:
        return [(pts, w)]
    dist = np.stack([_segment_distance(pts, ea, eb) for _, ea, eb in shafts], 1)
    owner = np.argmin(dist, 1)
    for k, (mask, _, _) in enumerate(shafts):
        owner[mask] = k
    return [(pts[owner == k], w[owner == k]) for k in range(len(shafts)) if w[owner == k].sum() >= MIN_MASS]


def _longest_run(t: np.ndarray, band: np.ndarray, max_gap: float) -> np.ndarray:
    """Mask of the band's points forming the longest run along t without a gap above max_gap."""
    idx = np.flatnonzero(band)
    if idx.size == 0:
        return band
    order = idx[np.argsort(t[idx])]
    ts = t[order]
    breaks = np.flatnonzero(np.diff(ts) > max_gap)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks + 1, [len(ts)]])
    k = int(np.argmax(ts[stops - 1] - ts[starts]))
    run = np.zeros_like(band)
    run[order[starts[k]:stops[k]]] = True
    return run


def _is_wing(end_a: np.ndarray, end_b: np.ndarray, length: float,
             shafts: list[tuple[np.ndarray, np.ndarray, np.ndarray]], half: float) -> bool:
    """Whether a run is the wing of an arrow found before: short, within reach of its tip, not going on."""
    for _, sa, sb in shafts:
        shaft_length = float(np.hypot(*(sb - sa)))
        if length > WING_LENGTH * shaft_length + WING_CAPS * half:
            continue
        for tip, tail in ((sa, sb), (sb, sa)):
            near, far = (end_a, end_b) if np.hypot(*(end_a - tip)) <= np.hypot(*(end_b - tip)) else (end_b, end_a)
            reach = WING_REACH[0] * shaft_length + WING_REACH[1] * half + WING_REACH[2]
            if np.hypot(*(near - tip)) > reach or np.hypot(*(far - tip)) > WING_FAR_END * shaft_length + reach:
                continue
            back = (tail - tip) / max(shaft_length, 1e-9)
            out = (far - near) / max(float(np.hypot(*(far - near))), 1e-9)
            if float(back @ out) > WING_BACK:  # not pointing on past the tip (what is left of a wing may bend)
                return True
    return False


def _segment_distance(pts: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    t = np.clip(((pts - a) @ d) / max(float(d @ d), 1e-9), 0.0, 1.0)
    return np.linalg.norm(pts - (a + t[:, None] * d), axis=1)


def _principal_axis(centred: np.ndarray, w: np.ndarray) -> np.ndarray:
    cov = (centred * w[:, None]).T @ centred / w.sum()
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, 1]


def _is_ring(pts: np.ndarray, w: np.ndarray) -> bool:
    """A single-waypoint mark: a closed ring (round mass, empty centre)."""
    centre = np.average(pts, axis=0, weights=w)
    cov = ((pts - centre) * w[:, None]).T @ (pts - centre) / w.sum()
    low, high = np.linalg.eigvalsh(cov)
    radius = np.sqrt(low + high)
    hollow = np.average(np.linalg.norm(pts - centre, axis=1), weights=w) > RING_HOLLOW * radius
    return bool(low > RING_ROUNDNESS * high and hollow and radius > RING_MIN_RADIUS)


def fit_arrow(pts: np.ndarray, w: np.ndarray) -> Arrow:
    """Tail, head and head vote of one straight arrow's pixels (points (k, 2), weights (k,))."""
    centre = np.average(pts, axis=0, weights=w)
    axis = _principal_axis(pts - centre, w)
    normal = np.array([-axis[1], axis[0]])
    t = (pts - centre) @ axis
    n = (pts - centre) @ normal
    # stroke half-width: weighted spread across the axis near the middle (the shaft)
    span = t.max() - t.min()
    middle = np.abs(t - (t.max() + t.min()) / 2) < SHAFT_MIDDLE * span
    if middle.any():
        half_width = float(np.sqrt(3.0 * np.average(n[middle] ** 2, weights=w[middle])))
    else:
        half_width = FALLBACK_HALF_WIDTH
    density = float(w[middle].sum()) / max(2 * SHAFT_MIDDLE * span, 1e-6)
    lo, hi = _profile_ends(t, w)
    length = max(hi - lo, 1e-6)
    zone = WING_LENGTH * length + half_width  # where the head's wings lie
    off = np.maximum(np.abs(n) - half_width, 0.0) * w
    at_lo, at_hi = float(off[t < lo + zone].sum()), float(off[t > hi - zone].sum())
    vote = (at_hi - at_lo) / max(at_hi + at_lo, 1e-6)
    # the caps' bias, in prompt px: map px times the scale across the stroke (density / STROKE_WIDTH)
    across = density / STROKE_WIDTH
    tail_bias, head_bias = (TAIL_BIAS * across, HEAD_BIAS * across)
    if vote >= 0:
        return Arrow(centre + (lo + tail_bias) * axis, centre + (hi - head_bias) * axis, vote, density)
    return Arrow(centre + (hi - tail_bias) * axis, centre + (lo + head_bias) * axis, -vote, density)


def _profile_ends(t: np.ndarray, w: np.ndarray, bin_px: float = PROFILE_BIN) -> tuple[float, float]:
    """Where the mass profile along the axis falls to half of the shaft's level, at both ends."""
    start = t.min() - 1.0
    idx = ((t - start) / bin_px).astype(np.int64)
    profile = np.bincount(idx, weights=w, minlength=idx.max() + 3) / bin_px
    centres = start + (np.arange(len(profile)) + 0.5) * bin_px
    filled = np.flatnonzero(profile > 0)
    inner = profile[filled[len(filled) // 4: max(3 * len(filled) // 4, len(filled) // 4 + 1)]]
    level = 0.5 * float(np.median(inner))
    above = np.flatnonzero(profile >= level)
    first, last = above[0], above[-1]

    def crossing(i_in: int, i_out: int) -> float:
        f_in, f_out = profile[i_in], profile[i_out]
        frac = (f_in - level) / max(f_in - f_out, 1e-9)
        return float(centres[i_in] + frac * (centres[i_out] - centres[i_in]))

    return crossing(first, max(first - 1, 0)), crossing(last, min(last + 1, len(profile) - 1))


def _chain(arrows: list[Arrow]) -> tuple[list[Arrow], float]:
    """Order arrows head-to-tail: greedy end-point linking, then the direction the head votes agree on."""
    n = len(arrows)
    if n == 1:
        return arrows, abs(arrows[0].head_vote)
    ends = np.array([[a.tail, a.head] for a in arrows]).reshape(2 * n, 2)
    dist = np.linalg.norm(ends[:, None] - ends[None], axis=-1)
    owner = np.arange(2 * n) // 2
    dist[owner[:, None] == owner[None, :]] = np.inf
    parent = list(range(n))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    partner = np.full(2 * n, -1)
    pairs = np.dstack(np.unravel_index(np.argsort(dist, axis=None), dist.shape))[0]
    links = 0
    for e, f in pairs:
        if links == n - 1:
            break
        if e >= f or partner[e] >= 0 or partner[f] >= 0 or root(owner[e]) == root(owner[f]):
            continue
        partner[e], partner[f] = f, e
        parent[root(owner[e])] = root(owner[f])
        links += 1
    # walk from a free end point: each arrow is entered at one end and left at its other
    free = np.flatnonzero(partner < 0)
    entry = int(free[0])
    walk = []  # (arrow index, exit end is the head)
    for _ in range(n):
        k = owner[entry]
        exit_end = entry ^ 1
        walk.append((k, exit_end % 2 == 1))
        entry = int(partner[exit_end])
        if entry < 0:
            break
    votes = np.array([arrows[k].head_vote * (1 if forward else -1) for k, forward in walk])
    if votes.sum() < 0:
        walk = [(k, not forward) for k, forward in reversed(walk)]
        votes = -votes[::-1]
    ordered = [arrows[k] if forward else Arrow(arrows[k].head, arrows[k].tail, -arrows[k].head_vote, arrows[k].density)
               for k, forward in walk]
    return ordered, float(np.clip(votes.mean(), 0.0, 1.0))


def _joint(first: Arrow, second: Arrow) -> tuple[np.ndarray, float, float, float]:
    """The waypoint between two chained arrows, the cuts (prompt px) beyond the head and before the tail, and
    how far the two arrows' lines miss each other there (0 for a clean joint)."""
    u, v = first.direction, second.direction
    gap = second.tail - first.head
    # the cut the strokes' width suggests (ARROW_SHORTEN at the scale across the strokes), for hairpins whose
    # nearly opposite lines leave a + b open
    expected = ARROW_SHORTEN * 0.5 * (first.density + second.density) / STROKE_WIDTH
    # minimise |a u + b v - gap|^2 + JOINT_PULL (a - b)^2 + CUT_PULL ((a - expected)^2 + (b - expected)^2)
    m = np.array([[1.0 + JOINT_PULL + CUT_PULL, u @ v - JOINT_PULL], [u @ v - JOINT_PULL, 1.0 + JOINT_PULL + CUT_PULL]])
    rhs = np.array([u @ gap, v @ gap]) + CUT_PULL * expected
    (a, b), *_ = np.linalg.lstsq(m, rhs, rcond=None)
    a, b = max(a, 0.0), max(b, 0.0)
    point = 0.5 * (first.head + a * u + second.tail - b * v)
    return point, a, b, float(np.hypot(*(first.head + a * u - second.tail + b * v)))


def estimate_scale(arrows: Sequence[Arrow], cuts: Sequence[tuple[np.ndarray, float, float]],
                   lower: np.ndarray | float) -> np.ndarray:
    """Per-axis prompt px per map px (sx, sy) that best explains the arrows, by a grid search in log scale.

    Evidence, each a residual in log units:
    - a joint's cut c (prompt px) along unit direction d is ARROW_SHORTEN map px: c |S^-1 d| = ARROW_SHORTEN
      (cuts of short steps are left out: they measure the step, not the scale);
    - a shaft's mass per prompt px of length is STROKE_WIDTH map px across it: W sqrt(dx^2 sy^2 + dy^2 sx^2);
    - the crop rule's lower bound (no axis is scaled less), and weak pulls to equal axes and to the bound,
      which is the exact scale when the tight crop removed nothing.
    """
    bound = np.log(np.broadcast_to(np.asarray(lower, dtype=np.float64), (2,)))
    low, high, count = SCALE_GRID
    steps = np.linspace(np.log(low), np.log(high), count)
    lx, ly = np.meshgrid(bound[0] + steps, bound[1] + steps, indexing="ij")
    sx, sy = np.exp(lx), np.exp(ly)
    cost = (((lx - ly) / SIGMA_EQUAL_AXES) ** 2 + ((lx - bound[0]) / SIGMA_BOUND) ** 2
            + ((ly - bound[1]) / SIGMA_BOUND) ** 2)
    cost += ((np.minimum(lx - bound[0], 0) / SIGMA_BELOW_BOUND) ** 2
             + (np.minimum(ly - bound[1], 0) / SIGMA_BELOW_BOUND) ** 2)
    for d, c, length in cuts:
        if not _measures_scale(c, length):
            continue
        predicted = ARROW_SHORTEN / np.hypot(d[0] / sx, d[1] / sy)
        cost += ((np.log(c) - np.log(predicted)) / (SIGMA_CUT[0] / c + SIGMA_CUT[1])) ** 2
    for a in arrows:
        if a.density <= 0 or a.length < MIN_DENSITY_LENGTH:
            continue
        d = a.direction
        predicted = STROKE_WIDTH * np.hypot(d[0] * sy, d[1] * sx)
        cost += ((np.log(a.density) - np.log(predicted)) / SIGMA_DENSITY) ** 2
    i, j = np.unravel_index(np.argmin(cost), cost.shape)
    return np.array([sx[i, j], sy[i, j]])


def _measures_scale(cut: float, length: float) -> bool:
    """Whether a joint's cut (prompt px) beside an arrow of `length` measures the scale (not too short, and not
    a short step's, which measures the step)."""
    return MIN_CUT < cut <= MAX_CUT_SHARE * length


def _end_cut(arrow: Arrow, scale: np.ndarray) -> float:
    """The cut beyond an end of `arrow` (prompt px): ARROW_SHORTEN map px along its direction, or a short step's."""
    d = arrow.direction
    full = ARROW_SHORTEN / float(np.hypot(d[0] / scale[0], d[1] / scale[1]))
    return min(full, arrow.length * SHORT_CUT)


@dataclass(frozen=True)
class _Parse:
    waypoints: np.ndarray
    arrows: list[Arrow]
    scale: np.ndarray
    lower: float
    confidence: float
    shape_cost: float


def _parse_weight(weight: np.ndarray, shrink: tuple[float, float], cropped: bool = True) -> _Parse | None:
    """Parse a greenness map after shrinking its axes by `shrink` (x, y); results in the unshrunk pixels.

    `shape_cost` says how well the strokes look like strokes of one width at one scale in the shrunk image
    (every shaft's width and every joint's cut agreeing): small when the shrink undid the tight crop's
    stretch.
    """
    height, width = weight.shape
    if shrink != (1.0, 1.0):
        size_xy = (max(int(round(width / shrink[0])), MIN_SHRUNK_SIZE),
                   max(int(round(height / shrink[1])), MIN_SHRUNK_SIZE))
        weight = cv2.resize(weight, size_xy, interpolation=cv2.INTER_AREA)
    factor = np.array([width / weight.shape[1], height / weight.shape[0]])
    size = float(max(height, width))
    components = stroke_components(weight)
    if not components:
        return None
    if len(components) == 1 and _is_ring(*components[0]):
        centre = (np.average(components[0][0], axis=0, weights=components[0][1]) + 0.5) * factor - 0.5
        iso = size / CROP_MARGIN
        return _Parse(centre[None], [], np.full(2, iso), iso, 1.0, 0.0)
    parts = [p for pts, w in components for piece in _split_at_necks(pts, w) for p in _split_lines(*piece)]
    if not parts:  # strokes but no line piece (a closed loop squeezed by the shrink): no parse at this scale
        return None
    arrows, confidence = _chain([fit_arrow(pts, w) for pts, w in parts])
    interior, cuts, misses = [], [], []
    for first, second in zip(arrows[:-1], arrows[1:], strict=True):
        point, a, b, miss = _joint(first, second)
        interior.append(point)
        misses.append(miss)
        cuts += [(first.direction, a, first.length), (second.direction, b, second.length)]
    density = np.array([max(a.density, 1e-3) for a in arrows])
    lengths = np.array([a.length for a in arrows])
    evidence = np.concatenate([np.log(density / STROKE_WIDTH),
                               [np.log(c / ARROW_SHORTEN) for _, c, length in cuts if _measures_scale(c, length)]])
    shape_cost = float(np.mean((evidence - np.median(evidence)) ** 2)) if len(evidence) > 1 else 0.0
    # an arrow is longer than its stroke is wide (a blob says the image is stretched across it)
    shape_cost += float(np.mean(np.maximum(np.log(BLOB_RATIO * density / np.maximum(lengths, 1e-3)), 0.0) ** 2))
    # chained arrows meet where their lines cross (a gap across them says they are not arrows)
    if misses:
        shape_cost += float(np.mean((np.array(misses) / np.median(density)) ** 2))
    shape_cost += SHRINK_COST * float(np.log(factor).sum() ** 2)
    # crop rule: the waypoints' extent e (prompt px) of an S px image is E S / (E + 60) without a tight crop,
    # so s = (S - e) / 60 there, and no axis is ever scaled less. e includes the end cuts: solve for s.
    extent_arrows = np.ptp(np.array([[a.tail, a.head] for a in arrows]).reshape(-1, 2), axis=0) * factor
    first_d, last_d = np.abs(arrows[0].direction), np.abs(arrows[-1].direction)
    lower = float(np.min((size - extent_arrows) / (CROP_MARGIN + ARROW_SHORTEN * (first_d + last_d))))
    if not cropped:  # no crop rule: the grid of scales starts well below what the strokes' width says
        lower = UNCROPPED_LOWER * float(np.median(density)) / STROKE_WIDTH
    lower = max(lower, 1e-3)
    scale = estimate_scale(arrows, cuts, lower / factor)
    start = arrows[0].tail - _end_cut(arrows[0], scale) * arrows[0].direction
    end = arrows[-1].head + _end_cut(arrows[-1], scale) * arrows[-1].direction
    waypoints = np.vstack([start, *interior, end])
    unshrunk = [Arrow((a.tail + 0.5) * factor - 0.5, (a.head + 0.5) * factor - 0.5, a.head_vote,
                      a.density * factor.prod() / float(np.hypot(*(a.direction * factor)))) for a in arrows]
    return _Parse((waypoints + 0.5) * factor - 0.5, unshrunk, scale * factor, lower, confidence, shape_cost)


def parse_prompt(image: np.ndarray, cropped: bool = True) -> ParsedPrompt:
    """Parse one prompt image (H x W x 3 uint8 RGB) into its ordered waypoints; see the module docstring.

    `cropped`: the image is a trajectory crop (forms b-e), so the crop rule bounds the scale; form a shows the
    whole floor map, where only the arrows tell the scale.

    A tight crop can stretch one axis several times over (a straight corridor on a schematic map), which
    turns arrows into blobs; when the strokes do not look like strokes of one width (see `_parse_weight`),
    the image is parsed again with either axis shrunk by each of ASPECTS and the most consistent parse wins.
    """
    height, width = image.shape[:2]
    weight = green_weight(image)
    best = _parse_weight(weight, (1.0, 1.0), cropped)
    if best is not None and best.shape_cost > GOOD_SHAPE:
        shrinks = [(k, 1.0) for k in ASPECTS] + [(1.0, k) for k in ASPECTS]
        for shrink in shrinks:
            other = _parse_weight(weight, shrink, cropped)
            if other is not None and other.shape_cost < best.shape_cost:
                best = other
        # one more parse at the stretch the best parse measured, between the grid's steps
        ratio = float(best.scale[0] / best.scale[1])
        if abs(np.log(ratio)) > np.log(STRETCH_RETRY):
            other = _parse_weight(weight, (ratio, 1.0) if ratio > 1 else (1.0, 1.0 / ratio), cropped)
            if other is not None and other.shape_cost < best.shape_cost:
                best = other
    if best is None:
        return ParsedPrompt((height, width), np.zeros((0, 2)), (), PromptScale(np.ones(2), 0.0, False), 0.0)
    return ParsedPrompt((height, width), best.waypoints, tuple(best.arrows),
                        PromptScale(best.scale, best.lower, bool(best.arrows)), best.confidence)


def parse_prompts(images: Sequence[np.ndarray], cropped: bool = True) -> list[ParsedPrompt]:
    """Parse an episode's prompt images (their pixels, as observations carry them), keeping their order."""
    return [parse_prompt(image, cropped) for image in images]
