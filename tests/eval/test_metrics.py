"""Metric values on hand-computed cases over a small ladder graph."""

import math

import numpy as np
import pytest

from vpnav.data.episodes import Episode
from vpnav.errors import VpnavError
from vpnav.eval.metrics import (
    JUMP,
    MISSING,
    UNKNOWN_EPISODE,
    UNKNOWN_VIEWPOINT,
    WRONG_START,
    Prediction,
    average_metrics,
    dtw_distance,
    episode_metrics,
    format_problems,
    parse_predictions,
    score_predictions,
)
from vpnav.world.graph import NavGraph


def ladder_graph() -> NavGraph:
    """Two rails a0..a5 (y = 0) and b0..b5 (y = 1), 2 m between rungs: rails a_i-a_i+1, b_i-b_i+1, rungs a_i-b_i.

    Graph distances: d(a_i, a_j) = 2 |i - j| and d(a_i, b_j) = 1 + 2 |i - j|.
    """
    ids = [f"a{i}" for i in range(6)] + [f"b{i}" for i in range(6)]
    positions = [[2.0 * i, 0.0, 1.5] for i in range(6)] + [[2.0 * i, 1.0, 1.5] for i in range(6)]
    adjacency = np.zeros((12, 12), bool)
    for i in range(5):
        adjacency[i, i + 1] = adjacency[6 + i, 7 + i] = True
    for i in range(6):
        adjacency[i, 6 + i] = True
    return NavGraph("ladder", ids, positions, np.full(12, 1.5), adjacency | adjacency.T)


def metrics(reference: str, trajectory: str) -> dict[str, float]:
    return episode_metrics(ladder_graph(), reference.split(), trajectory.split())


def test_start_is_goal_and_agent_stops_at_once():
    assert metrics("a0", "a0") == {"TL": 0.0, "NE": 0.0, "SR": 100.0, "OSR": 100.0, "SPL": 100.0, "nDTW": 100.0,
                                   "SDTW": 100.0, "CLS": 100.0}


def test_start_is_goal_but_agent_wanders_and_returns():
    m = metrics("a0", "a0 a1 a0")
    assert m["TL"] == pytest.approx(4.0)
    assert (m["SR"], m["SPL"]) == (100.0, 0.0)
    # DTW aligns every trajectory viewpoint with a0: 0 + 2 + 0; a zero-length reference gives LS = 0.
    assert m["nDTW"] == pytest.approx(100 * math.exp(-2 / 3))
    assert m["CLS"] == 0.0


def test_exact_match():
    m = metrics("a0 a1 a2 a3", "a0 a1 a2 a3")
    assert m == pytest.approx({"TL": 6.0, "NE": 0.0, "SR": 100.0, "OSR": 100.0, "SPL": 100.0, "nDTW": 100.0,
                               "SDTW": 100.0, "CLS": 100.0})


def test_passing_the_goal_and_leaving_is_oracle_success_only():
    m = metrics("a0 a1 a2", "a0 a1 a2 a3 a4 a5")
    assert m["TL"] == pytest.approx(10.0)
    assert m["NE"] == pytest.approx(6.0)
    assert (m["SR"], m["OSR"], m["SPL"], m["SDTW"]) == (0.0, 100.0, 0.0, 0.0)
    # a3, a4, a5 all align with the goal a2: DTW = 2 + 4 + 6 = 12 over |ref| * 3 m = 9.
    assert m["nDTW"] == pytest.approx(100 * math.exp(-12 / 9))
    # Full coverage, EPL = 4 m against PL = 10 m: LS = 4 / (4 + 6).
    assert m["CLS"] == pytest.approx(40.0)


def test_stopping_short_within_threshold_succeeds():
    m = metrics("a0 a1 a2 a3", "a0 a1 a2")
    assert m["NE"] == pytest.approx(2.0)
    assert m["SR"] == 100.0
    assert m["SPL"] == pytest.approx(100.0)


def test_backtracking_counts_both_directions():
    m = metrics("a0 a1 a2", "a0 a1 a0 a1 a2")
    assert m["TL"] == pytest.approx(8.0)
    assert m["SR"] == 100.0
    assert m["SPL"] == pytest.approx(50.0)
    # The one step back to a0 is aligned with a1 (or a1 with a0): DTW = 2.
    assert m["nDTW"] == pytest.approx(100 * math.exp(-2 / 9))
    assert m["CLS"] == pytest.approx(50.0)


def test_shifted_path_on_the_other_rail():
    m = metrics("a0 a1 a2 a3", "a0 b0 b1 b2 b3 a3")
    assert m["TL"] == pytest.approx(8.0)
    assert m["SPL"] == pytest.approx(75.0)
    # a0-a0, b0-a0, b1-a1, b2-a2, b3-a3, a3-a3: 0 + 1 + 1 + 1 + 1 + 0 = 4 over 4 * 3 m.
    assert m["nDTW"] == pytest.approx(100 * math.exp(-4 / 12))
    assert m["SDTW"] == pytest.approx(m["nDTW"])
    coverage = (2 + 2 * math.exp(-1 / 3)) / 4
    expected = coverage * 6.0
    assert m["CLS"] == pytest.approx(100 * coverage * expected / (expected + abs(expected - 8.0)))


