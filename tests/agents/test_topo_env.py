"""The high-level environment of the continuous setting: places keep their keys, moves walk (or teleport) to
them, the pseudo label heads for the goal, and the observations are the discrete setting's, read-only."""

from __future__ import annotations

import numpy as np
import pytest

from tests.env.box_scenes import l_corridor, two_storeys
from vpnav.agents.topo_env import TopoEnv
from vpnav.data.episodes import STOP, ContinuousEpisode
from vpnav.env.continuous import ContinuousEnv, SceneWorld
from vpnav.env.discrete import Action
from vpnav.env.occupancy import load_occupancy
from vpnav.errors import VpnavError
from vpnav.world.meshio import save_scene


class AheadAndBehind:
    """A scripted waypoint source: one waypoint 2 m ahead and one 2 m behind, whatever it sees."""

    def __init__(self) -> None:
        self.calls = 0

    def predict_waypoints(self, rgb: np.ndarray | None, depth: np.ndarray) -> list[np.ndarray]:
        self.calls += 1
        return [np.array([[0.0, 2.0], [np.pi, 2.0]]) for _ in depth]


@pytest.fixture(scope="module")
def corridor(tmp_path_factory):
    root = tmp_path_factory.mktemp("corridor")
    scene = l_corridor()
    save_scene(scene, root / "scenes")
    load_occupancy(root, scene.scan)
    return SceneWorld(root)


def episode(goal=(5.5, 0.5)) -> ContinuousEpisode:
    start = np.array([0.5, 0.5, 0.0])  # the corridor along +x, facing it
    goal_a = np.array([*goal, 0.0])
    return ContinuousEpisode(0, 0, "corridor", np.stack([start, goal_a]), goal_a, start_position=start,
                             start_heading=np.pi / 2)


def topo_env(corridor, **options) -> TopoEnv:
    return TopoEnv(ContinuousEnv(corridor, view_size=16), AheadAndBehind(), **options)


def test_a_move_walks_to_the_ghost_which_becomes_a_node_with_its_key(corridor):
    env = topo_env(corridor)
    obs = env.reset([episode()])[0]
    assert obs.viewpoint == "n0" and obs.candidate_ids == ("g0", "g1") and obs.step == 0 and not obs.done
    assert np.allclose(obs.candidate_positions[:, :2], [[0.0, 2.0], [0.0, -2.0]])  # the episode frame: +y ahead
    assert list(obs.candidate_views) == [0, 6] and np.allclose(obs.candidate_headings, [0.0, np.pi])
    obs = env.step([Action.move("g0")])[0][0]
    assert obs.viewpoint == "g0" and obs.step == 1  # the ghost's place is a node now, under the same key
    assert np.linalg.norm(env.env.world_position(0)[:2] - [2.5, 0.5]) < 0.25
    assert len(env.env.actions(0)) >= 8  # walked there: at least 2 m of 0.25 m steps
    assert obs.candidate_ids == ("n0", "g2")  # back to the start along the edge; a new ghost ahead
    assert not obs.candidate_positions.flags.writeable and not obs.view_features.flags.writeable


def test_training_teleports_to_the_chosen_place(corridor):
    env = topo_env(corridor, teleport=True)
    env.reset([episode()])
    obs = env.step([Action.move("g0")])[0][0]
    assert obs.viewpoint == "g0" and env.env.actions(0) == []
    assert np.linalg.norm(env.env.world_position(0)[:2] - [2.5, 0.5]) < 0.06
    # A ghost off the walkable area (behind the start, outside the scene) cannot be set down on: it walks.
    assert not env.env.teleport(0, np.array([0.0, -4.0]))


def test_the_pseudo_label_heads_for_the_goal_and_stops_near_it(corridor):
    env = topo_env(corridor, teleport=True)
    env.reset([episode()])
    assert env.pseudo_label(0) == "g0"  # ahead, towards the goal; behind is off the walkable area
    env.step([Action.move("g0")])
    assert env.pseudo_label(0) == "g2"
    env.step([Action.move("g2")])
    assert env.distance_to_goal(0) == pytest.approx(1.0, abs=0.1)
    assert env.pseudo_label(0) is None  # within a metre of the goal: stop
    assert env.reference_next(0) is None


def test_agents_of_one_episode_that_made_the_same_moves_share_their_pseudo_label(corridor, monkeypatch):
    env = topo_env(corridor, teleport=True)
    computed = []
    compute = TopoEnv._pseudo_label
    monkeypatch.setattr(TopoEnv, "_pseudo_label", lambda self, i: computed.append(i) or compute(self, i))
    twin = episode()
    env.reset([twin, twin, episode()])  # twin rollouts of one episode, and another episode from the same start
    assert [env.pseudo_label(i) for i in range(3)] == ["g0", "g0", "g0"] and computed == [0, 2]
    env.step([Action.move("g0"), Action.move("g1"), Action.move("g0")])  # the twins part
    assert env.pseudo_label(0) == "g2" and env.pseudo_label(2) == "g2" and computed == [0, 2, 0, 2]
    assert env.pseudo_label(1) == "g0" and computed[-1] == 1  # it tried the place behind: its own label
    assert env.reference_next(0) == "g2" and len(computed) == 5  # asked again in the same state: kept


class Behind:
    """A scripted waypoint source: one waypoint 2 m behind, whatever it sees."""

    def predict_waypoints(self, rgb: np.ndarray | None, depth: np.ndarray) -> list[np.ndarray]:
        return [np.array([[np.pi, 2.0]]) for _ in depth]


