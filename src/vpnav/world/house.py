"""VPN-Synth: procedural houses as coloured, labelled triangle meshes.

The model of a house, built in a canonical frame and then turned and mirrored at random:

- Footprint: a W x D rectangle (8-25 m a side), 1 to 3 storeys of height H (2.8-3.0 m); storey k walks on
  z = k H. Each storey stands on a floor slab SLAB thick whose top is the walking surface; the slab's
  underside is the ceiling of the storey below, and a roof slab closes the top storey.
- Stairs (houses of more than one storey): a stairwell rectangle against the x = 0 exterior wall is the same
  room on every storey. A straight flight of solid steps climbs along that wall from a bottom landing to a
  top landing; the slab above has a hole over every step whose headroom under the slab would be less than
  HEADROOM, railed on its open sides except the arrival side. A third storey is reached by a second flight
  on the far side of the same stairwell, climbing back the other way from the middle storey's landing.
- Rooms: the rest of each storey is cut by recursive guillotine splits (along x or y, sides at least the
  style's minimum) until rooms are small enough; room types follow size and shape (long narrow rooms become
  hallways, the largest living rooms, the smallest bathrooms and laundries; upper storeys hold bedrooms).
- Walls stand on every shared room edge and around the footprint, wall-thick and storey-high. Doors are
  openings DOOR_HEIGHT high with a lintel above, on a random spanning tree of the room adjacency graph plus a
  few extra doors, so every room of a storey is reachable; a door needs clear floor DOOR_CLEAR deep on both
  sides, away from stairs and holes. Open-plan styles join living areas by full-height wide openings.
  Exterior walls carry windows (faces labelled window in a closed wall, not openings).
- Floors carry the room type's finish (tiles as a checkerboard of faces, planks as stripes, plain carpet)
  and walls its colour; both come from the style's palette with a small per-house jitter.
- Furniture (vpnav.world.furniture) follows each room type's program and keeps doors, landings and a
  connected free floor clear for an agent of radius 0.3 m.

Every box is emitted as 12 outward-wound triangles (walking surfaces face +z); faces carry an RGB colour, a
category label and a room-type label from vpnav.world.scene.LABELS.
"""

from __future__ import annotations

import re
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from vpnav.errors import VpnavError
from vpnav.world.furniture import Color, Rect, as_color, furnish_room
from vpnav.world.scene import LABEL_ID, Floor, Scene

SLAB = 0.2
DOOR_HEIGHT = 2.1
DOOR_CLEAR = 1.2  # clear floor in front of a door, on both sides
DOOR_MARGIN = 0.3  # from a door's edge to the end of its wall
HEADROOM = 2.0
RAIL_T = 0.05
RAIL_H = 0.9
LANDING_CLEAR = 1.2
WINDOW_SILL, WINDOW_TOP = 0.9, 2.1
CLIP_BELOW_CEILING = 0.1  # Floor.z_ceiling lies this far under the ceiling
SOCIAL = {"living_room", "dining_room", "kitchen", "hallway"}
SCAN_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


# --- styles ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Finish:
    """A floor finish: "plain" (one colour), "tiles" (checkerboard of `cell` squares) or "planks" (stripes)."""

    pattern: str
    colors: tuple[Color, ...]
    cell: float = 0.5


@dataclass(frozen=True)
class HouseStyle:
    """Palettes and parameter ranges of one family of houses."""

    name: str
    floor_weights: tuple[float, float, float]  # probability of 1, 2 and 3 storeys
    side_range: tuple[float, float]  # footprint side lengths, metres
    storey_range: tuple[float, float]  # floor-to-floor height
    wall_thickness: float
    min_room_side: float
    max_room_area: float
    max_room_side: float
    open_plan: float  # probability that two adjacent living areas are joined by a wide opening
    extra_doors: float  # probability of a door on an adjacency outside the spanning tree
    window_prob: float
    floors: dict[str, Finish]
    walls: dict[str, Color]
    ceiling: Color
    exterior: Color
    window: Color
    stairs: Color
    railing: Color
    furniture_tint: tuple[Color, float] | None = None
    color_jitter: int = 8


MP3D = HouseStyle(
    name="mp3d", floor_weights=(0.3, 0.45, 0.25), side_range=(9.0, 20.0), storey_range=(2.9, 3.0),
    wall_thickness=0.12, min_room_side=2.5, max_room_area=30.0, max_room_side=7.0, open_plan=0.1,
    extra_doors=0.15, window_prob=0.6,
    floors={
        "bedroom": Finish("plain", ((170, 128, 116),)),
        "bathroom": Finish("tiles", ((228, 226, 218), (170, 190, 206)), 0.3),
        "kitchen": Finish("tiles", ((198, 112, 78), (226, 206, 176)), 0.45),
        "living_room": Finish("planks", ((120, 78, 48), (104, 66, 40)), 0.18),
        "dining_room": Finish("planks", ((164, 104, 60), (150, 92, 54)), 0.22),
        "hallway": Finish("tiles", ((190, 180, 158), (166, 156, 136)), 0.6),
        "office": Finish("plain", ((100, 118, 92),)),
        "laundry": Finish("tiles", ((146, 152, 158), (112, 116, 122)), 0.35),
        "closet": Finish("plain", ((190, 166, 112),)),
        "stairwell": Finish("planks", ((138, 106, 80), (126, 96, 72)), 0.25),
    },
    walls={
        "bedroom": (226, 210, 196), "bathroom": (210, 226, 230), "kitchen": (238, 228, 198),
        "living_room": (232, 220, 198), "dining_room": (222, 198, 172), "hallway": (230, 224, 212),
        "office": (208, 214, 194), "laundry": (218, 220, 216), "closet": (226, 216, 202),
        "stairwell": (224, 214, 198),
    },
    ceiling=(244, 240, 230), exterior=(196, 184, 166), window=(150, 190, 220), stairs=(122, 86, 58),
    railing=(78, 58, 42),
)

HM3D = HouseStyle(
    name="hm3d", floor_weights=(1.0, 0.0, 0.0), side_range=(10.0, 22.0), storey_range=(2.8, 2.9),
    wall_thickness=0.1, min_room_side=3.0, max_room_area=40.0, max_room_side=9.0, open_plan=0.85,
    extra_doors=0.25, window_prob=0.8,
    floors={
        "bedroom": Finish("plain", ((148, 160, 180),)),
        "bathroom": Finish("tiles", ((242, 242, 242), (92, 96, 104)), 0.6),
        "kitchen": Finish("tiles", ((206, 210, 214), (176, 184, 192)), 0.3),
        "living_room": Finish("planks", ((214, 194, 160), (200, 180, 148)), 0.25),
        "dining_room": Finish("planks", ((172, 164, 156), (156, 148, 140)), 0.12),
        "hallway": Finish("tiles", ((134, 138, 146), (120, 124, 132)), 0.8),
        "office": Finish("plain", ((84, 92, 112),)),
        "laundry": Finish("tiles", ((166, 204, 196), (140, 178, 172)), 0.4),
        "closet": Finish("plain", ((196, 180, 206),)),
        "stairwell": Finish("planks", ((110, 114, 122), (98, 102, 110)), 0.25),
    },
    walls={
        "bedroom": (236, 238, 244), "bathroom": (198, 214, 224), "kitchen": (244, 244, 240),
        "living_room": (250, 250, 250), "dining_room": (230, 230, 236), "hallway": (218, 222, 228),
        "office": (206, 214, 226), "laundry": (222, 238, 234), "closet": (236, 230, 242),
        "stairwell": (212, 216, 222),
    },
    ceiling=(250, 250, 252), exterior=(166, 172, 180), window=(172, 212, 238), stairs=(172, 174, 178),
    railing=(58, 60, 66), furniture_tint=((205, 208, 214), 0.3),
)

