"""Small labelled box scenes for world tests, and an Embree-free ray/triangle intersection to check them with."""

from __future__ import annotations

import numpy as np

from vpnav.world.scene import LABEL_ID, Floor, Scene

WALL = 0.1
# (lo, hi, label) boxes
Box = tuple[tuple[float, float, float], tuple[float, float, float], str]

# Corners of a unit box, index = 4 * z + 2 * y + x; triangles wound counter-clockwise seen from outside.
_BOX_CORNERS = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], np.float64)
_BOX_FACES = np.array(
    [[0, 2, 3], [0, 3, 1], [4, 5, 7], [4, 7, 6], [0, 1, 5], [0, 5, 4],
     [2, 6, 7], [2, 7, 3], [0, 4, 6], [0, 6, 2], [1, 3, 7], [1, 7, 5]],
    np.int64,
)
_COLORS = {"floor": (150, 110, 70), "wall": (220, 220, 210), "ceiling": (245, 245, 245), "stairs": (120, 90, 60),
           "railing": (60, 60, 60), "table": (140, 70, 30), "bed": (70, 90, 160)}


def scene_from_boxes(scan: str, boxes: list[Box], floors: list[Floor], labelled: bool = True) -> Scene:
    """A Scene made of axis-aligned boxes; `labelled=False` leaves every face category 0, like a raw scan."""
    lo = np.array([b[0] for b in boxes], np.float64)
    hi = np.array([b[1] for b in boxes], np.float64)
    vertices = (lo[:, None, :] + _BOX_CORNERS[None] * (hi - lo)[:, None, :]).reshape(-1, 3)
    faces = (_BOX_FACES[None] + 8 * np.arange(len(boxes))[:, None, None]).reshape(-1, 3)
    labels = np.repeat([b[2] for b in boxes], len(_BOX_FACES))
    category = np.array([LABEL_ID[name] for name in labels], np.int16) if labelled else np.zeros(len(faces), np.int16)
    colors = np.array([_COLORS[name] for name in labels], np.uint8)
    return Scene(scan, vertices, faces, colors, category, np.zeros(len(faces), np.int16), floors)


def _walls(x0: float, y0: float, x1: float, y1: float, z0: float, z1: float) -> list[Box]:
    """Four walls of thickness WALL just inside the rectangle [x0, x1] x [y0, y1]."""
    return [
        ((x0, y0, z0), (x1, y0 + WALL, z1), "wall"),
        ((x0, y1 - WALL, z0), (x1, y1, z1), "wall"),
        ((x0, y0, z0), (x0 + WALL, y1, z1), "wall"),
        ((x1 - WALL, y0, z0), (x1, y1, z1), "wall"),
    ]


DOOR_X, DOOR_Y = (4.95, 5.05), (2.0, 3.0)
TABLE = ((1.9, 2.1, 0.0), (3.1, 2.9, 0.75))


def two_rooms_scene(labelled: bool = True) -> Scene:
    """Two 5 x 5 m rooms joined by a 1 m wide, 2.1 m high door; a table in the left room; ceiling 2.8 m."""
    boxes: list[Box] = [((0, 0, -0.2), (10, 5, 0), "floor"), ((0, 0, 2.8), (10, 5, 3.0), "ceiling")]
    boxes += _walls(0, 0, 10, 5, 0, 2.8)
    boxes += [
        ((DOOR_X[0], 0, 0), (DOOR_X[1], DOOR_Y[0], 2.8), "wall"),
        ((DOOR_X[0], DOOR_Y[1], 0), (DOOR_X[1], 5, 2.8), "wall"),
        ((DOOR_X[0], DOOR_Y[0], 2.1), (DOOR_X[1], DOOR_Y[1], 2.8), "wall"),
        (TABLE[0], TABLE[1], "table"),
    ]
    return scene_from_boxes("tworooms", boxes, [Floor(0, 0.0, 2.0)], labelled)


STAIR_X0, STAIR_Y, STEPS, TREAD, RISE = 2.0, (WALL, WALL + 1.0), 14, 0.28, 0.2
UPPER_Z = (STEPS + 1) * RISE  # 3.0: the upper floor is one riser above the last step
HOLE_X = (STAIR_X0, STAIR_X0 + STEPS * TREAD)
HOLE_Y = STAIR_Y
BED = ((6.0, 3.5, UPPER_Z), (7.8, 5.8, UPPER_Z + 0.5))


