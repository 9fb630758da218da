"""The continuous simulator: collisions and sliding against a known wall, stairs up and down, the geodesic
teacher, goto, observations, frames and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from tests.env.box_scenes import two_storeys, wall_room
from vpnav.data.episodes import ContinuousEpisode
from vpnav.env import continuous
from vpnav.env.continuous import (
    FORWARD_STEP,
    MOVE_FORWARD,
    STOP,
    TURN_ANGLE,
    TURN_LEFT,
    TURN_RIGHT,
    ContinuousEnv,
    SceneWorld,
    march,
    try_move,
)
from vpnav.env.occupancy import load_occupancy
from vpnav.errors import VpnavError
from vpnav.world.meshio import save_scene


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SceneWorld:
    root = tmp_path_factory.mktemp("ce_world")
    for scene in (wall_room(), two_storeys()):
        save_scene(scene, root / "scenes")
        load_occupancy(root, scene.scan)
    return SceneWorld(root)


def episode(scan: str, start: tuple, heading: float, goal: tuple, episode_id: int = 0) -> ContinuousEpisode:
    start_point, goal_point = np.array(start, float), np.array(goal, float)
    return ContinuousEpisode(episode_id, episode_id, scan, np.stack([start_point, goal_point]), goal_point,
                             start_position=start_point, start_heading=heading)


def walk(env: ContinuousEnv, action: int, times: int) -> None:
    for _ in range(times):
        env.step([action] * env.num_agents)


def test_forward_into_a_wall_stops_at_the_body_radius_and_counts_collisions(world):
    env = ContinuousEnv(world, observe=False)
    env.reset([episode("wallroom", (1.0, 2.0, 0.0), np.pi / 2, (1.0, 3.5, 0.0))])  # facing +x, the wall at x = 2
    walk(env, MOVE_FORWARD, 8)
    x = env.trajectory(0)[:, 0]
    assert np.all(np.diff(x) >= 0)
    assert 2.0 - 0.1 - 0.1 <= x[-1] < 2.0 - 0.1  # the radius, within two cells
    assert env.collisions(0)[-3:].all() and not env.collisions(0)[0]
    assert np.allclose(env.trajectory(0)[:, 1], 2.0, atol=0.03)  # head-on: no slide


def test_a_slanted_forward_move_slides_along_the_wall(world):
    env = ContinuousEnv(world, observe=False)
    env.reset([episode("wallroom", (1.5, 1.0, 0.0), np.radians(45.0), (1.5, 3.5, 0.0))])
    walk(env, MOVE_FORWARD, 10)
    path = env.trajectory(0)
    assert path[:, 0].max() < 2.0 - 0.1
    assert env.collisions(0).any()
    # Once against the wall it keeps moving along it (+y), by the move's component along the wall.
    after = np.flatnonzero(env.collisions(0))[0] + 1
    gains = np.diff(path[after:, 1])
    assert np.all(gains > 0.5 * FORWARD_STEP * np.cos(np.radians(45.0)))


def test_turns_and_stop(world):
    env = ContinuousEnv(world, observe=False, max_steps=50)
    env.reset([episode("wallroom", (1.0, 1.0, 0.0), 0.0, (1.0, 3.0, 0.0))])
    env.step([TURN_RIGHT])
    assert env.world_heading(0) == pytest.approx(TURN_ANGLE)
    env.step([TURN_LEFT])
    env.step([TURN_LEFT])
    assert env.world_heading(0) == pytest.approx(2 * np.pi - TURN_ANGLE)
    _, dones, _ = env.step([STOP])
    assert dones == [True] and env.actions(0) == [TURN_RIGHT, TURN_LEFT, TURN_LEFT, STOP]
    env.step([MOVE_FORWARD])  # ignored once done
    assert len(env.trajectory(0)) == 5


def test_the_step_limit_ends_an_episode(world):
    env = ContinuousEnv(world, observe=False, max_steps=3)
    env.reset([episode("wallroom", (1.0, 1.0, 0.0), 0.0, (1.0, 3.0, 0.0))])
    walk(env, TURN_LEFT, 3)
    assert env.dones() == [True]


def test_up_and_down_the_stairs_the_height_follows_the_steps(world):
    up = episode("storeys", (0.5, 1.0, 0.0), 0.0, (0.5, 9.0, 2.8))
    down = episode("storeys", (0.5, 9.0, 2.8), np.pi, (0.5, 1.0, 0.0), 1)
    env = ContinuousEnv(world, observe=False)
    env.reset([up, down])
    walk(env, MOVE_FORWARD, 40)
    climb, descent = env.trajectory(0)[:, 2], env.trajectory(1)[:, 2]
    assert climb[0] == 0.0 and climb[-1] == pytest.approx(2.8)
    assert descent[0] == pytest.approx(2.8) and descent[-1] == 0.0
    assert np.all(np.diff(climb) >= 0) and np.all(np.diff(descent) <= 0)
    assert np.abs(np.diff(climb)).max() <= 0.2 + 1e-9  # one riser at a time
    occupancy = world.occupancy("storeys")
    assert np.all(occupancy.locate(env.trajectory(0)) >= 0)  # always on a walkable surface


def test_the_upper_floor_edge_is_not_a_way_down(world):
    env = ContinuousEnv(world, observe=False)
    env.reset([episode("storeys", (2.0, 7.5, 2.8), np.pi, (2.0, 9.0, 2.8))])  # facing -y, towards the open edge
    walk(env, MOVE_FORWARD, 10)
    path = env.trajectory(0)
    assert np.allclose(path[:, 2], 2.8) and path[:, 1].min() > 6.8
    assert env.collisions(0)[-1]


def test_the_teacher_reaches_the_goal_on_another_floor(world):
    env = ContinuousEnv(world, observe=False, max_steps=200)
    env.reset([episode("storeys", (2.5, 1.0, 0.0), 0.0, (1.5, 9.0, 2.8))])
    while not env.dones()[0]:
        env.step([env.teacher_action(0)])
    assert env.actions(0)[-1] == STOP
    assert env.distance_to_goal(0) <= 0.5
    travelled = np.linalg.norm(np.diff(env.trajectory(0), axis=0), axis=1).sum()
    assert travelled <= 1.1 * env.goal_field(0)(np.array([[2.5, 1.0, 0.0]]))[0]


def test_goto_drives_to_a_point_in_the_episode_frame(world):
    env = ContinuousEnv(world, observe=False)
    env.reset([episode("wallroom", (0.5, 0.5, 0.0), np.pi / 2, (1.5, 3.5, 0.0))])
    # Without the compass the episode frame's +y is the start heading (world +x) and its +x lies to the right
    # of it (world -y): frame (-1, 1) is world (1.5, 1.5).
    _, _, infos = env.goto(np.array([[-1.0, 1.0]]))
    assert infos[0]["reached"]
    assert np.allclose(env.world_position(0)[:2], [1.5, 1.5], atol=0.2)
    assert np.allclose(env.to_world(0, np.array([-1.0, 1.0])), [[1.5, 1.5]])
    assert env.actions(0).count(MOVE_FORWARD) >= 5


def test_observations_are_read_only_panoramas_in_the_episode_frame(world):
    env = ContinuousEnv(world, view_size=16, compass=False)
    obs = env.reset([episode("wallroom", (1.0, 2.0, 0.0), np.pi / 2, (1.0, 3.5, 0.0))])[0]
    assert obs.rgb.shape == (12, 16, 16, 3) and obs.depth.shape == (12, 16, 16)
    assert obs.view_features.shape == (12, 0) and obs.heading is None
    assert np.allclose(obs.position, 0.0) and obs.frame_heading == 0.0
    assert np.degrees(obs.view_headings[3]) == pytest.approx(90.0)
    # View 0 faces the wall 1 m ahead (minus nothing: the camera is at the body's centre).
    centre = obs.depth[0, 7:9, 7:9].mean()
    assert centre == pytest.approx(1.0, abs=0.05)
    with pytest.raises(ValueError):
        obs.rgb[0, 0, 0, 0] = 1
    obs = env.step([MOVE_FORWARD])[0][0]
    assert obs.position[1] == pytest.approx(FORWARD_STEP) and abs(obs.position[0]) < 1e-9
    compass = ContinuousEnv(world, view_size=16, compass=True)
    seen = compass.reset([episode("wallroom", (1.0, 2.0, 0.0), np.pi / 2, (1.0, 3.5, 0.0))])[0]
    assert seen.heading == pytest.approx(np.pi / 2) and seen.frame_heading == pytest.approx(np.pi / 2)


def test_agents_at_one_pose_share_one_rendering_until_they_part(world, monkeypatch):
    """Training's twin rollouts stand at the same pose while they agree: their panorama is made once, and it is
    the one each would see alone."""
    rendered = []
    panoramas = ContinuousEnv.panoramas
    monkeypatch.setattr(ContinuousEnv, "panoramas",
                        lambda self, scan, positions, headings: rendered.append(len(positions))
                        or panoramas(self, scan, positions, headings))
    env = ContinuousEnv(world, view_size=16)
    start = episode("wallroom", (1.0, 2.0, 0.0), np.pi / 2, (1.0, 3.5, 0.0))
    other = episode("wallroom", (1.5, 2.5, 0.0), 0.0, (1.0, 3.5, 0.0), episode_id=1)
    observations = env.reset([start, other, start])
    assert rendered == [2]
    assert np.array_equal(observations[0].depth, observations[2].depth)
    observations = env.step([TURN_LEFT, MOVE_FORWARD, TURN_RIGHT])[0]  # the twins part
    assert rendered[-1] == 3
    alone = ContinuousEnv(world, view_size=16)
    alone.reset([start])
    expected = alone.step([TURN_RIGHT])[0][0]
    assert np.array_equal(observations[2].rgb, expected.rgb) and np.array_equal(observations[2].depth, expected.depth)


def test_a_start_off_the_walkable_area_is_one_clear_error(world):
    env = ContinuousEnv(world, observe=False)
    with pytest.raises(VpnavError, match="episode 7 .*start_position .* not on the walkable area"):
        env.reset([episode("wallroom", (8.0, 8.0, 0.0), 0.0, (1.0, 1.0, 0.0), 7)])
    with pytest.raises(VpnavError, match="unknown low-level action"):
        env.reset([episode("wallroom", (1.0, 1.0, 0.0), 0.0, (1.0, 3.0, 0.0))])
        env.step([7])


def test_a_goal_off_the_floor_or_behind_a_wall_is_one_clear_error(world):
    env = ContinuousEnv(world, observe=False)
    with pytest.raises(VpnavError, match="episode 3 .*goal .* cannot be reached from the start"):
        env.reset([episode("wallroom", (1.0, 1.0, 0.0), 0.0, (3.0, 1.0, 0.0), 3)])  # across the wall
    with pytest.raises(VpnavError, match="episode 4 .*goal .* is not on the walkable area"):
        env.reset([episode("wallroom", (1.0, 1.0, 0.0), 0.0, (9.0, 9.0, 0.0), 4)])


def test_an_unknown_scene_is_one_clear_error(world):
    env = ContinuousEnv(world, observe=False)
    with pytest.raises(VpnavError, match="no mesh"):
        env.reset([episode("nowhere", (1.0, 1.0, 0.0), 0.0, (1.0, 3.0, 0.0))])


def test_views_alone_load_no_occupancy_grid(tmp_path):
    save_scene(wall_room(), tmp_path / "scenes")
    world = SceneWorld(tmp_path)
    assert world.renderer("wallroom") is world.renderer("wallroom")
    assert not (tmp_path / "occupancy").exists()  # the page's discrete views must not build a grid
    assert len(world.occupancy("wallroom")) > 0 and (tmp_path / "occupancy" / "wallroom.npz").is_file()


def test_a_straight_walk_ends_on_the_floor_it_reaches(world):
    env = ContinuousEnv(world, observe=False)
    env.reset([episode("storeys", (0.5, 1.0, 0.0), 0.0, (0.5, 9.0, 2.8))])
    origin = env.to_world(0, np.zeros(2))[0]
    axes = np.stack([env.to_world(0, np.eye(2)[k])[0] - origin for k in range(2)], 1)
    frame_xy = np.linalg.solve(axes, np.array([[0.5, 8.0], [2.0, 8.0], [2.0, 1.0]]).T - origin[:, None]).T
    start = env.pose(0)[0]
    side = np.append(frame_xy[2], start[2])  # (2.0, 1.0) on the ground floor, beside the flight
    ends = env.walk_end(0, np.stack([start, side]), frame_xy[:2])
    frame_xy = frame_xy[:2]
    # The same (x, y) lies on both floors: up the flight it is the upper one, beside the flight the ground one.
    assert np.allclose(ends[:, :2], frame_xy, atol=0.05)
    assert ends[0, 2] == pytest.approx(2.8) and ends[1, 2] == pytest.approx(0.0)
    short = env.walk_end(0, start[None], np.array([[start[0] - 5.0, start[1]]]))[0]  # off the floor's edge
    assert short[2] == 0.0 and np.linalg.norm(short[:2] - start[:2]) < 0.6


def one_sub_step_at_a_time(occupancy, xy, node, delta, steps):
    """march's meaning, written out: try_move sub-step by sub-step, each walk ending at its first blocked one."""
    xy, node, made = xy.copy(), node.copy(), np.zeros(len(xy), np.int64)
    for i in range(len(xy)):
        for _ in range(steps[i]):
            moved, moved_node = try_move(occupancy, xy[i:i + 1], node[i:i + 1], delta[i:i + 1])
            if moved_node[0] < 0:
                break
            xy[i], node[i], made[i] = moved[0], moved_node[0], made[i] + 1
    return xy, node, made