STYLES: dict[str, HouseStyle] = {"mp3d": MP3D, "hm3d": HM3D}


def get_style(name: str) -> HouseStyle:
    """The HouseStyle called `name`; a VpnavError listing the known ones otherwise."""
    try:
        return STYLES[name]
    except KeyError:
        raise VpnavError(f"unknown house style {name!r} (known: {', '.join(STYLES)})") from None


# --- mesh building --------------------------------------------------------------------------------------

# Box corners: index = x + 2 y + 4 z. Faces in the order -x, +x, -y, +y, -z, +z, each a quad wound
# counter-clockwise seen from outside, split into two triangles.
_BOX_UNIT = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], np.float64)
_BOX_QUADS = np.array([[0, 4, 6, 2], [1, 3, 7, 5], [0, 1, 5, 4], [2, 6, 7, 3], [0, 2, 3, 1], [4, 5, 7, 6]])
_BOX_TRIS = np.stack([_BOX_QUADS[:, [0, 1, 2]], _BOX_QUADS[:, [0, 2, 3]]], 1).reshape(12, 3)
NO_BOTTOM = np.array([True, True, True, True, False, True])
NO_TOP = np.array([True, True, True, True, True, False])
SIDES_ONLY = np.array([True, True, True, True, False, False])
CYLINDER_SIDES = 10


def _per_face(value: ArrayLike, n: int, k: int, tail: tuple[int, ...] = ()) -> np.ndarray:
    """Broadcast a per-mesh, per-item (n, ...) or per-face (n, k, ...) attribute to (n, k, ...)."""
    a = np.asarray(value)
    if a.ndim == len(tail):
        a = a[None, None]
    elif a.ndim == len(tail) + 1:
        a = a[:, None]
    return np.broadcast_to(a, (n, k) + tail)


class MeshBuilder:
    """Collects boxes, sheared boxes, quads and vertical cylinders, then builds one indexed mesh."""

    def __init__(self) -> None:
        self._vertices: list[np.ndarray] = []
        self._faces: list[np.ndarray] = []
        self._colors: list[np.ndarray] = []
        self._category: list[np.ndarray] = []
        self._room: list[np.ndarray] = []
        self._num_vertices = 0

    def _add(self, vertices: np.ndarray, faces: np.ndarray, colors: ArrayLike, category: ArrayLike,
             room: ArrayLike) -> None:
        n_faces = len(faces)
        self._vertices.append(vertices.reshape(-1, 3))
        self._faces.append(faces + self._num_vertices)
        self._colors.append(np.broadcast_to(np.asarray(colors, np.uint8).reshape(-1, 3), (n_faces, 3)))
        self._category.append(np.broadcast_to(np.asarray(category, np.int16).reshape(-1), (n_faces,)))
        self._room.append(np.broadcast_to(np.asarray(room, np.int16).reshape(-1), (n_faces,)))
        self._num_vertices += len(vertices.reshape(-1, 3))

    def hexahedra(self, corners: ArrayLike, color: ArrayLike, category: ArrayLike, room: ArrayLike = 0,
                  keep: ArrayLike | None = None) -> None:
        """(n, 8, 3) corners indexed x + 2 y + 4 z (a box or a sheared box); colour and labels for all, per item
        (n, ...) or per face (n, 6, ...); keep: (6,) or (n, 6) bool mask of the faces to emit."""
        corners = np.asarray(corners, np.float64).reshape(-1, 8, 3)
        n = len(corners)
        if n == 0:
            return
        keep = np.ones(6, bool) if keep is None else np.asarray(keep, bool)
        keep_tri = np.repeat(np.broadcast_to(keep, (n, 6)), 2, axis=1)  # (n, 12)
        faces = _BOX_TRIS[None] + 8 * np.arange(n)[:, None, None]
        colors = np.repeat(_per_face(color, n, 6, (3,)), 2, axis=1)
        cats = np.repeat(_per_face(category, n, 6), 2, axis=1)
        rooms = np.repeat(_per_face(room, n, 6), 2, axis=1)
        self._add(corners, faces[keep_tri], colors[keep_tri], cats[keep_tri], rooms[keep_tri])

    def boxes(self, lo: ArrayLike, hi: ArrayLike, color: ArrayLike, category: ArrayLike, room: ArrayLike = 0,
              keep: ArrayLike | None = None) -> None:
        """Axis-aligned boxes from (n, 3) lower and upper corners."""
        lo = np.asarray(lo, np.float64).reshape(-1, 3)
        hi = np.asarray(hi, np.float64).reshape(-1, 3)
        self.hexahedra(lo[:, None] + _BOX_UNIT[None] * (hi - lo)[:, None], color, category, room, keep)

    def quads(self, corners: ArrayLike, color: ArrayLike, category: ArrayLike, room: ArrayLike = 0) -> None:
        """(n, 4, 3) planar quads wound counter-clockwise seen from the side their normal points to."""
        corners = np.asarray(corners, np.float64).reshape(-1, 4, 3)
        n = len(corners)
        if n == 0:
            return
        faces = np.array([[0, 1, 2], [0, 2, 3]])[None] + 4 * np.arange(n)[:, None, None]
        self._add(corners, faces.reshape(-1, 3), np.repeat(_per_face(color, n, 1, (3,)), 2, 1),
                  np.repeat(_per_face(category, n, 1), 2, 1), np.repeat(_per_face(room, n, 1), 2, 1))

    def cylinders(self, params: ArrayLike, color: ArrayLike, category: ArrayLike, room: ArrayLike = 0) -> None:
        """Vertical prisms with CYLINDER_SIDES sides from (n, 5) rows cx, cy, z0, z1, r (with both caps)."""
        params = np.asarray(params, np.float64).reshape(-1, 5)
        n, s = len(params), CYLINDER_SIDES
        if n == 0:
            return
        angle = 2 * np.pi * np.arange(s) / s
        ring = np.stack([np.cos(angle), np.sin(angle)], -1)  # (s, 2), counter-clockwise from above
        xy = params[:, None, :2] + params[:, None, 4:5] * ring[None]
        bottom = np.concatenate([xy, np.broadcast_to(params[:, None, 2:3], (n, s, 1))], -1)
        top = np.concatenate([xy, np.broadcast_to(params[:, None, 3:4], (n, s, 1))], -1)
        vertices = np.concatenate([bottom, top], 1)  # (n, 2s, 3)
        i = np.arange(s)
        j = (i + 1) % s
        sides = np.concatenate([np.stack([i, j, s + j], 1), np.stack([i, s + j, s + i], 1)])
        fan = np.arange(1, s - 1)
        caps = np.concatenate([np.stack([np.zeros_like(fan), fan + 1, fan], 1),
                               np.stack([np.full_like(fan, s), s + fan, s + fan + 1], 1)])
        template = np.concatenate([sides, caps])
        faces = template[None] + 2 * s * np.arange(n)[:, None, None]
        k = len(template)
        self._add(vertices, faces.reshape(-1, 3), np.repeat(_per_face(color, n, 1, (3,)), k, 1),
                  np.repeat(_per_face(category, n, 1), k, 1), np.repeat(_per_face(room, n, 1), k, 1))

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """vertices (V, 3) float64, faces (F, 3) int64, colours (F, 3) uint8, category and room (F,) int16."""
        return (np.concatenate(self._vertices), np.concatenate(self._faces).astype(np.int64),
                np.concatenate(self._colors), np.concatenate(self._category), np.concatenate(self._room))


