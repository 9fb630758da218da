"""`vpnav prompts build|show|schematic`: visual prompt datasets, a picture of one episode's prompts, schematic maps.

Data locations default to a VPN-Synth folder DIR (DIR/maps, DIR/connectivity, DIR/R2R_{split}.json); the
options --maps, --node2pix, --connectivity and --episodes point at real LED maps, a node2pix file, MP3D graphs
and R2R / PREVALENT / ScaleVLN (or, with --continuous, R2R-CE) episode files instead. When the maps folder does
not exist but the graphs do, schematic maps of the graphs are built there first.

`prompts build` draws every episode in memory and writes the images of those that succeed into a temporary
folder, renamed onto DIR/prompts/[ce_]{form}_{size}/{split} at the end. Every failing episode is reported, one
line each; then nothing is written and the exit status is 1, unless --skip-bad writes the others (the failures
are listed under "skipped" in index.json) and exits 0. The output folder may be new, empty or an earlier build
(its index.json and the images it lists, nothing else); any other folder or a file is refused.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from vpnav.cli.args import existing_dir, existing_file, positive_float, positive_int
from vpnav.data.episodes import ContinuousEpisode, Episode, load_continuous_episodes, load_episodes
from vpnav.data.maps import MapStore
from vpnav.data.prompts import (
    DEFAULT_FORM,
    DEFAULT_SIZE,
    FORMS,
    INDEX_FILE,
    ROTATIONS,
    DrawnPrompts,
    PrecomputedPrompts,
    PromptImage,
    episode_key,
    parse_noise,
    prompt_dir,
)
from vpnav.data.schematic import DEFAULT_MPP, build_schematic_maps
from vpnav.errors import VpnavError, shorten
from vpnav.fileio import atomic_path, check_output_path, replace_dir, safe_name, staging_dir, write_json


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("prompts", help="visual prompts: build a split, show an episode, schematic maps")
    commands = parser.add_subparsers(dest="prompts_command", metavar="COMMAND", required=True)

    build = commands.add_parser("build", help="draw and write the prompts of a split with an index")
    _add_data_arguments(build)
    build.add_argument("--out", type=Path, help="output folder (default DIR/prompts/[ce_]{form}_{size}/{split})")
    build.add_argument("--skip-bad", action="store_true",
                       help="write the episodes that succeed and exit 0 even if some fail (they are listed)")
    build.set_defaults(func=run_build)

    show = commands.add_parser("show", help="a picture of one episode's prompt images side by side")
    _add_data_arguments(show)
    show.add_argument("--episode", required=True, help="episode id (R2R path_id, or R2R-CE episode_id)")
    show.add_argument("--out", type=Path, required=True, help="PNG file to write")
    show.add_argument("--rotation", type=int, choices=ROTATIONS, default=0, help="degrees counter-clockwise")
    show.add_argument("--noise", help='noise spec, e.g. "salt-pepper:0.2", "drop-first", "jitter:2.0"')
    show.add_argument("--seed", type=int, default=0, help="seed of the noise")
    show.set_defaults(func=run_show)

    schematic = commands.add_parser("schematic", help="schematic floor maps from MP3D graphs alone (LED layout)")
    schematic.add_argument("--connectivity", type=existing_dir, required=True, help="folder of *_connectivity.json")
    schematic.add_argument("--out", type=Path, required=True, help="map folder to write (LED layout)")
    schematic.add_argument("--mpp", type=positive_float, default=DEFAULT_MPP, help="metres per pixel (default 0.05)")
    schematic.add_argument("--scans", help="comma-separated scans (default: all in --connectivity)")
    schematic.set_defaults(func=run_schematic)


def _add_data_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="dataset folder (VPN-Synth layout)")
    parser.add_argument("--split", required=True, help="split name, e.g. train or val_unseen")
    parser.add_argument("--form", choices=FORMS, default=DEFAULT_FORM, help="prompt form a-e (default e)")
    parser.add_argument("--size", type=positive_int, default=DEFAULT_SIZE, help="image side in px (default 224)")
    parser.add_argument("--maps", type=Path, help="LED-layout map folder (default DIR/maps)")
    parser.add_argument("--node2pix", type=existing_file, help="node2pix file (default MAPS/allScans_Node2pix.json)")
    parser.add_argument("--connectivity", type=Path, help="MP3D graphs for schematic maps (default DIR/connectivity)")
    parser.add_argument("--episodes", type=existing_file, help="episode file (default DIR/R2R_{split}.json)")
    parser.add_argument("--continuous", action="store_true", help="R2R-CE episodes (reference paths of points)")


def _open(args: argparse.Namespace) -> tuple[Sequence[Episode | ContinuousEpisode], DrawnPrompts]:
    """The split's episodes and an on-the-fly prompt source over its maps."""
    maps = args.maps or args.data / "maps"
    if not maps.is_dir():
        graphs = args.connectivity or args.data / "connectivity"
        if not graphs.is_dir():
            raise VpnavError(f"map folder not found: {maps} (and no connectivity folder {graphs} to draw schematic "
                             "maps from)")
        print(f"no maps in {maps}: building schematic maps from {graphs}", file=sys.stderr)
        build_schematic_maps(graphs, maps)
    if args.episodes:
        episodes_path = args.episodes
    else:
        episodes_path = args.data / (f"R2R-CE_{args.split}.json.gz" if args.continuous else f"R2R_{args.split}.json")
    episodes = load_continuous_episodes(episodes_path) if args.continuous else load_episodes(episodes_path)
    return episodes, DrawnPrompts(MapStore(maps, args.node2pix), args.form, args.size)


