"""Walkable occupancy grid of a scene and geodesic distance on it, cached on disk with the world.

The grid covers the scene's footprint in square cells of `resolution` metres. A column of cells may hold several
walking surfaces (the storeys, the steps of a flight above the floor under it); each walkable surface is a node.
A surface is walkable for the continuous agent (a cylinder of radius 0.1 m and height 1.5 m) when
- vertical rays find it: a horizontal face one may stand on (floor or stairs when the mesh is labelled);
- nothing lies less than the agent's height above it in its column (no table top, no low ceiling, no solid step),
  and the first surface above it does not face up (it is not inside a solid box such as a wall or a cupboard);
- no part of the mesh lies within the agent's radius of the cell at a height the body occupies, i.e. between
  `max_climb` and `height` above the surface (walls, furniture, railings, the side of a flight).
Nodes of neighbouring cells are joined when their heights differ by at most `max_climb` (a stair riser is one
such step), so the floors join through the stair cells. The edges are the 8 neighbours plus the 8 knight moves;
a diagonal move needs both cells beside it and a knight move both cells it passes, so no edge cuts a corner.
An edge's length is its 3-D length over the surface heights smoothed to a ramp on stairs. Grid distances stay
within 2.7 % of the straight-line length in any direction; geodesic distances are scipy's Dijkstra on this graph.

The grid is the one truth of walkability: the continuous simulator moves agents from node to node along it and
the metrics measure distances on it. Details and the rationale: docs/architecture.md ("The continuous setting").
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, safe_name
from vpnav.world.meshio import load_scene
from vpnav.world.navgraph import RayCaster, walkable_faces
from vpnav.world.scene import Scene

FORMAT_VERSION = 1
MAX_SURFACES = 8  # walkable surfaces kept per column, from the top
HEIGHT_BIN = 0.02  # surfaces within one bin share their obstacle mask (metres)
RASTER_SHIFT = 4  # sub-pixel bits of the triangle rasteriser
SNAP_RADIUS = 0.5  # a point this near the walkable area snaps onto it (metres)
SAME_SURFACE = 0.5  # a point at most this far above or below a node stands on it (metres)
RAMP_ITERATIONS = 16  # neighbour averagings of the heights the path lengths use (about 0.3 m of smoothing)

# Neighbour offsets (dy, dx): 0-7 the 8-neighbourhood, 8-15 the knight moves.
STEPS = ((0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1))
KNIGHTS = ((1, 2), (2, 1), (2, -1), (1, -2), (-1, -2), (-2, -1), (-2, 1), (-1, 2))
_STEP_INDEX = {step: k for k, step in enumerate(STEPS)}


def _knight_legs(dy: int, dx: int) -> tuple[tuple[int, int], tuple[int, int]]:
    """The two 8-neighbour steps a knight move is made of (the straight one, then the diagonal)."""
    straight = (int(np.sign(dy)), 0) if abs(dy) == 2 else (0, int(np.sign(dx)))
    return straight, (dy - straight[0], dx - straight[1])


@dataclass(frozen=True)
class AgentShape:
    """The body the grid is walkable for, and the grid's cell size (VLN-CE's agent by default)."""

    radius: float = 0.1
    height: float = 1.5
    max_climb: float = 0.2
    resolution: float = 0.05


class Occupancy:
    """The walkable nodes of one scene on a grid of `shape` cells whose corner is `origin` (x, y)."""

    def __init__(self, scan: str, origin: np.ndarray, shape: tuple[int, int], node_cell: np.ndarray,
                 node_z: np.ndarray, agent: AgentShape, floor_heights: np.ndarray):
        self.scan = scan
        self.origin = np.asarray(origin, np.float64)
        self.shape = (int(shape[0]), int(shape[1]))
        self.agent = agent
        self.resolution = agent.resolution
        self.node_cell = np.asarray(node_cell, np.int64)  # (N,) flat cell index iy * W + ix
        self.node_z = np.asarray(node_z, np.float64)  # (N,) surface height
        self.floor_heights = np.asarray(floor_heights, np.float64)  # (floors,) walking surface of each storey
        order = np.lexsort((-self.node_z, self.node_cell))
        cells = self.node_cell[order]
        first = np.searchsorted(cells, cells, side="left")
        slot = np.arange(len(cells)) - first
        self.num_slots = int(slot.max()) + 1 if len(slot) else 1
        self.slot_node = np.full((self.num_slots, self.shape[0] * self.shape[1]), -1, np.int64)
        self.slot_node[slot, cells] = order

    def __len__(self) -> int:
        return len(self.node_cell)

    # --- geometry of the grid --------------------------------------------------------------------------

    @cached_property
    def node_xy(self) -> np.ndarray:
        """(N, 2) cell centres of the nodes."""
        iy, ix = np.divmod(self.node_cell, self.shape[1])
        return self.origin + (np.column_stack([ix, iy]) + 0.5) * self.resolution

    @cached_property
    def node_positions(self) -> np.ndarray:
        """(N, 3) cell centres on their surfaces."""
        return np.column_stack([self.node_xy, self.node_z])

    @cached_property
    def node_floor(self) -> np.ndarray:
        """(N,) storey of each node: the highest floor whose surface is at most 0.5 m above it."""
        return np.maximum(np.searchsorted(self.floor_heights - 0.5, self.node_z, side="right") - 1, 0)

    def cells_of(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat cell index of each (x, y) and whether it lies on the grid."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        ij = np.floor((xy - self.origin) / self.resolution).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < self.shape[1]) & (ij[:, 1] >= 0) & (ij[:, 1] < self.shape[0])
        cells = np.where(inside, ij[:, 1] * self.shape[1] + ij[:, 0], 0)
        return cells, inside

    def locate(self, points: np.ndarray, tolerance: float = SAME_SURFACE) -> np.ndarray:
        """(n,) node each (x, y, z) point stands on: its cell's surface nearest in height within `tolerance`
        (-1 where there is none: off the walkable area)."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        cells, inside = self.cells_of(points[:, :2])
        candidates = self.slot_node[:, cells]  # (S, n)
        gap = np.where(candidates >= 0, np.abs(self.node_z[candidates] - points[:, 2]), np.inf)
        best = gap.argmin(0)
        node = candidates[best, np.arange(len(points))]
        ok = inside & (gap[best, np.arange(len(points))] <= tolerance)
        return np.where(ok, node, -1)

    def snap(self, points: np.ndarray, radius: float = SNAP_RADIUS, tolerance: float = SAME_SURFACE) -> np.ndarray:
        """(n,) nearest node of each point within `radius` horizontally and `tolerance` in height (-1: none)."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        nodes = self.locate(points, tolerance)
        reach = int(np.ceil(radius / self.resolution))
        offsets = np.arange(-reach, reach + 1) * self.resolution
        ring = np.stack(np.meshgrid(offsets, offsets), -1).reshape(-1, 2)
        ring = ring[np.hypot(ring[:, 0], ring[:, 1]) <= radius]
        ring = ring[np.argsort(np.hypot(ring[:, 0], ring[:, 1]), kind="stable")]
        for i in np.flatnonzero(nodes < 0):
            probes = np.column_stack([points[i, :2] + ring, np.full(len(ring), points[i, 2])])
            found = self.locate(probes, tolerance)
            hits = np.flatnonzero(found >= 0)
            if len(hits):
                nodes[i] = found[hits[0]]
        return nodes

    def line_walkable(self, start: np.ndarray, end: np.ndarray) -> bool:
        """Whether the agent walks the straight segment from `start` to `end` (x, y, z) from node to neighbouring
        node, as the simulator moves: every half cell on a walkable node, each joined to the one before."""
        start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
        count = 2 + int(np.ceil(np.linalg.norm(end[:2] - start[:2]) / (0.5 * self.resolution)))
        t = np.linspace(0.0, 1.0, count)[:, None]
        nodes = self.locate(start + t * (end - start))
        if np.any(nodes < 0):
            return False
        a, b = nodes[:-1], nodes[1:]
        moved = a != b
        return bool(np.all((self.neighbours[: len(STEPS), a[moved]] == b[moved]).any(0)))

    # --- the graph ---------------------------------------------------------------------------------------

    @cached_property
    def neighbours(self) -> np.ndarray:
        """(16, N) the node reached by each move of STEPS + KNIGHTS from each node (-1: blocked or off grid).

        Rows 0-7 are also the moves of the simulator's sub-steps."""
        h, w = self.shape
        iy, ix = np.divmod(self.node_cell, w)
        table = np.full((len(STEPS) + len(KNIGHTS), len(self)), -1, np.int64)
        for k, (dy, dx) in enumerate(STEPS):
            ny, nx = iy + dy, ix + dx
            inside = (ny >= 0) & (ny < h) & (nx >= 0) & (nx < w)
            candidates = self.slot_node[:, np.where(inside, ny * w + nx, 0)]
            climb = np.where(candidates >= 0, np.abs(self.node_z[candidates] - self.node_z), np.inf)
            best = climb.argmin(0)
            ok = inside & (climb[best, np.arange(len(self))] <= self.agent.max_climb + 1e-6)
            table[k] = np.where(ok, candidates[best, np.arange(len(self))], -1)
        every = np.arange(len(self))
        for k, (dy, dx) in enumerate(STEPS):
            if dy and dx:  # no corner cutting: a diagonal move needs both cells beside it
                across = _STEP_INDEX[(dy, 0)], _STEP_INDEX[(0, dx)]
                a = _follow(table, _follow(table, every, across[0]), across[1])
                b = _follow(table, _follow(table, every, across[1]), across[0])
                table[k] = np.where((a == table[k]) & (b == table[k]), table[k], -1)
        for k, (dy, dx) in enumerate(KNIGHTS):
            first, second = _knight_legs(dy, dx)
            a = _follow(table, _follow(table, every, _STEP_INDEX[first]), _STEP_INDEX[second])
            b = _follow(table, _follow(table, every, _STEP_INDEX[second]), _STEP_INDEX[first])
            table[len(STEPS) + k] = np.where((a >= 0) & (a == b), a, -1)
        return table

    @cached_property
    def ramp_z(self) -> np.ndarray:
        """(N,) surface heights smoothed over about 0.3 m: a flight of steps becomes the ramp a person
        walks, so a path's length over stairs is its slope length (as on Habitat's navmesh), not the sum of
        the risers and treads."""
        z = self.node_z.copy()
        table = self.neighbours[: len(STEPS)]
        present = table >= 0
        count = 1 + present.sum(0)
        for _ in range(RAMP_ITERATIONS):
            z = (z + np.where(present, z[np.maximum(table, 0)], 0.0).sum(0)) / count
        return z

    @cached_property
    def graph(self) -> csr_matrix:
        """Symmetric sparse graph of the nodes, edge weights the 3-D distance between cell centres."""
        sources, targets = [], []
        for row in self.neighbours:
            keep = np.flatnonzero(row >= 0)
            sources.append(keep)
            targets.append(row[keep])
        src, dst = np.concatenate(sources), np.concatenate(targets)
        positions = np.column_stack([self.node_xy, self.ramp_z])
        weights = np.linalg.norm(positions[src] - positions[dst], axis=1)
        directed = csr_matrix((weights, (src, dst)), shape=(len(self), len(self)))
        return directed.maximum(directed.T).tocsr()  # an edge found from either end joins both ways

    @cached_property
    def components(self) -> np.ndarray:
        """(N,) connected component of each node: two nodes are joined by a walkable path when they share one."""
        return connected_components(self.graph, directed=False)[1]

    def distance_field(self, goal: np.ndarray, limit: float = np.inf, grow: bool = False) -> DistanceField:
        """Geodesic distance from every node to the walkable node nearest `goal` (x, y, z); a VpnavError when the
        goal is off the walkable area. With `limit`, nodes farther than it are left at inf (faster); with `grow`
        as well, the field computes the rest of the grid the first time a read reaches such a node, so that every
        read is exact and the common reads near the goal cost only the limited search."""
        node = int(self.snap(np.asarray(goal, np.float64).reshape(1, 3))[0])
        if node < 0:
            raise VpnavError(f"scan {self.scan}: goal {np.round(goal, 2).tolist()} is not on the walkable area")
        distances, predecessors = dijkstra(self.graph, indices=node, return_predecessors=True,
                                             limit=limit)
        return DistanceField(self, node, distances, predecessors, limit if grow else np.inf)

    def walkable_image(self, floor: int) -> np.ndarray:
        """(H, W) bool: cells with a walkable node on `floor` (row 0 at the grid's lowest y)."""
        image = np.zeros(self.shape[0] * self.shape[1], bool)
        image[self.node_cell[self.node_floor == floor]] = True
        return image.reshape(self.shape)

    # --- storage -----------------------------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> None:
        """Write the grid as .npz (atomically)."""
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, version=FORMAT_VERSION, scan=self.scan, origin=self.origin,
                                shape=np.array(self.shape), node_cell=self.node_cell.astype(np.int32),
                                node_z=self.node_z.astype(np.float32), floor_heights=self.floor_heights,
                                agent=np.array(list(asdict(self.agent).values())))

    @classmethod
    def load(cls, path: str | os.PathLike) -> Occupancy:
        """Read a grid written by `save` (a VpnavError for another format or a damaged file)."""
        try:
            with np.load(path) as data:
                if int(data["version"]) != FORMAT_VERSION:
                    raise VpnavError(f"{path}: occupancy grid of format {int(data['version'])}, "
                                     f"this vpnav reads {FORMAT_VERSION}")
                agent = AgentShape(*(float(v) for v in data["agent"]))
                return cls(str(data["scan"]), data["origin"], tuple(data["shape"]), data["node_cell"],
                           data["node_z"].astype(np.float64), agent, data["floor_heights"])
        except (OSError, KeyError, ValueError, TypeError) as e:
            raise VpnavError(f"{path} is not a vpnav occupancy grid ({e})") from None