def _horizontal_quads(rects: np.ndarray, z: float, up: bool = True) -> np.ndarray:
    """(n, 4, 3) quads at height z from (n, 4) rectangles x0, y0, x1, y1, facing +z (or -z)."""
    x0, y0, x1, y1 = rects.T
    zz = np.full_like(x0, z)
    corners = np.stack([np.stack([x0, y0, zz], 1), np.stack([x1, y0, zz], 1), np.stack([x1, y1, zz], 1),
                        np.stack([x0, y1, zz], 1)], 1)
    return corners if up else corners[:, ::-1]


# --- plan -----------------------------------------------------------------------------------------------


@dataclass
class Room:
    floor: int
    type: str
    rect: Rect  # wall centre lines
    blocked: list[Rect] = field(default_factory=list)  # stairs, holes and railings: no door zone, no furniture
    clear: list[Rect] = field(default_factory=list)  # door zones and landings: no furniture
    anchors: list[tuple[float, float]] = field(default_factory=list)  # must stay mutually reachable


@dataclass
class Door:
    floor: int
    rooms: tuple[int, int]  # (room on the low side of the wall, room on the high side), floor-local indices
    vertical: bool  # the wall is the line x = line (else y = line)
    line: float
    c0: float  # the opening spans [c0, c1] along the wall
    c1: float
    height: float
    open_plan: bool


@dataclass
class Flight:
    """A straight flight climbing along y from floor `lower` to lower + 1."""

    lower: int
    x0: float  # step extent across the flight
    x1: float
    y0: float  # step extent along the flight
    y1: float
    direction: int  # +1 climbs towards +y, -1 towards -y
    steps: int
    rise: float
    tread: float
    holes: list[Rect]  # the opening in the slab of floor lower + 1, as disjoint rectangles

    @property
    def footprint(self) -> Rect:
        """Steps and side railings."""
        return Rect(self.x0 - RAIL_T, self.y0, self.x1 + RAIL_T, self.y1)

    def ends(self, landing: float) -> tuple[tuple[float, float], tuple[float, float]]:
        """Plan points `landing` metres before the first step and beyond the last one."""
        cx = (self.x0 + self.x1) / 2
        before, after = (self.y0 - landing, self.y1 + landing)
        return ((cx, before), (cx, after)) if self.direction > 0 else ((cx, after), (cx, before))

    def landing_zones(self) -> tuple[Rect, Rect]:
        """Clear floor before the first step (lower floor) and beyond the last step (upper floor)."""
        fp = self.footprint
        low = Rect(fp.x0, self.y0 - LANDING_CLEAR, fp.x1, self.y0)
        high = Rect(fp.x0, self.y1, fp.x1, self.y1 + LANDING_CLEAR)
        return (low, high) if self.direction > 0 else (high, low)


@dataclass
class Plan:
    style: HouseStyle
    width: float
    depth: float
    storey: float
    rooms: list[list[Room]]  # per floor
    doors: list[Door]
    flights: list[Flight]
    stairwell: Rect | None


def _snap(lo: float, hi: float, value: float, step: float = 0.1) -> float:
    """value rounded to a multiple of step, kept inside [lo, hi]."""
    snapped = np.round(value / step) * step
    if snapped < lo - 1e-9:
        snapped += step
    if snapped > hi + 1e-9:
        snapped -= step
    return float(np.clip(snapped, lo, hi))


def _partition(rng: np.random.Generator, rect: Rect, st: HouseStyle, scale: float) -> list[Rect]:
    """Recursive guillotine split of `rect` until its pieces are small enough (rooms grow by `scale`)."""
    leaves, stack = [], [rect]
    m = st.min_room_side
    while stack:
        r = stack.pop()
        splittable = [axis for axis, length in ((0, r.width), (1, r.depth)) if length >= 2 * m]
        large = (r.area > scale**2 * st.max_room_area * rng.uniform(0.5, 1.0)
                 or max(r.width, r.depth) > scale * st.max_room_side)
        if not splittable or not large:
            leaves.append(r)
            continue
        if len(splittable) == 2:
            longer = 0 if r.width >= r.depth else 1
            axis = longer if rng.random() < 0.85 else 1 - longer
        else:
            axis = splittable[0]
        if axis == 0:
            cut = _snap(r.x0 + m, r.x1 - m, rng.uniform(r.x0 + m, r.x1 - m))
            stack += [Rect(r.x0, r.y0, cut, r.y1), Rect(cut, r.y0, r.x1, r.y1)]
        else:
            cut = _snap(r.y0 + m, r.y1 - m, rng.uniform(r.y0 + m, r.y1 - m))
            stack += [Rect(r.x0, r.y0, r.x1, cut), Rect(r.x0, cut, r.x1, r.y1)]
    return leaves


_SMALL_NEEDS = {"single": ["bathroom", "laundry"], "ground": ["bathroom", "laundry"], "upper": ["bathroom"]}
_LARGE_NEEDS = {"single": ["living_room", "kitchen", "bedroom", "dining_room", "bedroom", "office"],
                "ground": ["living_room", "kitchen", "dining_room", "office"],
                "upper": ["bedroom", "bedroom", "office", "bedroom"]}
_FILL = {"single": ["bedroom", "office", "bathroom", "closet"], "ground": ["office", "bedroom", "bathroom", "closet"],
         "upper": ["bedroom", "bathroom", "office", "closet", "laundry"]}
_SMALL_FILL = ["closet", "bathroom", "laundry", "office"]
_MAX_PER_FLOOR = {"bathroom": 2, "laundry": 1, "closet": 2, "office": 2, "kitchen": 1, "living_room": 1,
                  "dining_room": 1}


