"""The discrete VPN environment: a batch of agents on MP3D-schema navigation graphs, guided by visual prompts.

One agent per episode. An agent stands on a viewpoint, sees its 36-view panorama (egocentric order) and its
navigable neighbours, and either moves or stops. Observations and actions are plain data (numpy arrays,
strings), so any caller (evaluation, training, a web server) can drive it one step at a time.

Frames and angles (radians):
- Internally the environment keeps world positions and the agent's absolute heading (0 faces +y, grows towards
  +x; see vpnav.world.geometry). Absolute positions would reveal the world orientation (a compass), so the
  observations give positions in an *episode frame*: origin at the start viewpoint's camera centre, z up, axes
  rotated so that +y is the agent's initial heading. The frame is fixed for the whole episode, so an agent can
  build a consistent map from it. With ``compass=True`` the episode frame is the world frame translated to the
  start (axes aligned with the world) and ``Observation.heading`` carries the absolute heading.
- ``frame_heading`` is the agent's heading in the episode frame (0 at the start without the compass): odometry,
  not a compass.
- View features are egocentric: view 12 + k faces heading step k to the right of the agent's heading step,
  i.e. the stored absolute-order panorama (view 12 + k at absolute heading k * 30 deg) rolled by the agent's
  heading step. ``view_headings`` holds each view's exact heading relative to the agent (including the
  sub-30-degree remainder), ``view_elevations`` its elevation.
- A candidate's view index is the egocentric view that sees it best (MatterSim: nearest heading step, nearest
  elevation row); its heading and elevation are relative to the agent's current heading.

Prompts: an observation carries each prompt image's pixels (read-only), in traversal order, and nothing else of
them: the floor indices and the waypoints a prompt was drawn with are the truth, like the episode's path and
goal. The truth stays in the environment, for evaluation and teachers (``episode``, ``drawn_prompts``,
``distance_to_goal``, ``teacher_next``, ``pseudo_label``); agents get none of it.

Without a feature provider (``features=None``, e.g. the real MP3D graphs with geometry-only prompts) the view
features are a (36, 0) float32 array, so code that concatenates or projects them keeps working.

Moves: to a neighbour, or to any viewpoint the agent has *seen* (visited viewpoints and their neighbours). The
agent then travels the shortest path through its *known graph* (the edges observed from visited viewpoints):
the global planner of DUET/VPNet. Every traversed viewpoint enters the trajectory and its length; a global move
counts as one step. *Visited* viewpoints are those where the agent received an observation (the start and the
target of every move). After ``max_steps`` moves the episode ends as if the agent had stopped.
"""

from __future__ import annotations

import heapq
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple, Protocol, TypeVar

import numpy as np

from vpnav.data.episodes import Episode
from vpnav.data.prompts import SeededNoise, episode_prompt
from vpnav.errors import VpnavError
from vpnav.world.geometry import ELEVATIONS, HEADING_STEP, NUM_HEADINGS, NUM_VIEWS, elevation_of, heading_of
from vpnav.world.graph import GraphSource, NavGraph

TWO_PI = 2 * np.pi
T = TypeVar("T")


def _read_only(array: np.ndarray) -> np.ndarray:
    """Observations hand out views of the cached tables: agents must not be able to write into them."""
    array.flags.writeable = False
    return array


_VIEW_STEPS = np.arange(NUM_VIEWS) % NUM_HEADINGS
_VIEW_ROWS = np.arange(NUM_VIEWS) // NUM_HEADINGS
# _ROLL[s][j]: stored (absolute-order) view shown as egocentric view j when the agent's heading step is s.
_ROLL = _VIEW_ROWS * NUM_HEADINGS + (_VIEW_STEPS[None, :] + np.arange(NUM_HEADINGS)[:, None]) % NUM_HEADINGS
# Heading of egocentric view 12 + k relative to the agent's heading step, wrapped to (-pi, pi]; index 6 is pi.
_VIEW_BASE_HEADINGS = np.pi - np.mod(np.pi - _VIEW_STEPS * HEADING_STEP, TWO_PI)
_VIEW_AT_PI = _VIEW_STEPS == NUM_HEADINGS // 2
_VIEW_ELEVATIONS = _read_only(ELEVATIONS[_VIEW_ROWS])
_NO_FEATURES = _read_only(np.zeros((NUM_VIEWS, 0), np.float32))


