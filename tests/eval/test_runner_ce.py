"""`vpnav eval --setting ce`: the continuous runner on a tiny VPN-Synth world, its outputs, its agreement with
`vpnav metrics --setting ce`, and bad input."""

from __future__ import annotations

import gzip
import json

import pytest

from vpnav.cli import main
from vpnav.experiments.synth import SynthConfig, build_synth

WORLD = dict(seed=5, train_scenes=1, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=0, view_size=16,
             episodes_per_scene={"train": 2, "val_seen": 1, "val_unseen": 8, "aug_in": 1})


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("ce_eval") / "world"
    build_synth(out, SynthConfig(**WORLD), workers=1)
    return out


def last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_the_oracle_reaches_every_goal_and_the_random_walker_few(world, tmp_path, capsys):
    out = tmp_path / "oracle"
    assert main(["eval", "--setting", "ce", "--data", str(world), "--split", "val_unseen", "--agent", "oracle",
                 "--out", str(out), "--pictures", "2"]) == 0
    oracle = last_json(capsys)
    assert oracle["SR"] == 100.0 and oracle["SPL"] > 95.0 and oracle["episodes"] == 8
    assert sorted(p.name for p in out.iterdir()) == ["metrics.md", "metrics_per_episode.json", "preds.json",
                                                     "trajectories"]
    assert len(list((out / "trajectories").glob("*.png"))) == 2
    assert "--setting ce" in (out / "metrics.md").read_text()
    assert main(["eval", "--setting", "ce", "--data", str(world), "--split", "val_unseen", "--agent", "random",
                 "--out", str(tmp_path / "random"), "--pictures", "0"]) == 0
    assert last_json(capsys)["SR"] < 50.0


def test_the_topological_teacher_reaches_the_goals_on_the_true_waypoints(world, tmp_path, capsys):
    rows = {}
    for source in ("truth", "geometric"):
        assert main(["eval", "--setting", "ce", "--data", str(world), "--split", "val_unseen", "--agent", "teacher",
                     "--waypoints", source, "--out", str(tmp_path / source), "--pictures", "0"]) == 0
        rows[source] = last_json(capsys)
    # The teacher's labels lead to every goal of this small house (100 on both here; a margin for other CPUs).
    assert rows["truth"]["SR"] >= 75.0 and rows["geometric"]["SR"] >= 75.0
    assert "agent teacher" in (tmp_path / "truth" / "metrics.md").read_text()


def test_the_predictions_file_scores_the_same_with_vpnav_metrics(world, tmp_path, capsys):
    out = tmp_path / "oracle"
    assert main(["eval", "--setting", "ce", "--data", str(world), "--split", "val_unseen", "--agent", "oracle",
                 "--out", str(out), "--pictures", "0", "--max-steps", "60"]) == 0
    evaluated = last_json(capsys)
    assert main(["metrics", "--setting", "ce", "--data", str(world), "--episodes",
                 str(world / "R2R-CE_val_unseen.json.gz"), "--gt", str(world / "val_unseen_gt.json.gz"),
                 "--preds", str(out / "preds.json")]) == 0
    scored = last_json(capsys)
    assert scored.keys() == evaluated.keys()
    assert all(scored[k] == pytest.approx(evaluated[k], abs=1e-3) for k in scored)
    first = next(iter(json.loads((out / "preds.json").read_text()).values()))
    assert set(first[0]) >= {"position", "heading", "stop"}  # VLN-CE's trajectory format


def test_bad_input_is_one_line_and_exit_2(world, tmp_path, capsys):
    def fails(*args: str) -> str:
        assert main(["eval", "--setting", "ce", "--out", str(tmp_path / "o"), *args]) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1
        return lines[0]

    assert "unknown split 'nope'" in fails("--data", str(world), "--split", "nope", "--agent", "oracle")
    assert "unknown agent 'nope' in the ce setting" in fails("--data", str(world), "--split", "val_unseen",
                                                            "--agent", "nope")
    assert "needs a checkpoint of `vpnav train --setting ce`" in fails("--data", str(world), "--split", "val_unseen",
                                                                       "--agent", "vpnet")
    assert "--waypoints is an option of the vpnet and teacher agents" in fails(
        "--data", str(world), "--split", "val_unseen", "--agent", "oracle", "--waypoints", "truth")
    assert "--ckpt is an option of the vpnet agent" in fails(
        "--data", str(world), "--split", "val_unseen", "--agent", "teacher", "--ckpt", str(world / "manifest.json"))
    assert "--connectivity is not an option" in fails("--data", str(world), "--split", "val_unseen", "--agent",
                                                      "oracle", "--connectivity", str(world))
    with gzip.open(world / "R2R-CE_val_unseen.json.gz", "rt") as f:
        records = json.load(f)
    records["episodes"][1]["start_position"] = [500.0, 0.0, 500.0]
    moved = tmp_path / "moved.json.gz"
    with gzip.open(moved, "wt") as f:
        json.dump(records, f)
    message = fails("--data", str(world), "--episodes", str(moved), "--gt", str(world / "val_unseen_gt.json.gz"),
                    "--agent", "oracle")
    assert "episode" in message and "start_position" in message and "walkable" in message
    assert not (tmp_path / "o").exists()