@pytest.mark.parametrize("points_at_once", [continuous.MARCH_POINTS, 100])
def test_march_walks_as_sub_steps_one_at_a_time_up_stairs_and_into_walls(world, monkeypatch, points_at_once):
    monkeypatch.setattr(continuous, "MARCH_POINTS", points_at_once)  # 100: a few walks at a time
    rng = np.random.default_rng(0)
    for scan in ("wallroom", "storeys"):
        occupancy = world.occupancy(scan)
        nodes = rng.integers(len(occupancy), size=24)
        xy = occupancy.node_xy[nodes] + rng.uniform(-0.02, 0.02, (24, 2))
        nodes = occupancy.locate(np.column_stack([xy, occupancy.node_z[nodes]]))
        angle, length = rng.uniform(0, 2 * np.pi, 24), rng.uniform(0, 4, 24)
        steps = np.ceil(length / (0.5 * occupancy.resolution)).astype(np.int64)
        steps[nodes < 0] = steps[:4] = 0
        delta = np.column_stack([np.cos(angle), np.sin(angle)]) * (length / np.maximum(steps, 1))[:, None]
        expected = one_sub_step_at_a_time(occupancy, xy, nodes, delta, steps)
        marched = march(occupancy, xy, nodes, delta, steps)
        for got, want in zip(marched, expected, strict=True):
            np.testing.assert_array_equal(got, want)
        assert (marched[2] < steps).any() and (marched[2][4:] > 0).any()  # some walks met an obstacle
        if scan == "storeys":
            assert len(np.unique(occupancy.node_z[marched[1][marched[2] > 0]])) > 1  # ... and some climbed
