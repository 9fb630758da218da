"""`vpnav render`: the 36-view panorama of one viewpoint as a single picture.

The sheet has 3 rows of 12 views with thin gaps: the top row looks up (+30 deg, views 24-35), the middle
one at the horizon (views 12-23), the bottom one down (-30 deg, views 0-11); headings grow to the right,
starting at --heading. Each view carries its MatterSim index in its top-left corner.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from vpnav.cli.args import existing_dir, positive_int
from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, check_output_path
from vpnav.world.geometry import NUM_HEADINGS, NUM_VIEWS

GAP = 2
GAP_COLOR = 255
LABEL_MIN_SIZE = 32  # views smaller than this carry no index label


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("render", help="write the 36-view panorama of a viewpoint as one picture")
    parser.add_argument("--data", type=existing_dir, required=True,
                        help="dataset folder with scenes/ and connectivity/ (VPN-Synth layout)")
    parser.add_argument("--scan", required=True, help="scan id")
    parser.add_argument("--viewpoint", required=True, help="viewpoint id")
    parser.add_argument("--out", type=Path, required=True, help="PNG file to write")
    parser.add_argument("--size", type=positive_int, default=128, help="side of each square view in px (default 128)")
    parser.add_argument("--heading", type=float, default=0.0, help="heading of view 12 in degrees (default 0)")
    parser.set_defaults(func=run)


def panorama_sheet(rgb: np.ndarray, gap: int = GAP, labels: bool = True) -> np.ndarray:
    """(36, H, W, 3) views -> one image of 3 rows x 12 columns, the upward row on top."""
    if rgb.shape[0] != NUM_VIEWS:
        raise VpnavError(f"a panorama has {NUM_VIEWS} views, got {rgb.shape[0]}")
    _, h, w, _ = rgb.shape
    rows = NUM_VIEWS // NUM_HEADINGS
    sheet = np.full((rows * h + (rows - 1) * gap, NUM_HEADINGS * w + (NUM_HEADINGS - 1) * gap, 3), GAP_COLOR, np.uint8)
    scale = h / 256.0
    for i in range(NUM_VIEWS):
        row, col = rows - 1 - i // NUM_HEADINGS, i % NUM_HEADINGS
        y, x = row * (h + gap), col * (w + gap)
        sheet[y:y + h, x:x + w] = rgb[i]
        if labels and min(h, w) >= LABEL_MIN_SIZE:
            origin = (x + max(2, w // 32), y + max(10, int(28 * scale)))
            for color, thickness in (((0, 0, 0), 3), ((255, 255, 255), 1)):
                cv2.putText(sheet, str(i), origin, cv2.FONT_HERSHEY_SIMPLEX, max(0.3, scale), color, thickness,
                            cv2.LINE_AA)
    return sheet


def run(args: argparse.Namespace) -> int:
    from vpnav.render.raycast import Renderer
    from vpnav.world.graph import load_graph
    from vpnav.world.meshio import load_scene

    check_output_path(args.out, folder=False, what="output file")
    scene = load_scene(args.data / "scenes", args.scan)
    graph = load_graph(args.data / "connectivity", args.scan)
    position = graph.positions[graph.idx(args.viewpoint)]
    rgb, _ = Renderer(scene).panorama(position, np.radians(args.heading), size=(args.size, args.size))
    sheet = panorama_sheet(rgb)
    try:
        with atomic_path(args.out) as tmp:
            Image.fromarray(sheet).save(tmp, format="PNG")
    except OSError as e:
        raise VpnavError(f"cannot write {args.out} ({e})") from None
    print(f"wrote {args.out} ({sheet.shape[1]} x {sheet.shape[0]} px)")
    return 0
