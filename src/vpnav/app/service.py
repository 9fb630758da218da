"""What the tap-to-navigate page serves, without the web layer: a dataset folder's scans and floor maps, routes
made of taps (their prompt drawn by the project's tapped-prompt function, vpnav.data.prompts.route_prompt_from_taps),
the agents that follow a route's prompt, and navigations step by step, in two settings:
- discrete (MP3D-schema navigation graphs): taps snap to viewpoints and the agent moves between them in a
  `DiscreteEnv`;
- continuous (VPN-CE, offered where the data folder has the scene meshes and map frames): taps stay free points
  on the walkable area of their floor (vpnav.env.occupancy; a tap just off it moves to the nearest walkable
  cell within SNAP_RADIUS), consecutive taps must be joined by a walkable path, and a continuous agent
  (agents.base.CE_AGENTS) walks the meshes with low-level actions in a `ContinuousEnv` (VPNet-CE through its
  topological map, a `TopoEnv` around that environment).
A VPNet checkpoint loaded at start offers vpnet in the setting it was trained in.
`TapService.settings` lists what a data folder offers (`SETTINGS` what the page knows), `pending` why a setting
is not offered.

Shared by every request and thread, read-only once built: the dataset's readers, the floor maps (pixels and PNG
bytes), the scan meshes with their renderers and occupancy grids (a `SceneWorld`) and the loaded policy. Every
navigation builds its own environment and agent, so concurrent requests share no agent state; the agent gets only
the prompt's pixels and its own observations (the environment's), never the route it was drawn from.
"""

from __future__ import annotations

import base64
import collections
import logging
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, ClassVar

import cv2
import numpy as np
from PIL import Image

from vpnav.agents.base import Agent, ContinuousAgent, make_agent, make_continuous_agent
from vpnav.agents.topo_env import TopoEnv
from vpnav.agents.vpnet_agent import TopologicalAgent
from vpnav.app.collect import CONTINUOUS, Collection
from vpnav.app.continuous import (
    ContinuousRoute,
    WalkableFloor,
    place_taps,
    route_episode,
    route_truth,
    route_waypoints,
)
from vpnav.data.episodes import STOP, ContinuousEpisode, Episode, continuous_episode_record
from vpnav.data.features import Encoder, FeatureStore, world_encoder
from vpnav.data.maps import MapStore
from vpnav.data.prompts import (
    DEFAULT_FORM,
    DEFAULT_SIZE,
    PromptImage,
    Waypoint,
    check_taps,
    rotate_prompts,
    route_prompt_from_taps,
    snap_taps,
)
from vpnav.env.continuous import CAMERA_HEIGHT, ContinuousEnv, SceneWorld
from vpnav.env.discrete import DiscreteEnv
from vpnav.env.occupancy import Occupancy
from vpnav.errors import LONG_VALUE, VpnavError, shorten
from vpnav.eval.metrics import episode_metrics
from vpnav.eval.metrics_ce import COLLISIONS, continuous_episode_metrics
from vpnav.fileio import safe_name
from vpnav.models.policy import NavigationPolicy
from vpnav.render.raycast import Renderer
from vpnav.world.geometry import heading_of
from vpnav.world.graph import GraphStore

LOG = logging.getLogger(__name__)
DISCRETE = "discrete"
SETTINGS = (DISCRETE, CONTINUOUS)
"""The settings the page knows; a data folder offers those it has what they need for (`TapService.settings`)."""
SERVED_AGENTS = {DISCRETE: ("follower", "vpnet"), CONTINUOUS: ("follower", "vpnet")}
"""The agents a navigation may name in each setting (agents.base.AGENTS and CE_AGENTS names); vpnet only in the
setting of the checkpoint loaded at start (`vpnav train`: discrete, `vpnav train --setting ce`: continuous)."""
CHECKPOINT_SETTINGS = {"discrete": DISCRETE, "ce": CONTINUOUS}
"""The page's setting of each training setting (TrainConfig.setting)."""
DEFAULT_MOVES = 15
FEATURES_FILE = "features.h5"
VIEW_VFOV_DEG = 60.0
VIEW_JPEG_QUALITY = 85
RENDERERS_KEPT = 8
FLOOR_MAPS_KEPT = 64
ACTIONS_PER_EVENT = 4
"""Low-level actions a continuous navigation's step event carries (every position, one view at the last)."""


