"""ETPNav's topological map and its low-level controller, for waypoint-based agents in the continuous setting.

The map, in the agent's episode frame:
- every high-level step adds a *node* where the agent stands, with its panorama's view features;
- each waypoint predicted there (an angle and a distance from the agent) becomes a point: within MERGE_RADIUS
  of a node it becomes an edge to that node (of the new node itself: nothing); else within MERGE_RADIUS of a
  *ghost* (a place seen, not visited) it merges into that ghost (the ghost moves to the mean of its points, and
  the views that saw it are averaged into its feature); else it is a new ghost, joined to the node;
- a node added within MERGE_RADIUS of a ghost takes that ghost's place (its edges become the node's).
Going to a ghost: travel the known graph (nodes and their edges) to the node nearest the ghost among those
joined to it, then turn to it and walk (the controller below); once there, the new node replaces the ghost.

The controller (`PointController`) turns the agent to face a target within half a turn and steps forward until
it is within REACHED of it. A forward step that does not move the agent (a collision) starts ETPNav's "try
out": turn TRY_OUT_TURNS turns to one side, take TRY_OUT_STEPS steps forward (sliding along what it meets), turn
back, and head for the target again. The first half of MAX_TRY_OUTS tries in a row go right (45 degrees, then
90), the others left, so the sidesteps add up around an obstacle; then the target is given up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from vpnav.data.episodes import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT
from vpnav.env.continuous import action_towards

MERGE_RADIUS = 0.5  # metres (ETPNav's)
REACHED = 0.2  # the controller is at its target this near (metres)
TRY_OUT_TURNS = 3  # turns of a try-out sidestep (3 x 15 = 45 degrees), more on every second try
TRY_OUT_STEPS = 2  # forward steps of a try-out sidestep
MAX_TRY_OUTS = 6
STUCK = 0.02  # a forward step that moves less than this collided (metres)


def waypoint_positions(position: np.ndarray, heading: float, angles: np.ndarray, distances: np.ndarray
                       ) -> np.ndarray:
    """(K, 2) episode-frame points of waypoints at `angles` (relative to `heading`, clockwise) and `distances`."""
    absolute = heading + np.asarray(angles, np.float64)
    d = np.asarray(distances, np.float64)
    return np.asarray(position, np.float64)[:2] + np.column_stack([np.sin(absolute) * d, np.cos(absolute) * d])


@dataclass
class Ghost:
    """A place seen but not visited: the mean of the waypoints merged into it and the features that saw it."""

    points: list[np.ndarray]
    features: list[np.ndarray]
    nodes: set[int] = field(default_factory=set)  # the nodes it was seen from
    _position: np.ndarray | None = field(default=None, repr=False)  # the mean of points, kept until one more comes

    def add(self, point: np.ndarray, feature: np.ndarray, node: int) -> None:
        """One more sighting: a waypoint merged into the ghost, the feature of the view that saw it, from node."""
        self.points.append(point)
        self.features.append(feature)
        self.nodes.add(node)
        self._position = None

    @property
    def position(self) -> np.ndarray:
        if self._position is None:  # read at every distance the map measures: kept between sightings
            self._position = np.mean(self.points, axis=0)
            self._position.flags.writeable = False
        return self._position

    @property
    def feature(self) -> np.ndarray:
        return np.mean(self.features, axis=0)


class TopoMap:
    """Nodes (visited places), ghosts (seen places) and the edges between them, in one episode frame."""

    def __init__(self, merge_radius: float = MERGE_RADIUS):
        self.merge_radius = merge_radius
        self.node_positions: list[np.ndarray] = []  # (3,) each
        self.node_features: list[np.ndarray] = []  # (V, D) each
        self.edges: set[tuple[int, int]] = set()  # node pairs, smaller id first
        self.ghosts: dict[int, Ghost] = {}
        self.replaced: dict[int, int] = {}  # node -> the ghost whose place it took
        self._next_ghost = 0

    @property
    def num_nodes(self) -> int:
        return len(self.node_positions)

    def ghost_ids(self) -> list[int]:
        return sorted(self.ghosts)

    def add_node(self, position: np.ndarray, features: np.ndarray, waypoints: np.ndarray,
                 waypoint_features: np.ndarray, came_from: int | None = None) -> int:
        """Add the node where the agent stands, with its view features (V, D), the (K, 2) waypoint points it
        predicts there and a (K, D) feature for each (the view that saw it); `came_from` is the node it walked
        from (joined to the new one). Returns the new node's id."""
        position = np.asarray(position, np.float64)
        node = self.num_nodes
        self.node_positions.append(position)
        self.node_features.append(np.asarray(features))
        if came_from is not None:
            self._join(came_from, node)
        replaced = self._nearest_ghost(position[:2])
        if replaced is not None:
            self.replaced[node] = replaced
            for other in self.ghosts.pop(replaced).nodes:
                self._join(other, node)
        for point, feature in zip(np.asarray(waypoints, np.float64).reshape(-1, 2), waypoint_features, strict=True):
            self._place(node, point, np.asarray(feature))
        return node

    def _place(self, node: int, point: np.ndarray, feature: np.ndarray) -> None:
        near_node = self._nearest_node(point)
        if near_node is not None:  # the place of a node (the new one's own: nothing to add)
            self._join(node, near_node)
            return
        ghost = self._nearest_ghost(point)
        if ghost is None:
            ghost = self._next_ghost
            self._next_ghost += 1
            self.ghosts[ghost] = Ghost([], [])
        self.ghosts[ghost].add(point, feature, node)

    def _join(self, a: int, b: int) -> None:
        if a != b:
            self.edges.add((min(a, b), max(a, b)))

    def nearest_node(self, point: np.ndarray) -> int | None:
        """The node within the merge radius of an (x, y) point, the nearest one (None: none so near)."""
        return self._nearest_node(point)

    def _nearest_node(self, point: np.ndarray) -> int | None:
        positions = np.array([p[:2] for p in self.node_positions])
        d = np.linalg.norm(positions - point, axis=1)
        best = int(np.argmin(d))
        return best if d[best] <= self.merge_radius else None

    def _nearest_ghost(self, point: np.ndarray) -> int | None:
        if not self.ghosts:
            return None
        ids = self.ghost_ids()
        d = np.linalg.norm(np.array([self.ghosts[g].position for g in ids]) - point, axis=1)
        best = int(np.argmin(d))
        return ids[best] if d[best] <= self.merge_radius else None

    def _graph(self) -> csr_matrix:
        """The node edges as a sparse graph of their Euclidean lengths."""
        n = self.num_nodes
        pairs = np.array(sorted(self.edges), dtype=np.int64).reshape(-1, 2)
        positions = np.array(self.node_positions).reshape(-1, 3)
        lengths = np.linalg.norm(positions[pairs[:, 0]] - positions[pairs[:, 1]], axis=1)
        return csr_matrix((np.maximum(lengths, 1e-6), (pairs[:, 0], pairs[:, 1])), shape=(n, n))

    def node_distances(self, start: int) -> np.ndarray:
        """(n,) lengths of the shortest chains of nodes from `start` to every node (inf: not joined)."""
        return np.asarray(dijkstra(self._graph(), directed=False, indices=start))

    def route(self, start: int, goal: int) -> list[int]:
        """The shortest chain of nodes from `start` to `goal` over the node edges (Euclidean edge lengths)."""
        if start == goal:
            return [start]
        _, previous = dijkstra(self._graph(), directed=False, indices=goal, return_predecessors=True)
        if previous[start] < 0:
            return []
        chain = [start]
        while chain[-1] != goal:
            chain.append(int(previous[chain[-1]]))
        return chain

    def approach(self, ghost: int) -> int:
        """The node a trip to `ghost` leaves from: the one nearest it among the nodes that saw it."""
        seen_from = sorted(self.ghosts[ghost].nodes)
        d = [np.linalg.norm(self.node_positions[n][:2] - self.ghosts[ghost].position) for n in seen_from]
        return seen_from[int(np.argmin(d))]