def _follow(table: np.ndarray, nodes: np.ndarray, step: int) -> np.ndarray:
    """The nodes one 8-neighbour move `step` from `nodes` (-1 stays -1)."""
    return np.where(nodes >= 0, table[step, np.maximum(nodes, 0)], -1)


@dataclass
class DistanceField:
    """Geodesic distances to one goal node over a scene's grid; call it on points to read them."""

    occupancy: Occupancy
    goal_node: int
    distances: np.ndarray  # (N,) metres, inf where unreachable (or, while `pending` is finite, farther than it)
    predecessors: np.ndarray  # (N,) next node towards the goal, -9999 at the goal and where unreachable
    pending: float = np.inf  # the search stopped at this distance: a read beyond it completes the field

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(n,) geodesic distance of (x, y, z) points to the goal (inf off the walkable area or unreachable)."""
        nodes = self.occupancy.locate(points)
        distances = np.full(len(nodes), np.inf)
        on = nodes >= 0
        distances[on] = self._read(nodes[on])
        return distances

    def _read(self, nodes: np.ndarray) -> np.ndarray:
        """The distances of nodes, after completing the field when one of them lies beyond a pending limit (a
        node joined to the goal still at inf; a node of another component is at inf in the whole field too)."""
        distances = self.distances[nodes]
        if np.isfinite(self.pending) and np.any(~np.isfinite(distances) & self._joined(nodes)):
            self.distances, self.predecessors = dijkstra(self.occupancy.graph, indices=self.goal_node,
                                                         return_predecessors=True)
            self.pending = np.inf
            distances = self.distances[nodes]
        return distances

    def _joined(self, nodes: np.ndarray) -> np.ndarray:
        """Whether each node shares the goal's connected component (a walkable path joins them)."""
        components = self.occupancy.components
        return components[nodes] == components[self.goal_node]

    @property
    def goal(self) -> np.ndarray:
        return self.occupancy.node_positions[self.goal_node]

    def path_from(self, point: np.ndarray, max_length: float = np.inf) -> np.ndarray:
        """(K, 3) node positions of the shortest path from the node nearest `point` towards the goal, up to the
        goal or the first node more than `max_length` metres along it (empty when there is none)."""
        node = int(self.occupancy.snap(np.asarray(point, np.float64).reshape(1, 3))[0])
        if node < 0 or not np.isfinite(self._read(np.array([node]))[0]):
            return np.zeros((0, 3))
        chain = [node]
        stop_at = self.distances[node] - max_length
        while chain[-1] != self.goal_node and self.distances[chain[-1]] >= stop_at:
            chain.append(int(self.predecessors[chain[-1]]))
        return self.occupancy.node_positions[chain]


