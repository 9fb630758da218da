"""The continuous metrics on hand-computed runs, VLN-CE trajectory files (parsing, writing, refusals) and the scoring
of a predictions file, with a Euclidean stand-in for the geodesic distance."""

import json
import re

import numpy as np
import pytest

from vpnav.data.episodes import ContinuousEpisode, GroundTruth, mp3d_to_habitat
from vpnav.errors import VpnavError
from vpnav.eval.metrics import DUPLICATE, MALFORMED, MISSING, UNKNOWN_EPISODE, WRONG_START
from vpnav.eval.metrics_ce import (
    COLLISIONS,
    EMPTY,
    OFF_MAP,
    ContinuousPrediction,
    ContinuousPredictions,
    averages_by_floors,
    collapse_repeated_positions,
    continuous_episode_metrics,
    crosses_floors,
    load_ce_predictions,
    parse_ce_predictions,
    save_ce_predictions,
    score_ce_predictions,
)
from vpnav.eval.runner_ce import floors_note


def euclidean_to(goal) -> object:
    goal = np.asarray(goal, dtype=np.float64)
    return lambda points: np.linalg.norm(np.asarray(points) - goal, axis=1)


def line(start, end, step: float = 0.25) -> np.ndarray:
    """Points from start to end every `step` metres (both ends included)."""
    start, end = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    count = int(round(np.linalg.norm(end - start) / step))
    return start + np.linspace(0.0, 1.0, count + 1)[:, None] * (end - start)


def metrics_of(positions, goal, gt=None, stopped=True, **kwargs) -> dict:
    gt = positions if gt is None else gt
    return continuous_episode_metrics(np.asarray(positions, dtype=np.float64), stopped, np.asarray(gt),
                                      euclidean_to(goal), **kwargs)


def test_a_straight_run_to_the_goal_is_perfect():
    path = line([0, 0, 0], [10, 0, 0])
    m = metrics_of(path, [10, 0, 0])
    assert m == {"TL": pytest.approx(10.0), "NE": 0.0, "SR": 100.0, "OSR": 100.0, "SPL": pytest.approx(100.0),
                 "nDTW": 100.0, "SDTW": 100.0}


def test_without_stop_there_is_no_success():
    m = metrics_of(line([0, 0, 0], [10, 0, 0]), [10, 0, 0], stopped=False)
    assert (m["SR"], m["OSR"], m["SPL"], m["SDTW"], m["nDTW"]) == (0.0, 100.0, 0.0, 0.0, 100.0)


def test_an_l_path_is_longer_than_the_straight_distance():
    path = np.concatenate([line([0, 0, 0], [4, 0, 0], 1.0), line([4, 0, 0], [4, 3, 0], 1.0)[1:]])
    m = metrics_of(path, [4, 3, 0], gt=line([0, 0, 0], [4, 3, 0], 1.0))
    assert m["TL"] == pytest.approx(7.0)
    assert m["NE"] == 0.0 and m["SR"] == 100.0
    assert m["SPL"] == pytest.approx(100 * 5 / 7)  # d0 = 5 (the Euclidean stand-in) over TL = 7


def test_passing_near_the_goal_then_leaving_is_oracle_success_only():
    m = metrics_of(line([0, 0, 0], [10, 0, 0]), [5, 2, 0])
    assert m["OSR"] == 100.0  # at (5, 0, 0), 2 m from the goal
    assert m["SR"] == 0.0 and m["SPL"] == 0.0 and m["SDTW"] == 0.0
    assert m["NE"] == pytest.approx(np.hypot(5, 2))
    assert metrics_of(line([0, 0, 0], [10, 0, 0]), [5, 3.5, 0])["OSR"] == 0.0


def test_spl_weighs_a_detour_by_d0_over_tl():
    out_and_back = np.concatenate([line([0, 0, 0], [6, 0, 0]), line([6, 0, 0], [4, 0, 0])[1:]])
    m = metrics_of(out_and_back, [4, 0, 0], gt=line([0, 0, 0], [4, 0, 0]))
    assert m["TL"] == pytest.approx(8.0)
    assert m["SPL"] == pytest.approx(50.0)
    given = metrics_of(out_and_back, [4, 0, 0], start_distance=6.0)  # the episode's geodesic_distance wins
    assert given["SPL"] == pytest.approx(75.0)
    assert metrics_of(out_and_back, [4, 0, 0], start_distance=10.0)["SPL"] == pytest.approx(100.0)


