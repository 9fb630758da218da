"""Top-view floor maps in LED's layout: floor_{k}/{scan}_{k}.png, allScans_Node2pix.json, meta.json.

The map frame (the pixel convention) and the floor images' files are vpnav.world.mapframe's.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from vpnav.errors import VpnavError
from vpnav.fileio import read_json, write_json
from vpnav.world.mapframe import MapFrame, floor_image_path

NODE2PIX_FILE = "allScans_Node2pix.json"
META_FILE = "meta.json"


@dataclass
class ScanMaps:
    """One scan's floor maps: frame, floor list (index, z_floor, z_ceiling) and node2pix."""

    scan: str
    frame: MapFrame | None  # None without meta.json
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
