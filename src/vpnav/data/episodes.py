"""Episodes: R2R-schema files (R2R, PREVALENT, ScaleVLN, VPN-Synth), R2R-CE continuous episodes, and the
sampling of VPN-Synth episodes and splits from navigation graphs."""

from __future__ import annotations

import gzip
import json
import os
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vpnav.errors import LONG_VALUE, VpnavError, shorten
from vpnav.fileio import atomic_path, safe_name, write_json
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


STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
"""VLN-CE's low-level action ids."""

SCENE_PATH_TEMPLATE = "mp3d/{scan}/{scan}.glb"
"""R2R-CE's scene_id of a scan; loading takes the scan from the file name's stem."""

QUATERNION_TOLERANCE = 1e-4
"""How far a start_rotation may be from a unit quaternion of a pure yaw about +y (float32 files round)."""


@dataclass
class ContinuousEpisode:
    """An R2R-CE episode in the MP3D frame (z-up metres, floor level) with vpnav's heading convention.

    `start_position` defaults to the reference path's first point (as in every R2R-CE episode) and
    `geodesic_distance` (the start's shortest walkable distance to the goal, R2R-CE's info.geodesic_distance) to
    None, unknown."""

    episode_id: int | str
    trajectory_id: int | str
    scan: str
    reference_path: np.ndarray  # (K, 3) float, z-up metres (floor level)
    goal: np.ndarray  # (3,)
    goal_radius: float = 3.0
    instruction: str = ""
    start_position: np.ndarray = field(default_factory=lambda: np.empty(0))  # (3,); empty: reference_path[0]
    start_heading: float = 0.0
    geodesic_distance: float | None = None

    def __post_init__(self) -> None:
        self.reference_path = np.asarray(self.reference_path, dtype=np.float64).reshape(-1, 3)
        self.goal = np.asarray(self.goal, dtype=np.float64).reshape(3)
        start = np.asarray(self.start_position, dtype=np.float64)
        self.start_position = (self.reference_path[0] if start.size == 0 else start).reshape(3).copy()


@dataclass
class GroundTruth:
    """One episode's dense reference of an R2R-CE `{split}_gt.json.gz` file: the positions (MP3D frame) a shortest
    path follower passes (its start and the place after each forward step) and its VLN-CE actions."""

    locations: np.ndarray  # (N, 3) float, z-up metres
    actions: list[int] = field(default_factory=list)

    @property
    def forward_steps(self) -> int:
        """The number of MOVE_FORWARD actions (the file's `forward_steps`)."""
        return sum(1 for a in self.actions if a == MOVE_FORWARD)


