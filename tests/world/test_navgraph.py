"""Navigation graphs built by ray casting, checked with an independent (numpy, not Embree) ray/triangle test."""

import re

import numpy as np
import pytest
from scenes_for_tests import (
    HOLE_X,
    HOLE_Y,
    STAIR_Y,
    UPPER_Z,
    WALL,
    Box,
    grid_house_scene,
    ray_parameters,
    scene_from_boxes,
    segment_hits,
    two_rooms_scene,
    two_storey_scene,
)

from vpnav.errors import VpnavError
from vpnav.world.graph import load_graph, save_graph
from vpnav.world.navgraph import build_navgraph, floor_of_viewpoints
from vpnav.world.scene import LABEL_ID, Floor, Scene

CLEARANCE, CAMERA_HEIGHT = 0.3, 1.5
WALKABLE = [LABEL_ID["floor"], LABEL_ID["stairs"]]
SCENES = {
    "tworooms": two_rooms_scene,
    "tworooms_raw": lambda: two_rooms_scene(labelled=False),
    "twostorey": two_storey_scene,
    "twostorey_raw": lambda: two_storey_scene(labelled=False),
}


@pytest.fixture(scope="module", params=sorted(SCENES))
def built(request) -> tuple[Scene, Scene, object]:
    """(scene, its labelled twin, graph); the twin tells the tests which faces are obstacles."""
    scene = SCENES[request.param]()
    labelled = SCENES[request.param.removesuffix("_raw")]()
    return scene, labelled, build_navgraph(scene, seed=3)


def triangles(scene: Scene) -> np.ndarray:
    return np.asarray(scene.vertices)[np.asarray(scene.faces)]


def edges(graph) -> np.ndarray:
    return np.argwhere(np.triu(graph.edge_mask))


def surfaces(graph) -> np.ndarray:
    return graph.positions - np.column_stack([np.zeros((len(graph), 2)), graph.heights])


def test_connected_undirected_and_ids(built):
    _, _, graph = built
    assert graph.num_components() == 1
    assert (graph.adjacency == graph.adjacency.T).all() and not graph.adjacency.diagonal().any()
    assert (graph.visible == graph.visible.T).all() and (graph.visible >= graph.adjacency).all()
    assert all(re.fullmatch(r"[0-9a-f]{32}", v) for v in graph.ids) and len(set(graph.ids)) == len(graph)
    np.testing.assert_allclose(graph.heights, CAMERA_HEIGHT)


def test_edges_unobstructed_independently(built):
    scene, _, graph = built
    tri = triangles(scene)
    ij = edges(graph)
    floor = surfaces(graph)
    assert len(ij) >= len(graph) - 1
    assert not segment_hits(tri, graph.positions[ij[:, 0]], graph.positions[ij[:, 1]]).any()
    low = [0.0, 0.0, 0.5]
    assert not segment_hits(tri, floor[ij[:, 0]] + low, floor[ij[:, 1]] + low).any()
    assert (np.linalg.norm(graph.positions[ij[:, 0]] - graph.positions[ij[:, 1]], axis=1) <= 3.5 + 1e-9).all()


def test_visible_pairs_have_line_of_sight(built):
    scene, _, graph = built
    ij = np.argwhere(np.triu(graph.visible, 1))
    assert not segment_hits(triangles(scene), graph.positions[ij[:, 0]], graph.positions[ij[:, 1]]).any()


