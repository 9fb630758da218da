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
SEGMENT_SLACK = 3.0  # a segment's geodesic may be this many times its straight length (plus 2 m) before it is dropped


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


def convert_episode(episode: Episode, graph: NavGraph, occupancy: Occupancy
                    ) -> tuple[ContinuousEpisode, np.ndarray, list[int]] | str:
    """One discrete episode as an R2R-CE episode with its dense ground truth, or the reason it cannot be one
    (a viewpoint off the walkable area, a segment with no walkable path)."""
    points = floor_points(graph, episode.path)
    nodes = occupancy.snap(points)
    if np.any(nodes < 0):
        k = int(np.flatnonzero(nodes < 0)[0])
        return f"viewpoint {k} ({episode.path[k]}) is not on the walkable area"
    on_grid = occupancy.locate(points)
    reference = np.where((on_grid >= 0)[:, None], points, occupancy.node_positions[nodes])
    reference[:, 2] = occupancy.node_z[nodes]
    pieces = [reference[:1]]
    for k in range(1, len(reference)):
        straight = float(np.linalg.norm(reference[k, :2] - reference[k - 1, :2]))
        field = occupancy.distance_field(reference[k], limit=SEGMENT_SLACK * straight + 2.0)
        segment = field.path_from(reference[k - 1])
        if len(segment) == 0:
            return f"no walkable path from viewpoint {k - 1} to viewpoint {k}"
        pieces.append(segment[1:])
    dense = np.concatenate(pieces)
    along = float(np.linalg.norm(np.diff(dense, axis=0), axis=1).sum())
    goal_field = occupancy.distance_field(reference[-1], limit=along + 1.0)
    d0 = float(goal_field(reference[:1])[0])
    locations = resample(dense, FORWARD_STEP)
    converted = ContinuousEpisode(
        episode_id=episode.path_id, trajectory_id=episode.path_id, scan=episode.scan, reference_path=reference,
        goal=reference[-1].copy(), goal_radius=GOAL_RADIUS, instruction=" ".join(episode.instructions[:1]),
        start_position=reference[0].copy(), start_heading=float(episode.heading), geodesic_distance=d0)
    return converted, locations, follower_actions(locations, float(episode.heading))


def convert_episodes(episodes: Sequence[Episode], graph: NavGraph, occupancy: Occupancy) -> Conversion:
    """convert_episode for episodes of one scan; the ones that cannot be converted are dropped and counted."""
    out = Conversion([], {}, {}, {})
    for episode in episodes:
        result = convert_episode(episode, graph, occupancy)
        if isinstance(result, str):
            out.dropped[str(episode.path_id)] = result
            continue
        converted, locations, actions = result
        out.episodes.append(converted)
        out.locations[str(converted.episode_id)] = locations
        out.actions[str(converted.episode_id)] = actions
    return out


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
