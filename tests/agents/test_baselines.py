"""Random and oracle baselines, and the agent registry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vpnav.agents.base import Agent, agent_names, make_agent
from vpnav.agents.baselines import OracleAgent, RandomAgent
from vpnav.data.episodes import Episode, load_episodes
from vpnav.env.discrete import DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.eval.metrics import average_metrics, episode_metrics
from vpnav.eval.runner import run_agent
from vpnav.world.graph import GraphStore, NavGraph

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def grid_graph(rows: int = 4, cols: int = 5, spacing: float = 2.0) -> NavGraph:
    """A rows x cols grid of viewpoints joined to their 4-neighbours."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    positions = np.stack([c * spacing, r * spacing, np.full(rows * cols, 1.5)], 1)
    adjacency = np.abs(r[:, None] - r[None, :]) + np.abs(c[:, None] - c[None, :]) == 1
    return NavGraph("grid", [f"v{i}" for i in range(rows * cols)], positions, np.full(rows * cols, 1.5), adjacency)


def grid_episodes(graph: NavGraph, count: int, seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    episodes = []
    for k in range(count):
        start, goal = rng.choice(len(graph), size=2, replace=False)
        path = [graph.ids[j] for j in graph.shortest_path(int(start), int(goal))]
        episodes.append(Episode(k, "grid", path, float(rng.uniform(0, 2 * np.pi))))
    return episodes


def scored(graphs, episodes: list[Episode], predictions: list[dict]) -> dict:
    rows = [episode_metrics(graphs[e.scan], e.path, [s[0] for s in p["trajectory"]])
            for e, p in zip(episodes, predictions, strict=True)]
    return average_metrics(rows)


def test_oracle_reaches_every_goal_on_the_shortest_path():
    graph = grid_graph()
    env = DiscreteEnv({"grid": graph})
    episodes = grid_episodes(graph, 24)
    predictions = run_agent(env, OracleAgent(env.teacher_next), episodes, batch=10)
    averages = scored({"grid": graph}, episodes, predictions)
    assert averages["SR"] == 100.0 and averages["SPL"] == pytest.approx(100.0)
    assert averages["NE"] == 0.0 and averages["episodes"] == 24


def test_random_agent_is_seeded_and_makes_three_to_six_moves():
    graph = grid_graph()
    episodes = grid_episodes(graph, 40)

    def trajectories(seed: int) -> list[list[str]]:
        env = DiscreteEnv({"grid": graph})
        return [[s[0] for s in p["trajectory"]] for p in run_agent(env, RandomAgent(seed), episodes, batch=16)]

    first = trajectories(5)
    assert first == trajectories(5) and first != trajectories(6)
    moves = [len(t) - 1 for t in first]
    assert min(moves) >= 3 and max(moves) <= 6 and len(set(moves)) > 1
    for t in first:
        assert all(graph.edge_mask[graph.index[a], graph.index[b]] for a, b in zip(t[:-1], t[1:], strict=False))


def test_random_agent_scores_well_below_the_oracle():
    graph = grid_graph(6, 6)
    env = DiscreteEnv({"grid": graph})
    episodes = grid_episodes(graph, 60, seed=1)
    averages = scored({"grid": graph}, episodes, run_agent(env, RandomAgent(0), episodes))
    assert averages["SR"] < 60.0 and averages["TL"] > 5.0


def test_registry_builds_baselines_and_rejects_unknown_names():
    env = DiscreteEnv({"grid": grid_graph()})
    assert {"random", "oracle"} <= set(agent_names())
    assert isinstance(make_agent("random", seed=3, teacher=env.teacher_next), RandomAgent)
    oracle = make_agent("oracle", seed=3, max_steps=15, teacher=env.teacher_next)
    assert isinstance(oracle, OracleAgent) and isinstance(oracle, Agent) and oracle.teacher == env.teacher_next
    with pytest.raises(VpnavError, match="unknown agent 'walker'"):
        make_agent("walker")
    with pytest.raises(VpnavError, match="agent random:.*ckpt"):
        make_agent("random", ckpt="x.pt")


def test_only_the_oracle_is_handed_the_truth():
    """No factory takes the environment; of the registered agents only the oracle's names the teacher."""
    import inspect

    from vpnav.agents.base import agent_factory

    takes = {name: set(inspect.signature(agent_factory(name)).parameters) for name in agent_names()}
    assert {name for name, parameters in takes.items() if "teacher" in parameters} == {"oracle"}
    assert not any("env" in parameters for parameters in takes.values()), takes


@pytest.mark.realdata
def test_oracle_on_real_r2r_val_unseen():
    graphs_dir, episodes_file = SHARED / "mp3d_connectivity", SHARED / "r2r" / "R2R_val_unseen.json"
    if not (graphs_dir.is_dir() and episodes_file.is_file()):
        pytest.skip("real MP3D graphs / R2R episodes not available")
    graphs = GraphStore(graphs_dir)
    episodes = load_episodes(episodes_file)[::8]
    env = DiscreteEnv(graphs)
    predictions = run_agent(env, OracleAgent(env.teacher_next), episodes, batch=64)
    averages = scored(graphs, episodes, predictions)
    assert averages["SR"] == 100.0 and averages["SPL"] == pytest.approx(100.0)
