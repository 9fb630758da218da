"""`vpnav bench render`: panoramas and rays per second of the renderer against the raw Embree ray rate.

On one generated house, the panoramas of its first viewpoints (reused in turn when it has fewer) are rendered
in one batch; the bare Embree first-hit call is then timed on exactly the rays the renderer cast. A last row
adds the default view encoder (pixstats), as a data set build runs it. The process runs pinned to one core
with one torch and one OpenCV thread (vpnav.bench.cores.one_core), and each run is timed in CPU seconds of
the process (time.process_time), so that another job's turns on the same core do not count; wall seconds are
shown beside them. Runs alternate between the three, --repeats rounds of them; the times and rates are the
best of the rounds, and "vs raw" is the median over the rounds of each round's raw time over its own time,
which damps the rest of the noise of a shared machine (the speed of the raw call alone varies by 20 % there).
With --threads N, a last part times the renderer unpinned in wall seconds with one thread and with N
(vpnav.render.raycast.set_render_threads), alternately, and checks that both give the same pixels.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from vpnav.bench.cores import one_core
from vpnav.cli.args import positive_int
from vpnav.data.features import get_encoder
from vpnav.render.raycast import Renderer, panorama_poses, render_threads, set_render_threads
from vpnav.world.geometry import NUM_VIEWS, PANO_VFOV_DEG
from vpnav.world.house import generate_house
from vpnav.world.navgraph import build_navgraph


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene-seed", type=int, default=0, help="seed of the generated house (default 0)")
    parser.add_argument("--size", type=positive_int, default=64, help="side of each square view in px (default 64)")
    parser.add_argument("--panoramas", type=positive_int, default=20, help="panoramas per batch (default 20)")
    parser.add_argument("--repeats", type=positive_int, default=5, help="timed runs of each, best kept (default 5)")
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="also time the renderer with this many threads against one, unpinned (default 1: not)")


TARGET = 0.8  # the renderer's RGB + depth at this fraction of the raw Embree ray rate at least (issue 18)


def run(args: argparse.Namespace) -> int:
    scene = generate_house(args.scene_seed)
    scene.graph = build_navgraph(scene, seed=args.scene_seed)
    renderer = Renderer(scene)
    encoder = get_encoder("pixstats")
    picks = np.arange(args.panoramas) % len(scene.graph)
    positions = scene.graph.positions[picks]
    size = args.size
    origins, directions = renderer.view_rays(*panorama_poses(positions), PANO_VFOV_DEG, size, size)
    rays = len(origins)

    def render_and_encode() -> None:
        rgb, depth = renderer.panoramas(positions, 0.0, (size, size))
        encoder.encode(rgb.reshape(-1, size, size, 3), depth.reshape(-1, size, size))

    runs = {
        "raw Embree first hit": lambda: renderer.raw_first_hit(origins, directions),
        "renderer (rgb + depth)": lambda: renderer.panoramas(positions, 0.0, (size, size)),
        "renderer + pixstats": render_and_encode,
    }
    cpu: dict[str, list[float]] = {name: [] for name in runs}
    wall: dict[str, list[float]] = {name: [] for name in runs}
    with one_core() as cores:
        renderer.panoramas(positions[:1], 0.0, (size, size))  # warm up
        for _ in range(args.repeats):
            for name, fn in runs.items():
                start_cpu, start_wall = time.process_time(), time.perf_counter()
                fn()
                cpu[name].append(time.process_time() - start_cpu)
                wall[name].append(time.perf_counter() - start_wall)
    raw = np.array(cpu["raw Embree first hit"])
    print(f"scene {scene.scan}: {len(scene.faces)} faces, {len(scene.graph)} viewpoints; "
          f"{args.panoramas} panoramas of {NUM_VIEWS} views {size} x {size} = {rays} rays per batch; {cores}")
    print(f"{'':24s} {'cpu ms':>8s} {'wall ms':>8s} {'pano/s':>8s} {'Mrays/s':>8s} {'vs raw':>7s}")
    ratios = {name: float(np.median(raw / np.array(seconds))) for name, seconds in cpu.items()}
    for name, seconds in cpu.items():
        best = int(np.argmin(seconds))
        print(f"{name:24s} {1e3 * seconds[best]:8.2f} {1e3 * wall[name][best]:8.2f} "
              f"{args.panoramas / seconds[best]:8.1f} {rays / seconds[best] / 1e6:8.2f} {ratios[name]:7.2f}")
    ratio = ratios["renderer (rgb + depth)"]
    verdict = "meets" if ratio >= TARGET else "misses"
    print(f"rgb + depth at {ratio:.2f} of the raw Embree ray rate ({verdict} the {TARGET} target); CPU seconds, "
          f"best of {args.repeats} rounds; vs raw: the median of the rounds' ratios")
    if args.threads > 1:
        threaded_rounds(renderer, positions, size, args.threads, args.repeats)
    return 0


def threaded_rounds(renderer: Renderer, positions: np.ndarray, size: int, threads: int, repeats: int) -> None:
    """Wall seconds of the renderer (RGB + depth) with one thread and with `threads`, alternately, unpinned."""
    before = render_threads()
    seconds: dict[int, list[float]] = {1: [], threads: []}
    views: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    try:
        for _ in range(repeats):
            for count in seconds:
                set_render_threads(count)
                start = time.perf_counter()
                views[count] = renderer.panoramas(positions, 0.0, (size, size))
                seconds[count].append(time.perf_counter() - start)
    finally:
        set_render_threads(before)
    same = all(np.array_equal(a, b) for a, b in zip(views[1], views[threads], strict=True))
    one, many = min(seconds[1]), min(seconds[threads])
    print(f"unpinned, wall seconds (best of {repeats}): 1 thread {one:.3f} s ({len(positions) / one:.1f} pano/s), "
          f"{threads} threads {many:.3f} s ({len(positions) / many:.1f} pano/s): {one / many:.2f} x; "
          f"{'the same' if same else 'DIFFERENT'} pixels")
