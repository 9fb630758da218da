"""The truth the waypoint predictor learns and is scored against: navigable points around sampled positions of
a world's scenes, and the precision, recall and graph coverage of predicted waypoints.

Samples. In each scene of a split: graph viewpoints (their floor points on the occupancy grid) and uniformly
drawn walkable grid nodes, each with a uniform random heading; everything derives from (seed, split, scene).

Navigable points around a sample (angles relative to its heading in vpnav's convention, distances on the floor):
- the free distance of every 3 degree direction: how far the agent walks straight from the sample before its
  body meets an obstacle, marched on the occupancy grid with the simulator's own half-cell sub-steps
  (``grid_free_distance``, up to PROBE_RANGE);
- graph neighbours (samples at a viewpoint): the viewpoint's navigation-graph neighbours within 3 m that a
  straight walk reaches (their distance at most the free distance of their direction plus 0.25 m);
- free-space points: the open peaks of the free-distance profile (``models.waypoints.free_space_peaks``: a
  doorway, a corridor, a far corner), each at its free distance capped at 3 m.
The targets are the graph neighbours, nearest first, then the open peaks, farthest first, each kept when it is
at least 30 degrees from those kept before, at most 5 (as many as the predictor may return). The training
heatmap puts a Gaussian (sigma 6 degrees by 0.25 m) on every target, the maximum where they overlap, and zeroes
the cells farther than the free distance of their direction (behind obstacles).

Scores (pooled over samples): precision = predicted waypoints within 0.5 m of a navigable point (a target or a
reachable graph neighbour) / predicted waypoints; recall = targets within 0.5 m of a prediction / targets;
coverage = reachable graph neighbours within 0.5 m of a prediction / reachable graph neighbours. ``score_by_kind``
gives them over all samples and apart for the two kinds of sample: away from the viewpoints every target is a
free-space point, which the views show; at a viewpoint the targets are its graph neighbours first, which the
views do not place (VPN-Synth's viewpoints are a Poisson-disk draw, docs/results.md).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import torch

from vpnav.agents.topo_env import WaypointSource
from vpnav.env.continuous import ContinuousEnv, SceneWorld, march
from vpnav.env.occupancy import Occupancy
from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, read_json
from vpnav.models.waypoints import (
    ANGLE_BINS,
    BIN_ANGLE,
    BIN_DISTANCES,
    MAX_DISTANCE,
    MAX_WAYPOINTS,
    PROBE_RANGE,
    WaypointConfig,
    angle_bin,
    bin_angles,
    free_space_peaks,
    panorama_input,
)
from vpnav.world.geometry import direction, heading_of, wrap_angle
from vpnav.world.graph import GraphStore

MATCH_RADIUS = 0.5  # metres: a prediction this near a navigable point finds it
TARGET_SEPARATION = np.radians(30.0)
REACH_TOLERANCE = 0.25  # metres a graph neighbour may lie beyond the free distance of its direction
SIGMA_ANGLE, SIGMA_DISTANCE = np.radians(6.0), 0.25
SAMPLES_VERSION = 1


@dataclass
class SampleSpec:
    """Which samples a split yields: per scene, how many and how many of them at graph viewpoints."""

    split: str
    per_scene: int
    viewpoint_share: float
    seed: int
    render_size: int = 64  # the panoramas are rendered at this size, then brought to the model's input


@dataclass
class WaypointSamples:
    """Sampled positions with their panoramas (as the model reads them) and navigable points; P samples."""

    scans: np.ndarray  # (P,) str
    positions: np.ndarray  # (P, 3) world, base on the floor
    headings: np.ndarray  # (P,) world heading
    at_viewpoint: np.ndarray  # (P,) bool
    free: np.ndarray  # (P, A) float32 free distance of every direction, metres (up to PROBE_RANGE)
    targets: np.ndarray  # (P, 5, 2) float32 (angle, distance), NaN padded
    neighbours: np.ndarray  # (P, G, 2) float32 reachable graph neighbours (angle, distance), NaN padded
    inputs: np.ndarray  # (P, V, C, s, s) float16: models.waypoints.panorama_input of the panoramas

    def __len__(self) -> int:
        return len(self.scans)

    @classmethod
    def concatenate(cls, parts: Sequence[WaypointSamples]) -> WaypointSamples:
        def padded(name: str) -> np.ndarray:
            width = max(getattr(p, name).shape[1] for p in parts)
            return np.concatenate([np.pad(getattr(p, name), ((0, 0), (0, width - getattr(p, name).shape[1]),
                                                                (0, 0)), constant_values=np.nan) for p in parts])

        values = {f.name: padded(f.name) if f.name == "neighbours" else
                  np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        return cls(**values)

    def save(self, path: str | os.PathLike) -> None:
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, version=SAMPLES_VERSION, **{f.name: getattr(self, f.name) for f in fields(self)})

    @classmethod
    def load(cls, path: str | os.PathLike) -> WaypointSamples:
        try:
            with np.load(path) as data:
                if int(data["version"]) != SAMPLES_VERSION:
                    raise VpnavError(f"{path}: waypoint samples of format {int(data['version'])}")
                return cls(**{f.name: data[f.name] for f in fields(cls)})
        except (OSError, KeyError, ValueError) as e:
            raise VpnavError(f"{path} is not a vpnav waypoint sample file ({e})") from None

    def valid_targets(self, i: int) -> np.ndarray:
        return _rows(self.targets[i])

    def valid_neighbours(self, i: int) -> np.ndarray:
        return _rows(self.neighbours[i])


def _rows(points: np.ndarray) -> np.ndarray:
    return points[~np.isnan(points[:, 0])]


# --------------------------------------------------------------------------------------------------------------
# Free space and navigable points
# --------------------------------------------------------------------------------------------------------------


def grid_free_distance(occupancy: Occupancy, positions: np.ndarray, headings: np.ndarray,
                       reach: float = PROBE_RANGE) -> np.ndarray:
    """(P, A) how far the agent standing at ``positions`` (P, 3) walks straight in each direction of the heatmap
    (relative to world ``headings`` (P,)) before its body meets an obstacle: the simulator's half-cell sub-steps
    along the grid's edges, all rays at once, up to ``reach`` metres."""
    nodes = occupancy.snap(positions)
    if np.any(nodes < 0):
        raise VpnavError(f"scan {occupancy.scan}: a waypoint sample lies off the walkable area")
    p = len(positions)
    step = 0.5 * occupancy.resolution
    ray_heading = (np.asarray(headings)[:, None] + np.arange(ANGLE_BINS) * BIN_ANGLE).reshape(-1)
    xy = np.repeat(np.asarray(positions, np.float64)[:, :2], ANGLE_BINS, 0)
    steps = np.full(p * ANGLE_BINS, int(np.ceil(reach / step)))
    _, _, made = march(occupancy, xy, np.repeat(nodes, ANGLE_BINS), direction(ray_heading)[:, :2] * step, steps)
    return np.minimum(made * step, reach).reshape(p, ANGLE_BINS)


