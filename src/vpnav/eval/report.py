"""Evaluation reports: the markdown table of averaged metrics and trajectory pictures on the floor maps."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vpnav.data.maps import ScanMaps
from vpnav.errors import VpnavError, shorten
from vpnav.eval.metrics import METRICS
from vpnav.fileio import atomic_path

REFERENCE_COLOR = "#1f77ff"
PREDICTED_COLOR = "#ff7f0e"
PICTURE_MARGIN = 40  # pixels of map around the paths
MIN_PICTURE_SIDE = 160  # pixels


def metrics_table(averages: Mapping[str, float], keys: Sequence[str] = METRICS) -> str:
    """A one-row markdown table of the averaged metrics `keys` (TL, NE in metres, the rest in percent)."""
    head = "| " + " | ".join(keys) + " | episodes |"
    rule = "|" + "---:|" * (len(keys) + 1)
    row = "| " + " | ".join(f"{averages[key]:.2f}" for key in keys) + f" | {int(averages['episodes'])} |"
    return "\n".join([head, rule, row])


def write_metrics_markdown(path: str | os.PathLike, averages: Mapping[str, float], title: str, command: str = "",
                           options: Mapping[str, str] | None = None, keys: Sequence[str] = METRICS,
                           notes: Sequence[str] = ()) -> None:
    """metrics.md: title, the table, ``notes`` (lines), the options and the command that produced it
    (atomically)."""
    lines = [f"# {title}", "", metrics_table(averages, keys), ""]
    for note in notes:
        lines += [note, ""]
    if options:
        lines += ["Options: " + ", ".join(f"{k} {v}" for k, v in options.items()), ""]
    if command:
        lines += ["Command:", "", "```", command, "```", ""]
    with atomic_path(path) as tmp:
        Path(tmp).write_text("\n".join(lines))


def _pixels(scan_maps: ScanMaps, path: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) pixel positions and (n,) floors of a viewpoint path, from the scan's node2pix."""
    uv, floors = np.zeros((len(path), 2)), np.zeros(len(path), int)
    for i, vp in enumerate(path):
        entry = scan_maps.node2pix.get(vp)
        if entry is None:
            raise VpnavError(f"viewpoint {shorten(vp)} of scan {scan_maps.scan} is missing from node2pix")
        uv[i], floors[i] = entry[0], int(entry[2])
    return uv, floors


def _on_floor(uv: np.ndarray, floors: np.ndarray, floor: int) -> np.ndarray:
    """The path's pixels with NaN at viewpoints of other floors, so lines break where the path leaves the floor."""
    return np.where((floors == floor)[:, None], uv, np.nan)


def _crop_box(points: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    lo = points.min(0) - PICTURE_MARGIN
    hi = points.max(0) + PICTURE_MARGIN
    grow = np.maximum(MIN_PICTURE_SIDE - (hi - lo), 0) / 2
    lo, hi = lo - grow, hi + grow
    x0, y0 = (int(v) for v in np.clip(np.floor(lo), 0, [width - 1, height - 1]))
    x1, y1 = (int(v) for v in np.clip(np.ceil(hi), [x0 + 1, y0 + 1], [width, height]))
    return x0, y0, x1, y1


def write_trajectory_picture(path: str | os.PathLike, scan_maps: ScanMaps, reference: Sequence[str],
                             predicted: Sequence[str], title: str = "") -> None:
    """A PNG with one panel per floor either path touches: the floor map cropped around both paths, the
    reference and the predicted trajectory in two colours, the start and the goal marked."""
    ref_uv, ref_floor = _pixels(scan_maps, reference)
    pred_uv, pred_floor = _pixels(scan_maps, predicted)
    _draw_paths(path, scan_maps, (ref_uv, ref_floor), (pred_uv, pred_floor), title, "--o")


def write_metric_trajectory_picture(path: str | os.PathLike, scan_maps: ScanMaps, reference: np.ndarray,
                                    predicted: np.ndarray, title: str = "") -> None:
    """write_trajectory_picture for metric paths (K, 3) of the continuous setting, placed on the floor maps by
    their frame and floor heights."""
    frame = scan_maps.frame
    if frame is None:
        raise VpnavError(f"the maps of scan {scan_maps.scan} have no frame, so metric paths cannot be drawn")
    heights = np.array([f["z_floor"] for f in scan_maps.floors], np.float64)
    indices = np.array([f["index"] for f in scan_maps.floors])

    def placed(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        points = np.asarray(points, np.float64)
        floors = indices[np.abs(points[:, 2:3] - heights[None]).argmin(1)]
        return frame.to_pixels(points[:, :2]), floors

    _draw_paths(path, scan_maps, placed(reference), placed(predicted), title, "--")


def _draw_paths(path: str | os.PathLike, scan_maps: ScanMaps, reference: tuple[np.ndarray, np.ndarray],
                predicted: tuple[np.ndarray, np.ndarray], title: str, predicted_style: str) -> None:
    (ref_uv, ref_floor), (pred_uv, pred_floor) = reference, predicted
    floors = list(dict.fromkeys([*ref_floor.tolist(), *pred_floor.tolist()]))
    figure = Figure(figsize=(4.5 * len(floors), 4.8), dpi=100)
    FigureCanvasAgg(figure)
    for k, floor in enumerate(floors):
        ax = figure.add_subplot(1, len(floors), k + 1)
        image = scan_maps.floor_image(floor)
        points = np.concatenate([ref_uv[ref_floor == floor], pred_uv[pred_floor == floor]])
        x0, y0, x1, y1 = _crop_box(points, image.shape[1], image.shape[0])
        ax.imshow(image[y0:y1, x0:x1], extent=(x0 - 0.5, x1 - 0.5, y1 - 0.5, y0 - 0.5), interpolation="nearest")
        ref = _on_floor(ref_uv, ref_floor, floor)
        pred = _on_floor(pred_uv, pred_floor, floor)
        ax.plot(ref[:, 0], ref[:, 1], "-o", color=REFERENCE_COLOR, lw=2.5, ms=4, label="reference")
        ax.plot(pred[:, 0], pred[:, 1], predicted_style, color=PREDICTED_COLOR, lw=1.8, ms=3, label="predicted")
        if ref_floor[0] == floor:
            ax.plot(*ref_uv[0], "s", color="white", mec="black", ms=9, label="start")
        if ref_floor[-1] == floor:
            ax.plot(*ref_uv[-1], "*", color="yellow", mec="black", ms=14, label="goal")
        if pred_floor[-1] == floor:
            ax.plot(*pred_uv[-1], "X", color=PREDICTED_COLOR, mec="black", ms=9, label="stop")
        ax.set_title(f"floor {floor}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.legend(loc="best", fontsize=7, framealpha=0.8)
    if title:
        figure.suptitle(title, fontsize=10)
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png")