def run_build(args: argparse.Namespace) -> int:
    out = args.out or prompt_dir(args.data, args.split, args.form, args.size, args.continuous)
    check_replaceable(out)
    episodes, source = _open(args)
    index: dict[str, list[dict]] = {}
    failures: dict[str, str] = {}
    with staging_dir(out) as staging:
        for episode in tqdm(episodes, desc=f"prompts {args.split}", unit="episode", disable=None):
            key = episode_key(episode)
            try:
                prompts = source.get(episode)
            except VpnavError as e:
                failures[key] = str(e)
                continue
            name = safe_name(key, "episode id")
            index[key] = [_write_png(staging / f"{name}_{i}.png", p) for i, p in enumerate(prompts)]
        for message in failures.values():
            print(message, file=sys.stderr)
        if failures and not args.skip_bad:
            print(f"{len(failures)} of {len(episodes)} episodes failed; nothing written (--skip-bad writes the others)",
                  file=sys.stderr)
            return 1
        write_json(staging / INDEX_FILE, {"form": args.form, "size": args.size, "split": args.split,
                                          "continuous": args.continuous, "episodes": index, "skipped": failures})
        replace_dir(staging, out)
    images = sum(len(v) for v in index.values())
    skipped = f", skipped {len(failures)}" if failures else ""
    print(f"wrote {len(index)} episodes ({images} images) to {out}{skipped}")
    return 0


def check_replaceable(out: Path) -> None:
    """Refuse an output folder `prompts build` may not replace: a file, or a folder holding anything besides an
    earlier build (its index.json and the images that index lists)."""
    check_output_path(out, folder=True, what="output folder")
    if not out.is_dir():
        return
    present = {p.name for p in out.iterdir()}
    if not present:
        return
    try:
        built = PrecomputedPrompts(out)
        owned = {INDEX_FILE} | {item["file"] for items in built.episodes.values() for item in items}
    except (VpnavError, KeyError, TypeError, AttributeError):
        owned = set()
    others = sorted(present - owned)
    if others:
        more = f" and {len(others) - 1} more" if len(others) > 1 else ""
        raise VpnavError(f"output folder {out} holds {shorten(others[0])!r}{more}, not written by `vpnav prompts "
                         "build`: choose a new or empty folder")


def _write_png(path: Path, prompt: PromptImage) -> dict:
    if not cv2.imwrite(str(path), cv2.cvtColor(prompt.image, cv2.COLOR_RGB2BGR)):
        raise VpnavError(f"cannot write prompt image {path}")
    return {"file": path.name, "floor": prompt.floor}


def run_show(args: argparse.Namespace) -> int:
    check_output_path(args.out, folder=False, what="output file")
    episodes, source = _open(args)
    matches = [e for e in episodes if episode_key(e) == args.episode]
    if not matches:
        raise VpnavError(f"episode {shorten(args.episode)} is not in split {args.split}")
    prompts = source.get(matches[0], args.rotation, parse_noise(args.noise), np.random.default_rng(args.seed))
    sheet = contact_sheet(prompts)
    with atomic_path(args.out) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
            raise VpnavError(f"cannot write {args.out}")
    print(f"wrote {args.out}: episode {args.episode}, floors {[p.floor for p in prompts]}")
    return 0


def contact_sheet(prompts: list[PromptImage], header: int = 26, gap: int = 8) -> np.ndarray:
    """The images side by side on white, each under a caption "#order  floor k"."""
    size = prompts[0].image.shape[0]
    sheet = np.full((header + size + gap, len(prompts) * (size + gap) + gap, 3), 255, np.uint8)
    for i, p in enumerate(prompts):
        x = gap + i * (size + gap)
        sheet[header: header + size, x: x + size] = p.image
        cv2.putText(sheet, f"#{i + 1}  floor {p.floor}", (x + 2, header - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return sheet


def run_schematic(args: argparse.Namespace) -> int:
    check_output_path(args.out, folder=True, what="map folder")
    scans = [s for s in args.scans.split(",") if s] if args.scans else None
    done = build_schematic_maps(args.connectivity, args.out, args.mpp, scans)
    print(f"wrote schematic maps of {len(done)} scans to {args.out}")
    return 0
