"""The discrete environment on a hand-made graph: observations, frames, the global planner, teachers."""

from __future__ import annotations

import numpy as np
import pytest

from vpnav.bench.env import measure
from vpnav.data.episodes import Episode
from vpnav.data.prompts import PromptImage
from vpnav.env.discrete import Action, DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.world.graph import GraphStore, NavGraph, save_graph

# A (0,0) -- B (0,2): +y;  A -- C (2,0): +x;  B -- D (1.5,1.5) -- C (a shortcut the agent learns late);
# C -- E (4,0);  B -- F (0,4).  All at camera height 1.5; G (2,-1.2) is one metre lower, seen from C.
NODES = {"A": (0, 0, 1.5), "B": (0, 2, 1.5), "C": (2, 0, 1.5), "D": (1.5, 1.5, 1.5), "E": (4, 0, 1.5),
         "F": (0, 4, 1.5), "G": (2, -1.2, 0.5)}
EDGES = [("A", "B"), ("A", "C"), ("B", "D"), ("D", "C"), ("C", "E"), ("B", "F"), ("C", "G")]
D_BD = np.hypot(1.5, 0.5)


def make_graph(scan: str = "toy") -> NavGraph:
    ids = list(NODES)
    adjacency = np.zeros((len(ids), len(ids)), bool)
    for a, b in EDGES:
        adjacency[ids.index(a), ids.index(b)] = adjacency[ids.index(b), ids.index(a)] = True
    return NavGraph(scan, ids, np.array([NODES[v] for v in ids], float), np.full(len(ids), 1.5), adjacency)


class CodedFeatures:
    """Feature of stored view v of viewpoint p = [v, 100 * index(p)], to check the egocentric roll."""

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        views = np.arange(36, dtype=np.float32)
        return np.stack([views, np.full(36, 100.0 * list(NODES).index(viewpoint), np.float32)], 1)


