"""`vpnav bench prompts`: visual prompts drawn per second on the fly, with a random rotation, on one core.

The episodes and maps are a dataset's split (--data DIR --split S: DIR/maps and DIR/R2R_{S}.json) or, by
default, real R2R val_unseen on schematic maps of the real MP3D graphs (../shared/data, maps built into a
temporary folder first), or else a generated map with random paths. Floor maps are loaded once before timing
(the on-the-fly source caches them), so what is timed is drawing: crop, arrows, tight crop, resize, rotation.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from vpnav.cli.args import existing_dir, positive_float, positive_int
from vpnav.data.episodes import Episode, load_episodes
from vpnav.data.maps import MapStore
from vpnav.data.prompts import (
    DEFAULT_FORM,
    DEFAULT_SIZE,
    FORMS,
    ROTATIONS,
    DrawnPrompts,
    PromptImage,
    Waypoint,
    draw_prompt,
)
from vpnav.data.schematic import build_schematic_maps
from vpnav.errors import VpnavError

REAL_DATA = Path(__file__).resolve().parents[3] / ".." / "shared" / "data"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=existing_dir, help="dataset folder with maps/ and R2R_{split}.json")
    parser.add_argument("--split", default="val_unseen", help="split of --data (default val_unseen)")
    parser.add_argument("--form", choices=FORMS, default=DEFAULT_FORM)
    parser.add_argument("--size", type=positive_int, default=DEFAULT_SIZE)
    parser.add_argument("--seconds", type=positive_float, default=5.0, help="time to measure (default 5)")
    parser.add_argument("--seed", type=int, default=0)


def run(args: argparse.Namespace) -> int:
    cv2.setNumThreads(1)
    rng = np.random.default_rng(args.seed)
    with tempfile.TemporaryDirectory(prefix="vpnav-bench-prompts-") as tmp:
        draw, episodes, source_name = _workload(args, Path(tmp), rng)
        for episode in episodes:  # warm the floor-map cache
            draw(episode, 0)
        rotations = rng.choice(ROTATIONS, size=len(episodes))
        count = images = 0
        start = time.perf_counter()
        while time.perf_counter() - start < args.seconds:
            i = count % len(episodes)
            images += len(draw(episodes[i], int(rotations[i])))
            count += 1
        elapsed = time.perf_counter() - start
    print(f"prompts on the fly with rotation, form {args.form}, {args.size} px, 1 thread, {source_name}:")
    print(f"  {count / elapsed:,.0f} episode prompts/s, {images / elapsed:,.0f} images/s "
          f"({count} episodes, {elapsed:.1f} s)")
    return 0


def _workload(args: argparse.Namespace, tmp: Path,
              rng: np.random.Generator) -> tuple[Callable[[Episode, int], list[PromptImage]], list[Episode], str]:
    """(draw(episode, rotation), episodes, description) for the chosen data."""
    if args.data is not None:
        episodes = load_episodes(args.data / f"R2R_{args.split}.json")
        source = DrawnPrompts(MapStore(args.data / "maps"), args.form, args.size)
        return source.get, _nonempty(episodes, args.data), f"{args.data} {args.split}"
    r2r = REAL_DATA / "r2r" / "R2R_val_unseen.json"
    graphs = REAL_DATA / "mp3d_connectivity"
    if r2r.is_file() and graphs.is_dir():
        episodes = load_episodes(r2r)
        build_schematic_maps(graphs, tmp, scans=sorted({e.scan for e in episodes}))
        source = DrawnPrompts(MapStore(tmp), args.form, args.size)
        return source.get, episodes, "real R2R val_unseen on schematic maps"
    floor_map = np.zeros((600, 800, 3), np.uint8)
    floor_map[40:560, 40:760] = (180, 180, 180)
    paths = [np.cumsum(rng.normal(0, 40, (int(rng.integers(3, 8)), 2)), 0) + [400, 300] for _ in range(500)]
    waypoints: dict[int | str, list[Waypoint]] = {i: [(0, tuple(np.clip(p, 50, [750, 550]))) for p in path]
                                                  for i, path in enumerate(paths)}
    episodes = [Episode(i, "generated", [], 0.0) for i in waypoints]

    def draw(episode: Episode, rotation: int) -> list[PromptImage]:
        return draw_prompt({0: floor_map}, waypoints[episode.path_id], args.form, args.size, rotation)

    return draw, episodes, "generated 800x600 map, random paths"


def _nonempty(episodes: list, where: Path) -> list:
    if not episodes:
        raise VpnavError(f"no episodes in {where}")
    return episodes
