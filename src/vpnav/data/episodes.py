"""Episodes: R2R-schema files (R2R, PREVALENT, ScaleVLN, VPN-Synth), R2R-CE continuous episodes, and the
sampling of VPN-Synth episodes and splits from navigation graphs."""

from __future__ import annotations

import gzip
import json
import os
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vpnav.errors import LONG_VALUE, VpnavError, shorten
from vpnav.fileio import safe_name
from vpnav.world.graph import GraphSource, NavGraph


@dataclass
class Episode:
    """One navigation episode (discrete: a viewpoint path in an MP3D-schema graph).

    In VPN one R2R path is one episode; its id is the R2R `path_id`.
    """

    path_id: int | str
    scan: str
    path: list[str]
    heading: float
    distance: float | None = None
    instructions: list[str] = field(default_factory=list)

    def to_r2r(self) -> dict:
        """The R2R-schema record of this episode."""
        record = {"scan": self.scan, "path_id": self.path_id, "path": list(self.path),
                  "heading": float(self.heading), "instructions": list(self.instructions)}
        if self.distance is not None:
            record["distance"] = round(float(self.distance), 2)
        return record


@dataclass
class ContinuousEpisode:
    """An R2R-CE episode in the MP3D frame (z-up): a reference path of metric points on the floor."""

    episode_id: int | str
    trajectory_id: int | str
    scan: str
    reference_path: np.ndarray  # (K, 3) float, z-up metres (floor level)
    goal: np.ndarray  # (3,)
    goal_radius: float = 3.0
    instruction: str = ""


def habitat_to_mp3d(points: np.ndarray) -> np.ndarray:
    """Habitat's y-up (x, y, z) -> MP3D's z-up (x, -z, y)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


def _parse_r2r_record(record: dict, where: str) -> Episode:
    try:
        path = record["path"]
        if not isinstance(path, list) or not all(isinstance(v, str) for v in path):
            raise ValueError("path must be a list of viewpoint ids")
        pid = record.get("path_id", record.get("instr_id"))
        if pid is None:
            raise KeyError("path_id")
        instr = record.get("instructions", [])
        if isinstance(instr, str):
            instr = [instr]
        episode = Episode(pid, str(record["scan"]), path, float(record.get("heading", 0.0)),
                          None if record.get("distance") is None else float(record["distance"]), list(instr))
    except (KeyError, TypeError, ValueError) as e:
        raise VpnavError(f"{where}: malformed episode record ({shorten(e, LONG_VALUE)})") from None
    _check_ids(where, episode.path_id, "path_id", episode.scan)
    return episode


def _check_ids(where: str, episode_id: int | str, id_name: str, scan: str) -> None:
    """An episode's id and scan become file names (prompts, pictures, graphs, maps): refuse ones that cannot."""
    try:
        safe_name(episode_id, id_name)
    except VpnavError as e:
        raise VpnavError(f"{where}: {e}") from None
    try:
        safe_name(scan, "scan")
    except VpnavError as e:
        raise VpnavError(f"{where} (episode {episode_id}): {e}") from None


def _check_unique(ids: list[str], where: str, id_name: str) -> None:
    """Refuse a file where two episodes share an id: predictions, prompts and pictures are keyed by it."""
    first: dict[str, int] = {}
    for i, key in enumerate(ids):
        if key in first:
            repeats = len(ids) - len(set(ids))
            more = f" ({repeats - 1} more repeated)" if repeats > 1 else ""
            raise VpnavError(f"{where}: {id_name} {shorten(key)} is in records {first[key]} and {i}{more}; "
                             "every episode needs its own id")
        first[key] = i


def load_episodes(path: str | os.PathLike) -> list[Episode]:
    """Read an R2R-schema episode file (.json or .json.gz): R2R, PREVALENT, ScaleVLN or VPN-Synth.

    A malformed record, an id or scan that cannot name a file (see vpnav.fileio.safe_name) and a path_id used
    twice are one-line VpnavErrors naming the record."""
    records = _read_json_any(path, "episode file")
    if isinstance(records, dict) and "episodes" in records:
        records = records["episodes"]
    if not isinstance(records, list):
        raise VpnavError(f"episode file {path}: expected a JSON list of R2R episodes")
    episodes = [_parse_r2r_record(r, f"episode file {path}, record {i}") for i, r in enumerate(records)]
    _check_unique([str(e.path_id) for e in episodes], f"episode file {path}", "path_id")
    return episodes


def save_episodes(path: str | os.PathLike, episodes: list[Episode]) -> None:
    """Write episodes in the R2R schema (atomically)."""
    from vpnav.fileio import write_json

    write_json(path, [e.to_r2r() for e in episodes])


