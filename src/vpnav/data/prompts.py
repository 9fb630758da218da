"""Visual prompts: a trajectory drawn with green arrows on top-view floor maps, cropped, one image per floor.

For each floor run (consecutive waypoints on one floor), as in the paper: draw the arrows (numbered dots for
forms c/d), crop a trajectory-centred square (form a keeps the whole map), crop tight, resize to S x S. Forms:
a = whole map + lines, b = cropped map without marks, c = cropped + numbered dots, d = cropped + lines +
numbered dots, e = cropped + lines (the default). The drawing constants below are the arrow parser's too
(vpnav.agents.arrows); the steps and the decisions beyond the paper: docs/architecture.md, "Visual prompts".
"""

from __future__ import annotations

import collections
import json
import os
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Protocol, TypeVar

import cv2
import numpy as np

from vpnav.data.episodes import ContinuousEpisode, Episode
from vpnav.data.maps import MapStore, ScanMaps
from vpnav.errors import VpnavError
from vpnav.fileio import safe_name
from vpnav.world.mapframe import MapFrame

E = TypeVar("E", Episode, ContinuousEpisode, contravariant=True)  # an episode of either setting

PromptForm = Literal["a", "b", "c", "d", "e"]
FORMS: tuple[str, ...] = typing.get_args(PromptForm)
DEFAULT_FORM = "e"
DEFAULT_SIZE = 224
ROTATIONS = (0, 90, 180, 270)
INDEX_FILE = "index.json"

# The drawing; vpnav.agents.arrows parses it with these same values.
ARROW_COLOR = (0, 255, 0)
ARROW_THICKNESS = 2  # px
ARROW_TIP = 0.15  # the arrow head's share of the arrow
ARROW_SHORTEN = 9.0  # map px every arrow is pulled back by at both ends ...
ARROW_SHORT_SHARE = 0.25  # ... or this share of its step when that is less (steps under 36 px)
CROP_MARGIN = 60  # map px: the trajectory crop's side is the waypoints' extent plus this
RING_RADIUS = 6
DOT_COLOR = (255, 0, 0)
DOT_TEXT_COLOR = (255, 255, 255)
DOT_RADIUS = 7
GREY_THRESHOLD = 1
IMPULSE_FRACTION = 0.01  # more pure-white pixels than this: an image carries salt-and-pepper noise
SHIFT = 4  # cv2 drawing works in fixed point with 4 fractional bits (1/16 px)
_ONE = 1 << SHIFT

Waypoint = tuple[int, tuple[float, float]]  # (floor index, (u, v) pixel)


@dataclass(frozen=True)
class PromptImage:
    """One prompt image: S x S x 3 uint8 RGB, the floor it shows and, when known, where the waypoints drawn on it
    lie: (n, 2) float (x, y) pixel positions (pixel centres at integers), after any rotation (a waypoint that
    drop-first noise leaves undrawn is not among them, and ``undrawn_start`` then says so). Drawn prompts know
    them; prompts read back from PNG files do not (None). Only the pixels are for agents (the environment's
    observations carry nothing else); the floor, the waypoints and ``undrawn_start`` are the truth, for training,
    scoring and tests."""

    image: np.ndarray
    floor: int
    points: np.ndarray | None = None
    undrawn_start: bool = False  # drop-first noise left the path's first waypoint (the agent's start) out of this
    # image: the route drawn begins one move after the start


@dataclass(frozen=True)
class Noise:
    """Perturbations of a prompt: salt-and-pepper ratio, first arrow removed, end-point jitter sigma (px)."""

    salt_pepper: float = 0.0
    drop_first: bool = False
    jitter: float = 0.0

    @property
    def redraws(self) -> bool:
        """Whether the noise changes the drawing itself (not only the final pixels)."""
        return self.drop_first or self.jitter > 0


@dataclass(frozen=True)
class SeededNoise:
    """A prompt noise with the seed of its random draws: the same noisy prompt every time it is drawn."""

    noise: Noise
    seed: int