def test_spacing(built):
    _, _, graph = built
    d = np.linalg.norm(graph.positions[:, None] - graph.positions[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = d.min(1)
    assert nearest.min() >= 1.3 and nearest.max() <= 2.8


def test_camera_above_walkable_floor(built):
    scene, labelled, graph = built
    tri = triangles(scene)
    t = ray_parameters(tri, graph.positions, np.tile([0.0, 0.0, -1.0], (len(graph), 1)))
    np.testing.assert_allclose(t, CAMERA_HEIGHT, atol=2e-3)
    # never on furniture: every walking surface is a floor or a step of the flight
    heights = surfaces(graph)[:, 2]
    step_tops = np.round(heights / 0.2) * 0.2
    assert np.allclose(heights, step_tops, atol=2e-3)
    on_flight = (heights > 1e-3) & (heights < UPPER_Z - 1e-3)
    if on_flight.any():
        xy = graph.positions[on_flight, :2]
        assert ((xy[:, 0] >= HOLE_X[0]) & (xy[:, 0] <= HOLE_X[1]) & (xy[:, 1] <= STAIR_Y[1])).all()


def test_clearance_from_obstacles(built):
    """No obstacle face (anything but floor and stairs) within 0.3 m horizontally of a viewpoint's body."""
    _, labelled, graph = built
    obstacle = triangles(labelled)[~np.isin(labelled.face_category, WALKABLE)]
    lo, hi = obstacle.min(1), obstacle.max(1)
    angles = np.linspace(0, 2 * np.pi, 64, endpoint=False)
    fan = np.column_stack([np.sin(angles), np.cos(angles), np.zeros(64)]) * (CLEARANCE - 0.01)
    for floor in surfaces(graph):
        band = floor[2] + np.array([0.1, CAMERA_HEIGHT])
        near = ((lo[:, :2] <= floor[:2] + CLEARANCE).all(1) & (hi[:, :2] >= floor[:2] - CLEARANCE).all(1)
                & (lo[:, 2] <= band[1]) & (hi[:, 2] >= band[0]))
        if not near.any():
            continue
        origins = floor + np.column_stack([np.zeros((15, 2)), np.linspace(*band, 15)])
        t = ray_parameters(obstacle[near], np.repeat(origins, len(fan), 0), np.tile(fan, (len(origins), 1)))
        assert (t > 1.0).all(), f"obstacle within {CLEARANCE} m of the viewpoint on {floor}"


def test_stairs_join_the_floors_and_no_edge_crosses_the_hole():
    for scene in (two_storey_scene(), two_storey_scene(labelled=False)):
        graph = build_navgraph(scene, seed=1)
        floor = floor_of_viewpoints(graph, scene)
        assert set(floor.tolist()) == {0, 1}
        ij = edges(graph)
        cross = ij[floor[ij[:, 0]] != floor[ij[:, 1]]]
        assert len(cross)
        ends = graph.positions[cross.reshape(-1)].reshape(-1, 2, 3)
        surface_z = ends[..., 2] - CAMERA_HEIGHT
        assert ((surface_z > 1e-3) & (surface_z < UPPER_Z - 1e-3)).any(1).all(), "cross-floor edges use the flight"
        upstairs = ij[(surfaces(graph)[ij, 2] > UPPER_Z - 1e-3).all(1)]
        t = np.linspace(0, 1, 101)[None, :, None]
        a, b = graph.positions[upstairs[:, 0], None, :2], graph.positions[upstairs[:, 1], None, :2]
        xy = a + t * (b - a)
        over_hole = ((xy[..., 0] > HOLE_X[0]) & (xy[..., 0] < HOLE_X[1])
                     & (xy[..., 1] > HOLE_Y[0]) & (xy[..., 1] < HOLE_Y[1]))
        assert not over_hole.any()


def test_every_room_of_a_two_storey_grid_house_is_reached():
    """16 rooms a storey joined by 1 m doors: the single component holds viewpoints in every room."""
    scene = grid_house_scene(size=20.0, rooms=4, storeys=2)
    graph = build_navgraph(scene, seed=0)
    assert graph.num_components() == 1
    floor = floor_of_viewpoints(graph, scene)
    cell = np.floor(graph.positions[:, :2] / 5.0).astype(int)
    rooms = {(int(f), int(i), int(j)) for f, (i, j) in zip(floor, cell, strict=True)}
    double_room = {(f, 1, 0) for f in (0, 1)}  # the stair room spans cells (0, 0) and (1, 0)
    expected = {(f, i, j) for f in (0, 1) for i in range(4) for j in range(4)}
    assert expected - double_room <= rooms
    ij = edges(graph)
    assert not segment_hits(triangles(scene), graph.positions[ij[:, 0]], graph.positions[ij[:, 1]]).any()


def test_floor_of_viewpoints_follows_the_walking_surface():
    scene = two_storey_scene()
    graph = build_navgraph(scene, seed=0)
    floor = floor_of_viewpoints(graph, scene)
    z = surfaces(graph)[:, 2]
    assert (floor[z < 1e-3] == 0).all() and (floor[z > UPPER_Z - 1e-3] == 1).all()
    assert (np.diff(floor) >= 0).all(), "viewpoints are ordered by floor"


def test_deterministic_by_seed():
    scene = two_storey_scene()
    a, b, c = build_navgraph(scene, seed=5), build_navgraph(scene, seed=5), build_navgraph(scene, seed=6)
    assert a.ids == b.ids
    np.testing.assert_array_equal(a.positions, b.positions)
    np.testing.assert_array_equal(a.adjacency, b.adjacency)
    np.testing.assert_array_equal(a.visible, b.visible)
    assert a.ids != c.ids and (len(a) != len(c) or not np.allclose(a.positions, c.positions))


def test_mp3d_round_trip(tmp_path):
    graph = build_navgraph(two_storey_scene(), seed=2)
    save_graph(graph, tmp_path)
    back = load_graph(tmp_path, graph.scan)
    assert back.ids == graph.ids
    np.testing.assert_allclose(back.positions, graph.positions)
    np.testing.assert_allclose(back.heights, graph.heights)
    np.testing.assert_array_equal(back.adjacency, graph.adjacency)
    np.testing.assert_array_equal(back.visible, graph.visible)
    np.testing.assert_array_equal(back.included, graph.included)


def test_unreachable_floor_is_an_error():
    """Two storeys without stairs: the upper floor cannot join the graph, so the scan is rejected."""
    boxes: list[Box] = [((0, 0, -0.2), (6, 6, 0), "floor"), ((0, 0, 2.8), (6, 6, 3.0), "floor"),
                        ((0, 0, 5.8), (6, 6, 6.0), "ceiling")]
    boxes += [((0, 0, 0), (6, WALL, 5.8), "wall"), ((0, 6 - WALL, 0), (6, 6, 5.8), "wall"),
              ((0, 0, 0), (WALL, 6, 5.8), "wall"), ((6 - WALL, 0, 0), (6, 6, 5.8), "wall")]
    scene = scene_from_boxes("nostairs", boxes, [Floor(0, 0.0, 2.0), Floor(1, 3.0, 5.0)])
    with pytest.raises(VpnavError, match=r"nostairs.*floor [01] has no viewpoint"):
        build_navgraph(scene)


def test_bad_parameters():
    scene = two_rooms_scene()
    for kwargs in ({"spacing": 0.0}, {"clearance": -0.1}, {"camera_height": float("nan")}, {"max_edge": -1.0}):
        with pytest.raises(VpnavError, match="tworooms"):
            build_navgraph(scene, **kwargs)


def test_generated_houses():
    house = pytest.importorskip("vpnav.world.house", reason="procedural houses not available")
    for seed, style in ((0, "mp3d"), (1, "hm3d")):
        scene = house.generate_house(seed, style=style)
        graph = build_navgraph(scene, seed=seed)
        floor = floor_of_viewpoints(graph, scene)
        assert graph.num_components() == 1
        assert set(floor.tolist()) == {f.index for f in scene.floors}
        if len(scene.floors) > 1:
            ij = edges(graph)
            assert (floor[ij[:, 0]] != floor[ij[:, 1]]).any()
        tri = triangles(scene)
        ij = edges(graph)
        assert not segment_hits(tri, graph.positions[ij[:, 0]], graph.positions[ij[:, 1]]).any()
        t = ray_parameters(tri, graph.positions, np.tile([0.0, 0.0, -1.0], (len(graph), 1)))
        np.testing.assert_allclose(t, CAMERA_HEIGHT, atol=2e-3)
