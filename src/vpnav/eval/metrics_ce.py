"""The continuous-setting metrics (TL, NE, SR, OSR, SPL, nDTW, SDTW, collisions) as VLN-CE and ETPNav compute them,
and the scoring of VLN-CE trajectory files.

A run is the agent's positions (MP3D frame, floor level), one per low-level step from its start, and whether it
ended by STOP. Distances to the goal are geodesic; each episode's comes in as a callable, `geodesic_to_goal(points
(N, 3)) -> (N,)` metres with inf where the goal cannot be reached, so this module needs no simulator. As VLN-CE
records them, a position equal to the one before (a turn) is dropped. NE is the final position's distance; SR:
stopped with NE < THRESHOLD (3 m); OSR: some position within THRESHOLD; TL: summed Euclidean distance between
consecutive positions; SPL = SR * d0 / max(d0, TL), d0 the start's geodesic distance (the episode's
info.geodesic_distance when it has one); nDTW = exp(-DTW / (THRESHOLD * len(ground truth))) against the dense
ground-truth locations with Euclidean point distances (exact DTW, where VLN-CE uses fastdtw's approximation);
SDTW = SR * nDTW; collisions: the steps flagged `collision`. SR, OSR, SPL, nDTW and SDTW in percent.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vpnav.data.episodes import (
    ContinuousEpisode,
    GroundTruth,
    finite_number,
    finite_vector,
    habitat_to_mp3d,
    habitat_yaw,
    mp3d_to_habitat,
)
from vpnav.env.occupancy import Occupancy, load_occupancy
from vpnav.errors import LONG_VALUE, VpnavError, shorten
from vpnav.eval.metrics import (
    DUPLICATE,
    MALFORMED,
    MISSING,
    THRESHOLD,
    UNKNOWN_EPISODE,
    WRONG_START,
    Scores,
    average_metrics,
    dtw_distance,
    settle_problems,
)
from vpnav.fileio import read_json, write_json

CE_METRICS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW")
COLLISIONS = "collisions"
"""The per-episode count of steps with a collision; a column only when the predictions flag collisions."""

START_TOLERANCE = 0.5
"""How far (metres) a trajectory's first position may be from its episode's start_position."""

FLOOR_CHANGE = 1.0
"""Metres a reference path rises or falls from its lowest to its highest point when it crosses floors."""

EMPTY = "empty trajectory"
OFF_MAP = "final position off the walkable area"
CE_PROBLEM_KINDS = (MALFORMED, EMPTY, DUPLICATE, UNKNOWN_EPISODE, WRONG_START, OFF_MAP, MISSING)
"""Every way a continuous predictions file can fail; each problem names its episode."""

GeodesicToGoal = Callable[[np.ndarray], np.ndarray]
"""Geodesic metres from each of (N, 3) MP3D-frame points to one episode's goal, (N,); inf where unreachable."""


def collapse_repeated_positions(positions: np.ndarray) -> np.ndarray:
    """The (T, 3) positions without a row equal to the one before it."""
    points = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0:
        return points
    return points[np.concatenate([[True], np.any(points[1:] != points[:-1], axis=1)])]


def trajectory_length(positions: np.ndarray) -> float:
    """Summed Euclidean distance between consecutive positions (T, 3)."""
    points = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def continuous_episode_metrics(positions: np.ndarray, stopped: bool, gt_locations: np.ndarray,
                               geodesic_to_goal: GeodesicToGoal, start_distance: float | None = None,
                               collisions: Sequence[bool] | np.ndarray | None = None,
                               threshold: float = THRESHOLD) -> dict[str, float]:
    """All metrics of one run: `positions` (T, 3) from the start, whether it `stopped`, the dense ground truth
    (G, 3), the episode's geodesic distance to the goal, d0 (`start_distance`, else the first position's geodesic
    distance) and the per-step collision flags (a COLLISIONS entry when given)."""
    points = collapse_repeated_positions(positions)
    reference = np.asarray(gt_locations, dtype=np.float64).reshape(-1, 3)
    if len(points) == 0 or len(reference) == 0:
        raise VpnavError("a run and its ground truth need at least one position each")
    to_goal = np.asarray(geodesic_to_goal(points), dtype=np.float64).reshape(len(points))
    optimal = float(to_goal[0]) if start_distance is None else float(start_distance)
    error = float(to_goal[-1])
    success = float(stopped and error < threshold)
    travelled = trajectory_length(points)
    longest = max(travelled, optimal)
    spl = success * optimal / longest if longest > 0 else success
    cost = np.linalg.norm(points[:, None, :] - reference[None, :, :], axis=-1)
    ndtw = float(np.exp(-dtw_distance(cost) / (len(reference) * threshold)))
    metrics = {
        "TL": travelled,
        "NE": error,
        "SR": 100.0 * success,
        "OSR": 100.0 * float(np.any(to_goal < threshold)),
        "SPL": 100.0 * spl,
        "nDTW": 100.0 * ndtw,
        "SDTW": 100.0 * success * ndtw,
    }
    if collisions is not None:
        metrics[COLLISIONS] = float(np.count_nonzero(np.asarray(collisions, dtype=bool)))
    return metrics


