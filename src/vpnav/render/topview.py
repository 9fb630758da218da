"""Top-view floor maps: one orthographic picture per floor, cast straight down from that floor's clip plane.

Every floor of a scan shares one MapFrame (vpnav.world.mapframe). A pixel's ray starts at the floor's
z_ceiling and takes the colour of the first face below, shaded by height above the floor and by slope; rays
that hit nothing stay black. Deterministic; the shading in full: docs/architecture.md, "Top-view maps".
"""

from __future__ import annotations

import os

import numpy as np

from vpnav.errors import VpnavError
from vpnav.render.raycast import Renderer
from vpnav.world.graph import NavGraph
from vpnav.world.mapframe import MapFrame, write_floor_image
from vpnav.world.navgraph import floor_of_viewpoints
from vpnav.world.scene import Floor, Scene

CLIP_OFFSET = 1e-3  # rays start this far below z_ceiling, so a face lying exactly on the clip plane is clipped
# Brightness against height above the floor, in metres (piecewise linear, clamped at both ends).
HEIGHT_KNOTS = np.array([-2.5, -0.5, 0.0, 2.5])
HEIGHT_GAIN = np.array([0.3, 0.6, 0.75, 1.0])
FLAT_WEIGHT = 0.6  # gain = (1 - FLAT_WEIGHT) + FLAT_WEIGHT * |normal z|


def _floor_map(renderer: Renderer, frame: MapFrame, floor: Floor) -> np.ndarray:
    """(H, W, 3) uint8 top view of one floor, one Embree call."""
    u = np.arange(frame.width) + 0.5
    v = np.arange(frame.height) + 0.5
    uu, vv = np.meshgrid(u, v)
    xy = frame.to_world(np.stack([uu, vv], -1).reshape(-1, 2))
    top = min(floor.z_ceiling, renderer.bounds[1, 2] + 1.0) - CLIP_OFFSET
    origins = np.column_stack([xy, np.full(len(xy), top)]).astype(np.float32)
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0], np.float32), origins.shape)
    face, t, n_dot_d = renderer.cast(origins, down)
    height = (top - t) - floor.z_floor
    gain = np.interp(height, HEIGHT_KNOTS, HEIGHT_GAIN).astype(np.float32)
    gain *= (1.0 - FLAT_WEIGHT) + FLAT_WEIGHT * np.abs(n_dot_d)
    rgb = np.take(renderer.face_colors, face, axis=0) * gain[:, None]
    return rgb.astype(np.uint8).reshape(frame.height, frame.width, 3)


def scene_frame(scene: Scene, mpp: float = 0.05, margin: float = 1.0) -> MapFrame:
    """The MapFrame shared by all floors of a scene: the mesh's xy bounds plus `margin` metres."""
    bounds = scene.bounds
    return MapFrame.around(bounds[0, :2], bounds[1, :2], mpp, margin)


def render_floor_maps(scene: Scene, mpp: float = 0.05, margin: float = 1.0,
                      renderer: Renderer | None = None) -> tuple[MapFrame, list[np.ndarray]]:
    """One (H, W, 3) uint8 top view per floor of the scene (in scene.floors order), all in one MapFrame."""
    renderer = renderer or Renderer(scene)
    frame = scene_frame(scene, mpp, margin)
    return frame, [_floor_map(renderer, frame, floor) for floor in scene.floors]


def node2pix_for(graph: NavGraph, frame: MapFrame, floor_index: np.ndarray) -> dict[str, list]:
    """LED's node2pix entries of a scan: {viewpoint: [[u, v], z, floor]}, u, v the integer pixel holding it."""
    pixels = np.floor(frame.to_pixels(graph.positions[:, :2])).astype(int)
    return {
        vp: [[int(pixels[i, 0]), int(pixels[i, 1])], float(graph.positions[i, 2]), int(floor_index[i])]
        for i, vp in enumerate(graph.ids)
    }


def write_scene_maps(scene: Scene, root: str | os.PathLike, mpp: float = 0.05,
                     renderer: Renderer | None = None) -> tuple[MapFrame, list[dict], dict[str, list]]:
    """Write floor_{k}/{scan}_{k}.png for every floor; return (frame, floors, node2pix) for meta.json and
    allScans_Node2pix.json (see data.maps.write_all_entries). The scene must carry its graph."""
    if scene.graph is None:
        raise VpnavError(f"scene {scene.scan} has no navigation graph to place on its maps")
    frame, images = render_floor_maps(scene, mpp, renderer=renderer)
    for floor, image in zip(scene.floors, images, strict=True):
        write_floor_image(root, scene.scan, floor.index, image)
    floors = [{"index": f.index, "z_floor": f.z_floor, "z_ceiling": f.z_ceiling} for f in scene.floors]
    node2pix = node2pix_for(scene.graph, frame, floor_of_viewpoints(scene.graph, scene))
    return frame, floors, node2pix
