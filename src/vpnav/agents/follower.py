"""The training-free follower: reads the arrows off the prompt images and walks them through the graph.

It uses only what a VPN agent may use, the observations (its position and its candidates' positions in the
episode frame, and the prompt images' pixels in traversal order); it never sees the episode's path, the floors
or waypoints the prompts were drawn with, or the environment's truth.

Model. The prompt image of one floor run is the floor map cropped and resized, so a drawn waypoint p (prompt
px) and its viewpoint's position x (episode frame, metres) are related, relative to the run's first waypoint
p0 and its viewpoint x0, by
    p - p0 = diag(sx, -sy) R(theta)^T (x - x0) / mpp
with sx, sy the prompt px per map px along the image axes (the tight crop makes them differ), mpp the map's
metres per pixel (0.05 unless told) and theta the map's orientation in the episode frame (0 with the compass:
image up = world +y; unknown without it, shared by every floor).

Search. The follower matches waypoints to viewpoints one at a time, depth first, with backtracking:
- the options for waypoint k are the neighbours of the viewpoint matched to waypoint k - 1 (consecutive
  waypoints of a reference path are graph neighbours); each option is scored by a fit of (theta, sx, sy) to
  all matches of the run so far (per-axis least squares with a prior on the scales read from the arrows), and
  kept when the fit is good, best first; the fit also counts the seen viewpoints it would put on the map's
  black (every viewpoint stands on the walkable map), which tells rotations and scales apart early;
- when no neighbour matches (the parse missed a waypoint where two arrows touch), the follower passes by
  the neighbour nearest to where the last fit puts the waypoint, once, and tries again from there;
- the first step of the first run without the compass leaves theta free: each neighbour that fits defines
  its own theta (the one whose fitted scales agree best with the prior), so the rotation hypotheses are the
  neighbours; the steps after it confirm one (its fit stays good) or refute it (no neighbour fits), and the
  follower then returns (the global planner moves to any seen viewpoint) to try the next;
- between floor runs (the next prompt image) the options are the neighbours that go up or down (the images
  do not say which way: down first after a descending step, else up, steepest first); the new run starts
  there with its own scales and the same theta (or a few stair viewpoints further the same way, when its first
  step fits nowhere), and a wrong way fails to fit and is backtracked like any other option;
- with drop-first noise (the first arrow missing) the agent's start is not the first drawn waypoint but one
  step before it: the start's neighbours become candidates for the first drawn waypoint, tried first when
  told `drop_first`, else only after every match from the drawn start failed; with the compass they are
  ranked by how straight the route would go on through them, as a shortest path does (see
  `_rank_drop_first`: the image itself keeps no trace of the removed waypoint);
- the follower stops when the last waypoint of the last image is matched; when nothing is left to try, or
  with one move left before the step limit, it goes to the viewpoint that matched the most waypoints.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import cv2
import numpy as np

from vpnav.agents.arrows import ParsedPrompt, parse_prompts
from vpnav.env.discrete import Action, Observation

DEFAULT_MPP = 0.05
THETA_GRID = np.radians(np.arange(0.0, 360.0, 1.0))
REFINE_WINDOW = np.radians(np.arange(-12.0, 12.5, 1.0))
MIN_STAIR_RISE = 0.25  # metres of height change that make a move a floor change
MAX_CLIMB = 4  # stair viewpoints tried, one above the other, as the start of a floor run
SAME_LEVEL = 1.0  # viewpoints within this height of a run's anchor are on its floor map
MAP_WEIGHT = 4.0  # fit cost of each seen viewpoint that a fit puts on the map's black
SAME_PLACE = 0.75  # metres: a predicted waypoint this near a viewpoint would be that viewpoint


@dataclass
class Fit:
    """A registration of one floor run: orientation, per-axis scale and how well it explains the matches."""

    theta: float
    scale: np.ndarray  # (2,) prompt px per map px along image x, y
    cost: float


@dataclass
class Frame:
    """One level of the search: waypoint k of image f, its ranked options and the option being tried."""

    image: int
    waypoint: int
    options: list[tuple[str, Fit]]
    index: int = 0
    via: bool = False  # the options pass by on the way to the next waypoint instead of matching this one

    @property
    def node(self) -> str:
        return self.options[self.index][0]

    @property
    def fit(self) -> Fit:
        return self.options[self.index][1]


@dataclass
class EpisodeState:
    prompts: list[ParsedPrompt]
    walkable: list[np.ndarray]  # per prompt image: pixels of the map's walkable (non-black) region
    positions: dict[str, np.ndarray] = field(default_factory=dict)  # every seen viewpoint, episode frame
    neighbours: dict[str, tuple[str, ...]] = field(default_factory=dict)  # of visited viewpoints
    stack: list[Frame] = field(default_factory=list)
    best: tuple[int, float, str] | None = None  # (waypoints matched, -fit cost, viewpoint): the fallback


class Follower:
    """Follows the drawn arrows (see the module docstring).

    `mpp`: the maps' metres per pixel. `drop_first`: the prompts lack their first arrow (None: detect it).
    `pixel_sigma`: expected error of a parsed waypoint (prompt px); `scale_sigma`: relative trust in the scale
    read from the arrows; `max_cost`: the worst fit cost an option may have; `max_steps`: the environment's
    step limit (with one move left the follower goes to its best match so far); `cropped`: False for prompts
    of form a (the whole floor map, so no crop rule bounds the scale).
    """

    def __init__(self, mpp: float = DEFAULT_MPP, drop_first: bool | None = None, pixel_sigma: float = 2.5,
                 scale_sigma: float = 0.5, max_cost: float = 20.0, max_steps: int | None = None,
                 cropped: bool = True):
        if mpp <= 0:
            raise ValueError(f"metres per pixel must be positive, got {mpp}")
        self.mpp = mpp
        self.drop_first = drop_first
        self.pixel_sigma = pixel_sigma
        self.scale_sigma = scale_sigma
        self.max_cost = max_cost
        self.max_steps = max_steps
        self.cropped = cropped
        self._states: list[EpisodeState] = []

    # --- protocol ---------------------------------------------------------------------------------------

    def reset(self, observations: list[Observation]) -> None:
        self._states = []
        for obs in observations:
            masks = [walkable_mask(image) for image in obs.prompts]
            state = EpisodeState([with_a_waypoint(p) for p in parse_prompts(obs.prompts, self.cropped)], masks)
            self._observe(state, obs)
            state.stack = [Frame(0, 0, self._start_options(state, obs))]
            self._states.append(state)

    def act(self, observations: list[Observation]) -> list[Action]:
        actions = []
        for state, obs in zip(self._states, observations, strict=True):
            if obs.done:
                actions.append(Action.stop())
                continue
            self._observe(state, obs)
            actions.append(self._decide(state, obs))
        return actions

    # --- search -----------------------------------------------------------------------------------------

    def _observe(self, state: EpisodeState, obs: Observation) -> None:
        state.positions[obs.viewpoint] = np.asarray(obs.position, dtype=np.float64)
        for vp, pos in zip(obs.candidate_ids, obs.candidate_positions, strict=True):
            state.positions[vp] = np.asarray(pos, dtype=np.float64)
        state.neighbours[obs.viewpoint] = tuple(obs.candidate_ids)

    def _decide(self, state: EpisodeState, obs: Observation) -> Action:
        last_move = self.max_steps is not None and obs.step >= self.max_steps - 1
        while state.stack and not last_move:
            top = state.stack[-1]
            if top.node != obs.viewpoint:
                # the option being tried is elsewhere: go there (a neighbour, or through the known graph)
                return Action.move(top.node)
            self._remember(state, top)
            nxt = self._next_slot(state, top)
            if nxt is None:
                return Action.stop()
            options = self._options(state, obs, *nxt)
            if options:
                state.stack.append(Frame(nxt[0], nxt[1], options))
                return Action.move(options[0][0])
            climb = self._climb_options(state, obs, top, *nxt)
            if climb:
                state.stack.append(Frame(top.image, 0, climb))
                return Action.move(climb[0][0])
            via = self._via_options(state, obs, top, *nxt)
            if via:
                state.stack.append(Frame(top.image, top.waypoint, via, via=True))
                return Action.move(via[0][0])
            self._backtrack(state)
        # nothing left to try (or no time): end at the viewpoint that matched the most waypoints
        if state.best is not None and state.best[2] != obs.viewpoint:
            target = state.best[2]
            state.stack = []
            return Action.move(target)
        return Action.stop()

    def _remember(self, state: EpisodeState, top: Frame) -> None:
        matched = sum(len(p.waypoints) for p in state.prompts[: top.image]) + top.waypoint
        key = (matched, -top.fit.cost, top.node)
        if not top.via and (state.best is None or key[:2] > state.best[:2]):
            state.best = key

    def _backtrack(self, state: EpisodeState) -> None:
        while state.stack:
            top = state.stack[-1]
            top.index += 1
            if top.index < len(top.options):
                return
            state.stack.pop()

    def _next_slot(self, state: EpisodeState, top: Frame) -> tuple[int, int] | None:
        count = max(len(state.prompts[top.image].waypoints), 1)
        if top.waypoint + 1 < count:
            return top.image, top.waypoint + 1
        if top.image + 1 < len(state.prompts):
            return top.image + 1, 0
        return None

    def _start_options(self, state: EpisodeState, obs: Observation) -> list[tuple[str, Fit]]:
        """Options for the first drawn waypoint: the start itself, then (drop-first) its neighbours."""
        prior = Fit(0.0, self._prior_scale(state.prompts[0]) if state.prompts else np.ones(2), 0.0)
        here = [(obs.viewpoint, prior)]
        if not obs.candidate_ids or not state.prompts:
            return here
        ranked = self._rank_drop_first(state, obs)
        ahead = [(vp, prior) for vp in ranked]
        if self.drop_first is None:
            return here + ahead
        return ahead if self.drop_first else here

    def _rank_drop_first(self, state: EpisodeState, obs: Observation) -> list[str]:
        """The start's neighbours as the first drawn waypoint, most likely first (with the compass; without it,
        in the order observed).

        Nothing in the image tells where the removed start was (the crop is centred on the waypoints drawn), but
        the route is a shortest path from it: after the first drawn waypoint it passes neither by the start nor by
        another of the start's neighbours (that one would cut the way short), and it seldom turns sharply. So a
        neighbour whose drawn continuation comes within SAME_PLACE of the start or of another of its neighbours
        goes last, and otherwise the straighter the way from the start through it into the first drawn arrow,
        the likelier it is.
        """
        ids = list(obs.candidate_ids)
        run = state.prompts[0]
        if obs.heading is None or len(run.waypoints) < 2:
            return ids
        offsets = self._to_frame(run.waypoints[1:] - run.waypoints[:1], Fit(0.0, self._prior_scale(run), 0.0))
        start = state.positions[obs.viewpoint][:2]
        scores = []
        for vp in ids:
            here = state.positions[vp][:2]
            others = np.array([start] + [state.positions[v][:2] for v in ids if v != vp])
            shortcut = bool((np.linalg.norm((here + offsets)[:, None] - others[None], axis=-1) < SAME_PLACE).any())
            step, arrow = here - start, offsets[0]
            turn = 1.0 - float(step @ arrow) / max(float(np.linalg.norm(step) * np.linalg.norm(arrow)), 1e-9)
            scores.append((shortcut, turn))
        return [ids[i] for i in sorted(range(len(ids)), key=scores.__getitem__)]

    def _options(self, state: EpisodeState, obs: Observation, image: int, waypoint: int) -> list[tuple[str, Fit]]:
        """Ranked options for waypoint `waypoint` of image `image`, from the current viewpoint."""
        previous = state.stack[-1].fit
        run = state.prompts[image]
        if waypoint == 0:
            return self._stair_options(state, obs, image, previous.theta)
        anchor, matches = self._matches(state, image)
        drawn = run.waypoints[1: waypoint + 1] - run.waypoints[:1]
        used = {f.node for f in state.stack}
        options = []
        for vp in obs.candidate_ids:
            if vp in used:
                continue
            pts = np.array([state.positions[v][:2] for v in matches] + [state.positions[vp][:2]]) - anchor[:2]
            thetas = self._theta_choices(obs, image, waypoint, previous.theta)
            fit = self._fit(drawn, pts, self._prior_scale(run), thetas, self._context(state, image, anchor))
            if fit.cost <= self.max_cost:
                options.append((vp, fit))
        options.sort(key=lambda o: o[1].cost)
        return options

    def _climb_options(self, state: EpisodeState, obs: Observation, top: Frame, image: int,
                       waypoint: int) -> list[tuple[str, Fit]]:
        """When a floor run's first step fits nowhere from the stair viewpoint it started at, the run may start
        further up (or down) the stairs: stair viewpoints the parse could not draw apart. Up to MAX_CLIMB."""
        if waypoint != 1 or top.waypoint != 0 or top.image == 0:
            return []
        if sum(f.image == top.image for f in state.stack) >= MAX_CLIMB:
            return []
        return self._stair_options(state, obs, top.image, top.fit.theta, self._vertical_direction(state))

    def _via_options(self, state: EpisodeState, obs: Observation, top: Frame, image: int,
                     waypoint: int) -> list[tuple[str, Fit]]:
        """When no neighbour matches waypoint `waypoint` (a waypoint the parse missed), the neighbours that
        bring the agent closer to where the last fit puts it, nearest first (never twice in a row, and only
        once the orientation is known)."""
        if waypoint == 0 or top.via or (obs.heading is None and image == 0 and waypoint == 1):
            return []
        run = state.prompts[image]
        anchor, _ = self._matches(state, image)
        target = anchor[:2] + self._to_frame(run.waypoints[waypoint: waypoint + 1] - run.waypoints[:1], top.fit)[0]
        here = float(np.hypot(*(state.positions[obs.viewpoint][:2] - target)))
        used = {f.node for f in state.stack}
        ranked = sorted((float(np.hypot(*(state.positions[vp][:2] - target))), vp) for vp in obs.candidate_ids
                        if vp not in used)
        return [(vp, top.fit) for d, vp in ranked if d < here - 0.5][:2]

    def _theta_choices(self, obs: Observation, image: int, waypoint: int, theta: float) -> np.ndarray:
        if obs.heading is not None:
            return np.zeros(1)
        if image == 0 and waypoint == 1:
            return THETA_GRID
        return theta + REFINE_WINDOW

    def _stair_options(self, state: EpisodeState, obs: Observation, image: int, theta: float,
                       direction: int | None = None) -> list[tuple[str, Fit]]:
        """Unmatched neighbours that change floor, as the first waypoint of image `image`.

        The images do not tell whether their floors lie above or below each other, so both ways are options:
        with `direction` (+1 up, -1 down) only that way; else first the way the route last moved in height
        (down when its last matched step descended, else up: of the 675 floor changes of R2R's train paths on
        schematic maps, all 507 that follow a climbing or descending step keep its way, and 98 of the 168 others
        go up), each way steepest first.
        """
        here = state.positions[obs.viewpoint]
        used = {f.node for f in state.stack}
        rises = [(float(state.positions[vp][2] - here[2]), vp) for vp in obs.candidate_ids if vp not in used]
        rises = [(dz, vp) for dz, vp in rises if abs(dz) > MIN_STAIR_RISE]
        if direction is not None:
            rises = [(dz, vp) for dz, vp in rises if np.sign(dz) == direction]
        first = self._vertical_direction(state) or 1
        rises.sort(key=lambda t: (np.sign(t[0]) != first, -abs(t[0])))
        prior = Fit(theta, self._prior_scale(state.prompts[image]), 0.0)
        return [(vp, prior) for _, vp in rises]

    def _vertical_direction(self, state: EpisodeState) -> int | None:
        """+1 when the route's last matched step climbed, -1 when it descended, None when it stayed on a level."""
        matched = [f.node for f in state.stack if not f.via]
        if len(matched) < 2:
            return None
        dz = float(state.positions[matched[-1]][2] - state.positions[matched[-2]][2])
        return int(np.sign(dz)) if abs(dz) > MIN_STAIR_RISE else None

    def _matches(self, state: EpisodeState, image: int) -> tuple[np.ndarray, list[str]]:
        """The run's anchor position (its first waypoint's viewpoint) and the viewpoints matched after it."""
        frames = [f for f in state.stack if f.image == image]
        start = max(k for k, f in enumerate(frames) if f.waypoint == 0 and not f.via)
        anchor = state.positions[frames[start].node]
        return anchor, [f.node for f in frames[start + 1:] if not f.via]

    def _context(self, state: EpisodeState, image: int, anchor: np.ndarray) -> tuple:
        """The map evidence for fits of run `image`: its walkable mask, first waypoint and the seen
        viewpoints at its anchor's height (relative to the anchor)."""
        seen = np.array(list(state.positions.values()))
        level = np.abs(seen[:, 2] - anchor[2]) < SAME_LEVEL
        return state.walkable[image], state.prompts[image].waypoints[0], seen[level, :2] - anchor[:2]

    def _prior_scale(self, run: ParsedPrompt) -> np.ndarray:
        return np.asarray(run.scale.xy, dtype=np.float64)

    def _fit(self, drawn: np.ndarray, positions: np.ndarray, prior: np.ndarray, thetas: np.ndarray,
             context: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> Fit:
        """Best (theta, sx, sy) over `thetas` for drawn offsets (n, 2) prompt px and positions (n, 2) metres.

        For each theta the scales are the closed-form minimum of sum |D - s * Q|^2 / sigma^2 plus the prior
        ((s - prior) / (scale_sigma prior))^2, Q the positions rotated into the map's axes in map px.
        `context` = (walkable mask of the prompt image, first waypoint's pixel, other seen viewpoints (m, 2)
        relative to the run's anchor): every viewpoint lies on the map's walkable (non-black) pixels, so each
        one a fit would put on black adds MAP_WEIGHT to its cost.
        """
        c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
        x, y = positions[:, 0][None], positions[:, 1][None]
        # R(theta)^T x: the map's east and north components; image y grows southwards
        qx = (c * x + s * y) / self.mpp
        qy = -(-s * x + c * y) / self.mpp
        sigma2 = self.pixel_sigma ** 2
        lam = sigma2 / (self.scale_sigma * prior) ** 2
        sx = ((drawn[:, 0][None] * qx).sum(1) + lam[0] * prior[0]) / ((qx ** 2).sum(1) + lam[0])
        sy = ((drawn[:, 1][None] * qy).sum(1) + lam[1] * prior[1]) / ((qy ** 2).sum(1) + lam[1])
        sx, sy = np.maximum(sx, 1e-3), np.maximum(sy, 1e-3)
        resid = ((drawn[:, 0][None] - sx[:, None] * qx) ** 2 + (drawn[:, 1][None] - sy[:, None] * qy) ** 2).sum(1)
        cost = resid / sigma2 + ((sx - prior[0]) / (self.scale_sigma * prior[0])) ** 2 \
            + ((sy - prior[1]) / (self.scale_sigma * prior[1])) ** 2
        if context is not None and len(context[2]):
            walkable, origin, others = context
            ox, oy = others[:, 0][None], others[:, 1][None]
            u = np.round(origin[0] + sx[:, None] * (c * ox + s * oy) / self.mpp).astype(np.int64)
            v = np.round(origin[1] - sy[:, None] * (-s * ox + c * oy) / self.mpp).astype(np.int64)
            inside = (u >= 0) & (v >= 0) & (u < walkable.shape[1]) & (v < walkable.shape[0])
            on_black = inside & ~walkable[np.clip(v, 0, walkable.shape[0] - 1), np.clip(u, 0, walkable.shape[1] - 1)]
            cost = cost + MAP_WEIGHT * on_black.sum(1)
        best = int(np.argmin(cost))
        return Fit(float(np.mod(thetas[best], 2 * np.pi)), np.array([sx[best], sy[best]]), float(cost[best]))

    def _to_frame(self, drawn: np.ndarray, fit: Fit) -> np.ndarray:
        """Drawn offsets (n, 2) prompt px -> episode-frame offsets (n, 2) metres under a fit."""
        return drawn_to_frame(drawn, fit.theta, fit.scale, self.mpp)


def drawn_to_frame(drawn: np.ndarray, theta: float, scale: np.ndarray, mpp: float) -> np.ndarray:
    """Drawn offsets (n, 2) prompt px -> episode-frame offsets (n, 2) metres: the model's
    x - x0 = R(theta) diag(1 / sx, -1 / sy) (p - p0) mpp."""
    east = drawn[:, 0] / scale[0] * mpp
    north = -drawn[:, 1] / scale[1] * mpp
    c, s = np.cos(theta), np.sin(theta)
    return np.column_stack([c * east - s * north, s * east + c * north])


def with_a_waypoint(parsed: ParsedPrompt) -> ParsedPrompt:
    """An image without arrows (drop-first took a run's only arrow) stands for one waypoint at its centre,
    where the crop puts the run."""
    if len(parsed.waypoints):
        return parsed
    centre = (np.array(parsed.size[::-1], dtype=np.float64) - 1.0) / 2.0
    return dataclasses.replace(parsed, waypoints=centre[None])


def walkable_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: the prompt's non-black pixels (after a 3 x 3 median against salt-and-pepper), grown by
    two pixels so a viewpoint a little off its drawn position still counts as on the map."""
    grey = cv2.medianBlur(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY), 3)
    return cv2.dilate((grey > 1).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0


def follower_agent(mpp: float = DEFAULT_MPP, drop_first: bool | None = None, form: str = "e",
                   max_steps: int | None = None) -> Follower:
    """The registry's factory: a Follower for maps of `mpp` metres per pixel, prompts of `form` and the
    environment's step limit `max_steps`."""
    return Follower(mpp=mpp, drop_first=drop_first, max_steps=max_steps, cropped=form != "a")