def prompt_pixels(prompts: Sequence) -> tuple[np.ndarray, ...]:
    """What an agent sees of an episode's prompt images: each one's pixels (a read-only view), in order."""
    return tuple(_read_only(np.asarray(p.image).view()) for p in prompts)


class FeatureProvider(Protocol):
    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        """(36, D) float32 view features of a panorama, stored in absolute order (view 12 at heading 0)."""


def per_episode(values: Sequence[T] | None, episodes: Sequence[object], default: T, what: str) -> list[T]:
    """``values`` as a list of one value per episode (``default`` for every one when None)."""
    if values is None:
        return [default] * len(episodes)
    if len(values) != len(episodes):
        raise ValueError(f"{len(values)} {what} for {len(episodes)} episodes")
    return list(values)


class PromptProvider(Protocol):
    def get(self, episode: Episode, rotation: int = 0) -> list:
        """The episode's prompt images in traversal order: objects with the pixels as ``.image`` (S x S x 3
        uint8), such as PromptImage, which also carries what the prompt was drawn with (floor index, waypoints)."""


@dataclass(frozen=True)
class Action:
    """Move to a seen viewpoint (``viewpoint`` set) or stop (``viewpoint`` None)."""

    viewpoint: str | None = None

    @staticmethod
    def move(viewpoint: str) -> Action:
        return Action(viewpoint)

    @staticmethod
    def stop() -> Action:
        return Action(None)

    @property
    def is_stop(self) -> bool:
        return self.viewpoint is None


@dataclass
class Observation:
    """What one agent perceives at one step (positions in the episode frame, angles relative to the agent)."""

    episode_id: int | str
    scan: str
    viewpoint: str
    step: int  # moves made so far
    done: bool
    position: np.ndarray  # (3,) the agent's camera centre, episode frame
    frame_heading: float  # heading in the episode frame
    heading: float | None  # absolute heading with the compass, else None
    view_features: np.ndarray  # (36, D) float32, egocentric order
    view_headings: np.ndarray  # (36,) heading of each view relative to the agent, in (-pi, pi]
    view_elevations: np.ndarray  # (36,)
    candidate_ids: tuple[str, ...]  # navigable neighbours
    candidate_views: np.ndarray  # (K,) int, egocentric view index each neighbour is seen in
    candidate_headings: np.ndarray  # (K,) relative to the agent's heading, in (-pi, pi]
    candidate_elevations: np.ndarray  # (K,)
    candidate_distances: np.ndarray  # (K,) metres
    candidate_positions: np.ndarray  # (K, 3) episode frame
    prompts: tuple[np.ndarray, ...]  # the prompt images' pixels (S x S x 3 uint8, read-only) in traversal order


class _Edges(NamedTuple):
    """One viewpoint's outgoing edges (arrays are read-only views of the scan's tables)."""

    neighbors: np.ndarray  # (K,) viewpoint indices
    gather: np.ndarray  # (K + 1,) the neighbours then the viewpoint itself
    ids: tuple[str, ...]
    headings: np.ndarray  # (K,) absolute
    elevations: np.ndarray  # (K,)
    views: np.ndarray  # (12, K) egocentric view index per agent heading step
    lengths: np.ndarray  # (K,) metres