def _assign_types(rng: np.random.Generator, rects: list[Rect], role: str) -> list[str]:
    """Room types by size and shape for one floor (role: "single", "ground" or "upper")."""
    types: list[str | None] = [None] * len(rects)
    aspect = [max(r.width, r.depth) / min(r.width, r.depth) for r in rects]
    if len(rects) >= 5:
        narrow = [i for i, r in enumerate(rects) if min(r.width, r.depth) <= 3.0 and aspect[i] >= 2.0]
        for i in sorted(narrow, key=lambda i: -aspect[i])[:2]:
            types[i] = "hallway"
    free = sorted((i for i in range(len(rects)) if types[i] is None), key=lambda i: rects[i].area)
    for need in _SMALL_NEEDS[role]:
        if len(free) > 2:
            types[free.pop(0)] = need
    for need in _LARGE_NEEDS[role]:
        if free:
            types[free.pop()] = need
    for i in free:
        pool = [t for t in (_SMALL_FILL if rects[i].area < 8.0 else _FILL[role])
                if types.count(t) < _MAX_PER_FLOOR.get(t, len(rects))]
        types[i] = str(rng.choice(pool)) if pool else "bedroom"
    assigned = [t for t in types if t is not None]
    assert len(assigned) == len(rects), "every room gets a type: the fill loop takes the rooms the needs left"
    _gather_living_areas(rects, assigned)
    return assigned


def _gather_living_areas(rects: list[Rect], types: list[str]) -> None:
    """Swap room types so the kitchen and the dining room border the living room where they can."""
    if "living_room" not in types:
        return
    living = types.index("living_room")
    wide = [a for a in _adjacencies(rects) if a[5] - a[4] >= 1.0 + 2 * DOOR_MARGIN]
    neighbours = [a[1] if a[0] == living else a[0] for a in wide if living in a[:2]]
    for wanted in ("kitchen", "dining_room"):
        if wanted not in types or types.index(wanted) in neighbours:
            continue
        swappable = [k for k in neighbours if types[k] not in SOCIAL]
        if swappable:
            k = max(swappable, key=lambda k: rects[k].area)
            w = types.index(wanted)
            types[k], types[w] = types[w], types[k]


Adjacency = tuple[int, int, bool, float, float, float]  # low room, high room, vertical, line, lo, hi


def _adjacencies(rects: list[Rect]) -> list[Adjacency]:
    """Shared edges (low room, high room, vertical, line, lo, hi) of rectangles that tile a floor."""
    out = []
    for i, a in enumerate(rects):
        for j, b in enumerate(rects):
            if abs(a.x1 - b.x0) < 1e-6:
                lo, hi = max(a.y0, b.y0), min(a.y1, b.y1)
                if hi - lo > 1e-6:
                    out.append((i, j, True, a.x1, lo, hi))
            if abs(a.y1 - b.y0) < 1e-6:
                lo, hi = max(a.x0, b.x0), min(a.x1, b.x1)
                if hi - lo > 1e-6:
                    out.append((i, j, False, a.y1, lo, hi))
    return out


def _door_zones(vertical: bool, line: float, c0: float, c1: float, half_t: float) -> tuple[Rect, Rect]:
    """Clear floor in front of an opening on the low and high side of its wall."""
    a0, a1 = c0 - 0.1, c1 + 0.1
    if vertical:
        return (Rect(line - half_t - DOOR_CLEAR, a0, line - half_t, a1),
                Rect(line + half_t, a0, line + half_t + DOOR_CLEAR, a1))
    return (Rect(a0, line - half_t - DOOR_CLEAR, a1, line - half_t),
            Rect(a0, line + half_t, a1, line + half_t + DOOR_CLEAR))


def _place_door(rng: np.random.Generator, floor: int, rooms: list[Room], adj: Adjacency, st: HouseStyle, clear: float,
                wide: bool) -> Door | None:
    """A door (or a wide open-plan opening) on one shared edge whose clear zones avoid stairs, or None."""
    i, j, vertical, line, lo, hi = adj
    lo, hi = lo + DOOR_MARGIN, hi - DOOR_MARGIN
    width = min(hi - lo, 4.0) if wide else float(rng.uniform(1.0, 1.2))
    if hi - lo < width or width < 1.0:
        return None
    centers = [(lo + hi) / 2]
    if not wide:
        centers += list(rng.uniform(lo + width / 2, hi - width / 2, 6))
        centers = [centers[k] for k in rng.permutation(len(centers))]
    for center in centers:
        c0, c1 = center - width / 2, center + width / 2
        zone_i, zone_j = _door_zones(vertical, line, c0, c1, st.wall_thickness / 2)
        if any(zone_i.overlaps(b) for b in rooms[i].blocked) or any(zone_j.overlaps(b) for b in rooms[j].blocked):
            continue
        return Door(floor, (i, j), vertical, line, float(c0), float(c1), clear if wide else DOOR_HEIGHT, wide)
    return None


def _connect(rng: np.random.Generator, floor: int, rooms: list[Room], st: HouseStyle,
             clear: float) -> list[Door] | None:
    """Doors on a random spanning tree of the room adjacency graph plus extras; None if it cannot connect."""
    adjs = [a for a in _adjacencies([r.rect for r in rooms]) if a[5] - a[4] >= 1.0 + 2 * DOOR_MARGIN]
    hubs = {"hallway", "stairwell", "living_room"}
    weights = [rng.random() - 0.5 * (rooms[a[0]].type in hubs or rooms[a[1]].type in hubs) for a in adjs]
    parent = list(range(len(rooms)))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    doors: list[Door] = []
    spare = []
    for k in np.argsort(weights, kind="stable"):
        adj = adjs[k]
        social = rooms[adj[0]].type in SOCIAL and rooms[adj[1]].type in SOCIAL
        wide = social and rng.random() < st.open_plan
        if root(adj[0]) == root(adj[1]):
            spare.append((adj, wide))
            continue
        door = (_place_door(rng, floor, rooms, adj, st, clear, True) if wide else None) or \
            _place_door(rng, floor, rooms, adj, st, clear, False)
        if door is not None:
            parent[root(adj[0])] = root(adj[1])
            doors.append(door)
    if len({root(k) for k in range(len(rooms))}) > 1:
        return None
    private = {"bathroom", "closet"}
    for adj, wide in spare:
        if wide or (rng.random() < st.extra_doors and not {rooms[adj[0]].type, rooms[adj[1]].type} & private):
            door = _place_door(rng, floor, rooms, adj, st, clear, wide)
            if door is not None:
                doors.append(door)
    return doors


