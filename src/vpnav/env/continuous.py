"""The continuous VPN environment (VPN-CE): agents move on the scene meshes with VLN-CE's low-level actions.

One agent per R2R-CE episode. The agent is VLN-CE's cylinder (radius 0.1 m, height 1.5 m, camera at 1.25 m);
it walks on the scene's occupancy grid (vpnav.env.occupancy), which is the one truth of walkability: a move
goes from grid node to grid node, its height follows the walking surface (stairs included), and it never
enters a cell the body does not fit in. Actions (VLN-CE's ids): STOP 0, MOVE_FORWARD 1 (0.25 m), TURN_LEFT 2
and TURN_RIGHT 3 (15 degrees). A forward move that meets an obstacle slides along it (the blocked component of
each sub-step is dropped, as Habitat's sliding does) and counts a collision. `goto` drives every agent towards
a point with those same actions (turn to face it, then forward), the controller of waypoint-based agents.

Frames, angles and prompts as in the discrete environment (vpnav.env.discrete): positions in the observations
are in the episode frame (origin at the start, +y the start heading; with the compass the world's axes and the
absolute heading), the agent's base on the floor; the prompt images come as read-only pixels only. An
observation holds a panorama of `num_views` views (view k at k * 360 / num_views degrees to the right of the
agent's heading, 90 degree field of view, ETPNav's 12 by default), RGB and z-depth, and their features when
the environment has an image encoder. The episode's truth (reference path, goal, geodesic distances, the
prompts' waypoints) stays here, for metrics and teachers.

Agents step together: the motion is numpy over all agents of a scene at once, and the panoramas of every
agent of a scene are rendered in one renderer call (vpnav.render.raycast: cast and shaded in cache-sized chunks).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from vpnav.data.episodes import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, ContinuousEpisode
from vpnav.data.features import Encoder
from vpnav.data.prompts import SeededNoise, episode_prompt
from vpnav.env.discrete import per_episode, prompt_pixels
from vpnav.env.occupancy import DistanceField, Occupancy, load_occupancy
from vpnav.errors import VpnavError
from vpnav.render.raycast import Renderer
from vpnav.world.geometry import direction, heading_of, wrap_angle
from vpnav.world.meshio import load_scene
from vpnav.world.scene import Scene

ACTIONS = ("STOP", "MOVE_FORWARD", "TURN_LEFT", "TURN_RIGHT")
FORWARD_STEP = 0.25
TURN_ANGLE = np.radians(15.0)
CAMERA_HEIGHT = 1.25
VIEW_FOV_DEG = 90.0
DEFAULT_VIEWS = 12
DEFAULT_VIEW_SIZE = 64  # pixels per side of a rendered view
MIN_VIEW_SIZE = 8  # the smallest views the pixstats encoder describes (its 4 x 4 cells and 1 / 8 strips)
DEFAULT_MAX_STEPS = 500
GOTO_REACHED = 0.2  # goto stops this near its target (metres)
GOAL_FIELD_MARGIN = 8.0  # metres beyond the start's distance the goal's first distance search reaches
TWO_PI = 2 * np.pi
# _STEP_OF[dy + 1, dx + 1]: index in vpnav.env.occupancy.STEPS of a move to a neighbouring cell (-1: same cell).
_STEP_OF = np.array([[5, 6, 7], [4, -1, 0], [3, 2, 1]])
MARCH_POINTS = 1 << 20  # march holds at most about this many sub-step points at once


def _read_only(array: np.ndarray) -> np.ndarray:
    array.flags.writeable = False
    return array


class ContinuousPromptProvider(Protocol):
    def get(self, episode: ContinuousEpisode, rotation: int = 0) -> list:
        """The episode's prompt images in traversal order (objects with the pixels as ``.image``)."""


