"""The follower on a hand-made two-floor graph with drawn prompts: it reaches the goal from observations alone."""

from __future__ import annotations

import numpy as np
import pytest

from vpnav.agents.base import make_agent
from vpnav.agents.follower import Follower
from vpnav.data.episodes import Episode
from vpnav.data.prompts import Noise, draw_prompt
from vpnav.env.discrete import DiscreteEnv, Observation
from vpnav.world.graph import NavGraph
from vpnav.world.mapframe import MapFrame

MPP = 0.05
SPACING = 2.0
# floor 0: a 5 x 4 grid, 2 m apart, with jitter and a few edges missing; floor 1: a 3 x 3 grid 3.2 m above,
# joined to floor 0 by a two-step stair from grid node (4, 1) (x = 8 m) to floor 1's corner (x = 10.4 m)
FLOOR1_Z = 3.2


def build_graph() -> tuple[NavGraph, dict[str, int]]:
    rng = np.random.default_rng(5)
    ids, positions, floors = [], [], {}
    for i in range(5):
        for j in range(4):
            ids.append(f"g{i}{j}")
            positions.append([i * SPACING + rng.uniform(-0.3, 0.3), j * SPACING + rng.uniform(-0.3, 0.3), 1.5])
            floors[ids[-1]] = 0
    ids.append("s0")
    positions.append([9.2, 2.0, 1.5 + 1.2])
    floors["s0"] = 0
    for i in range(3):
        for j in range(3):
            ids.append(f"u{i}{j}")
            positions.append([10.4 + i * SPACING, 2.0 + j * SPACING, 1.5 + FLOOR1_Z])
            floors[ids[-1]] = 1
    n = len(ids)
    pos = np.array(positions)
    adjacency = np.zeros((n, n), bool)
    for a in range(n):
        for b in range(a + 1, n):
            same = floors[ids[a]] == floors[ids[b]] and abs(pos[a, 2] - pos[b, 2]) < 1.0
            if same and np.linalg.norm(pos[a, :2] - pos[b, :2]) < 2.9:
                adjacency[a, b] = adjacency[b, a] = True
    for a, b in (("g31", "g42"), ("g10", "g21"), ("g02", "g13")):  # a few diagonals the path may not take
        adjacency[ids.index(a), ids.index(b)] = adjacency[ids.index(b), ids.index(a)] = False
    for a, b in (("g41", "s0"), ("s0", "u00")):
        adjacency[ids.index(a), ids.index(b)] = adjacency[ids.index(b), ids.index(a)] = True
    return NavGraph("toy", ids, pos, np.full(n, 1.5), adjacency), floors


class ToyPrompts:
    """Draws an episode's prompt on textured grey floor maps (the maps show the graph's discs)."""

    def __init__(self, graph: NavGraph, floors: dict[str, int], noise: Noise | None = None):
        self.graph, self.floors, self.noise = graph, floors, noise
        self.frame = MapFrame.around(graph.positions[:, :2].min(0), graph.positions[:, :2].max(0), MPP, 2.0)
        base = np.full((self.frame.height, self.frame.width, 3), 90, np.uint8)
        base[::9] = 70
        self.images = {0: base.copy(), 1: base.copy()}
        uv = self.frame.to_pixels(graph.positions[:, :2])
        for vp, (u, v) in zip(graph.ids, uv, strict=True):
            self.images[floors[vp]][int(v) - 8: int(v) + 8, int(u) - 8: int(u) + 8] = (150, 140, 160)
        self.uv = dict(zip(graph.ids, uv, strict=True))

    def get(self, episode: Episode, rotation: int = 0) -> list:
        waypoints = [(self.floors[vp], tuple(self.uv[vp])) for vp in episode.path]
        return draw_prompt(self.images, waypoints, rotation=rotation, noise=self.noise,
                           rng=np.random.default_rng(int(episode.path_id)))


@pytest.fixture(scope="module")
def toy():
    return build_graph()


def episodes(graph: NavGraph, paths: list[list[str]]) -> list[Episode]:
    rng = np.random.default_rng(0)
    out = []
    for k, ends in enumerate(paths):
        path = [graph.ids[i] for i in graph.shortest_path(graph.idx(ends[0]), graph.idx(ends[-1]))]
        out.append(Episode(k, "toy", path, float(rng.uniform(0, 2 * np.pi))))
    return out