@dataclass(frozen=True)
class Limits:
    """What one request may ask for: taps in a route, agent moves (discrete) and low-level actions (continuous),
    seconds of agent run time, request body bytes, navigations running at once, and the first-person view's
    size (width, height)."""

    taps: int = 64
    steps: int = 30
    actions: int = 500
    seconds: float = 30.0
    body_bytes: int = 64 * 1024
    navigations: int = 4
    view_size: tuple[int, int] = (320, 240)

    def most(self, setting: str) -> int:
        """The step limit of a navigation in `setting`: moves or low-level actions."""
        return self.actions if setting == CONTINUOUS else self.steps


class NotFoundError(VpnavError):
    """A scan or floor id that the dataset does not hold."""


@dataclass(frozen=True)
class Route:
    """Taps on one scan's floor maps in the order they were made, the viewpoints they snapped to (repeats in a
    row collapsed), the route joining those viewpoints by shortest paths (the reference path of the episode;
    empty with fewer than two) and the prompt drawn from the taps (one image per floor run; none with fewer
    than two viewpoints). The discrete setting's route; vpnav.app.continuous.ContinuousRoute the other."""

    setting: ClassVar[str] = DISCRETE
    scan: str
    taps: tuple[Waypoint, ...]
    snapped: tuple[str, ...]
    path: tuple[str, ...]
    prompts: tuple[PromptImage, ...]

    @property
    def complete(self) -> bool:
        """Whether the route has a prompt to follow (at least two distinct viewpoints)."""
        return len(self.snapped) >= 2


AnyRoute = Route | ContinuousRoute


class FixedPrompts:
    """The prompt provider of one navigation: the route's images, whatever the episode."""

    def __init__(self, prompts: Sequence[PromptImage]):
        self.prompts = list(prompts)

    def get(self, episode: Episode | ContinuousEpisode, rotation: int = 0) -> list:
        return rotate_prompts(self.prompts, rotation)