# --- building a grid from a mesh -----------------------------------------------------------------------------

def build_occupancy(scene: Scene, agent: AgentShape | None = None) -> Occupancy:
    """The occupancy grid of a scene mesh (see the module docstring for what counts as walkable)."""
    agent = agent or AgentShape()
    caster = RayCaster(scene.vertices, scene.faces)
    lo, hi = scene.bounds
    res = agent.resolution
    w, h = (int(np.ceil((hi[i] - lo[i]) / res)) + 1 for i in (0, 1))
    origin = lo[:2] - 0.5 * res
    ys, xs = np.divmod(np.arange(h * w), w)
    centres = origin + (np.column_stack([xs, ys]) + 0.5) * res
    column, face, z = caster.all_hits_down(centres, hi[2] + 1.0)
    order = np.argsort(column, kind="stable")  # top-down within each column
    column, face, z = column[order], face[order], z[order]
    topmost = np.concatenate([[True], column[1:] != column[:-1]])
    above = np.where(topmost, np.inf, np.concatenate([[np.inf], z[:-1]]))
    # Seen from below, a surface facing up is the inside of a solid (a wall, a cupboard without a bottom).
    inside = ~topmost & (caster.normals[np.concatenate([face[:1], face[:-1]]), 2] > 0.5)
    standable = walkable_faces(scene, caster.normals)[face] & (above - z >= agent.height) & ~inside
    column, z = column[standable], z[standable]
    rank = np.arange(len(column)) - np.searchsorted(column, column, side="left")
    column, z = column[rank < MAX_SURFACES], z[rank < MAX_SURFACES]
    free = ~_body_blocked(scene, caster, column, z, (h, w), origin, agent)
    floors = np.array(sorted(f.z_floor for f in scene.floors)) if scene.floors else np.array([lo[2]])
    return Occupancy(scene.scan, origin, (h, w), column[free], z[free], agent, floors)