def load_continuous_episodes(path: str | os.PathLike) -> list[ContinuousEpisode]:
    """Read an R2R-CE (VLN-CE) episode file, converting positions to the MP3D z-up frame; ids are checked as
    load_episodes checks them."""
    data = _read_json_any(path, "R2R-CE episode file")
    if not isinstance(data, dict) or "episodes" not in data:
        raise VpnavError(f"R2R-CE episode file {path}: expected an object with an 'episodes' list")
    out = []
    for i, e in enumerate(data["episodes"]):
        try:
            scan = Path(e["scene_id"]).stem
            ref = habitat_to_mp3d(np.asarray(e["reference_path"], dtype=np.float64))
            goal = e["goals"][0]
            instr = e.get("instruction", {})
            text = instr.get("instruction_text", "") if isinstance(instr, dict) else str(instr)
            out.append(ContinuousEpisode(e["episode_id"], e.get("trajectory_id", e["episode_id"]), scan, ref,
                                         habitat_to_mp3d(np.asarray(goal["position"])),
                                         float(goal.get("radius", 3.0)), text))
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise VpnavError(f"R2R-CE episode file {path}, episode {i}: malformed ({shorten(err, LONG_VALUE)})"
                             ) from None
        _check_ids(f"R2R-CE episode file {path}, episode {i}", out[-1].episode_id, "episode_id", scan)
    _check_unique([str(e.episode_id) for e in out], f"R2R-CE episode file {path}", "episode_id")
    return out


def _read_json_any(path: str | os.PathLike, what: str) -> Any:
    path = Path(path)
    if not path.is_file():
        raise VpnavError(f"{what} not found: {path}")
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
        raise VpnavError(f"{what} {path} cannot be read as JSON: {e}") from None


# --- sampling VPN-Synth episodes -------------------------------------------------------------------

SPLITS = ("train", "val_seen", "val_unseen", "test", "aug_in", "aug_out")
"""Every episode split, in the order their path_id blocks are laid out."""

DEFAULT_EPISODES_PER_SCENE = {"train": 40, "val_seen": 8, "val_unseen": 40, "test": 40, "aug_in": 120, "aug_out": 60}
"""Episodes sampled per scene for each split (a scene gives fewer when it has too few valid start/goal pairs)."""

SPLIT_SCENES = {"train": "train", "val_seen": "train", "aug_in": "train",
                "val_unseen": "val_unseen", "test": "test", "aug_out": "aug_out"}
"""The scene group each split samples from: val_seen and aug_in reuse the train scenes, as R2R and PREVALENT do."""

PATH_ID_BLOCK = 1_000_000
"""Split k of SPLITS numbers its episodes from k * PATH_ID_BLOCK, so path_ids are unique across splits."""


def hop_counts(graph: NavGraph, max_hops: int | None = None) -> np.ndarray:
    """(N, N) number of edges on the shortest path `graph.shortest_path(i, j)` follows; -1 where unreachable.

    Walks the predecessor matrix level by level (one vectorised gather per level). With `max_hops`, paths of
    more edges are left at -1.
    """
    pred = graph.predecessors
    n = len(graph)
    hops = np.full((n, n), -1, dtype=np.int64)
    hops[np.arange(n), np.arange(n)] = 0
    has_parent = pred >= 0
    parent = np.where(has_parent, pred, 0)
    for level in range(1, (n if max_hops is None else max_hops) + 1):
        reached = has_parent & (hops < 0) & (np.take_along_axis(hops, parent, axis=1) == level - 1)
        if not reached.any():
            break
        hops[reached] = level
    return hops


def sample_pairs(graph: NavGraph, count: int, rng: np.random.Generator, min_len: int = 4, max_len: int = 7,
                 min_dist: float = 5.0, max_dist: float = 20.0) -> np.ndarray:
    """Up to `count` random (start, goal) index pairs whose shortest path has min_len..max_len viewpoints and
    min_dist..max_dist metres, as a (K, 2) array in random order.

    No two pairs share the same two endpoints, in either direction, so the first rows and any later rows of
    one draw are disjoint sets. Fewer than `count` rows come back when the graph has too few valid pairs.
    """
    dist = graph.distances
    hops = hop_counts(graph, max_len - 1)
    inc = graph.included
    valid = (inc[:, None] & inc[None, :] & (hops >= min_len - 1) & (hops <= max_len - 1)
             & (dist >= min_dist) & (dist <= max_dist))
    starts, goals = np.nonzero(valid)
    order = rng.permutation(len(starts))
    starts, goals = starts[order], goals[order]
    endpoints = np.minimum(starts, goals) * len(graph) + np.maximum(starts, goals)
    _, first = np.unique(endpoints, return_index=True)
    keep = np.sort(first)[:count]
    return np.stack([starts[keep], goals[keep]], axis=1)


def episodes_from_pairs(graph: NavGraph, pairs: np.ndarray, rng: np.random.Generator,
                        first_path_id: int = 0) -> list[Episode]:
    """One episode per (start, goal) row: the shortest path, its length (rounded to cm as R2R), a random start
    heading in [0, 2 pi) and consecutive path_ids from `first_path_id`. Instructions stay empty."""
    headings = rng.uniform(0.0, 2.0 * np.pi, size=len(pairs))
    episodes = []
    for k, (start, goal) in enumerate(pairs):
        path = [graph.ids[i] for i in graph.shortest_path(int(start), int(goal))]
        episodes.append(Episode(first_path_id + k, graph.scan, path, float(headings[k]),
                                round(float(graph.distances[start, goal]), 2)))
    return episodes


