"""`vpnav bench serve`: the tap-to-navigate server's latencies on one core, over real HTTP.

The server (vpnav.app) runs under uvicorn in this process, pinned with it to one CPU core (one torch and one
OpenCV thread); a keep-alive HTTP client asks it for
- floor maps (GET .../map.png; every floor of every scan in turn),
- prompt renders (POST /api/prompt with three taps: the start, a middle viewpoint and the goal of an episode
  of the split, each a little beside its viewpoint so it snaps),
- navigations of VPNet (POST /api/navigate, --steps moves at most): the time until the first step's event has
  arrived (the model read the prompt, chose its first move, the view there was rendered) and until the end;
- where the data offers the continuous setting, the same for the continuous follower and VPNet-CE (the taps
  free points on the walkable area, --actions low-level actions at most): prompt renders, and navigations
  until the first step's event (the environment's first panoramas; the follower's first
  vpnav.app.service.ACTIONS_PER_EVENT actions, or VPNet-CE's first move: its waypoints, its choice and the
  walk's first ACTIONS_PER_EVENT actions; the view at the last) and until the end.

The data is --data DIR (its --split) or, by default, a small VPN-Synth world built into a temporary folder;
VPNet is --ckpt (measured in the setting it was trained in) or, by default, an untrained VPNet `small` of
each setting over the data's view features (`vpnav train`'s and `vpnav train --setting ce`'s; its cost is a
trained one's). Each figure is the median and the 95th percentile over the requests.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np

from vpnav.app.server import background_server, create_app
from vpnav.app.service import ACTIONS_PER_EVENT, CHECKPOINT_SETTINGS, CONTINUOUS, FEATURES_FILE, SETTINGS, TapService
from vpnav.bench.cores import one_core
from vpnav.cli.args import existing_dir, existing_file, positive_int
from vpnav.data.episodes import Episode, load_episodes
from vpnav.data.features import FeatureStore, world_encoder
from vpnav.errors import VpnavError
from vpnav.experiments.synth import SynthConfig, build_synth
from vpnav.models.vpnet import VPNet
from vpnav.train.checkpoint import save_checkpoint
from vpnav.train.config import apply_overrides, preset, setting_overrides

WORLD = SynthConfig(seed=0, train_scenes=1, val_unseen_scenes=2, test_scenes=0, aug_out_scenes=0, view_size=32,
                    episodes_per_scene={"train": 2, "val_seen": 0, "val_unseen": 10, "test": 0, "aug_in": 0,
                                        "aug_out": 0})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=existing_dir, help="dataset folder (default: a small VPN-Synth world, built "
                        "into a temporary folder)")
    parser.add_argument("--split", default="val_unseen", help="split whose episodes are tapped (default val_unseen)")
    parser.add_argument("--ckpt", type=existing_file, help="VPNet checkpoint of either setting (default: an "
                        "untrained VPNet small of each)")
    parser.add_argument("--requests", type=positive_int, default=100, help="map and prompt requests (default 100)")
    parser.add_argument("--navigations", type=positive_int, default=10, help="navigations (default 10)")
    parser.add_argument("--steps", type=positive_int, default=15, help="moves per navigation at most (default 15)")
    parser.add_argument("--actions", type=positive_int, default=500, help="low-level actions per continuous "
                        "navigation at most (default 500)")


def run(args: argparse.Namespace) -> int:
    with one_core() as cores, tempfile.TemporaryDirectory(prefix="vpnav-bench-serve-") as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "world"
            build_synth(data, WORLD, workers=1)
        plain = TapService(data)
        where = f"{data if args.data else 'a small VPN-Synth world'}, split {args.split}"
        model = f"VPNet {'from ' + str(args.ckpt) if args.ckpt else 'small (untrained)'}"
        print(f"vpnav bench serve: {where}, {model}, {cores}, HTTP on 127.0.0.1")
        trainable = [trained for trained, setting in CHECKPOINT_SETTINGS.items() if setting in plain.settings]
        ckpts = [args.ckpt] if args.ckpt else [_untrained_small(data, Path(tmp) / f"small_{trained}.pt", trained)
                                               for trained in trainable]
        vpnets = {service.vpnet_setting: service for service in (TapService(data, ckpt=c) for c in ckpts)}
        for setting in SETTINGS:
            if setting not in plain.settings:
                print(f"{setting} setting: not offered ({plain.pending[setting]})")
                continue
            _measure(plain, "follower", setting, args)
            if setting in vpnets:
                _measure(vpnets[setting], "vpnet", setting, args)
    return 0


def _measure(service: TapService, agent: str, setting: str, args: argparse.Namespace) -> None:
    """Time map, prompt and navigation requests to a server of `service`, navigating with `agent` in `setting`;
    print them."""
    scans = service.continuous_scans if setting == CONTINUOUS else service.floors
    episodes = [e for e in load_episodes(service.data / f"R2R_{args.split}.json") if e.scan in scans]
    if not episodes:
        raise VpnavError(f"no episode of {service.data} split {args.split} lies on a scan served in the {setting} "
                         "setting")
    bodies = [{**_route_body(service, e), "setting": setting} for e in episodes]
    most = args.actions if setting == CONTINUOUS else args.steps
    with background_server(create_app(service)) as url, _connection(url) as client:
        maps = [f"/api/scans/{s}/floors/{f}/map.png" for s, floors in service.floors.items() for f in floors]
        map_times = _timed([lambda p=p: _request(client, "GET", p).read() for p in maps], args.requests)
        prompt_times = _timed([lambda b=b: _request(client, "POST", "/api/prompt", b).read() for b in bodies],
                              args.requests)
        runs = [_navigation(client, {**body, "agent": agent, "max_steps": most})
                for body in (bodies * args.navigations)[:args.navigations]]
    firsts, totals, steps = (list(column) for column in zip(*runs, strict=True))
    print(f"{agent}, {setting} setting (prompts at {service.prompt_sizes[setting]} px):")
    print(f"  map request      median {_ms(map_times, 50)}, p95 {_ms(map_times, 95)}  ({len(map_times)} requests, "
          f"{len(maps)} floor maps)")
    print(f"  prompt render    median {_ms(prompt_times, 50)}, p95 {_ms(prompt_times, 95)}  ({len(prompt_times)} "
          f"requests, 3 taps)")
    views = "first-person views rendered" if service.scenes is not None else "no scene meshes, so no views"
    unit = "low-level actions" if setting == CONTINUOUS else "steps"
    events = f", a step event every {ACTIONS_PER_EVENT} actions" if setting == CONTINUOUS else ""
    print(f"  first nav. step  median {_ms(firsts, 50)}, p95 {_ms(firsts, 95)}; a whole navigation median "
          f"{_ms(totals, 50)} for {np.median(steps):.0f} {unit} ({len(runs)} navigations of at most {most} "
          f"{unit}{events}, {views})")


def _untrained_small(data: Path, path: Path, setting: str) -> Path:
    """An untrained VPNet `small` of a training setting (CHECKPOINT_SETTINGS) over the data's view features."""
    if setting == "ce":  # as `vpnav train --setting ce` makes it: the world encoder's features, no local branch
        overrides = [*setting_overrides("ce"), f"model.view_feature_dim={world_encoder(data).dim}"]
    else:
        features = Path(data) / FEATURES_FILE
        overrides = [f"model.view_feature_dim={FeatureStore(features).dim if features.is_file() else 0}"]
    cfg = apply_overrides(preset("small"), overrides)
    return save_checkpoint(path, {"config": cfg.to_dict(), "model": VPNet(cfg.model).state_dict(), "iteration": 0})