def _body_blocked(scene: Scene, caster: RayCaster, cells: np.ndarray, heights: np.ndarray, shape: tuple[int, int],
                  origin: np.ndarray, agent: AgentShape) -> np.ndarray:
    """(n,) True where mesh lies within the agent's radius of a surface cell at a height its body occupies."""
    res = agent.resolution
    triangles = scene.vertices[scene.faces]
    z_min, z_max = triangles[..., 2].min(1), triangles[..., 2].max(1)
    pixels = np.round((triangles[..., :2] - origin) / res * (1 << RASTER_SHIFT) - 0.5 * (1 << RASTER_SHIFT))
    pixels = pixels.astype(np.int32)
    xy_min, xy_max = triangles[..., :2].min(1), triangles[..., :2].max(1)
    margin = agent.radius + res
    blocked = np.zeros(len(cells), bool)
    bins = np.floor(heights / HEIGHT_BIN).astype(np.int64)
    iy, ix = np.divmod(cells, shape[1])
    for b in np.unique(bins):
        members = np.flatnonzero(bins == b)
        y0, y1 = iy[members].min(), iy[members].max()
        x0, x1 = ix[members].min(), ix[members].max()
        box_lo = origin + np.array([x0, y0]) * res - margin
        box_hi = origin + np.array([x1 + 1, y1 + 1]) * res + margin
        band_lo = (b + 1) * HEIGHT_BIN + agent.max_climb
        band_hi = b * HEIGHT_BIN + agent.height
        picked = np.flatnonzero((z_max > band_lo) & (z_min < band_hi) & np.all(xy_max >= box_lo, 1)
                                & np.all(xy_min <= box_hi, 1))
        pad = int(np.ceil(margin / res)) + 1
        top, left = y0 - pad, x0 - pad
        mask = np.zeros((y1 - y0 + 1 + 2 * pad, x1 - x0 + 1 + 2 * pad), np.uint8)
        shift = np.array([left, top], np.int32) << RASTER_SHIFT
        for t in picked:
            cv2.fillConvexPoly(mask, pixels[t] - shift, 1, lineType=cv2.LINE_8, shift=RASTER_SHIFT)
        clearance = ndimage.distance_transform_edt(mask == 0) * res
        blocked[members] = clearance[iy[members] - top, ix[members] - left] < agent.radius + 0.5 * res
    return blocked


# --- the cache beside the world ------------------------------------------------------------------------------

def occupancy_path(data_dir: str | os.PathLike, scan: str) -> Path:
    """Where a dataset keeps a scan's grid: DIR/occupancy/{scan}.npz."""
    return Path(data_dir) / "occupancy" / f"{safe_name(scan, 'scan')}.npz"


def load_occupancy(data_dir: str | os.PathLike, scan: str, agent: AgentShape | None = None) -> Occupancy:
    """A scan's grid from the dataset's cache, built from DIR/scenes/{scan}.ply (and cached) when missing or
    made for another agent shape."""
    agent = agent or AgentShape()
    path = occupancy_path(data_dir, scan)
    if path.is_file():
        cached = Occupancy.load(path)
        if cached.agent == agent:
            return cached
    occupancy = build_occupancy(load_scene(Path(data_dir) / "scenes", scan), agent)
    path.parent.mkdir(parents=True, exist_ok=True)
    occupancy.save(path)
    return occupancy
