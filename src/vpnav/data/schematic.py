"""Schematic top-view maps from a navigation graph alone, for scans with a graph but no floor imagery.

Floors come from clustering the viewpoints' floor heights (camera z minus camera height): the densest height
level becomes a floor, every viewpoint within `min_gap` metres of a chosen level is set aside, and so on while
a level holds at least `min_count` viewpoints. Each viewpoint then belongs to the nearest level, so a stairs
viewpoint goes to the floor it is closer to (below or above). The walkable region of a floor is the union of
discs around its viewpoints and corridors along the edges whose both ends lie on it, drawn in one grey on
black; node2pix uses the same MapFrame, so the maps, node2pix and meta.json follow LED's layout exactly.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vpnav.data.maps import merge_all_entries
from vpnav.errors import VpnavError
from vpnav.world.graph import NavGraph, list_scans, load_graph
from vpnav.world.mapframe import MapFrame, write_floor_image

WALKABLE_COLOR = (180, 180, 180)
DEFAULT_MPP = 0.05
DISC_RADIUS = 0.7  # metres around each viewpoint
CORRIDOR_WIDTH = 0.8  # metres, along each edge
MARGIN = 1.5  # metres of black around the walkable region
STOREY_HEIGHT = 3.0  # z_ceiling of the top floor, above its z_floor


def floor_levels(floor_z: np.ndarray, window: float = 0.3, min_gap: float = 2.0, min_count: int = 3) -> np.ndarray:
    """Sorted floor heights: dense height levels at least `min_gap` apart (always at least one)."""
    z = np.sort(np.asarray(floor_z, dtype=np.float64))
    if z.size == 0:
        raise VpnavError("cannot find floors of a graph without viewpoints")
    support = np.searchsorted(z, z + window, side="right") - np.searchsorted(z, z - window, side="left")
    levels: list[float] = []
    free = np.ones(z.size, bool)
    while free.any():
        i = int(np.argmax(np.where(free, support, -1)))
        if levels and support[i] < min_count:
            break
        levels.append(float(np.median(z[np.abs(z - z[i]) <= window])))
        free &= np.abs(z - levels[-1]) >= min_gap
    return np.sort(np.array(levels))


def assign_floors(floor_z: np.ndarray, levels: np.ndarray) -> np.ndarray:
    """Index of the nearest level for each floor height."""
    return np.abs(np.asarray(floor_z, dtype=np.float64)[:, None] - levels[None, :]).argmin(1)


def schematic_maps(graph: NavGraph,
                   mpp: float = DEFAULT_MPP) -> tuple[MapFrame, list[dict], dict, dict[int, np.ndarray]]:
    """One scan's schematic maps: (frame, floors, node2pix {vp: [[u, v], z, floor]}, {floor: H x W x 3 image})."""
    if mpp <= 0:
        raise VpnavError(f"metres per pixel must be positive, got {mpp}")
    inc = graph.included if graph.included.any() else np.ones(len(graph), bool)
    floor_z = graph.positions[:, 2] - graph.heights
    levels = floor_levels(floor_z[inc])
    floor_of = assign_floors(floor_z, levels)
    xy = graph.positions[:, :2]
    frame = MapFrame.around(xy[inc].min(0), xy[inc].max(0), mpp, margin=MARGIN)
    uv = frame.to_pixels(xy)
    floors = [{"index": k, "z_floor": round(float(z), 3),
               "z_ceiling": round(float(levels[k + 1] if k + 1 < len(levels) else z + STOREY_HEIGHT), 3)}
              for k, z in enumerate(levels)]
    node2pix = {vp: [[round(float(uv[i, 0]), 2), round(float(uv[i, 1]), 2)], round(float(graph.positions[i, 2]), 3),
                     int(floor_of[i])] for i, vp in enumerate(graph.ids)}
    centres = np.round(uv).astype(np.int64)
    radius = max(1, int(round(DISC_RADIUS / mpp)))
    width = max(1, int(round(CORRIDOR_WIDTH / mpp)))
    ei, ej = np.nonzero(np.triu(graph.edge_mask))
    images = {}
    for k in range(len(levels)):
        image = np.zeros((frame.height, frame.width, 3), np.uint8)
        for a, b in zip(ei, ej, strict=True):
            if floor_of[a] == k and floor_of[b] == k:
                cv2.line(image, tuple(map(int, centres[a])), tuple(map(int, centres[b])), WALKABLE_COLOR, width)
        for i in np.flatnonzero(inc & (floor_of == k)):
            cv2.circle(image, tuple(map(int, centres[i])), radius, WALKABLE_COLOR, -1)
        images[k] = image
    return frame, floors, node2pix, images


def build_schematic_maps(connectivity_dir: str | os.PathLike, out_dir: str | os.PathLike, mpp: float = DEFAULT_MPP,
                         scans: list[str] | None = None) -> list[str]:
    """Write schematic maps of every scan of a connectivity folder in LED layout; returns the scans done."""
    scans = list_scans(connectivity_dir) if scans is None else scans
    if not scans:
        raise VpnavError(f"no *_connectivity.json files in {connectivity_dir}")
    entries = {}
    for scan in tqdm(scans, desc="schematic maps", unit="scan", disable=None):
        frame, floors, node2pix, images = schematic_maps(load_graph(connectivity_dir, scan), mpp)
        for k, image in images.items():
            write_floor_image(out_dir, scan, k, image)
        entries[scan] = (frame, floors, node2pix)
    merge_all_entries(Path(out_dir), entries)
    return scans