class PromptSource(Protocol[E]):
    def get(self, episode: E, rotation: int = 0) -> list: ...


def episode_prompt(source: PromptSource[E], episode: E, rotation: int, noise: SeededNoise | None) -> list:
    """The episode's prompt images from ``source``, turned by ``rotation`` and drawn with ``noise`` if any; only
    prompts vpnav draws or stored (DrawnPrompts, PrecomputedPrompts) take noise, another source raises VpnavError."""
    if noise is None:
        return source.get(episode, rotation)
    if not isinstance(source, DrawnPrompts | PrecomputedPrompts):
        raise VpnavError(f"prompt noise needs prompts drawn by vpnav, not a {type(source).__name__}")
    return source.get(episode, rotation, noise.noise, np.random.default_rng(noise.seed))


def parse_noise(text: str | None) -> Noise:
    """Parse a noise spec: "salt-pepper:P", "drop-first", "jitter:SIGMA", comma-separated, or "none"."""
    if text is None or text.strip().lower() in ("", "none"):
        return Noise()
    salt, drop, jitter = 0.0, False, 0.0
    for part in text.split(","):
        name, _, value = part.strip().partition(":")
        try:
            if name == "salt-pepper" and value:
                salt = float(value)
                if not 0.0 <= salt <= 1.0:
                    raise ValueError("the ratio must lie in [0, 1]")
            elif name == "jitter" and value:
                jitter = float(value)
                if not (jitter >= 0 and np.isfinite(jitter)):
                    raise ValueError("sigma must be a non-negative number of pixels")
            elif name == "drop-first" and not value:
                drop = True
            else:
                raise ValueError("expected salt-pepper:P, drop-first or jitter:SIGMA")
        except ValueError as e:
            raise VpnavError(f"bad noise spec {part.strip()!r} in {text!r}: {e}") from None
    return Noise(salt, drop, jitter)


def floor_runs(waypoints: Sequence[Waypoint]) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Split waypoints into maximal same-floor runs in traversal order: [(floor, (n, 2) pixels, indices)]."""
    runs: list[tuple[int, list, list]] = []
    for i, (floor, uv) in enumerate(waypoints):
        if not runs or runs[-1][0] != floor:
            runs.append((floor, [], []))
        runs[-1][1].append(uv)
        runs[-1][2].append(i)
    return [(f, np.asarray(p, dtype=np.float64).reshape(-1, 2), np.asarray(ix)) for f, p, ix in runs]


def crop_box(points: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """The trajectory crop (x0, y0, x1, y1), half-open: side max(w, h) + 60 centred on the points, clamped.

    The box of `side` pixel indices is the one whose centre, x0 + (side - 1) / 2, is nearest the centre of the
    points' bounding box (with symmetric rounding, so the box turns exactly with the image under np.rot90).
    """
    lo, hi = points.min(0), points.max(0)
    side = int(np.round((hi - lo).max())) + CROP_MARGIN
    x0, y0 = (int(c) for c in np.round((lo + hi) / 2 - (side - 1) / 2))
    return max(x0, 0), max(y0, 0), min(x0 + side, width), min(y0 + side, height)


def nonblack_box(image: np.ndarray) -> tuple[int, int, int, int] | None:
    """Bounding box (x0, y0, x1, y1) of the pixels with grey value above 1, or None if there are none."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    x, y, w, h = cv2.boundingRect((grey > GREY_THRESHOLD).view(np.uint8))
    return None if w == 0 or h == 0 else (x, y, x + w, y + h)