class RecordingPrompts:
    """One prompt image per episode, its pixels coding the episode and the rotation asked for."""

    def __init__(self):
        self.calls = []

    def get(self, episode: Episode, rotation: int = 0) -> list:
        self.calls.append((episode.path_id, rotation))
        image = np.full((4, 4, 3), [episode.path_id, rotation // 90, 0], np.uint8)
        return [PromptImage(image, floor=3, points=np.zeros((2, 2)))]


def episode(path: list[str], heading: float = 0.0, path_id: int = 1) -> Episode:
    return Episode(path_id, "toy", path, heading)


def candidates(obs) -> dict:
    return {vp: k for k, vp in enumerate(obs.candidate_ids)}


@pytest.fixture
def graphs() -> dict:
    return {"toy": make_graph()}


def test_reset_observation_facing_north(graphs):
    env = DiscreteEnv(graphs, CodedFeatures())
    (obs,) = env.reset([episode(["A", "E"], heading=0.0)])
    c = candidates(obs)
    assert set(c) == {"B", "C"} and obs.viewpoint == "A" and obs.step == 0 and not obs.done
    assert np.degrees(obs.candidate_headings[c["B"]]) == pytest.approx(0.0, abs=1e-9)
    assert np.degrees(obs.candidate_headings[c["C"]]) == pytest.approx(90.0)
    assert obs.candidate_views[c["B"]] == 12 and obs.candidate_views[c["C"]] == 15
    np.testing.assert_allclose(obs.candidate_distances, 2.0)
    np.testing.assert_allclose(obs.candidate_positions[c["C"]], [2, 0, 0], atol=1e-12)
    np.testing.assert_allclose(obs.position, 0.0)
    assert obs.heading is None and obs.frame_heading == 0.0
    np.testing.assert_array_equal(obs.view_features[:, 0], np.arange(36))
    with pytest.raises(ValueError, match="read-only"):
        obs.candidate_distances[0] = 0.0  # views of the environment's cached tables


def test_heading_rotates_views_candidates_and_episode_frame(graphs):
    env = DiscreteEnv(graphs, CodedFeatures())
    (obs,) = env.reset([episode(["A", "E"], heading=np.pi / 2)])
    c = candidates(obs)
    assert np.degrees(obs.candidate_headings[c["C"]]) == pytest.approx(0.0, abs=1e-9)
    assert np.degrees(obs.candidate_headings[c["B"]]) == pytest.approx(-90.0)
    assert obs.candidate_views[c["C"]] == 12 and obs.candidate_views[c["B"]] == 21
    # Episode frame: +y is the initial heading (+x of the world), so C is straight ahead and B to the left.
    np.testing.assert_allclose(obs.candidate_positions[c["C"]], [0, 2, 0], atol=1e-12)
    np.testing.assert_allclose(obs.candidate_positions[c["B"]], [-2, 0, 0], atol=1e-12)
    # Egocentric view 12 + k shows the stored view 12 + (k + 3) % 12, per elevation row.
    views = obs.view_features[:, 0].astype(int)
    assert views[12] == 15 and views[0] == 3 and views[35] == 26 and views[21] == 12
    np.testing.assert_allclose(np.degrees(obs.view_headings[12:24]), np.r_[0:181:30, -150:0:30], atol=1e-9)
    np.testing.assert_allclose(np.degrees(obs.view_elevations[[0, 12, 24]]), [-30, 0, 30])


def test_view_headings_keep_the_remainder(graphs):
    env = DiscreteEnv(graphs, CodedFeatures())
    (obs,) = env.reset([episode(["A", "E"], heading=np.radians(20.0))])
    # Nearest heading step is 1 (30 deg): egocentric view 12 is stored view 13, 10 deg to the agent's right.
    assert obs.view_features[12, 0] == 13
    assert np.degrees(obs.view_headings[12]) == pytest.approx(10.0)
    assert np.degrees(obs.view_headings[11 + 12]) == pytest.approx(-20.0)
    c = candidates(obs)
    assert np.degrees(obs.candidate_headings[c["C"]]) == pytest.approx(70.0)
    assert obs.candidate_views[c["C"]] == 12 + 2  # absolute step 3, agent step 1


def test_candidate_elevation_and_row(graphs):
    env = DiscreteEnv(graphs)
    env.reset([episode(["A", "E"], heading=np.pi / 2)])
    (obs,), _, _ = env.step([Action.move("C")])
    c = candidates(obs)
    # The agent arrived at C facing +x; G is 1.2 m to the south (90 deg to its right) and 1 m lower.
    assert np.degrees(obs.candidate_elevations[c["G"]]) == pytest.approx(np.degrees(np.arctan2(-1.0, 1.2)))
    assert obs.candidate_views[c["G"]] == 0 * 12 + 3  # looking down, 90 deg to the right of the agent
    assert obs.view_features.shape == (36, 0)


def test_compass_gives_world_axes_and_absolute_heading(graphs):
    env = DiscreteEnv(graphs, compass=True)
    (obs,) = env.reset([episode(["B", "E"], heading=np.pi / 2)])
    c = candidates(obs)
    assert obs.heading == pytest.approx(np.pi / 2) and obs.frame_heading == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(obs.candidate_positions[c["A"]], [0, -2, 0], atol=1e-12)
    (obs,), _, _ = env.step([Action.move("A")])
    assert obs.heading == pytest.approx(np.pi)
    np.testing.assert_allclose(obs.position, [0, -2, 0], atol=1e-12)


def test_episode_frame_is_consistent_across_steps(graphs):
    env = DiscreteEnv(graphs)
    (first,) = env.reset([episode(["A", "E"], heading=1.0)])
    seen_at_start = first.candidate_positions[candidates(first)["C"]]
    (obs,), _, _ = env.step([Action.move("C")])
    np.testing.assert_allclose(obs.position, seen_at_start, atol=1e-12)
    assert obs.frame_heading == pytest.approx(np.mod(np.pi / 2 - 1.0, 2 * np.pi))
    e = candidates(obs)["E"]
    assert obs.candidate_headings[e] == pytest.approx(0.0, abs=1e-9)  # C -> E keeps the heading of A -> C
    np.testing.assert_allclose(obs.candidate_positions[e], first.candidate_positions[candidates(first)["C"]] * 2)


def test_global_move_travels_the_known_graph_and_counts_every_viewpoint(graphs):
    env = DiscreteEnv(graphs)
    env.reset([episode(["A", "E"])])
    env.step([Action.move("B")])
    # C is seen (from A); the shortcut B - D - C is not known (neither D nor C visited): B -> A -> C.
    (obs,), (done,), (info,) = env.step([Action.move("C")])
    assert info["traversed"] == ["A", "C"] and info["distance"] == pytest.approx(4.0)
    assert env.trajectory(0) == ["A", "B", "A", "C"]
    assert env.trajectory_length(0) == pytest.approx(6.0)
    assert obs.step == 2 and not done and obs.viewpoint == "C"
    assert np.degrees(env.prediction(0)["trajectory"][-1][1]) == pytest.approx(90.0)  # heading of A -> C
    # Now D is known from both sides: D -> ... F goes D - B - F.
    env.step([Action.move("D")])
    _, _, (info,) = env.step([Action.move("F")])
    assert info["traversed"] == ["B", "F"]
    pred = env.prediction(0)
    assert pred["instr_id"] == "1_0" and [p[0] for p in pred["trajectory"]] == env.trajectory(0)


def test_moves_to_unknown_or_unseen_viewpoints_raise(graphs):
    env = DiscreteEnv(graphs)
    env.reset([episode(["A", "E"])])
    with pytest.raises(ValueError, match="E: the agent of episode 1 has not seen it"):
        env.step([Action.move("E")])
    with pytest.raises(ValueError, match="nowhere: not a viewpoint of scan toy"):
        env.step([Action.move("nowhere")])
    with pytest.raises(ValueError, match="already there"):
        env.step([Action.move("A")])
    with pytest.raises(ValueError, match="got no action"):
        env.step([None])


def test_unknown_scan_or_viewpoint_is_a_user_error(graphs):
    env = DiscreteEnv(graphs)
    with pytest.raises(VpnavError, match="unknown scan elsewhere"):
        env.reset([Episode(1, "elsewhere", ["A", "B"], 0.0)])
    with pytest.raises(VpnavError, match="viewpoint Z is not in scan toy"):
        env.reset([episode(["Z", "A"])])


def test_stop_and_step_limit(graphs):
    env = DiscreteEnv(graphs, max_steps=2)
    env.reset([episode(["A", "E"]), episode(["A", "E"], path_id=2)])
    obs, dones, infos = env.step([Action.stop(), Action.move("C")])
    assert dones == [True, False] and infos[0]["ended"] == "stop" and obs[0].done
    obs, dones, infos = env.step([None, Action.move("E")])
    assert dones == [True, True] and infos[1]["ended"] == "max_steps" and obs[1].step == 2
    assert env.trajectory(0) == ["A"] and env.trajectory(1) == ["A", "C", "E"]
    obs, _, infos = env.step([Action.move("B"), Action.move("C")])  # finished agents ignore their actions
    assert env.trajectory(1) == ["A", "C", "E"] and infos[1]["distance"] == 0.0


def test_random_heading_is_seeded(graphs):
    def start_headings(seed: int) -> list[float]:
        env = DiscreteEnv(graphs, compass=True, random_heading=True, seed=seed)
        return [o.heading for o in env.reset([episode(["A", "E"], heading=0.0)] * 4)]

    first = start_headings(3)
    assert first == start_headings(3) and first != start_headings(4)
    assert all(0 <= h < 2 * np.pi for h in first) and len(set(first)) == 4


def test_prompts_are_fetched_once_with_their_rotation(graphs):
    prompts = RecordingPrompts()
    env = DiscreteEnv(graphs, prompts=prompts)
    obs = env.reset([episode(["A", "E"]), episode(["A", "C"], path_id=7)], prompt_rotations=[0, 270])
    env.step([Action.move("B"), Action.move("C")])
    assert prompts.calls == [(1, 0), (7, 270)]
    assert env.observations[1].prompts == obs[1].prompts and len(obs[1].prompts) == 1
    assert (obs[1].prompts[0] == [7, 3, 0]).all()


def test_observations_carry_only_the_prompt_pixels(graphs):
    """An agent sees each prompt image's pixels (read-only), in order; the floor and the drawn waypoints stay with
    the environment's truth."""
    env = DiscreteEnv(graphs, prompts=RecordingPrompts())
    obs = env.reset([episode(["A", "E"], path_id=5)], prompt_rotations=[90])[0]
    (pixels,) = obs.prompts
    assert type(pixels) is np.ndarray and pixels.shape == (4, 4, 3) and (pixels == [5, 1, 0]).all()
    with pytest.raises(ValueError, match="read-only"):
        pixels[0, 0, 0] = 9
    (drawn,) = env.drawn_prompts(0)
    assert isinstance(drawn, PromptImage) and drawn.floor == 3 and drawn.points.shape == (2, 2)
    assert np.shares_memory(drawn.image, pixels) and drawn.image.flags.writeable


def test_teacher_next_and_pseudo_label(graphs):
    env = DiscreteEnv(graphs)
    env.reset([episode(["A", "E"]), episode(["B", "E"], path_id=2)])
    assert env.teacher_next(0) == "C" and env.pseudo_label(0) == "C"
    # From B the shortest path to E is B - D - C - E: the teacher names D; so does the pseudo label,
    # preferring D over A (A: 2 + 4 = 6 m, D: 1.58 + 1.58 + 2 = 5.16 m) and F (far).
    assert env.teacher_next(1) == "D" and env.pseudo_label(1) == "D"
    env.step([Action.move("B"), Action.move("A")])
    # Agent 0 at B (visited A, B): seen unvisited C, D, F; C and D tie at 5.16 m, D is nearer.
    assert env.teacher_next(0) == "D" and env.pseudo_label(0) == "D"
    # Agent 1 at A (visited B, A): unvisited seen C, D, F: C gives 2 + 2 = 4 m.
    assert env.pseudo_label(1) == "C"
    env.step([Action.move("C"), Action.move("C")])
    env.step([Action.move("E"), Action.move("E")])
    assert env.teacher_next(0) is None and env.pseudo_label(0) is None
    assert env.distance_to_goal(0) == 0.0


def test_pseudo_label_falls_back_to_visited_nodes():
    ids = ["P", "Q"]
    graph = NavGraph("line", ids, np.array([[0, 0, 1.5], [0, 1, 1.5]]), np.full(2, 1.5),
                     np.array([[False, True], [True, False]]))
    env = DiscreteEnv({"line": graph})
    env.reset([Episode(1, "line", ["P", "P"], 0.0), Episode(2, "line", ["P", "Q"], 0.0)])
    env.step([Action.move("Q"), Action.move("Q")])
    assert env.pseudo_label(0) == "P" and env.pseudo_label(1) is None
    assert env.visited(0) == ["P", "Q"] and env.seen(0) == ["P", "Q"]


def test_replace_restarts_one_slot(graphs):
    env = DiscreteEnv(graphs)
    env.reset([episode(["A", "E"]), episode(["B", "E"], path_id=2)])
    env.step([Action.move("C"), Action.move("F")])
    obs = env.replace(0, episode(["E", "A"], path_id=3))
    assert obs.viewpoint == "E" and obs.step == 0 and env.trajectory(0) == ["E"]
    assert env.trajectory(1) == ["B", "F"] and env.episode(0).path_id == 3


def test_bench_measures_random_walks(tmp_path):
    save_graph(make_graph(), tmp_path)
    result = measure(GraphStore(tmp_path), batch=4, steps=400, seed=1)
    assert result["agent_steps"] >= 400 and result["episodes"] > 4 and result["scans"] == 1
    assert result["steps_per_second"] > 0 and result["feature_dim"] == 0