def test_a_run_that_never_moves_from_a_start_inside_the_goal():
    m = metrics_of(np.zeros((3, 3)), [1, 0, 0], gt=[[0, 0, 0]])
    assert (m["TL"], m["SR"], m["SPL"], m["nDTW"]) == (0.0, 100.0, 100.0, 100.0)


@pytest.mark.parametrize("offset", [0.1, 0.5, 2.0])
def test_ndtw_of_an_offset_copy_is_exp_of_minus_the_offset_over_3(offset):
    gt = line([0, 0, 0], [6, 0, 0])
    shifted = gt + [0.0, offset, 0.0]  # every match costs at least the offset; the diagonal costs exactly it
    m = metrics_of(shifted, [6, 0, 0], gt=gt)
    assert m["nDTW"] == pytest.approx(100 * np.exp(-offset / 3.0), rel=1e-12)
    assert m["SDTW"] == pytest.approx(m["nDTW"])


def test_ndtw_matches_the_dtw_recursion_on_small_runs():
    rng = np.random.default_rng(1)
    for _ in range(5):
        run, gt = rng.normal(size=(5, 3)), rng.normal(size=(4, 3))
        cost = np.linalg.norm(run[:, None] - gt[None], axis=-1)
        table = np.full((6, 5), np.inf)
        table[0, 0] = 0.0
        for i in range(1, 6):
            for j in range(1, 5):
                table[i, j] = cost[i - 1, j - 1] + min(table[i - 1, j], table[i, j - 1], table[i - 1, j - 1])
        m = metrics_of(run, gt[-1], gt=gt)
        assert m["nDTW"] == pytest.approx(100 * np.exp(-table[5, 4] / (3.0 * 4)))


def test_turning_in_place_changes_no_metric():
    path = line([0, 0, 0], [4, 0, 0])
    with_turns = np.repeat(path, [3 if k % 4 == 0 else 1 for k in range(len(path))], axis=0)
    assert len(collapse_repeated_positions(with_turns)) == len(path)
    beside = path + [0.0, 0.5, 0.0]  # a repeated position would pay its distance to the ground truth again
    assert metrics_of(with_turns, [4, 0, 0], gt=beside) == metrics_of(path, [4, 0, 0], gt=beside)


def test_distances_to_the_goal_come_from_the_geodesic_given():
    path = line([0, 0, 0], [2, 0, 0])
    around_a_wall = lambda points: 5.0 + np.linalg.norm(np.asarray(points) - [2, 0, 0], axis=1)  # noqa: E731
    m = continuous_episode_metrics(path, True, path, around_a_wall)
    assert m["NE"] == 5.0 and m["SR"] == 0.0 and m["OSR"] == 0.0
    m = continuous_episode_metrics(path, True, path, lambda p: np.full(len(p), np.inf))
    assert m["NE"] == np.inf and m["OSR"] == 0.0


def test_collisions_count_the_flagged_steps():
    path = line([0, 0, 0], [1, 0, 0])
    m = metrics_of(path, [1, 0, 0], collisions=[False, True, True, False, True])
    assert m[COLLISIONS] == 3.0
    assert COLLISIONS not in metrics_of(path, [1, 0, 0])


# --- predictions files -----------------------------------------------------------------------------------------

def step(position, heading: float = 0.0, stop: bool = False, **extra) -> dict:
    return {"position": mp3d_to_habitat(np.asarray(position, dtype=np.float64)).tolist(), "heading": heading,
            "stop": stop, **extra}


def run_steps(path: np.ndarray, stop: bool = True, **extra) -> list[dict]:
    return [step(p, stop=stop and k == len(path) - 1, **extra) for k, p in enumerate(path)]


