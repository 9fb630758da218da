"""The waypoint truth on a hand-built scene (free distances, graph neighbours behind walls, open peaks, heatmaps),
the scores and the depth baseline."""

from __future__ import annotations

import numpy as np
import pytest

from tests.env.box_scenes import RISE, TREAD, box_scene
from tests.eval.waypoint_world import build_world, t_room_graph
from vpnav.env.continuous import ContinuousEnv, SceneWorld
from vpnav.env.occupancy import load_occupancy
from vpnav.eval.waypoints import (
    SampleSpec,
    TrueWaypoints,
    WaypointSamples,
    choose_targets,
    grid_free_distance,
    load_samples,
    relative_polar,
    score_by_kind,
    score_waypoints,
    target_heatmaps,
    waypoint_table,
)
from vpnav.models.waypoints import BIN_DISTANCES, GeometricWaypoints, WaypointConfig, angle_bin, depth_free_distance
from vpnav.world.meshio import save_scene


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("wp_world"))


def test_free_distance_stops_at_the_walls_with_the_body_radius(world):
    occupancy = SceneWorld(world).occupancy("room_a")
    here = np.array([[2.0, 1.5, 0.0]])
    free = grid_free_distance(occupancy, here, np.zeros(1))[0]  # facing +y
    ahead, back = free[angle_bin(0.0)], free[angle_bin(np.pi)]
    assert 3.0 - 1.5 - 0.1 - 0.05 <= ahead <= 3.0 - 1.5 - 0.1  # the wall at y = 3, less the radius (a cell)
    assert 1.5 - 0.1 - 0.05 <= back <= 1.5 - 0.1
    right = free[angle_bin(np.pi / 2)]
    assert 4.0 - 0.1 <= right <= 4.0  # the open side ends at the floor's edge (x = 6, no wall: no radius)
    # Through the door (60 degrees right of +y from (2, 1.5): past the wall at x = 4.6, then to x = 6): far.
    assert free[angle_bin(np.radians(60.0))] > 4.0


def test_targets_drop_neighbours_behind_walls_and_add_open_peaks(world):
    occupancy = SceneWorld(world).occupancy("room_a")
    graph = t_room_graph("room_a")
    here = np.array([2.0, 1.5, 0.0])
    free = grid_free_distance(occupancy, here[None], np.zeros(1))[0]
    floor = graph.positions - [0, 0, 1.5]
    neighbours = relative_polar(here, 0.0, floor[1:])
    assert np.allclose(neighbours[:, 1], [3.0, 2.0, np.hypot(3.0, 2.5)])
    targets = choose_targets(neighbours[[1]], free)  # the reachable neighbour (4, 1.5), then open peaks
    assert np.allclose(targets[0], [np.pi / 2, 2.0])
    assert len(targets) > 1 and np.all(targets[1:, 1] <= 3.0)
    gaps = np.abs(np.angle(np.exp(1j * (targets[:, None, 0] - targets[None, :, 0]))))
    assert np.all(gaps[~np.eye(len(targets), dtype=bool)] >= np.radians(30.0) - 1e-9)
    heat = target_heatmaps(targets[None], free[None])[0]
    assert heat[angle_bin(np.pi / 2), 7] == pytest.approx(1.0)  # 2.0 m is distance bin 7
    # Behind the wall ahead (1.4 m free) every cell beyond it is zero.
    assert np.all(heat[angle_bin(0.0), BIN_DISTANCES > 1.4 + 0.125] == 0)


def test_samples_are_deterministic_and_neighbours_behind_walls_are_left_out(world, tmp_path):
    spec = SampleSpec("train", 6, 4 / 6, seed=1, render_size=32)  # the 4 viewpoints and 2 random nodes
    model = WaypointConfig(view_size=16)
    first = load_samples(world, spec, model, tmp_path)
    again = load_samples(world, spec, model)  # made afresh, not read from the cache
    cached = load_samples(world, spec, model, tmp_path)
    for name in ("positions", "headings", "free", "targets", "inputs"):
        assert np.array_equal(getattr(first, name), getattr(again, name), equal_nan=True)
        assert np.array_equal(getattr(first, name), getattr(cached, name), equal_nan=True)
    assert first.at_viewpoint.tolist() == [True] * 4 + [False] * 2 and first.inputs.shape == (6, 12, 1, 16, 16)
    viewpoint = int(np.flatnonzero(np.linalg.norm(first.positions[:, :2] - [2.0, 1.5], axis=1) < 0.05)[0])
    # Of its three neighbours only (4, 1.5) is within 3 m and in a straight line.
    assert np.allclose(first.valid_neighbours(viewpoint)[:, 1], [2.0], atol=0.05)
    assert all(len(first.valid_neighbours(i)) == 0 for i in (4, 5))