# --- the predictions file (VLN-CE's trajectory format) ----------------------------------------------------------

@dataclass
class ContinuousPrediction:
    """One episode's predicted run in vpnav's frame and heading convention."""

    episode_id: str
    positions: np.ndarray  # (T, 3) MP3D frame, floor level
    headings: np.ndarray  # (T,)
    stopped: bool  # the last step called STOP
    collisions: np.ndarray | None = None  # (T,) bool; None when the file flags none


@dataclass
class ContinuousPredictions:
    """A parsed predictions file: the well-formed runs, the problems of the others (kind -> labels) and every
    episode id the file names (so a malformed run is not also reported missing)."""

    runs: list[ContinuousPrediction]
    problems: dict[str, list[str]] = field(default_factory=dict)
    named: list[str] = field(default_factory=list)


class _JsonObject(dict):
    """A JSON object that remembers the keys it was given more than once."""

    repeated: list[str]


def _json_object(pairs: list[tuple[str, Any]]) -> _JsonObject:
    obj = _JsonObject(pairs)
    obj.repeated = [key for key, count in Counter(key for key, _ in pairs).items() if count > 1]
    return obj


class _MalformedRunError(Exception):
    """Why one run of a predictions file cannot be read (internal to the parser)."""


def load_ce_predictions(path: str | os.PathLike) -> ContinuousPredictions:
    """Read a VLN-CE trajectory file `{episode_id: [{"position": [x, y, z] (Habitat frame), "heading": Habitat yaw,
    "stop": bool, "collision": bool (optional)}, ...]}`; see parse_ce_predictions."""
    return parse_ce_predictions(read_json(path, "prediction file", object_pairs_hook=_json_object),
                                f"predictions {path}")


def parse_ce_predictions(data: object, where: str = "predictions") -> ContinuousPredictions:
    """The runs of a VLN-CE trajectory object (positions to the MP3D frame, yaws to vpnav headings). A malformed
    run (a step that is not {position: 3 finite numbers, heading: a finite number, stop: bool, collision: bool},
    STOP before the last step), an empty one and an episode id given twice become problems naming the episode;
    anything but an object is a VpnavError."""
    if not isinstance(data, dict):
        raise VpnavError(f"{where}: expected a JSON object {{episode_id: [{{position, heading, stop}}, ...]}}")
    repeated = set(getattr(data, "repeated", ()))
    problems: dict[str, list[str]] = {MALFORMED: [], EMPTY: [], DUPLICATE: sorted(repeated)}
    runs = []
    for key, steps in data.items():
        if key in repeated:
            continue
        if isinstance(steps, list) and not steps:
            problems[EMPTY].append(key)
            continue
        try:
            runs.append(_parse_run(key, steps))
        except _MalformedRunError as e:
            problems[MALFORMED].append(f"{shorten(key)} ({e})")
    return ContinuousPredictions(runs, {kind: labels for kind, labels in problems.items() if labels},
                                 [str(key) for key in data])


def _parse_run(episode_id: str, steps: object) -> ContinuousPrediction:
    if not isinstance(steps, list):
        raise _MalformedRunError("not a list of steps")
    positions, headings, flags = [], [], []
    stopped = False
    for k, step in enumerate(steps):
        if not isinstance(step, dict) or getattr(step, "repeated", None):
            raise _MalformedRunError(f"step {k}: not an object {{position, heading, stop}} with each key once")
        if stopped:
            raise _MalformedRunError(f"step {k}: after the step that called stop")
        try:
            positions.append(finite_vector(step.get("position"), 3, "position"))
            headings.append(habitat_yaw(finite_number(step.get("heading"), "heading")))
        except VpnavError as e:
            raise _MalformedRunError(f"step {k}: {shorten(e, LONG_VALUE)}") from None
        stop = step.get("stop")
        if not isinstance(stop, bool):
            raise _MalformedRunError(f"step {k}: stop must be true or false")
        stopped = stop
        collision = step.get("collision")
        if collision is not None and not isinstance(collision, bool):
            raise _MalformedRunError(f"step {k}: collision must be true or false")
        flags.append(collision)
    collisions = None if all(c is None for c in flags) else np.array([bool(c) for c in flags])
    return ContinuousPrediction(str(episode_id), habitat_to_mp3d(np.stack(positions)), np.array(headings), stopped,
                                collisions)


def ce_predictions_record(runs: Iterable[ContinuousPrediction]) -> dict[str, list[dict[str, Any]]]:
    """The VLN-CE trajectory object of runs (Habitat frame and yaws; `stop` true on a stopped run's last step)."""
    record = {}
    for run in runs:
        steps = []
        last = len(run.positions) - 1
        for k, (position, heading) in enumerate(zip(mp3d_to_habitat(run.positions), run.headings, strict=True)):
            step: dict[str, Any] = {"position": position.tolist(), "heading": habitat_yaw(float(heading)),
                                    "stop": bool(run.stopped and k == last)}
            if run.collisions is not None:
                step["collision"] = bool(run.collisions[k])
            steps.append(step)
        record[str(run.episode_id)] = steps
    return record