class TapService:
    """A dataset folder DIR (connectivity/, maps/, optionally features.h5, scenes/ and occupancy/), optionally a
    trained VPNet checkpoint, loaded once (one that does not fit the dataset is refused here), and optionally
    the folder routes are exported into (vpnav.app.collect)."""

    def __init__(self, data: str | Path, ckpt: str | Path | None = None, collect: str | Path | None = None,
                 limits: Limits | None = None):
        self.data = Path(data)
        if not self.data.is_dir():
            raise VpnavError(f"data folder not found: {self.data}")
        self.limits = limits or Limits()
        self.maps = MapStore(self.data / "maps")
        self.graphs = GraphStore(self.data / "connectivity")
        self.features = FeatureStore(self.data / FEATURES_FILE) if (self.data / FEATURES_FILE).is_file() else None
        self.scenes = self.data / "scenes" if (self.data / "scenes").is_dir() else None
        self.world = SceneWorld(self.data, RENDERERS_KEPT) if self.scenes is not None else None
        graphs = set(self.graphs.scans())
        self.floors = {scan: floors for scan in self.maps.scans() if scan in graphs
                       and (floors := self._floors_with_maps(scan))}
        if not self.floors:
            raise VpnavError(f"data folder {self.data} holds no scan with both a navigation graph and floor maps")
        self.continuous_scans = {scan for scan in self.floors if self._walkable(scan)}
        self.pending = {} if self.continuous_scans else {CONTINUOUS: self._why_not_continuous()}
        self.settings = tuple(s for s in SETTINGS if s not in self.pending)
        self.policy: NavigationPolicy | None = None
        self.vpnet_setting: str | None = None  # the setting the loaded checkpoint trained in
        self.vpnet_options: dict[str, Any] = {}  # its agent's options (a continuous one: waypoint source, moves)
        self.vpnet_compass = False
        self.encoder: Encoder | None = None  # the world's view encoder, whose features a continuous VPNet reads
        self.prompt_sizes = {DISCRETE: DEFAULT_SIZE, CONTINUOUS: DEFAULT_SIZE}
        if ckpt is not None:
            self._load_policy(Path(ckpt))
        self.collection = Collection(collect, self.data, self.prompt_sizes) if collect is not None else None
        self._lock = threading.Lock()
        self._floor_images: collections.OrderedDict[tuple[str, int], np.ndarray] = collections.OrderedDict()
        self._map_pngs: collections.OrderedDict[tuple[str, int], bytes] = collections.OrderedDict()
        self._node2pix: dict[str, dict[str, list]] = {}
        self._walkable_floors: collections.OrderedDict[tuple[str, int], WalkableFloor] = collections.OrderedDict()
        self._running = 0

    # --- loading ----------------------------------------------------------------------------------------

    def _floors_with_maps(self, scan: str) -> tuple[int, ...]:
        scan_maps = self.maps[scan]
        return tuple(sorted(int(f["index"]) for f in scan_maps.floors
                            if scan_maps.floor_image_path(int(f["index"])).is_file()))

    def _has_mesh(self, scan: str) -> bool:
        return self.scenes is not None and (self.scenes / f"{safe_name(scan, 'scan')}.ply").is_file()

    def _walkable(self, scan: str) -> bool:
        """Whether the continuous setting can walk a scan: its mesh, and a map frame with floor heights that
        place metric points on its maps."""
        scan_maps = self.maps[scan]
        return (self._has_mesh(scan) and scan_maps.frame is not None
                and all("z_floor" in f for f in scan_maps.floors))

    def _why_not_continuous(self) -> str:
        if self.scenes is None:
            return (f"data folder {self.data} has no scenes/ folder: the continuous setting walks the scene meshes "
                    "(vpnav synth build writes them)")
        return (f"no scan of data folder {self.data} has both a scene mesh (scenes/SCAN.ply) and a map frame with "
                "floor heights (maps/meta.json), which the continuous setting needs")

    def _load_policy(self, ckpt: Path) -> None:
        """Load a VPNet checkpoint of either setting, refusing one that does not fit the data folder: its setting
        not offered, or view features of another size than the folder's (features.h5 for a discrete checkpoint,
        the world's view encoder, run on the views as they are rendered, for a continuous one)."""
        from vpnav.train.checkpoint import load_for_inference

        policy, trained = load_for_inference(ckpt)
        setting = CHECKPOINT_SETTINGS[trained.setting]
        if setting in self.pending:
            raise VpnavError(f"checkpoint {ckpt} was trained in the {setting} setting, which data folder "
                             f"{self.data} does not offer: {self.pending[setting]}")
        expected = trained.model.view_feature_dim
        if setting == CONTINUOUS:
            encoder = world_encoder(self.data)
            given, source = encoder.dim, f"its view encoder makes {encoder.dim}-D ones"
        else:
            encoder, given = None, self.features.dim if self.features is not None else 0
            source = f"{FEATURES_FILE} holds {given}-D ones" if self.features is not None else "it has no features"
        if expected != given:
            raise VpnavError(f"checkpoint {ckpt} expects {expected}-D view features but data folder {self.data}: "
                             f"{source} (serve the dataset it was trained on)")
        options: dict[str, Any] = {"policy": policy}
        if setting == CONTINUOUS:
            from vpnav.train.loop import waypoint_source

            try:
                waypoints = waypoint_source(trained.waypoints)
            except VpnavError as e:
                raise VpnavError(f"checkpoint {ckpt} navigates on the waypoints of {trained.waypoints}: {e}") from None
            options |= {"waypoints": waypoints, "high_level_steps": trained.max_steps, "view_size": trained.view_size}
        self.policy, self.vpnet_setting, self.vpnet_options = policy, setting, options
        self.vpnet_compass, self.encoder = trained.compass, encoder
        self.prompt_sizes[setting] = trained.model.image_size

    @property
    def prompt_size(self) -> int:
        """The discrete setting's prompt size (the loaded checkpoint's, else DEFAULT_SIZE)."""
        return self.prompt_sizes[DISCRETE]

    # --- ids --------------------------------------------------------------------------------------------

    def check_scan(self, scan: str) -> str:
        """The scan id if the dataset holds it; a VpnavError for an id that cannot name a file, NotFoundError else."""
        safe_name(scan, "scan")
        if scan not in self.floors:
            raise NotFoundError(f"unknown scan {shorten(scan)!r}: the data folder holds no such scan")
        return scan

    def check_floor(self, scan: str, floor: int) -> int:
        if floor not in self.floors[self.check_scan(scan)]:
            floors = ", ".join(map(str, self.floors[scan]))
            raise NotFoundError(f"scan {scan} has no floor {floor} (its floors: {floors})")
        return floor

    def scan_settings(self, scan: str) -> list[str]:
        """The settings a checked scan offers."""
        self.check_scan(scan)
        return [s for s in self.settings if s == DISCRETE or scan in self.continuous_scans]

    def check_setting(self, setting: str, scan: str | None = None) -> str:
        """The setting if it is offered (on `scan` too, when given); a VpnavError naming why not."""
        if setting not in SETTINGS:
            raise VpnavError(f"unknown setting {shorten(setting)!r}: the page knows the {' and '.join(SETTINGS)} "
                             "settings")
        if setting in self.pending:
            raise VpnavError(f"setting {setting!r} is not offered: {self.pending[setting]}")
        if scan is not None and setting not in self.scan_settings(scan):
            raise VpnavError(f"scan {scan} offers only the {DISCRETE} setting: it has no scene mesh or no map frame "
                             "with floor heights for the continuous one")
        return setting

    def agents(self, setting: str = DISCRETE) -> list[str]:
        """The agents a navigation may name in `setting`: the follower, and VPNet when a checkpoint of that
        setting is loaded."""
        return [name for name in SERVED_AGENTS[setting] if name != "vpnet" or self.vpnet_setting == setting]

    # --- maps -------------------------------------------------------------------------------------------

    def _cached(self, cache: collections.OrderedDict, key: Any, make: Any, kept: int) -> Any:
        with self._lock:
            if key in cache:
                cache.move_to_end(key)
                return cache[key]
        value = make()
        with self._lock:
            cache[key] = value
            while len(cache) > kept:
                cache.popitem(last=False)
        return value

    def floor_image(self, scan: str, floor: int) -> np.ndarray:
        """H x W x 3 uint8 RGB of a checked floor map."""
        self.check_floor(scan, floor)
        return self._cached(self._floor_images, (scan, floor), lambda: self.maps[scan].floor_image(floor),
                            FLOOR_MAPS_KEPT)

    def map_png(self, scan: str, floor: int) -> bytes:
        """The floor map's PNG file, as stored in the dataset."""
        self.check_floor(scan, floor)
        return self._cached(self._map_pngs, (scan, floor), self.maps[scan].floor_image_path(floor).read_bytes,
                            FLOOR_MAPS_KEPT)

    def node2pix(self, scan: str) -> dict[str, list]:
        """The scan's node2pix entries of viewpoints an agent can stand on (in the graph, included) whose floor
        has a map: what taps snap to."""
        self.check_scan(scan)
        with self._lock:
            known = self._node2pix.get(scan)
        if known is not None:
            return known
        graph = self.graphs[scan]
        floors = set(self.floors[scan])
        table = {}
        for viewpoint, entry in self.maps[scan].node2pix.items():
            index = graph.index.get(viewpoint)
            try:
                (u, v), _, floor = entry
                pixel = [[float(u), float(v)], entry[1], int(floor)]
            except (TypeError, ValueError):
                continue
            if index is not None and graph.included[index] and pixel[2] in floors:
                table[viewpoint] = pixel
        with self._lock:
            self._node2pix[scan] = table
        return table

    def scan_info(self, scan: str) -> dict:
        """The page's view of a scan: the settings it offers, each floor's map size and the viewpoints taps snap
        to (the discrete setting)."""
        node2pix = self.node2pix(scan)
        floors = []
        for floor in self.floors[scan]:
            with Image.open(self.maps[scan].floor_image_path(floor)) as image:
                width, height = image.size
            viewpoints = [[vp, u, v] for vp, ((u, v), _, f) in node2pix.items() if f == floor]
            floors.append({"floor": floor, "width": width, "height": height, "viewpoints": viewpoints})
        return {"scan": scan, "settings": self.scan_settings(scan), "floors": floors, "views": self._has_mesh(scan)}

    # --- routes -----------------------------------------------------------------------------------------

    def route(self, scan: str, taps: Sequence[Waypoint], setting: str = DISCRETE) -> AnyRoute:
        """The route of taps (floor, (u, v)) on a scan's floor maps in `setting`; a VpnavError naming a bad tap."""
        self.check_scan(scan)
        if len(taps) > self.limits.taps:
            raise VpnavError(f"a route has at most {self.limits.taps} taps, got {len(taps)}")
        self.check_setting(setting, scan)
        floor_images = {f: self.floor_image(scan, f) for f in dict.fromkeys(f for f, _ in taps)}
        check_taps(floor_images, taps)
        if setting == CONTINUOUS:
            return self._continuous_route(scan, taps, floor_images)
        node2pix = self.node2pix(scan)
        snapped = snap_taps(taps, node2pix) if taps else []
        if len(snapped) < 2:
            return Route(scan, tuple(taps), tuple(snapped), (), ())
        prompts, snapped = route_prompt_from_taps(floor_images, taps, node2pix, DISCRETE, DEFAULT_FORM,
                                                  self.prompt_sizes[DISCRETE])
        graph = self.graphs[scan]
        path = [snapped[0]]
        for a, b in zip(snapped[:-1], snapped[1:], strict=True):
            path += [graph.ids[i] for i in graph.shortest_path(graph.idx(a), graph.idx(b))[1:]]
        return Route(scan, tuple(taps), tuple(snapped), tuple(path), tuple(prompts))

    def _continuous_route(self, scan: str, taps: Sequence[Waypoint], floor_images: dict[int, np.ndarray]
                          ) -> ContinuousRoute:
        scan_maps = self.maps[scan]
        assert scan_maps.frame is not None  # check_setting saw it
        occupancy = self.occupancy(scan)
        floors = {f: self.walkable_floor(scan, f) for f in floor_images}
        points, sources, moved = place_taps(taps, scan_maps.frame, occupancy, floors)
        waypoints = route_waypoints(points, scan_maps.frame, scan_maps.floors)
        prompts: list[PromptImage] = []
        if len(points) >= 2:
            images = {f: self.floor_image(scan, f) for f in dict.fromkeys(f for f, _ in waypoints)}
            prompts, _ = route_prompt_from_taps(images, waypoints, None, CONTINUOUS, DEFAULT_FORM,
                                                self.prompt_sizes[CONTINUOUS])
        return ContinuousRoute(scan, tuple(taps), points, tuple(sources), tuple(moved), tuple(waypoints),
                               tuple(prompts))

    def occupancy(self, scan: str) -> Occupancy:
        """A continuous scan's occupancy grid (built from its mesh and cached in DIR/occupancy on first use)."""
        self.check_setting(CONTINUOUS, scan)
        assert self.world is not None
        return self.world.occupancy(scan)

    def walkable_floor(self, scan: str, floor: int) -> WalkableFloor:
        """The walkable nodes of a continuous scan's floor, which its taps snap to."""
        self.check_floor(scan, floor)
        return self._cached(self._walkable_floors, (scan, floor),
                            lambda: WalkableFloor(self.occupancy(scan), self.maps[scan].floors, floor), FLOOR_MAPS_KEPT)

    def episode(self, route: Route, path_id: str) -> Episode:
        """A discrete route as an episode: its reference path, starting faced towards the first move."""
        graph = self.graphs[route.scan]
        start, second = (graph.positions[graph.idx(v)] for v in route.path[:2])
        heading = float(np.mod(heading_of(second[0] - start[0], second[1] - start[1]), 2 * np.pi))
        return Episode(path_id, route.scan, list(route.path), heading, round(graph.path_length(list(route.path)), 2))

    def pixel(self, scan: str, viewpoint: str) -> list[float] | None:
        """[floor, u, v] of a viewpoint on the maps, None when node2pix does not place it."""
        entry = self.node2pix(scan).get(viewpoint)
        return None if entry is None else [entry[2], entry[0][0], entry[0][1]]

    def map_points(self, scan: str, positions: np.ndarray) -> list[list[float]]:
        """[floor, u, v] of (n, 3) metric floor-level positions of a continuous scan on its maps."""
        scan_maps = self.maps[scan]
        assert scan_maps.frame is not None
        return [[f, round(u, 2), round(v, 2)] for f, (u, v) in route_waypoints(positions, scan_maps.frame,
                                                                               scan_maps.floors)]

    # --- views ------------------------------------------------------------------------------------------

    def renderer(self, scan: str) -> Renderer | None:
        """The ray caster of a scan's mesh (scenes/{scan}.ply), None when the dataset has none."""
        self.check_scan(scan)
        if self.world is None or not self._has_mesh(scan):
            return None
        return self.world.renderer(scan)

    def view(self, scan: str, viewpoint: str, heading: float) -> str | None:
        """The first-person view at a viewpoint's camera centre, facing `heading`: a JPEG data URL (None
        without a mesh)."""
        graph = self.graphs[self.check_scan(scan)]
        return self.view_at(scan, graph.positions[graph.idx(viewpoint)], heading)

    def view_at(self, scan: str, camera: np.ndarray, heading: float) -> str | None:
        """The first-person view from a camera position (x, y, z), facing `heading`: a JPEG data URL (None
        without a mesh)."""
        renderer = self.renderer(scan)
        if renderer is None:
            return None
        width, height = self.limits.view_size
        rgb = renderer.render(np.asarray(camera, np.float64), heading, 0.0, VIEW_VFOV_DEG, width, height).rgb
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, VIEW_JPEG_QUALITY])
        if not ok:
            raise VpnavError(f"cannot encode the view at {np.round(camera, 2).tolist()}")
        return "data:image/jpeg;base64," + base64.b64encode(jpeg.tobytes()).decode()

    # --- navigation -------------------------------------------------------------------------------------

    def make_agent(self, name: str, scan: str, max_steps: int, setting: str = DISCRETE
                   ) -> tuple[Agent | ContinuousAgent | TopologicalAgent, bool]:
        """A fresh agent of a served kind in `setting` and whether it navigates with the compass (the followers
        do; VPNet as its checkpoint trained). A continuous agent comes from agents.base.CE_AGENTS through
        make_continuous_agent: VPNet-CE is a `TopologicalAgent` on the checkpoint's waypoint source."""
        if name not in self.agents(setting):
            if name == "vpnet" and self.vpnet_setting is not None:
                raise VpnavError(f"the loaded VPNet checkpoint was trained in the {self.vpnet_setting} setting: it "
                                 f"navigates in that setting only")
            if name == "vpnet":
                trained = "`vpnav train --setting ce`" if setting == CONTINUOUS else "`vpnav train`"
                raise VpnavError(f"no VPNet checkpoint is loaded: start `vpnav serve` with --ckpt RUN/best.pt (of "
                                 f"{trained})")
            where = "" if setting == DISCRETE else f" in the {setting} setting"
            raise VpnavError(f"unknown agent {shorten(name)!r}{where} (available: {', '.join(self.agents(setting))})")
        if name == "vpnet":
            build = make_continuous_agent if setting == CONTINUOUS else make_agent
            return build("vpnet", **self.vpnet_options), self.vpnet_compass
        mpp = self.maps.meta.get(scan, {}).get("mpp")
        options: dict[str, Any] = {"seed": 0, "max_steps": max_steps, "form": DEFAULT_FORM,
                                   **({"mpp": float(mpp)} if mpp else {})}
        if setting == CONTINUOUS:
            return make_continuous_agent(name, **options), True
        return make_agent(name, **options), True

    def running(self) -> int:
        """Navigations running now."""
        with self._lock:
            return self._running

    def navigate(self, route: AnyRoute, agent_name: str, max_steps: int | None = None) -> Iterator[dict]:
        """Check the request, then return the navigation's events (a generator: the agent runs as it is read).
        `max_steps` bounds the moves (discrete; default DEFAULT_MOVES) or the low-level actions (continuous;
        default Limits.actions).

        Events: {"event": "start", "point": [floor, u, v], "view", ...}, then {"event": "step", "step",
        "points" (the map positions traversed), "view" (at the last), ...} per move (discrete; with "viewpoint")
        or per ACTIONS_PER_EVENT low-level actions (continuous; with "position" [x, y, z] and "collisions" so
        far; VPNet-CE's also with "move", the high-level step they walk), then {"event": "end", "reason"
        ("stop", "max_steps", "time", or "moves": VPNet-CE was stopped at its high-level step limit),
        "steps", "goal", "NE", "SR", "path_length", "SPL", "nDTW"} (the goal is the last tap: its viewpoint,
        or its [floor, u, v] with "collisions" in the continuous setting, and VPNet-CE's "moves"). A
        navigation that cannot go on ends with {"event": "error"}.
        """
        most = self.limits.most(route.setting)
        if max_steps is None:
            max_steps = most if route.setting == CONTINUOUS else min(DEFAULT_MOVES, most)
        if not route.complete:
            raise VpnavError("a route needs taps on at least two different viewpoints" if route.setting == DISCRETE
                             else "a route needs taps on at least two places of the walkable area")
        if not 1 <= max_steps <= most:
            raise VpnavError(f"max_steps must lie in 1..{most}, got {max_steps}")
        agent, compass = self.make_agent(agent_name, route.scan, max_steps, route.setting)
        if isinstance(route, ContinuousRoute):
            return self._navigation(route.scan, self._actions(route, agent, compass, max_steps))
        return self._navigation(route.scan, self._steps(route, agent, compass, max_steps))

    def _navigation(self, scan: str, events: Iterator[dict]) -> Iterator[dict]:
        with self._lock:
            if self._running >= self.limits.navigations:
                yield {"event": "error", "error": f"{self._running} navigations are running, the most this server "
                                                  "runs at once: try again when one has ended"}
                return
            self._running += 1
        try:
            yield from events
        except Exception as e:  # the stream has begun: end it with the error rather than cut it off
            if not isinstance(e, VpnavError):
                LOG.exception("navigation on scan %s failed", scan)
            yield {"event": "error", "error": shorten(e, LONG_VALUE)}
        finally:
            with self._lock:
                self._running -= 1

    def _steps(self, route: Route, agent: Any, compass: bool, max_steps: int) -> Iterator[dict]:
        deadline = time.monotonic() + self.limits.seconds
        env = DiscreteEnv(self.graphs, self.features, FixedPrompts(route.prompts), max_steps=max_steps,
                          compass=compass)
        observations = env.reset([self.episode(route, "tap")])
        agent.reset(observations)
        start = env.prediction(0)["trajectory"][0]
        yield {"event": "start", "viewpoint": start[0], "point": self.pixel(route.scan, start[0]),
               "view": self.view(route.scan, start[0], start[1])}
        shown, reason = 1, None
        while not observations[0].done:
            if time.monotonic() > deadline:
                reason = "time"
                break
            observations, _, infos = env.step(agent.act(observations))
            reason = infos[0]["ended"]
            trajectory = env.prediction(0)["trajectory"]
            if len(trajectory) > shown:
                viewpoint, heading, _ = trajectory[-1]
                yield {"event": "step", "step": observations[0].step, "viewpoint": viewpoint,
                       "points": [self.pixel(route.scan, vp) for vp, _, _ in trajectory[shown:]],
                       "view": self.view(route.scan, viewpoint, heading)}
                shown = len(trajectory)
        scores = episode_metrics(self.graphs[route.scan], list(route.path), env.trajectory(0))
        yield {"event": "end", "reason": reason, "steps": observations[0].step, "goal": route.snapped[-1],
               "NE": scores["NE"], "SR": scores["SR"], "path_length": scores["TL"], "SPL": scores["SPL"],
               "nDTW": scores["nDTW"]}

    def _actions(self, route: ContinuousRoute, agent: Any, compass: bool, max_actions: int) -> Iterator[dict]:
        """The continuous navigation's events: the agent from the first point facing the second, with the
        route's prompt and its own observations only; scored against the last point as VLN-CE scores. A
        topological agent (VPNet-CE) steps in its high-level environment (a TopoEnv) around the navigation's
        ContinuousEnv, which renders its views with the world's encoder: each of its moves walks many low-level
        actions, streamed ACTIONS_PER_EVENT at a time as the follower's are (the last event of a move may carry
        fewer), each event naming its move."""
        deadline = time.monotonic() + self.limits.seconds
        assert self.world is not None
        occupancy = self.occupancy(route.scan)
        episode = route_episode(route, "tap")
        env = ContinuousEnv(self.world, FixedPrompts(route.prompts), compass=compass, max_steps=max_actions)
        env.observe = getattr(agent, "observes", True)
        topological = isinstance(agent, TopologicalAgent)
        if topological:
            env.encoder = self.encoder
        stepped: ContinuousEnv | TopoEnv = agent.high_level_env(env) if topological else env
        observations = stepped.reset([episode])
        agent.reset(observations)
        yield {"event": "start", **self._pose(route.scan, env, 0)}
        shown, reason, chose_stop = 1, None, False
        while not observations[0].done:
            if time.monotonic() > deadline:
                reason = "time"
                break
            chosen = agent.act(observations)
            chose_stop = topological and chosen[0].is_stop
            observations, _, _ = stepped.step(chosen)
            move = {"move": observations[0].step} if topological else {}
            walked, flush = len(env.trajectory(0)), topological or observations[0].done
            while walked - shown >= ACTIONS_PER_EVENT or (flush and walked > shown):
                end = min(shown + ACTIONS_PER_EVENT, walked)
                yield self._actions_event(route.scan, env, shown, end, move)
                shown = end
        if len(env.trajectory(0)) > shown:
            yield self._actions_event(route.scan, env, shown, len(env.trajectory(0)), {})
        actions = env.actions(0)
        stopped = bool(actions) and actions[-1] == STOP
        if reason is None:  # a topological agent that did not choose to stop was stopped at its last move
            reason = "max_steps" if not stopped else "stop" if chose_stop or not topological else "moves"
        distance, truth = route_truth(episode, occupancy, env.goal_field(0))
        scores = continuous_episode_metrics(env.trajectory(0), stopped, truth.locations, env.goal_field(0), distance,
                                            env.collisions(0))
        floor, (u, v) = route.waypoints[-1]
        yield {"event": "end", "reason": reason, "steps": len(actions), "goal": [floor, round(u, 2), round(v, 2)],
               "NE": scores["NE"], "SR": scores["SR"], "path_length": scores["TL"], "SPL": scores["SPL"],
               "nDTW": scores["nDTW"], "collisions": int(scores[COLLISIONS]),
               **({"moves": observations[0].step} if topological else {})}

    def _pose(self, scan: str, env: ContinuousEnv, k: int) -> dict:
        """The agent's place after its first k actions (its map point, world position, heading) and its
        first-person view there."""
        position, heading = env.trajectory(0)[k], float(env.headings(0)[k])
        return {"point": self.map_points(scan, position[None])[0], "position": np.round(position, 3).tolist(),
                "heading": round(heading, 4), "view": self.view_at(scan, position + [0.0, 0.0, CAMERA_HEIGHT],
                                                                  heading)}

    def _actions_event(self, scan: str, env: ContinuousEnv, shown: int, end: int, extra: dict) -> dict:
        """A step event of the low-level actions that took the agent from position `shown` - 1 to `end` - 1 of
        its trajectory: their positions, the collisions so far, the pose and view at the last (and `extra`)."""
        positions = env.trajectory(0)[shown:end]
        return {"event": "step", "step": end - 1, "points": self.map_points(scan, positions),
                "collisions": int(env.collisions(0)[:end - 1].sum()), **extra, **self._pose(scan, env, end - 1)}

    # --- export -----------------------------------------------------------------------------------------

    def export(self, route: AnyRoute) -> dict:
        """Save the route as an episode of the collect folder (vpnav.app.collect); returns what was written."""
        if self.collection is None:
            raise VpnavError("the server was started without --collect DIR: there is no folder to export into")
        taps = [[floor, u, v] for floor, (u, v) in route.taps]
        if isinstance(route, ContinuousRoute):
            episode = route_episode(route, "tap")
            distance, truth = route_truth(episode, self.occupancy(route.scan))
            measured = replace(episode, geodesic_distance=round(distance, 3))
            return self.collection.export(
                CONTINUOUS, lambda path_id: {**continuous_episode_record(replace(measured, episode_id=path_id,
                                                                                 trajectory_id=path_id)),
                                             "taps": taps}, list(route.prompts), truth)
        if not route.complete:
            raise VpnavError("a route needs taps on at least two different viewpoints")
        return self.collection.export(DISCRETE, lambda path_id: {**self.episode(route, path_id).to_r2r(), "taps": taps},
                                      list(route.prompts))
