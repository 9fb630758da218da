"""Top-view floor maps of a two-storey box house with a ramp up a stairwell strip."""

import numpy as np
import pytest

from vpnav.data.maps import MapStore, write_all_entries
from vpnav.errors import VpnavError
from vpnav.render.raycast import Renderer
from vpnav.render.topview import node2pix_for, render_floor_maps, scene_frame, write_scene_maps
from vpnav.world.graph import NavGraph
from vpnav.world.house import generate_house
from vpnav.world.navgraph import build_navgraph
from vpnav.world.scene import LABEL_ID, Floor, Scene

GROUND, UPPER, WHITE, GREY, RAMP = (150, 100, 50), (60, 120, 160), (250, 250, 250), (128, 128, 128), (40, 200, 40)
MPP = 0.1


def quad(corners, color, label):
    return [corners[:3], [corners[0], corners[2], corners[3]]], [color] * 2, [LABEL_ID[label]] * 2


def two_storey_house(with_graph: bool = True) -> Scene:
    """Footprint [0, 6] x [0, 4]; ground floor z = 0; upper slab z = 3 over x < 4; the strip x > 4 holds a
    ramp rising from (y = 0, z = 0) to (y = 4, z = 3); white ceilings under the slab and at z = 6."""
    parts = [
        quad([[0, 0, 0], [6, 0, 0], [6, 4, 0], [0, 4, 0]], GROUND, "floor"),
        quad([[0, 0, 2.9], [4, 0, 2.9], [4, 4, 2.9], [0, 4, 2.9]], WHITE, "ceiling"),
        quad([[0, 0, 3], [4, 0, 3], [4, 4, 3], [0, 4, 3]], UPPER, "floor"),
        quad([[4, 0, 0], [6, 0, 0], [6, 4, 3], [4, 4, 3]], RAMP, "stairs"),
        quad([[0, 0, 6], [6, 0, 6], [6, 4, 6], [0, 4, 6]], WHITE, "ceiling"),
        quad([[0, 0, 0], [6, 0, 0], [6, 0, 6], [0, 0, 6]], GREY, "wall"),
        quad([[0, 4, 0], [6, 4, 0], [6, 4, 6], [0, 4, 6]], GREY, "wall"),
    ]
    tris = np.array([t for p in parts for t in p[0]], float)
    colors = np.array([c for p in parts for c in p[1]], np.uint8)
    labels = np.array([lab for p in parts for lab in p[2]], np.int16)
    vertices = tris.reshape(-1, 3)
    faces = np.arange(len(vertices)).reshape(-1, 3)
    graph = None
    if with_graph:
        positions = [[1, 1, 1.5], [2, 3, 1.5], [5, 2, 3.0], [1, 1, 4.5], [3, 3, 4.5]]
        n = len(positions)
        graph = NavGraph("house", [f"vp{i}" for i in range(n)], positions, np.full(n, 1.5), np.eye(n, k=1, dtype=bool))
    return Scene("house", vertices, faces, colors, labels, np.zeros(len(faces), np.int16),
                 [Floor(0, 0.0, 2.5), Floor(1, 3.0, 5.5)], graph)


@pytest.fixture(scope="module")
def maps():
    return render_floor_maps(two_storey_house(), mpp=MPP, margin=1.0)


def pixel_at(frame, image, x, y):
    u, v = np.floor(frame.to_pixels(np.array([x, y]))).astype(int)
    return image[v, u].astype(int)


def is_tint_of(pixel, color):
    """Same hue: the pixel is a darkened copy of the colour (within rounding)."""
    scale = pixel.max() / max(color)
    return pixel.max() > 0 and np.abs(pixel - np.asarray(color) * scale).max() <= 2


def test_frame_covers_the_house_plus_margin(maps):
    frame, images = maps
    assert (frame.x_min, frame.y_max, frame.width, frame.height) == (-1.0, 5.0, 80, 60)
    assert len(images) == 2 and all(im.shape == (60, 80, 3) and im.dtype == np.uint8 for im in images)


