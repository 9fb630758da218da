"""Joining points on the walkable area (the taps of the page's continuous routes): straight where the agent walks
the line, the grid's shortest path where it does not, refused where no walkable path exists."""

from __future__ import annotations

import numpy as np
import pytest

from tests.env.box_scenes import l_corridor, wall_room
from vpnav.env.continuous import FORWARD_STEP
from vpnav.env.episodes_ce import dense_ground_truth, walkable_path
from vpnav.env.occupancy import build_occupancy
from vpnav.errors import VpnavError


@pytest.fixture(scope="module")
def corridor():
    return build_occupancy(l_corridor())


def test_a_walkable_straight_segment_stays_straight_and_a_corner_is_walked_round(corridor):
    a, b, c = np.array([[1.0, 0.5, 0.0], [4.0, 0.5, 0.0], [5.5, 5.0, 0.0]])
    np.testing.assert_array_equal(walkable_path(corridor, np.array([a, b])), [a, b])
    dense = walkable_path(corridor, np.array([a, b, c]))
    np.testing.assert_array_equal(dense[[0, -1]], [a, c])
    assert np.all(corridor.locate(dense) >= 0)
    lengths = np.linalg.norm(np.diff(dense[:, :2], axis=0), axis=1)
    assert lengths.sum() == pytest.approx(3.0 + np.hypot(1.5, 4.5), rel=0.15)  # round the block's corner, not through
    assert lengths.sum() > 3.0 + np.hypot(1.5, 4.5) - 1e-9
    truth = dense_ground_truth(dense, np.pi / 2)  # facing +x, along the first segment
    assert np.all(np.linalg.norm(np.diff(truth.locations[:, :2], axis=0), axis=1) <= FORWARD_STEP + 1e-9)
    assert truth.actions[0] == 1 and truth.actions[-1] == 0  # MOVE_FORWARD first, STOP last


def test_points_no_walkable_path_joins_are_refused():
    room = build_occupancy(wall_room())
    with pytest.raises(VpnavError, match="no walkable path from point 0 to point 1"):
        walkable_path(room, np.array([[1.0, 1.0, 0.0], [3.0, 1.0, 0.0]]))
