"""ETPNav's high-level environment: the continuous simulator seen through a topological map, so that a policy of
the discrete setting (VPNet, its trainer and agent) navigates the continuous one unchanged.

Each high-level step, a waypoint source (the learned predictor or the geometric baseline) reads the agent's depth
panorama, and the map (vpnav.agents.topomap.TopoMap) gains a node where the agent stands and ghosts for the
places it sees. (A source with ``true_waypoints``, vpnav.eval.waypoints.TrueWaypoints, reads the grid at the
agent's true pose instead: the truth, for the evaluation that splits the loss between predictor and policy.)
The observation is the discrete setting's (vpnav.env.discrete.Observation) at the current node: its panorama's
views with their features, and as candidates the places joined to it (nodes along its edges, ghosts seen from
it), named by keys that stay when a ghost becomes a node ("g<ghost>"; the start and nodes that took no ghost's
place are "n<node>"). Acting on a place travels the known graph to the node nearest it and walks there with the
PointController's low-level actions, rendering nothing on the way; with ``teleport`` (ETPNav's training
shortcut) the agent is set down there instead. Stop is VLN-CE's STOP. After ``max_steps`` high-level steps the
agent stops.

The truth stays in the continuous environment: ``pseudo_label``, ``reference_next`` and ``distance_to_goal``
(the trainer's teachers, success) read its geodesic distance field; the observations carry none of it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from vpnav.agents.topomap import MERGE_RADIUS, PointController, TopoMap, waypoint_positions
from vpnav.data.episodes import STOP, ContinuousEpisode
from vpnav.data.prompts import SeededNoise
from vpnav.env.continuous import ContinuousEnv, ContinuousObservation
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError
from vpnav.world.geometry import heading_of, wrap_angle

MAX_HIGH_LEVEL_STEPS = 15  # ETPNav's
ACTIONS_PER_MOVE = 120  # low-level actions one high-level move may spend
TEACHER_STOP = 1.5  # metres: the teacher stops this near the goal (ETPNav's; well inside the 3 m success radius)
TEACHER_PROGRESS = 0.25  # metres: ... or when no place is at least this much nearer the goal than the agent
TEACHER_GIVE_UP = 3.0  # ... unless the agent is farther than this (the success radius): then it goes on
TWO_PI = 2 * np.pi


class WaypointSource(Protocol):
    def predict_waypoints(self, rgb: np.ndarray | None, depth: np.ndarray) -> list[np.ndarray]:
        """(K, 2) waypoints (angle relative to the agent, clockwise; distance in metres) of every panorama."""


@dataclass
class _Episode:
    """What the high-level environment keeps of one agent's episode."""

    topomap: TopoMap
    current: int = 0  # the node the agent is at
    steps: int = 0  # high-level steps made
    done: bool = False
    visited: list[int] = field(default_factory=list)  # nodes in visit order
    observation: Observation | None = None
    floors: dict[tuple[float, ...], float] = field(default_factory=dict)  # _ghost_floors' heights by walk (the
    # approach node's x y z, the ghost's x y): a ghost's walk is walked again only when it merges or gains a nearer
    # node. Agents of one episode (training's twin rollouts) share it: a walk depends only on the episode's frame
    moves: list[str] = field(default_factory=list)  # the places acted on so far ("stop" for a stop)
    labels: dict[tuple[str, ...], str | None] = field(default_factory=dict)  # the pseudo label after each sequence
    # of moves, shared by the agents of one episode: agents that made the same moves stand in the same state

    def key(self, node: int) -> str:
        replaced = self.topomap.replaced.get(node)
        return f"n{node}" if replaced is None else f"g{replaced}"

    def place(self, key: str) -> tuple[str, int] | None:
        """("node" | "ghost", id) of a key (None when the map has no such place now)."""
        kind, number = key[:1], key[1:]
        if not number.isdigit():
            return None
        if kind == "g" and int(number) in self.topomap.ghosts:
            return "ghost", int(number)
        for node in range(self.topomap.num_nodes):
            if self.key(node) == key:
                return "node", node
        return None