def _stair_plan(rng: np.random.Generator, st: HouseStyle, storey: float, n_floors: int,
                depth: float) -> tuple[Rect, list[Flight], float]:
    """The stairwell rectangle (against x = 0), its flights, and the footprint depth it needs."""
    half_t = st.wall_thickness / 2
    steps = int(round(storey / 0.18))
    rise = storey / steps
    tread = float(rng.uniform(0.28, 0.30))
    width = float(rng.uniform(1.0, 1.1))
    bottom = float(rng.uniform(1.3, 1.5))
    top = float(rng.uniform(1.6, 1.8))
    length = round(bottom + steps * tread + top + 0.05, 1)
    if n_floors == 2:
        well_width = round(st.wall_thickness + width + 2 * RAIL_T + 0.05 + 1.2 + rng.uniform(0, 0.3), 1)
    else:
        well_width = round(st.wall_thickness + 2 * width + 0.45 + rng.uniform(0, 0.2), 1)
    m = st.min_room_side
    depth = max(depth, length)
    if 1e-6 < depth - length < m:
        depth = length + m
    spare = depth - length
    if spare >= 2 * m and rng.random() < 0.5:
        y0 = _snap(m, spare - m, rng.uniform(m, spare - m))
    else:
        y0 = 0.0 if rng.random() < 0.5 else spare
    well = Rect(0.0, y0, well_width, y0 + length)
    inner = well.inset(half_t)
    # Steps 1 .. first_open - 1 lie under the slab above; the hole opens over the rest.
    first_open = int(np.floor((storey - SLAB - HEADROOM - 0.1) / rise)) + 1
    start = inner.y0 + bottom
    end = start + steps * tread
    open_from = (first_open - 1) * tread - 0.1  # distance from the first step to the hole's edge
    x0 = inner.x0 + RAIL_T
    # With a third storey the middle one's hole reaches the back wall, so no pocket is cut off behind it.
    if n_floors == 2:
        holes = [Rect(inner.x0, start + open_from, x0 + width + RAIL_T + 0.05, end)]
        return well, [Flight(0, x0, x0 + width, start, end, +1, steps, rise, tread, holes)], depth
    # With a third storey the middle one's hole also spans the whole bottom landing, else the floor behind the
    # hole, boxed in by the second flight's top steps, could not be reached.
    holes = [Rect(inner.x0, inner.y0, x0 + width + RAIL_T + 0.05, end)]
    holes.append(Rect(holes[0].x1, inner.y0, inner.x1, start))
    x1 = inner.x1 - RAIL_T
    second = [Rect(x1 - width - RAIL_T - 0.05, start, inner.x1, end - open_from)]
    return well, [Flight(0, x0, x0 + width, start, end, +1, steps, rise, tread, holes),
                  Flight(1, x1 - width, x1, start, end, -1, steps, rise, tread, second)], depth


