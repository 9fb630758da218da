"""MP3D-style navigation graphs for any scene mesh, built by Embree ray casting.

Walking surfaces from a grid of downward rays; free space by headroom, support and clearance probes; viewpoints
a Poisson-disk subset of it (stair flights first); edges by straight and surface-following ray tests; bridges
where free space joins parts the graph left apart; the largest connected component kept. Every test is one
batch of rays. The method step by step, with its numbers: docs/architecture.md, "Navigation graphs".
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Any

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree

from vpnav.errors import VpnavError
from vpnav.world.geometry import CAMERA_HEIGHT
from vpnav.world.graph import NavGraph
from vpnav.world.scene import LABEL_ID, Scene

WALKABLE_LABELS = ("floor", "stairs")
GRID_STEP = 0.2  # candidate column spacing (m)
NUM_SPOKES = 48  # directions of the clearance fan and of the outer support ring
# Spokes reach this multiple of the clearance, so that no right-angled corner closer than the clearance can
# poke in between two neighbouring spokes (of rays or of probes) unseen.
SPOKE_REACH = 1.0 / (np.cos(np.pi / NUM_SPOKES) - np.sin(np.pi / NUM_SPOKES))
NUM_INNER_PROBES = 8  # support probes at half the clearance radius
NUM_BODY_HEIGHTS = 3  # heights of the clearance fan, from LOWEST_BODY_HEIGHT to camera height
HORIZONTAL_NZ = 0.9  # |n_z| above which a face counts as horizontal
HEADROOM_MARGIN = 0.2  # free space required above the camera (m)
MAX_SUPPORT_STEP = 0.45  # height change tolerated between a viewpoint's surface and its support probes (m)
MAX_PATH_STEP = 0.35  # height change tolerated between consecutive surface samples along an edge (m)
PATH_SAMPLE_STEP = 0.2  # longest horizontal gap between surface samples along an edge (m)
PATH_SAMPLE_DEPTH = 1.0  # a surface sample deeper than this under the straight line between endpoints is a drop (m)
LOWEST_BODY_HEIGHT = 0.25  # lowest clearance spoke, above one stair riser (m)
EDGE_STRAIGHT_HEIGHT = 0.5  # lowest straight segment between the endpoints above their surfaces (m)
EDGE_LOW_HEIGHT = 0.3  # height of the low segments that follow the walked surface profile (m)
STEP_HEIGHT = 0.1  # a support probe this much higher or lower than the centre sees a step (m)
# priority classes of free candidates in the Poisson disk
ON_FLIGHT, BESIDE_STEPS, FLAT = 0, 1, 2
VISIBLE_RANGE = 15.0  # line-of-sight pairs are tested up to this distance (m)
POISSON_FACTOR = 0.7  # Poisson-disk radius = POISSON_FACTOR * spacing
MAX_BRIDGES = 32  # viewpoints forced into passages to join components, at most
FLOOR_SLACK = 0.5  # a surface up to this far below a floor's z_floor belongs to that floor (as Scene.floor_of_height)
_EPS = 1e-3
_UP = np.array([0.0, 0.0, 1.0])


class RayCaster:
    """Embree ray queries on a scene mesh; the acceleration structure is built once.

    Coordinates are taken relative to the mesh's centre before the float32 conversion Embree needs, and every
    query takes a maximum distance, so short rays (spokes, segments) stop early.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        vertices = np.asarray(vertices, np.float64)
        faces = np.asarray(faces, np.int64)
        self._centre = 0.5 * (vertices.min(0) + vertices.max(0))
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, (vertices - self._centre).astype(np.float32), faces.astype(np.int32))
        triangles = vertices[faces]
        normals = np.cross(triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0])
        self.normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        self._plane = np.einsum("ij,ij->i", self.normals, triangles[:, 0])

    def _run(self, origins: np.ndarray, directions: np.ndarray, max_dist: np.ndarray | float,
             **query: str | int) -> Any:
        """embreex's answer: an array of primitive ids, or with output=1 a dict of arrays."""
        origins = np.asarray(origins, np.float64).reshape(-1, 3)
        n = len(origins)
        return self._embree.run(
            (origins - self._centre).astype(np.float32),
            np.ascontiguousarray(np.broadcast_to(directions, (n, 3)), np.float32),
            dists=np.ascontiguousarray(np.broadcast_to(max_dist, n), np.float32),
            **query,
        )

    def first_hit(
        self, origins: np.ndarray, directions: np.ndarray, max_dist: np.ndarray | float = np.inf
    ) -> tuple[np.ndarray, np.ndarray]:
        """Face index (-1 = miss) and distance (inf = miss) of the first hit of rays with unit directions.

        Embree finds the face; the distance is recomputed in float64 from the face's plane.
        """
        origins = np.asarray(origins, np.float64).reshape(-1, 3)
        if len(origins) == 0:
            return np.zeros(0, np.int64), np.zeros(0)
        face = self._run(origins, directions, max_dist, output=1)["primID"].astype(np.int64)
        hit = np.flatnonzero(face >= 0)
        normal = self.normals[face[hit]]
        along = np.einsum("ij,ij->i", normal, np.broadcast_to(directions, origins.shape)[hit])
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (self._plane[face[hit]] - np.einsum("ij,ij->i", normal, origins[hit])) / along
        dist = np.full(len(face), np.inf)
        dist[hit] = np.maximum(np.nan_to_num(t, nan=0.0, posinf=0.0, neginf=0.0), 0.0)
        return face, dist

    def blocked(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """(n,) True where the straight segment from start to end (less its last millimetre) hits the mesh."""
        starts = np.asarray(starts, np.float64).reshape(-1, 3)
        if len(starts) == 0:
            return np.zeros(0, bool)
        delta = np.asarray(ends, np.float64).reshape(-1, 3) - starts
        length = np.linalg.norm(delta, axis=1)
        directions = delta / np.maximum(length, 1e-12)[:, None]
        return self._run(starts, directions, np.maximum(length - _EPS, 0.0), query="OCCLUDED") != -1

    def down(self, origins: np.ndarray, max_dist: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
        """Face and height of the first surface straight below each origin (-1 and -inf on a miss)."""
        origins = np.asarray(origins, np.float64).reshape(-1, 3)
        face, dist = self.first_hit(origins, -_UP, max_dist)
        return face, origins[:, 2] - dist

    def clear_above(self, origins: np.ndarray, height: float) -> np.ndarray:
        """(n,) True where nothing lies within `height` straight above each origin."""
        origins = np.asarray(origins, np.float64).reshape(-1, 3)
        return self._run(origins, _UP, height, query="OCCLUDED") == -1

    def all_hits_down(self, xy: np.ndarray, z_top: float, max_layers: int = 64) -> tuple[np.ndarray, ...]:
        """Every surface crossed by vertical rays from z_top down: (column index, face, z), column-major order."""
        columns, faces, heights = [], [], []
        live = np.arange(len(xy))
        z = np.full(len(xy), float(z_top))
        for _ in range(max_layers):
            if len(live) == 0:
                break
            face, z_hit = self.down(np.column_stack([xy[live], z[live]]))
            hit = face >= 0
            columns.append(live[hit])
            faces.append(face[hit])
            heights.append(z_hit[hit])
            live = live[hit]
            z[live] = z_hit[hit] - _EPS
        return np.concatenate(columns), np.concatenate(faces), np.concatenate(heights)


def walkable_faces(scene: Scene, normals: np.ndarray) -> np.ndarray:
    """(F,) True for faces one may stand on: horizontal (unit `normals`), and floor or stairs when the scene is
    labelled."""
    walkable = np.abs(normals[:, 2]) > HORIZONTAL_NZ
    category = np.asarray(scene.face_category)
    if category.size and np.any(category != 0):
        walkable &= np.isin(category, [LABEL_ID[name] for name in WALKABLE_LABELS])
    return walkable


def _spokes(count: int = NUM_SPOKES) -> np.ndarray:
    angles = 2 * np.pi * np.arange(count) / count
    return np.column_stack([np.sin(angles), np.cos(angles), np.zeros(count)])


def _surface_candidates(scene: Scene, caster: RayCaster, walkable: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(M, 3) walking-surface points under a seeded grid of columns."""
    lo, hi = scene.bounds
    offset = rng.uniform(0.0, GRID_STEP, 2)
    xs = np.arange(lo[0] + offset[0], hi[0], GRID_STEP)
    ys = np.arange(lo[1] + offset[1], hi[1], GRID_STEP)
    xy = np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)
    column, face, z = caster.all_hits_down(xy, hi[2] + 1.0)
    keep = walkable[face]
    if scene.floors:
        z_floors = [f.z_floor for f in scene.floors]
        top = max(scene.floors, key=lambda f: f.z_floor)
        keep &= (z >= min(z_floors) - FLOOR_SLACK) & (z <= max(top.z_ceiling, top.z_floor + 1.0))
    points = np.column_stack([xy[column[keep]], z[keep]])
    return points[np.lexsort((points[:, 2], points[:, 1], points[:, 0]))]


def _free_candidates(
    points: np.ndarray, caster: RayCaster, walkable: np.ndarray, clearance: float, camera_height: float
) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the candidates with headroom, support and clearance, and their priority class.

    A candidate with steps both above and below it within reach stands ON_FLIGHT; one with steps on one side
    only (a landing, the floor beside a flight) is BESIDE_STEPS; the others are FLAT.
    """
    idx = np.flatnonzero(caster.clear_above(points + _EPS * _UP, camera_height + HEADROOM_MARGIN))
    outer = clearance * SPOKE_REACH * _spokes(NUM_SPOKES)
    inner = 0.5 * clearance * _spokes(NUM_INNER_PROBES)
    support: list[np.ndarray] = []  # surface heights under each ring, rows aligned with idx
    for ring in (outer, inner):
        origins = points[idx, None, :] + ring[None] + [0.0, 0.0, camera_height]
        face, z = caster.down(origins.reshape(-1, 3), camera_height + MAX_SUPPORT_STEP)
        face, z = face.reshape(len(idx), -1), z.reshape(len(idx), -1)
        ok = (face >= 0) & walkable[face] & (np.abs(z - points[idx, 2:3]) <= MAX_SUPPORT_STEP)
        keep = ok.all(1)
        idx, support = idx[keep], [s[keep] for s in support] + [z[keep]]
    for h in np.linspace(LOWEST_BODY_HEIGHT, camera_height, NUM_BODY_HEIGHTS):
        starts = np.repeat(points[idx] + [0.0, 0.0, h], NUM_SPOKES, 0)
        rim = points[idx, None, :2] + outer[None, :, :2]
        ends = np.concatenate([rim, support[0][..., None] + h], -1).reshape(-1, 3)
        keep = ~caster.blocked(starts, ends).reshape(len(idx), NUM_SPOKES).any(1)
        idx, support = idx[keep], [s[keep] for s in support]
    rise = np.column_stack(support) - points[idx, 2:3]
    up, down = (rise > STEP_HEIGHT).any(1), (rise < -STEP_HEIGHT).any(1)
    return idx, np.where(up & down, ON_FLIGHT, np.where(up | down, BESIDE_STEPS, FLAT))


def _poisson_disk(points: np.ndarray, radius: float, order: np.ndarray) -> np.ndarray:
    """Indices of a maximal subset with pairwise distances >= radius, taking candidates greedily in `order`."""
    tree = cKDTree(points)
    covered = np.zeros(len(points), bool)
    chosen = []
    for i in order:
        if covered[i]:
            continue
        chosen.append(i)
        covered[tree.query_ball_point(points[i], radius * (1 - 1e-9))] = True
    return np.asarray(chosen, np.int64)


def _free_space_graph(points: np.ndarray) -> csr_matrix:
    """Sparse graph joining free candidates in neighbouring grid columns (Euclidean weights)."""
    pairs = cKDTree(points).query_pairs(1.5 * GRID_STEP, output_type="ndarray")
    pairs = pairs[np.abs(points[pairs[:, 0], 2] - points[pairs[:, 1], 2]) <= MAX_PATH_STEP]
    length = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
    n = len(points)
    return coo_matrix((length, (pairs[:, 0], pairs[:, 1])), shape=(n, n)).tocsr()


@dataclass
class _Walker:
    """Tells which pairs of walking-surface points a straight walk joins (see step 4 of the module docstring)."""

    caster: RayCaster
    walkable: np.ndarray
    camera_height: float
    max_edge: float

    def joinable(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(n,) True where the segment from a[k] to b[k] (surface points, <= max_edge apart) is walkable."""
        ok = np.zeros(len(a), bool)
        heights = np.linspace(EDGE_STRAIGHT_HEIGHT, self.camera_height, 3)
        starts = np.concatenate([a + h * _UP for h in heights])
        ends = np.concatenate([b + h * _UP for h in heights])
        open_ = np.flatnonzero(~self.caster.blocked(starts, ends).reshape(len(heights), len(a)).any(0))
        a, b = a[open_], b[open_]

        samples = int(np.ceil(self.max_edge / PATH_SAMPLE_STEP))
        frac = np.arange(1, samples + 1) / (samples + 1)
        line = a[:, None, :] + frac[None, :, None] * (b - a)[:, None, :]
        origins = (line + self.camera_height * _UP).reshape(-1, 3)
        face, z = self.caster.down(origins, self.camera_height + PATH_SAMPLE_DEPTH)
        face, z = face.reshape(len(a), samples), z.reshape(len(a), samples)
        profile = np.concatenate([a[:, None], np.concatenate([line[..., :2], z[..., None]], -1), b[:, None]], 1)
        with np.errstate(invalid="ignore"):  # a sample that missed is -inf; it fails on_floor anyway
            smooth = (np.abs(np.diff(profile[..., 2], axis=1)) <= MAX_PATH_STEP).all(1)
        on_floor = ((face >= 0) & self.walkable[face]).all(1)
        walked = np.flatnonzero(smooth & on_floor)
        profile = profile[walked] + EDGE_LOW_HEIGHT * _UP
        low = self.caster.blocked(profile[:, :-1].reshape(-1, 3), profile[:, 1:].reshape(-1, 3))
        ok[open_[walked[~low.reshape(len(walked), samples + 1).any(1)]]] = True
        return ok

    def edges(self, surface: np.ndarray) -> np.ndarray:
        """(E, 2) index pairs of the surface points within max_edge that a straight walk joins."""
        pairs = cKDTree(surface).query_pairs(self.max_edge, output_type="ndarray").reshape(-1, 2)
        return pairs[self.joinable(surface[pairs[:, 0]], surface[pairs[:, 1]])]


def _bridge(
    free_space: csr_matrix, points: np.ndarray, chosen: np.ndarray, labels: np.ndarray, bridges: list[int],
    radius: float, walker: _Walker,
) -> int | None:
    """A free candidate between the largest viewpoint component and the nearest other one it can walk to.

    It lies on the shortest free-space path between them, at least `radius` from the earlier bridges (so that
    none hides another). Preferred are points a straight walk joins to viewpoints of both components that
    stay (>= radius away); among equals, the point farthest from every viewpoint (a doorway, a gap in a
    flight). None when there is no such point.
    """
    main = labels == np.argmax(np.bincount(labels))
    dist, pred, _ = dijkstra(free_space, directed=False, indices=chosen[main], min_only=True,
                             return_predecessors=True)
    others = np.flatnonzero(~main)
    others = others[np.isfinite(dist[chosen[others]])]
    if len(others) == 0:
        return None
    target = others[np.argmin(dist[chosen[others]])]
    walk = [chosen[target]]
    while pred[walk[-1]] >= 0:
        walk.append(pred[walk[-1]])
    path = np.asarray(walk)
    if bridges:
        path = path[cKDTree(points[bridges]).query(points[path])[0] >= radius]
        if len(path) == 0:
            return None
    viewpoints = points[chosen]
    gap, _ = cKDTree(viewpoints).query(points[path])
    near = cKDTree(points[path]).sparse_distance_matrix(cKDTree(viewpoints), walker.max_edge, output_type="ndarray")
    near = near[near["v"] >= radius]
    joined = walker.joinable(points[path[near["i"]]], viewpoints[near["j"]])
    to_main = np.zeros(len(path), bool)
    to_target = np.zeros(len(path), bool)
    to_main[near["i"][joined & main[near["j"]]]] = True
    to_target[near["i"][joined & (labels[near["j"]] == labels[target])]] = True
    return int(path[np.lexsort((-gap, ~(to_main & to_target)))[0]])


def _connected_viewpoints(
    points: np.ndarray, priority: np.ndarray, walker: _Walker, radius: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Poisson-disk viewpoints among free candidates, with bridges forced in until no component can be joined.

    Returns the viewpoints' walking-surface points, their edges (E, 2) and their component labels.
    """
    free_space = _free_space_graph(points)
    # flights first, each from its lowest step up (an evenly spaced chain anchored on the bottom step), then
    # landings and the floor beside flights, then the rest in seeded random order
    height = np.where(priority == FLAT, 0.0, points[:, 2])
    order = np.lexsort((rng.permutation(len(points)), height, priority))
    bridges: list[int] = []
    while True:
        chosen = _poisson_disk(points, radius, np.concatenate([bridges, order]).astype(np.int64))
        pairs = walker.edges(points[chosen])
        n = len(chosen)
        graph = coo_matrix((np.ones(len(pairs), bool), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        bridge = None
        if labels.max() > 0 and len(bridges) < MAX_BRIDGES:
            bridge = _bridge(free_space, points, chosen, labels, bridges, radius, walker)
        if bridge is None:
            return points[chosen], pairs, labels
        bridges.append(bridge)


def _floor_index(surface_z: np.ndarray, scene: Scene) -> np.ndarray:
    """Floor index of walking-surface heights: the highest floor with z_floor <= z + FLOOR_SLACK."""
    if not scene.floors:
        return np.zeros(len(surface_z), np.int64)
    floors = sorted(scene.floors, key=lambda f: f.z_floor)
    z_floor = np.array([f.z_floor for f in floors])
    k = np.clip(np.searchsorted(z_floor, surface_z + FLOOR_SLACK, side="right") - 1, 0, len(floors) - 1)
    return np.array([f.index for f in floors], np.int64)[k]


def floor_of_viewpoints(graph: NavGraph, scene: Scene) -> np.ndarray:
    """(N,) floor index of each viewpoint, from its walking surface (camera centre minus camera height)."""
    return _floor_index(graph.positions[:, 2] - graph.heights, scene)


def viewpoint_id(scan: str, seed: int, index: int) -> str:
    """A deterministic 32-character lowercase hex viewpoint id, like the MP3D ones."""
    return hashlib.md5(f"vpnav-viewpoint:{scan}:{seed}:{index}".encode()).hexdigest()


def build_navgraph(
    scene: Scene,
    seed: int = 0,
    spacing: float = 2.0,
    clearance: float = 0.3,
    camera_height: float = CAMERA_HEIGHT,
    max_edge: float = 3.5,
) -> NavGraph:
    """Viewpoints and edges for a scene mesh (see the module docstring); one connected component.

    Raises VpnavError for bad parameters, a scene without free walking space, or a floor of the scene that has
    no viewpoint in the connected graph (so a generator can reject the house).
    """
    params = {"spacing": spacing, "clearance": clearance, "camera_height": camera_height, "max_edge": max_edge}
    for name, value in params.items():
        if not np.isfinite(value) or value <= 0:
            raise VpnavError(f"navigation graph of scan {scene.scan}: {name} must be positive, got {value}")
    if len(scene.faces) == 0:
        raise VpnavError(f"navigation graph of scan {scene.scan}: the scene has no faces")
    rng = np.random.default_rng(seed)
    caster = RayCaster(scene.vertices, scene.faces)
    walkable = walkable_faces(scene, caster.normals)

    points = _surface_candidates(scene, caster, walkable, rng)
    free, priority = _free_candidates(points, caster, walkable, clearance, camera_height)
    if len(free) == 0:
        raise VpnavError(f"navigation graph of scan {scene.scan}: no free walking space for viewpoints")
    walker = _Walker(caster, walkable, camera_height, max_edge)
    surface, pairs, labels = _connected_viewpoints(points[free], priority, walker, POISSON_FACTOR * spacing, rng)
    kept = np.flatnonzero(labels == np.argmax(np.bincount(labels)))
    floor = _floor_index(surface[kept, 2], scene)
    for f in sorted(scene.floors, key=lambda f: f.index):
        if f.index not in floor:
            anywhere = f.index in _floor_index(surface[:, 2], scene)
            raise VpnavError(
                f"navigation graph of scan {scene.scan}: floor {f.index} has "
                + ("no viewpoint connected to the rest" if anywhere else "no free walking space for viewpoints")
                + f" (largest component: {len(kept)} of {len(surface)} viewpoints)"
            )
    kept = kept[np.lexsort((surface[kept, 1], surface[kept, 0], floor))]
    remap = np.full(len(surface), -1)
    remap[kept] = np.arange(len(kept))
    pairs = remap[pairs]
    pairs = pairs[(pairs >= 0).all(1)]
    m = len(kept)
    adjacency = np.zeros((m, m), bool)
    adjacency[pairs[:, 0], pairs[:, 1]] = adjacency[pairs[:, 1], pairs[:, 0]] = True

    cameras = surface[kept] + [0.0, 0.0, camera_height]
    visible = adjacency.copy()
    sight = cKDTree(cameras).query_pairs(VISIBLE_RANGE, output_type="ndarray")
    if len(sight):
        seen = sight[~caster.blocked(cameras[sight[:, 0]], cameras[sight[:, 1]])]
        visible[seen[:, 0], seen[:, 1]] = visible[seen[:, 1], seen[:, 0]] = True
    ids = [viewpoint_id(scene.scan, seed, k) for k in range(m)]
    return NavGraph(scene.scan, ids, cameras, np.full(m, camera_height), adjacency, visible=visible)
