"""`vpnav ablate`: a two-row grid trains one shared run, evaluates both rows and writes the table."""

import json
import os

import pytest

from vpnav.cli import main
from vpnav.data.episodes import load_episodes
from vpnav.experiments.ablations import Ablation, paper_grid, pretraining_sources
from vpnav.experiments.synth import SynthConfig, build_synth
from vpnav.train.config import apply_overrides, preset
from vpnav.world.graph import GraphStore

WORLD = dict(seed=5, train_scenes=1, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=0, view_size=16,
             episodes_per_scene={"train": 4, "val_seen": 0, "val_unseen": 3, "test": 0, "aug_in": 0, "aug_out": 0})
TINY = ["model.hidden=32", "model.n_heads=2", "model.image_size=32", "model.prompt_layers=1", "model.pano_layers=1",
        "model.graph_layers=1", "model.local_layers=1", "batch_size=2", "val_every=2", "val_episodes=2",
        "bc_only_iters=1", "warmup_iters=0", "route_pretrain_iters=1", "aug_in_ratio=0"]


def test_grid_rows_share_runs_and_cover_the_paper_groups():
    rows = paper_grid()
    assert {r.group for r in rows} == {"preset", "view augmentation", "trajectory augmentation", "prompt form",
                                       "noise", "floor fusion"}
    assert len({r.run_name for r in rows}) == 11  # the base run serves five rows
    base = preset("small")
    for row in rows:  # every run is a valid config of the preset, the one without the route reader included
        apply_overrides(base, list(row.overrides)).validate()
    assert len({r.eval_name for r in rows}) == 13  # plus the two noisy evaluations of the base run
    assert Ablation("g", "s", ("b=1", "a=2")).run_name == Ablation("g", "t", ("a=2", "b=1")).run_name


def test_view_augmentation_runs_take_over_the_base_runs_route_pretraining():
    runs = list({row.run_name: row for row in paper_grid()}.values())
    assert pretraining_sources(runs, 1300, ()) == {"random_heading-false": "base", "prompt_rotation-true": "base",
                                                   "prompt_rotation-true_random_heading-false": "base"}
    # The prompt noises of a batch are drawn apart from its headings: the same sharing with noise in training.
    assert pretraining_sources(runs, 1300, ("noise_ratio=0.3",)) == pretraining_sources(runs, 1300, ())


def test_ablate_starts_runs_from_a_shared_route_pretraining(tmp_path):
    world = tmp_path / "world"
    build_synth(world, SynthConfig(**WORLD), workers=1)
    out = tmp_path / "ablate"
    args = ["ablate", "--data", str(world), "--out", str(out), "--iters", "2", "--groups", "view"]
    for item in [*TINY, "log_every=1"]:
        args += ["--set", item]
    assert main(args) == 0
    runs = {row.setting: row.run_name for row in paper_grid() if row.group == "view augmentation"}
    first = (out / "runs" / runs["none"] / "log.csv").read_text().splitlines()  # the group's first run
    assert "--from-pretraining" not in (out / "logs" / f"train_{runs['none']}.log").read_text()
    for setting in ("agent heading", "prompt rotation", "both"):  # each started from its pretrained.pt
        assert "--from-pretraining" in (out / "logs" / f"train_{runs[setting]}.log").read_text()
        log = (out / "runs" / runs[setting] / "log.csv").read_text().splitlines()
        assert log[1].rsplit(",", 1)[0] == first[1].rsplit(",", 1)[0]  # iteration 1, route pretraining
        origin = json.loads((out / "runs" / runs[setting] / "origin.json").read_text())
        assert origin == {"from_pretraining": str(out / "runs" / runs["none"] / "pretrained.pt"), "iteration": 1}
    table = (out / "ablations.md").read_text()
    assert "took over the route pretraining" in table and "base from random_heading-false" in table
    assert "| routes read |" in table and "| view augmentation | none |" in table