def test_predictions_written_and_read_back(tmp_path):
    runs = [ContinuousPrediction("3", line([0, 0, 0.1], [1, 0, 0.1]), np.linspace(0, 6, 5), True),
            ContinuousPrediction("4", line([1, 1, 0], [1, 2, 0]), np.full(5, 0.5), False,
                                 np.array([False, True, False, False, True]))]
    path = tmp_path / "preds.json"
    save_ce_predictions(path, runs)
    raw = json.loads(path.read_text())
    assert raw["3"][0] == {"position": [0.0, 0.1, -0.0], "heading": 0.0, "stop": False}
    assert [s["stop"] for s in raw["3"]] == [False] * 4 + [True] and not any(s["stop"] for s in raw["4"])
    assert raw["3"][1]["heading"] == pytest.approx(2 * np.pi - 1.5)  # Habitat's yaw turns the other way
    assert [s["collision"] for s in raw["4"]] == [False, True, False, False, True]
    loaded = load_ce_predictions(path)
    assert loaded.problems == {} and loaded.named == ["3", "4"]
    for got, want in zip(loaded.runs, runs, strict=True):
        assert (got.episode_id, got.stopped) == (want.episode_id, want.stopped)
        np.testing.assert_array_equal(got.positions, want.positions)
        np.testing.assert_allclose(got.headings, want.headings % (2 * np.pi), atol=1e-12)
    assert loaded.runs[0].collisions is None
    np.testing.assert_array_equal(loaded.runs[1].collisions, runs[1].collisions)


@pytest.mark.parametrize(("steps", "reason"), [
    ([{"position": [0, 0], "heading": 0.0, "stop": True}], r"step 0: position must be a list of 3 numbers"),
    ([{"position": [0, float("nan"), 0], "heading": 0.0, "stop": True}], "step 0: position .* non-finite"),
    ([{"position": [0, 0, 0], "stop": True}], "step 0: heading must be a finite number, not None"),
    ([{"position": [0, 0, 0], "heading": "north", "stop": True}], "step 0: heading must be a finite number"),
    ([{"position": [0, 0, 0], "heading": 0.0}], "step 0: stop must be true or false"),
    ([{"position": [0, 0, 0], "heading": 0.0, "stop": 1}], "step 0: stop must be true or false"),
    ([{"position": [0, 0, 0], "heading": 0.0, "stop": False, "collision": "yes"}], "step 0: collision must be"),
    ([{"position": [0, 0, 0], "heading": 0.0, "stop": True}, {"position": [0, 0, 0], "heading": 0.0,
                                                               "stop": True}], "step 1: after the step that called"),
    ([[0, 0, 0]], r"step 0: not an object \{position, heading, stop\}"),
    ({"position": [0, 0, 0]}, "not a list of steps"),
])
def test_a_malformed_run_is_a_problem_naming_the_episode_and_the_step(tmp_path, steps, reason):
    path = tmp_path / "preds.json"
    path.write_text(json.dumps({"1": run_steps(line([0, 0, 0], [1, 0, 0])), "2": steps}))
    parsed = load_ce_predictions(path)
    assert [r.episode_id for r in parsed.runs] == ["1"]
    assert list(parsed.problems) == [MALFORMED]
    assert len(parsed.problems[MALFORMED]) == 1
    assert parsed.problems[MALFORMED][0].startswith("2 (")
    assert re.search(reason, parsed.problems[MALFORMED][0])
    assert parsed.named == ["1", "2"]


def test_duplicate_empty_and_repeated_keys(tmp_path):
    good = json.dumps(run_steps(line([0, 0, 0], [1, 0, 0])))
    path = tmp_path / "preds.json"
    repeated_key = '[{"position": [0, 0, 0], "position": [1, 0, 0], "heading": 0, "stop": true}]'
    path.write_text(f'{{"1": {good}, "2": [], "1": {good}, "3": {repeated_key}}}')
    parsed = load_ce_predictions(path)
    assert parsed.runs == []
    assert parsed.problems == {DUPLICATE: ["1"], EMPTY: ["2"], MALFORMED: ["3 (step 0: not an object {position, "
                                                                          "heading, stop} with each key once)"]}
    with pytest.raises(VpnavError, match=r"preds.json: expected a JSON object \{episode_id: "):
        path.write_text("[]")
        load_ce_predictions(path)
    with pytest.raises(VpnavError, match="not valid JSON"):
        path.write_text("{")
        load_ce_predictions(path)


