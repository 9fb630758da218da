"""R2R-CE episodes from discrete ones: reference paths on the floor, geodesic distances and the dense ground
truth, all measured on the scene's occupancy grid (as VLN-CE converted R2R on Habitat's navmesh)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from vpnav.data.episodes import (
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    TURN_RIGHT,
    ContinuousEpisode,
    Episode,
    GroundTruth,
)
from vpnav.env.continuous import FORWARD_STEP, TURN_ANGLE
from vpnav.env.occupancy import Occupancy
from vpnav.errors import VpnavError
from vpnav.world.geometry import heading_of, wrap_angle
from vpnav.world.graph import NavGraph

GOAL_RADIUS = 3.0
DETOUR = 2.0  # a search reaches this many times the straight length it must cover (plus 2 m)


@dataclass
class Conversion:
    """The continuous episodes made from a list of discrete ones, their dense ground truth and what was dropped."""

    episodes: list[ContinuousEpisode]
    locations: dict[str, np.ndarray]  # episode_id -> (T, 3) positions every FORWARD_STEP along the geodesic path
    actions: dict[str, list[int]]  # episode_id -> the low-level actions a follower of those positions takes
    dropped: dict[str, str]  # path_id -> why


def floor_points(graph: NavGraph, path: Sequence[str]) -> np.ndarray:
    """(K, 3) the viewpoints of a path on the floor: their camera positions less their camera heights."""
    idx = [graph.index[v] for v in path]
    points = graph.positions[idx].copy()
    points[:, 2] -= graph.heights[idx]
    return points


def convert_episodes(episodes: Sequence[Episode], graph: NavGraph, occupancy: Occupancy) -> Conversion:
    """R2R-CE episodes with their dense ground truth from discrete episodes of one scan; an episode with a viewpoint
    off the walkable area or a segment with no walkable path is dropped, with the reason.

    One Dijkstra search per viewpoint that ends a segment or an episode serves every episode that needs it."""
    out = Conversion([], {}, {}, {})
    references: dict[str, np.ndarray] = {}
    for episode in episodes:
        points = floor_points(graph, episode.path)
        nodes = occupancy.snap(points)
        if np.any(nodes < 0):
            k = int(np.flatnonzero(nodes < 0)[0])
            out.dropped[str(episode.path_id)] = f"viewpoint {k} ({episode.path[k]}) is not on the walkable area"
            continue
        reference = np.where((occupancy.locate(points) >= 0)[:, None], points, occupancy.node_positions[nodes])
        reference[:, 2] = occupancy.node_z[nodes]
        references[str(episode.path_id)] = reference
    # Consecutive viewpoints of a navigation graph see each other: most segments are straight walkable lines, and
    # only the others need a search, one per viewpoint that ends one.
    segments: dict[str, dict[int, np.ndarray]] = {pid: {} for pid in references}
    searches: dict[str, list[tuple[str, int]]] = {}  # viewpoint -> (path_id, k) of the segments it ends
    by_id = {str(e.path_id): e for e in episodes}
    for pid, reference in references.items():
        for k in range(1, len(reference)):
            if occupancy.line_walkable(reference[k - 1], reference[k]):
                segments[pid][k] = reference[k - 1:k + 1]
            else:
                searches.setdefault(by_id[pid].path[k], []).append((pid, k))
    for uses in searches.values():
        pid, k = uses[0]
        field = occupancy.distance_field(references[pid][k], limit=max(_reach(references[p], j) for p, j in uses))
        for pid, k in uses:
            path = field.path_from(references[pid][k - 1])
            if len(path):
                segments[pid][k] = path
    denses: dict[str, np.ndarray] = {}
    for pid, reference in references.items():
        broken = [k for k in range(1, len(reference)) if k not in segments[pid]]
        if broken:
            out.dropped[pid] = f"no walkable path from viewpoint {broken[0] - 1} to viewpoint {broken[0]}"
            continue
        denses[pid] = joined(reference, segments[pid])
    starts = _start_distances(occupancy, {pid: references[pid] for pid in denses}, denses,
                              {pid: by_id[pid].path[-1] for pid in denses})
    for pid, dense in denses.items():
        episode, reference = by_id[pid], references[pid]
        truth = dense_ground_truth(dense, float(episode.heading))
        converted = ContinuousEpisode(
            episode_id=episode.path_id, trajectory_id=episode.path_id, scan=episode.scan,
            reference_path=reference, goal=reference[-1].copy(), goal_radius=GOAL_RADIUS,
            instruction=" ".join(episode.instructions[:1]), start_position=reference[0].copy(),
            start_heading=float(episode.heading), geodesic_distance=starts[pid])
        out.episodes.append(converted)
        out.locations[pid] = truth.locations
        out.actions[pid] = truth.actions
    return out


def joined(reference: np.ndarray, segments: Mapping[int, np.ndarray]) -> np.ndarray:
    """The dense path through (K, 3) reference points: segment k (k = 1..K-1, a grid path from the node of point
    k - 1 to the node of point k) between them. Grid paths run from cell centre to cell centre; the reference
    points themselves join them."""
    return np.concatenate([reference[:1]] + [np.vstack([segments[k][1:-1], reference[k:k + 1]])
                                             for k in range(1, len(reference))])


def walkable_path(occupancy: Occupancy, reference: np.ndarray) -> np.ndarray:
    """The dense path through (K >= 1, 3) points on the walkable area, each segment the straight line where the
    agent walks it and the grid's shortest path where it does not (as convert_episodes joins an episode's
    viewpoints); a VpnavError naming the first segment without a walkable path."""
    reference = np.asarray(reference, np.float64).reshape(-1, 3)
    segments = {}
    for k in range(1, len(reference)):
        if occupancy.line_walkable(reference[k - 1], reference[k]):
            segments[k] = reference[k - 1:k + 1]
            continue
        path = occupancy.distance_field(reference[k], limit=_reach(reference, k)).path_from(reference[k - 1])
        if not len(path):  # the way round is longer than the search reached: search everything
            path = occupancy.distance_field(reference[k]).path_from(reference[k - 1])
        if not len(path):
            raise VpnavError(f"no walkable path from point {k - 1} to point {k}")
        segments[k] = path
    return joined(reference, segments)


def dense_ground_truth(dense: np.ndarray, start_heading: float) -> GroundTruth:
    """The dense ground truth of a walked path: its positions every FORWARD_STEP and the actions that walk them."""
    locations = resample(dense, FORWARD_STEP)
    return GroundTruth(locations, follower_actions(locations, start_heading))


def _reach(reference: np.ndarray, k: int) -> float:
    """How far the search for the segment from point k - 1 to point k of a reference path must reach (metres,
    with room for a detour)."""
    return float(DETOUR * np.linalg.norm(reference[k, :2] - reference[k - 1, :2]) + 2.0)


def _start_distances(occupancy: Occupancy, references: dict[str, np.ndarray], denses: dict[str, np.ndarray],
                     goals: dict[str, str]) -> dict[str, float]:
    """Each episode's geodesic distance from its start to its goal, one search per goal viewpoint. The walked
    reference path bounds it, so the search stops a little beyond that path's length."""
    by_goal: dict[str, list[str]] = {}
    for pid, viewpoint in goals.items():
        by_goal.setdefault(viewpoint, []).append(pid)
    starts = {}
    for pids in by_goal.values():
        reach = max(float(np.linalg.norm(np.diff(denses[p], axis=0), axis=1).sum()) for p in pids)
        field = occupancy.distance_field(references[pids[0]][-1], limit=1.05 * reach + 0.5)
        for pid in pids:
            starts[pid] = float(field(references[pid][:1])[0])
            if not np.isfinite(starts[pid]):  # the grid's path is longer than the walked one: search everything
                starts[pid] = float(occupancy.distance_field(references[pid][-1])(references[pid][:1])[0])
    return starts