def resize_square(image: np.ndarray, size: int) -> np.ndarray:
    """Resize to size x size: bilinear, after an odd box blur of about the shrink factor when it is 3x or more.

    The box prefilter stands in for area averaging (cv2.INTER_AREA costs 5x more at non-integer factors), so
    2 px strokes survive a strong shrink instead of breaking up.
    """
    h, w = image.shape[:2]
    kx, ky = (2 * int(f // 2) + 1 for f in (w / size, h / size))
    if kx > 1 or ky > 1:
        image = cv2.blur(image, (kx, ky))
    if (h, w) == (size, size):
        return np.array(image)
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_LINEAR)


def rotate_prompts(prompts: list[PromptImage], rotation: int) -> list[PromptImage]:
    """Rotate every image of an episode counter-clockwise by `rotation` degrees (0, 90, 180 or 270)."""
    if rotation not in ROTATIONS:
        raise VpnavError(f"prompt rotation must be one of {ROTATIONS} degrees, got {rotation}")
    if rotation == 0:
        return prompts
    code = _CV2_ROTATIONS[rotation]
    return [PromptImage(cv2.rotate(p.image, code), p.floor, rotate_points(p.points, rotation, p.image.shape[0]),
                        p.undrawn_start) for p in prompts]


def rotate_points(points: np.ndarray | None, rotation: int, size: int) -> np.ndarray | None:
    """(n, 2) pixel positions in an S x S image -> their positions once the image is rotated counter-clockwise by
    `rotation` degrees (np.rot90 moves pixel (x, y) to (y, S - 1 - x) per quarter turn)."""
    if points is None:
        return None
    out = np.asarray(points, dtype=np.float64)
    for _ in range(rotation // 90):
        out = np.stack([out[:, 1], size - 1 - out[:, 0]], axis=1)
    return out


# cv2.rotate gives the pixels of np.rot90(image, rotation // 90) at a fraction of the cost of copying that view
_CV2_ROTATIONS = {90: cv2.ROTATE_90_COUNTERCLOCKWISE, 180: cv2.ROTATE_180, 270: cv2.ROTATE_90_CLOCKWISE}


def salt_and_pepper(image: np.ndarray, ratio: float, rng: np.random.Generator) -> np.ndarray:
    """Set round(ratio * pixels) distinct pixels to black (half) or white (the other half)."""
    h, w = image.shape[:2]
    count = int(round(ratio * h * w))
    if count == 0:
        return image
    flat = image.reshape(h * w, -1).copy()
    chosen = rng.choice(h * w, size=count, replace=False)
    flat[chosen[: count // 2]] = 0
    flat[chosen[count // 2:]] = 255
    return flat.reshape(image.shape)


def impulse_pixels(image: np.ndarray) -> np.ndarray | None:
    """(H, W) bool: the pure white and pure black pixels of an RGB image (H, W, 3) that carries salt-and-pepper
    noise, which is when more than IMPULSE_FRACTION of its pixels are pure white; None for an image without it."""
    limit = IMPULSE_FRACTION * image.shape[0] * image.shape[1]
    if np.count_nonzero(image[..., 2] == 255) <= limit:  # a bound from one channel: pure white has blue 255
        return None
    white = (image == 255).all(-1)
    if np.count_nonzero(white) <= limit:
        return None
    return white | (image == 0).all(-1)


def fill_holes(values: np.ndarray, holes: np.ndarray) -> np.ndarray:
    """float32 ``values`` (H, W) or (H, W, C) with every hole (``holes``, (H, W) bool) set to the mean of the
    pixels of its 3 x 3 neighbourhood that are not holes (0 where all are)."""
    valid = (~holes).astype(np.float32)
    count = np.maximum(cv2.boxFilter(valid, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT), 1.0)
    if values.ndim == 3:  # one mask for every channel
        valid, count, holes = valid[..., None], count[..., None], holes[..., None]
    total = cv2.boxFilter(values * valid, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return np.where(holes, total / count, values).astype(np.float32)


def repair_salt_and_pepper(image: np.ndarray) -> np.ndarray:
    """An RGB uint8 image with its salt-and-pepper pixels (``impulse_pixels``) replaced by the mean of their other
    3 x 3 neighbours; an image without such noise is returned as it is."""
    holes = impulse_pixels(image)
    if holes is None:
        return image
    return np.rint(fill_holes(image.astype(np.float32), holes)).astype(np.uint8)


def _shortened_arrows(points: np.ndarray) -> np.ndarray:
    """(n - 1, 2, 2) arrows between consecutive points, pulled back at both ends (ARROW_SHORTEN, ARROW_SHORT_SHARE)."""
    p, q = points[:-1], points[1:]
    d = q - p
    length = np.hypot(d[:, 0], d[:, 1])[:, None]
    step = d * (np.minimum(ARROW_SHORTEN, length * ARROW_SHORT_SHARE) / np.where(length > 0, length, 1.0))
    return np.stack([p + step, q - step], 1)


def _fixed(points: np.ndarray, origin: np.ndarray) -> list:
    """Pixel positions (..., 2) as nested lists of cv2 fixed-point coordinates relative to the canvas origin."""
    return np.round((points - origin) * _ONE).astype(np.int64).tolist()


def _draw_marks(canvas: np.ndarray, origin: np.ndarray, arrows: np.ndarray, rings: np.ndarray, dots: np.ndarray,
                numbers: Sequence[int]) -> None:
    """Draw arrows (m, 2, 2), single-waypoint rings (r, 2) and numbered dots (k, 2), all in map pixels, onto
    the canvas whose top-left corner sits at `origin` of the map."""
    for a, b in _fixed(arrows, origin):
        cv2.arrowedLine(canvas, a, b, ARROW_COLOR, ARROW_THICKNESS, cv2.LINE_AA, SHIFT, ARROW_TIP)
    for c in _fixed(rings, origin):
        cv2.circle(canvas, c, RING_RADIUS * _ONE, ARROW_COLOR, ARROW_THICKNESS, cv2.LINE_AA, SHIFT)
    for c, (x, y), number in zip(_fixed(dots, origin), np.round(dots - origin).astype(int).tolist(), numbers,
                                 strict=True):
        cv2.circle(canvas, c, DOT_RADIUS * _ONE, DOT_COLOR, -1, cv2.LINE_AA, SHIFT)
        text = str(number)
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)
        cv2.putText(canvas, text, (x - tw // 2, y + th // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, DOT_TEXT_COLOR, 1,
                    cv2.LINE_AA)


def render_floor(floor_image: np.ndarray, points: np.ndarray, numbers: np.ndarray, form: str = DEFAULT_FORM,
                 size: int = DEFAULT_SIZE, skip_first_arrow: bool = False, full_canvas: bool = False) -> np.ndarray:
    """One floor run's prompt image (size x size x 3 uint8) from its map and (n, 2) waypoint pixels.

    `numbers` are the waypoints' 1-based numbers in the whole path (for the dots of forms c/d).
    `full_canvas` draws on a copy of the whole map before cropping (the definition; slower); the default draws
    on the crop plus a margin holding every mark, which gives the same pixels.
    """
    return render_floor_with_points(floor_image, points, numbers, form, size, skip_first_arrow, full_canvas)[0]


def render_floor_with_points(floor_image: np.ndarray, points: np.ndarray, numbers: np.ndarray,
                             form: str = DEFAULT_FORM, size: int = DEFAULT_SIZE, skip_first_arrow: bool = False,
                             full_canvas: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """`render_floor`'s image and the (m, 2) positions of the waypoints drawn in it (through the crops and the
    resize, with cv2.resize's pixel-centre mapping x' = (x + 0.5) S / w - 0.5).

    `skip_first_arrow` leaves out the arrow from the first waypoint; in the forms without dots that waypoint is
    then not drawn at all, so it neither counts in the trajectory crop nor among the positions returned.
    """
    height, width = floor_image.shape[:2]
    lines, with_dots = form in ("a", "d", "e"), form in ("c", "d")
    arrows = _shortened_arrows(points) if lines else np.zeros((0, 2, 2))
    if skip_first_arrow:
        arrows = arrows[1:]
    rings = points if lines and len(points) == 1 else np.zeros((0, 2))
    dots, dot_numbers = (points, numbers.tolist()) if with_dots else (np.zeros((0, 2)), [])
    drawn = points[1:] if skip_first_arrow and not with_dots and len(points) > 1 else points

    box = (0, 0, width, height) if form == "a" else crop_box(drawn, width, height)
    if full_canvas or form == "a":
        canvas_box = (0, 0, width, height)
    else:
        longest = float(np.linalg.norm(arrows[:, 1] - arrows[:, 0], axis=1).max()) if len(arrows) else 0.0
        pad = int(np.ceil(ARROW_TIP * longest)) + 2 * DOT_RADIUS + ARROW_THICKNESS + 2
        canvas_box = (max(box[0] - pad, 0), max(box[1] - pad, 0), min(box[2] + pad, width), min(box[3] + pad, height))
    cx0, cy0, cx1, cy1 = canvas_box
    canvas = floor_image[cy0:cy1, cx0:cx1].copy()
    if len(arrows) or len(rings) or len(dots):
        _draw_marks(canvas, np.array([cx0, cy0], dtype=np.float64), arrows, rings, dots, dot_numbers)
    crop = canvas[box[1] - cy0: box[3] - cy0, box[0] - cx0: box[2] - cx0]
    origin = np.array(box[:2], dtype=np.float64)
    tight = nonblack_box(crop)
    if tight is not None:
        crop = crop[tight[1]: tight[3], tight[0]: tight[2]]
        origin = origin + tight[:2]
    scale = size / np.array([crop.shape[1], crop.shape[0]], dtype=np.float64)
    return resize_square(crop, size), (drawn - origin + 0.5) * scale - 0.5


def draw_prompt(floor_images: dict[int, np.ndarray], waypoints: Sequence[Waypoint], form: str = DEFAULT_FORM,
                size: int = DEFAULT_SIZE, rotation: int = 0, noise: Noise | None = None,
                rng: np.random.Generator | None = None, episode: str = "prompt") -> list[PromptImage]:
    """An episode's prompt images, one per floor run in traversal order.

    `waypoints` are (floor, (u, v)) in the floor maps' pixels (viewpoints or metric points already projected).
    `noise` is applied with `rng` (default: np.random.default_rng(0)): jitter moves every waypoint by
    N(0, sigma) px before drawing, drop-first leaves out the path's first arrow, salt-and-pepper is applied to
    the final images; rotation comes last.
    """
    if form not in FORMS:
        raise VpnavError(f"{episode}: unknown prompt form {form!r} (expected one of {', '.join(FORMS)})")
    if len(waypoints) < 2:
        raise VpnavError(f"{episode}: a prompt needs a path of at least 2 waypoints, got {len(waypoints)}")
    noise = noise or Noise()
    rng = rng if rng is not None else np.random.default_rng(0)
    runs = floor_runs(waypoints)
    for floor, pts, _ in runs:
        if floor not in floor_images:
            raise VpnavError(f"{episode}: no floor map for floor {floor}")
        h, w = floor_images[floor].shape[:2]
        outside = (pts[:, 0] < 0) | (pts[:, 0] > w - 1) | (pts[:, 1] < 0) | (pts[:, 1] > h - 1)
        if outside.any():
            u, v = pts[np.flatnonzero(outside)[0]]
            raise VpnavError(f"{episode}: waypoint pixel ({u:.1f}, {v:.1f}) lies outside the {w}x{h} map of floor "
                             f"{floor}")
    if noise.jitter > 0:
        shifts = rng.normal(0.0, noise.jitter, (len(waypoints), 2))
        runs = [(f, _clip(pts + shifts[ix], floor_images[f]), ix) for f, pts, ix in runs]
    first_arrow_run = next((k for k, (_, pts, _) in enumerate(runs) if len(pts) > 1), None)
    prompts = []
    for k, (floor, pts, ix) in enumerate(runs):
        image, uv = render_floor_with_points(floor_images[floor], pts, ix + 1, form, size,
                                             skip_first_arrow=noise.drop_first and k == first_arrow_run)
        if noise.salt_pepper > 0:
            image = salt_and_pepper(image, noise.salt_pepper, rng)
        prompts.append(PromptImage(image, floor, uv, undrawn_start=len(uv) < len(pts) and ix[0] == 0))
    return rotate_prompts(prompts, rotation)


def _clip(points: np.ndarray, image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    return np.clip(points, 0, [w - 1, h - 1])


# --- episodes -> waypoints ------------------------------------------------------------------------------------

def episode_key(episode: Episode | ContinuousEpisode) -> str:
    """The id prompts are stored under: the R2R path_id, or the R2R-CE episode_id."""
    return str(episode.episode_id if isinstance(episode, ContinuousEpisode) else episode.path_id)


def discrete_waypoints(path: Sequence[str], node2pix: dict[str, list], episode: str = "episode") -> list[Waypoint]:
    """Viewpoint path -> (floor, (u, v)) through a scan's node2pix table {viewpoint: [[u, v], z, floor]}."""
    waypoints = []
    for vp in path:
        entry = node2pix.get(vp)
        if entry is None:
            raise VpnavError(f"{episode}: viewpoint {vp} is missing from node2pix")
        try:
            (u, v), _, floor = entry
            waypoints.append((int(floor), (float(u), float(v))))
        except (TypeError, ValueError):
            raise VpnavError(f"{episode}: node2pix entry of viewpoint {vp} is malformed: {entry!r}") from None
    return waypoints


def floor_of_heights(z: np.ndarray, floors: Sequence[dict]) -> np.ndarray:
    """Floor index of each floor-level height: the floor whose z_floor is nearest."""
    try:
        levels = np.array([f["z_floor"] for f in floors], dtype=np.float64)
        indices = np.array([f["index"] for f in floors])
    except (KeyError, TypeError):
        raise VpnavError("the map's floor list lacks z_floor heights (needed for metric paths)") from None
    return indices[np.abs(np.asarray(z, dtype=np.float64)[:, None] - levels[None, :]).argmin(1)]


def continuous_waypoints(points: np.ndarray, frame: MapFrame | None, floors: Sequence[dict],
                         episode: str = "episode") -> list[Waypoint]:
    """Metric (K, 3) floor-level points (z-up) -> (floor, (u, v)) with the map frame's metres per pixel."""
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise VpnavError(f"{episode}: expected a (K, 3) reference path, got shape {points.shape}")
    if frame is None:
        raise VpnavError(f"{episode}: the map has no meta.json frame, so metric points cannot be drawn")
    uv = frame.to_pixels(points[:, :2])
    fl = floor_of_heights(points[:, 2], floors)
    return [(int(f), (float(u), float(v))) for f, (u, v) in zip(fl, uv, strict=True)]


def episode_waypoints(episode: Episode | ContinuousEpisode, scan_maps: ScanMaps) -> list[Waypoint]:
    """An episode's waypoints on its scan's maps (discrete via node2pix, continuous via the MapFrame)."""
    name = f"episode {episode_key(episode)} (scan {episode.scan})"
    if isinstance(episode, ContinuousEpisode):
        return continuous_waypoints(episode.reference_path, scan_maps.frame, scan_maps.floors, name)
    return discrete_waypoints(episode.path, scan_maps.node2pix, name)


# --- taps (the tap-to-navigate page) --------------------------------------------------------------------------

def prompt_from_taps(floor_image: np.ndarray, taps: Sequence[tuple[float, float]], floor: int,
                     node2pix: dict[str, list] | None = None, mode: str = "discrete", form: str = DEFAULT_FORM,
                     size: int = DEFAULT_SIZE) -> tuple[list[PromptImage], list[str] | np.ndarray]:
    """A prompt from pixel positions a person tapped on one floor map (`route_prompt_from_taps` on one floor).

    discrete: each tap snaps to the nearest viewpoint of that floor in `node2pix` (repeated snaps collapse);
    returns the prompt and the viewpoint ids. continuous: taps are kept as free points; returns the prompt and
    the (n, 2) pixel points. Taps outside the map raise a VpnavError.
    """
    prompts, route = route_prompt_from_taps({floor: floor_image}, [(floor, (u, v)) for u, v in taps], node2pix,
                                            mode, form, size)
    if mode == "continuous":
        return prompts, np.array([uv for _, uv in route], dtype=np.float64).reshape(-1, 2)
    return prompts, route


def route_prompt_from_taps(floor_images: dict[int, np.ndarray], taps: Sequence[Waypoint],
                           node2pix: dict[str, list] | None = None, mode: str = "discrete", form: str = DEFAULT_FORM,
                           size: int = DEFAULT_SIZE) -> tuple[list[PromptImage], list]:
    """A prompt from taps (floor, (u, v)) on the floor maps of one scan, in the order they were tapped: one image
    per floor run, so a route that changes floor mid-way gives its floors in traversal order.

    discrete: each tap snaps to the nearest viewpoint of its floor in `node2pix` (`snap_taps`); returns the
    prompt and the viewpoint ids. continuous: taps stay free points; returns the prompt and the taps. A tap on a
    floor without a map, or outside its map, raises a VpnavError.
    """
    check_taps(floor_images, taps)
    if mode == "continuous":
        return draw_prompt(floor_images, list(taps), form, size, episode="taps"), list(taps)
    if mode != "discrete":
        raise VpnavError(f"tap mode must be 'discrete' or 'continuous', got {mode!r}")
    snapped = snap_taps(taps, node2pix)
    return draw_prompt(floor_images, discrete_waypoints(snapped, node2pix or {}, "taps"), form, size,
                       episode="taps"), snapped


def check_taps(floor_images: dict[int, np.ndarray], taps: Sequence[Waypoint]) -> None:
    """A VpnavError naming the first tap on a floor without a map or outside its floor's map."""
    for i, (floor, (u, v)) in enumerate(taps):
        if floor not in floor_images:
            raise VpnavError(f"tap {i} is on floor {floor}, which has no map")
        h, w = floor_images[floor].shape[:2]
        if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
            raise VpnavError(f"tap {i} at ({u:.1f}, {v:.1f}) lies outside the {w}x{h} map of floor {floor}")


def snap_taps(taps: Sequence[Waypoint], node2pix: dict[str, list] | None) -> list[str]:
    """The viewpoint each tap (floor, (u, v)) snaps to: the nearest one of its floor in `node2pix`
    ({viewpoint: [[u, v], z, floor]}); a tap snapping where the previous one did adds nothing."""
    if not node2pix:
        raise VpnavError("discrete taps need the scan's node2pix table")
    by_floor: dict[int, tuple[list[str], np.ndarray]] = {}
    snapped: list[str] = []
    for floor, uv in taps:
        if floor not in by_floor:
            ids = [vp for vp, entry in node2pix.items() if int(entry[2]) == floor]
            if not ids:
                raise VpnavError(f"no viewpoint of node2pix lies on floor {floor}")
            by_floor[floor] = ids, np.array([node2pix[vp][0] for vp in ids], dtype=np.float64)
        ids, pixels = by_floor[floor]
        nearest = ids[int(np.linalg.norm(pixels - np.asarray(uv, dtype=np.float64), axis=1).argmin())]
        if not snapped or snapped[-1] != nearest:
            snapped.append(nearest)
    return snapped


# --- prompt sources for training and evaluation ---------------------------------------------------------------

def prompt_dir(data_dir: str | os.PathLike, split: str, form: str = DEFAULT_FORM, size: int = DEFAULT_SIZE,
               continuous: bool = False) -> Path:
    """Where `vpnav prompts build` writes a split: DIR/prompts/[ce_]{form}_{size}/{split}."""
    return Path(data_dir) / "prompts" / f"{'ce_' if continuous else ''}{form}_{size}" / split


class DrawnPrompts:
    """Prompts drawn on the fly from LED-layout maps, caching the decoded floor maps (least recently used first
    out, at most ``floor_map_bytes`` of them: the default holds a whole VPN-Synth world, whose training batches
    draw from every scene) and the episodes' waypoints."""

    def __init__(self, maps: MapStore, form: str = DEFAULT_FORM, size: int = DEFAULT_SIZE,
                 floor_map_bytes: int = 256 * 2 ** 20):
        if form not in FORMS:
            raise VpnavError(f"unknown prompt form {form!r} (expected one of {', '.join(FORMS)})")
        self.maps, self.form, self.size = maps, form, size
        self.floor_map_bytes = floor_map_bytes
        self._floor_maps: collections.OrderedDict[tuple[str, int], np.ndarray] = collections.OrderedDict()
        self._cached_bytes = 0
        self._scans: dict[str, ScanMaps] = {}
        self._waypoints: dict[tuple[bool, str, str], list[Waypoint]] = {}

    def scan_maps(self, scan: str) -> ScanMaps:
        if scan not in self._scans:
            self._scans[scan] = self.maps[scan]
        return self._scans[scan]

    def floor_map(self, scan: str, floor: int) -> np.ndarray:
        key = (scan, floor)
        if key in self._floor_maps:
            self._floor_maps.move_to_end(key)
        else:
            image = self.scan_maps(scan).floor_image(floor)
            self._floor_maps[key] = image
            self._cached_bytes += image.nbytes
            while self._cached_bytes > self.floor_map_bytes and len(self._floor_maps) > 1:
                self._cached_bytes -= self._floor_maps.popitem(last=False)[1].nbytes
        return self._floor_maps[key]

    def waypoints(self, episode: Episode | ContinuousEpisode) -> list[Waypoint]:
        key = (isinstance(episode, ContinuousEpisode), episode.scan, episode_key(episode))
        if key not in self._waypoints:
            self._waypoints[key] = episode_waypoints(episode, self.scan_maps(episode.scan))
        return self._waypoints[key]

    def get(self, episode: Episode | ContinuousEpisode, rotation: int = 0, noise: Noise | None = None,
            rng: np.random.Generator | None = None) -> list[PromptImage]:
        """The episode's prompt images, rotated counter-clockwise by `rotation` degrees."""
        name = f"episode {episode_key(episode)} (scan {episode.scan})"
        try:
            waypoints = self.waypoints(episode)
            floors = {f: self.floor_map(episode.scan, f) for f in {f for f, _ in waypoints}}
        except VpnavError as e:
            raise VpnavError(str(e) if str(e).startswith(name) else f"{name}: {e}") from None
        return draw_prompt(floors, waypoints, self.form, self.size, rotation, noise, rng, name)


class PrecomputedPrompts:
    """Prompts written by `vpnav prompts build`: index.json plus one PNG per image; rotation applied on load."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        index_path = self.directory / INDEX_FILE
        if not index_path.is_file():
            raise VpnavError(f"no prompt index {index_path} (run `vpnav prompts build` first)")
        try:
            index = json.loads(index_path.read_text())
            self.form, self.size, self.episodes = index["form"], int(index["size"]), index["episodes"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise VpnavError(f"prompt index {index_path} is malformed ({e})") from None

    def __contains__(self, key: str) -> bool:
        return key in self.episodes

    def get(self, episode: Episode | ContinuousEpisode, rotation: int = 0, noise: Noise | None = None,
            rng: np.random.Generator | None = None) -> list[PromptImage]:
        """The stored images of an episode; only salt-and-pepper noise can be added after drawing."""
        key = episode_key(episode)
        if key not in self.episodes:
            raise VpnavError(f"episode {key} has no prompts in {self.directory}")
        noise = noise or Noise()
        if noise.redraws:
            raise VpnavError("drop-first and jitter noise change the drawing: use prompts drawn on the fly")
        rng = rng if rng is not None else np.random.default_rng(0)
        prompts = []
        for item in self.episodes[key]:
            path = self.directory / safe_name(item["file"], "prompt image file")
            bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if bgr is None:
                raise VpnavError(f"episode {key}: prompt image {path} cannot be read")
            image = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            if noise.salt_pepper > 0:
                image = salt_and_pepper(image, noise.salt_pepper, rng)
            prompts.append(PromptImage(image, int(item["floor"])))
        return rotate_prompts(prompts, rotation)