def test_scores_and_the_depth_baseline_on_the_room(world):
    occupancy = SceneWorld(world).occupancy("room_a")
    env = ContinuousEnv(SceneWorld(world), observe=False, view_size=64)
    here = np.array([[2.0, 1.5, 0.0]])
    _, depth = env.panoramas("room_a", here, np.zeros(1))
    grid = grid_free_distance(occupancy, here, np.zeros(1))[0]
    seen = depth_free_distance(depth)[0]
    assert np.median(np.abs(np.minimum(seen, 5.0) - grid)) < 0.1
    samples = WaypointSamples(np.array(["room_a"]), here, np.zeros(1), np.array([True]), grid[None],
                              np.array([[[np.pi / 2, 2.0], [0.0, 1.0]] + [[np.nan, np.nan]] * 3]),
                              np.array([[[np.pi / 2, 2.0]]]), np.zeros((1, 12, 1, 16, 16), np.float16))
    scores = score_waypoints([np.array([[np.pi / 2, 2.3], [np.pi, 1.0]])], samples)
    assert scores == {"precision": 50.0, "recall": 50.0, "coverage": 100.0, "waypoints": 2.0, "targets": 2.0,
                      "neighbours": 1.0, "samples": 1.0}
    assert len(GeometricWaypoints().predict_waypoints(None, depth)[0]) >= 1


def test_scores_by_kind_keep_viewpoints_and_free_space_apart(world):
    spec = SampleSpec("train", 6, 4 / 6, seed=1, render_size=32)  # the 4 viewpoints and 2 random nodes
    samples = load_samples(world, spec, WaypointConfig(view_size=16))
    truth = TrueWaypoints.sample_waypoints(samples)
    # Away from viewpoints the targets are the free-space rule itself: the truth finds every one of them.
    assert all(np.allclose(truth[i], samples.valid_targets(i), atol=1e-5) for i in (4, 5))
    nothing = [np.zeros((0, 2))] * 4 + truth[4:]
    scores = score_by_kind(nothing, samples)
    assert scores["free_space"]["recall"] == 100.0 and scores["free_space"]["samples"] == 2.0
    assert scores["viewpoints"]["recall"] == 0.0 and scores["viewpoints"]["waypoints"] == 0.0
    found = sum(len(samples.valid_targets(i)) for i in (4, 5))
    total = sum(len(samples.valid_targets(i)) for i in range(6))
    assert scores["all"]["recall"] == pytest.approx(100.0 * found / total)
    table = waypoint_table({"truth": scores})
    assert len(table) == 2 + 3 and "| truth | away from viewpoints (free-space targets) (2) | " in table[3]
    assert table[3].split(" | ")[4] == "-"  # no graph neighbours away from the viewpoints: no coverage


def test_the_depth_baseline_reads_a_flight_of_stairs_as_open_and_a_bed_as_an_obstacle(tmp_path):
    # A flight of 16 steps on x 0..1 climbing +y from y = 2 between walls, a bed 0.5 m high on x 2..3, y 1.6..3.6.
    steps = [((0, 2 + (k - 1) * TREAD, 0), (1, 2 + k * TREAD, k * RISE), "stairs") for k in range(1, 17)]
    walls = [((-0.2, -0.2, 0), (0, 10, 5), "wall"), ((4, -0.2, 0), (4.2, 10, 5), "wall"),
             ((0, -0.2, 0), (4, 0, 5), "wall"), ((0, 10, 0), (4, 10.2, 5), "wall"), ((1, 2, 0), (1.2, 10, 5), "wall")]
    scene = box_scene([((0, 0, -0.2), (4, 10, 0), "floor"), ((0, 6.8, 2.6), (4, 10, 2.8), "floor"),
                       ((2, 1.6, 0), (3, 3.6, 0.5), "bed"), *steps, *walls], floors=(0.0, 2.8), scan="flight")
    save_scene(scene, tmp_path / "scenes")
    load_occupancy(tmp_path, scene.scan)
    env = ContinuousEnv(SceneWorld(tmp_path), observe=False, view_size=64)
    places = np.array([[0.5, 1.0, 0.0], [0.5, 3.0, 4 * RISE], [2.5, 1.0, 0.0]])  # the foot, mid-flight, the bed
    _, depth = env.panoramas("flight", places, np.zeros(3))  # all facing +y
    ahead = depth_free_distance(depth)[:, angle_bin(0.0)]
    assert ahead[0] >= 3.0 and ahead[1] >= 3.0  # up the flight: a floor (the old planar rule read 1.2 and 0.7)
    assert ahead[2] < 1.0  # the bed's top is no flight
    waypoints = GeometricWaypoints().predict_waypoints(None, depth[:1])[0]
    assert np.any((np.abs(waypoints[:, 0]) < np.radians(10)) & (waypoints[:, 1] >= 2.5))  # a waypoint up the stairs
