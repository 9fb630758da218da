"""VPN-Synth: build a whole dataset (scenes, graphs, maps, features, episodes) from procedural houses.

The output folder's layout: docs/architecture.md ("Data flow"), each file's format: docs/data-formats.md.
A scan is finished when its part file parts/{scan}.json exists (written last, atomically), so an
interrupted build resumes with the scans still missing (removing the temporary files it was writing); the
merged files are rewritten at the end.
"""

from __future__ import annotations

import functools
import hashlib
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from tqdm import tqdm

import vpnav
from vpnav.data.episodes import GroundTruth, make_splits, save_continuous_episodes, save_episodes, save_ground_truth
from vpnav.data.features import Encoder, FeatureStore, encode_scene_panoramas, get_encoder, merge_feature_parts
from vpnav.data.maps import write_all_entries
from vpnav.env.episodes_ce import convert_episodes
from vpnav.env.occupancy import build_occupancy, load_occupancy, occupancy_path
from vpnav.errors import VpnavError
from vpnav.fileio import read_json, remove_temporaries, write_json
from vpnav.render.topview import write_scene_maps
from vpnav.world.graph import load_graph, save_graph
from vpnav.world.house import STYLES, generate_house
from vpnav.world.mapframe import MapFrame
from vpnav.world.meshio import save_scene
from vpnav.world.navgraph import build_navgraph

SPLIT_FILES = ("train", "val_seen", "val_unseen", "test", "aug_in", "aug_out")
BUILD_FOLDERS = ("parts", "scenes", "connectivity", "maps", "occupancy")  # and maps/floor_{k}
MAX_HOUSE_TRIES = 8


@dataclass
class SynthConfig:
    """Everything that decides the content of a VPN-Synth build (saved in manifest.json)."""

    seed: int = 0
    train_scenes: int = 60
    val_unseen_scenes: int = 10
    test_scenes: int = 5
    aug_out_scenes: int = 10
    style: str = "mp3d"
    aug_out_style: str = "hm3d"
    view_size: int = 64
    mpp: float = 0.05
    encoder: str = "pixstats"
    encoder_weights: str | None = None
    episodes_per_scene: dict = field(default_factory=dict)
    continuous: bool = True  # also the occupancy grids and the R2R-CE episodes (VPN-CE)

    def scene_plan(self) -> list[tuple[str, str, str, int]]:
        """(scan, split group, style, house seed) for every scene of the build, in a fixed order."""
        plan = []
        groups = [("train", self.train_scenes, self.style), ("val_unseen", self.val_unseen_scenes, self.style),
                  ("test", self.test_scenes, self.style), ("aug_out", self.aug_out_scenes, self.aug_out_style)]
        for group, count, style in groups:
            for k in range(count):
                house_seed = _derive_seed(self.seed, group, k)
                plan.append((f"vs{_short(group)}{k:03d}_{house_seed % 100000:05d}", group, style, house_seed))
        return plan