def two_storey_scene(labelled: bool = True) -> Scene:
    """An 8 x 6 m house of two storeys (floors at 0 and 3 m) joined by a straight 1 m wide flight along the
    y = 0 wall; the upper slab has a hole over the flight, railed on its two open sides; a bed upstairs."""
    slab = 0.2
    boxes: list[Box] = [((0, 0, -slab), (8, 6, 0), "floor")]
    boxes.append(((0, 0, 2 * UPPER_Z - slab), (8, 6, 2 * UPPER_Z), "ceiling"))
    # upper slab around the hole (x in HOLE_X, y in HOLE_Y)
    top, bottom = UPPER_Z, UPPER_Z - slab
    boxes += [
        ((0, 0, bottom), (HOLE_X[0], 6, top), "floor"),
        ((HOLE_X[1], 0, bottom), (8, 6, top), "floor"),
        ((HOLE_X[0], HOLE_Y[1], bottom), (HOLE_X[1], 6, top), "floor"),
        ((HOLE_X[0], 0, bottom), (HOLE_X[1], HOLE_Y[0], top), "floor"),
    ]
    for z0 in (0.0, UPPER_Z):
        boxes += _walls(0, 0, 8, 6, z0, z0 + UPPER_Z - slab)
    boxes += [
        ((STAIR_X0 + k * TREAD, STAIR_Y[0], k * RISE), (STAIR_X0 + (k + 1) * TREAD, STAIR_Y[1], (k + 1) * RISE),
         "stairs")
        for k in range(STEPS)
    ]
    boxes += [
        ((HOLE_X[0], HOLE_Y[1], top), (HOLE_X[1], HOLE_Y[1] + 0.05, top + 1.0), "railing"),
        ((HOLE_X[0] - 0.05, HOLE_Y[0], top), (HOLE_X[0], HOLE_Y[1] + 0.05, top + 1.0), "railing"),
        (BED[0], BED[1], "bed"),
    ]
    floors = [Floor(0, 0.0, UPPER_Z - 1.0), Floor(1, UPPER_Z, 2 * UPPER_Z - 1.0)]
    return scene_from_boxes("twostorey" if labelled else "twostorey_raw", boxes, floors, labelled)


def ray_parameters(triangles: np.ndarray, origins: np.ndarray, vectors: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(n,) smallest t > 0 with origin + t * vector on a triangle, inf where none (Moller-Trumbore, no Embree)."""
    origins, vectors = np.asarray(origins, np.float64), np.asarray(vectors, np.float64)
    v0 = triangles[:, 0]
    e1, e2 = triangles[:, 1] - v0, triangles[:, 2] - v0
    result = np.full(len(origins), np.inf)
    for k in range(0, len(origins), chunk):
        o = origins[k : k + chunk, None, :]
        d = vectors[k : k + chunk, None, :]
        p = np.cross(d, e2[None])
        det = np.einsum("rtk,tk->rt", p, e1)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            s = o - v0[None]
            u = np.einsum("rtk,rtk->rt", s, p) * inv
            q = np.cross(s, e1[None])
            v = np.einsum("rtk,rtk->rt", d, q) * inv
            t = np.einsum("tk,rtk->rt", e2, q) * inv
            valid = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
        result[k : k + chunk] = np.where(valid, t, np.inf).min(1)
    return result


def segment_hits(triangles: np.ndarray, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """(n,) True where the segment start -> end crosses a triangle (stopping 1 mm short of the end)."""
    starts, ends = np.asarray(starts, np.float64), np.asarray(ends, np.float64)
    length = np.linalg.norm(ends - starts, axis=1)
    return ray_parameters(triangles, starts, ends - starts) < 1.0 - 1e-3 / np.maximum(length, 1e-9)


def grid_house_scene(size: float = 20.0, rooms: int = 4, storeys: int = 2, seed: int = 0) -> Scene:
    """A size x size m house of `storeys` storeys (3 m apart), each a rooms x rooms grid of rooms with a 1 m door
    in every inner wall, a table per room and, between storeys, a straight flight along the y = 0 wall of the
    double room made of the first two rooms of the bottom row, under a hole in the slab above."""
    rng = np.random.default_rng(seed)
    cell = size / rooms
    boxes: list[Box] = [((0, 0, -0.2), (size, size, 0), "floor")]
    run = STEPS * TREAD
    for s in range(storeys):
        z0 = s * UPPER_Z
        z1 = z0 + UPPER_Z - 0.2
        boxes += _walls(0, 0, size, size, z0, z1)
        for k in range(1, rooms):
            edge = k * cell
            for r in range(rooms):
                door = r * cell + rng.uniform(0.8, cell - 1.8)
                if k > 1 or r > 0:
                    boxes += [((edge - WALL / 2, r * cell, z0), (edge + WALL / 2, door, z1), "wall"),
                              ((edge - WALL / 2, door + 1.0, z0), (edge + WALL / 2, (r + 1) * cell, z1), "wall")]
                boxes += [((r * cell, edge - WALL / 2, z0), (door, edge + WALL / 2, z1), "wall"),
                          ((door + 1.0, edge - WALL / 2, z0), ((r + 1) * cell, edge + WALL / 2, z1), "wall")]
        for i in range(rooms):
            for j in range(rooms):
                x, y = i * cell + rng.uniform(1.0, cell - 2.5), j * cell + rng.uniform(1.5, cell - 2.5)
                boxes.append(((x, y, z0), (x + 1.2, y + 0.8, z0 + 0.75), "table"))
        top = z0 + UPPER_Z
        if s + 1 < storeys:
            x0 = 2.0
            boxes += [((x0 + k * TREAD, WALL, z0 + k * RISE), (x0 + (k + 1) * TREAD, WALL + 1.0, z0 + (k + 1) * RISE),
                       "stairs") for k in range(STEPS)]
            boxes += [((0, 0, top - 0.2), (x0, size, top), "floor"),
                      ((x0 + run, 0, top - 0.2), (size, size, top), "floor"),
                      ((x0, WALL + 1.0, top - 0.2), (x0 + run, size, top), "floor"),
                      ((x0, WALL + 1.0, top), (x0 + run, WALL + 1.05, top + 1.0), "railing")]
        else:
            boxes.append(((0, 0, top - 0.2), (size, size, top), "ceiling"))
    floors = [Floor(s, s * UPPER_Z, s * UPPER_Z + 2.0) for s in range(storeys)]
    return scene_from_boxes(f"grid{rooms}x{rooms}x{storeys}", boxes, floors)
