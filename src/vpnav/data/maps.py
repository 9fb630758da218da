"""Top-view floor maps in LED's layout: floor_{k}/{scan}_{k}.png, allScans_Node2pix.json, meta.json.

Pixel convention: column u grows with world x, row v grows towards -y (north, +y, is up in the image):
    u = (x - x_min) / mpp,   v = (y_max - y) / mpp
Every floor of a scan shares one MapFrame, so a viewpoint keeps its pixel across floors.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, read_json, safe_name, write_json

NODE2PIX_FILE = "allScans_Node2pix.json"
META_FILE = "meta.json"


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


@dataclass
class ScanMaps:
    """One scan's floor maps: frame, floor list (index, z_floor, z_ceiling) and node2pix."""

    scan: str
    frame: MapFrame
    floors: list[dict]
    node2pix: dict[str, list]  # viewpoint -> [[u, v], z, floor_index]
    root: Path

    def floor_image_path(self, floor: int) -> Path:
        return floor_image_path(self.root, self.scan, floor)

    def floor_image(self, floor: int) -> np.ndarray:
        """H x W x 3 uint8 RGB image of one floor."""
        path = self.floor_image_path(floor)
        try:
            with Image.open(path) as im:
                return np.asarray(im.convert("RGB"))
        except (OSError, ValueError) as e:
            raise VpnavError(f"floor map {path} of scan {self.scan} cannot be read ({e})") from None


def floor_image_path(root: str | os.PathLike, scan: str, floor: int) -> Path:
    """`{root}/floor_{floor}/{scan}_{floor}.png`; a VpnavError for a scan id that cannot name a file there."""
    return Path(root) / f"floor_{floor}" / f"{safe_name(scan, 'scan')}_{floor}.png"


def write_floor_image(root: str | os.PathLike, scan: str, floor: int, image: np.ndarray) -> Path:
    """Write one floor map PNG atomically."""
    path = floor_image_path(root, scan, floor)
    with atomic_path(path) as tmp:
        Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(tmp, format="PNG")
    return path


def merge_scan_entries(root: str | os.PathLike, scan: str, frame: MapFrame, floors: list[dict],
                       node2pix: dict[str, list]) -> None:
    """Add (or replace) one scan's entries in allScans_Node2pix.json and meta.json."""
    root = Path(root)
    all_n2p = read_json(root / NODE2PIX_FILE, "node2pix file") if (root / NODE2PIX_FILE).exists() else {}
    meta = read_json(root / META_FILE, "map meta file") if (root / META_FILE).exists() else {}
    all_n2p[scan] = node2pix
    meta[scan] = {**asdict(frame), "floors": floors}
    write_json(root / NODE2PIX_FILE, all_n2p)
    write_json(root / META_FILE, meta, indent=1)


def write_all_entries(root: str | os.PathLike, entries: dict[str, tuple[MapFrame, list[dict], dict]]) -> None:
    """Write allScans_Node2pix.json and meta.json for many scans at once: {scan: (frame, floors, n2p)}."""
    root = Path(root)
    write_json(root / NODE2PIX_FILE, {s: e[2] for s, e in entries.items()})
    write_json(root / META_FILE, {s: {**asdict(e[0]), "floors": e[1]} for s, e in entries.items()}, indent=1)


def merge_all_entries(root: str | os.PathLike, entries: dict[str, tuple[MapFrame, list[dict], dict]]) -> None:
    """Add (or replace) many scans' entries in allScans_Node2pix.json and meta.json, keeping the others."""
    root = Path(root)
    all_n2p = read_json(root / NODE2PIX_FILE, "node2pix file") if (root / NODE2PIX_FILE).exists() else {}
    meta = read_json(root / META_FILE, "map meta file") if (root / META_FILE).exists() else {}
    for scan, (frame, floors, node2pix) in entries.items():
        all_n2p[scan] = node2pix
        meta[scan] = {**asdict(frame), "floors": floors}
    write_json(root / NODE2PIX_FILE, all_n2p)
    write_json(root / META_FILE, meta, indent=1)


class MapStore:
    """Reads an LED-layout map folder; meta.json is optional (frames are then unknown)."""

    def __init__(self, root: str | os.PathLike, node2pix_path: str | os.PathLike | None = None):
        self.root = Path(root)
        if not self.root.is_dir():
            raise VpnavError(f"map folder not found: {self.root}")
        n2p_path = Path(node2pix_path) if node2pix_path else self.root / NODE2PIX_FILE
        self.node2pix = read_json(n2p_path, "node2pix file")
        if not isinstance(self.node2pix, dict):
            raise VpnavError(f"node2pix file {n2p_path}: expected {{scan: {{viewpoint: [[x, y], z, floor]}}}}")
        meta_path = self.root / META_FILE
        self.meta = read_json(meta_path, "map meta file") if meta_path.exists() else {}

    def scans(self) -> list[str]:
        return sorted(self.node2pix)

    def __getitem__(self, scan: str) -> ScanMaps:
        if scan not in self.node2pix:
            raise VpnavError(f"scan {scan} has no entry in the node2pix file of {self.root}")
        meta = self.meta.get(scan)
        if meta is not None:
            frame = MapFrame(**{k: meta[k] for k in ("x_min", "y_max", "mpp", "width", "height")})
            floors = meta["floors"]
        else:
            frame = None
            floor_ids = sorted({int(v[2]) for v in self.node2pix[scan].values()})
            floors = [{"index": k} for k in floor_ids]
        return ScanMaps(scan, frame, floors, self.node2pix[scan], self.root)