def _derive_seed(seed: int, group: str, k: int) -> int:
    digest = hashlib.sha256(f"vpn-synth:{seed}:{group}:{k}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def _short(group: str) -> str:
    return {"train": "tr", "val_unseen": "vu", "test": "te", "aug_out": "ao"}[group]


@functools.lru_cache(maxsize=2)
def _encoder(name: str, weights: str | None) -> Encoder:
    """One encoder per worker process, not one per scene (a ViT's weights load once)."""
    return get_encoder(name, weights)


def _build_scene(job: tuple) -> tuple[str, float]:
    """Generate, graph, map and featurise one scan; returns (scan, seconds). Runs in a worker process."""
    out, scan, style, house_seed, cfg_dict = job
    cfg = SynthConfig(**cfg_dict)
    out = Path(out)
    start = time.perf_counter()
    last_error = None
    for attempt in range(MAX_HOUSE_TRIES):
        scene = generate_house(house_seed + 7919 * attempt, style=style, scan=scan)
        try:
            scene.graph = build_navgraph(scene, seed=house_seed)
            break
        except VpnavError as e:
            last_error = e
    else:
        raise VpnavError(f"scan {scan}: no navigable house after {MAX_HOUSE_TRIES} tries ({last_error})")
    save_scene(scene, out / "scenes")
    save_graph(scene.graph, out / "connectivity")
    if cfg.continuous:
        occupancy_path(out, scan).parent.mkdir(parents=True, exist_ok=True)
        build_occupancy(scene).save(occupancy_path(out, scan))
    frame, floors, node2pix = write_scene_maps(scene, out / "maps", mpp=cfg.mpp)
    encoder = _encoder(cfg.encoder, cfg.encoder_weights)
    encode_scene_panoramas(scene, encoder, size=cfg.view_size, out_path=out / "parts" / f"{scan}.h5")
    write_json(out / "parts" / f"{scan}.json",
               {"scan": scan, "style": style, "house_seed": house_seed, "frame": asdict(frame), "floors": floors,
                "node2pix": node2pix, "viewpoints": len(scene.graph), "faces": int(len(scene.faces))})
    return scan, time.perf_counter() - start


def build_synth(out: str | os.PathLike, cfg: SynthConfig, workers: int = 1) -> dict:
    """Build (or finish) a VPN-Synth dataset in `out`; returns the manifest."""
    _check_config(cfg)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / "manifest.json"
    cfg_dict = asdict(cfg)
    if manifest_path.exists():
        old = read_json(manifest_path, "manifest")
        # A key added since takes its default; `continuous` only adds files, so a build may gain them later.
        if _content({**asdict(SynthConfig()), **old.get("config", {})}) != _content(cfg_dict):
            raise VpnavError(f"{out} holds a build with other parameters (see {manifest_path}); use a new folder")
        for folder in (out, *(out / name for name in BUILD_FOLDERS), *(out / "maps").glob("floor_*")):
            remove_temporaries(folder)  # what an interrupted build was writing
    else:
        write_json(manifest_path, {"version": vpnav.__version__, "config": cfg_dict, "complete": False}, indent=1)
    plan = cfg.scene_plan()
    todo = [(str(out), scan, style, seed, cfg_dict) for scan, _, style, seed in plan
            if not (out / "parts" / f"{scan}.json").exists()]
    timings = _build_scenes(todo, workers)
    parts = {scan: read_json(out / "parts" / f"{scan}.json", "scene part") for scan, *_ in plan}
    write_all_entries(out / "maps", {s: (MapFrame(**p["frame"]), p["floors"], p["node2pix"]) for s, p in parts.items()})
    merge_feature_parts([out / "parts" / f"{scan}.h5" for scan, *_ in plan], out / "features.h5")
    graphs_by_group: dict[str, list] = {}
    for scan, group, _, _ in plan:
        graphs_by_group.setdefault(group, []).append(load_graph(out / "connectivity", scan))
    splits = make_splits(graphs_by_group, seed=cfg.seed, per_scene=cfg.episodes_per_scene or None)
    for name in SPLIT_FILES:
        save_episodes(out / f"R2R_{name}.json", splits.get(name, []))
    dropped = _write_continuous(out, splits, workers) if cfg.continuous else {}
    manifest = {
        "version": vpnav.__version__,
        "config": cfg_dict,
        "complete": True,
        "scenes": {group: [scan for scan, g, _, _ in plan if g == group] for group in graphs_by_group},
        "counts": {
            "episodes": {name: len(splits.get(name, [])) for name in SPLIT_FILES},
            "viewpoints": sum(p["viewpoints"] for p in parts.values()),
            "faces": sum(p["faces"] for p in parts.values()),
            "feature_dim": FeatureStore(out / "features.h5").dim,
            **({"continuous_episodes": {name: len(splits.get(name, [])) - len(dropped[name]) for name in SPLIT_FILES},
                "continuous_dropped": {name: len(dropped[name]) for name in SPLIT_FILES}} if cfg.continuous else {}),
        },
        "build_seconds_this_run": round(sum(timings), 1),
    }
    write_json(manifest_path, manifest, indent=1)
    return manifest


def _content(config: dict) -> dict:
    """The parts of a config that decide the discrete world's content."""
    return {key: value for key, value in config.items() if key != "continuous"}


def _check_config(cfg: SynthConfig) -> None:
    """Refuse a config that cannot build, before any scene is started (an encoder's weights load here)."""
    for style in (cfg.style, cfg.aug_out_style):
        if style not in STYLES:
            raise VpnavError(f"unknown style {style!r}: choose from {', '.join(STYLES)}")
    if cfg.train_scenes < 1 or cfg.val_unseen_scenes < 1:
        raise VpnavError("a build needs at least one train scene and one val-unseen scene")
    if not 8 <= cfg.view_size <= 1024:
        raise VpnavError(f"view size {cfg.view_size} px is out of range (8 to 1024)")
    get_encoder(cfg.encoder, cfg.encoder_weights)  # fail now, not in a worker, on a bad encoder or weights


def _build_scenes(jobs: list[tuple], workers: int) -> list[float]:
    """Run `_build_scene` on every job (in `workers` processes when more than one); returns their seconds."""
    timings: list[float] = []
    if jobs:
        bar = tqdm(total=len(jobs), desc="scenes", unit="scene", disable=None)
        if workers > 1:
            with mp.get_context("fork").Pool(workers) as pool:
                for _, seconds in pool.imap_unordered(_build_scene, jobs):
                    timings.append(seconds)
                    bar.update()
        else:
            for job in jobs:
                timings.append(_build_scene(job)[1])
                bar.update()
        bar.close()
    return timings


def _convert_scan(job: tuple) -> tuple[str, dict]:
    """The R2R-CE conversion of one scan's episodes of every split (runs in a worker process)."""
    out, scan, episodes_by_split = job
    graph = load_graph(Path(out) / "connectivity", scan)
    occupancy = load_occupancy(out, scan)
    return scan, {name: convert_episodes(episodes, graph, occupancy) for name, episodes in episodes_by_split.items()}


def _write_continuous(out: Path, splits: dict[str, list], workers: int) -> dict[str, dict[str, str]]:
    """R2R-CE_{split}.json.gz and {split}_gt.json.gz from the discrete splits; returns the dropped path_ids of each
    split with the reason."""
    by_scan: dict[str, dict[str, list]] = {}
    for name in SPLIT_FILES:
        for episode in splits.get(name, []):
            by_scan.setdefault(episode.scan, {}).setdefault(name, []).append(episode)
    jobs = [(str(out), scan, episodes) for scan, episodes in by_scan.items()]
    results: dict[str, dict] = {}
    bar = tqdm(total=len(jobs), desc="continuous episodes", unit="scene", disable=None)
    if workers > 1 and len(jobs) > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            for scan, converted in pool.imap_unordered(_convert_scan, jobs):
                results[scan] = converted
                bar.update()
    else:
        for job in jobs:
            scan, converted = _convert_scan(job)
            results[scan] = converted
            bar.update()
    bar.close()
    dropped: dict[str, dict[str, str]] = {}
    for name in SPLIT_FILES:
        parts = [results[scan][name] for scan in sorted(results) if name in results[scan]]
        by_id = {str(e.episode_id): e for part in parts for e in part.episodes}
        episodes = [by_id[str(e.path_id)] for e in splits.get(name, []) if str(e.path_id) in by_id]
        save_continuous_episodes(out / f"R2R-CE_{name}.json.gz", episodes)
        save_ground_truth(out / f"{name}_gt.json.gz", {
            key: GroundTruth(part.locations[key], part.actions[key]) for part in parts for key in part.locations})
        dropped[name] = {key: why for part in parts for key, why in part.dropped.items()}
    return dropped
