"""View features in DUET's HDF5 layout, and the image encoders that make them from rendered pixels.

Layout: one HDF5 file; dataset `f"{scan}_{viewpoint}"` holds the (36, D) float32 features of that
viewpoint's panorama, view i as in MatterSim (12 * elevation row + heading step, view 12 facing heading 0).
DUET's released feature files use the same keys, so FeatureStore reads them as they are.

Encoders see pixels only, the RGB image and the depth image (a sensor image too), never a label:

- "pixstats" (default; no weights, no download) is a fixed 152-D descriptor of a view's appearance, built
  to let a navigation model match what it sees with the colours of a top-view map:
    * a 4 x 4 grid of cells, each with its mean CIE Lab colour (3), the spread of its lightness (1, texture
      and edges) and its mean log depth (1): 80 numbers that place colours and free space in the view;
    * a global joint RGB histogram with 4 x 4 x 4 bins, as square roots of the pixel fractions (64): which
      colours are present, independent of where;
    * the mean Lab colour of the bottom and of the top eighth of the image (6): the floor (what a top-view
      map shows) and the ceiling or wall tops;
    * the mean log depth of the whole view and its fraction of pixels without a hit (2).
  Lab is used because distances in it follow perceived colour differences better than RGB. Every group is
  standardised with fixed constants (about zero mean and unit spread on generated house interiors, measured
  once), so a feature never depends on other views or on the data set being built.
- "vit-b16": the CLS token of the last layer of a ViT-B/16 (768-D), e.g. a local copy of
  google/vit-base-patch16-224-in21k, loaded from a folder with local files only (nothing is downloaded).
  Views are resized to the model's input size and normalised as its preprocessor_config.json says
  (mean = std = 0.5 when there is none). Depth is not used.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Protocol

import cv2
import h5py
import numpy as np
from tqdm import tqdm

from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, read_json
from vpnav.render.raycast import Renderer
from vpnav.world.geometry import NUM_VIEWS
from vpnav.world.scene import Scene


def feature_key(scan: str, viewpoint: str) -> str:
    """The HDF5 dataset name of a viewpoint's features (DUET's layout)."""
    return f"{scan}_{viewpoint}"


# --- HDF5 files -------------------------------------------------------------------------------------


class FeatureWriter:
    """Writes a feature file atomically: datasets go to a temporary file beside `path`, renamed on success.

        with FeatureWriter(path) as writer:
            writer.add(scan, viewpoint, features)  # (36, D)
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.dim: int | None = None
        self._stack = contextlib.ExitStack()
        self._file: h5py.File | None = None

    def __enter__(self) -> FeatureWriter:
        tmp = self._stack.enter_context(atomic_path(self.path))
        self._file = self._stack.enter_context(h5py.File(tmp, "w"))
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> bool | None:
        self._file = None
        return self._stack.__exit__(exc_type, exc, traceback)

    def add(self, scan: str, viewpoint: str, features: np.ndarray) -> None:
        """Store one viewpoint's (36, D) features as float32."""
        self.add_key(feature_key(scan, viewpoint), features)

    def add_key(self, key: str, features: np.ndarray) -> None:
        if self._file is None:
            raise VpnavError(f"feature file {self.path} is not open: add features inside `with FeatureWriter(...)`")
        features = np.asarray(features, dtype=np.float32)
        if features.ndim != 2 or features.shape[0] != NUM_VIEWS:
            raise VpnavError(f"features of {key} must have shape (36, D), got {features.shape}")
        if self.dim is None:
            self.dim = features.shape[1]
        elif features.shape[1] != self.dim:
            raise VpnavError(f"features of {key} have dimension {features.shape[1]}, the file holds {self.dim}")
        if key in self._file:
            raise VpnavError(f"feature key {key} is written twice to {self.path}")
        self._file.create_dataset(key, data=features)


def write_features(path: str | os.PathLike, scan: str, features: dict[str, np.ndarray]) -> Path:
    """Write {viewpoint: (36, D)} of one scan to a new file at `path`, atomically."""
    with FeatureWriter(path) as writer:
        for viewpoint, array in features.items():
            writer.add(scan, viewpoint, array)
    return Path(path)