class SceneWorld:
    """The scenes of a dataset folder (DIR/scenes/{scan}.ply) with their renderers and occupancy grids, loaded
    once and kept for the most recent scans. A scan's mesh and renderer and its grid load apart, so views alone
    (the tap-to-navigate page's discrete setting) never build a grid."""

    def __init__(self, data_dir: str | Path, cache_size: int = 16):
        self.data_dir = Path(data_dir)
        if not (self.data_dir / "scenes").is_dir():
            raise VpnavError(f"{self.data_dir} has no scenes/ folder: the continuous setting needs the scene meshes")
        self._load_scene = lru_cache(maxsize=cache_size)(self._scene_and_renderer)
        self._load_occupancy = lru_cache(maxsize=cache_size)(self._occupancy)

    def _scene_and_renderer(self, scan: str) -> tuple[Scene, Renderer]:
        scene = load_scene(self.data_dir / "scenes", scan)
        return scene, Renderer(scene)

    def _occupancy(self, scan: str) -> Occupancy:
        return load_occupancy(self.data_dir, scan)

    def scene(self, scan: str) -> Scene:
        return self._load_scene(scan)[0]

    def renderer(self, scan: str) -> Renderer:
        return self._load_scene(scan)[1]

    def occupancy(self, scan: str) -> Occupancy:
        """The scan's grid (built from its mesh and cached in DIR/occupancy when missing: vpnav.env.occupancy)."""
        return self._load_occupancy(scan)


@dataclass
class ContinuousObservation:
    """What one agent perceives after a step (positions in the episode frame, angles relative to the agent)."""

    episode_id: int | str
    scan: str
    step: int  # low-level actions taken so far
    done: bool
    position: np.ndarray  # (3,) the agent's base on the floor, episode frame
    frame_heading: float  # heading in the episode frame
    heading: float | None  # absolute heading with the compass, else None
    collided: bool  # the last action met an obstacle
    rgb: np.ndarray  # (V, S, S, 3) uint8, view k at view_headings[k]
    depth: np.ndarray  # (V, S, S) float32 z-depth in metres, 0 where nothing is hit
    view_features: np.ndarray  # (V, D) float32, (V, 0) without an encoder
    view_headings: np.ndarray  # (V,) heading of each view relative to the agent, in (-pi, pi]
    prompts: tuple[np.ndarray, ...]  # the prompt images' pixels (read-only) in traversal order


@dataclass
class _Agent:
    episode: ContinuousEpisode
    node: int
    xy: np.ndarray  # (2,) exact position, inside the node's cell
    heading: float
    frame_origin: np.ndarray  # (3,) world position of the episode frame's origin
    frame_offset: float  # world heading of the episode frame's +y axis
    prompts: tuple = ()
    prompt_pixels: tuple[np.ndarray, ...] = ()
    steps: int = 0
    done: bool = False
    collided: bool = False
    positions: list[np.ndarray] = field(default_factory=list)  # world positions after every action
    headings: list[float] = field(default_factory=list)
    collisions: list[bool] = field(default_factory=list)
    actions: list[int] = field(default_factory=list)
    observation: ContinuousObservation | None = None  # the latest, None once the agent has acted since