def _hole_railings(holes: list[Rect], inner: Rect, arrival: int) -> list[Rect]:
    """Railing strips just outside the open edges of a slab hole made of disjoint rectangles: not along
    walls, not between two of its rectangles, not on the arrival side (+1 = the y1 sides, -1 = the y0 sides)."""
    strips = []
    for h in holes:
        others = [o for o in holes if o is not h]
        for vertical, line, outward in ((True, h.x0, -1), (True, h.x1, +1), (False, h.y0, -1), (False, h.y1, +1)):
            bound = (inner.x0, inner.x1) if vertical else (inner.y0, inner.y1)
            if abs(line - bound[(outward + 1) // 2]) < 1e-6 or (not vertical and outward == arrival):
                continue
            lo, hi = (h.y0, h.y1) if vertical else (h.x0, h.x1)
            spans = [(lo, hi)]
            for o in others:
                o_lo, o_hi, o_near = (o.y0, o.y1, o.x1 if outward < 0 else o.x0) if vertical else \
                    (o.x0, o.x1, o.y1 if outward < 0 else o.y0)
                if abs(o_near - line) < 1e-6:
                    spans = [piece for a, b in spans for piece in ((a, min(b, o_lo)), (max(a, o_hi), b))
                             if piece[1] - piece[0] > 1e-6]
            for a, b in spans:
                near, far = sorted((line, line + outward * RAIL_T))
                strips.append(Rect(near, a, far, b) if vertical else Rect(a - RAIL_T, near, b + RAIL_T, far))
    inner_strips = [Rect(max(s.x0, inner.x0), max(s.y0, inner.y0), min(s.x1, inner.x1), min(s.y1, inner.y1))
                    for s in strips]
    return [s for s in inner_strips if s.width > 1e-6 and s.depth > 1e-6]


def _plan_house(rng: np.random.Generator, st: HouseStyle) -> Plan:
    n_floors = 1 + int(rng.choice(3, p=st.floor_weights))
    storey = round(float(rng.uniform(*st.storey_range)), 2)
    width = round(float(rng.uniform(*st.side_range)), 1)
    depth = round(float(rng.uniform(*st.side_range)), 1)
    well: Rect | None = None
    flights: list[Flight] = []
    if n_floors > 1:
        well, flights, depth = _stair_plan(rng, st, storey, n_floors, depth)
        width = max(width, well.width + st.min_room_side)
    footprint = Rect(0.0, 0.0, width, depth)
    if well is None:
        pieces = [footprint]
    else:
        pieces = [Rect(well.x1, 0.0, width, depth), Rect(0.0, 0.0, well.x1, well.y0),
                  Rect(0.0, well.y1, well.x1, depth)]
        pieces = [p for p in pieces if p.width > 1e-6 and p.depth > 1e-6]
    scale = max(1.0, width * depth / 200.0) ** 0.25  # bigger houses have somewhat bigger rooms
    all_rooms, all_doors = [], []
    for floor in range(n_floors):
        role = "single" if n_floors == 1 else ("ground" if floor == 0 else "upper")
        for _ in range(100):
            rects = [r for p in pieces for r in _partition(rng, p, st, scale)]
            types = _assign_types(rng, rects, role)
            rooms = [Room(floor, t, r) for t, r in zip(types, rects, strict=True)]
            if well is not None:
                rooms.append(_stairwell_room(floor, well, flights, st))
            doors = _connect(rng, floor, rooms, st, storey - SLAB)
            if doors is not None:
                break
        else:
            raise RuntimeError(f"no connected layout for floor {floor}")  # a generator bug, not user input
        half_t = st.wall_thickness / 2
        for d in doors:
            low, high = _door_zones(d.vertical, d.line, d.c0, d.c1, half_t)
            c, off = (d.c0 + d.c1) / 2, half_t + 0.45
            points = ((d.line - off, c), (d.line + off, c)) if d.vertical else ((c, d.line - off), (c, d.line + off))
            for room, zone, point in zip((rooms[d.rooms[0]], rooms[d.rooms[1]]), (low, high), points, strict=True):
                room.clear.append(zone)
                room.anchors.append(point)
        all_rooms.append(rooms)
        all_doors += doors
    return Plan(st, width, depth, storey, all_rooms, all_doors, flights, well)


def _stairwell_room(floor: int, well: Rect, flights: list[Flight], st: HouseStyle) -> Room:
    """The stairwell of one floor with its blocked stairs and holes, landings and stair-end anchors."""
    room = Room(floor, "stairwell", well)
    inner = well.inset(st.wall_thickness / 2)
    for f in flights:
        bottom, top = f.ends(0.5)
        low_zone, high_zone = f.landing_zones()
        if f.lower == floor:
            room.blocked.append(f.footprint)
            room.clear.append(low_zone)
            room.anchors.append(bottom)
        elif f.lower + 1 == floor:
            room.blocked += f.holes
            room.blocked += _hole_railings(f.holes, inner, f.direction)
            room.clear.append(high_zone)
            room.anchors.append(top)
    return room


# --- geometry -------------------------------------------------------------------------------------------


class _Painter:
    """Turns a Plan into triangles: slabs, floors, ceilings, walls, stairs and furniture."""

    def __init__(self, plan: Plan, rng: np.random.Generator):
        self.plan, self.st, self.rng = plan, plan.style, rng
        self.mesh = MeshBuilder()
        self.half_t = self.st.wall_thickness / 2
        self.clear = plan.storey - SLAB
        jitter = {t: rng.integers(-self.st.color_jitter, self.st.color_jitter + 1, 3) for t in self.st.floors}
        self.floor_colors = {t: [_jittered(c, jitter[t]) for c in f.colors] for t, f in self.st.floors.items()}
        self.wall_colors = {t: _jittered(c, jitter[t]) for t, c in self.st.walls.items()}
        self.objects: list[dict] = []  # furniture: floor, category, plan rect

    def z(self, floor: int) -> float:
        return floor * self.plan.storey

    def holes(self, floor: int) -> list[Rect]:
        return [h for f in self.plan.flights if f.lower + 1 == floor for h in f.holes]

    def paint(self) -> None:
        n_floors = len(self.plan.rooms)
        footprint = Rect(0.0, 0.0, self.plan.width, self.plan.depth)
        for floor in range(n_floors):
            pieces = [footprint]
            for hole in self.holes(floor):
                pieces = [q for p in pieces for q in p.minus(hole)]
            rects = np.array([[p.x0, p.y0, p.x1, p.y1] for p in pieces])
            z = self.z(floor)
            self.mesh.boxes(np.column_stack([rects[:, :2], np.full(len(rects), z - SLAB)]),
                            np.column_stack([rects[:, 2:], np.full(len(rects), z)]),
                            self.st.ceiling, LABEL_ID["floor"], 0, SIDES_ONLY if floor else NO_TOP)
            for room in self.plan.rooms[floor]:
                self.room_surfaces(room)
            self.walls(floor)
        top = self.z(n_floors - 1) + self.clear
        self.mesh.boxes([[0.0, 0.0, top]], [[footprint.x1, footprint.y1, top + SLAB]], self.st.exterior,
                        LABEL_ID["ceiling"], 0, NO_BOTTOM)
        for flight in self.plan.flights:
            self.stairs(flight)
        for rooms in self.plan.rooms:
            for room in rooms:
                self.furniture(room)

    def room_surfaces(self, room: Room) -> None:
        """Patterned floor and plain ceiling of one room, both leaving out the stair holes."""
        inner = room.rect.inset(self.half_t)
        label = LABEL_ID[room.type]
        z = self.z(room.floor)
        finish = self.st.floors[room.type]
        pieces = [inner]
        for hole in self.holes(room.floor):
            pieces = [q for p in pieces for q in p.minus(hole)]
        for piece in pieces:
            cells, color_idx = _pattern_cells(piece, inner, finish)
            colors = np.array(self.floor_colors[room.type], np.uint8)[color_idx]
            self.mesh.quads(_horizontal_quads(cells, z), colors, LABEL_ID["floor"], label)
        above = [inner]
        for hole in self.holes(room.floor + 1):
            above = [q for p in above for q in p.minus(hole)]
        rects = np.array([[p.x0, p.y0, p.x1, p.y1] for p in above])
        self.mesh.quads(_horizontal_quads(rects, z + self.clear, up=False), self.st.ceiling,
                        LABEL_ID["ceiling"], label)

    def walls(self, floor: int) -> None:
        """Interior walls on every shared edge (with their doors) and exterior walls (with windows)."""
        rooms = self.plan.rooms[floor]
        doors = {(d.rooms, d.vertical, d.line): d for d in self.plan.doors if d.floor == floor}
        for i, j, vertical, line, lo, hi in _adjacencies([r.rect for r in rooms]):
            door = doors.get(((i, j), vertical, line))
            openings = []
            if door is not None:
                openings.append((door.c0, door.c1, 0.0, door.height, False))
                self.opening_surfaces(floor, vertical, line, door.c0, door.c1, rooms[i], door.height)
            self.wall(floor, vertical, line, lo, hi, openings, (rooms[i], rooms[j]), exterior=False)
        bounds = (0.0, 0.0, self.plan.width, self.plan.depth)
        for room in rooms:
            r = room.rect
            for vertical, line, lo, hi, outside_low in ((True, r.x0, r.y0, r.y1, True), (True, r.x1, r.y0, r.y1, False),
                                                        (False, r.y0, r.x0, r.x1, True),
                                                        (False, r.y1, r.x0, r.x1, False)):
                edge = bounds[0 if vertical else 1] if outside_low else bounds[2 if vertical else 3]
                if abs(line - edge) > 1e-6:
                    continue
                windows = self.windows(lo, hi) if room.type != "stairwell" else []
                sides = (None, room) if outside_low else (room, None)
                self.wall(floor, vertical, line, lo, hi, windows, sides, exterior=True)

    def windows(self, lo: float, hi: float) -> list[tuple[float, float, float, float, bool]]:
        length = hi - lo
        if length < 2.0 or self.rng.random() >= self.st.window_prob:
            return []
        count = 1 if length < 5.0 else 2
        width = float(self.rng.uniform(0.8, min(1.6, length / (2 * count))))
        centers = lo + (np.arange(count) + 0.5) * length / count
        return [(c - width / 2, c + width / 2, WINDOW_SILL, WINDOW_TOP, True) for c in centers]

    def wall(self, floor: int, vertical: bool, line: float, lo: float, hi: float, openings: list,
             sides: tuple[Room | None, Room | None], exterior: bool) -> None:
        """One straight wall [lo, hi] on a line, cut by openings (c0, c1, z_lo, z_hi, is_window)."""
        z0 = self.z(floor) - (SLAB if exterior else 0.0)
        zf, z1 = self.z(floor), self.z(floor) + self.clear
        ht = self.half_t
        pieces = []  # (a, b, z_lo, z_hi, is_window)
        cursor = lo - ht
        for c0, c1, o_lo, o_hi, is_window in sorted(openings):
            pieces.append((cursor, c0, z0, z1, False))
            if zf + o_lo > z0 + 1e-6:
                pieces.append((c0, c1, z0, zf + o_lo, False))
            if zf + o_hi < z1 - 1e-6:
                pieces.append((c0, c1, zf + o_hi, z1, False))
            if is_window:
                pieces.append((c0, c1, zf + o_lo, zf + o_hi, True))
            cursor = c1
        pieces.append((cursor, hi + ht, z0, z1, False))
        arr = np.array([p[:4] for p in pieces])
        is_window = np.array([p[4] for p in pieces])
        across = np.stack([np.full(len(arr), line - ht), np.full(len(arr), line + ht)], 1)
        if vertical:
            lo_c = np.column_stack([across[:, 0], arr[:, 0], arr[:, 2]])
            hi_c = np.column_stack([across[:, 1], arr[:, 1], arr[:, 3]])
        else:
            lo_c = np.column_stack([arr[:, 0], across[:, 0], arr[:, 2]])
            hi_c = np.column_stack([arr[:, 1], across[:, 1], arr[:, 3]])
        low_room, high_room = sides
        low_color = self.wall_colors[low_room.type] if low_room else self.st.exterior
        high_color = self.wall_colors[high_room.type] if high_room else self.st.exterior
        inner_room = low_room or high_room
        assert inner_room is not None, "every wall borders a room on one side at least"
        neutral = self.wall_colors[inner_room.type]
        colors = np.array([neutral] * 6, np.uint8)
        low_face, high_face = (0, 1) if vertical else (2, 3)
        colors[low_face], colors[high_face] = low_color, high_color
        rooms = np.full(6, LABEL_ID[inner_room.type], np.int16)
        rooms[low_face] = LABEL_ID[low_room.type] if low_room else 0
        rooms[high_face] = LABEL_ID[high_room.type] if high_room else 0
        solid = ~is_window
        n_solid, n_window = int(solid.sum()), int(is_window.sum())
        self.mesh.boxes(lo_c[solid], hi_c[solid], np.broadcast_to(colors, (n_solid, 6, 3)), LABEL_ID["wall"],
                        np.broadcast_to(rooms, (n_solid, 6)))
        self.mesh.boxes(lo_c[is_window], hi_c[is_window], self.st.window, LABEL_ID["window"],
                        np.broadcast_to(rooms, (n_window, 6)))

    def opening_surfaces(self, floor: int, vertical: bool, line: float, c0: float, c1: float, room: Room,
                         height: float) -> None:
        """Floor under an opening in a wall, and ceiling over it when it reaches the ceiling."""
        ht = self.half_t
        rect = np.array([[line - ht, c0, line + ht, c1]] if vertical else [[c0, line - ht, c1, line + ht]])
        color = self.floor_colors[room.type][0]
        self.mesh.quads(_horizontal_quads(rect, self.z(floor)), color, LABEL_ID["floor"], LABEL_ID[room.type])
        if height >= self.clear - 1e-6:
            self.mesh.quads(_horizontal_quads(rect, self.z(floor) + self.clear, up=False), self.st.ceiling,
                            LABEL_ID["ceiling"], LABEL_ID[room.type])

    def stairs(self, f: Flight) -> None:
        """Solid steps, a handrail along the wall, a railing with balusters on the open side, and the
        railing around the hole in the slab above."""
        z0 = self.z(f.lower)
        k = np.arange(1, f.steps + 1)
        if f.direction > 0:
            s0, s1 = f.y0 + (k - 1) * f.tread, f.y0 + k * f.tread
        else:
            s0, s1 = f.y1 - k * f.tread, f.y1 - (k - 1) * f.tread
        n = f.steps
        lo = np.column_stack([np.full(n, f.x0), s0, np.full(n, z0)])
        hi = np.column_stack([np.full(n, f.x1), s1, z0 + k * f.rise])
        room = LABEL_ID["stairwell"]
        self.mesh.boxes(lo, hi, self.st.stairs, LABEL_ID["stairs"], room, NO_BOTTOM)
        railing = LABEL_ID["railing"]
        y_start = f.y0 if f.direction > 0 else f.y1

        def rail_bottom(y: np.ndarray) -> np.ndarray:
            """Underside of the handrail: RAIL_H above the line through the steps' front edges."""
            return z0 + f.rise * (1 + np.abs(y - y_start) / f.tread) + RAIL_H - 0.05

        bits = np.arange(8)
        for x0, x1, open_side in ((f.x0 - RAIL_T, f.x0, f.direction < 0), (f.x1, f.x1 + RAIL_T, f.direction > 0)):
            corners = np.column_stack([np.where(bits & 1, x1, x0), np.where(bits & 2, f.y1, f.y0), np.zeros(8)])
            corners[:, 2] = rail_bottom(corners[:, 1]) + 0.05 * (bits >> 2)
            self.mesh.hexahedra(corners[None], self.st.railing, railing, room)
            if open_side:
                picks = np.arange(0, n, 2)
                centers = (s0[picks] + s1[picks]) / 2
                tops = z0 + (picks + 1) * f.rise
                rail_z = rail_bottom(centers)
                xc = (x0 + x1) / 2
                self.mesh.boxes(np.column_stack([np.full(len(picks), xc - 0.02), centers - 0.02, tops]),
                                np.column_stack([np.full(len(picks), xc + 0.02), centers + 0.02, rail_z]),
                                self.st.railing, railing, room)
        assert self.plan.stairwell is not None, "a plan with flights has a stairwell"
        inner = self.plan.stairwell.inset(self.half_t)
        self.flat_railings(_hole_railings(f.holes, inner, f.direction), self.z(f.lower + 1))

    def flat_railings(self, strips: list[Rect], z: float) -> None:
        """Railings along plan strips on a floor at height z: posts, a mid rail and a top rail."""
        room, railing = LABEL_ID["stairwell"], LABEL_ID["railing"]
        for s in strips:
            along_x = s.width >= s.depth
            length = s.width if along_x else s.depth
            self.mesh.boxes([[s.x0, s.y0, z + RAIL_H - 0.05], [s.x0, s.y0, z + 0.45]],
                            [[s.x1, s.y1, z + RAIL_H], [s.x1, s.y1, z + 0.48]], self.st.railing, railing, room)
            ts = np.linspace(0.0, length - RAIL_T, max(2, int(np.ceil(length / 1.0)) + 1))
            if along_x:
                lo = np.column_stack([s.x0 + ts, np.full(len(ts), s.y0), np.full(len(ts), z)])
            else:
                lo = np.column_stack([np.full(len(ts), s.x0), s.y0 + ts, np.full(len(ts), z)])
            hi = lo + np.array([RAIL_T if along_x else s.width, s.depth if along_x else RAIL_T, RAIL_H - 0.05])
            self.mesh.boxes(lo, hi, self.st.railing, railing, room, NO_BOTTOM)

    def furniture(self, room: Room) -> None:
        z = self.z(room.floor)
        items = furnish_room(self.rng, room.type, room.rect.inset(self.half_t), room.clear + room.blocked,
                             room.blocked, room.anchors, self.st.furniture_tint)
        label = LABEL_ID[room.type]
        for item in items:
            category = LABEL_ID[item.category]
            if item.shape.boxes:
                b = np.asarray(item.shape.boxes) + np.array([0, 0, z, 0, 0, z])
                keep = np.where((b[:, 2] <= z + 1e-9)[:, None], NO_BOTTOM[None], True)
                self.mesh.boxes(b[:, :3], b[:, 3:], np.asarray(item.shape.box_colors, np.uint8), category, label,
                                keep)
            if item.shape.cylinders:
                c = np.asarray(item.shape.cylinders) + np.array([0, 0, z, z, 0])
                self.mesh.cylinders(c, np.asarray(item.shape.cylinder_colors, np.uint8), category, label)
            self.objects.append({"floor": room.floor, "category": item.category, "rect": item.rect})


def _jittered(color: Color, jitter: np.ndarray) -> Color:
    return as_color(np.clip(np.asarray(color) + jitter, 0, 255))


def _pattern_cells(piece: Rect, room: Rect, finish: Finish) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4) cells x0, y0, x1, y1 covering `piece` and their colour indices; the pattern is anchored at the
    room's corner so pieces of one room line up."""
    if finish.pattern == "plain":
        return np.array([[piece.x0, piece.y0, piece.x1, piece.y1]]), np.zeros(1, int)

    def cuts(lo: float, hi: float, origin: float) -> tuple[np.ndarray, np.ndarray]:
        first = int(np.floor((lo - origin) / finish.cell + 1e-9))
        last = int(np.ceil((hi - origin) / finish.cell - 1e-9))
        edges = np.clip(origin + np.arange(first, last + 1) * finish.cell, lo, hi)
        return edges, np.arange(first, last)

    xs, ix = cuts(piece.x0, piece.x1, room.x0)
    ys, iy = cuts(piece.y0, piece.y1, room.y0)
    if finish.pattern == "planks":  # stripes along the room's longer side
        if room.width >= room.depth:
            xs, ix = np.array([piece.x0, piece.x1]), np.zeros(1, int)
        else:
            ys, iy = np.array([piece.y0, piece.y1]), np.zeros(1, int)
    gx0, gy0 = np.meshgrid(xs[:-1], ys[:-1])
    gx1, gy1 = np.meshgrid(xs[1:], ys[1:])
    gi, gj = np.meshgrid(ix, iy)
    cells = np.stack([gx0, gy0, gx1, gy1], -1).reshape(-1, 4)
    keep = (cells[:, 2] - cells[:, 0] > 1e-6) & (cells[:, 3] - cells[:, 1] > 1e-6)
    return cells[keep], ((gi + gj).reshape(-1) % len(finish.colors))[keep]


# --- the generator ---------------------------------------------------------------------------------------


def generate_house(seed: int, style: str = "mp3d", scan: str | None = None) -> Scene:
    """A procedural house, identical for identical (seed, style); graph is None (built from the mesh later).

    scan defaults to "synth_{style}_{seed:05d}". metadata holds "rooms" ({floor, type, bbox [x0, y0, x1, y1]}),
    "doors" ({floor, rooms (indices into rooms), segment [[x, y], [x, y]] on the wall's centre line, width,
    height, open_plan}), "stairs" ({from_floor, to_floor, bbox, hole (a list of bboxes), bottom [x, y, z] and
    top [x, y, z]: the standing points 0.5 m before the first and beyond the last step, steps, rise, tread,
    width}), "objects" ({floor, category, bbox}), the footprint and the storey height.
    """
    st = get_style(style)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise VpnavError(f"house seed must be a non-negative integer, got {seed!r}")
    scan = f"synth_{st.name}_{int(seed):05d}" if scan is None else scan
    if not SCAN_PATTERN.match(scan):
        raise VpnavError(f"scan name {scan!r} is not filename-safe (letters, digits, '_', '-', '.')")
    rng = np.random.default_rng([int(seed), zlib.crc32(st.name.encode())])
    plan = _plan_house(rng, st)
    painter = _Painter(plan, rng)
    painter.paint()
    vertices, faces, colors, category, room = painter.mesh.build()

    # A random quarter turn and mirror about the footprint centre, so stairs and rooms face every way.
    turn = np.array([[1, 0], [0, 1]], np.float64)
    for _ in range(int(rng.integers(4))):
        turn = np.array([[0.0, -1.0], [1.0, 0.0]]) @ turn
    if rng.random() < 0.5:
        turn = turn @ np.diag([-1.0, 1.0])
    center = np.array([plan.width / 2, plan.depth / 2])

    def to_world(xy: ArrayLike) -> np.ndarray:
        return (np.asarray(xy, np.float64) - center) @ turn.T

    vertices[:, :2] = to_world(vertices[:, :2])
    if np.linalg.det(turn) < 0:
        faces = faces[:, [0, 2, 1]]
    clear = plan.storey - SLAB
    floors = [Floor(k, k * plan.storey, k * plan.storey + clear - CLIP_BELOW_CEILING) for k in range(len(plan.rooms))]
    metadata = _metadata(plan, painter.objects, to_world)
    metadata["seed"] = int(seed)
    return Scene(scan, vertices, faces, np.ascontiguousarray(colors), np.ascontiguousarray(category),
                 np.ascontiguousarray(room), floors, None, st.name, metadata)


def _metadata(plan: Plan, objects: list[dict], to_world: Callable[[ArrayLike], np.ndarray]) -> dict:
    """JSON-ready description of rooms, doors, stairs and furniture in world coordinates."""

    def bbox(r: Rect) -> list[float]:
        c = to_world([[r.x0, r.y0], [r.x1, r.y1]])
        return [round(float(v), 4) for v in (*c.min(0), *c.max(0))]

    def point(xy: tuple[float, float], z: float) -> list[float]:
        return [round(float(v), 4) for v in (*to_world([xy])[0], z)]

    rooms: list[dict] = []
    first_index: list[int] = []
    for floor_rooms in plan.rooms:
        first_index.append(len(rooms))
        rooms += [{"floor": r.floor, "type": r.type, "bbox": bbox(r.rect)} for r in floor_rooms]
    doors = []
    for d in plan.doors:
        ends = [[d.line, d.c0], [d.line, d.c1]] if d.vertical else [[d.c0, d.line], [d.c1, d.line]]
        seg = to_world(ends)
        doors.append({"floor": d.floor, "rooms": [first_index[d.floor] + k for k in d.rooms],
                      "segment": [[round(float(v), 4) for v in p] for p in seg], "width": round(d.c1 - d.c0, 4),
                      "height": round(d.height, 4), "open_plan": d.open_plan})
    stairs = []
    for f in plan.flights:
        bottom, top = f.ends(0.5)
        stairs.append({"from_floor": f.lower, "to_floor": f.lower + 1, "bbox": bbox(f.footprint),
                       "hole": [bbox(h) for h in f.holes], "bottom": point(bottom, f.lower * plan.storey),
                       "top": point(top, (f.lower + 1) * plan.storey), "steps": f.steps,
                       "rise": round(f.rise, 4), "tread": round(f.tread, 4), "width": round(f.x1 - f.x0, 4)})
    return {
        "style": plan.style.name,
        "footprint": bbox(Rect(0.0, 0.0, plan.width, plan.depth)),
        "storey_height": plan.storey,
        "wall_thickness": plan.style.wall_thickness,
        "rooms": rooms,
        "doors": doors,
        "stairs": stairs,
        "objects": [{"floor": o["floor"], "category": o["category"], "bbox": bbox(o["rect"])} for o in objects],
    }
