"""ETPNav's topological map (ghost merging, edges, routes) and the point controller around a known obstacle."""

from __future__ import annotations

import numpy as np
import pytest

from tests.env.box_scenes import box_scene
from vpnav.agents.topomap import PointController, TopoMap, waypoint_positions
from vpnav.data.episodes import ContinuousEpisode
from vpnav.env.continuous import ContinuousEnv, SceneWorld
from vpnav.env.occupancy import load_occupancy
from vpnav.world.meshio import save_scene

FEATURES = np.zeros((12, 4))


def features(value: float, count: int) -> np.ndarray:
    return np.full((count, 4), value)


def test_waypoints_become_ghosts_that_merge_and_turn_into_nodes():
    topo = TopoMap()
    first = topo.add_node(np.zeros(3), FEATURES, np.array([[2.0, 0.0], [0.0, 2.0], [0.3, 0.1]]), features(1.0, 3))
    assert first == 0 and len(topo.ghosts) == 2 and topo.edges == set()  # the near waypoint is node 0's place
    ahead, left = topo.ghost_ids()
    assert 1 == topo.add_node(np.array([2.1, 0.0, 0.0]), FEATURES, np.array([[0.2, 0.1], [0.1, 2.2]]),
                           features(3.0, 2), came_from=first)
    # Node 1 stands on the ghost ahead (0.1 m away): the ghost is gone, its viewer joined to the node. The
    # waypoint back at node 0 is an edge; the one at (0.1, 2.2) merges into the ghost on the left.
    assert ahead not in topo.ghosts and topo.edges == {(0, 1)}
    ghost = topo.ghosts[left]
    assert np.allclose(ghost.position, [0.05, 2.1]) and ghost.nodes == {0, 1}
    assert np.allclose(ghost.feature, 2.0)  # the mean of the two views that saw it
    assert topo.approach(left) == 0  # 2.1 m from node 0, 2.9 m from node 1


def test_routes_follow_the_node_edges():
    topo = TopoMap()
    for k, x in enumerate([0.0, 2.0, 4.0, 4.0]):
        y = 2.0 if k == 3 else 0.0
        topo.add_node(np.array([x, y, 0.0]), FEATURES, np.zeros((0, 2)), np.zeros((0, 4)),
                      came_from=k - 1 if k else None)
    assert topo.route(0, 3) == [0, 1, 2, 3] and topo.route(3, 0) == [3, 2, 1, 0] and topo.route(2, 2) == [2]
    lonely = topo.add_node(np.array([9.0, 9.0, 0.0]), FEATURES, np.zeros((0, 2)), np.zeros((0, 4)))
    assert topo.route(0, lonely) == []


def test_waypoint_positions_use_the_heading_convention():
    points = waypoint_positions(np.array([1.0, 1.0, 0.0]), np.pi / 2, np.array([0.0, np.pi / 2]), np.array([2.0, 1.0]))
    assert np.allclose(points, [[3.0, 1.0], [1.0, 0.0]])  # ahead is +x; to the right of +x is -y


@pytest.fixture(scope="module")
def pillar_world(tmp_path_factory):
    root = tmp_path_factory.mktemp("pillar")
    scene = box_scene([((0, 0, -0.2), (4, 4, 0), "floor"), ((1.7, 1.7, 0), (2.3, 2.3, 2.0), "wall")], scan="pillar")
    save_scene(scene, root / "scenes")
    load_occupancy(root, scene.scan)
    return SceneWorld(root)


def test_the_controller_reaches_a_target_behind_an_obstacle(pillar_world):
    start, target = np.array([2.0, 0.6, 0.0]), np.array([2.0, 3.4, 0.0])
    episode = ContinuousEpisode(0, 0, "pillar", np.stack([start, target]), target, start_position=start,
                                start_heading=0.0)
    env = ContinuousEnv(pillar_world, observe=False, compass=True)
    obs = env.reset([episode])[0]
    controller = PointController()
    controller.go([obs.position[:2] + (target - start)[:2]])  # the straight way runs into the pillar
    for _ in range(200):
        action = controller.next_action(obs.position, obs.frame_heading)
        if action is None:
            break
        obs = env.step([action])[0][0]
    assert not controller.busy
    assert np.linalg.norm(env.world_position(0)[:2] - target[:2]) < 0.25
    assert env.collisions(0).any() and controller.try_outs == 0