def merge_feature_parts(parts: Iterable[str | os.PathLike], out: str | os.PathLike) -> Path:
    """Merge per-scan part files into one feature file (atomically); a key in two parts is an error."""
    with FeatureWriter(out) as writer:
        for part in parts:
            part = Path(part)
            if not part.is_file():
                raise VpnavError(f"feature part file not found: {part}")
            with _open_h5(part) as f:
                for key in f:
                    writer.add_key(key, f[key][...])
    return Path(out)


def _open_h5(path: Path) -> h5py.File:
    try:
        return h5py.File(path, "r")
    except OSError as e:
        raise VpnavError(f"feature file {path} cannot be read as HDF5 ({e})") from None


class FeatureStore:
    """Lazy reader of a DUET-layout feature file; the file opens on first use (again in a forked child).

    With `cache` (the default) every array read is kept in memory, as DUET does.
    """

    def __init__(self, path: str | os.PathLike, cache: bool = True):
        self.path = Path(path)
        if not self.path.is_file():
            raise VpnavError(f"feature file not found: {self.path}")
        self.cache = cache
        self._cached: dict[str, np.ndarray] = {}
        self._file: h5py.File | None = None
        self._pid: int | None = None

    @property
    def file(self) -> h5py.File:
        if self._file is None or self._pid != os.getpid():
            self._file = _open_h5(self.path)
            self._pid = os.getpid()
        return self._file

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        """(36, D) float32 features of one viewpoint; a VpnavError naming the key when it is missing."""
        key = feature_key(scan, viewpoint)
        if key in self._cached:
            return self._cached[key]
        if key not in self.file:
            raise VpnavError(f"no features for {key} (scan {scan}, viewpoint {viewpoint}) in {self.path}")
        array = np.asarray(self.file[key][...], dtype=np.float32)
        if self.cache:
            self._cached[key] = array
        return array

    def __contains__(self, key: str) -> bool:
        """Whether the file holds dataset `key` (a feature_key(scan, viewpoint))."""
        return key in self.file

    def __len__(self) -> int:
        return len(self.file)

    def keys(self) -> list[str]:
        return list(self.file.keys())

    @property
    def dim(self) -> int:
        """Feature dimension D (read from the first dataset)."""
        first = next(iter(self.file), None)
        if first is None:
            raise VpnavError(f"feature file {self.path} is empty")
        return int(self.file[first].shape[-1])

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


# --- encoders ---------------------------------------------------------------------------------------


