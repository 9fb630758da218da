"""The VPN-Synth builder: layout, consistency between its files, determinism, resume and bad input."""

from __future__ import annotations

import json
import os
import shutil

import h5py
import numpy as np
import pytest

from vpnav.cli import main
from vpnav.data.episodes import load_episodes, validate_episodes
from vpnav.data.features import FeatureStore
from vpnav.data.maps import MapStore
from vpnav.errors import VpnavError
from vpnav.experiments.synth import SPLIT_FILES, SynthConfig, build_synth
from vpnav.fileio import atomic_path, is_temporary, remove_temporaries
from vpnav.world.graph import GraphStore

TINY = dict(seed=3, train_scenes=2, val_unseen_scenes=1, test_scenes=1, aug_out_scenes=1, view_size=16,
            episodes_per_scene={"train": 6, "val_seen": 2, "val_unseen": 6, "test": 4, "aug_in": 8, "aug_out": 4})


@pytest.fixture(scope="module")
def tiny_world(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "world"
    manifest = build_synth(out, SynthConfig(**TINY), workers=1)
    return out, manifest


def test_layout_and_manifest(tiny_world):
    out, manifest = tiny_world
    for name in SPLIT_FILES:
        assert (out / f"R2R_{name}.json").is_file()
    assert manifest["complete"] is True
    assert manifest["config"]["seed"] == 3
    assert {g: len(s) for g, s in manifest["scenes"].items()} == {"train": 2, "val_unseen": 1, "test": 1,
                                                                  "aug_out": 1}
    assert manifest["counts"]["episodes"]["train"] == 12
    saved = json.loads((out / "manifest.json").read_text())
    assert saved["counts"] == manifest["counts"]
    for scans in manifest["scenes"].values():
        for scan in scans:
            assert (out / "scenes" / f"{scan}.ply").is_file()
            assert (out / "connectivity" / f"{scan}_connectivity.json").is_file()


def test_files_agree_with_each_other(tiny_world):
    out, manifest = tiny_world
    graphs = GraphStore(out / "connectivity")
    maps = MapStore(out / "maps")
    features = FeatureStore(out / "features.h5")
    assert features.dim == manifest["counts"]["feature_dim"]
    total = 0
    for scan in graphs.scans():
        graph = graphs[scan]
        assert graph.num_components() == 1
        scan_maps = maps[scan]
        assert set(scan_maps.node2pix) == set(graph.ids)
        for floor in scan_maps.floors:
            image = scan_maps.floor_image(floor["index"])
            assert image.shape == (scan_maps.frame.height, scan_maps.frame.width, 3)
        for vp in graph.ids:
            assert features.get(scan, vp).shape == (36, features.dim)
        total += len(graph)
    assert total == manifest["counts"]["viewpoints"]
    for name in SPLIT_FILES:
        episodes = load_episodes(out / f"R2R_{name}.json")
        assert validate_episodes(episodes, graphs) == []
        assert all(4 <= len(e.path) <= 7 for e in episodes)
    train_scans = set(manifest["scenes"]["train"])
    assert {e.scan for e in load_episodes(out / "R2R_val_seen.json")} <= train_scans
    assert not {e.scan for e in load_episodes(out / "R2R_val_unseen.json")} & train_scans


def test_same_seed_same_world_and_resume_redoes_only_what_is_missing(tiny_world, tmp_path):
    out, manifest = tiny_world
    again = tmp_path / "again"
    build_synth(again, SynthConfig(**TINY), workers=1)
    for name in ["R2R_train.json", "R2R_val_unseen.json", "maps/allScans_Node2pix.json"]:
        assert (again / name).read_bytes() == (out / name).read_bytes()
    scan = manifest["scenes"]["train"][0]
    graph_file = again / "connectivity" / f"{scan}_connectivity.json"
    assert graph_file.read_bytes() == (out / "connectivity" / graph_file.name).read_bytes()

    kept = again / "connectivity" / f"{manifest['scenes']['train'][1]}_connectivity.json"
    kept_mtime = kept.stat().st_mtime_ns
    os.remove(again / "parts" / f"{scan}.json")  # as if the build had been interrupted on this scan
    graph_file.unlink()
    build_synth(again, SynthConfig(**TINY), workers=1)
    assert graph_file.read_bytes() == (out / "connectivity" / graph_file.name).read_bytes()
    assert kept.stat().st_mtime_ns == kept_mtime


def test_atomic_paths_temporaries_are_recognised(tmp_path):
    for name in ("features.h5", "manifest.json", "README"):
        with atomic_path(tmp_path / name) as tmp:
            tmp.write_text("x")
            assert is_temporary(tmp) and remove_temporaries(tmp_path) == [tmp] and not tmp.exists()
            tmp.write_text("x")  # atomic_path still renames it
    others = [".features.h5.k3j4h5g6.tmp.json", ".features.h5.k3j4.tmp.h5", "features.h5.k3j4h5g6.tmp.h5",
              ".features.h5.k3j4h5g6.tmp.h5.bak", ".keep", "notes.tmp.h5"]
    for name in others:
        (tmp_path / name).write_text("theirs")
    assert remove_temporaries(tmp_path) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*others, "features.h5", "manifest.json", "README"])


