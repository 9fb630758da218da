"""`vpnav metrics --setting ce` with a Euclidean stand-in for the occupancy grid's geodesic distance (the end-to-end
run on real grids lives with vpnav.env.occupancy), and the options each setting needs."""

import json
from pathlib import Path

import numpy as np
import pytest

from vpnav.cli import main
from vpnav.cli import metrics as metrics_cli
from vpnav.data.episodes import ContinuousEpisode, GroundTruth, save_continuous_episodes, save_ground_truth
from vpnav.eval.metrics_ce import ContinuousPrediction, save_ce_predictions

CE_KEYS = {"TL", "NE", "SR", "OSR", "SPL", "nDTW", "SDTW", "episodes"}


def line(start, end, count: int) -> np.ndarray:
    return np.linspace(start, end, count)


ASKED: list[Path] = []
"""The --data folders the stand-in was asked for."""


@pytest.fixture
def ce_world(tmp_path, monkeypatch) -> Path:
    """Two R2R-CE episodes on one scan, their ground truth, and geodesic = Euclidean distance to the goal."""
    one, two = line([0, 0, 0], [8, 0, 0], 33), line([0, 4, 0], [4, 4, 0], 17)
    save_continuous_episodes(tmp_path / "R2R-CE_val.json.gz", [
        ContinuousEpisode(1, 11, "scan", one[[0, 32]], one[-1], geodesic_distance=8.0),
        ContinuousEpisode(2, 12, "scan", two[[0, 16]], two[-1], geodesic_distance=4.0)])
    save_ground_truth(tmp_path / "val_gt.json.gz", {1: GroundTruth(one, [1] * 32 + [0]),
                                                    2: GroundTruth(two, [1] * 16 + [0])})
    (tmp_path / "data").mkdir()
    ASKED.clear()

    def euclidean(data_dir):
        ASKED.append(Path(data_dir))
        return lambda episode: lambda points: np.linalg.norm(np.asarray(points) - episode.goal, axis=1)

    monkeypatch.setattr(metrics_cli, "occupancy_geodesics", euclidean)
    return tmp_path


def ce_args(world: Path, runs: list[ContinuousPrediction]) -> list[str]:
    save_ce_predictions(world / "preds.json", runs)
    return ["metrics", "--setting", "ce", "--episodes", str(world / "R2R-CE_val.json.gz"),
            "--gt", str(world / "val_gt.json.gz"), "--preds", str(world / "preds.json"), "--data", str(world / "data")]


def test_ce_predictions_print_a_table_and_the_averages_last(ce_world, capsys):
    runs = [ContinuousPrediction("1", line([0, 0, 0], [8, 0, 0], 33), np.zeros(33), True),
            ContinuousPrediction("2", line([0, 4, 0], [0.5, 4, 0], 3), np.zeros(3), True)]
    code = main([*ce_args(ce_world, runs), "--per-episode", str(ce_world / "per.json")])
    out = capsys.readouterr().out
    assert code == 0
    lines = out.strip().splitlines()
    assert lines[0] == "| TL | NE | SR | OSR | SPL | nDTW | SDTW | episodes |"
    averages = json.loads(lines[-1])
    assert set(averages) == CE_KEYS
    assert averages["SR"] == 50.0 and averages["episodes"] == 2
    assert averages["NE"] == pytest.approx(3.5 / 2, abs=1e-4)
    assert ASKED == [ce_world / "data"]
    per_episode = json.loads((ce_world / "per.json").read_text())
    assert [row["episode_id"] for row in per_episode] == [1, 2]


def test_collisions_get_a_column(ce_world, capsys):
    bumps = np.zeros(33, dtype=bool)
    bumps[[2, 5]] = True
    runs = [ContinuousPrediction("1", line([0, 0, 0], [8, 0, 0], 33), np.zeros(33), True, bumps),
            ContinuousPrediction("2", line([0, 4, 0], [4, 4, 0], 17), np.zeros(17), True)]
    assert main(ce_args(ce_world, runs)) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].endswith("| SDTW | collisions | episodes |")
    assert json.loads(lines[-1])["collisions"] == 1.0


def test_bad_ce_predictions_fail_with_one_line_unless_partial(ce_world, capsys):
    runs = [ContinuousPrediction("1", line([2, 0, 0], [8, 0, 0], 25), np.zeros(25), True),
            ContinuousPrediction("2", line([0, 4, 0], [4, 4, 0], 17), np.zeros(17), True)]
    args = ce_args(ce_world, runs)
    assert main(args) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and len(captured.err.strip().splitlines()) == 1
    assert "wrong start (1): 1 (2.00 m from the start)" in captured.err
    assert main([*args, "--allow-partial"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert "left out: 1 x wrong start" in lines
    assert json.loads(lines[-1])["episodes"] == 1


@pytest.mark.parametrize(("drop", "needs"), [("--gt", "--gt"), ("--data", "--data")])
def test_the_ce_setting_needs_its_files(ce_world, capsys, drop, needs):
    args = ce_args(ce_world, [])
    k = args.index(drop)
    assert main(args[:k] + args[k + 2:]) == 2
    assert f"vpnav metrics --setting ce needs {needs}" in capsys.readouterr().err


def test_the_discrete_setting_stays_the_default_and_needs_connectivity(ce_world, capsys):
    (ce_world / "r2r.json").write_text("[]")
    assert main(["metrics", "--episodes", str(ce_world / "r2r.json"), "--preds", str(ce_world / "r2r.json")]) == 2
    assert "vpnav metrics --setting discrete needs --connectivity" in capsys.readouterr().err