def _route_body(service: TapService, episode: Episode) -> dict:
    node2pix = service.node2pix(episode.scan)
    path = [v for v in episode.path if v in node2pix]
    taps = [{"floor": node2pix[v][2], "u": node2pix[v][0][0] + 1.5, "v": node2pix[v][0][1] - 1.5}
            for v in (path[0], path[len(path) // 2], path[-1])]
    return {"scan": episode.scan, "taps": taps}


@contextlib.contextmanager
def _connection(url: str) -> Iterator[http.client.HTTPConnection]:
    """One keep-alive HTTP connection to the server at `url` (the standard library's client)."""
    parts = urlsplit(url)
    connection = http.client.HTTPConnection(parts.hostname or "127.0.0.1", parts.port, timeout=60)
    try:
        yield connection
    finally:
        connection.close()


def _request(connection: http.client.HTTPConnection, method: str, path: str,
             body: dict | None = None) -> http.client.HTTPResponse:
    """Send one request; its response (read it before the next request), a VpnavError unless 200."""
    payload = None if body is None else json.dumps(body).encode()
    connection.request(method, path, body=payload, headers={"Content-Type": "application/json"} if payload else {})
    response = connection.getresponse()
    if response.status != 200:
        raise VpnavError(f"the server answered {response.status} to {method} {path}: {response.read()[:200]!r}")
    return response


def _timed(requests: list, count: int) -> list[float]:
    """Seconds of `count` requests taken in turn from `requests`, after one warm-up round."""
    for request in requests:
        request()
    times = []
    for k in range(count):
        start = time.perf_counter()
        requests[k % len(requests)]()
        times.append(time.perf_counter() - start)
    return times


def _navigation(connection: http.client.HTTPConnection, body: dict) -> tuple[float, float, int]:
    """(seconds to the first step's event, seconds to the end, steps: moves or low-level actions) of one
    navigation."""
    start = time.perf_counter()
    first, steps = float("nan"), 0
    response = _request(connection, "POST", "/api/navigate", body)
    for line in response:
        if line.strip():
            event = json.loads(line)
            if event["event"] == "error":
                raise VpnavError(f"navigation failed: {event['error']}")
            if event["event"] == "step" and not np.isfinite(first):
                first = time.perf_counter() - start
            if event["event"] == "end":
                steps = int(event["steps"])
    return first, time.perf_counter() - start, steps


def _ms(times: list[float], percentile: float) -> str:
    finite = [t for t in times if np.isfinite(t)]
    return f"{1000 * np.percentile(finite, percentile):.1f} ms" if finite else "-"