def save_ce_predictions(path: str | os.PathLike, runs: Iterable[ContinuousPrediction]) -> None:
    """Write runs as a VLN-CE trajectory file (atomically); load_ce_predictions reads them back."""
    write_json(path, ce_predictions_record(runs))


# --- scoring ----------------------------------------------------------------------------------------------------

def score_ce_predictions(episodes: Iterable[ContinuousEpisode], ground_truth: Mapping[str, GroundTruth],
                         predictions: ContinuousPredictions,
                         geodesics: Callable[[ContinuousEpisode], GeodesicToGoal], threshold: float = THRESHOLD,
                         allow_partial: bool = False, start_tolerance: float = START_TOLERANCE) -> Scores:
    """Score every run against its episode: `ground_truth` by episode id (load_ground_truth), `geodesics(episode)`
    the episode's distance to its goal (called once per scored episode).

    A run for an unknown episode, one whose first position is more than `start_tolerance` from the episode's
    start, one that ends where the goal cannot be reached, an episode with no run, and the file's own problems
    (malformed, empty, duplicate): without `allow_partial`, a VpnavError naming every one; with it, the valid runs
    are scored and the problems come back in `Scores.problems`. A scored episode without ground truth or whose goal
    cannot be reached from its start is always a VpnavError. Collisions are a column when any run flags them.
    """
    by_id = {str(e.episode_id): e for e in episodes}
    problems: dict[str, list[str]] = {kind: list(predictions.problems.get(kind, ())) for kind in CE_PROBLEM_KINDS}
    runs = []
    for run in predictions.runs:
        episode = by_id.get(run.episode_id)
        if episode is None:
            problems[UNKNOWN_EPISODE].append(run.episode_id)
            continue
        offset = float(np.linalg.norm(run.positions[0] - episode.start_position))
        if offset > start_tolerance:
            problems[WRONG_START].append(f"{shorten(run.episode_id)} ({offset:.2f} m from the start)")
            continue
        runs.append((run, episode))
    named = set(predictions.named)
    problems[MISSING] = [key for key in by_id if key not in named]
    without = [run.episode_id for run, _ in runs if run.episode_id not in ground_truth]
    if without:
        raise VpnavError(f"the ground-truth file has no locations for episode(s) {shorten(', '.join(without))}")

    flagged = any(run.collisions is not None for run in predictions.runs)
    rows = []
    for run, episode in runs:
        to_goal = geodesics(episode)
        optimal = episode.geodesic_distance
        if optimal is None:
            optimal = float(np.asarray(to_goal(episode.start_position[None]), dtype=np.float64).reshape(1)[0])
        if not np.isfinite(optimal):
            raise VpnavError(f"episode {shorten(run.episode_id)} (scan {episode.scan}): the goal cannot be reached "
                             "from the start")
        collisions = run.collisions if run.collisions is not None or not flagged else np.zeros(len(run.positions))
        metrics = continuous_episode_metrics(run.positions, run.stopped, ground_truth[run.episode_id].locations,
                                             to_goal, optimal, collisions, threshold)
        if not np.isfinite(metrics["NE"]):
            problems[OFF_MAP].append(run.episode_id)
            continue
        rows.append({"episode_id": episode.episode_id, "scan": episode.scan, **metrics})
    found = settle_problems(problems, rows, allow_partial)
    return Scores(rows, average_metrics(rows, CE_METRICS + ((COLLISIONS,) if flagged else ())), found)


def occupancy_geodesics(data_dir: str | os.PathLike) -> Callable[[ContinuousEpisode], GeodesicToGoal]:
    """Each episode's geodesic distance to its goal on its scene's occupancy grid in `data_dir` (one grid per scan,
    loaded when first needed)."""
    grids: dict[str, Occupancy] = {}

    def to_goal(episode: ContinuousEpisode) -> GeodesicToGoal:
        if episode.scan not in grids:
            grids[episode.scan] = load_occupancy(data_dir, episode.scan)
        return grids[episode.scan].distance_field(episode.goal)

    return to_goal


def crosses_floors(episode: ContinuousEpisode) -> bool:
    """Whether the episode's reference path goes from one floor to another (FLOOR_CHANGE)."""
    return bool(np.ptp(episode.reference_path[:, 2]) > FLOOR_CHANGE)


def averages_by_floors(episodes: Iterable[ContinuousEpisode], per_episode: Sequence[Mapping[str, Any]],
                       keys: Sequence[str] = ("SR", "SPL")) -> dict[str, dict[str, float]]:
    """The means of ``keys`` over the scored episodes (``Scores.per_episode``) whose route crosses floors
    ("across floors") and over the others ("one floor"), each with its "episodes"; a group without any is left
    out."""
    across = {str(e.episode_id): crosses_floors(e) for e in episodes}
    groups: dict[str, list[Mapping[str, Any]]] = {"across floors": [], "one floor": []}
    for row in per_episode:
        groups["across floors" if across[str(row["episode_id"])] else "one floor"].append(row)
    return {name: {"episodes": float(len(rows)), **{k: float(np.mean([r[k] for r in rows])) for k in keys}}
            for name, rows in groups.items() if rows}