class Encoder(Protocol):
    """Maps views to feature vectors from their pixels only."""

    dim: int

    def encode(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """rgb (N, H, W, 3) uint8 and depth (N, H, W) metres -> (N, dim) float32."""
        ...


def _check_views(rgb: np.ndarray, depth: np.ndarray, min_side: int = 1) -> None:
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise VpnavError(f"views must be (N, H, W, 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    if depth.shape != rgb.shape[:3]:
        raise VpnavError(f"depth images {depth.shape} do not match the RGB views {rgb.shape[:3]}")
    if min(rgb.shape[1:3]) < min_side:
        raise VpnavError(f"views must be at least {min_side} x {min_side} pixels, got {rgb.shape[1:3]}")


class PixStatsEncoder:
    """The 152-D "pixstats" descriptor described in the module docstring."""

    GRID = 4
    HIST_BINS = 4
    STRIP = 8  # the floor and ceiling strips are the bottom and top 1 / STRIP of the image
    dim = GRID * GRID * 5 + HIST_BINS**3 + 6 + 2
    # Standardisation: centre and scale of each group, measured once on generated (mp3d-style) house interiors.
    LAB_CENTER = np.array([60.0, 0.0, 6.0])
    LAB_SCALE = np.array([16.0, 6.0, 7.0])
    SPREAD_CENTER, SPREAD_SCALE = 6.0, 5.0  # lightness standard deviation within a cell
    LOG_DEPTH_CENTER, LOG_DEPTH_SCALE = 1.0, 0.35  # log(1 + depth in metres)
    HIST_CENTER, HIST_SCALE = 0.04, 0.12  # square root of a bin's pixel fraction
    MISS_SCALE = 0.25  # fraction of pixels without a hit

    def encode(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        rgb, depth = np.asarray(rgb), np.asarray(depth, dtype=np.float32)
        _check_views(rgb, depth, min_side=max(self.GRID, self.STRIP))
        n, h, w, _ = rgb.shape
        lab = cv2.cvtColor(rgb.reshape(n * h, w, 3).astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab).reshape(n, h, w, 3)
        log_depth = np.log1p(depth)
        channels = np.concatenate([lab, lab[..., :1] ** 2, log_depth[..., None]], -1)  # L, a, b, L^2, log d
        cells = self._cell_means(channels)  # (n, 4, 4, 5)
        lightness_spread = np.sqrt(np.maximum(cells[..., 3] - cells[..., 0] ** 2, 0.0))
        grid = np.concatenate([
            (cells[..., :3] - self.LAB_CENTER) / self.LAB_SCALE,
            (lightness_spread[..., None] - self.SPREAD_CENTER) / self.SPREAD_SCALE,
            (cells[..., 4:5] - self.LOG_DEPTH_CENTER) / self.LOG_DEPTH_SCALE,
        ], -1).reshape(n, -1)
        strip = max(h // self.STRIP, 1)
        floor = lab[:, -strip:].mean((1, 2))
        ceiling = lab[:, :strip].mean((1, 2))
        strips = np.concatenate([floor, ceiling], 1)
        strips = (strips - np.tile(self.LAB_CENTER, 2)) / np.tile(self.LAB_SCALE, 2)
        overall = np.column_stack([(log_depth.mean((1, 2)) - self.LOG_DEPTH_CENTER) / self.LOG_DEPTH_SCALE,
                                   (depth <= 0).mean((1, 2)) / self.MISS_SCALE])
        histogram = (self._histogram(rgb) - self.HIST_CENTER) / self.HIST_SCALE
        features = np.concatenate([grid, histogram, strips, overall], 1)
        return features.astype(np.float32)

    def _cell_means(self, channels: np.ndarray) -> np.ndarray:
        """(N, H, W, C) -> (N, GRID, GRID, C) means over a GRID x GRID partition (cells differ by <= 1 pixel)."""
        _, h, w, _ = channels.shape
        rows = np.linspace(0, h, self.GRID + 1).astype(int)
        cols = np.linspace(0, w, self.GRID + 1).astype(int)
        sums = np.add.reduceat(np.add.reduceat(channels, rows[:-1], axis=1), cols[:-1], axis=2)
        counts = np.diff(rows)[:, None] * np.diff(cols)[None, :]
        return sums / counts[None, :, :, None]

    def _histogram(self, rgb: np.ndarray) -> np.ndarray:
        """(N, HIST_BINS^3) square roots of the fractions of pixels in each joint RGB bin."""
        n = len(rgb)
        bins = self.HIST_BINS
        q = (rgb.reshape(n, -1, 3).astype(np.int32) * bins) >> 8
        index = (q[..., 0] * bins + q[..., 1]) * bins + q[..., 2]
        index += (np.arange(n, dtype=np.int32) * bins**3)[:, None]
        counts = np.bincount(index.ravel(), minlength=n * bins**3).reshape(n, bins**3)
        return np.sqrt(counts / q.shape[1])


class ViTEncoder:
    """CLS token of the last layer of a local Hugging Face ViT checkpoint (768-D for ViT-B/16)."""

    def __init__(self, folder: str | os.PathLike, device: str = "cpu", batch_size: int = 64):
        import torch
        from transformers import ViTModel

        folder = Path(folder)
        if not (folder / "config.json").is_file():
            raise VpnavError(f"ViT weights folder {folder} not found or without config.json "
                             "(save a local copy of google/vit-base-patch16-224-in21k there)")
        try:
            self.model = ViTModel.from_pretrained(folder, local_files_only=True, add_pooling_layer=False)
        except (OSError, ValueError) as e:
            raise VpnavError(f"cannot load a ViT from {folder} ({e})") from None
        self.model.eval().to(device)
        self.device = device
        self.batch_size = batch_size
        self.dim = int(self.model.config.hidden_size)
        image_size = self.model.config.image_size
        if not isinstance(image_size, int):
            raise VpnavError(f"ViT at {folder}: expected one image_size for square inputs, got {image_size}")
        self.size = image_size
        mean, std = [0.5] * 3, [0.5] * 3
        preprocessor = folder / "preprocessor_config.json"
        if preprocessor.is_file():
            config = json.loads(preprocessor.read_text())
            mean, std = config.get("image_mean", mean), config.get("image_std", std)
        self._mean = torch.tensor(mean, dtype=torch.float32, device=device).view(1, 3, 1, 1)
        self._std = torch.tensor(std, dtype=torch.float32, device=device).view(1, 3, 1, 1)

    def encode(self, rgb: np.ndarray, depth: np.ndarray) -> np.ndarray:
        import torch
        from torch.nn.functional import interpolate

        rgb = np.asarray(rgb)
        _check_views(rgb, np.asarray(depth))
        out = np.empty((len(rgb), self.dim), np.float32)
        with torch.no_grad():
            for start in range(0, len(rgb), self.batch_size):
                batch = torch.from_numpy(rgb[start:start + self.batch_size]).to(self.device)
                x = batch.permute(0, 3, 1, 2).float() / 255.0
                x = interpolate(x, size=(self.size, self.size), mode="bilinear", align_corners=False)
                x = (x - self._mean) / self._std
                cls = self.model(pixel_values=x).last_hidden_state[:, 0]
                out[start:start + len(batch)] = cls.float().cpu().numpy()
        return out


def _pixstats(weights: str | None, device: str) -> Encoder:
    if weights is not None:
        raise VpnavError("the pixstats encoder takes no weights")
    return PixStatsEncoder()


def _vit_b16(weights: str | None, device: str) -> Encoder:
    if weights is None:
        raise VpnavError("the vit-b16 encoder needs a weights folder (a local google/vit-base-patch16-224-in21k)")
    return ViTEncoder(weights, device)


# name -> factory(weights, device); add an entry to plug in another encoder.
ENCODERS: dict[str, Callable[[str | None, str], Encoder]] = {"pixstats": _pixstats, "vit-b16": _vit_b16}


def get_encoder(name: str, weights: str | None = None, device: str = "cpu") -> Encoder:
    """An encoder by name ("pixstats" or "vit-b16"); `weights` is a local folder where the encoder needs one."""
    if name not in ENCODERS:
        raise VpnavError(f"unknown image encoder {name!r}: choose from {', '.join(ENCODERS)}")
    return ENCODERS[name](weights, device)


# --- panoramas to features --------------------------------------------------------------------------


def world_encoder(data_dir: str | os.PathLike, device: str = "cpu") -> Encoder:
    """The view encoder a world's features were made with (its manifest.json's encoder; pixstats without one), for
    features computed on the fly (the continuous setting's views)."""
    manifest = Path(data_dir) / "manifest.json"
    settings = read_json(manifest, "world manifest").get("config", {}) if manifest.is_file() else {}
    return get_encoder(settings.get("encoder", "pixstats"), settings.get("encoder_weights"), device)


def _chunks(n: int, size: int) -> Iterator[slice]:
    for start in range(0, n, size):
        yield slice(start, min(start + size, n))


def encode_scene_panoramas(scene: Scene, encoder: Encoder, size: int = 64, out_path: str | os.PathLike | None = None,
                           panoramas_per_batch: int = 8, renderer: Renderer | None = None) -> dict[str, np.ndarray]:
    """Render the 36-view panorama (view 12 at heading 0) of every viewpoint of scene.graph and encode it.

    Panoramas are rendered `panoramas_per_batch` at a time in one renderer call each, as size x size views.
    Returns {viewpoint: (36, D) float32}; with `out_path` also writes them there (DUET layout, atomically).
    """
    if scene.graph is None:
        raise VpnavError(f"scene {scene.scan} has no navigation graph whose panoramas to encode")
    graph = scene.graph
    renderer = renderer or Renderer(scene)
    features: dict[str, np.ndarray] = {}
    batches = list(_chunks(len(graph), panoramas_per_batch))
    for batch in tqdm(batches, desc=f"panoramas {scene.scan}", unit="batch", disable=None, leave=False):
        rgb, depth = renderer.panoramas(graph.positions[batch], 0.0, (size, size))
        p = len(rgb)
        encoded = encoder.encode(rgb.reshape(p * NUM_VIEWS, size, size, 3), depth.reshape(p * NUM_VIEWS, size, size))
        for viewpoint, array in zip(graph.ids[batch], encoded.reshape(p, NUM_VIEWS, -1), strict=True):
            features[viewpoint] = array
    if out_path is not None:
        write_features(out_path, scene.scan, features)
    return features
