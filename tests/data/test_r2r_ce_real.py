"""The real R2R-CE files through the adapter: every episode is an R2R path whose viewpoints its reference path
lies under, the start rotations convert both ways, the ground truth starts at the start, and a re-save reads back
as it was. Skipped when ../shared/data/r2r_ce is absent."""

import functools
import gzip
import json
from pathlib import Path

import numpy as np
import pytest

from vpnav.data.episodes import (
    ContinuousEpisode,
    heading_to_habitat_rotation,
    load_continuous_episodes,
    load_episodes,
    load_ground_truth,
    save_continuous_episodes,
)

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
CE = REAL / "r2r_ce"

pytestmark = pytest.mark.realdata


@functools.cache
def real_episodes(split: str) -> list[ContinuousEpisode]:
    """The split's R2R-CE episodes through the adapter (read once for all tests)."""
    return load_continuous_episodes(CE / f"{split}.json.gz")


def need(*paths: Path) -> None:
    if not all(p.exists() for p in paths):
        pytest.skip("../shared/data (r2r_ce, r2r, mp3d_connectivity) is not available")


def viewpoint_positions(scan: str, cache: dict) -> dict[str, np.ndarray]:
    if scan not in cache:
        records = json.loads((REAL / "mp3d_connectivity" / f"{scan}_connectivity.json").read_text())
        cache[scan] = {r["image_id"]: np.asarray(r["pose"], dtype=np.float64)[[3, 7, 11]] for r in records}
    return cache[scan]


@pytest.mark.parametrize("split", ["val_unseen", "train"])
def test_reference_paths_lie_under_the_viewpoints_of_their_r2r_path(split):
    need(CE / f"{split}.json.gz", REAL / "r2r" / f"R2R_{split}.json", REAL / "mp3d_connectivity")
    episodes = real_episodes(split)
    r2r = {e.path_id: e for e in load_episodes(REAL / "r2r" / f"R2R_{split}.json")}
    poses: dict = {}
    horizontal, heights, r2r_rotation = [], [], []
    for episode in episodes:
        path = r2r[episode.trajectory_id]
        assert path.scan == episode.scan
        np.testing.assert_array_equal(episode.start_position, episode.reference_path[0])
        np.testing.assert_array_equal(episode.goal, episode.reference_path[-1])
        cameras = np.stack([viewpoint_positions(episode.scan, poses)[v] for v in path.path])
        assert len(cameras) == len(episode.reference_path)
        horizontal.append(np.linalg.norm(cameras[:, :2] - episode.reference_path[:, :2], axis=1))
        heights.append(cameras[:, 2] - episode.reference_path[:, 2])
        # The files' start rotation is [0, cos h, 0, sin h] of R2R's heading h: a yaw of pi - 2h, heading 2h - pi.
        r2r_rotation.append(2 * path.heading - np.pi)
    distances = np.concatenate(horizontal)
    within = float(np.mean(distances < 0.01))
    assert within > 0.98  # measured: 98.69 % (val_unseen), 98.63 % (train)
    assert np.median(np.concatenate(heights)) == pytest.approx(1.4, abs=0.05)  # camera above the floor point
    turn = np.array([e.start_heading for e in episodes]) - np.array(r2r_rotation)
    np.testing.assert_allclose((turn + np.pi) % (2 * np.pi) - np.pi, 0.0, atol=1e-9)


@pytest.mark.parametrize("split", ["val_unseen", "train"])
def test_start_rotations_convert_both_ways_and_a_resave_reads_back(split, tmp_path):
    source = CE / f"{split}.json.gz"
    need(source)
    with gzip.open(source, "rt") as f:
        raw = json.load(f)["episodes"]
    episodes = real_episodes(split)
    rotations = np.array([r["start_rotation"] for r in raw], dtype=np.float64)
    again = np.array([heading_to_habitat_rotation(e.start_heading) for e in episodes])
    sign = np.where(np.sum(rotations * again, axis=1) < 0, -1.0, 1.0)[:, None]  # q and -q are one rotation
    np.testing.assert_allclose(again * sign, rotations, atol=1e-12)
    if split == "val_unseen":
        save_continuous_episodes(tmp_path / "again.json.gz", episodes)
        for got, want in zip(load_continuous_episodes(tmp_path / "again.json.gz"), episodes, strict=True):
            assert (got.episode_id, got.trajectory_id, got.scan, got.instruction, got.geodesic_distance) == \
                (want.episode_id, want.trajectory_id, want.scan, want.instruction, want.geodesic_distance)
            np.testing.assert_array_equal(got.reference_path, want.reference_path)
            np.testing.assert_array_equal(got.start_position, want.start_position)
            assert got.start_heading == pytest.approx(want.start_heading, abs=1e-12)


def test_the_ground_truth_starts_at_each_episodes_start():
    need(CE / "val_unseen.json.gz", CE / "val_unseen_gt.json.gz")
    episodes = real_episodes("val_unseen")
    truth = load_ground_truth(CE / "val_unseen_gt.json.gz")
    assert set(truth) == {str(e.episode_id) for e in episodes}
    steps = []
    for episode in episodes:
        gt = truth[str(episode.episode_id)]
        np.testing.assert_allclose(gt.locations[0], episode.start_position, atol=1e-6)
        assert len(gt.locations) == gt.forward_steps + 1  # the start, then one location per forward step
        steps.append(np.linalg.norm(np.diff(gt.locations[:, :2], axis=0), axis=1))
    horizontal = np.concatenate(steps)
    assert np.mean(np.abs(horizontal - 0.25) < 1e-3) > 0.99  # 0.25 m forward steps (99.7 %; the rest slid)
    assert horizontal.max() < 0.3