def test_the_teacher_goes_on_through_a_place_farther_from_the_goal_only_beyond_the_success_radius(corridor):
    start = np.array([2.5, 0.5, 0.0])
    far, near = np.array([5.5, 5.5, 0.0]), np.array([4.5, 0.5, 0.0])
    episodes = [ContinuousEpisode(k, 0, "corridor", np.stack([start, goal]), goal, start_position=start,
                                  start_heading=np.pi / 2) for k, goal in enumerate((far, near))]
    env = TopoEnv(ContinuousEnv(corridor, view_size=16), Behind(), teleport=True)
    env.reset(episodes)
    # No place is nearer either goal. 8 m from the far one, stopping fails for sure: the teacher goes on (the
    # ghost behind is the only place); 2 m from the near one it stops, a success.
    assert env.distance_to_goal(0) > 3.0 and env.pseudo_label(0) == "g0"
    assert env.distance_to_goal(1) < 3.0 and env.pseudo_label(1) is None


class Ahead:
    """A scripted waypoint source: one waypoint 2.5 m ahead, whatever it sees."""

    def predict_waypoints(self, rgb: np.ndarray | None, depth: np.ndarray) -> list[np.ndarray]:
        return [np.array([[0.0, 2.5]]) for _ in depth]


def test_the_teacher_takes_a_ghost_up_the_stairs_and_training_sets_the_agent_down_on_them(tmp_path):
    scene = two_storeys(ceiling=5.0)
    save_scene(scene, tmp_path / "scenes")
    load_occupancy(tmp_path, scene.scan)
    start, goal = np.array([0.5, 1.0, 0.0]), np.array([0.5, 9.0, 2.8])
    up = ContinuousEpisode(0, 0, "storeys", np.stack([start, goal]), goal, start_position=start, start_heading=0.0)
    env = TopoEnv(ContinuousEnv(SceneWorld(tmp_path), view_size=16), Ahead(), teleport=True)
    env.reset([up])
    # The ghost 2.5 m ahead is (0.5, 3.5), over the flight: a walk there climbs to about 0.9 m, nearer the goal.
    assert env.pseudo_label(0) == "g0"
    env.step([Action.move("g0")])
    assert env.env.actions(0) == [] and 0.6 < env.env.world_position(0)[2] < 1.2  # set down on the steps
    for _ in range(3):
        label = env.pseudo_label(0)
        if label is None:
            break
        env.step([Action.move(label)])
    assert env.env.world_position(0)[2] == pytest.approx(2.8) and env.distance_to_goal(0) < 1.0


def test_stop_and_the_step_limit_end_the_episode(corridor):
    env = topo_env(corridor, max_steps=2)
    env.reset([episode(), episode()])
    observations, dones, _ = env.step([Action.stop(), Action.move("g0")])
    assert dones == [True, False] and observations[0].done and env.env.actions(0) == [STOP]
    observations, dones, _ = env.step([None, Action.move("g2")])
    assert dones == [True, True] and env.env.actions(1)[-1] == STOP  # the second move was its last
    with pytest.raises(VpnavError, match="not a place of its map"):
        env.reset([episode()])
        env.step([Action.move("g9")])


class ScriptedPolicy:
    """Stands in for a VPNetAgent: scores given per call (logit 0 is stop), actions from a fixed key list."""

    def __init__(self, rows: list[list[float]], keys: list[str | None]):
        self.rows, self.keys, self.context = rows, keys, self

    def reset(self, observations) -> None:
        pass

    def scores(self, observations):
        import torch

        active = [i for i, obs in enumerate(observations) if not obs.done]
        return active, torch.tensor([self.rows.pop(0)] * len(active))

    def action(self, i: int, index: int) -> Action:
        key = self.keys[index]
        return Action.stop() if key is None else Action.move(key)


def back_to_n0(corridor, rows: list[list[float]], keys: list[str | None], max_steps: int = 15):
    """A scripted VPNet-CE agent whose scores first move it to g0 and then bring it back to n0: the agent and
    what the step back to n0 returned."""
    from vpnav.agents.vpnet_agent import TopologicalAgent

    agent = TopologicalAgent(ScriptedPolicy(rows, keys), AheadAndBehind(), max_steps=max_steps)  # type: ignore[arg-type]
    env = agent.high_level_env(ContinuousEnv(corridor, view_size=16))
    observations = env.reset([episode()])
    agent.reset(observations)
    assert agent.act(observations) == [Action.move("g0")]
    observations, _, _ = env.step([Action.move("g0")])
    assert agent.act(observations) == [Action.move("n0")]
    observations, dones, _ = env.step([Action.move("n0")])
    return agent, env, observations, dones


def test_the_vpnet_agent_stops_at_the_node_where_stopping_scored_highest(corridor):
    # At n0 stop scores 0.48 but moving to g0 wins; at g0 stopping wins with 0.36 only: back to n0, then stop.
    agent, _, observations, _ = back_to_n0(corridor, [[2.0, 2.1, -9.0], [1.0, 0.9, 0.9], [0.0, 9.0, 0.0]],
                                           [None, "g0", "g1"])
    assert observations[0].viewpoint == "n0"
    assert agent.act(observations) == [Action.stop()]  # whatever the policy would do next


def test_on_its_last_step_the_vpnet_agent_goes_back_to_its_best_stop_node(corridor):
    # Two high-level steps: at n0 stop scores highest of all, yet moving to g0 wins; at g0 the policy would move
    # on to g2, but that is the last step, so the agent goes back to n0, where the step limit ends the episode.
    _, env, _, dones = back_to_n0(corridor, [[2.0, 2.1, -9.0], [0.0, -9.0, 5.0]], [None, "g0", "g2"], max_steps=2)
    assert dones == [True] and np.linalg.norm(env.env.world_position(0)[:2] - [0.5, 0.5]) < 0.25
