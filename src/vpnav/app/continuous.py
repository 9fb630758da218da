"""The continuous setting of the tap-to-navigate page: taps as free points on the walkable area, and the R2R-CE
episode (with its dense ground truth) a route of them makes.

A tap (floor, (u, v)) is a point of its floor map (the scan's MapFrame gives its x, y). It must land on the
walkable area of that floor, the occupancy grid's nodes (vpnav.env.occupancy) whose height puts them on that
floor (vpnav.data.prompts.floor_of_heights, as the prompt drawing assigns metric points to floors): a tap on a
walkable cell stays where it was tapped, on that cell's surface; a tap off the walkable area moves to the
nearest walkable cell centre within SNAP_RADIUS, and one farther off is refused. Consecutive points must lie
on one connected part of the walkable area (else no agent can walk the route). A point nearer than
MIN_SEPARATION to the one before adds nothing (as a tap snapping to the viewpoint before does in the discrete
setting).

The episode a route makes starts at the first point facing the second, ends at the last one (VLN-CE's 3 m goal
radius) and has the points as its reference path; its dense ground truth joins them by the grid's geodesics
(vpnav.env.episodes_ce.walkable_path, as `vpnav synth build` joins viewpoints), every 0.25 m.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from scipy.spatial import cKDTree

from vpnav.data.episodes import ContinuousEpisode, GroundTruth
from vpnav.data.prompts import PromptImage, Waypoint, continuous_waypoints, floor_of_heights
from vpnav.env.episodes_ce import GOAL_RADIUS, dense_ground_truth, walkable_path
from vpnav.env.occupancy import DistanceField, Occupancy
from vpnav.errors import VpnavError
from vpnav.world.geometry import heading_of
from vpnav.world.mapframe import MapFrame

SNAP_RADIUS = 0.5  # metres: a tap this near the walkable area moves onto it
MIN_SEPARATION = 0.25  # metres (one forward step): a point nearer the one before adds nothing


@dataclass(frozen=True)
class ContinuousRoute:
    """Taps on one scan's floor maps in the order they were made; the points on the walkable area they stand
    for ((K, 3) metres, MP3D frame, floor level), the tap each point comes from and how far it was moved onto
    the walkable area, the points on the maps (what the prompt draws) and the prompt (none with fewer than two
    points)."""

    setting: ClassVar[str] = "continuous"
    scan: str
    taps: tuple[Waypoint, ...]
    points: np.ndarray
    sources: tuple[int, ...]
    moved: tuple[float, ...]
    waypoints: tuple[Waypoint, ...]
    prompts: tuple[PromptImage, ...]

    @property
    def complete(self) -> bool:
        """Whether the route has a prompt to follow (at least two points)."""
        return len(self.points) >= 2


class WalkableFloor:
    """The walkable nodes of one floor of a scan's grid, for snapping taps."""

    def __init__(self, occupancy: Occupancy, map_floors: Sequence[dict], floor: int):
        self.occupancy = occupancy
        self.on_floor = floor_of_heights(occupancy.node_z, map_floors) == floor
        self.nodes = np.flatnonzero(self.on_floor)
        self.tree = cKDTree(occupancy.node_xy[self.nodes]) if len(self.nodes) else None

    def place(self, xy: np.ndarray) -> tuple[np.ndarray, int, float] | None:
        """The point on this floor's walkable area a tap at world `xy` stands for, its node and how far it was
        moved; None when no walkable cell of the floor lies within SNAP_RADIUS."""
        occupancy = self.occupancy
        cells, inside = occupancy.cells_of(xy)
        if inside[0]:
            here = [int(n) for n in occupancy.slot_node[:, cells[0]] if n >= 0 and self.on_floor[n]]
            if here:
                node = here[0]
                return np.array([xy[0], xy[1], occupancy.node_z[node]]), node, 0.0
        if self.tree is None:
            return None
        distance, k = self.tree.query(xy, distance_upper_bound=SNAP_RADIUS)
        if not np.isfinite(distance):
            return None
        node = int(self.nodes[k])
        return occupancy.node_positions[node].copy(), node, float(distance)


def place_taps(taps: Sequence[Waypoint], frame: MapFrame, occupancy: Occupancy,
               floor: dict[int, WalkableFloor]) -> tuple[np.ndarray, list[int], list[float]]:
    """The points of a route's taps on the walkable area ((K, 3)), the tap each comes from and how far it was
    moved (see the module docstring); a VpnavError naming a tap off the walkable area or one no walkable path
    joins to the point before."""
    points: list[np.ndarray] = []
    sources: list[int] = []
    moved: list[float] = []
    last_node = -1
    for i, (f, (u, v)) in enumerate(taps):
        placed = floor[f].place(frame.to_world(np.array([u, v], np.float64)))
        if placed is None:
            raise VpnavError(f"tap {i} at ({u:.1f}, {v:.1f}) on floor {f} is off the walkable area: no place the "
                             f"agent can stand on lies within {SNAP_RADIUS} m of it")
        point, node, distance = placed
        if points and np.linalg.norm(point - points[-1]) < MIN_SEPARATION:
            continue
        if points and occupancy.components[node] != occupancy.components[last_node]:
            raise VpnavError(f"tap {i} cannot be reached from tap {sources[-1]}: no walkable path joins them (they "
                             "lie on parts of the walkable area that do not meet)")
        points.append(point)
        sources.append(i)
        moved.append(distance)
        last_node = node
    return np.array(points, np.float64).reshape(-1, 3), sources, moved


def route_waypoints(points: np.ndarray, frame: MapFrame, map_floors: Sequence[dict]) -> list[Waypoint]:
    """Metric points on the scan's maps: (floor, (u, v)), as the prompt drawing places them."""
    return continuous_waypoints(points, frame, map_floors, "taps") if len(points) else []


def route_episode(route: ContinuousRoute, episode_id: str) -> ContinuousEpisode:
    """The route as an R2R-CE episode (see the module docstring), without its geodesic distance (route_truth
    measures it)."""
    if not route.complete:
        raise VpnavError("a route needs taps on at least two places of the walkable area")
    points = route.points
    start_heading = float(np.mod(heading_of(*(points[1, :2] - points[0, :2])), 2 * np.pi))
    return ContinuousEpisode(episode_id, episode_id, route.scan, reference_path=points, goal=points[-1].copy(),
                             goal_radius=GOAL_RADIUS, start_position=points[0].copy(), start_heading=start_heading)


def route_truth(episode: ContinuousEpisode, occupancy: Occupancy, goal_field: DistanceField | None = None
                ) -> tuple[float, GroundTruth]:
    """A route episode's geodesic start-to-goal distance and its dense ground truth, measured on the grid
    (`goal_field`: the distance field to its goal when one is at hand)."""
    goal_field = goal_field or occupancy.distance_field(episode.goal)
    distance = float(goal_field(episode.start_position[None])[0])
    return distance, dense_ground_truth(walkable_path(occupancy, episode.reference_path), episode.start_heading)