class _ScanTables:
    """Per-scan static tables: each viewpoint's neighbours and the geometry of its outgoing edges."""

    def __init__(self, graph: NavGraph):
        self.graph = graph
        src, dst = np.nonzero(graph.edge_mask)  # sorted by source
        delta = graph.positions[dst] - graph.positions[src]
        headings = heading_of(delta[:, 0], delta[:, 1])
        elevations = elevation_of(delta[:, 0], delta[:, 1], delta[:, 2])
        bounds = np.searchsorted(src, np.arange(len(graph) + 1))
        self._bounds = bounds
        self._dst = dst
        self._headings = headings
        self._elevations = elevations
        steps = np.mod(np.round(headings / HEADING_STEP), NUM_HEADINGS).astype(np.int64)
        rows = np.clip(np.round(elevations / np.radians(30.0)) + 1, 0, 2).astype(np.int64)
        # _views[s, e]: egocentric view index that sees edge e when the agent's heading step is s.
        self._views = rows * NUM_HEADINGS + np.mod(steps[None, :] - np.arange(NUM_HEADINGS)[:, None], NUM_HEADINGS)
        self._lengths = graph.edge_lengths[src, dst]
        # adjacency[i]: [(neighbour, edge length), ...] as Python numbers, for the planner's Dijkstra.
        pairs = list(zip(dst.tolist(), self._lengths.tolist(), strict=True))
        self.adjacency = [pairs[a:b] for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist(), strict=True)]
        for table in (self._headings, self._elevations, self._views, self._lengths):
            _read_only(table)
        self._ids = graph.ids
        self._edges: dict[int, _Edges] = {}
        # (from, to) -> (absolute heading, length) of every directed edge.
        self.edge_geometry: dict[tuple[int, int], tuple[float, float]] = dict(
            zip(zip(src.tolist(), dst.tolist(), strict=True),
                zip(headings.tolist(), self._lengths.tolist(), strict=True), strict=True))

    def edges(self, i: int) -> _Edges:
        """Viewpoint i's neighbours and the geometry of its outgoing edges (built on first use)."""
        entry = self._edges.get(i)
        if entry is None:
            a, b = self._bounds[i], self._bounds[i + 1]
            nb = self._dst[a:b]
            entry = _Edges(nb, np.append(nb, i), tuple(self._ids[j] for j in nb), self._headings[a:b],
                           self._elevations[a:b], self._views[:, a:b], self._lengths[a:b])
            self._edges[i] = entry
        return entry


@dataclass
class _AgentState:
    episode: Episode
    tables: _ScanTables
    current: int
    goal: int
    heading: float  # absolute
    frame_positions: np.ndarray  # (N, 3) every viewpoint in the episode frame
    frame_offset: float  # heading in the episode frame = absolute heading - frame_offset
    visited: np.ndarray  # (N,) bool
    visited_set: set[int]
    seen: np.ndarray  # (N,) bool
    prompts: tuple  # what the prompt provider gave (the truth: PromptImage objects with their drawn waypoints)
    prompt_pixels: tuple[np.ndarray, ...]  # what the agent sees of them
    path: list  # traversed viewpoint indices, start first
    path_headings: list
    length: float = 0.0
    steps: int = 0
    done: bool = False