def resample(polyline: np.ndarray, step: float) -> np.ndarray:
    """(T, 3) points every `step` metres (horizontal arc length) along a polyline, its first and last point
    included."""
    polyline = np.asarray(polyline, np.float64)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline[:, :2], axis=0), axis=1))])
    if along[-1] <= 0.0:
        return polyline[:1].copy()
    stations = np.append(np.arange(0.0, along[-1], step), along[-1])
    if len(stations) > 2 and stations[-1] - stations[-2] < 1e-6:
        stations = stations[:-1]
    return np.column_stack([np.interp(stations, along, polyline[:, i]) for i in range(3)])


def follower_actions(locations: np.ndarray, start_heading: float) -> list[int]:
    """The turns (TURN_ANGLE each) and forward steps that walk from one location to the next, then STOP."""
    actions: list[int] = []
    heading = start_heading
    for a, b in zip(locations[:-1], locations[1:], strict=True):
        delta = b[:2] - a[:2]
        if np.hypot(*delta) < 1e-9:
            continue
        turns = int(np.round(float(wrap_angle(heading_of(delta[0], delta[1]) - heading)) / TURN_ANGLE))
        actions += [TURN_RIGHT if turns > 0 else TURN_LEFT] * abs(turns)
        heading += turns * TURN_ANGLE
        actions.append(MOVE_FORWARD)
    return actions + [STOP]