def relative_polar(origin: np.ndarray, heading: float, points: np.ndarray) -> np.ndarray:
    """(n, 2) (angle relative to ``heading``, horizontal distance) of world ``points`` (n, 3) seen from
    ``origin``."""
    d = np.asarray(points, np.float64)[:, :2] - np.asarray(origin, np.float64)[:2]
    angle = wrap_angle(heading_of(d[:, 0], d[:, 1]) - heading)
    return np.column_stack([angle, np.hypot(d[:, 0], d[:, 1])])


def reachable(points: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(n,) whether each (angle, distance) point lies within 3 m and a straight walk of the free profile (A,)."""
    return (points[:, 1] <= MAX_DISTANCE) & (points[:, 1] <= free[angle_bin(points[:, 0])] + REACH_TOLERANCE)


def choose_targets(neighbours: np.ndarray, free: np.ndarray, max_count: int = MAX_WAYPOINTS) -> np.ndarray:
    """(K, 2) the targets of one sample: its reachable graph neighbours (angle, distance) nearest first, then the
    open peaks of its free profile farthest first, each kept at least 30 degrees from those kept before."""
    peaks = free_space_peaks(free[None], ANGLE_BINS)[0]
    peaks = peaks[peaks >= 0]
    candidates = np.concatenate([neighbours[np.argsort(neighbours[:, 1], kind="stable")],
                                 np.column_stack([bin_angles()[peaks], np.minimum(free[peaks], MAX_DISTANCE)])])
    kept: list[np.ndarray] = []
    for point in candidates:
        if all(abs(wrap_angle(point[0] - other[0])) >= TARGET_SEPARATION - 1e-9 for other in kept):
            kept.append(point)
        if len(kept) == max_count:
            break
    return np.array(kept, np.float64).reshape(-1, 2)


def target_heatmaps(targets: np.ndarray, free: np.ndarray) -> np.ndarray:
    """(P, A, D) training heatmaps from targets (P, K, 2) (NaN padded) and free profiles (P, A): a Gaussian on
    every target (the maximum where they overlap), zero behind obstacles (cells beyond the free distance)."""
    angles, distances = bin_angles(), BIN_DISTANCES
    gap = wrap_angle(angles[None, None, :] - targets[:, :, None, 0])  # (P, K, A)
    along = np.exp(-0.5 * (gap / SIGMA_ANGLE) ** 2)
    out = np.exp(-0.5 * ((distances[None, None, :] - targets[:, :, None, 1]) / SIGMA_DISTANCE) ** 2)  # (P, K, D)
    heat = np.nan_to_num(along[..., None] * out[:, :, None, :]).max(1) if targets.shape[1] else \
        np.zeros((len(free), ANGLE_BINS, len(distances)))
    heat[distances[None, None, :] > free[:, :, None] + 0.5 * (distances[1] - distances[0])] = 0.0
    return heat.astype(np.float32)


# --------------------------------------------------------------------------------------------------------------
# Sampling a split
# --------------------------------------------------------------------------------------------------------------


def split_scans(data_dir: str | os.PathLike, split: str) -> list[str]:
    """The scans of a split, from the world's manifest.json."""
    manifest = read_json(Path(data_dir) / "manifest.json", "world manifest")
    scans = manifest.get("scenes", {}).get(split)
    if not scans:
        raise VpnavError(f"{data_dir}/manifest.json lists no scenes for split {split!r}")
    return list(scans)


def sample_scene(env: ContinuousEnv, graphs: GraphStore, scan: str, spec: SampleSpec, model: WaypointConfig
                 ) -> WaypointSamples:
    """The samples of one scene (see the module docstring), deterministic by (seed, split, scan)."""
    occupancy = env.world.occupancy(scan)
    graph = graphs[scan]
    rng = np.random.default_rng([spec.seed, *hashlib.sha256(f"{spec.split}/{scan}".encode()).digest()[:4]])
    floor = graph.positions - np.column_stack([np.zeros((len(graph), 2)), graph.heights])
    vp_nodes = occupancy.snap(floor)
    usable = np.flatnonzero(graph.included & (vp_nodes >= 0))
    n_vp = min(len(usable), int(round(spec.per_scene * spec.viewpoint_share)))
    viewpoints = rng.choice(usable, size=n_vp, replace=False) if n_vp else np.zeros(0, np.int64)
    nodes = np.concatenate([vp_nodes[viewpoints], rng.integers(0, len(occupancy), spec.per_scene - n_vp)])
    positions = occupancy.node_positions[nodes]
    headings = rng.uniform(0.0, 2 * np.pi, len(nodes))
    free = grid_free_distance(occupancy, positions, headings)
    targets = np.full((len(nodes), MAX_WAYPOINTS, 2), np.nan)
    all_neighbours: list[np.ndarray] = []
    for i in range(len(nodes)):
        neighbours = np.zeros((0, 2))
        if i < n_vp:
            near = graph.neighbors(int(viewpoints[i]))
            neighbours = relative_polar(positions[i], headings[i], floor[near])
            neighbours = neighbours[reachable(neighbours, free[i]) & (neighbours[:, 1] > 0)]
        all_neighbours.append(neighbours)
        chosen = choose_targets(neighbours, free[i])
        targets[i, : len(chosen)] = chosen
    width = max([len(n) for n in all_neighbours] + [1])
    padded = np.full((len(nodes), width, 2), np.nan)
    for i, n in enumerate(all_neighbours):
        padded[i, : len(n)] = n
    rgb, depth = env.panoramas(scan, positions, headings)
    inputs = panorama_input(model, torch.from_numpy(rgb) if model.use_rgb else None, torch.from_numpy(depth))
    return WaypointSamples(np.array([scan] * len(nodes)), positions, headings, np.arange(len(nodes)) < n_vp,
                           free.astype(np.float32), targets.astype(np.float32), padded.astype(np.float32),
                           inputs.numpy().astype(np.float16))


def load_samples(data_dir: str | os.PathLike, spec: SampleSpec, model: WaypointConfig,
                 cache: str | os.PathLike | None = None,
                 progress: Callable[[str], None] | None = None) -> WaypointSamples:
    """The samples of a split of the world in ``data_dir``, read from ``cache``/waypoints-<key>.npz when it holds
    them (the key hashes the world's manifest, the spec and the model's input settings), else made and cached
    there."""
    data_dir = Path(data_dir)
    key = json.dumps({"manifest": read_json(data_dir / "manifest.json", "world manifest"),
                      "spec": spec.__dict__, "input": [model.view_size, model.use_rgb, model.max_depth],
                      "version": SAMPLES_VERSION}, sort_keys=True)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    path = None if cache is None else Path(cache) / f"waypoints-{spec.split}-{digest}.npz"
    if path is not None and path.is_file():
        return WaypointSamples.load(path)
    env = ContinuousEnv(SceneWorld(data_dir, cache_size=1), observe=False, view_size=spec.render_size)
    graphs = GraphStore(data_dir / "connectivity")
    parts = []
    for scan in split_scans(data_dir, spec.split):
        if progress is not None:
            progress(scan)
        parts.append(sample_scene(env, graphs, scan, spec, model))
    samples = WaypointSamples.concatenate(parts)
    if path is not None:
        samples.save(path)
    return samples


# --------------------------------------------------------------------------------------------------------------
# Scores
# --------------------------------------------------------------------------------------------------------------


def _xy(points: np.ndarray) -> np.ndarray:
    return np.column_stack([np.sin(points[:, 0]), np.cos(points[:, 0])]) * points[:, 1:2]


def _found(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a),) whether each (angle, distance) point of ``a`` lies within MATCH_RADIUS of a point of ``b``."""
    if not len(a) or not len(b):
        return np.zeros(len(a), bool)
    return (np.linalg.norm(_xy(a)[:, None] - _xy(b)[None], axis=-1) <= MATCH_RADIUS).any(1)


def score_waypoints(predictions: Sequence[np.ndarray], samples: WaypointSamples,
                    members: np.ndarray | None = None) -> dict[str, float]:
    """Precision, recall and graph coverage (percentages, see the module docstring) of per-sample (K, 2)
    predictions, and the mean number of predictions, targets and reachable graph neighbours, over the samples
    ``members`` (default all)."""
    right = predicted = found = targets = covered = neighbours = 0
    chosen = range(len(predictions)) if members is None else members
    for i in chosen:
        prediction = predictions[i]
        target, graph = samples.valid_targets(i), samples.valid_neighbours(i)
        right += int(_found(prediction, np.concatenate([target, graph])).sum())
        predicted += len(prediction)
        found += int(_found(target, prediction).sum())
        targets += len(target)
        covered += int(_found(graph, prediction).sum())
        neighbours += len(graph)
    return {"precision": 100.0 * right / max(predicted, 1), "recall": 100.0 * found / max(targets, 1),
            "coverage": 100.0 * covered / max(neighbours, 1), "waypoints": predicted / max(len(chosen), 1),
            "targets": targets / max(len(chosen), 1), "neighbours": neighbours / max(len(chosen), 1),
            "samples": float(len(chosen))}


SAMPLE_KINDS = {"all": "all positions", "free_space": "away from viewpoints (free-space targets)",
                "viewpoints": "at graph viewpoints (graph neighbours first)"}


def score_by_kind(predictions: Sequence[np.ndarray], samples: WaypointSamples) -> dict[str, dict[str, float]]:
    """``score_waypoints`` over all samples, over those away from the graph's viewpoints and over those at them
    (keys of SAMPLE_KINDS)."""
    kinds = {"all": None, "free_space": np.flatnonzero(~samples.at_viewpoint),
             "viewpoints": np.flatnonzero(samples.at_viewpoint)}
    return {kind: score_waypoints(predictions, samples, members) for kind, members in kinds.items()}


TRUTH_ROW = "true waypoints (the free-space rule on the grid)"
TRUTH_NOTE = (f"{TRUTH_ROW}: the targets' own rule on the occupancy grid's free distances, what `--waypoints truth` "
              "gives VPNet-CE; at graph viewpoints it shows what free space alone places of the graph neighbours.")


def waypoint_table(rows: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    """Markdown table lines of ``score_by_kind`` scores by predictor (rows' keys) and kind of sample."""
    lines = ["| predictor | positions | precision | recall | graph coverage | waypoints | targets |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for name, by_kind in rows.items():
        for kind, r in by_kind.items():
            coverage = f"{r['coverage']:.1f}" if r["neighbours"] > 0 else "-"
            lines.append(f"| {name} | {SAMPLE_KINDS[kind]} ({int(r['samples'])}) | {r['precision']:.1f} | "
                         f"{r['recall']:.1f} | {coverage} | {r['waypoints']:.2f} | {r['targets']:.2f} |")
    return lines


class TrueWaypoints:
    """The truth in place of a waypoint predictor, for the topological map (vpnav.agents.topo_env): at the agent's
    true pose, the targets a predictor learns away from the graph's viewpoints (the open peaks of the free
    distance marched on the occupancy grid). What perfect waypoints leave of the policy's loss; "truth" names it."""

    def predict_waypoints(self, rgb: np.ndarray | None, depth: np.ndarray) -> list[np.ndarray]:
        raise VpnavError("the true waypoints come from the environment's grid, not from the views")

    def true_waypoints(self, env: ContinuousEnv, agents: Sequence[int]) -> list[np.ndarray]:
        """(K, 2) waypoints (angle relative to the heading, distance) of each of ``agents`` where it stands."""
        out = []
        for i in agents:
            occupancy = env.world.occupancy(env.episode(i).scan)
            position, heading = env.world_position(i), env.world_heading(i)
            free = grid_free_distance(occupancy, position[None], np.array([heading]))[0]
            out.append(choose_targets(np.zeros((0, 2)), free))
        return out

    @staticmethod
    def sample_waypoints(samples: WaypointSamples) -> list[np.ndarray]:
        """The true waypoints of every sample, from its stored grid free distances."""
        return [choose_targets(np.zeros((0, 2)), free.astype(np.float64)) for free in samples.free]


def evaluate_predictor(predictor: WaypointSource, data_dir: str | os.PathLike, samples: WaypointSamples,
                       render_size: int = 64, batch: int = 64) -> dict[str, dict[str, float]]:
    """The scores of ``predictor`` on ``samples`` by kind (``score_by_kind``), from their panoramas rendered afresh
    at ``render_size`` (what ContinuousObservation holds) through its ``predict_waypoints``."""
    env = ContinuousEnv(SceneWorld(Path(data_dir), cache_size=1), observe=False, view_size=render_size)
    predictions: list[np.ndarray] = [np.zeros((0, 2))] * len(samples)
    for scan in dict.fromkeys(samples.scans.tolist()):
        members = np.flatnonzero(samples.scans == scan)
        for first in range(0, len(members), batch):
            chunk = members[first:first + batch]
            rgb, depth = env.panoramas(scan, samples.positions[chunk], samples.headings[chunk])
            for i, waypoints in zip(chunk, predictor.predict_waypoints(rgb, depth), strict=True):
                predictions[i] = waypoints
    return score_by_kind(predictions, samples)
