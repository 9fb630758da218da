"""The waypoint predictor: decoding and NMS on hand-made heatmaps, free-space peaks, the depth baseline on a known
room, the network's shapes and rotation equivariance."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vpnav.errors import VpnavError
from vpnav.models.waypoints import (
    ANGLE_BINS,
    BIN_ANGLE,
    BIN_DISTANCES,
    DISTANCE_BINS,
    NUM_VIEWS,
    WaypointConfig,
    WaypointPredictor,
    angular_nms,
    decode_heatmap,
    free_space_peaks,
)


def heatmap_with(peaks: list[tuple[int, int, float]]) -> np.ndarray:
    """A (1, A, D) heatmap of small noise with a 3 x 3 blob of height h at each (angle bin, distance bin, h)."""
    heat = np.full((1, ANGLE_BINS, DISTANCE_BINS), 0.01)
    for a, d, h in peaks:
        for da in (-1, 0, 1):
            for dd in (-1, 0, 1):
                if 0 <= d + dd < DISTANCE_BINS:
                    heat[0, (a + da) % ANGLE_BINS, d + dd] = max(heat[0, (a + da) % ANGLE_BINS, d + dd],
                                                                 h * (0.5 if da or dd else 1.0))
    return heat


def test_decoding_finds_the_peaks_best_first_with_their_angles_and_distances():
    # Peaks at 0 deg 1.0 m, 90 deg 2.0 m, -90 deg (bin 90) 3.0 m, and one below the threshold at 180 deg.
    heat = heatmap_with([(0, 3, 0.9), (30, 7, 0.8), (90, 11, 0.7), (60, 5, 0.3)])
    (waypoints,) = decode_heatmap(heat, threshold=0.5)
    assert waypoints.shape == (3, 2)
    assert np.allclose(waypoints[:, 0], np.radians([0.0, 90.0, -90.0]))
    # The distance is the weighted mean of the best bin and its neighbours: symmetric blobs give the bin itself,
    # a blob at the last bin leans towards its one inner neighbour.
    assert np.allclose(waypoints[:2, 1], [1.0, 2.0])
    assert 2.75 < waypoints[2, 1] < 3.0


def test_nms_keeps_peaks_at_least_the_separation_apart_and_at_most_the_count():
    # Two peaks 12 degrees apart (4 bins): the weaker goes; two 15 degrees apart (5 bins): both stay.
    heat = heatmap_with([(10, 4, 0.9), (14, 4, 0.8), (40, 4, 0.9), (45, 4, 0.85)])
    (waypoints,) = decode_heatmap(heat, threshold=0.5, min_separation_deg=15.0)
    assert np.allclose(np.sort(np.degrees(waypoints[:, 0])), [30.0, 120.0, 135.0])
    many = heatmap_with([(k * 12, 4, 0.9 - 0.01 * k) for k in range(10)])
    (waypoints,) = decode_heatmap(many, threshold=0.5, max_waypoints=5)
    assert np.allclose(np.degrees(waypoints[:, 0]), [0.0, 36.0, 72.0, 108.0, 144.0])


def test_nms_wraps_around_the_circle():
    scores = np.zeros((1, ANGLE_BINS))
    scores[0, [0, 118, 60]] = [1.0, 0.9, 0.8]  # bin 118 is 6 degrees left of bin 0
    assert angular_nms(scores, 5, 3, 0.5).tolist() == [[0, 60, -1]]


def test_free_space_peaks_find_doorways_not_clutter():
    # A room 1.5 m to every wall, a doorway 4 m deep at 90 degrees, a 0.2 m dip-and-rise (clutter) at 180.
    free = np.full((1, ANGLE_BINS), 1.5)
    free[0, 28:33] = 4.0
    free[0, 58:60], free[0, 61:63] = 1.4, 1.6
    (peaks,) = free_space_peaks(free)
    assert peaks[peaks >= 0].tolist() == [30]


def test_the_network_maps_panoramas_to_heatmaps_and_turns_with_them():
    torch.manual_seed(0)
    model = WaypointPredictor(WaypointConfig(hidden=32, heads=2, channels=4, view_size=16)).eval()
    depth = np.random.default_rng(0).uniform(0.5, 4.0, (2, NUM_VIEWS, 32, 32)).astype(np.float32)
    heat = model.heatmaps(None, depth)
    assert heat.shape == (2, ANGLE_BINS, DISTANCE_BINS) and np.all((heat > 0) & (heat < 1))
    # Turning the agent right by one view turns every direction left by 30 degrees (10 bins).
    turned = model.heatmaps(None, np.roll(depth, -1, axis=1))
    assert np.allclose(turned, np.roll(heat, -10, axis=1), atol=1e-5)
    single = model.predict_waypoints(None, depth[0])
    assert len(single) == 1 and single[0].shape[1] == 2
    assert BIN_DISTANCES[0] == 0.25 and BIN_DISTANCES[-1] == 3.0 and np.isclose(BIN_ANGLE, np.radians(3.0))


def test_panoramas_of_another_layout_are_refused_in_one_line():
    model = WaypointPredictor(WaypointConfig(hidden=32, heads=2, channels=4, view_size=16, use_rgb=True))
    with pytest.raises(VpnavError, match="reads RGB"):
        model.heatmaps(None, np.ones((1, NUM_VIEWS, 16, 16), np.float32))
    depth_only = WaypointPredictor(WaypointConfig(hidden=32, heads=2, channels=4, view_size=16))
    with pytest.raises(VpnavError, match="panoramas of 12 views, not 4"):
        depth_only.predict_waypoints(None, np.ones((1, 4, 16, 16), np.float32))
    with pytest.raises(VpnavError, match="heatmaps must be"):
        decode_heatmap(np.zeros((1, 36, 12)))