# --- scoring ----------------------------------------------------------------------------------------------------

def corridor_episodes() -> tuple[list[ContinuousEpisode], dict[str, GroundTruth]]:
    """Episode 1: 0 -> 8 m along x; episode 2: from (0, 4) to (4, 4), its geodesic_distance unknown."""
    one = line([0, 0, 0], [8, 0, 0])
    two = line([0, 4, 0], [4, 4, 0])
    episodes = [ContinuousEpisode(1, 11, "scan", one[[0, 16, 32]], one[-1], geodesic_distance=8.0),
                ContinuousEpisode(2, 12, "scan", two[[0, 16]], two[-1])]
    return episodes, {"1": GroundTruth(one, [1] * 32 + [0]), "2": GroundTruth(two, [1] * 16 + [0])}


def geodesics(episode: ContinuousEpisode):
    return euclidean_to(episode.goal)


def predictions(runs: dict) -> ContinuousPredictions:
    return parse_ce_predictions(json.loads(json.dumps(runs)))


def test_scoring_perfect_and_short_runs():
    episodes, truth = corridor_episodes()
    runs = {"1": run_steps(line([0, 0, 0], [8, 0, 0])), "2": run_steps(line([0, 4, 0], [0.5, 4, 0]))}
    scores = score_ce_predictions(episodes, truth, predictions(runs), geodesics)
    first, second = scores.per_episode
    assert first["episode_id"] == 1 and first["scan"] == "scan"
    assert (first["SR"], first["SPL"], first["nDTW"], first["NE"]) == (100.0, pytest.approx(100.0), 100.0, 0.0)
    assert second["NE"] == pytest.approx(3.5) and second["SR"] == 0.0 and second["OSR"] == 0.0
    assert scores.averages["episodes"] == 2
    assert scores.averages["SR"] == 50.0
    assert COLLISIONS not in scores.averages and scores.problems == {}


def test_the_episodes_geodesic_distance_is_d0():
    episodes, truth = corridor_episodes()
    episodes[0].geodesic_distance = 4.0  # shorter than the 8 m walked: SPL = 4 / 8
    runs = {"1": run_steps(line([0, 0, 0], [8, 0, 0])), "2": run_steps(line([0, 4, 0], [4, 4, 0]))}
    rows = score_ce_predictions(episodes, truth, predictions(runs), geodesics).per_episode
    assert rows[0]["SPL"] == pytest.approx(50.0)
    assert rows[1]["SPL"] == pytest.approx(100.0)  # computed from the start: 4 m


BAD_RUNS = {
    "1": run_steps(line([1, 0, 0], [8, 0, 0])),  # starts 1 m from the episode's start
    "2": run_steps(line([0, 4, 0], [4, 4, 0])),  # valid
    "9": run_steps(line([0, 0, 0], [1, 0, 0])),  # unknown episode
    "4": [],  # empty
}


def with_third_episode():
    episodes, truth = corridor_episodes()
    path = line([0, 8, 0], [2, 8, 0])
    episodes.append(ContinuousEpisode(3, 13, "scan", path, path[-1]))
    truth["3"] = GroundTruth(path, [1] * 8 + [0])
    return episodes, truth


def test_bad_runs_fail_naming_each_episode():
    episodes, truth = with_third_episode()
    with pytest.raises(VpnavError) as error:
        score_ce_predictions(episodes, truth, predictions(BAD_RUNS), geodesics)
    message = str(error.value)
    assert "\n" not in message
    for text in ("empty trajectory (1): 4", "unknown episode (1): 9", "wrong start (1): 1 (1.00 m from the start)",
                 "missing prediction (1): 3", "--allow-partial"):
        assert text in message


def test_allow_partial_scores_the_valid_runs_and_reports_the_rest():
    episodes, truth = with_third_episode()
    scores = score_ce_predictions(episodes, truth, predictions(BAD_RUNS), geodesics, allow_partial=True)
    assert [row["episode_id"] for row in scores.per_episode] == [2]
    assert scores.problems == {EMPTY: ["4"], UNKNOWN_EPISODE: ["9"], WRONG_START: ["1 (1.00 m from the start)"],
                               MISSING: ["3"]}
    assert scores.averages["SR"] == 100.0


