"""What the tap-to-navigate page serves, without the web layer: a dataset folder's scans and floor maps, routes
made of taps (snapped to viewpoints; their prompt drawn by the project's tapped-prompt function,
vpnav.data.prompts.route_prompt_from_taps), the agents that follow a route's prompt, and navigations step by
step.

The setting is discrete (MP3D-schema navigation graphs): taps snap to viewpoints and the agent moves between
them. The continuous setting (free taps, continuous motion) joins once its simulator exists: `SETTINGS` lists
what is offered, and a route keeps its raw taps beside what they snapped to, so a continuous route is the same
request with another setting.

Shared by every request and thread, read-only once built: the dataset's readers, the floor maps (pixels and PNG
bytes), the renderers of the scan meshes and the loaded policy. Every navigation builds its own environment and
agent, so concurrent requests share no agent state; the agent gets only the prompt's pixels (the environment's
observations), never the route it was drawn from.
"""

from __future__ import annotations

import base64
import collections
import logging
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from vpnav.agents.base import Agent, make_agent
from vpnav.app.collect import Collection
from vpnav.data.episodes import Episode
from vpnav.data.features import FeatureStore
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
from vpnav.env.discrete import DiscreteEnv
from vpnav.errors import LONG_VALUE, VpnavError, shorten
from vpnav.eval.metrics import episode_metrics
from vpnav.fileio import safe_name
from vpnav.models.policy import NavigationPolicy
from vpnav.render.raycast import Renderer
from vpnav.world.geometry import heading_of
from vpnav.world.graph import GraphStore
from vpnav.world.meshio import load_scene

LOG = logging.getLogger(__name__)
SETTINGS = ("discrete",)
"""The settings the page offers; "continuous" joins once the continuous simulator exists."""
SERVED_AGENTS = ("follower", "vpnet")
FEATURES_FILE = "features.h5"
VIEW_VFOV_DEG = 60.0
VIEW_JPEG_QUALITY = 85
RENDERERS_KEPT = 8
FLOOR_MAPS_KEPT = 64


@dataclass(frozen=True)
class Limits:
    """What one request may ask for: taps in a route, agent moves, seconds of agent run time, request body
    bytes, navigations running at once, and the first-person view's size (width, height)."""

    taps: int = 64
    steps: int = 30
    seconds: float = 30.0
    body_bytes: int = 64 * 1024
    navigations: int = 4
    view_size: tuple[int, int] = (320, 240)


class NotFoundError(VpnavError):
    """A scan or floor id that the dataset does not hold."""


@dataclass(frozen=True)
class Route:
    """Taps on one scan's floor maps in the order they were made, the viewpoints they snapped to (repeats in a
    row collapsed), the route joining those viewpoints by shortest paths (the reference path of the episode;
    empty with fewer than two) and the prompt drawn from the taps (one image per floor run; none with fewer
    than two viewpoints)."""

    scan: str
    taps: tuple[Waypoint, ...]
    snapped: tuple[str, ...]
    path: tuple[str, ...]
    prompts: tuple[PromptImage, ...]

    @property
    def complete(self) -> bool:
        """Whether the route has a prompt to follow (at least two distinct viewpoints)."""
        return len(self.snapped) >= 2


class FixedPrompts:
    """The prompt provider of one navigation: the route's images, whatever the episode."""

    def __init__(self, prompts: Sequence[PromptImage]):
        self.prompts = list(prompts)

    def get(self, episode: Episode, rotation: int = 0) -> list:
        return rotate_prompts(self.prompts, rotation)