class PointController:
    """Drives one agent to episode-frame points with low-level actions (see the module docstring)."""

    def __init__(self, reached: float = REACHED):
        self.reached = reached
        self.targets: list[np.ndarray] = []
        self._plan: list[int] = []
        self._last_position: np.ndarray | None = None
        self._last_action: int | None = None
        self.try_outs = 0

    def go(self, points: list[np.ndarray]) -> None:
        """Visit `points` (x, y) in order."""
        self.targets = [np.asarray(p, np.float64)[:2] for p in points]
        self._plan = []
        self.try_outs = 0

    @property
    def busy(self) -> bool:
        return bool(self.targets or self._plan)

    def next_action(self, position: np.ndarray, heading: float) -> int | None:
        """The next low-level action from the agent's episode-frame position and heading; None when every target
        is reached or given up."""
        position = np.asarray(position, np.float64)[:2]
        collided = (self._last_action == MOVE_FORWARD and self._last_position is not None
                    and np.linalg.norm(position - self._last_position) < STUCK)
        self._last_position = position
        if collided and not self._plan and self.targets:
            self.try_outs += 1
            if self.try_outs > MAX_TRY_OUTS:
                self.targets.pop(0)
                self.try_outs = 0
            else:
                right = self.try_outs <= MAX_TRY_OUTS // 2
                side, back = (TURN_RIGHT, TURN_LEFT) if right else (TURN_LEFT, TURN_RIGHT)
                turns = TRY_OUT_TURNS * (1 if (self.try_outs - 1) % (MAX_TRY_OUTS // 2) == 0 else 2)
                self._plan = [side] * turns + [MOVE_FORWARD] * TRY_OUT_STEPS + [back] * turns
        if self._plan:
            self._last_action = self._plan.pop(0)
            return self._last_action
        while self.targets and np.linalg.norm(self.targets[0] - position) < self.reached:
            self.targets.pop(0)
            self.try_outs = 0
        if not self.targets:
            self._last_action = None
            return None
        self._last_action = action_towards(self.targets[0] - position, heading)
        return self._last_action