class TopoEnv:
    """A batch of agents in a ContinuousEnv acting on the places of their topological maps (module docstring)."""

    def __init__(self, env: ContinuousEnv, waypoints: WaypointSource, max_steps: int = MAX_HIGH_LEVEL_STEPS,
                 teleport: bool = False, actions_per_move: int = ACTIONS_PER_MOVE):
        if max_steps < 1:
            raise VpnavError("the high-level environment needs at least one step")
        self.env = env
        self.waypoints = waypoints
        self.max_steps = max_steps
        self.teleport = teleport
        self.actions_per_move = actions_per_move
        self._episodes: list[_Episode] = []

    @property
    def prompts(self) -> Any:
        return self.env.prompts

    @property
    def num_agents(self) -> int:
        return len(self._episodes)

    # --- reset / step -----------------------------------------------------------------------------------

    def reset(self, episodes: Sequence[ContinuousEpisode], prompt_rotations: Sequence[int] | None = None,
              prompt_noises: Sequence[SeededNoise | None] | None = None) -> list[Observation]:
        observations = self.env.reset(episodes, prompt_rotations, prompt_noises)
        shared: dict[int, tuple[dict, dict]] = {}  # an episode's walk heights and labels, shared by its agents
        self._episodes = []
        for e in episodes:
            floors, labels = shared.setdefault(id(e), ({}, {}))
            self._episodes.append(_Episode(TopoMap(), floors=floors, labels=labels))
        self._arrive(list(range(len(episodes))), observations, [None] * len(episodes))
        return self.observations()

    def observations(self) -> list[Observation]:
        return [e.observation for e in self._episodes if e.observation is not None]

    def dones(self) -> list[bool]:
        return [e.done for e in self._episodes]

    def step(self, actions: Sequence[Action | None]) -> tuple[list[Observation], list[bool], list[dict]]:
        """One high-level action per agent (None, or any action of a finished agent, is ignored)."""
        if len(actions) != len(self._episodes):
            raise VpnavError(f"step got {len(actions)} actions for {len(self._episodes)} agents")
        stops: list[int] = []
        movers: dict[int, int] = {}  # agent -> the node its trip leaves from
        controllers: dict[int, PointController] = {}
        for i, action in enumerate(actions):
            episode = self._episodes[i]
            if action is None or episode.done:
                continue
            episode.steps += 1
            episode.moves.append("stop" if action.is_stop else str(action.viewpoint))
            if action.is_stop:
                stops.append(i)
                continue
            place = episode.place(str(action.viewpoint))
            if place is None:
                raise VpnavError(f"agent {i} moved to {action.viewpoint!r}, not a place of its map")
            start, points, target = self._trip(episode, *place)
            movers[i] = start
            if self.teleport and self.env.teleport(i, self._landing(i, episode, *place)):
                continue
            controllers[i] = PointController()
            controllers[i].go(points)
        self._walk(controllers)
        ending = set(stops) | {i for i in movers if self._episodes[i].steps >= self.max_steps}
        dones = self.env.move([STOP if i in ending else None for i in range(len(self._episodes))])
        arrived = [i for i in movers if not dones[i]]
        observations = self.env.observations()
        self._arrive(arrived, observations, [movers[i] for i in arrived])
        for i in [*stops, *movers]:
            self._episodes[i].done = dones[i]
            self._episodes[i].observation = self._observe(i, observations[i])
        return self.observations(), self.dones(), [self.info(i) for i in range(len(self._episodes))]

    def _trip(self, episode: _Episode, kind: str, place: int) -> tuple[int, list[np.ndarray], np.ndarray]:
        """The node a trip to a place leaves from, the points it walks through (episode frame, x y) and its end."""
        topomap = episode.topomap
        if kind == "ghost":
            start, target = topomap.approach(place), topomap.ghosts[place].position
        else:
            start, target = place, topomap.node_positions[place][:2]
        chain = topomap.route(episode.current, start) or [episode.current]
        points = [topomap.node_positions[n][:2] for n in chain[1:]] + [np.asarray(target, np.float64)]
        return chain[-1], points, np.asarray(target, np.float64)

    def _landing(self, i: int, episode: _Episode, kind: str, place: int) -> np.ndarray:
        """Where a teleport to a place sets agent i down (episode frame): a node where it stood, a ghost on the
        floor a walk to it reaches (``_ghost_floors``)."""
        if kind != "ghost":
            return episode.topomap.node_positions[place]
        return self._ghost_floors(i, episode, [place], [episode.topomap.approach(place)])[0]

    def _ghost_floors(self, i: int, episode: _Episode, ghosts: list[int], approach: list[int]) -> np.ndarray:
        """(n, 3) episode-frame places of ghosts for the teachers and teleports (the environment's truth): each
        ghost's (x, y) at the height where a straight walk from its approach node (``approach``, the
        TopoMap.approach of each) ends, when that walk ends within MERGE_RADIUS of it (the floor the walk
        reaches, up or down stairs), else at the node's height."""
        if not ghosts:
            return np.zeros((0, 3))
        topomap = episode.topomap
        positions = np.array([topomap.ghosts[g].position for g in ghosts], np.float64)
        keys = [(*map(float, topomap.node_positions[n]), float(x), float(y))
                for n, (x, y) in zip(approach, positions, strict=True)]
        new = [k for k, key in enumerate(keys) if key not in episode.floors]
        if new:
            starts = np.array([topomap.node_positions[approach[k]] for k in new])
            ends = self.env.walk_end(i, starts, positions[new])
            reached = np.linalg.norm(ends[:, :2] - positions[new], axis=1) <= MERGE_RADIUS  # False on NaN rows
            for k, z in zip(new, np.where(reached, ends[:, 2], starts[:, 2]), strict=True):
                episode.floors[keys[k]] = float(z)
        return np.column_stack([positions, [episode.floors[key] for key in keys]])

    def _walk(self, controllers: dict[int, PointController]) -> None:
        """Drive the agents with controllers until each has arrived, given up, or spent its actions."""
        dones = self.env.dones()
        for _ in range(self.actions_per_move):
            codes: list[int | None] = [None] * len(self._episodes)
            for i, controller in list(controllers.items()):
                position, heading = self.env.pose(i)
                code = None if dones[i] else controller.next_action(position, heading)
                if code is None:
                    del controllers[i]
                codes[i] = code
            if not controllers:
                return
            dones = self.env.move(codes)

    def _arrive(self, agents: list[int], observations: list[ContinuousObservation],
                came_from: list[int | None]) -> None:
        """Each agent's map after it arrived: at a node within the merge radius it is back there, else the map
        gains a node where it stands, with its panorama's waypoints."""
        if not agents:
            return
        truth = getattr(self.waypoints, "true_waypoints", None)  # the truth's waypoints (evaluation), by name
        if truth is not None:
            predicted = truth(self.env, agents)
        else:  # once per panorama: agents at the same pose (twin rollouts) see the same
            rows, firsts = self.env.same_views(agents)
            depth = np.stack([observations[i].depth for i in firsts])
            rgb = np.stack([observations[i].rgb for i in firsts])
            once = self.waypoints.predict_waypoints(rgb, depth)
            predicted = [once[r] for r in rows]
        for i, waypoints, origin in zip(agents, predicted, came_from, strict=True):
            obs, episode = observations[i], self._episodes[i]
            known = episode.topomap.nearest_node(obs.position[:2]) if episode.topomap.num_nodes else None
            if known is not None:
                episode.current = known
            else:
                waypoints = np.asarray(waypoints, np.float64).reshape(-1, 2)
                points = waypoint_positions(obs.position, obs.frame_heading, waypoints[:, 0], waypoints[:, 1])
                views = np.round(np.mod(waypoints[:, 0], TWO_PI) / (TWO_PI / len(obs.view_features))).astype(int)
                features = obs.view_features[views % len(obs.view_features)]
                episode.current = episode.topomap.add_node(obs.position, obs.view_features, points, features, origin)
            episode.visited.append(episode.current)
            episode.observation = self._observe(i, obs)

    def _observe(self, i: int, obs: ContinuousObservation) -> Observation:
        """The discrete-setting observation of agent i at its current node."""
        episode = self._episodes[i]
        topomap, node = episode.topomap, episode.current
        here = topomap.node_positions[node]
        keys, positions = [], []
        for a, b in sorted(topomap.edges):
            if node in (a, b):
                other = b if a == node else a
                keys.append(episode.key(other))
                positions.append(topomap.node_positions[other])
        for ghost in topomap.ghost_ids():
            if node in topomap.ghosts[ghost].nodes:
                keys.append(f"g{ghost}")
                positions.append(np.append(topomap.ghosts[ghost].position, here[2]))
        positions_a = np.asarray(positions, np.float64).reshape(-1, 3)
        delta = positions_a - here
        horizontal = np.hypot(delta[:, 0], delta[:, 1])
        angles = np.asarray(wrap_angle(heading_of(delta[:, 0], delta[:, 1]) - obs.frame_heading), np.float64)
        num_views = len(obs.view_headings)
        views = np.round(np.mod(angles, TWO_PI) / (TWO_PI / num_views)).astype(np.int64) % num_views
        return Observation(
            episode_id=obs.episode_id, scan=obs.scan, viewpoint=episode.key(node), step=episode.steps,
            done=episode.done, position=_read_only(here.copy()), frame_heading=obs.frame_heading,
            heading=obs.heading, view_features=obs.view_features, view_headings=obs.view_headings,
            view_elevations=_read_only(np.zeros(num_views)), candidate_ids=tuple(keys),
            candidate_views=_read_only(views), candidate_headings=_read_only(angles.reshape(-1)),
            candidate_elevations=_read_only(np.arctan2(delta[:, 2], np.maximum(horizontal, 1e-9))),
            candidate_distances=_read_only(np.linalg.norm(delta, axis=1)),
            candidate_positions=_read_only(positions_a), prompts=obs.prompts)

    def info(self, i: int) -> dict[str, Any]:
        return {"steps": self._episodes[i].steps, "done": self._episodes[i].done, **self.env.info(i)}

    # --- the truth (teachers, metrics) ------------------------------------------------------------------

    def episode(self, i: int) -> ContinuousEpisode:
        return self.env.episode(i)

    def drawn_prompts(self, i: int) -> tuple:
        return self.env.drawn_prompts(i)

    def distance_to_goal(self, i: int) -> float:
        return self.env.distance_to_goal(i)

    def pseudo_label(self, i: int) -> str | None:
        """The place on the shortest way to the goal: the ghost (else, when there is none, a node other than the
        current one) minimising the known-graph trip to it plus its geodesic distance to the goal; None (stop)
        within TEACHER_STOP of the goal, or when no place is TEACHER_PROGRESS nearer the goal and the agent is
        within TEACHER_GIVE_UP of it (farther out stopping fails for sure, so the teacher goes on to the best
        place). Computed once for the agents of an episode that made the same moves (twin rollouts in step)."""
        episode = self._episodes[i]
        moves = tuple(episode.moves)
        if moves not in episode.labels:
            episode.labels[moves] = self._pseudo_label(i)
        return episode.labels[moves]

    def _pseudo_label(self, i: int) -> str | None:
        episode = self._episodes[i]
        topomap = episode.topomap
        here = self.env.distance_to_goal(i)
        if here <= TEACHER_STOP:
            return None
        from_here = topomap.node_distances(episode.current)
        keys, points, trips = [], [], []
        ghosts = topomap.ghost_ids()
        approach = [topomap.approach(ghost) for ghost in ghosts]
        ends = self._ghost_floors(i, episode, ghosts, approach)  # each ghost on the floor a walk to it reaches
        for ghost, start, end in zip(ghosts, approach, ends, strict=True):
            leg = np.linalg.norm(topomap.ghosts[ghost].position - topomap.node_positions[start][:2])
            keys.append(f"g{ghost}")
            points.append(end)
            trips.append(from_here[start] + leg)
        if not keys:
            for node in range(topomap.num_nodes):
                if node != episode.current:
                    keys.append(episode.key(node))
                    points.append(topomap.node_positions[node])
                    trips.append(from_here[node])
        if not keys:
            return None
        world = self.env.to_world(i, np.array(points)[:, :2])
        origin_z = self.env.world_position(i)[2] - self.env.pose(i)[0][2]
        to_goal = self.env.goal_field(i)(np.column_stack([world, np.array(points)[:, 2] + origin_z]))
        if not np.any(to_goal <= here - TEACHER_PROGRESS) and here <= TEACHER_GIVE_UP:
            return None
        total = np.round(np.asarray(trips) + to_goal, 6)
        best = np.lexsort((np.arange(len(keys)), np.asarray(trips), total))[0]
        return keys[best] if np.isfinite(total[best]) else None

    def reference_next(self, i: int) -> str | None:
        """The teacher-forced rollout's action (behaviour cloning): the pseudo label, as ETPNav's teacher."""
        return self.pseudo_label(i)


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array