def sample_episodes(graph: NavGraph, count: int, rng: np.random.Generator, min_len: int = 4, max_len: int = 7,
                    min_dist: float = 5.0, max_dist: float = 20.0, first_path_id: int = 0) -> list[Episode]:
    """Up to `count` episodes along shortest paths between random included viewpoints of `graph`.

    Each path has min_len..max_len viewpoints and min_dist..max_dist metres; no two episodes share their two
    endpoints. A graph with fewer valid pairs gives fewer episodes (the caller reports the shortfall).
    """
    pairs = sample_pairs(graph, count, rng, min_len, max_len, min_dist, max_dist)
    return episodes_from_pairs(graph, pairs, rng, first_path_id)


def scene_rng(seed: int, group: str, scan: str) -> np.random.Generator:
    """The generator of one scene within one scene group: independent of the other scenes in the build."""
    return np.random.default_rng([seed, zlib.crc32(group.encode()), zlib.crc32(scan.encode())])


def make_splits(graphs_by_group: Mapping[str, Iterable[NavGraph]], seed: int,
                per_scene: Mapping[str, int] | None = None, min_len: int = 4, max_len: int = 7,
                min_dist: float = 5.0, max_dist: float = 20.0) -> dict[str, list[Episode]]:
    """Episodes of every split in SPLITS, sampled per scene as R2R splits its data.

    `graphs_by_group` maps a scene group ("train", "val_unseen", "test", "aug_out"; a missing group gives empty
    splits) to its graphs. Each split samples from the group in SPLIT_SCENES: train, val_seen and aug_in share
    the train scenes and take disjoint start/goal pairs of one draw per scene (train first, so a small scene
    shortens aug_in before train). `per_scene` overrides DEFAULT_EPISODES_PER_SCENE; the path limits are those
    of sample_pairs. Deterministic by `seed`; each scene's episodes
    depend only on the seed, its group and its scan name. path_ids of split k start at k * PATH_ID_BLOCK.
    """
    counts = {**DEFAULT_EPISODES_PER_SCENE, **(per_scene or {})}
    unknown = set(counts) - set(SPLITS)
    if unknown:
        raise VpnavError(f"unknown split(s) {sorted(unknown)}; the splits are {', '.join(SPLITS)}")
    unknown = set(graphs_by_group) - set(SPLIT_SCENES.values())
    if unknown:
        raise VpnavError(f"unknown scene group(s) {sorted(unknown)}; expected {sorted(set(SPLIT_SCENES.values()))}")
    splits: dict[str, list[Episode]] = {name: [] for name in SPLITS}
    for group, graphs in graphs_by_group.items():
        group_splits = [name for name in SPLITS if SPLIT_SCENES[name] == group]
        for graph in tqdm(list(graphs), desc=f"episodes ({group} scenes)", disable=None):
            rng = scene_rng(seed, group, graph.scan)
            total = sum(counts[name] for name in group_splits)
            pairs = sample_pairs(graph, total, rng, min_len, max_len, min_dist, max_dist)
            begin = 0
            for name in group_splits:
                chunk = pairs[begin:begin + counts[name]]
                begin += len(chunk)
                first_id = SPLITS.index(name) * PATH_ID_BLOCK + len(splits[name])
                splits[name] += episodes_from_pairs(graph, chunk, rng, first_id)
    for name, episodes in splits.items():
        if len(episodes) > PATH_ID_BLOCK:
            raise VpnavError(f"split {name} has {len(episodes)} episodes, more than its {PATH_ID_BLOCK} path_ids")
    return splits


# --- validation ----------------------------------------------------------------------------------------

def validate_episodes(episodes: Iterable[Episode], graphs: GraphSource) -> list[str]:
    """Problems of episodes against their graphs, one line each: unknown scan, empty path, a viewpoint not in
    the scan, consecutive viewpoints that are not connected. `graphs` may be a GraphStore. Empty when valid."""
    problems = []
    for episode in episodes:
        where = f"episode {shorten(episode.path_id)} (scan {shorten(episode.scan)})"
        try:
            graph = graphs[episode.scan]
        except KeyError:
            problems.append(f"{where}: unknown scan")
            continue
        except VpnavError as e:
            problems.append(f"{where}: {e}")
            continue
        if not episode.path:
            problems.append(f"{where}: empty path")
            continue
        unknown = [v for v in episode.path if v not in graph.index]
        if unknown:
            listed = shorten(", ".join(dict.fromkeys(unknown)), LONG_VALUE)
            problems.append(f"{where}: viewpoint(s) not in the scan: {listed}")
            continue
        idx = np.array([graph.index[v] for v in episode.path])
        a, b = idx[:-1], idx[1:]
        broken = np.flatnonzero((a != b) & ~graph.edge_mask[a, b])
        if len(broken):
            jumps = ", ".join(f"{graph.ids[a[k]]} -> {graph.ids[b[k]]}" for k in broken)
            problems.append(f"{where}: consecutive viewpoints not connected: {shorten(jumps, LONG_VALUE)}")
    return problems