SAME_FLOOR = [["g00", "g43"], ["g30", "g03"], ["g13", "g40"], ["g42", "g01"], ["g23", "g20"]]
UP_STAIRS = [["g10", "u22"], ["g03", "u02"]]
DOWN_STAIRS = [["u22", "g10"], ["u11", "g23"]]


def run(graph, floors, eps, compass, noise=None, **options) -> list[float]:
    env = DiscreteEnv({"toy": graph}, prompts=ToyPrompts(graph, floors, noise), compass=compass)
    agent = make_agent("follower", max_steps=env.max_steps, **options)
    obs = env.reset(eps)
    agent.reset(obs)
    while not all(env.dones()):
        obs, _, _ = env.step(agent.act(obs))
    return [env.distance_to_goal(i) for i in range(len(eps))]


@pytest.mark.parametrize("compass", [True, False])
def test_reaches_goal_on_one_floor(toy, compass):
    graph, floors = toy
    assert run(graph, floors, episodes(graph, SAME_FLOOR), compass) == [0.0] * len(SAME_FLOOR)


@pytest.mark.parametrize("compass", [True, False])
@pytest.mark.parametrize("paths", [UP_STAIRS, DOWN_STAIRS], ids=["up", "down"])
def test_takes_the_stairs_either_way(toy, compass, paths):
    """The prompts do not say whether the next floor lies above or below; the follower finds out."""
    graph, floors = toy
    eps = episodes(graph, paths)
    assert all(len({floors[v] for v in e.path}) == 2 for e in eps)
    assert run(graph, floors, eps, compass) == [0.0] * len(eps)


def test_copes_with_salt_and_pepper_and_drop_first(toy):
    graph, floors = toy
    eps = episodes(graph, SAME_FLOOR)
    assert max(run(graph, floors, eps, True, Noise(salt_pepper=0.2))) < 3.0
    assert max(run(graph, floors, eps, True, Noise(drop_first=True), drop_first=True)) < 3.0


@pytest.mark.parametrize("ends", [["g00", "g40"], ["g43", "g03"], ["g02", "g32"]])
def test_drop_first_start_is_found_from_the_drawn_route(toy, ends):
    """Under drop-first the image keeps no trace of the start (the crop is centred on the waypoints drawn); told
    so, the follower with the compass still moves first to the drawn route's first waypoint and walks the path."""
    graph, floors = toy
    eps = episodes(graph, [ends])
    env = DiscreteEnv({"toy": graph}, prompts=ToyPrompts(graph, floors, Noise(drop_first=True)), compass=True)
    agent = make_agent("follower", max_steps=env.max_steps, drop_first=True)
    obs = env.reset(eps)
    agent.reset(obs)
    while not all(env.dones()):
        obs, _, _ = env.step(agent.act(obs))
    assert env.trajectory(0) == eps[0].path


def test_acts_on_observations_alone(toy):
    """A hand-built observation (no environment, no episode path): the follower takes the drawn first step."""
    graph, floors = toy
    prompts = ToyPrompts(graph, floors).get(Episode(0, "toy", ["g11", "g21", "g31"], 0.0))
    here = graph.positions[graph.idx("g11")]
    neighbours = [vp for vp in graph.ids if graph.edge_mask[graph.idx("g11"), graph.idx(vp)]]
    obs = Observation(
        episode_id=0, scan="toy", viewpoint="g11", step=0, done=False, position=np.zeros(3), frame_heading=0.0,
        heading=0.0, view_features=np.zeros((36, 0), np.float32), view_headings=np.zeros(36),
        view_elevations=np.zeros(36), candidate_ids=tuple(neighbours),
        candidate_views=np.zeros(len(neighbours), int), candidate_headings=np.zeros(len(neighbours)),
        candidate_elevations=np.zeros(len(neighbours)), candidate_distances=np.ones(len(neighbours)),
        candidate_positions=np.array([graph.positions[graph.idx(v)] - here for v in neighbours]),
        prompts=tuple(p.image for p in prompts))
    agent = Follower()
    agent.reset([obs])
    assert agent.act([obs])[0].viewpoint == "g21"