def test_a_start_within_half_a_metre_is_accepted():
    episodes, truth = corridor_episodes()
    runs = {"1": run_steps(line([0, 0.45, 0], [8, 0, 0])), "2": run_steps(line([0, 4, 0], [4, 4, 0]))}
    assert len(score_ce_predictions(episodes, truth, predictions(runs), geodesics).per_episode) == 2


def test_a_run_ending_off_the_walkable_area():
    episodes, truth = corridor_episodes()
    runs = {"1": run_steps(line([0, 0, 0], [9, 0, 0])), "2": run_steps(line([0, 4, 0], [4, 4, 0]))}
    walkable = lambda episode: lambda p: np.where(np.asarray(p)[:, 0] > 8.5, np.inf,  # noqa: E731
                                                  np.linalg.norm(np.asarray(p) - episode.goal, axis=1))
    with pytest.raises(VpnavError, match=r"final position off the walkable area \(1\): 1 "):
        score_ce_predictions(episodes, truth, predictions(runs), walkable)
    scores = score_ce_predictions(episodes, truth, predictions(runs), walkable, allow_partial=True)
    assert scores.problems == {OFF_MAP: ["1"]} and len(scores.per_episode) == 1


def test_reference_problems_always_fail():
    episodes, truth = corridor_episodes()
    runs = {"1": run_steps(line([0, 0, 0], [8, 0, 0])), "2": run_steps(line([0, 4, 0], [4, 4, 0]))}
    with pytest.raises(VpnavError, match=r"ground-truth file has no locations for episode\(s\) 2"):
        score_ce_predictions(episodes, {"1": truth["1"]}, predictions(runs), geodesics, allow_partial=True)
    unreachable = lambda episode: lambda p: np.full(len(p), np.inf)  # noqa: E731
    with pytest.raises(VpnavError, match=r"episode 2 \(scan scan\): the goal cannot be reached from the start"):
        score_ce_predictions(episodes, truth, predictions(runs), unreachable, allow_partial=True)
    with pytest.raises(VpnavError, match="no valid prediction to score; missing prediction"):
        score_ce_predictions(episodes, truth, predictions({}), geodesics, allow_partial=True)


def test_collisions_become_a_column_when_any_run_flags_them():
    episodes, truth = corridor_episodes()
    bumpy = run_steps(line([0, 0, 0], [8, 0, 0]))
    for k in (3, 4, 10):
        bumpy[k]["collision"] = True
    runs = {"1": bumpy, "2": run_steps(line([0, 4, 0], [4, 4, 0]))}
    scores = score_ce_predictions(episodes, truth, predictions(runs), geodesics)
    assert [row[COLLISIONS] for row in scores.per_episode] == [3.0, 0.0]
    assert scores.averages[COLLISIONS] == 1.5


def test_averages_by_floors_split_the_routes_that_change_floor():
    flat = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.1], [4.0, 0.0, 0.0]])
    stairs = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 1.4], [4.0, 0.0, 2.8]])
    episodes = [ContinuousEpisode(k, k, "s", path, path[-1]) for k, path in enumerate((flat, stairs, flat))]
    per_episode = [{"episode_id": 0, "SR": 100.0, "SPL": 80.0}, {"episode_id": 1, "SR": 0.0, "SPL": 0.0},
                   {"episode_id": 2, "SR": 0.0, "SPL": 0.0}]
    assert [crosses_floors(e) for e in episodes] == [False, True, False]
    groups = averages_by_floors(episodes, per_episode)
    assert groups == {"across floors": {"episodes": 1.0, "SR": 0.0, "SPL": 0.0},
                      "one floor": {"episodes": 2.0, "SR": 50.0, "SPL": 40.0}}
    note = floors_note(episodes, per_episode)[0]
    assert "across floors: 1 episodes, SR 0.00" in note and "one floor: 2 episodes, SR 50.00, SPL 40.00" in note
    assert floors_note(episodes[::2], per_episode[::2]) == []  # no route changes floor: no line
