"""`vpnav metrics` end to end: the real R2R val_unseen, and bad prediction files."""

import json
from pathlib import Path

import numpy as np
import pytest

from vpnav.cli import main
from vpnav.data.episodes import Episode, save_episodes
from vpnav.world.graph import NavGraph, save_graph

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
METRIC_KEYS = {"TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "CLS", "episodes"}


def run_metrics(capsys, *args: str) -> tuple[int, str, str]:
    code = main(["metrics", *args])
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.realdata
def test_reference_paths_score_full_success_on_real_r2r_val_unseen(tmp_path, capsys):
    episodes_file = SHARED / "r2r" / "R2R_val_unseen.json"
    connectivity = SHARED / "mp3d_connectivity"
    if not episodes_file.is_file() or not connectivity.is_dir():
        pytest.skip("real R2R data absent")
    episodes = json.loads(episodes_file.read_text())
    preds = [{"instr_id": f"{e['path_id']}_{k}", "trajectory": [[v, 0.0, 0.0] for v in e["path"]]}
             for e in episodes for k in range(len(e["instructions"]))]
    (tmp_path / "preds.json").write_text(json.dumps(preds))
    code, out, _ = run_metrics(capsys, "--connectivity", str(connectivity), "--episodes", str(episodes_file),
                               "--preds", str(tmp_path / "preds.json"), "--per-episode", str(tmp_path / "per.json"))
    assert code == 0
    averages = json.loads(out.strip().splitlines()[-1])
    assert set(averages) == METRIC_KEYS
    assert averages["episodes"] == len(preds)
    assert averages["SR"] == 100.0
    assert averages["SPL"] >= 99.0
    assert averages["NE"] == 0.0
    assert averages["nDTW"] == pytest.approx(100.0)
    per_episode = json.loads((tmp_path / "per.json").read_text())
    assert len(per_episode) == len(preds)


@pytest.fixture
def line_world(tmp_path) -> Path:
    """A line of viewpoints v0..v5, 2 m apart, and two episodes on it."""
    ids = [f"v{i}" for i in range(6)]
    adjacency = np.eye(6, k=1, dtype=bool) | np.eye(6, k=-1, dtype=bool)
    graph = NavGraph("line", ids, [[2.0 * i, 0.0, 1.5] for i in range(6)], np.full(6, 1.5), adjacency)
    save_graph(graph, tmp_path / "connectivity")
    save_episodes(tmp_path / "episodes.json", [Episode(10, "line", ["v0", "v1", "v2", "v3"], 0.0, 6.0),
                                               Episode(11, "line", ["v5", "v4"], 0.0, 2.0)])
    return tmp_path


def world_args(world: Path, preds: list) -> list[str]:
    (world / "preds.json").write_text(json.dumps(preds))
    return ["--connectivity", str(world / "connectivity"), "--episodes", str(world / "episodes.json"),
            "--preds", str(world / "preds.json")]


def test_valid_predictions_print_a_table_and_the_averages_last(line_world, capsys):
    preds = [{"instr_id": "10_0", "trajectory": ["v0", "v1", "v2", "v3"]},
             {"path_id": 11, "trajectory": [["v5", 0.0, 0.0], ["v5", 1.0, 0.0]]}]
    code, out, _ = run_metrics(capsys, *world_args(line_world, preds))
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[0].startswith("| TL | NE | SR |")
    # Episode 11 stays at its start v5, 2 m short of the goal v4: DTW = 2 over 2 * 3 m; coverage of v5 and v4
    # (1 + e^(-2/3)) / 2, and with no movement LS = EPL / (EPL + EPL) = 1/2.
    ndtw_11 = np.exp(-2 / 6)
    cls_11 = (1 + np.exp(-2 / 3)) / 2 * 0.5
    assert json.loads(lines[-1]) == {"TL": 3.0, "NE": 1.0, "SR": 100.0, "OSR": 100.0, "SPL": 100.0,
                                     "nDTW": pytest.approx(100 * (1 + ndtw_11) / 2, abs=1e-4),
                                     "SDTW": pytest.approx(100 * (1 + ndtw_11) / 2, abs=1e-4),
                                     "CLS": pytest.approx(100 * (1 + cls_11) / 2, abs=1e-4),
                                     "episodes": 2}


BAD_PREDICTIONS = [
    {"instr_id": "99_0", "trajectory": ["v0"]},  # unknown episode
    {"instr_id": "10_0", "trajectory": ["v0", "v1", "nowhere"]},  # unknown viewpoint
    {"instr_id": "10_1", "trajectory": ["v0", "v1", "v3"]},  # jump without an edge
    {"instr_id": "10_2", "trajectory": ["v0", "v1", "v2", "v3"]},  # valid
]  # and episode 11 has no prediction


def test_bad_predictions_fail_naming_each_id(line_world, capsys):
    code, out, err = run_metrics(capsys, *world_args(line_world, BAD_PREDICTIONS))
    assert code == 2
    assert out == ""
    assert len(err.strip().splitlines()) == 1
    for text in ("unknown episode (1): 99_0", "unknown viewpoint (1): 10_0", "non-adjacent jump (1): 10_1",
                 "missing prediction (1): 11", "--allow-partial"):
        assert text in err


def test_allow_partial_counts_problems_and_scores_the_rest(line_world, capsys):
    code, out, _ = run_metrics(capsys, *world_args(line_world, BAD_PREDICTIONS), "--allow-partial")
    assert code == 0
    lines = out.strip().splitlines()
    for text in ("left out: 1 x unknown episode", "left out: 1 x unknown viewpoint", "left out: 1 x non-adjacent jump",
                 "left out: 1 x missing prediction"):
        assert text in lines
    averages = json.loads(lines[-1])
    assert averages["episodes"] == 1
    assert averages["SPL"] == 100.0


def test_many_missing_predictions_are_truncated(line_world, capsys):
    episodes = [Episode(i, "line", ["v0", "v1"], 0.0) for i in range(30)]
    save_episodes(line_world / "episodes.json", episodes)
    code, _, err = run_metrics(capsys, *world_args(line_world, [{"path_id": 0, "trajectory": ["v0", "v1"]}]))
    assert code == 2
    assert "missing prediction (29): 1, 2, 3, 4, 5, 6, 7, 8, 9, 10 and 19 more" in err


def test_malformed_files_fail_with_one_line(line_world, capsys):
    args = world_args(line_world, [])
    (line_world / "preds.json").write_text("{not json")
    code, _, err = run_metrics(capsys, *args)
    assert code == 2
    assert "not valid JSON" in err
    (line_world / "preds.json").write_text(json.dumps({"instr_id": "10_0"}))
    code, _, err = run_metrics(capsys, *args)
    assert code == 2
    assert "expected a JSON list" in err


def test_unknown_scan_in_the_episodes_fails(line_world, capsys):
    save_episodes(line_world / "episodes.json", [Episode(5, "elsewhere", ["v0"], 0.0)])
    code, _, err = run_metrics(capsys, *world_args(line_world, [{"instr_id": "5_0", "trajectory": ["v0"]}]))
    assert code == 2
    assert "elsewhere" in err


def test_a_scan_id_leaving_the_connectivity_folder_is_refused(line_world, capsys):
    # A graph that the scan id "../../outside" would reach from connectivity/x/y.
    (line_world / "outside_connectivity.json").write_text((line_world / "connectivity" / "line_connectivity.json")
                                                          .read_text())
    (line_world / "connectivity" / "x" / "y").mkdir(parents=True)
    save_episodes(line_world / "episodes.json", [Episode(10, "../../outside", ["v0", "v1"], 0.0)])
    args = world_args(line_world, [{"instr_id": "10_0", "trajectory": ["v0", "v1"]}])
    args[1] = str(line_world / "connectivity" / "x" / "y")
    code, out, err = run_metrics(capsys, *args)
    assert code == 2 and out == ""
    assert err.strip().endswith("record 0 (episode 10): scan '../../outside' would leave its folder: an id may not "
                                "hold '/' or '\\'")


def test_a_path_id_used_twice_is_refused_not_scored_once(line_world, capsys):
    save_episodes(line_world / "episodes.json", [Episode(10, "line", ["v0", "v1", "v2", "v3"], 0.0),
                                                 Episode(10, "line", ["v5", "v4"], 0.0)])
    code, out, err = run_metrics(capsys, *world_args(line_world, [{"instr_id": "10_0",
                                                                   "trajectory": ["v0", "v1", "v2", "v3"]}]))
    assert code == 2 and out == ""
    assert "path_id 10 is in records 0 and 1; every episode needs its own id" in err


@pytest.mark.parametrize("length", [300, 100_000])
def test_long_ids_give_one_short_line(line_world, capsys, length):
    save_episodes(line_world / "episodes.json", [Episode(10, "s" * length, ["v0", "v1"], 0.0)])
    args = world_args(line_world, [{"instr_id": "10_0", "trajectory": ["v0", "v1"]}])
    code, _, err = run_metrics(capsys, *args, "--per-episode", str(line_world / "per.json"))
    assert code == 2 and len(err.strip().splitlines()) == 1 and len(err) < 300
    assert f"scan '{'s' * 60}...' is {length} bytes long; an id has at most 200" in err
    assert not (line_world / "per.json").exists()


def test_a_huge_prediction_id_is_quoted_short(line_world, capsys):
    preds = [{"instr_id": "10_0", "trajectory": ["v0", "v1", "v2", "v3"]}, {"path_id": 11, "trajectory": ["v5", "v4"]},
             {"instr_id": "9" * 100_000, "trajectory": ["v0"]}]
    code, _, err = run_metrics(capsys, *world_args(line_world, preds))
    assert code == 2 and len(err) < 300 and f"unknown episode (1): {'9' * 60}..." in err