class DiscreteEnv:
    """A batch of VPN episodes on navigation graphs; see the module docstring for frames and semantics."""

    def __init__(self, graphs: GraphSource, features: FeatureProvider | None = None,
                 prompts: PromptProvider | None = None, max_steps: int = 15, compass: bool = False,
                 random_heading: bool = False, seed: int = 0):
        if max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {max_steps}")
        self.graphs = graphs
        self.features = features
        self.prompts = prompts
        self.max_steps = max_steps
        self.compass = compass
        self.random_heading = random_heading
        self._rng = np.random.default_rng(seed)
        self._tables: dict[str, _ScanTables] = {}
        self._agents: list[_AgentState] = []
        self._observations: list[Observation] = []

    # --- episodes -----------------------------------------------------------------------------

    def tables(self, scan: str) -> _ScanTables:
        """The static tables of a scan, built once."""
        if scan not in self._tables:
            try:
                graph = self.graphs[scan]
            except KeyError:
                raise VpnavError(f"unknown scan {scan}: the environment has no graph for it") from None
            self._tables[scan] = _ScanTables(graph)
        return self._tables[scan]

    def reset(self, episodes: Sequence[Episode], prompt_rotations: Sequence[int] | None = None,
              prompt_noises: Sequence[SeededNoise | None] | None = None) -> list[Observation]:
        """Start one agent per episode at its first viewpoint; returns their first observations. Episode i's
        prompt is turned by ``prompt_rotations[i]`` degrees and drawn with ``prompt_noises[i]`` (training
        augmentation; None: clean)."""
        rotations = per_episode(prompt_rotations, episodes, 0, "prompt rotations")
        noises = per_episode(prompt_noises, episodes, None, "prompt noises")
        if self.random_heading:
            headings = self._rng.uniform(0.0, TWO_PI, size=len(episodes))
        else:
            headings = np.mod([e.heading for e in episodes], TWO_PI)
        self._agents = [self._start(e, float(h), r, n)
                        for e, h, r, n in zip(episodes, headings, rotations, noises, strict=True)]
        self._observations = [self._observe(a) for a in self._agents]
        return list(self._observations)

    def replace(self, i: int, episode: Episode, prompt_rotation: int = 0) -> Observation:
        """Start a new episode in slot i (the others keep running); returns its first observation."""
        heading = self._rng.uniform(0.0, TWO_PI) if self.random_heading else float(np.mod(episode.heading, TWO_PI))
        self._agents[i] = self._start(episode, heading, prompt_rotation)
        self._observations[i] = self._observe(self._agents[i])
        return self._observations[i]

    def _start(self, episode: Episode, heading: float, rotation: int, noise: SeededNoise | None = None
               ) -> _AgentState:
        tables = self.tables(episode.scan)
        graph = tables.graph
        start, goal = graph.idx(episode.path[0]), graph.idx(episode.path[-1])
        visited = np.zeros(len(graph), bool)
        seen = np.zeros(len(graph), bool)
        visited[start] = seen[start] = True
        seen[tables.edges(start).neighbors] = True
        offset = 0.0 if self.compass else heading
        c, s = np.cos(offset), np.sin(offset)
        frame = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # p_episode = (p - origin) @ frame
        frame_positions = (graph.positions - graph.positions[start]) @ frame
        prompts = tuple(episode_prompt(self.prompts, episode, rotation, noise)) if self.prompts is not None else ()
        return _AgentState(episode, tables, start, goal, heading, frame_positions, offset, visited, {start}, seen,
                           prompts, prompt_pixels(prompts), [start], [heading])

    @property
    def num_agents(self) -> int:
        return len(self._agents)

    @property
    def observations(self) -> list[Observation]:
        """The latest observation of every agent."""
        return list(self._observations)

    def dones(self) -> list[bool]:
        return [a.done for a in self._agents]

    # --- stepping -----------------------------------------------------------------------------

    def step(self, actions: Sequence[Action | None]) -> tuple[list[Observation], list[bool], list[dict[str, Any]]]:
        """Apply one action per agent (ignored, may be None, for finished agents).

        Returns the new observations, the done flags, and per agent an info dict: ``traversed`` (viewpoint ids
        entered this step, in order), ``distance`` (metres travelled this step) and ``ended`` (None, "stop" or
        "max_steps"). A move to a viewpoint the agent has not seen raises ValueError.
        """
        if len(actions) != len(self._agents):
            raise ValueError(f"{len(actions)} actions for {len(self._agents)} agents")
        infos = []
        for i, (agent, action) in enumerate(zip(self._agents, actions, strict=True)):
            if agent.done:
                infos.append({"traversed": [], "distance": 0.0, "ended": None})
                continue
            if action is None:
                raise ValueError(f"agent {i} (episode {agent.episode.path_id}) is running and got no action")
            infos.append(self._apply(agent, action))
            self._observations[i] = self._observe(agent)
        return list(self._observations), self.dones(), infos

    def _apply(self, agent: _AgentState, action: Action) -> dict[str, Any]:
        if action.viewpoint is None:  # stop
            agent.done = True
            return {"traversed": [], "distance": 0.0, "ended": "stop"}
        path = self._route(agent, action.viewpoint)
        geometry = agent.tables.edge_geometry
        distance = 0.0
        for a, b in zip(path[:-1], path[1:], strict=True):
            heading, length = geometry[a, b]
            agent.path.append(b)
            agent.path_headings.append(heading)
            distance += length
        agent.length += distance
        agent.heading = heading
        agent.current = path[-1]
        agent.visited[agent.current] = True
        agent.visited_set.add(agent.current)
        agent.seen[agent.tables.edges(agent.current).neighbors] = True
        agent.steps += 1
        ended = None
        if agent.steps >= self.max_steps:
            agent.done = True
            ended = "max_steps"
        ids = agent.tables.graph.ids
        return {"traversed": [ids[j] for j in path[1:]], "distance": distance, "ended": ended}

    def _route(self, agent: _AgentState, viewpoint: str) -> list[int]:
        """Shortest path (viewpoint indices, current first) to a seen viewpoint through the known graph."""
        graph = agent.tables.graph
        target = graph.index.get(viewpoint)
        if target is None:
            raise ValueError(f"move to {viewpoint}: not a viewpoint of scan {graph.scan}")
        if not agent.seen[target]:
            raise ValueError(f"move to {viewpoint}: the agent of episode {agent.episode.path_id} has not seen it")
        if target == agent.current:
            raise ValueError(f"move to {viewpoint}: the agent of episode {agent.episode.path_id} is already there")
        if (agent.current, target) in agent.tables.edge_geometry:
            return [agent.current, target]
        # Dijkstra over the known graph: an edge is known when one of its ends has been visited.
        visited = agent.visited_set
        adjacency = agent.tables.adjacency
        best = {agent.current: 0.0}
        previous: dict[int, int] = {}
        heap = [(0.0, agent.current)]
        while heap:
            distance, node = heapq.heappop(heap)
            if node == target:
                break
            if distance > best[node]:
                continue
            node_visited = node in visited
            for neighbor, length in adjacency[node]:
                if node_visited or neighbor in visited:
                    candidate = distance + length
                    if candidate < best.get(neighbor, np.inf):
                        best[neighbor] = candidate
                        previous[neighbor] = node
                        heapq.heappush(heap, (candidate, neighbor))
        route = [target]
        while route[-1] != agent.current:
            route.append(previous[route[-1]])
        return route[::-1]

    def _observe(self, agent: _AgentState) -> Observation:
        graph = agent.tables.graph
        cur = agent.current
        edges = agent.tables.edges(cur)
        heading = agent.heading
        exact = heading / HEADING_STEP
        nearest = round(exact)
        step = nearest % NUM_HEADINGS
        remainder = (exact - nearest) * HEADING_STEP  # in [-15, 15] degrees
        view_headings = _VIEW_BASE_HEADINGS - remainder
        if remainder < 0:
            view_headings[_VIEW_AT_PI] -= TWO_PI
        if self.features is None:
            features = _NO_FEATURES
        else:
            features = np.asarray(self.features.get(agent.episode.scan, graph.ids[cur]))[_ROLL[step]]
        frame_positions = agent.frame_positions[edges.gather]
        return Observation(
            episode_id=agent.episode.path_id,
            scan=agent.episode.scan,
            viewpoint=graph.ids[cur],
            step=agent.steps,
            done=agent.done,
            position=frame_positions[-1],
            frame_heading=(heading - agent.frame_offset) % TWO_PI,
            heading=heading if self.compass else None,
            view_features=features,
            view_headings=view_headings,
            view_elevations=_VIEW_ELEVATIONS,
            candidate_ids=edges.ids,
            candidate_views=edges.views[step],
            candidate_headings=np.pi - np.mod((np.pi + heading) - edges.headings, TWO_PI),
            candidate_elevations=edges.elevations,
            candidate_distances=edges.lengths,
            candidate_positions=frame_positions[:-1],
            prompts=agent.prompt_pixels,
        )

    # --- the truth (evaluation, teachers) -----------------------------------------------------------

    def episode(self, i: int) -> Episode:
        return self._agents[i].episode

    def drawn_prompts(self, i: int) -> tuple:
        """Agent i's prompt images as the prompt provider gave them (PromptImage: with the floor index and the
        waypoints they were drawn with); its observations carry only their pixels."""
        return self._agents[i].prompts

    def trajectory(self, i: int) -> list[str]:
        """Every viewpoint agent i has traversed, the start first."""
        agent = self._agents[i]
        return [agent.tables.graph.ids[j] for j in agent.path]

    def trajectory_length(self, i: int) -> float:
        """Metres agent i has travelled."""
        return self._agents[i].length

    def prediction(self, i: int) -> dict:
        """Agent i's trajectory in the R2R submission format (absolute heading per point, elevation 0)."""
        agent = self._agents[i]
        ids = agent.tables.graph.ids
        return {"instr_id": f"{agent.episode.path_id}_0",
                "trajectory": [[ids[j], float(h), 0.0] for j, h in zip(agent.path, agent.path_headings, strict=True)]}

    def visited(self, i: int) -> list[str]:
        """Viewpoints where agent i has received an observation, in graph order."""
        agent = self._agents[i]
        return [agent.tables.graph.ids[j] for j in np.flatnonzero(agent.visited)]

    def seen(self, i: int) -> list[str]:
        """Viewpoints agent i may move to or through: visited ones and their neighbours, in graph order."""
        agent = self._agents[i]
        return [agent.tables.graph.ids[j] for j in np.flatnonzero(agent.seen)]

    def distance_to_goal(self, i: int) -> float:
        """Shortest-path distance (full graph) from agent i's viewpoint to its goal."""
        agent = self._agents[i]
        return float(agent.tables.graph.distances[agent.current, agent.goal])

    def teacher_next(self, i: int) -> str | None:
        """Next viewpoint on the full-graph shortest path from agent i to its goal; None at the goal (stop)."""
        agent = self._agents[i]
        if agent.current == agent.goal:
            return None
        graph = agent.tables.graph
        return graph.ids[graph.shortest_path(agent.current, agent.goal)[1]]

    def reference_next(self, i: int) -> str | None:
        """The next viewpoint of agent i's reference path after the moves it made (behaviour cloning's action,
        for a rollout that follows the path); None at its end (stop)."""
        agent = self._agents[i]
        path = agent.episode.path
        return path[agent.steps + 1] if agent.steps + 1 < len(path) else None

    def pseudo_label(self, i: int) -> str | None:
        """DAgger's pseudo label: the seen viewpoint n minimising d(current, n) + d(n, goal); None at the goal.

        Distances are full-graph shortest paths. The choice is among the seen viewpoints not yet visited (the
        global action space of DUET/VPNet, which masks visited and current nodes); only when every seen
        viewpoint is visited does it fall back to the visited ones other than the current. Ties (to 1e-6 m) go to
        the viewpoint nearer the agent (the next node along a shortest path rather than a farther one, which the
        known graph may only reach by a detour), then to the first in graph order.
        """
        agent = self._agents[i]
        if agent.current == agent.goal:
            return None
        graph = agent.tables.graph
        options = np.flatnonzero(agent.seen & ~agent.visited)
        if options.size == 0:
            options = np.flatnonzero(agent.visited)
            options = options[options != agent.current]
        from_agent = graph.distances[agent.current, options]
        total = np.round(from_agent + graph.distances[options, agent.goal], 6)
        best = options[np.lexsort((options, from_agent, total))[0]]
        return graph.ids[best]
