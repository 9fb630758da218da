"""R2R-standard navigation metrics (TL, NE, SR, OSR, SPL, nDTW, SDTW, CLS) and the scoring of prediction files.

Distances are shortest-path metres in the scan's navigation graph, success within THRESHOLD (3 m); SR, OSR,
SPL, nDTW, SDTW and CLS are in percent, TL and NE in metres. A viewpoint repeated consecutively counts as one
visit, so turning never changes a metric. Each prediction (R2R submission format) is one scored run, and the
averages weigh every prediction equally. The definitions: docs/architecture.md, "Metrics".
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vpnav.data.episodes import Episode, validate_episodes
from vpnav.errors import VpnavError, shorten
from vpnav.world.graph import GraphSource, NavGraph

PER_EPISODE_FILE = "metrics_per_episode.json"  # an evaluation's every episode's metrics (`vpnav eval` OUT)

THRESHOLD = 3.0
METRICS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")

MALFORMED = "malformed prediction"
DUPLICATE = "duplicate prediction"
UNKNOWN_EPISODE = "unknown episode"
UNKNOWN_VIEWPOINT = "unknown viewpoint"
WRONG_START = "wrong start"
JUMP = "non-adjacent jump"
MISSING = "missing prediction"
PROBLEM_KINDS = (MALFORMED, DUPLICATE, UNKNOWN_EPISODE, UNKNOWN_VIEWPOINT, WRONG_START, JUMP, MISSING)
"""Every way a prediction file can fail; each problem names its prediction (or, for MISSING, its episode)."""


def collapse_repeats(path: np.ndarray) -> np.ndarray:
    """The path without consecutive repeats of a viewpoint index."""
    path = np.asarray(path)
    if len(path) == 0:
        return path
    return path[np.concatenate([[True], path[1:] != path[:-1]])]


def dtw_distance(cost: np.ndarray) -> float:
    """Dynamic-time-warping distance of a (P, R) local cost matrix (steps right, down and diagonal).

    One vectorised pass per row: with b_j = min(D[i-1, j], D[i-1, j-1]) and C the running sum of row i's costs,
    D[i, j] = min_k<=j (b_k + c_k + ... + c_j) = C_j + min_k<=j (b_k - C_{k-1}).
    """
    cost = np.asarray(cost, dtype=np.float64)
    previous = np.concatenate([[0.0], np.full(cost.shape[1], np.inf)])
    for row in cost:
        best_above = np.minimum(previous[1:], previous[:-1])
        running = np.cumsum(row)
        before = running - row
        previous = np.concatenate([[np.inf], running + np.minimum.accumulate(best_above - before)])
    return float(previous[-1])


def path_length(distances: np.ndarray, path: np.ndarray) -> float:
    """Summed graph distance between consecutive viewpoint indices."""
    return float(distances[path[:-1], path[1:]].sum())


def episode_metrics(graph: NavGraph, reference: Sequence[str], trajectory: Sequence[str],
                    threshold: float = THRESHOLD) -> dict[str, float]:
    """All metrics of one predicted trajectory against one reference path (both viewpoint ids of `graph`)."""
    if not reference or not trajectory:
        raise VpnavError("a reference path and a trajectory need at least one viewpoint each")
    ref = np.array([graph.idx(v) for v in reference])
    pred = collapse_repeats(np.array([graph.idx(v) for v in trajectory]))
    d = graph.distances
    goal = ref[-1]
    travelled = path_length(d, pred)
    error = float(d[pred[-1], goal])
    success = float(error < threshold)
    optimal = float(d[ref[0], goal])
    longest = max(travelled, optimal)
    spl = success * optimal / longest if longest > 0 else success
    cost = d[np.ix_(pred, ref)]
    ndtw = float(np.exp(-dtw_distance(cost) / (len(ref) * threshold)))
    coverage = float(np.exp(-cost.min(axis=0) / threshold).mean())
    expected = coverage * path_length(d, ref)
    denominator = expected + abs(expected - travelled)
    length_score = expected / denominator if denominator > 0 else 1.0
    return {
        "TL": travelled,
        "NE": error,
        "SR": 100.0 * success,
        "OSR": 100.0 * float(d[pred, goal].min() < threshold),
        "SPL": 100.0 * spl,
        "nDTW": 100.0 * ndtw,
        "SDTW": 100.0 * success * ndtw,
        "CLS": 100.0 * coverage * length_score,
    }


def average_metrics(per_episode: Sequence[Mapping[str, object]], keys: Sequence[str] = METRICS) -> dict[str, float]:
    """Mean of every metric in `keys` over the scored runs, plus `episodes`, their count."""
    if not per_episode:
        raise VpnavError("no scored predictions to average")
    means = {key: float(np.mean([row[key] for row in per_episode])) for key in keys}
    return {**means, "episodes": len(per_episode)}


def reading_averages(per_episode: Sequence[Mapping[str, Any]]) -> dict[str, float]:
    """Of an evaluation whose rows carry a route reading (route_read, route_moves_right, route_moves: the
    evaluator's RouteReadingScores): route_read, the percentage of routes read wholly right; route_moves_read, of
    moves; SR_read and SR_misread, SR on either part (NaN when it is empty); with the undrawn-start rule
    (start_undrawn, start_called), start_called_right, the percentage of episodes whose start it called right.
    Empty for rows without a reading."""
    if not per_episode or "route_read" not in per_episode[0]:
        return {}
    read = [float(row["SR"]) for row in per_episode if float(row["route_read"]) > 0]
    misread = [float(row["SR"]) for row in per_episode if float(row["route_read"]) == 0]
    moves = sum(int(row["route_moves"]) for row in per_episode)
    right = sum(int(row["route_moves_right"]) for row in per_episode)
    averages = {"route_read": 100.0 * len(read) / len(per_episode), "route_moves_read": 100.0 * right / max(moves, 1),
                "SR_read": float(np.mean(read)) if read else math.nan,
                "SR_misread": float(np.mean(misread)) if misread else math.nan}
    if "start_called" in per_episode[0]:
        called_right = [bool(row["start_called"]) == bool(row["start_undrawn"]) for row in per_episode]
        averages["start_called_right"] = 100.0 * sum(called_right) / len(per_episode)
    return averages


@dataclass
class Prediction:
    """One predicted trajectory: `instr_id` names it, `path_id` (when the record gave one) its episode."""

    instr_id: str
    trajectory: list[str]
    path_id: str | None = None


def parse_predictions(records: object, where: str = "predictions") -> tuple[list[Prediction], list[str]]:
    """Predictions from R2R-submission records, and the labels of the malformed records ("record 3", ...)."""
    if not isinstance(records, list):
        raise VpnavError(f"{where}: expected a JSON list of {{'instr_id', 'trajectory'}} records")
    predictions, malformed = [], []
    for i, record in enumerate(records):
        prediction = _parse_prediction(record)
        if prediction is None:
            label = record.get("instr_id", record.get("path_id")) if isinstance(record, dict) else None
            malformed.append(f"record {i}" if label is None else f"record {i} ({shorten(label)})")
        else:
            predictions.append(prediction)
    return predictions, malformed


def _parse_prediction(record: object) -> Prediction | None:
    if not isinstance(record, dict) or not isinstance(record.get("trajectory"), list) or not record["trajectory"]:
        return None
    path_id = record.get("path_id")
    instr_id = record.get("instr_id", path_id)
    if instr_id is None:
        return None
    trajectory = []
    for step in record["trajectory"]:
        viewpoint = step[0] if isinstance(step, list | tuple) and step else step
        if not isinstance(viewpoint, str):
            return None
        trajectory.append(viewpoint)
    return Prediction(str(instr_id), trajectory, None if path_id is None else str(path_id))


@dataclass
class Scores:
    """The result of scoring a prediction set: per-run metrics, their averages, and what was left out."""

    per_episode: list[dict]
    averages: dict[str, float]
    problems: dict[str, list[str]] = field(default_factory=dict)


def score_predictions(episodes: Iterable[Episode], predictions: Iterable[Prediction], graphs: GraphSource,
                      threshold: float = THRESHOLD, allow_partial: bool = False,
                      malformed: Sequence[str] = ()) -> Scores:
    """Score every prediction against its episode's reference path.

    A prediction for an unknown episode, a duplicate instr_id, a viewpoint not in the scan, a trajectory that does
    not begin at the episode's start, a move between viewpoints without an edge, an episode with no prediction,
    and the `malformed` records given: without `allow_partial`, a VpnavError naming every offending id; with it,
    the valid predictions are scored and the problems come back in `Scores.problems` (kind -> ids). Only the
    graphs of predicted episodes are read from `graphs` (a GraphStore loads them on demand).
    """
    by_id = {str(e.path_id): e for e in episodes}
    problems: dict[str, list[str]] = {kind: [] for kind in PROBLEM_KINDS}
    problems[MALFORMED] += list(malformed)
    seen_instr: set[str] = set()
    predicted: set[str] = set()
    runs: list[tuple[Prediction, Episode]] = []
    for prediction in predictions:
        if prediction.instr_id in seen_instr:
            problems[DUPLICATE].append(prediction.instr_id)
            continue
        seen_instr.add(prediction.instr_id)
        episode_id = _episode_id(prediction, by_id)
        if episode_id is None:
            problems[UNKNOWN_EPISODE].append(prediction.instr_id)
            continue
        predicted.add(episode_id)
        runs.append((prediction, by_id[episode_id]))
    problems[MISSING] = [pid for pid in by_id if pid not in predicted]

    reference_problems = validate_episodes({id(e): e for _, e in runs}.values(), graphs)
    if reference_problems:
        more = f" and {len(reference_problems) - 3} more" if len(reference_problems) > 3 else ""
        raise VpnavError(f"invalid reference episodes: {'; '.join(reference_problems[:3])}{more}")

    rows = []
    for prediction, episode in runs:
        graph = graphs[episode.scan]
        kind = trajectory_problem(graph, episode, prediction.trajectory)
        if kind is not None:
            problems[kind].append(prediction.instr_id)
            continue
        metrics = episode_metrics(graph, episode.path, prediction.trajectory, threshold)
        rows.append({"instr_id": prediction.instr_id, "path_id": episode.path_id, "scan": episode.scan, **metrics})

    found = settle_problems(problems, rows, allow_partial)
    return Scores(rows, average_metrics(rows), found)


def settle_problems(problems: Mapping[str, Sequence[str]], rows: Sequence[object],
                    allow_partial: bool) -> dict[str, list[str]]:
    """The problem kinds that have ids; a VpnavError naming them unless `allow_partial`, and one when no
    prediction could be scored (`rows` empty)."""
    found = {kind: list(ids) for kind, ids in problems.items() if ids}
    if found and not allow_partial:
        raise VpnavError(f"{format_problems(found)} (score only the valid predictions with --allow-partial)")
    if not rows:
        raise VpnavError(f"no valid prediction to score; {format_problems(found)}")
    return found


def _episode_id(prediction: Prediction, by_id: Mapping[str, Episode]) -> str | None:
    if prediction.path_id is not None:
        candidate = prediction.path_id
    elif prediction.instr_id in by_id:
        candidate = prediction.instr_id
    else:
        candidate = prediction.instr_id.rsplit("_", 1)[0]
    return candidate if candidate in by_id else None


def trajectory_problem(graph: NavGraph, episode: Episode, trajectory: Sequence[str]) -> str | None:
    """The kind of the first problem of a trajectory (UNKNOWN_VIEWPOINT, WRONG_START, JUMP), None when valid."""
    if any(v not in graph.index for v in trajectory):
        return UNKNOWN_VIEWPOINT
    if trajectory[0] != episode.path[0]:
        return WRONG_START
    idx = np.array([graph.index[v] for v in trajectory])
    a, b = idx[:-1], idx[1:]
    if np.any((a != b) & ~graph.edge_mask[a, b]):
        return JUMP
    return None


def format_problems(problems: Mapping[str, Sequence[str]], limit: int = 10) -> str:
    """One line: each problem kind with its count and up to `limit` ids ("and N more" for the rest)."""
    parts = []
    for kind, ids in problems.items():
        more = f" and {len(ids) - limit} more" if len(ids) > limit else ""
        shown = ", ".join(shorten(i) for i in ids[:limit]) + more
        parts.append(f"{kind} ({len(ids)}): {shown}")
    return "; ".join(parts)
