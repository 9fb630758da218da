"""The occupancy grid: walkability against known geometry, geodesic distances against analytic values, stairs,
the cache on disk."""

from __future__ import annotations

import numpy as np
import pytest

from tests.env.box_scenes import RISE, l_corridor, taut_length, two_storeys, wall_room
from vpnav.env.occupancy import AgentShape, Occupancy, build_occupancy, load_occupancy, occupancy_path
from vpnav.errors import VpnavError
from vpnav.world.meshio import save_scene


@pytest.fixture(scope="module")
def corridor() -> Occupancy:
    return build_occupancy(l_corridor())


def test_walkable_cells_keep_the_body_clear_of_walls(corridor):
    xy = corridor.node_xy
    # Nothing inside the block or within the radius of its faces; the corridor's middle is walkable.
    inside = (xy[:, 0] < 5 + 0.1) & (xy[:, 1] > 1 - 0.1)
    assert not inside.any()
    assert corridor.locate(np.array([[2.5, 0.5, 0.0], [5.5, 4.0, 0.0]])).min() >= 0
    assert corridor.locate(np.array([[2.5, 3.0, 0.0]]))[0] == -1  # under the block
    assert np.allclose(corridor.node_z, 0.0)


def test_geodesic_distance_in_an_l_corridor_matches_the_analytic_length(corridor):
    start, goal = np.array([0.5, 0.5, 0.0]), np.array([5.5, 5.5, 0.0])
    # The body's centre keeps the radius plus half a cell from the corner (5, 1).
    clearance = corridor.agent.radius + 0.5 * corridor.resolution
    exact = taut_length(start[:2], goal[:2], np.array([5.0, 1.0]), clearance)
    field = corridor.distance_field(goal)
    d = float(field(start[None])[0])
    # The grid's 16 directions add at most 2.7 %, and the points fall in cells of 5 cm.
    assert exact - 0.05 <= d <= exact * 1.027 + 0.05
    # Along one arm the distance is the straight length (up to the cells the points fall in).
    arm = corridor.distance_field(np.array([4.5, 0.5, 0.0]))
    assert abs(float(arm(start[None])[0]) - 4.0) <= 0.05


def test_a_growing_field_reads_as_the_whole_one_beyond_its_first_limit(corridor):
    goal, start = np.array([5.5, 5.5, 0.0]), np.array([0.5, 0.5, 0.0])
    whole = corridor.distance_field(goal)
    field = corridor.distance_field(goal, limit=2.0, grow=True)
    near = np.array([[5.5, 4.5, 0.0], [5.2, 5.0, 0.0]])
    np.testing.assert_array_equal(field(near), whole(near))
    assert field.pending == 2.0 and not np.isfinite(field.distances).all()  # the near reads needed no more
    np.testing.assert_array_equal(field.path_from(start), whole.path_from(start))  # a far read completes it
    assert np.isinf(field.pending)
    np.testing.assert_array_equal(field.distances, whole.distances)
    limited = corridor.distance_field(goal, limit=2.0)  # without grow, the limit stays
    assert np.isinf(limited(start[None])[0])


def test_a_growing_field_reads_places_no_walk_reaches_without_completing_itself():
    room = build_occupancy(wall_room())  # two halves: the wall parts x < 2 from x > 2.2
    goal = np.array([1.0, 2.0, 0.0])
    whole, field = room.distance_field(goal), room.distance_field(goal, limit=0.5, grow=True)
    beyond = np.array([[3.0, 2.0, 0.0], [2.1, 2.0, 0.0]])  # the other half, and the wall itself (off the grid)
    assert np.isinf(field(beyond)).all() and np.isinf(whole(beyond)).all()
    assert field.pending == 0.5  # both are unreachable in the whole field too: no search beyond the limit
    far = np.array([[0.3, 0.3, 0.0]])
    np.testing.assert_array_equal(field(far), whole(far))
    assert np.isinf(field.pending)


def test_grid_distances_in_the_open_stay_within_three_percent_in_every_direction():
    occupancy = build_occupancy(wall_room())
    start = np.array([0.3, 0.3, 0.0])
    field = occupancy.distance_field(start)
    for angle in np.radians([0.0, 10.0, 13.3, 26.6, 35.0, 45.0]):
        end = start + 1.4 * np.array([np.cos(angle), np.sin(angle), 0.0])
        straight = float(np.linalg.norm(end - start))
        assert straight - 0.05 <= float(field(end[None])[0]) <= straight * 1.03 + 0.05


def test_a_wall_separates_and_unreachable_points_are_infinite():
    occupancy = build_occupancy(wall_room())
    field = occupancy.distance_field(np.array([1.0, 2.0, 0.0]))
    assert np.isinf(field(np.array([[3.0, 2.0, 0.0]]))[0])
    assert np.isinf(field(np.array([[9.0, 9.0, 0.0]]))[0])  # off the grid
    with pytest.raises(VpnavError, match="not on the walkable area"):
        occupancy.distance_field(np.array([2.1, 5.0, 0.0]))  # beyond the end of the wall, off the floor


def test_stairs_join_the_floors_and_solid_steps_hide_the_floor_under_them():
    occupancy = build_occupancy(two_storeys())
    assert occupancy.locate(np.array([[0.5, 4.0, 0.0]]))[0] == -1  # the floor inside the flight
    step = occupancy.locate(np.array([[0.5, 4.05, 7 * RISE]]))[0]
    assert step >= 0 and occupancy.node_z[step] == pytest.approx(7 * RISE)
    up = np.array([0.5, 9.0, 2.8])
    field = occupancy.distance_field(up)
    d = float(field(np.array([[2.5, 1.0, 0.0]]))[0])
    assert np.isfinite(d)
    # To the flight's foot, up its slope (run 4.8 m, rise 2.8 m), then on to the goal: at least the path by the
    # flight's near corner and at most the one by the middle of its foot (plus the grid's 2.7 %).
    shortest = np.hypot(1.6, 1.0) + np.hypot(np.hypot(4.8, 0.4), 2.8) + 2.2
    longer = np.hypot(2.0, 1.0) + np.hypot(4.8, 2.8) + 2.2
    assert shortest * 0.99 <= d <= longer * 1.03
    assert set(np.unique(occupancy.node_floor)) == {0, 1}


def test_the_cache_on_disk_round_trips_and_rebuilds_for_another_agent(tmp_path):
    scene = wall_room()
    save_scene(scene, tmp_path / "scenes")
    first = load_occupancy(tmp_path, scene.scan)
    assert occupancy_path(tmp_path, scene.scan).is_file()
    again = Occupancy.load(occupancy_path(tmp_path, scene.scan))
    assert np.array_equal(again.node_cell, first.node_cell) and np.allclose(again.node_z, first.node_z)
    assert again.agent == first.agent
    wide = load_occupancy(tmp_path, scene.scan, AgentShape(radius=0.3))
    assert len(wide) < len(first)
    assert Occupancy.load(occupancy_path(tmp_path, scene.scan)).agent.radius == 0.3


def test_a_damaged_cache_is_one_clear_error(tmp_path):
    path = tmp_path / "bad.npz"
    path.write_bytes(b"not a grid")
    with pytest.raises(VpnavError, match="is not a vpnav occupancy grid"):
        Occupancy.load(path)
