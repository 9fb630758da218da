"""Hand-built scenes of boxes with known geometry, for the occupancy grid and the continuous simulator."""

from __future__ import annotations

import numpy as np

from vpnav.world.house import MeshBuilder
from vpnav.world.scene import LABEL_ID, Floor, Scene

GREY = (128, 128, 128)


def box_scene(boxes: list[tuple[tuple[float, float, float], tuple[float, float, float], str]],
              floors: tuple[float, ...] = (0.0,), scan: str = "boxes") -> Scene:
    """A scene of axis-aligned boxes (lower corner, upper corner, category label)."""
    mesh = MeshBuilder()
    for lo, hi, category in boxes:
        mesh.boxes([lo], [hi], GREY, LABEL_ID[category])
    vertices, faces, colors, category_ids, rooms = mesh.build()
    return Scene(scan, vertices, faces, colors, category_ids, rooms,
                 [Floor(k, z, z + 2.7) for k, z in enumerate(floors)])


def l_corridor() -> Scene:
    """A floor 6 x 6 m with a 2.5 m block over x < 5, y > 1: an L of corridors 1 m wide, along y = 0..1 and
    x = 5..6, meeting at the corner (5, 1)."""
    return box_scene([((0, 0, -0.2), (6, 6, 0), "floor"), ((-0.1, 1, 0), (5, 6.1, 2.5), "wall")], scan="corridor")


def wall_room() -> Scene:
    """A floor 4 x 4 m split at x = 2 .. 2.2 by a wall 2.5 m high."""
    return box_scene([((0, 0, -0.2), (4, 4, 0), "floor"), ((2, -0.1, 0), (2.2, 4.1, 2.5), "wall")], scan="wallroom")


RISE, TREAD, STEPS = 0.175, 0.3, 16


def two_storeys(ceiling: float | None = None) -> Scene:
    """Floor 0 (z = 0) on x 0..3, y 0..10; a flight of 16 solid steps (rise 0.175, tread 0.3) on x 0..1 climbing
    towards +y from y = 2; floor 1 (z = 2.8) on x 0..3, y 6.8..10, open (no railing) towards -y. `ceiling`: a
    roof slab over everything at that height (so cameras over floor 1 stay inside the scene's bounds)."""
    boxes = [((0, 0, -0.2), (3, 10, 0), "floor"), ((0, 6.8, 2.6), (3, 10, 2.8), "floor")]
    if ceiling is not None:
        boxes.append(((0, 0, ceiling), (3, 10, ceiling + 0.2), "ceiling"))
    for k in range(1, STEPS + 1):
        y0 = 2 + (k - 1) * TREAD
        boxes.append(((0, y0, 0), (1, y0 + TREAD, k * RISE), "stairs"))
    return box_scene(boxes, floors=(0.0, 2.8), scan="storeys")


def taut_length(start: np.ndarray, goal: np.ndarray, corner: np.ndarray, clearance: float) -> float:
    """Length of a string pulled from start to goal around a disc of radius `clearance` at a corner whose
    obstacle fills the smaller angle between the corner-to-start and corner-to-goal directions: the two tangents
    and the arc between them (the arc is the path's total turn)."""
    a, b = start - corner, goal - corner
    da, db = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    between = np.arccos(np.clip(a @ b / (da * db), -1.0, 1.0))
    arc = 2 * np.pi - between - np.arccos(clearance / da) - np.arccos(clearance / db)
    if arc <= 0:
        return float(np.linalg.norm(goal - start))
    return float(np.sqrt(da**2 - clearance**2) + np.sqrt(db**2 - clearance**2) + clearance * arc)
