"""A hand-built world for the waypoint predictor: two rooms with a wall, a door and a small navigation graph."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.env.box_scenes import box_scene
from vpnav.env.occupancy import load_occupancy
from vpnav.fileio import write_json
from vpnav.world.graph import NavGraph, save_graph
from vpnav.world.meshio import save_scene
from vpnav.world.scene import Scene


def t_room(scan: str) -> Scene:
    """A floor 6 x 6 m; a wall 2.5 m high along y = 3 .. 3.2 over x 0 .. 4 (a door 2 m wide at x 4 .. 6)."""
    return box_scene([((0, 0, -0.2), (6, 6, 0), "floor"), ((-0.1, 3, 0), (4, 3.2, 2.5), "wall"),
                      ((-0.1, -0.1, 0), (6.1, 0, 2.5), "wall")], scan=scan)


def t_room_graph(scan: str) -> NavGraph:
    """Viewpoints at (2, 1.5) and its neighbours: (2, 4.5) behind the wall, (4, 1.5) in the open, (5, 4) through
    the door (3.2 m away: beyond 3 m); cameras 1.5 m above the floor."""
    floor = np.array([[2.0, 1.5, 0.0], [2.0, 4.5, 0.0], [4.0, 1.5, 0.0], [5.0, 4.0, 0.0]])
    adjacency = np.zeros((4, 4), bool)
    adjacency[0, 1:] = adjacency[1:, 0] = True
    return NavGraph(scan, ["a", "b", "c", "d"], floor + [0, 0, 1.5], np.full(4, 1.5), adjacency)


def build_world(root: Path) -> Path:
    """The world in ``root``: scenes, occupancy grids, graphs and a manifest (train room_a, val_unseen room_b)."""
    scans = {"train": ["room_a"], "val_unseen": ["room_b"]}
    for split_scans in scans.values():
        for scan in split_scans:
            save_scene(t_room(scan), root / "scenes")
            load_occupancy(root, scan)
            save_graph(t_room_graph(scan), root / "connectivity")
    write_json(root / "manifest.json", {"scenes": scans})
    return root