class ContinuousEnv:
    """A batch of agents in continuous scenes (reset / step / goto); see the module docstring."""

    def __init__(self, world: SceneWorld, prompts: ContinuousPromptProvider | None = None,
                 encoder: Encoder | None = None, compass: bool = False, max_steps: int = DEFAULT_MAX_STEPS,
                 num_views: int = DEFAULT_VIEWS, view_size: int = DEFAULT_VIEW_SIZE, observe: bool = True):
        if num_views < 1 or max_steps < 1:
            raise VpnavError("the continuous environment needs at least one view and one step")
        if view_size < MIN_VIEW_SIZE:
            raise VpnavError(f"views of {view_size} pixels: the continuous environment renders at least "
                             f"{MIN_VIEW_SIZE}")
        self.world = world
        self.prompts = prompts
        self.encoder = encoder
        self.compass = compass
        self.max_steps = max_steps
        self.num_views = num_views
        self.view_size = view_size
        self.observe = observe
        self.view_headings = _read_only(np.asarray(wrap_angle(np.arange(num_views) * TWO_PI / num_views)))
        self._agents: list[_Agent] = []
        self._fields: dict[tuple[str, tuple[float, ...]], DistanceField] = {}

    # --- reset / step -----------------------------------------------------------------------------------

    def reset(self, episodes: Sequence[ContinuousEpisode], prompt_rotations: Sequence[int] | None = None,
              prompt_noises: Sequence[SeededNoise | None] | None = None) -> list[ContinuousObservation]:
        """Start one agent per episode; prompts turned and noised as DiscreteEnv.reset's."""
        rotations = per_episode(prompt_rotations, episodes, 0, "prompt rotations")
        noises = per_episode(prompt_noises, episodes, None, "prompt noises")
        self._agents = [self._start(e, r, n) for e, r, n in zip(episodes, rotations, noises, strict=True)]
        kept = {_goal_key(e) for e in episodes}  # a field is a few MB: keep only this batch's
        self._fields = {key: f for key, f in self._fields.items() if key in kept}
        return self.observations()

    def _start(self, episode: ContinuousEpisode, rotation: int, noise: SeededNoise | None = None) -> _Agent:
        occupancy = self.world.occupancy(episode.scan)
        start = np.asarray(episode.start_position, np.float64)
        node = int(occupancy.snap(start[None])[0])
        if node < 0:
            raise VpnavError(f"episode {episode.episode_id} (scan {episode.scan}): start_position "
                             f"{np.round(start, 2).tolist()} is not on the walkable area")
        goal = int(occupancy.snap(np.asarray(episode.goal, np.float64)[None])[0])
        if goal < 0 or occupancy.components[goal] != occupancy.components[node]:
            where = "is not on the walkable area" if goal < 0 else "cannot be reached from the start"
            raise VpnavError(f"episode {episode.episode_id} (scan {episode.scan}): goal "
                             f"{np.round(episode.goal, 2).tolist()} {where}")
        position = occupancy.node_positions[node]
        heading = float(np.mod(episode.start_heading, TWO_PI))
        agent = _Agent(episode, node, position[:2].copy(), heading, position.copy(),
                       0.0 if self.compass else heading)
        if self.prompts is not None:
            agent.prompts = tuple(episode_prompt(self.prompts, episode, rotation, noise))
            agent.prompt_pixels = prompt_pixels(agent.prompts)
        agent.positions.append(position)
        agent.headings.append(heading)
        return agent

    @property
    def num_agents(self) -> int:
        return len(self._agents)

    def dones(self) -> list[bool]:
        return [a.done for a in self._agents]

    def step(self, actions: Sequence[int | None]) -> tuple[list[ContinuousObservation], list[bool], list[dict]]:
        """One low-level action per agent (None or any action for a finished agent is ignored)."""
        self.move(actions)
        return self.observations(), self.dones(), [self.info(i) for i in range(len(self._agents))]

    def move(self, actions: Sequence[int | None]) -> list[bool]:
        """One low-level action per agent, as `step`, without rendering: the observations are made when next
        asked for (`observations`). For controllers that walk many actions between two looks; returns the dones."""
        if len(actions) != len(self._agents):
            raise VpnavError(f"got {len(actions)} actions for {len(self._agents)} agents")
        codes = np.array([-1 if a is None else int(a) for a in actions])
        if np.any((codes < -1) | (codes > TURN_RIGHT)):
            raise VpnavError(f"unknown low-level action in {list(actions)}; the actions are 0..3 {ACTIONS}")
        self._apply(codes)
        return self.dones()

    def pose(self, i: int) -> tuple[np.ndarray, float]:
        """Agent i's position (3,) and heading in its episode frame: what its next observation carries, its
        odometry, read without rendering."""
        agent = self._agents[i]
        return self._to_frame(agent, agent.positions[-1]), float(np.mod(agent.heading - agent.frame_offset, TWO_PI))

    def teleport(self, i: int, frame_point: np.ndarray, radius: float = 0.5) -> bool:
        """Set agent i down on the walkable cell nearest the episode-frame point `frame_point` (x, y at the
        agent's height, or x, y, z), within `radius` and reachable from where it stands (training's shortcut past
        the low-level actions: no action, no step, the position enters the trajectory); False, and no move, when
        there is no such cell."""
        agent = self._agents[i]
        occupancy = self.world.occupancy(agent.episode.scan)
        point = np.asarray(frame_point, np.float64).reshape(-1)
        height = agent.positions[-1][2] if len(point) == 2 else point[2] + agent.frame_origin[2]
        target = np.append(self.to_world(i, point[:2])[0], height)
        node = int(occupancy.snap(target[None], radius=radius, tolerance=np.inf)[0])
        if node < 0 or occupancy.components[node] != occupancy.components[agent.node]:
            return False
        agent.node, agent.xy = node, occupancy.node_xy[node].copy()
        agent.observation = None
        agent.positions.append(occupancy.node_positions[node].copy())
        agent.headings.append(agent.heading)
        return True

    def goto(self, targets: np.ndarray, max_actions: int = 40, active: Sequence[bool] | None = None
             ) -> tuple[list[ContinuousObservation], list[bool], list[dict]]:
        """Drive each active agent towards its target (x, y in the episode frame) with low-level actions: turn
        until it faces the target within half a turn, then step forward, until it is within GOTO_REACHED, a
        forward step makes no progress, the step limit comes, or `max_actions` actions are spent. Observations
        are rendered once, at the end; every action enters the trajectory and the step count."""
        targets = np.asarray(targets, np.float64).reshape(len(self._agents), 2)
        live = np.array([not a.done for a in self._agents]) if active is None else np.asarray(active, bool).copy()
        live &= np.array([not a.done for a in self._agents], bool)
        reached = np.zeros(len(self._agents), bool)
        for _ in range(max_actions):
            if not live.any():
                break
            codes = np.full(len(self._agents), -1)
            for i in np.flatnonzero(live):
                codes[i] = self._goto_action(self._agents[i], targets[i])
            reached |= live & (codes == -1)
            live &= codes >= 0
            before = np.array([a.xy.copy() for a in self._agents])
            self._apply(codes)
            after = np.array([a.xy for a in self._agents])
            stuck = (codes == MOVE_FORWARD) & (np.linalg.norm(after - before, axis=1) < 0.01)
            live &= ~stuck & np.array([not a.done for a in self._agents])
        infos = [self.info(i) | {"reached": bool(reached[i])} for i in range(len(self._agents))]
        return self.observations(), self.dones(), infos

    def _goto_action(self, agent: _Agent, target: np.ndarray) -> int:
        """The next action towards an episode-frame target, -1 when there."""
        here = self._to_frame(agent, np.append(agent.xy, 0.0))[:2]
        delta = target - here
        if np.hypot(*delta) < GOTO_REACHED:
            return -1
        return action_towards(delta, agent.heading - agent.frame_offset)

    def _apply(self, codes: np.ndarray) -> None:
        live = [i for i, a in enumerate(self._agents) if not a.done and codes[i] >= 0]
        for i in live:
            agent = self._agents[i]
            agent.collided = False
            if codes[i] == TURN_LEFT:
                agent.heading = float(np.mod(agent.heading - TURN_ANGLE, TWO_PI))
            elif codes[i] == TURN_RIGHT:
                agent.heading = float(np.mod(agent.heading + TURN_ANGLE, TWO_PI))
        by_scan: dict[str, list[int]] = {}
        for i in live:
            if codes[i] == MOVE_FORWARD:
                by_scan.setdefault(self._agents[i].episode.scan, []).append(i)
        for scan, members in by_scan.items():
            self._move_forward(self.world.occupancy(scan), [self._agents[i] for i in members])
        for i in live:
            agent = self._agents[i]
            agent.observation = None
            agent.steps += 1
            agent.actions.append(int(codes[i]))
            agent.done = bool(codes[i] == STOP or agent.steps >= self.max_steps)
            occupancy = self.world.occupancy(agent.episode.scan)
            agent.positions.append(np.append(agent.xy, occupancy.node_z[agent.node]))
            agent.headings.append(agent.heading)
            agent.collisions.append(agent.collided)

    def _move_forward(self, occupancy: Occupancy, agents: list[_Agent]) -> None:
        """FORWARD_STEP along each agent's heading in sub-steps of at most one cell, sliding along obstacles."""
        res = occupancy.resolution
        substeps = int(np.ceil(FORWARD_STEP / (0.5 * res)))
        delta = direction(np.array([a.heading for a in agents]))[:, :2] * (FORWARD_STEP / substeps)
        xy = np.array([a.xy for a in agents])
        node = np.array([a.node for a in agents])
        collided = np.zeros(len(agents), bool)
        for _ in range(substeps):
            moved, node_moved = try_move(occupancy, xy, node, delta)
            blocked = node_moved < 0
            collided |= blocked
            if blocked.any():
                slide_x, node_x = try_move(occupancy, xy, node, delta * [1.0, 0.0])
                slide_y, node_y = try_move(occupancy, xy, node, delta * [0.0, 1.0])
                prefer_x = np.abs(delta[:, 0]) >= np.abs(delta[:, 1])
                use_x = blocked & (node_x >= 0) & (prefer_x | (node_y < 0))
                use_y = blocked & ~use_x & (node_y >= 0)
                moved = np.where(use_x[:, None], slide_x, np.where(use_y[:, None], slide_y, moved))
                node_moved = np.where(use_x, node_x, np.where(use_y, node_y, node_moved))
            keep = node_moved >= 0
            xy = np.where(keep[:, None], moved, xy)
            node = np.where(keep, node_moved, node)
        for k, agent in enumerate(agents):
            agent.xy, agent.node, agent.collided = xy[k], int(node[k]), bool(collided[k])

    # --- observations -----------------------------------------------------------------------------------

    def observations(self) -> list[ContinuousObservation]:
        """Every agent's current observation; an agent that has not acted since its last one (it is done) keeps
        it, so finished agents cost no rendering, and agents standing at the same pose in the same scene (training's
        twin rollouts while they agree) share one rendering (read-only arrays)."""
        stale = [i for i, a in enumerate(self._agents) if a.observation is None]
        by_scan: dict[str, list[int]] = {}
        for i in stale:
            by_scan.setdefault(self._agents[i].episode.scan, []).append(i)
        for scan, members in by_scan.items():
            rows, firsts = self.same_views(members)
            views: tuple[np.ndarray | None, ...] = (None, None, None)
            if self.observe:
                rgb, depth = self.panoramas(scan, np.array([self.world_position(i) for i in firsts]),
                                            np.array([self._agents[i].heading for i in firsts]))
                views = (rgb, depth, self._encode(rgb, depth))
            for k, i in zip(rows, members, strict=True):
                agent = self._agents[i]
                agent.observation = self._observation(agent, *(None if v is None else v[k] for v in views))
        return [a.observation for a in self._agents if a.observation is not None]

    def same_views(self, agents: Sequence[int]) -> tuple[list[int], list[int]]:
        """The agents grouped by what they see, their scene and world pose: for each agent the row of its group,
        and the first agent of every group (the one whose panorama is made once for the group)."""
        groups: dict[tuple[str, bytes, float], int] = {}
        rows = [groups.setdefault((a.episode.scan, a.positions[-1].tobytes(), a.heading), len(groups))
                for a in (self._agents[i] for i in agents)]
        return rows, [agents[rows.index(k)] for k in range(len(groups))]

    def panoramas(self, scan: str, positions: np.ndarray, headings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """rgb (P, V, S, S, 3) and depth (P, V, S, S) of agents standing at world `positions` (base on the
        floor) with world `headings`, rendered in one call."""
        p = len(positions)
        cameras = np.repeat(np.asarray(positions, np.float64) + [0.0, 0.0, CAMERA_HEIGHT], self.num_views, 0)
        view_headings = (np.asarray(headings)[:, None] + np.arange(self.num_views) * TWO_PI / self.num_views)
        s = self.view_size
        view = self.world.renderer(scan).render_many(cameras, np.mod(view_headings, TWO_PI).reshape(-1),
                                                     np.zeros(p * self.num_views), VIEW_FOV_DEG, s, s)
        return view.rgb.reshape(p, self.num_views, s, s, 3), view.depth.reshape(p, self.num_views, s, s)

    def _encode(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        p, v = rgb.shape[:2]
        if self.encoder is None:
            return np.zeros((p, v, 0), np.float32)
        return self.encoder.encode(rgb.reshape(p * v, *rgb.shape[2:]), depth.reshape(p * v, *depth.shape[2:])
                                   ).reshape(p, v, -1)

    def _observation(self, agent: _Agent, rgb: np.ndarray | None, depth: np.ndarray | None,
                     features: np.ndarray | None) -> ContinuousObservation:
        s = self.view_size
        empty_rgb = np.zeros((0, s, s, 3), np.uint8)
        empty_depth = np.zeros((0, s, s), np.float32)
        return ContinuousObservation(
            episode_id=agent.episode.episode_id,
            scan=agent.episode.scan,
            step=agent.steps,
            done=agent.done,
            position=_read_only(self._to_frame(agent, agent.positions[-1])),
            frame_heading=float(np.mod(agent.heading - agent.frame_offset, TWO_PI)),
            heading=agent.heading if self.compass else None,
            collided=agent.collided,
            rgb=_read_only(empty_rgb if rgb is None else rgb),
            depth=_read_only(empty_depth if depth is None else depth),
            view_features=_read_only(np.zeros((self.num_views, 0), np.float32) if features is None else features),
            view_headings=self.view_headings,
            prompts=agent.prompt_pixels,
        )

    def _to_frame(self, agent: _Agent, world: np.ndarray) -> np.ndarray:
        """A world point in agent's episode frame."""
        d = np.asarray(world, np.float64) - agent.frame_origin
        c, s = np.cos(agent.frame_offset), np.sin(agent.frame_offset)
        return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])

    def to_world(self, i: int, frame_xy: np.ndarray) -> np.ndarray:
        """Episode-frame (x, y) points of agent i in the world frame."""
        agent = self._agents[i]
        p = np.asarray(frame_xy, np.float64).reshape(-1, 2)
        c, s = np.cos(agent.frame_offset), np.sin(agent.frame_offset)
        return np.column_stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]]) + agent.frame_origin[:2]

    # --- the truth (evaluation, teachers) ---------------------------------------------------------------

    def walk_end(self, i: int, frame_from: np.ndarray, frame_to: np.ndarray) -> np.ndarray:
        """(n, 3) episode-frame places where straight walks of agent i end: from the places ``frame_from`` (n, 3)
        (where it has stood) towards the (x, y) points ``frame_to`` (n, 2), half a cell at a time over the
        walkable surface as the simulator moves (up and down stairs), until the point or an obstacle. This is
        the floor a waypoint seen from a place lies on; NaN rows for a start off the walkable area."""
        agent = self._agents[i]
        occupancy = self.world.occupancy(agent.episode.scan)
        starts = np.asarray(frame_from, np.float64).reshape(-1, 3)
        origin = np.column_stack([self.to_world(i, starts[:, :2]), starts[:, 2] + agent.frame_origin[2]])
        node = occupancy.snap(origin)
        offset = self.to_world(i, np.asarray(frame_to, np.float64).reshape(-1, 2)) - origin[:, :2]
        steps = np.ceil(np.linalg.norm(offset, axis=1) / (0.5 * occupancy.resolution)).astype(np.int64)
        steps[node < 0] = 0
        _, node, _ = march(occupancy, origin[:, :2], node, offset / np.maximum(steps, 1)[:, None], steps)
        ends = np.full((len(starts), 3), np.nan)
        ends[node >= 0] = [self._to_frame(agent, p) for p in occupancy.node_positions[node[node >= 0]]]
        return ends

    def episode(self, i: int) -> ContinuousEpisode:
        return self._agents[i].episode

    def drawn_prompts(self, i: int) -> tuple:
        """Agent i's prompt images with what they were drawn with; its observations carry only the pixels."""
        return self._agents[i].prompts

    def world_position(self, i: int) -> np.ndarray:
        return self._agents[i].positions[-1]

    def world_heading(self, i: int) -> float:
        return self._agents[i].heading

    def trajectory(self, i: int) -> np.ndarray:
        """(T + 1, 3) world positions of agent i: the start, then after every action."""
        return np.array(self._agents[i].positions)

    def headings(self, i: int) -> np.ndarray:
        return np.array(self._agents[i].headings)

    def collisions(self, i: int) -> np.ndarray:
        """(T,) whether each action of agent i met an obstacle."""
        return np.array(self._agents[i].collisions, bool)

    def actions(self, i: int) -> list[int]:
        return list(self._agents[i].actions)

    def goal_field(self, i: int) -> DistanceField:
        """The geodesic distance field to agent i's goal (computed once per scan and goal). When the episode knows
        its start's distance, the search first stops GOAL_FIELD_MARGIN beyond it and goes on only if a read
        reaches farther (vpnav.env.occupancy.Occupancy.distance_field's `grow`): the reads are the same."""
        episode = self._agents[i].episode
        key = _goal_key(episode)
        if key not in self._fields:
            limit = np.inf if episode.geodesic_distance is None else episode.geodesic_distance + GOAL_FIELD_MARGIN
            self._fields[key] = self.world.occupancy(episode.scan).distance_field(episode.goal, limit, grow=True)
        return self._fields[key]

    def distance_to_goal(self, i: int) -> float:
        return float(self.goal_field(i)(self.world_position(i)[None])[0])

    def info(self, i: int) -> dict[str, Any]:
        agent = self._agents[i]
        return {"steps": agent.steps, "collided": agent.collided, "done": agent.done}

    def teacher_action(self, i: int, lookahead: float = 0.75, stop_distance: float = 0.5) -> int:
        """The geodesic follower's next action for agent i: STOP within `stop_distance` of the goal, else turn
        towards the point `lookahead` metres ahead on the shortest path, or step forward when facing it."""
        agent = self._agents[i]
        goal_field = self.goal_field(i)
        here = self.world_position(i)
        if goal_field(here[None])[0] <= stop_distance:
            return STOP
        path = goal_field.path_from(here, lookahead)
        if len(path) < 2:
            return STOP
        target = path[_farthest_in_sight(self.world.occupancy(agent.episode.scan), here, path)]
        return action_towards(target[:2] - here[:2], agent.heading)