def test_ablate_command_trains_once_and_tabulates(tmp_path, capsys, success_rate):
    world = tmp_path / "world"
    build_synth(world, SynthConfig(**WORLD), workers=1)
    out = tmp_path / "ablate"
    args = ["ablate", "--data", str(world), "--out", str(out), "--iters", "2", "--groups", "noise"]
    for item in TINY:
        args += ["--set", item]
    assert main(args) == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["base"]
    rows = json.loads((out / "ablations.json").read_text())
    assert [r["setting"] for r in rows] == ["clean", "salt-and-pepper 0.2", "first step removed"]
    assert "--iters 2" in rows[0]["runs"][0]["train_command"]
    graphs, episodes = GraphStore(world / "connectivity"), load_episodes(world / "R2R_val_unseen.json")
    for row, ablation in zip(rows, [r for r in paper_grid() if r.group == "noise"], strict=True):
        predictions = json.loads((out / "eval" / "val_unseen" / ablation.eval_name / "preds.json").read_text())
        assert row["SR"] == pytest.approx(success_rate(graphs, episodes, predictions)), row["setting"]
    table = (out / "ablations.md").read_text()
    assert "| noise | first step removed |" in table and "--noise drop-first" in table
    stale = [out / ".ablations.md.k3j4h5g6.tmp.md",
             out / "eval" / "val_unseen" / "base" / ".preds.json.a1b2c3d4.tmp.json"]
    for path in stale:  # as an interrupted grid leaves them
        path.write_text("half a file")
    assert main(args) == 0  # everything exists: nothing runs again
    assert not any(path.exists() for path in stale)
    evaluated = (out / "eval" / "val_unseen" / "base" / "metrics_per_episode.json").stat().st_mtime
    longer = [*args[:args.index("--iters") + 1], "3", *args[args.index("--iters") + 2:]]
    assert main(longer) == 0  # the run, cut short of 3 iterations, resumes from its last.pt
    assert (out / "runs" / "base" / "log.csv").read_text().strip().splitlines()[-1].startswith("3,")
    best = out / "runs" / "base" / "best.pt"
    os.utime(best, (evaluated + 5, evaluated + 5))  # as a better checkpoint of the longer run would be
    assert main(longer) == 0  # the rows of a newer best.pt are evaluated again
    assert (out / "eval" / "val_unseen" / "base" / "metrics_per_episode.json").stat().st_mtime > evaluated
    assert main(["ablate", "--data", str(world), "--out", str(out), "--groups", "colour"]) == 2
    assert "unknown group(s) colour" in capsys.readouterr().err

    # The preset over two seeds, on two splits: the base run serves seed 0, one more run trains seed 1.
    seeded = [*args[:args.index("--groups")], "--groups", "preset", "--seeds", "0,1", "--split", "val_unseen,train",
              *args[args.index("--groups") + 2:]]
    assert main(seeded) == 0
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["base", "seed-1"]
    assert json.loads((out / "runs" / "seed-1" / "config.json").read_text())["seed"] == 1
    rows = json.loads((out / "ablations.json").read_text())
    assert [(r["split"], r["setting"], [run["seed"] for run in r["runs"]]) for r in rows] == [
        ("val_unseen", "small", [None, 1]), ("train", "small", [None, 1])]
    for row in rows:
        srs = [run["SR"] for run in row["runs"]]
        assert row["SR"] == pytest.approx(sum(srs) / 2)
        assert row["SR_std"] == pytest.approx(abs(srs[0] - srs[1]) / 2 ** 0.5)  # sample std of two
    table = (out / "ablations.md").read_text()
    assert "## val_unseen" in table and "## train" in table and " ± " in table and "| base, 1 |" in table
    for bad, message in ((["--seeds", "1,1"], "distinct"), (["--seeds", "x"], "integer seeds")):
        with pytest.raises(SystemExit) as refused:  # argparse's one-line usage error
            main([*args, *bad])
        assert refused.value.code == 2 and message in capsys.readouterr().err
    assert main([*args, "--split", "val_unseen,nowhere"]) == 2
    assert "unknown split 'nowhere'" in capsys.readouterr().err