def habitat_to_mp3d(points: np.ndarray) -> np.ndarray:
    """Habitat's y-up (x, y, z) -> MP3D's z-up (x, -z, y)."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


def mp3d_to_habitat(points: np.ndarray) -> np.ndarray:
    """MP3D's z-up (x, y, z) -> Habitat's y-up (x, z, -y); the inverse of habitat_to_mp3d."""
    p = np.asarray(points, dtype=np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)


def habitat_yaw(heading: float) -> float:
    """Habitat's yaw (counter-clockwise about +y, 0 facing -z) of a vpnav heading, in [0, 2 pi); also the inverse.

    Habitat's forward at yaw t is (-sin t, 0, -cos t), in MP3D (-sin t, cos t, 0), whose heading atan2(dx, dy) is
    -t: so both directions are the negation modulo 2 pi."""
    return float(np.mod(-float(heading), 2.0 * np.pi))


def heading_to_habitat_rotation(heading: float) -> list[float]:
    """The Habitat start_rotation [x, y, z, w] of a vpnav heading: the yaw quaternion [0, sin(t/2), 0, cos(t/2)]
    with t = habitat_yaw(heading). Heading 0 gives the identity."""
    half = habitat_yaw(heading) / 2.0
    return [0.0, float(np.sin(half)), 0.0, float(np.cos(half))]


def habitat_rotation_to_heading(rotation: Sequence[float]) -> float:
    """The vpnav heading in [0, 2 pi) of a Habitat rotation [x, y, z, w] (q and -q alike); a VpnavError for
    anything but 4 finite numbers making a unit quaternion of a yaw about +y."""
    q = finite_vector(rotation, 4, "start_rotation")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise VpnavError(f"start_rotation {_show(rotation)} is not a unit quaternion (norm {norm:.6g})")
    if max(abs(q[0]), abs(q[2])) > QUATERNION_TOLERANCE:
        raise VpnavError(f"start_rotation {_show(rotation)} is not a yaw about +y (x and z must be 0)")
    return habitat_yaw(2.0 * float(np.arctan2(q[1], q[3])))


def _show(value: object) -> str:
    return shorten(json.dumps(value) if isinstance(value, list | tuple | dict) else repr(value))


def finite_vector(value: object, length: int, name: str) -> np.ndarray:
    """`value` as `length` finite floats, or a VpnavError naming `name`."""
    if (not isinstance(value, list | tuple) or len(value) != length
            or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)):
        raise VpnavError(f"{name} must be a list of {length} numbers, not {_show(value)}")
    vector = np.asarray(value, dtype=np.float64)
    if not np.isfinite(vector).all():
        raise VpnavError(f"{name} {_show(value)} holds a non-finite number")
    return vector


def finite_points(value: object, name: str) -> np.ndarray:
    """`value` as a (K >= 1, 3) array of finite floats, or a VpnavError naming `name` and the bad point."""
    if not isinstance(value, list) or not value:
        raise VpnavError(f"{name} must be a non-empty list of [x, y, z] points, not {_show(value)}")
    return np.stack([finite_vector(p, 3, f"{name}[{k}]") for k, p in enumerate(value)])


def finite_number(value: object, name: str, minimum: float = -np.inf) -> float:
    """`value` as a finite float of at least `minimum`, or a VpnavError naming `name`."""
    if not isinstance(value, int | float) or isinstance(value, bool) or not np.isfinite(value) or value < minimum:
        bound = "" if minimum == -np.inf else f" >= {minimum:g}"
        raise VpnavError(f"{name} must be a finite number{bound}, not {_show(value)}")
    return float(value)


CE_REQUIRED = ("episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "goals",
               "reference_path")
"""The fields every R2R-CE episode record must have (info and instruction are optional)."""


def _parse_ce_record(record: object, where: str) -> ContinuousEpisode:
    """One R2R-CE episode record; a VpnavError `where (episode ID): FIELD ...` when malformed."""
    if not isinstance(record, dict):
        raise VpnavError(f"{where}: an episode must be a JSON object, not {_show(record)}")
    label = f"{where} (episode {shorten(record.get('episode_id'))})"
    try:
        missing = [key for key in CE_REQUIRED if key not in record]
        if missing:
            raise VpnavError(f"missing {', '.join(missing)}")
        for key in ("episode_id", "trajectory_id"):
            if not isinstance(record[key], int | str) or isinstance(record[key], bool):
                raise VpnavError(f"{key} must be an integer or a string, not {_show(record[key])}")
        if not isinstance(record["scene_id"], str):
            raise VpnavError(f"scene_id must be a string, not {_show(record['scene_id'])}")
        goals = record["goals"]
        if not isinstance(goals, list) or len(goals) != 1 or not isinstance(goals[0], dict):
            raise VpnavError(f"goals must be a list of one {{position, radius}} object, not {_show(goals)}")
        goal = habitat_to_mp3d(finite_vector(goals[0].get("position"), 3, "goals[0].position"))
        radius = finite_number(goals[0].get("radius", 3.0), "goals[0].radius", 0.0)
        info = record.get("info") or {}
        if not isinstance(info, dict):
            raise VpnavError(f"info must be an object, not {_show(info)}")
        geodesic = info.get("geodesic_distance")
        geodesic = None if geodesic is None else finite_number(geodesic, "info.geodesic_distance", 0.0)
        instruction = record.get("instruction", {})
        text = instruction.get("instruction_text", "") if isinstance(instruction, dict) else instruction
        if not isinstance(text, str):
            raise VpnavError(f"instruction.instruction_text must be a string, not {_show(text)}")
        return ContinuousEpisode(
            record["episode_id"], record["trajectory_id"], Path(record["scene_id"]).stem,
            habitat_to_mp3d(finite_points(record["reference_path"], "reference_path")), goal, radius, text,
            habitat_to_mp3d(finite_vector(record["start_position"], 3, "start_position")),
            habitat_rotation_to_heading(record["start_rotation"]), geodesic)
    except VpnavError as e:
        raise VpnavError(f"{label}: {e}") from None


def continuous_episode_record(episode: ContinuousEpisode,
                              scene_path_template: str = SCENE_PATH_TEMPLATE) -> dict[str, Any]:
    """The R2R-CE (Habitat, y-up) record of an episode; scene_id is `scene_path_template` with {scan} filled in."""
    return {
        "episode_id": episode.episode_id,
        "trajectory_id": episode.trajectory_id,
        "scene_id": scene_path_template.format(scan=episode.scan),
        "start_position": mp3d_to_habitat(episode.start_position).tolist(),
        "start_rotation": heading_to_habitat_rotation(episode.start_heading),
        "info": {} if episode.geodesic_distance is None else {"geodesic_distance": float(episode.geodesic_distance)},
        "goals": [{"position": mp3d_to_habitat(episode.goal).tolist(), "radius": float(episode.goal_radius)}],
        "reference_path": mp3d_to_habitat(episode.reference_path).tolist(),
        "instruction": {"instruction_text": episode.instruction},
    }


def save_continuous_episodes(path: str | os.PathLike, episodes: Iterable[ContinuousEpisode],
                             scene_path_template: str = SCENE_PATH_TEMPLATE) -> None:
    """Write an R2R-CE episode file `{"episodes": [...]}` (gzip when the name ends in .gz), atomically; the
    positions go to Habitat's frame and the start headings to yaw quaternions. load_continuous_episodes reads it
    back as it was written."""
    write_json_any(path, {"episodes": [continuous_episode_record(e, scene_path_template) for e in episodes]})


def load_continuous_episodes(path: str | os.PathLike) -> list[ContinuousEpisode]:
    """Read an R2R-CE (VLN-CE) episode file, converting positions to the MP3D z-up frame and start rotations to
    vpnav headings. A malformed record is a one-line VpnavError naming the file, the episode and the field; ids
    are checked as load_episodes checks them."""
    data = read_json_any(path, "R2R-CE episode file")
    if not isinstance(data, dict) or not isinstance(data.get("episodes"), list):
        raise VpnavError(f"R2R-CE episode file {path}: expected an object with an 'episodes' list")
    out = []
    for i, record in enumerate(data["episodes"]):
        where = f"R2R-CE episode file {path}, record {i}"
        episode = _parse_ce_record(record, where)
        _check_ids(where, episode.episode_id, "episode_id", episode.scan)
        out.append(episode)
    _check_unique([str(e.episode_id) for e in out], f"R2R-CE episode file {path}", "episode_id")
    return out


def save_ground_truth(path: str | os.PathLike, ground_truth: Mapping[int | str, GroundTruth]) -> None:
    """Write an R2R-CE `{split}_gt.json.gz` file `{episode_id: {locations (Habitat frame), forward_steps,
    actions}}` (gzip when the name ends in .gz), atomically."""
    write_json_any(path, {str(key): {"locations": mp3d_to_habitat(gt.locations).tolist(),
                                      "forward_steps": gt.forward_steps, "actions": [int(a) for a in gt.actions]}
                           for key, gt in ground_truth.items()})


def load_ground_truth(path: str | os.PathLike) -> dict[str, GroundTruth]:
    """Read an R2R-CE ground-truth file, keyed by episode id (as text), locations in the MP3D frame. A malformed
    entry is a one-line VpnavError naming the file, the episode and the field."""
    data = read_json_any(path, "R2R-CE ground-truth file")
    if not isinstance(data, dict):
        raise VpnavError(f"R2R-CE ground-truth file {path}: expected an object {{episode_id: {{locations, ...}}}}")
    return {str(key): _parse_ground_truth(value, f"R2R-CE ground-truth file {path} (episode {shorten(key)})")
            for key, value in data.items()}


def _parse_ground_truth(entry: object, where: str) -> GroundTruth:
    try:
        if not isinstance(entry, dict):
            raise VpnavError(f"an entry must be an object {{locations, forward_steps, actions}}, not {_show(entry)}")
        locations = habitat_to_mp3d(finite_points(entry.get("locations"), "locations"))
        actions = entry.get("actions")
        if not isinstance(actions, list) or not all(type(a) is int and STOP <= a <= TURN_RIGHT for a in actions):
            raise VpnavError(f"actions must be a list of VLN-CE action ids 0-3, not {_show(actions)}")
        gt = GroundTruth(locations, actions)
        steps = entry.get("forward_steps")
        if steps != gt.forward_steps or type(steps) is not int:
            raise VpnavError(f"forward_steps {_show(steps)} is not the {gt.forward_steps} MOVE_FORWARD actions")
        return gt
    except VpnavError as e:
        raise VpnavError(f"{where}: {e}") from None


def write_json_any(path: str | os.PathLike, obj: Any) -> None:
    """Write JSON atomically, gzip-compressed (with no name or time in the header) when `path` ends in .gz."""
    path = Path(path)
    if path.suffix != ".gz":
        write_json(path, obj)
        return
    with atomic_path(path) as tmp, open(tmp, "wb") as raw, \
            gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as packed:
        packed.write(json.dumps(obj).encode("utf-8"))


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
    records = read_json_any(path, "episode file")
    if isinstance(records, dict) and "episodes" in records:
        records = records["episodes"]
    if not isinstance(records, list):
        raise VpnavError(f"episode file {path}: expected a JSON list of R2R episodes")
    episodes = [_parse_r2r_record(r, f"episode file {path}, record {i}") for i, r in enumerate(records)]
    _check_unique([str(e.path_id) for e in episodes], f"episode file {path}", "path_id")
    return episodes


def save_episodes(path: str | os.PathLike, episodes: list[Episode]) -> None:
    """Write episodes in the R2R schema (atomically)."""
    write_json(path, [e.to_r2r() for e in episodes])


def read_json_any(path: str | os.PathLike, what: str) -> Any:
    """Read JSON, gzip-compressed when `path` ends in .gz; a missing or unreadable file is a one-line VpnavError
    naming `what`."""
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
