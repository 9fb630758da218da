"""Conventions shared by every stage: heading, elevation and MatterSim view indices.

Heading = atan2(dx, dy): 0 faces +y and grows towards +x (MatterSim, R2R). Elevation is positive up.
World frame is z-up, metres. Angles are radians inside the code.
"""

from __future__ import annotations

from typing import overload

import numpy as np

NUM_VIEWS = 36
NUM_HEADINGS = 12
HEADING_STEP = 2 * np.pi / NUM_HEADINGS
ELEVATIONS = np.radians([-30.0, 0.0, 30.0])  # row 0 looks down, row 1 at the horizon, row 2 up
PANO_VFOV_DEG = 60.0
CAMERA_HEIGHT = 1.5  # metres above the floor: VPN-Synth's cameras, and a graph record's default height


@overload
def heading_of(dx: float, dy: float) -> float: ...
@overload
def heading_of(dx: np.ndarray, dy: np.ndarray) -> np.ndarray: ...
def heading_of(dx: np.ndarray | float, dy: np.ndarray | float) -> np.ndarray | float:
    """Heading of a displacement, in [0, 2 pi): 0 towards +y, pi/2 towards +x."""
    return np.mod(np.arctan2(dx, dy), 2 * np.pi)


@overload
def elevation_of(dx: float, dy: float, dz: float) -> float: ...
@overload
def elevation_of(dx: np.ndarray, dy: np.ndarray, dz: np.ndarray) -> np.ndarray: ...
def elevation_of(dx: np.ndarray | float, dy: np.ndarray | float, dz: np.ndarray | float) -> np.ndarray | float:
    """Elevation of a displacement: positive when it rises."""
    return np.arctan2(dz, np.hypot(dx, dy))


def direction(heading: np.ndarray | float, elevation: np.ndarray | float = 0.0) -> np.ndarray:
    """Unit vector(s) (..., 3) for a heading and elevation."""
    heading = np.asarray(heading, dtype=np.float64)
    elevation = np.asarray(elevation, dtype=np.float64)
    c = np.cos(elevation)
    return np.stack([np.sin(heading) * c, np.cos(heading) * c, np.sin(elevation) * np.ones_like(heading)], -1)


def view_index(heading_step: int, elevation_row: int) -> int:
    """MatterSim view index: 12 * elevation_row + heading_step."""
    return NUM_HEADINGS * elevation_row + heading_step


def view_angles(base_heading: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Absolute heading and elevation of the 36 views of a panorama whose view 12 faces `base_heading`."""
    idx = np.arange(NUM_VIEWS)
    headings = np.mod(base_heading + (idx % NUM_HEADINGS) * HEADING_STEP, 2 * np.pi)
    elevations = ELEVATIONS[idx // NUM_HEADINGS]
    return headings, elevations


def nearest_view(rel_heading: np.ndarray | float, rel_elevation: np.ndarray | float) -> np.ndarray:
    """Index of the view (0..35) that best sees a direction given relative to view 12."""
    step = np.mod(np.round(np.mod(rel_heading, 2 * np.pi) / HEADING_STEP), NUM_HEADINGS).astype(int)
    row = np.clip(np.round(np.asarray(rel_elevation) / np.radians(30.0)) + 1, 0, 2).astype(int)
    return NUM_HEADINGS * row + step


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a), 2 * np.pi)