def test_outside_the_house_is_black(maps):
    frame, images = maps
    for image in images:
        assert (image[:8] == 0).all() and (image[:, :8] == 0).all() and (image[-8:] == 0).all()


def test_ground_floor_clips_the_ceiling_and_the_storey_above(maps):
    frame, images = maps
    assert is_tint_of(pixel_at(frame, images[0], 1, 1), GROUND)
    assert is_tint_of(pixel_at(frame, images[1], 1, 1), UPPER)
    # Without the clip the ground floor would see the white upper ceiling.
    unclipped = two_storey_house()
    unclipped.floors = [Floor(0, 0.0, 10.0)]
    frame_u, (image_u,) = render_floor_maps(unclipped, mpp=MPP)
    assert is_tint_of(pixel_at(frame_u, image_u, 1, 1), WHITE)


def test_descending_stairs_darken(maps):
    frame, images = maps
    high, low = pixel_at(frame, images[1], 5, 3.8), pixel_at(frame, images[1], 5, 0.2)
    assert is_tint_of(high, RAMP) and is_tint_of(low, RAMP)
    assert high[1] > low[1] > 0


def test_maps_are_deterministic(maps):
    _, again = render_floor_maps(two_storey_house(), mpp=MPP, margin=1.0)
    for a, b in zip(maps[1], again, strict=True):
        np.testing.assert_array_equal(a, b)


def assert_viewpoints_on_walkable_floor(scene: Scene, root, frame, floors, node2pix) -> None:
    """Each viewpoint's pixel is drawn (non-black) on its floor's map, and the face seen there is floor or stairs."""
    write_all_entries(root, {scene.scan: (frame, floors, node2pix)})
    store = MapStore(root)[scene.scan]
    assert store.frame == frame
    renderer = Renderer(scene)
    walkable = {LABEL_ID["floor"], LABEL_ID["stairs"]}
    for vp, ((u, v), z, floor) in node2pix.items():
        assert z == scene.graph.positions[scene.graph.idx(vp), 2]
        assert store.floor_image(floor)[v, u].any(), vp
        x, y = frame.to_world(np.array([u + 0.5, v + 0.5]))
        origin = np.array([[x, y, scene.floors[floor].z_ceiling]], np.float32)
        face, _, _ = renderer.cast(origin, np.array([[0, 0, -1]], np.float32))
        assert scene.face_category[face[0]] in walkable, vp


def test_viewpoints_sit_on_walkable_floor_of_their_map(tmp_path):
    scene = two_storey_house()
    frame, floors, node2pix = write_scene_maps(scene, tmp_path, mpp=MPP)
    assert [f["index"] for f in floors] == [0, 1] and floors[1] == {"index": 1, "z_floor": 3.0, "z_ceiling": 5.5}
    assert {vp: entry[2] for vp, entry in node2pix.items()} == {"vp0": 0, "vp1": 0, "vp2": 0, "vp3": 1, "vp4": 1}
    assert_viewpoints_on_walkable_floor(scene, tmp_path, frame, floors, node2pix)


def test_generated_house_viewpoints_sit_on_walkable_floor(tmp_path):
    scene = generate_house(1)
    scene.graph = build_navgraph(scene, seed=1)
    frame, floors, node2pix = write_scene_maps(scene, tmp_path)
    assert len(floors) == len(scene.floors) and set(node2pix) == set(scene.graph.ids)
    assert_viewpoints_on_walkable_floor(scene, tmp_path, frame, floors, node2pix)


def test_node2pix_uses_the_pixel_holding_the_viewpoint():
    scene = two_storey_house()
    frame = scene_frame(scene, mpp=MPP)
    n2p = node2pix_for(scene.graph, frame, np.zeros(len(scene.graph), int))
    assert n2p["vp0"] == [[20, 40], 1.5, 0]  # x = 1 -> u = (1 + 1) / 0.1; y = 1 -> v = (5 - 1) / 0.1


def test_scene_without_graph_is_refused(tmp_path):
    with pytest.raises(VpnavError, match="no navigation graph"):
        write_scene_maps(two_storey_house(with_graph=False), tmp_path)
