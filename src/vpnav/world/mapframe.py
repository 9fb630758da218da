"""A scan's map frame: where its top-view floor maps sit in the world, and the floor images' files.

Pixel convention: column u grows with world x, row v grows towards -y (north, +y, is up in the image):
    u = (x - x_min) / mpp,   v = (y_max - y) / mpp
Every floor of a scan shares one MapFrame, so a viewpoint keeps its pixel across floors.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from vpnav.fileio import atomic_path, safe_name


@dataclass(frozen=True)
class MapFrame:
    """Where a scan's floor maps sit in the world: origin of pixel (0, 0), metres per pixel, size."""

    x_min: float
    y_max: float
    mpp: float
    width: int
    height: int

    def to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world x, y in metres -> (..., 2) float pixel u, v."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] - self.x_min) / self.mpp, (self.y_max - xy[..., 1]) / self.mpp], -1)

    def to_world(self, uv: np.ndarray) -> np.ndarray:
        """(..., 2) pixel u, v -> (..., 2) world x, y in metres."""
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([self.x_min + uv[..., 0] * self.mpp, self.y_max - uv[..., 1] * self.mpp], -1)

    @classmethod
    def around(cls, xy_min: np.ndarray, xy_max: np.ndarray, mpp: float, margin: float = 1.0) -> MapFrame:
        """A frame covering the box [xy_min, xy_max] plus `margin` metres on each side."""
        x_min, y_min = np.asarray(xy_min, float) - margin
        x_max, y_max = np.asarray(xy_max, float) + margin
        width = int(np.ceil((x_max - x_min) / mpp))
        height = int(np.ceil((y_max - y_min) / mpp))
        return cls(float(x_min), float(y_max), float(mpp), width, height)


def floor_image_path(root: str | os.PathLike, scan: str, floor: int) -> Path:
    """`{root}/floor_{floor}/{scan}_{floor}.png`; a VpnavError for a scan id that cannot name a file there."""
    return Path(root) / f"floor_{floor}" / f"{safe_name(scan, 'scan')}_{floor}.png"


def write_floor_image(root: str | os.PathLike, scan: str, floor: int, image: np.ndarray) -> Path:
    """Write one floor map PNG atomically."""
    path = floor_image_path(root, scan, floor)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(tmp, format="PNG")
    return path