def test_turning_in_place_changes_nothing():
    assert metrics("a0 a1 a2 a3", "a0 a0 b0 b1 b1 b1 b2 b3 a3 a3") == metrics("a0 a1 a2 a3", "a0 b0 b1 b2 b3 a3")


def naive_dtw(cost: np.ndarray) -> float:
    table = np.full((cost.shape[0] + 1, cost.shape[1] + 1), np.inf)
    table[0, 0] = 0.0
    for i in range(1, cost.shape[0] + 1):
        for j in range(1, cost.shape[1] + 1):
            table[i, j] = cost[i - 1, j - 1] + min(table[i - 1, j], table[i, j - 1], table[i - 1, j - 1])
    return float(table[-1, -1])


def test_vectorised_dtw_matches_the_textbook_recursion():
    rng = np.random.default_rng(0)
    for _ in range(50):
        cost = rng.uniform(0, 10, size=rng.integers(1, 12, size=2))
        assert dtw_distance(cost) == pytest.approx(naive_dtw(cost))


def test_average_metrics_counts_runs():
    rows = [metrics("a0 a1 a2", "a0 a1 a2"), metrics("a0 a1 a2", "a0 a1 a2 a3 a4 a5")]
    average = average_metrics(rows)
    assert average["episodes"] == 2
    assert average["SR"] == 50.0
    assert average["TL"] == pytest.approx(7.0)
    with pytest.raises(VpnavError):
        average_metrics([])


def test_parse_predictions_accepts_both_trajectory_forms_and_labels_malformed_records():
    records = [{"instr_id": "7_0", "trajectory": [["a0", 0.0, 0.0], ["a1", 1.0, 0.0]]},
               {"path_id": 7, "trajectory": ["a0", "a1"]},
               {"instr_id": "7_1", "trajectory": []},
               {"trajectory": ["a0"]},
               "a0"]
    predictions, malformed = parse_predictions(records)
    assert [(p.instr_id, p.path_id, p.trajectory) for p in predictions] == [("7_0", None, ["a0", "a1"]),
                                                                         ("7", "7", ["a0", "a1"])]
    assert malformed == ["record 2 (7_1)", "record 3", "record 4"]
    with pytest.raises(VpnavError):
        parse_predictions({"instr_id": "7_0"})


def episodes() -> list[Episode]:
    return [Episode(1, "ladder", ["a0", "a1", "a2"], 0.0), Episode(2, "ladder", ["b0", "b1"], 0.0)]


def test_score_predictions_scores_every_instruction_of_a_path():
    predictions = [Prediction("1_0", ["a0", "a1", "a2"]), Prediction("1_1", ["a0", "a1", "a2", "a3", "a4", "a5"]),
                   Prediction("2_0", ["b0", "b1"])]
    scores = score_predictions(episodes(), predictions, {"ladder": ladder_graph()})
    assert [row["instr_id"] for row in scores.per_episode] == ["1_0", "1_1", "2_0"]
    assert scores.averages["episodes"] == 3
    assert scores.averages["SR"] == pytest.approx(200 / 3)
    assert scores.problems == {}


def test_score_predictions_names_every_offending_id():
    predictions = [Prediction("1_0", ["a0", "zz"]), Prediction("1_1", ["a0", "a2"]), Prediction("1_2", ["a1", "a2"]),
                   Prediction("9_0", ["a0"]), Prediction("1_3", ["a0", "a1", "a2"])]
    with pytest.raises(VpnavError) as error:
        score_predictions(episodes(), predictions, {"ladder": ladder_graph()})
    message = str(error.value)
    for text in ("unknown viewpoint (1): 1_0", "non-adjacent jump (1): 1_1", "wrong start (1): 1_2",
                 "unknown episode (1): 9_0", "missing prediction (1): 2"):
        assert text in message
    scores = score_predictions(episodes(), predictions, {"ladder": ladder_graph()}, allow_partial=True)
    assert scores.problems == {UNKNOWN_VIEWPOINT: ["1_0"], JUMP: ["1_1"], WRONG_START: ["1_2"],
                               UNKNOWN_EPISODE: ["9_0"], MISSING: ["2"]}
    assert [row["instr_id"] for row in scores.per_episode] == ["1_3"]


def test_an_invalid_reference_episode_is_an_error_even_when_partial():
    broken = [Episode(1, "ladder", ["a0", "a2"], 0.0)]
    with pytest.raises(VpnavError, match="not connected"):
        score_predictions(broken, [Prediction("1_0", ["a0"])], {"ladder": ladder_graph()}, allow_partial=True)


def test_format_problems_truncates_long_lists():
    line = format_problems({MISSING: [str(i) for i in range(25)]}, limit=10)
    assert line == "missing prediction (25): 0, 1, 2, 3, 4, 5, 6, 7, 8, 9 and 15 more"