def _goal_key(episode: ContinuousEpisode) -> tuple[str, tuple[float, ...]]:
    return episode.scan, tuple(np.round(np.asarray(episode.goal, np.float64), 3))


def action_towards(delta: np.ndarray, heading: float) -> int:
    """The low-level action that brings an agent at `heading` towards the displacement `delta` (x, y): a turn
    while it faces more than half a turn away from it, else a forward step."""
    error = float(wrap_angle(heading_of(delta[0], delta[1]) - heading))
    if abs(error) > TURN_ANGLE / 2:
        return TURN_RIGHT if error > 0 else TURN_LEFT
    return MOVE_FORWARD


def try_move(occupancy: Occupancy, xy: np.ndarray, node: np.ndarray, delta: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Positions after a sub-step of at most one cell and the nodes they stand on (-1 where the move is blocked:
    the next cell has no node the agent can reach from its own)."""
    res = occupancy.resolution
    target = xy + delta
    here = np.floor((xy - occupancy.origin) / res).astype(np.int64)
    there = np.floor((target - occupancy.origin) / res).astype(np.int64)
    step = np.clip(there - here, -1, 1)
    k = _STEP_OF[step[:, 1] + 1, step[:, 0] + 1]
    moved_node = np.where(k < 0, node, occupancy.neighbours[np.maximum(k, 0), node])
    return target, np.where(k < 0, node, moved_node)


def march(occupancy: Occupancy, xy: np.ndarray, node: np.ndarray, delta: np.ndarray, steps: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Straight walks as the simulator moves: from (n, 2) world points on their nodes (n,), up to ``steps`` (n,)
    sub-steps of ``delta`` (n, 2) each (``try_move``'s, at most one cell), each walk ending at its first blocked
    sub-step. Returns the end points, their nodes and the sub-steps made (those of sub-steps one at a time, to
    the bit: the points are running sums, and only the sub-steps that change cell follow the grid's edges)."""
    xy, node = np.array(xy, np.float64).reshape(-1, 2), np.array(node, np.int64).reshape(-1)
    delta = np.broadcast_to(np.asarray(delta, np.float64), xy.shape)
    steps = np.maximum(np.broadcast_to(np.asarray(steps, np.int64), node.shape), 0)
    made = steps.copy()
    rows = max(1, MARCH_POINTS // (int(np.max(steps, initial=0)) + 1))  # walks marched together
    for chunk in range(0, len(xy), rows):
        part = slice(chunk, chunk + rows)
        xy[part], node[part], made[part] = _march_chunk(occupancy, xy[part], node[part], delta[part], steps[part])
    return xy, node, made


def _march_chunk(occupancy: Occupancy, xy: np.ndarray, node: np.ndarray, delta: np.ndarray, steps: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``march`` of a few walks: every sub-step's point and cell at once, then the cell changes in turn."""
    n, most = len(xy), int(np.max(steps, initial=0))
    if most == 0:
        return xy, node, np.zeros(n, np.int64)
    points = np.cumsum(np.concatenate([xy[:, None], np.broadcast_to(delta[:, None], (n, most, 2))], axis=1), axis=1)
    cells = np.floor((points - occupancy.origin) / occupancy.resolution).astype(np.int64)
    move = np.clip(cells[:, 1:] - cells[:, :-1], -1, 1)
    code = _STEP_OF[move[..., 1] + 1, move[..., 0] + 1]  # (n, most): each sub-step's move, -1 within a cell
    walk, sub_step = np.nonzero((code >= 0) & (np.arange(most) < steps[:, None]))  # by walk, then sub-step
    rank = np.arange(len(walk)) - np.searchsorted(walk, walk)  # which of its walk's cell changes it is
    order = np.argsort(rank, kind="stable")
    bounds = np.searchsorted(rank[order], np.arange(int(rank.max(initial=-1)) + 2))
    made, blocked = steps.copy(), np.zeros(n, bool)
    for first, last in zip(bounds[:-1], bounds[1:], strict=True):  # the j-th cell change of every walk
        pick = order[first:last]
        pick = pick[~blocked[walk[pick]]]
        w, k = walk[pick], sub_step[pick]
        moved = occupancy.neighbours[code[w, k], node[w]]
        stop = moved < 0
        blocked[w[stop]], made[w[stop]] = True, k[stop]
        node[w[~stop]] = moved[~stop]
    return points[np.arange(n), made], node, made


def _farthest_in_sight(occupancy: Occupancy, here: np.ndarray, path: np.ndarray) -> int:
    """Index of the farthest point of `path` the agent at `here` reaches in a straight line on walkable cells."""
    reach = np.linalg.norm(path[-1, :2] - here[:2])
    samples = np.linspace(0.0, 1.0, 2 + int(np.ceil(reach / (0.5 * occupancy.resolution))))
    best = 1
    for k in range(len(path) - 1, 0, -1):
        line = here + samples[:, None] * (path[k] - here)
        if np.all(occupancy.locate(line) >= 0):
            best = k
            break
    return best
