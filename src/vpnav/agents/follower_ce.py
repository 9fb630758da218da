"""The training-free prompt follower in the continuous setting: reads the arrows, walks the metric waypoints.

Like the discrete follower (vpnav.agents.follower) it uses only its observations: its position and heading in
the episode frame, the depth panorama and the prompt images' pixels.

Model. A prompt image's drawn waypoint p (prompt px) and its place x (episode frame, metres) are related,
relative to the image's first waypoint p0 and its place x0, by
    p - p0 = diag(sx, -sy) R(theta)^T (x - x0) / mpp
(the discrete follower's model: sx, sy the prompt px per map px, read off the arrows by vpnav.agents.arrows;
mpp the map's metres per pixel; theta the map's orientation in the episode frame, 0 with the compass). The
agent starts on the first image's p0, so x0 is its start; the scales are the arrows' ones (on VPN-Synth they
put the last waypoint within 1 m of its place). Without the compass, theta is registered at the start: the
depth panorama's free space, projected to the floor, must fall on the image's walkable (non-black) pixels and
the way to the first drawn waypoint must be open; the best of a 5 degree grid is kept.

Motion. The agent steers towards the farthest waypoint of the current image that it can reach in a straight
line (the depth panorama, turned into obstacle points on the floor plane, shows the corridor of its body free),
at least the next one. When the way is blocked within LOOKAHEAD it follows the shortest way around the
obstacles seen so far on this floor (a map of their cells, grown by the body's radius and slack). A forward
step that does not move it starts a try-out: turn towards the freer side, two steps, resume. It stops within
`stop_radius` of the last waypoint.

Floors. At the end of an image with another one after it, the agent walks on along the stairs (the last
arrow's way, else the next image's first arrow's way) until its height settles on a new level; the next image's
first waypoint is put where its height crossed the middle between the old and the new level (the drawing puts a
path point on the floor it is nearer to), `stair_lead` metres on, and the route goes on from there.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from vpnav.agents.arrows import ParsedPrompt, parse_prompts
from vpnav.agents.follower import DEFAULT_MPP, drawn_to_frame, walkable_mask, with_a_waypoint
from vpnav.data.episodes import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from vpnav.env.continuous import CAMERA_HEIGHT, FORWARD_STEP, ContinuousObservation
from vpnav.world.geometry import heading_of, wrap_angle

BODY_CLEARANCE = 0.2  # metres either side of the way that must be free of obstacle points (radius 0.1 + slack)
OBSTACLE_BAND = (0.3, 1.6)  # metres above the floor where a seen point blocks the body ...
STAIR_SLOPE = 0.7  # ... unless it lies lower than this times its distance (the treads of a rising flight) ...
TREAD_TOP = 0.9  # ... and lower than this (higher points are walls and furniture seen from afar)
PIXEL_STRIDE = 2  # every second row and column of the depth views is used
LOOKAHEAD = 1.0  # metres of the way to the target that must be open before the agent steers around
HEADING_SLACK = np.radians(10.0)  # the agent steps forward while its bearing is this near the wanted one
DETOUR_BEARINGS = np.radians(np.arange(15.0, 181.0, 15.0))  # tried either side when the way is blocked
MAX_SIGHT = 8.0  # metres: a waypoint farther than this is never taken as reachable in a straight line
LEVEL_CHANGE = 0.5  # metres of height change that put the agent on a flight of stairs
FLAT_MOVES = 3  # forward moves without height change that end a flight
MAX_STAIR_WALK = 40  # actions spent walking stairs at most
TRYOUT_TURNS = 3  # a try-out turns this many times (45 degrees) ...
TRYOUT_STEPS = 2  # ... then steps forward this many times
TARGET_BUDGET = 4.0  # actions per forward step's worth of distance before a waypoint is given up ...
TARGET_SLACK = 24  # ... plus these
CELL = 0.1  # metres: the obstacle map's cells
INFLATE = 2  # cells an obstacle is grown by for planning (the body's radius and slack)
PLAN_MARGIN = 20  # cells around the agent and its target that the planner searches
PATH_LEAD = 8  # cells along the planned path to the point the agent steers at
THETA_GRID = np.radians(np.arange(0.0, 360.0, 5.0))
FREE_SAMPLES = 8  # points sampled along each depth column's free ray for the registration
REGISTER_RANGE = 5.0  # metres of free space used by the registration


class ObstacleMap:
    """The obstacle cells seen so far on one level, in the episode frame, and shortest ways around them."""

    def __init__(self) -> None:
        self.cells = np.zeros((0, 2), np.int64)

    def add(self, points: np.ndarray) -> None:
        """Mark the cells of episode-frame obstacle points (n, 2)."""
        if len(points):
            cells = np.floor(points / CELL).astype(np.int64)
            self.cells = np.unique(np.vstack([self.cells, cells]), axis=0)

    def way_point(self, here: np.ndarray, target: np.ndarray) -> np.ndarray | None:
        """The point PATH_LEAD cells along the shortest way from `here` towards `target` around the inflated
        obstacles (to the free cell nearest the target when it lies in one), None when no way leads on."""
        a, b = np.floor(here / CELL).astype(np.int64), np.floor(target / CELL).astype(np.int64)
        lo = np.minimum(a, b) - PLAN_MARGIN
        shape = tuple(int(n) for n in (np.maximum(a, b) + PLAN_MARGIN - lo + 1))
        blocked = np.zeros(shape, np.uint8)
        local = self.cells - lo
        inside = np.all((local >= 0) & (local < shape), axis=1)
        blocked[local[inside, 0], local[inside, 1]] = 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * INFLATE + 1, 2 * INFLATE + 1))
        free = cv2.dilate(blocked, kernel) == 0
        start = tuple(a - lo)
        free[start] = True
        index = np.full(shape, -1, np.int64)
        index[free] = np.arange(int(free.sum()))
        rows, cols, weights = [], [], []
        for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
            src = index[max(-di, 0): shape[0] - max(di, 0), max(-dj, 0): shape[1] - max(dj, 0)]
            dst = index[max(di, 0): shape[0] + min(di, 0) or None, max(dj, 0): shape[1] + min(dj, 0) or None]
            ok = (src >= 0) & (dst >= 0)
            rows.append(src[ok])
            cols.append(dst[ok])
            weights.append(np.full(int(ok.sum()), np.hypot(di, dj)))
        n = int(free.sum())
        graph = csr_matrix((np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
        distance, previous = dijkstra(graph, directed=False, indices=int(index[start]), return_predecessors=True)
        cells = np.argwhere(free)
        reached = np.isfinite(distance)
        gap = np.hypot(*(cells[reached] - (b - lo)).T)
        goal = int(np.flatnonzero(reached)[int(np.argmin(gap))])
        path = [goal]
        while previous[path[-1]] >= 0:
            path.append(int(previous[path[-1]]))
        if len(path) < 2:
            return None
        lead = path[max(len(path) - 1 - PATH_LEAD, 0)]
        return (cells[lead] + lo + 0.5) * CELL


@dataclass
class _Route:
    """One episode's plan: the parsed images, the registration and where the agent is along them."""

    prompts: list[ParsedPrompt]
    walkable: list[np.ndarray]
    theta: float = 0.0
    scales: list[np.ndarray] = field(default_factory=list)  # per image (sx, sy)
    image: int = 0
    anchor: np.ndarray = field(default_factory=lambda: np.zeros(2))  # episode-frame place of the image's p0
    target: int = 1  # index of the waypoint being walked to in the current image
    level: float = 0.0  # the height at which the current image began
    stairs: list[np.ndarray] | None = None  # positions along a flight being walked (None: not on one)
    stair_way: np.ndarray = field(default_factory=lambda: np.zeros(2))
    obstacles: ObstacleMap = field(default_factory=ObstacleMap)  # on the current image's floor
    queue: list[int] = field(default_factory=list)  # actions of a try-out under way
    spent: int = 0  # actions spent on the current target
    last_position: np.ndarray | None = None
    last_action: int = -1
    mpp: float = DEFAULT_MPP

    def waypoints(self, image: int | None = None, anchor: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) episode-frame waypoints of an image (the current one) under the registration."""
        k = self.image if image is None else image
        start = self.anchor if anchor is None else anchor
        return start + drawn_to_frame(self.prompts[k].waypoints - self.prompts[k].waypoints[:1], self.theta,
                                      self.scales[k], self.mpp)


def frame_to_drawn(offsets: np.ndarray, theta: np.ndarray, scale: np.ndarray, mpp: float) -> np.ndarray:
    """Episode-frame offsets (n, 2) metres -> drawn offsets (T, n, 2) prompt px for each of T thetas and the
    matching (T, 2) scales (the inverse of `drawn_to_frame`)."""
    c, s = np.cos(theta)[:, None], np.sin(theta)[:, None]
    x, y = offsets[:, 0][None], offsets[:, 1][None]
    east, north = c * x + s * y, -s * x + c * y
    return np.stack([east * scale[:, :1] / mpp, -north * scale[:, 1:] / mpp], -1)


class DepthScan:
    """What one depth panorama shows on the floor plane, relative to the agent, in the episode frame: obstacle
    points (those at a height the body occupies) and free points (sampled along each ray before what it hit)."""

    def __init__(self, obstacles: np.ndarray, free: np.ndarray):
        self.obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 2)
        self.free = np.asarray(free, dtype=np.float64).reshape(-1, 2)

    @classmethod
    def from_observation(cls, obs: ContinuousObservation) -> DepthScan:
        """The points of an observation's depth panorama (every PIXEL_STRIDE-th row and column)."""
        depth = np.asarray(obs.depth, dtype=np.float64)[:, ::PIXEL_STRIDE, ::PIXEL_STRIDE]
        views, rows, cols = depth.shape
        size = obs.depth.shape[-1]
        focal = size / 2.0  # 90 degree field of view
        x = (np.arange(0, size, PIXEL_STRIDE) + 0.5 - size / 2.0) / focal
        y = (size / 2.0 - np.arange(0, size, PIXEL_STRIDE) - 0.5) / focal
        bearing = (obs.frame_heading + np.asarray(obs.view_headings)[:, None, None]
                   + np.arctan(x)[None, None, :])
        bearing = np.broadcast_to(bearing, depth.shape)
        reach = depth * np.sqrt(1.0 + x[None, None, :] ** 2)  # horizontal distance of the hit
        height = CAMERA_HEIGHT + depth * y[None, :, None]
        hit = depth > 0
        east, north = np.sin(bearing), np.cos(bearing)
        low, high = OBSTACLE_BAND
        blocks = hit & (height > low) & (height < high) & (height > np.minimum(STAIR_SLOPE * reach, TREAD_TOP))
        obstacles = np.column_stack([(reach * east)[blocks], (reach * north)[blocks]])
        # free space: the horizontal rays (rows at the horizon) up to their hit, or REGISTER_RANGE
        horizon = slice(rows // 2 - 1, rows // 2 + 1)
        ray = np.where(hit[:, horizon], reach[:, horizon], REGISTER_RANGE).min(1)  # (V, cols)
        t = np.linspace(0.2, 0.9, FREE_SAMPLES)[None, None, :] * np.minimum(ray, REGISTER_RANGE)[..., None]
        b = bearing[:, 0, :][..., None]
        return cls(obstacles, np.column_stack([(t * np.sin(b)).ravel(), (t * np.cos(b)).ravel()]))

    def open_length(self, heading: float, length: float) -> float:
        """How far along `heading` (episode frame) the body's corridor is free, up to `length`."""
        if not len(self.obstacles):
            return length
        way = np.array([np.sin(heading), np.cos(heading)])
        along = self.obstacles @ way
        across = np.abs(self.obstacles @ np.array([way[1], -way[0]]))
        inside = (along > 0) & (along < length) & (across < BODY_CLEARANCE)
        return float(along[inside].min()) if inside.any() else length


class ContinuousFollower:
    """Follows the drawn arrows with low-level actions (see the module docstring).

    `mpp`: the maps' metres per pixel; `max_steps`: the environment's step limit; `cropped`: False for prompts
    of form a; `reach`: metres from a waypoint at which it counts as passed; `stop_radius`: metres from the
    last waypoint at which the agent stops; `stair_lead`: metres past the mid-height crossing of a flight where
    the next image's first waypoint is put.
    """

    def __init__(self, mpp: float = DEFAULT_MPP, max_steps: int | None = None, cropped: bool = True,
                 reach: float = 0.5, stop_radius: float = 1.0, stair_lead: float = 0.6):
        if mpp <= 0:
            raise ValueError(f"metres per pixel must be positive, got {mpp}")
        self.mpp = mpp
        self.max_steps = max_steps
        self.cropped = cropped
        self.reach = reach
        self.stop_radius = stop_radius
        self.stair_lead = stair_lead
        self._routes: list[_Route] = []

    # --- protocol ---------------------------------------------------------------------------------------

    def reset(self, observations: list[ContinuousObservation]) -> None:
        self._routes = [self._plan(obs) for obs in observations]

    def act(self, observations: list[ContinuousObservation]) -> list[int]:
        return [STOP if obs.done else self._decide(route, obs)
                for route, obs in zip(self._routes, observations, strict=True)]

    # --- registration -----------------------------------------------------------------------------------

    def _plan(self, obs: ContinuousObservation) -> _Route:
        prompts = [with_a_waypoint(p) for p in parse_prompts(obs.prompts, self.cropped)]
        route = _Route(prompts, [walkable_mask(image) for image in obs.prompts], mpp=self.mpp)
        route.scales = [np.asarray(p.scale.xy, dtype=np.float64) for p in prompts]
        route.anchor = np.asarray(obs.position[:2], dtype=np.float64).copy()
        route.level = float(obs.position[2])
        if prompts:
            route.theta = 0.0 if obs.heading is not None else self.register(prompts[0], route.walkable[0],
                                                                             DepthScan.from_observation(obs))
        return route

    def register(self, prompt: ParsedPrompt, walkable: np.ndarray, scan: DepthScan) -> float:
        """The first image's orientation theta without the compass: the one of THETA_GRID whose cost is least,
        the cost being the share of free points that land off the walkable pixels plus the blocked share of
        the straight way to the first drawn step (the scales are the arrows' ones)."""
        scale = np.asarray(prompt.scale.xy, dtype=np.float64)
        scales = np.broadcast_to(scale, (len(THETA_GRID), 2))
        drawn = frame_to_drawn(scan.free, THETA_GRID, scales, self.mpp) + prompt.waypoints[0]
        u, v = np.round(drawn[..., 0]).astype(np.int64), np.round(drawn[..., 1]).astype(np.int64)
        height, width = walkable.shape
        inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
        on_map = inside & walkable[np.clip(v, 0, height - 1), np.clip(u, 0, width - 1)]
        cost = 1.0 - on_map.mean(1)
        if len(prompt.waypoints) > 1:
            cost = cost + self._blocked_share(prompt, THETA_GRID, scales, scan)
        return float(THETA_GRID[int(np.argmin(cost))])

    def _blocked_share(self, prompt: ParsedPrompt, thetas: np.ndarray, scales: np.ndarray, scan: DepthScan
                       ) -> np.ndarray:
        """(T,) the share of the straight way to the first drawn step that the depth shows blocked."""
        out = np.zeros(len(thetas))
        step = prompt.waypoints[1] - prompt.waypoints[0]
        for k, (theta, scale) in enumerate(zip(thetas, scales, strict=True)):
            offset = drawn_to_frame(step[None], float(theta), scale, self.mpp)[0]
            length = min(float(np.hypot(*offset)), MAX_SIGHT)
            if length > 0:
                out[k] = 1.0 - scan.open_length(heading_of(offset[0], offset[1]), length) / length
        return out

    # --- motion -----------------------------------------------------------------------------------------

    def _decide(self, route: _Route, obs: ContinuousObservation) -> int:
        position = np.asarray(obs.position, dtype=np.float64)
        moved = route.last_position is None or np.hypot(*(position[:2] - route.last_position[:2])) > 0.02
        stuck = route.last_action == MOVE_FORWARD and not moved
        route.last_position = position
        action = self._next_action(route, obs, position, stuck)
        route.last_action = action
        route.spent += 1
        return action

    def _next_action(self, route: _Route, obs: ContinuousObservation, position: np.ndarray, stuck: bool) -> int:
        if not route.prompts:
            return STOP
        if self.max_steps is not None and obs.step >= self.max_steps - 1:
            return STOP
        scan = DepthScan.from_observation(obs)
        route.obstacles.add(scan.obstacles + position[:2])
        if stuck and not route.queue:
            route.queue = self._tryout(obs, scan)
        if route.queue:
            return route.queue.pop(0)
        if route.stairs is not None:
            return self._walk_stairs(route, obs, position, scan)
        here = position[:2]
        points = route.waypoints()
        last_image = route.image == len(route.prompts) - 1
        if last_image and np.hypot(*(points[-1] - here)) < self.stop_radius:
            return STOP
        self._advance(route, here, points, scan)
        if route.target >= len(points):
            if last_image:
                return STOP
            route.stairs = [position]
            route.stair_way = self._stair_way(route)
            return self._walk_stairs(route, obs, position, scan)
        return self._steer(obs, scan, points[route.target] - here, route.obstacles, here)

    def _advance(self, route: _Route, here: np.ndarray, points: np.ndarray, scan: DepthScan) -> None:
        """Move the target on past the waypoints reached, to the farthest one reachable in a straight line,
        or past a waypoint that took too long."""
        n = len(points)
        while route.target < n and np.hypot(*(points[route.target] - here)) < self.reach:
            route.target, route.spent = route.target + 1, 0
        for k in range(n - 1, route.target, -1):
            offset = points[k] - here
            length = float(np.hypot(*offset))
            if length < MAX_SIGHT and scan.open_length(heading_of(offset[0], offset[1]), length) >= length:
                route.target, route.spent = k, 0
                break
        if route.target < n:
            budget = TARGET_BUDGET * np.hypot(*(points[route.target] - here)) / FORWARD_STEP + TARGET_SLACK
            if route.spent > budget and route.target < n - 1:
                route.target, route.spent = route.target + 1, 0

    def _steer(self, obs: ContinuousObservation, scan: DepthScan, offset: np.ndarray,
               obstacles: ObstacleMap | None = None, here: np.ndarray | None = None) -> int:
        """Turn towards the offset's bearing, else step forward. When the depth shows its way blocked within
        LOOKAHEAD, the agent steers along the shortest way around the obstacles seen (given `obstacles`), or
        else at the nearest open bearing."""
        wanted = heading_of(offset[0], offset[1])
        length = min(float(np.hypot(*offset)), LOOKAHEAD)
        bearing = wanted
        if scan.open_length(wanted, length) < length:
            way = None if obstacles is None or here is None else obstacles.way_point(here, here + offset)
            if way is not None:
                bearing = heading_of(*(way - here))
            else:
                for turn in DETOUR_BEARINGS:
                    open_ = [b for b in (wanted + turn, wanted - turn) if scan.open_length(b, length) >= length]
                    if open_:
                        bearing = open_[0]
                        break
        error = float(wrap_angle(bearing - obs.frame_heading))
        if abs(error) > HEADING_SLACK:
            return TURN_RIGHT if error > 0 else TURN_LEFT
        return MOVE_FORWARD

    def _tryout(self, obs: ContinuousObservation, scan: DepthScan) -> list[int]:
        """A try-out after a blocked step: turn 45 degrees to the freer side, then step forward."""
        right = scan.open_length(obs.frame_heading + np.pi / 4, 2.0)
        left = scan.open_length(obs.frame_heading - np.pi / 4, 2.0)
        turn = TURN_RIGHT if right >= left else TURN_LEFT
        return [turn] * TRYOUT_TURNS + [MOVE_FORWARD] * TRYOUT_STEPS

    # --- stairs -----------------------------------------------------------------------------------------

    def _stair_way(self, route: _Route) -> np.ndarray:
        """The direction to walk the flight in: the current image's last arrow, else the next one's first."""
        points = route.waypoints()
        if len(points) > 1:
            way = points[-1] - points[-2]
        else:
            nxt = route.waypoints(route.image + 1, np.zeros(2))
            way = nxt[1] - nxt[0] if len(nxt) > 1 else np.array([0.0, 1.0])
        return way / max(float(np.hypot(*way)), 1e-9)

    def _walk_stairs(self, route: _Route, obs: ContinuousObservation, position: np.ndarray, scan: DepthScan
                     ) -> int:
        assert route.stairs is not None
        if not np.array_equal(route.stairs[-1], position):
            route.stairs.append(position)
        walked = np.array(route.stairs)
        heights = walked[:, 2]
        on_flight = np.abs(heights - route.level).max() > LEVEL_CHANGE
        settled = len(heights) > FLAT_MOVES and np.ptp(heights[-FLAT_MOVES - 1:]) < 0.03
        if (on_flight and settled) or route.spent > MAX_STAIR_WALK:
            self._next_image(route, walked)
            return self._next_action(route, obs, position, False)
        return self._steer(obs, scan, route.stair_way * LOOKAHEAD)

    def _next_image(self, route: _Route, walked: np.ndarray) -> None:
        """Start the next image at the flight's mid-height crossing (see the module docstring)."""
        middle = 0.5 * (route.level + walked[-1, 2])
        side = np.sign(walked[:, 2] - middle)
        crossed = np.flatnonzero(side != side[0])
        at = walked[crossed[0], :2] if len(crossed) else walked[-1, :2]
        route.image += 1
        route.anchor = at + self.stair_lead * route.stair_way
        route.level = float(walked[-1, 2])
        route.target, route.spent, route.stairs = 1, 0, None
        route.obstacles = ObstacleMap()


def follower_agent(mpp: float = DEFAULT_MPP, form: str = "e", max_steps: int | None = None
                   ) -> ContinuousFollower:
    """The registry's factory: a ContinuousFollower for maps of `mpp` metres per pixel, prompts of `form` and
    the environment's step limit `max_steps`."""
    return ContinuousFollower(mpp=mpp, max_steps=max_steps, cropped=form != "a")
