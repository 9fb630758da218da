"""R2R-CE episodes from discrete ones: reference paths on the floor, geodesic distances and the dense ground
truth, all measured on the scene's occupancy grid (as VLN-CE converted R2R on Habitat's navmesh)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from vpnav.data.episodes import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, ContinuousEpisode, Episode
from vpnav.env.continuous import FORWARD_STEP, TURN_ANGLE
from vpnav.env.occupancy import Occupancy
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
    segments: dict[str, dict[str, np.ndarray]] = {}  # path_id -> "k" -> grid path from viewpoint k - 1 to k
    starts: dict[str, float] = {}
    searches: dict[str, list[tuple[str, int]]] = {}  # viewpoint -> (path_id, k) of the segments and goals it ends
    by_id = {str(e.path_id): e for e in episodes}
    for pid in references:
        for k, viewpoint in enumerate(by_id[pid].path[1:], start=1):
            searches.setdefault(viewpoint, []).append((pid, k))
    for uses in searches.values():
        pid, k = uses[0]
        field = occupancy.distance_field(references[pid][k], limit=max(_reach(references[p], j) for p, j in uses))
        for pid, k in uses:
            reference = references[pid]
            path = field.path_from(reference[k - 1])
            segments.setdefault(pid, {})[str(k)] = path
            if k == len(reference) - 1:
                starts[pid] = float(field(reference[:1])[0])
                if not np.isfinite(starts[pid]) and len(path):  # a detour beyond the search's reach
                    starts[pid] = float(occupancy.distance_field(reference[k])(reference[:1])[0])
    for pid, reference in references.items():
        episode, pieces = by_id[pid], segments.get(pid, {})
        broken = [k for k in range(1, len(reference)) if len(pieces.get(str(k), ())) == 0]
        if broken:
            out.dropped[pid] = f"no walkable path from viewpoint {broken[0] - 1} to viewpoint {broken[0]}"
            continue
        # Each grid path runs from cell centre to cell centre; the reference points themselves join them.
        dense = np.concatenate([reference[:1]] + [np.vstack([pieces[str(k)][1:-1], reference[k:k + 1]])
                                                  for k in range(1, len(reference))])
        locations = resample(dense, FORWARD_STEP)
        converted = ContinuousEpisode(
            episode_id=episode.path_id, trajectory_id=episode.path_id, scan=episode.scan,
            reference_path=reference, goal=reference[-1].copy(), goal_radius=GOAL_RADIUS,
            instruction=" ".join(episode.instructions[:1]), start_position=reference[0].copy(),
            start_heading=float(episode.heading), geodesic_distance=starts[pid])
        out.episodes.append(converted)
        out.locations[pid] = locations
        out.actions[pid] = follower_actions(locations, float(episode.heading))
    return out


def _reach(reference: np.ndarray, k: int) -> float:
    """How far a search from point k of a reference path must reach: around its segment from point k - 1, and
    back to the start when k is the goal (metres, with room for detours)."""
    straight = np.linalg.norm(np.diff(reference[: k + 1, :2], axis=0), axis=1)
    return float(DETOUR * (straight.sum() if k == len(reference) - 1 else straight[-1]) + 2.0)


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