def test_resume_removes_the_temporaries_of_an_interrupted_build(tiny_world, tmp_path):
    out, manifest = tiny_world
    again = tmp_path / "again"
    shutil.copytree(out, again)
    scan = manifest["scenes"]["train"][0]
    os.remove(again / "parts" / f"{scan}.json")  # killed (kill -9) while this scan's features were written:
    planted = [again / "parts" / f".{scan}.h5.k3j4h5g6.tmp.h5", again / ".features.h5.a1b2c3d4.tmp.h5",
               again / "maps" / "floor_0" / f".{scan}_0.png.zz_9y8x7.tmp.png",
               again / ".manifest.json.q1w2e3r4.tmp.json"]
    for path in planted:
        path.write_bytes(b"half a file")
    kept = [again / "parts" / "notes.tmp.h5", again / "parts" / ".keep"]  # not named as vpnav's temporaries
    for path in kept:
        path.write_text("someone else's")
    rebuilt = build_synth(again, SynthConfig(**TINY), workers=1)
    assert not any(path.exists() for path in planted) and all(path.exists() for path in kept)
    assert {k: v for k, v in rebuilt.items() if k != "build_seconds_this_run"} == {
        k: v for k, v in manifest.items() if k != "build_seconds_this_run"}
    for name in [*(f"R2R_{split}.json" for split in SPLIT_FILES), "maps/allScans_Node2pix.json", "maps/meta.json",
                 f"connectivity/{scan}_connectivity.json", f"parts/{scan}.json"]:
        assert (again / name).read_bytes() == (out / name).read_bytes(), name
    with h5py.File(out / "features.h5", "r") as a, h5py.File(again / "features.h5", "r") as b:
        assert sorted(a) == sorted(b) and all(np.array_equal(a[key][()], b[key][()]) for key in a)


def test_a_folder_with_other_parameters_is_refused(tiny_world):
    out, _ = tiny_world
    with pytest.raises(VpnavError, match="other parameters"):
        build_synth(out, SynthConfig(**{**TINY, "seed": 4}), workers=1)


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    assert main(["synth", "build", "--out", str(tmp_path / "w"), "--style", "castle"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "castle" in err[0]
    with pytest.raises(SystemExit) as exc:
        main(["synth", "build", "--out", str(tmp_path / "w"), "--train-scenes", "0"])
    assert exc.value.code == 2
    assert not (tmp_path / "w" / "manifest.json").exists()


def test_continuous_episodes_follow_the_discrete_ones_on_the_occupancy_grid(tiny_world):
    from vpnav.data.episodes import load_continuous_episodes, load_ground_truth
    from vpnav.env.episodes_ce import floor_points
    from vpnav.env.occupancy import load_occupancy

    out, manifest = tiny_world
    graphs = GraphStore(out / "connectivity")
    for name in SPLIT_FILES:
        discrete = {str(e.path_id): e for e in load_episodes(out / f"R2R_{name}.json")}
        continuous = load_continuous_episodes(out / f"R2R-CE_{name}.json.gz")
        truth = load_ground_truth(out / f"{name}_gt.json.gz")
        counts = manifest["counts"]
        assert counts["continuous_episodes"][name] == len(continuous) == len(truth)
        assert counts["continuous_episodes"][name] + counts["continuous_dropped"][name] == len(discrete)
        for episode in continuous:
            source = discrete[str(episode.trajectory_id)]
            assert str(episode.episode_id) == str(source.path_id) and episode.scan == source.scan
            assert episode.start_heading == pytest.approx(source.heading)
            # The reference points are the viewpoints on the floor (within a cell when snapped onto the grid; on
            # stairs the grid's surface under a point may be the next step's).
            floor = floor_points(graphs[episode.scan], source.path)
            assert np.abs(episode.reference_path[:, :2] - floor[:, :2]).max() <= 0.05
            assert np.abs(episode.reference_path[:, 2] - floor[:, 2]).max() <= 0.2
            assert np.allclose(episode.start_position, episode.reference_path[0])
            assert np.allclose(episode.goal, episode.reference_path[-1]) and episode.goal_radius == 3.0
            along = np.linalg.norm(np.diff(episode.reference_path, axis=0), axis=1).sum()
            straight = np.linalg.norm(episode.goal[:2] - episode.start_position[:2])
            assert straight - 0.05 <= episode.geodesic_distance <= 1.05 * along + 0.1
            locations = truth[str(episode.episode_id)].locations
            assert np.allclose(locations[0], episode.start_position) and np.allclose(locations[-1], episode.goal)
            steps = np.linalg.norm(np.diff(locations[:, :2], axis=0), axis=1)
            assert steps.max() <= 0.25 + 1e-6
    occupancy = load_occupancy(out, manifest["scenes"]["val_unseen"][0])
    assert len(occupancy) > 1000


def test_no_continuous_skips_the_grids_and_the_r2r_ce_files_which_a_later_build_adds(tmp_path):
    one = dict(TINY, train_scenes=1, test_scenes=0, aug_out_scenes=0, continuous=False)
    manifest = build_synth(tmp_path / "w", SynthConfig(**one), workers=1)
    assert "continuous_episodes" not in manifest["counts"]
    assert not list((tmp_path / "w").glob("R2R-CE_*")) and not (tmp_path / "w" / "occupancy").exists()
    discrete = (tmp_path / "w" / "R2R_val_unseen.json").read_bytes()
    upgraded = build_synth(tmp_path / "w", SynthConfig(**{**one, "continuous": True}), workers=1)
    assert upgraded["counts"]["continuous_episodes"]["val_unseen"] == manifest["counts"]["episodes"]["val_unseen"]
    assert (tmp_path / "w" / "R2R-CE_val_unseen.json.gz").is_file()
    assert len(list((tmp_path / "w" / "occupancy").glob("*.npz"))) == 2
    assert (tmp_path / "w" / "R2R_val_unseen.json").read_bytes() == discrete
