"""Episodes: R2R-schema files (R2R, PREVALENT, ScaleVLN, VPN-Synth) and R2R-CE continuous episodes."""

from __future__ import annotations

import gzip
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vpnav.errors import VpnavError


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
        return Episode(pid, str(record["scan"]), path, float(record.get("heading", 0.0)),
                       None if record.get("distance") is None else float(record["distance"]), list(instr))
    except (KeyError, TypeError, ValueError) as e:
        raise VpnavError(f"{where}: malformed episode record ({e})") from None


def load_episodes(path: str | os.PathLike) -> list[Episode]:
    """Read an R2R-schema episode file (.json or .json.gz): R2R, PREVALENT, ScaleVLN or VPN-Synth."""
    records = _read_json_any(path, "episode file")
    if isinstance(records, dict) and "episodes" in records:
        records = records["episodes"]
    if not isinstance(records, list):
        raise VpnavError(f"episode file {path}: expected a JSON list of R2R episodes")
    return [_parse_r2r_record(r, f"episode file {path}, record {i}") for i, r in enumerate(records)]


def save_episodes(path: str | os.PathLike, episodes: list[Episode]) -> None:
    """Write episodes in the R2R schema (atomically)."""
    from vpnav.fileio import write_json

    write_json(path, [e.to_r2r() for e in episodes])


def load_continuous_episodes(path: str | os.PathLike) -> list[ContinuousEpisode]:
    """Read an R2R-CE (VLN-CE) episode file, converting positions to the MP3D z-up frame."""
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
            raise VpnavError(f"R2R-CE episode file {path}, episode {i}: malformed ({err})") from None
    return out


def _read_json_any(path: str | os.PathLike, what: str):
    path = Path(path)
    if not path.is_file():
        raise VpnavError(f"{what} not found: {path}")
    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt") as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError, OSError) as e:
        raise VpnavError(f"{what} {path} cannot be read as JSON: {e}") from None