class TapService:
    """A dataset folder DIR (connectivity/, maps/, optionally features.h5 and scenes/), optionally a trained
    VPNet checkpoint, loaded once (one that does not fit the dataset is refused here), and optionally the folder
    routes are exported into (vpnav.app.collect)."""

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
        graphs = set(self.graphs.scans())
        self.floors = {scan: floors for scan in self.maps.scans() if scan in graphs
                       and (floors := self._floors_with_maps(scan))}
        if not self.floors:
            raise VpnavError(f"data folder {self.data} holds no scan with both a navigation graph and floor maps")
        self.policy: NavigationPolicy | None = None
        self.prompt_size = DEFAULT_SIZE
        self.vpnet_compass = False
        if ckpt is not None:
            self._load_policy(Path(ckpt))
        self.collection = Collection(collect, self.data, self.prompt_size) if collect is not None else None
        self._lock = threading.Lock()
        self._floor_images: collections.OrderedDict[tuple[str, int], np.ndarray] = collections.OrderedDict()
        self._map_pngs: collections.OrderedDict[tuple[str, int], bytes] = collections.OrderedDict()
        self._node2pix: dict[str, dict[str, list]] = {}
        self._renderers: collections.OrderedDict[str, Renderer | None] = collections.OrderedDict()
        self._running = 0

    # --- loading ----------------------------------------------------------------------------------------

    def _floors_with_maps(self, scan: str) -> tuple[int, ...]:
        scan_maps = self.maps[scan]
        return tuple(sorted(int(f["index"]) for f in scan_maps.floors
                            if scan_maps.floor_image_path(int(f["index"])).is_file()))

    def _load_policy(self, ckpt: Path) -> None:
        from vpnav.train.checkpoint import load_for_inference

        policy, trained = load_for_inference(ckpt)
        expected = trained.model.view_feature_dim
        given = self.features.dim if self.features is not None else 0
        if expected != given:
            source = f"{FEATURES_FILE} holds {given}-D ones" if self.features is not None else "it has no features"
            raise VpnavError(f"checkpoint {ckpt} expects {expected}-D view features but data folder {self.data}: "
                             f"{source} (serve the dataset it was trained on)")
        self.policy, self.prompt_size, self.vpnet_compass = policy, trained.model.image_size, trained.compass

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

    def agents(self) -> list[str]:
        """The agents a navigation may name: the follower, and VPNet when a checkpoint is loaded."""
        return [name for name in SERVED_AGENTS if name != "vpnet" or self.policy is not None]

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
        """The page's view of a scan: each floor's map size and the viewpoints taps snap to."""
        node2pix = self.node2pix(scan)
        floors = []
        for floor in self.floors[scan]:
            with Image.open(self.maps[scan].floor_image_path(floor)) as image:
                width, height = image.size
            viewpoints = [[vp, u, v] for vp, ((u, v), _, f) in node2pix.items() if f == floor]
            floors.append({"floor": floor, "width": width, "height": height, "viewpoints": viewpoints})
        return {"scan": scan, "floors": floors, "views": self.scenes is not None
                and (self.scenes / f"{safe_name(scan, 'scan')}.ply").is_file()}

    # --- routes -----------------------------------------------------------------------------------------

    def route(self, scan: str, taps: Sequence[Waypoint]) -> Route:
        """The route of taps (floor, (u, v)) on a scan's floor maps; a VpnavError naming a bad tap."""
        self.check_scan(scan)
        if len(taps) > self.limits.taps:
            raise VpnavError(f"a route has at most {self.limits.taps} taps, got {len(taps)}")
        floor_images = {f: self.floor_image(scan, f) for f in dict.fromkeys(f for f, _ in taps)}
        check_taps(floor_images, taps)
        node2pix = self.node2pix(scan)
        snapped = snap_taps(taps, node2pix) if taps else []
        if len(snapped) < 2:
            return Route(scan, tuple(taps), tuple(snapped), (), ())
        prompts, snapped = route_prompt_from_taps(floor_images, taps, node2pix, "discrete", DEFAULT_FORM,
                                                  self.prompt_size)
        graph = self.graphs[scan]
        path = [snapped[0]]
        for a, b in zip(snapped[:-1], snapped[1:], strict=True):
            path += [graph.ids[i] for i in graph.shortest_path(graph.idx(a), graph.idx(b))[1:]]
        return Route(scan, tuple(taps), tuple(snapped), tuple(path), tuple(prompts))

    def episode(self, route: Route, path_id: str) -> Episode:
        """The route as an episode: its reference path, starting faced towards the first move."""
        graph = self.graphs[route.scan]
        start, second = (graph.positions[graph.idx(v)] for v in route.path[:2])
        heading = float(np.mod(heading_of(second[0] - start[0], second[1] - start[1]), 2 * np.pi))
        return Episode(path_id, route.scan, list(route.path), heading, round(graph.path_length(list(route.path)), 2))

    def pixel(self, scan: str, viewpoint: str) -> list[float] | None:
        """[floor, u, v] of a viewpoint on the maps, None when node2pix does not place it."""
        entry = self.node2pix(scan).get(viewpoint)
        return None if entry is None else [entry[2], entry[0][0], entry[0][1]]

    # --- views ------------------------------------------------------------------------------------------

    def renderer(self, scan: str) -> Renderer | None:
        """The ray caster of a scan's mesh (scenes/{scan}.ply), None when the dataset has none."""
        self.check_scan(scan)
        if self.scenes is None:
            return None

        def make() -> Renderer | None:
            assert self.scenes is not None
            if not (self.scenes / f"{safe_name(scan, 'scan')}.ply").is_file():
                return None
            return Renderer(load_scene(self.scenes, scan))

        return self._cached(self._renderers, scan, make, RENDERERS_KEPT)

    def view(self, scan: str, viewpoint: str, heading: float) -> str | None:
        """The first-person view at a viewpoint's camera centre, facing `heading`: a JPEG data URL (None
        without a mesh)."""
        renderer = self.renderer(scan)
        if renderer is None:
            return None
        graph = self.graphs[scan]
        width, height = self.limits.view_size
        rgb = renderer.render(graph.positions[graph.idx(viewpoint)], heading, 0.0, VIEW_VFOV_DEG, width, height).rgb
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, VIEW_JPEG_QUALITY])
        if not ok:
            raise VpnavError(f"cannot encode the view at {viewpoint}")
        return "data:image/jpeg;base64," + base64.b64encode(jpeg.tobytes()).decode()

    # --- navigation -------------------------------------------------------------------------------------

    def make_agent(self, name: str, scan: str, max_steps: int) -> tuple[Agent, bool]:
        """A fresh agent of a served kind and whether it navigates with the compass (the follower does; VPNet
        as its checkpoint trained)."""
        if name not in self.agents():
            if name == "vpnet":
                raise VpnavError("no VPNet checkpoint is loaded: start `vpnav serve` with --ckpt RUN/best.pt")
            raise VpnavError(f"unknown agent {shorten(name)!r} (available: {', '.join(self.agents())})")
        if name == "vpnet":
            return make_agent("vpnet", policy=self.policy), self.vpnet_compass
        mpp = self.maps.meta.get(scan, {}).get("mpp")
        options = {"mpp": float(mpp)} if mpp else {}
        return make_agent(name, seed=0, max_steps=max_steps, form=DEFAULT_FORM, **options), True

    def running(self) -> int:
        """Navigations running now."""
        with self._lock:
            return self._running

    def navigate(self, route: Route, agent_name: str, max_steps: int) -> Iterator[dict]:
        """Check the request, then return the navigation's events (a generator: the agent runs as it is read).

        Events: {"event": "start", "viewpoint", "point": [floor, u, v], "view"}, then one {"event": "step",
        "step", "points" (the map positions traversed), "viewpoint", "view"} per move, then {"event": "end",
        "reason" ("stop", "max_steps" or "time"), "steps", "goal", "NE", "SR", "path_length", "SPL", "nDTW"}
        (the goal is the last tap's viewpoint). A navigation that cannot start ends with {"event": "error"}.
        """
        if not route.complete:
            raise VpnavError("a route needs taps on at least two different viewpoints")
        if not 1 <= max_steps <= self.limits.steps:
            raise VpnavError(f"max_steps must lie in 1..{self.limits.steps}, got {max_steps}")
        agent, compass = self.make_agent(agent_name, route.scan, max_steps)
        return self._navigation(route, agent, compass, max_steps)

    def _navigation(self, route: Route, agent: Agent, compass: bool, max_steps: int) -> Iterator[dict]:
        with self._lock:
            if self._running >= self.limits.navigations:
                yield {"event": "error", "error": f"{self._running} navigations are running, the most this server "
                                                  "runs at once: try again when one has ended"}
                return
            self._running += 1
        try:
            yield from self._steps(route, agent, compass, max_steps)
        except Exception as e:  # the stream has begun: end it with the error rather than cut it off
            if not isinstance(e, VpnavError):
                LOG.exception("navigation on scan %s failed", route.scan)
            yield {"event": "error", "error": shorten(e, LONG_VALUE)}
        finally:
            with self._lock:
                self._running -= 1

    def _steps(self, route: Route, agent: Agent, compass: bool, max_steps: int) -> Iterator[dict]:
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

    # --- export -----------------------------------------------------------------------------------------

    def export(self, route: Route) -> dict:
        """Save the route as an episode of the collect folder (vpnav.app.collect); returns what was written."""
        if self.collection is None:
            raise VpnavError("the server was started without --collect DIR: there is no folder to export into")
        if not route.complete:
            raise VpnavError("a route needs taps on at least two different viewpoints")
        taps = [[floor, u, v] for floor, (u, v) in route.taps]
        return self.collection.export(lambda path_id: {**self.episode(route, path_id).to_r2r(), "taps": taps},
                                      list(route.prompts))
