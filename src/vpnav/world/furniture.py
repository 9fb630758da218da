"""Furniture for the procedural houses: shapes made of boxes and vertical cylinders, and their placement.

Every kind is built in its own frame (x in [-w/2, w/2], y in [0, d], z up, back at y = d, front facing -y) and
placed turned by a multiple of 90 degrees, so boxes stay axis-aligned. A room is furnished by a short program
(PROGRAMS); a placement is kept only if it stays out of the keep-out zones and the room stays navigable for an
agent of radius AGENT_RADIUS (docs/architecture.md, "Procedural houses and furniture").
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import ndimage

Color = tuple[int, int, int]
AGENT_RADIUS = 0.3
GRID_RES = 0.1
CLEARANCE = AGENT_RADIUS + GRID_RES  # obstacles are grown by this much, so the grid never overrates a gap
MIN_FREE_FRACTION = 0.45  # share of the empty room's free space that must stay free and reachable
WALL_GAP = 0.02  # furniture stands this far off the wall

WHITE: Color = (236, 236, 232)
DARK: Color = (40, 40, 44)
METAL: Color = (150, 152, 156)
GREEN: Color = (64, 120, 58)


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle in plan view, x0 <= x1 and y0 <= y1."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def width(self) -> float:
        return self.x1 - self.x0

    @property
    def depth(self) -> float:
        return self.y1 - self.y0

    @property
    def area(self) -> float:
        return self.width * self.depth

    @property
    def center(self) -> tuple[float, float]:
        return (self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2

    def inset(self, d: float) -> Rect:
        """The rectangle shrunk by d on every side (grown when d < 0)."""
        return Rect(self.x0 + d, self.y0 + d, self.x1 - d, self.y1 - d)

    def overlaps(self, other: Rect, eps: float = 1e-6) -> bool:
        """Whether the interiors intersect (touching edges do not count)."""
        return (self.x0 < other.x1 - eps and other.x0 < self.x1 - eps
                and self.y0 < other.y1 - eps and other.y0 < self.y1 - eps)

    def contains(self, other: Rect, eps: float = 1e-6) -> bool:
        return (self.x0 <= other.x0 + eps and self.y0 <= other.y0 + eps
                and other.x1 <= self.x1 + eps and other.y1 <= self.y1 + eps)

    def minus(self, hole: Rect) -> list[Rect]:
        """This rectangle less `hole`, as up to four disjoint rectangles."""
        if not self.overlaps(hole):
            return [self]
        hx0, hy0 = max(hole.x0, self.x0), max(hole.y0, self.y0)
        hx1, hy1 = min(hole.x1, self.x1), min(hole.y1, self.y1)
        pieces = [Rect(self.x0, self.y0, hx0, self.y1), Rect(hx1, self.y0, self.x1, self.y1),
                  Rect(hx0, self.y0, hx1, hy0), Rect(hx0, hy1, hx1, self.y1)]
        return [p for p in pieces if p.width > 1e-6 and p.depth > 1e-6]

    def as_list(self) -> list[float]:
        return [round(float(v), 4) for v in (self.x0, self.y0, self.x1, self.y1)]


@dataclass
class Shape:
    """Boxes (x0, y0, z0, x1, y1, z1) and vertical cylinders (cx, cy, z0, z1, r), each with an RGB colour."""

    boxes: list[tuple[float, ...]] = field(default_factory=list)
    box_colors: list[Color] = field(default_factory=list)
    cylinders: list[tuple[float, ...]] = field(default_factory=list)
    cylinder_colors: list[Color] = field(default_factory=list)

    def box(self, x0: float, y0: float, z0: float, x1: float, y1: float, z1: float, color: Color) -> None:
        self.boxes.append((x0, y0, z0, x1, y1, z1))
        self.box_colors.append(color)

    def cylinder(self, cx: float, cy: float, z0: float, z1: float, r: float, color: Color) -> None:
        self.cylinders.append((cx, cy, z0, z1, r))
        self.cylinder_colors.append(color)

    def placed(self, rotation: np.ndarray, offset: np.ndarray) -> Shape:
        """This shape turned by the 2x2 integer rotation and moved by offset (plan view)."""
        out = Shape(box_colors=list(self.box_colors), cylinder_colors=list(self.cylinder_colors))
        if self.boxes:
            b = np.asarray(self.boxes)
            corners = np.stack([b[:, [0, 1]], b[:, [3, 4]]], 1) @ rotation.T + offset  # (n, 2, 2)
            lo, hi = corners.min(1), corners.max(1)
            out.boxes = [tuple(v) for v in np.column_stack([lo, b[:, 2], hi, b[:, 5]])]
        if self.cylinders:
            c = np.asarray(self.cylinders)
            centers = c[:, :2] @ rotation.T + offset
            out.cylinders = [tuple(v) for v in np.column_stack([centers, c[:, 2:]])]
        return out


def as_color(channels: Iterable[float]) -> Color:
    """Three channel values (truncated to int) as a Color."""
    r, g, b = (int(c) for c in channels)
    return r, g, b


def _random_color(rng: np.random.Generator, lo: int, hi: int) -> Color:
    return as_color(rng.integers(lo, hi, 3))


def _shade(color: Color, factor: float) -> Color:
    return as_color(np.clip(c * factor, 0, 255) for c in color)


# --- shapes, in the local frame (front at y = 0, back at y = d) ---------------------------------------------


def _legs(s: Shape, w: float, d: float, h: float, size: float, color: Color, inset: float = 0.03) -> None:
    for x in (-w / 2 + inset, w / 2 - inset - size):
        for y in (inset, d - inset - size):
            s.box(x, y, 0, x + size, y + size, h, color)


def _bed(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0, 0, w / 2, d - 0.06, 0.3, c)
    s.box(-w / 2, d - 0.06, 0, w / 2, d, 0.95, _shade(c, 0.85))
    s.box(-w / 2 + 0.03, 0.03, 0.3, w / 2 - 0.03, d - 0.08, h, WHITE)
    blanket = _random_color(rng, 60, 200)
    s.box(-w / 2 + 0.01, 0.01, h - 0.05, w / 2 - 0.01, 0.62 * d, h + 0.03, blanket)
    n_pillows = 2 if w > 1.2 else 1
    pw = (w - 0.2) / n_pillows
    for k in range(n_pillows):
        x0 = -w / 2 + 0.1 + k * pw
        s.box(x0 + 0.03, d - 0.5, h, x0 + pw - 0.03, d - 0.14, h + 0.12, (245, 245, 240))


def _nightstand(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0, 0, w / 2, d, h - 0.03, c)
    s.box(-w / 2 - 0.01, -0.01, h - 0.03, w / 2 + 0.01, d, h, _shade(c, 1.15))
    s.box(-w / 2 + 0.04, -0.01, h - 0.2, w / 2 - 0.04, 0.0, h - 0.08, _shade(c, 0.8))
    s.cylinder(0.0, d / 2, h, h + 0.3, 0.05, METAL)
    s.cylinder(0.0, d / 2, h + 0.3, h + 0.48, 0.13, (240, 226, 190))


def _wardrobe(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0.02, 0, w / 2, d, h, c)
    doors = 2 if w < 1.3 else 3
    for k in range(doors):
        x0 = -w / 2 + k * w / doors
        s.box(x0 + 0.01, 0.0, 0.05, x0 + w / doors - 0.01, 0.02, h - 0.05, _shade(c, 1.08))
        hx = x0 + (w / doors - 0.06 if k % 2 == 0 else 0.04)
        s.box(hx, -0.03, h / 2 - 0.15, hx + 0.02, 0.0, h / 2 + 0.15, METAL)


def _toilet(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, d - 0.2, 0.35, w / 2, d, h, c)
    s.box(-w / 2 + 0.03, d - 0.19, h, w / 2 - 0.03, d - 0.01, h + 0.03, _shade(c, 0.95))
    bowl_y = (d - 0.2) / 2 + 0.02
    s.cylinder(0.0, bowl_y + 0.05, 0.0, 0.3, 0.12, c)
    s.cylinder(0.0, bowl_y, 0.3, 0.4, w / 2 - 0.01, c)
    s.box(-0.08, d - 0.25, 0.25, 0.08, d - 0.19, 0.38, c)
    s.cylinder(0.0, bowl_y, 0.4, 0.42, w / 2 - 0.03, _shade(c, 0.9))


def _sink(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0.03, 0, w / 2, d, h - 0.05, c)
    s.box(-w / 2 - 0.01, 0.0, h - 0.05, w / 2 + 0.01, d, h, WHITE)
    s.cylinder(0.0, d * 0.45, h, h + 0.02, min(w, d) * 0.33, (210, 222, 230))
    s.cylinder(0.0, d - 0.06, h, h + 0.22, 0.02, METAL)
    s.box(-0.015, d * 0.45 + min(w, d) * 0.2, h + 0.18, 0.015, d - 0.05, h + 0.22, METAL)


def _bathtub(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    rim = 0.08
    s.box(-w / 2, 0, 0, w / 2, rim, h, c)
    s.box(-w / 2, d - rim, 0, w / 2, d, h, c)
    s.box(-w / 2, rim, 0, -w / 2 + rim, d - rim, h, c)
    s.box(w / 2 - rim, rim, 0, w / 2, d - rim, h, c)
    s.box(-w / 2 + rim, rim, 0, w / 2 - rim, d - rim, 0.15, (200, 216, 226))
    s.cylinder(w / 2 - 0.15, d - 0.04, h, h + 0.12, 0.025, METAL)


def _seat_back_and_arms(s: Shape, w: float, d: float, h: float, c: Color, arm: float, back: float, seat: float,
                        seat_shade: float) -> None:
    """The upholstered frame of a sofa or an armchair: seat block, full-height back, two 0.6 m arms."""
    s.box(-w / 2 + arm, 0.02, 0, w / 2 - arm, d - back, seat, _shade(c, seat_shade))
    s.box(-w / 2, d - back, 0, w / 2, d, h, c)
    s.box(-w / 2, 0, 0, -w / 2 + arm, d - back, 0.6, c)
    s.box(w / 2 - arm, 0, 0, w / 2, d - back, 0.6, c)


def _sofa(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    arm = 0.18
    _seat_back_and_arms(s, w, d, h, c, arm=arm, back=0.2, seat=0.38, seat_shade=0.9)
    seats = 3 if w > 2.0 else 2
    cw = (w - 2 * arm) / seats
    for k in range(seats):
        x0 = -w / 2 + arm + k * cw
        s.box(x0 + 0.01, 0.02, 0.38, x0 + cw - 0.01, d - 0.22, 0.48, _shade(c, 1.12))


def _table(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0, h - 0.04, w / 2, d, h, c)
    _legs(s, w, d, h - 0.04, 0.05, _shade(c, 0.8), inset=0.05)


def _chair(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    seat = 0.45
    s.box(-w / 2, 0, seat - 0.04, w / 2, d, seat, c)
    _legs(s, w, d, seat - 0.04, 0.035, _shade(c, 0.75), inset=0.01)
    s.box(-w / 2, d - 0.05, seat, w / 2, d, h, _shade(c, 0.9))


def _armchair(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    _seat_back_and_arms(s, w, d, h, c, arm=0.14, back=0.16, seat=0.45, seat_shade=1.1)


def _desk(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0, h - 0.03, w / 2, d, h, c)
    s.box(-w / 2, 0.05, 0, -w / 2 + 0.03, d, h - 0.03, _shade(c, 0.8))
    s.box(w / 2 - 0.42, 0.05, 0, w / 2, d, h - 0.03, _shade(c, 0.9))
    s.box(w / 2 - 0.4, 0.04, 0.45, w / 2 - 0.02, 0.05, 0.6, _shade(c, 0.7))
    s.box(-0.3, d - 0.12, h, 0.3, d - 0.09, h + 0.36, DARK)
    s.box(-0.06, d - 0.2, h, 0.06, d - 0.04, h + 0.02, DARK)


def _cabinet(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0.02, 0.08, w / 2, d, h - 0.04, c)
    s.box(-w / 2 + 0.03, 0.05, 0, w / 2 - 0.03, d, 0.08, _shade(c, 0.5))
    s.box(-w / 2 - 0.01, 0.0, h - 0.04, w / 2 + 0.01, d, h, _shade(c, 0.7) if h < 1.0 else c)
    units = max(1, int(round(w / 0.5)))
    uw = w / units
    for k in range(units):
        x0 = -w / 2 + k * uw
        s.box(x0 + 0.01, 0.0, 0.1, x0 + uw - 0.01, 0.02, h - 0.07, _shade(c, 1.1))
        s.box(x0 + uw / 2 - 0.06, -0.02, h - 0.16, x0 + uw / 2 + 0.06, 0.0, h - 0.14, METAL)


def _refrigerator(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0.02, 0, w / 2, d, h, c)
    split = h * 0.62
    s.box(-w / 2 + 0.01, 0.0, 0.02, w / 2 - 0.01, 0.02, split - 0.01, _shade(c, 1.05))
    s.box(-w / 2 + 0.01, 0.0, split + 0.01, w / 2 - 0.01, 0.02, h - 0.02, _shade(c, 1.05))
    s.box(w / 2 - 0.08, -0.04, split - 0.5, w / 2 - 0.05, 0.0, split - 0.1, METAL)
    s.box(w / 2 - 0.08, -0.04, split + 0.1, w / 2 - 0.05, 0.0, split + 0.4, METAL)


def _stove(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0.02, 0, w / 2, d, h - 0.02, c)
    s.box(-w / 2, 0.02, h - 0.02, w / 2, d, h, DARK)
    s.box(-w / 2 + 0.05, 0.0, 0.12, w / 2 - 0.05, 0.02, h - 0.25, DARK)
    s.box(-w / 2 + 0.08, -0.03, h - 0.22, w / 2 - 0.08, 0.0, h - 0.2, METAL)
    for bx in (-w / 4, w / 4):
        for by in (d * 0.3, d * 0.7):
            s.cylinder(bx, by, h, h + 0.015, min(w, d) * 0.14, (70, 70, 74))


def _washing_machine(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0.02, 0, w / 2, d, h, c)
    s.box(-w / 2 + 0.02, 0.02, h - 0.01, w / 2 - 0.02, d - 0.02, h + 0.005, _shade(c, 0.92))
    r = min(w, h) * 0.3
    s.box(-r, 0.0, h * 0.45 - r, r, 0.02, h * 0.45 + r, (120, 130, 140))
    s.box(-r * 0.7, -0.02, h * 0.45 - r * 0.7, r * 0.7, 0.0, h * 0.45 + r * 0.7, (60, 70, 84))
    s.box(-w / 2 + 0.05, 0.0, h - 0.12, w / 2 - 0.05, 0.02, h - 0.03, (190, 190, 196))


def _bookshelf(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    t = 0.025
    s.box(-w / 2, 0, 0, -w / 2 + t, d, h, c)
    s.box(w / 2 - t, 0, 0, w / 2, d, h, c)
    s.box(-w / 2 + t, d - t, 0, w / 2 - t, d, h, _shade(c, 0.85))
    levels = max(3, int(h / 0.38))
    gap = (h - t) / levels
    for k in range(levels + 1):
        z = k * gap
        s.box(-w / 2 + t, 0, z, w / 2 - t, d - t, z + t, c)
    for k in range(levels):
        z0 = k * gap + t
        x = -w / 2 + t + 0.02
        while x < w / 2 - t - 0.08:
            bw = float(rng.uniform(0.03, 0.07))
            bh = float(rng.uniform(0.6, 0.9)) * (gap - t)
            if rng.random() < 0.85:
                col = _random_color(rng, 40, 220)
                s.box(x, 0.03, z0, min(x + bw, w / 2 - t), d - t - 0.02, z0 + bh, col)
            x += bw + 0.005


def _tv_stand(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    s.box(-w / 2, 0, 0.05, w / 2, d, h, c)
    s.box(-w / 2 + 0.03, 0.03, 0, w / 2 - 0.03, d, 0.05, _shade(c, 0.5))
    tw = min(w * 0.8, 1.4)
    s.box(-0.12, d * 0.4, h, 0.12, d * 0.7, h + 0.03, DARK)
    s.box(-0.03, d * 0.55, h + 0.03, 0.03, d * 0.6, h + 0.12, DARK)
    s.box(-tw / 2, d * 0.55, h + 0.1, tw / 2, d * 0.6, h + 0.1 + tw * 0.56, (20, 20, 24))


def _plant(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    r = min(w, d) / 2
    pot_h = min(0.45, h * 0.35)
    s.cylinder(0.0, d / 2, 0, pot_h, r * 0.6, c)
    s.cylinder(0.0, d / 2, pot_h - 0.04, pot_h, r * 0.55, (70, 50, 34))
    green = _shade(GREEN, float(rng.uniform(0.8, 1.2)))
    s.cylinder(0.0, d / 2, pot_h, h, 0.025, (90, 70, 40))
    for k, frac in enumerate((0.45, 0.7, 0.92)):
        z = pot_h + (h - pot_h) * frac
        s.cylinder(0.0, d / 2, z - 0.18, z, r * (1.0 - 0.22 * k), _shade(green, 1.0 + 0.1 * k))


def _shelf(s: Shape, w: float, d: float, h: float, c: Color, rng: np.random.Generator) -> None:
    post = 0.03
    _legs(s, w, d, h, post, c, inset=0.0)
    for z in np.linspace(0.1, h - 0.03, 4):
        s.box(-w / 2, 0, z, w / 2, d, z + 0.025, _shade(c, 1.1))
        for k in range(int(rng.integers(0, 4))):
            bx = -w / 2 + 0.05 + k * (w - 0.1) / 3
            col = _random_color(rng, 60, 230)
            s.box(bx, 0.04, z + 0.025, bx + 0.2, d - 0.04, z + 0.2, col)


@dataclass(frozen=True)
class FurnitureKind:
    """One kind of furniture: its label category, size ranges (metres), palette and shape builder."""

    category: str
    width: tuple[float, float]
    depth: tuple[float, float]
    height: tuple[float, float]
    palette: tuple[Color, ...]
    build: Callable[[Shape, float, float, float, Color, np.random.Generator], None]


WOODS: tuple[Color, ...] = ((150, 104, 64), (118, 78, 48), (186, 150, 104), (96, 64, 44), (204, 178, 140))
FABRICS: tuple[Color, ...] = ((120, 128, 140), (150, 90, 80), (90, 110, 90), (170, 160, 140), (70, 80, 110))
CERAMIC: tuple[Color, ...] = ((244, 244, 240), (232, 234, 236), (226, 222, 212))
APPLIANCE: tuple[Color, ...] = ((232, 232, 232), (196, 198, 202), (170, 172, 176))

KINDS: dict[str, FurnitureKind] = {
    "bed": FurnitureKind("bed", (1.4, 1.8), (1.95, 2.1), (0.5, 0.58), WOODS, _bed),
    "single_bed": FurnitureKind("bed", (0.9, 1.05), (1.9, 2.0), (0.5, 0.55), WOODS, _bed),
    "nightstand": FurnitureKind("nightstand", (0.4, 0.5), (0.35, 0.45), (0.5, 0.6), WOODS, _nightstand),
    "wardrobe": FurnitureKind("wardrobe", (1.0, 1.8), (0.55, 0.62), (1.9, 2.2), WOODS + ((236, 232, 224),),
                              _wardrobe),
    "toilet": FurnitureKind("toilet", (0.38, 0.42), (0.65, 0.72), (0.75, 0.8), CERAMIC, _toilet),
    "sink": FurnitureKind("sink", (0.55, 0.8), (0.45, 0.55), (0.85, 0.9), WOODS + CERAMIC, _sink),
    "bathtub": FurnitureKind("bathtub", (1.5, 1.75), (0.7, 0.8), (0.52, 0.58), CERAMIC, _bathtub),
    "sofa": FurnitureKind("sofa", (1.6, 2.4), (0.8, 0.95), (0.78, 0.88), FABRICS, _sofa),
    "armchair": FurnitureKind("chair", (0.75, 0.9), (0.75, 0.85), (0.8, 0.9), FABRICS, _armchair),
    "coffee_table": FurnitureKind("table", (0.8, 1.2), (0.5, 0.7), (0.38, 0.45), WOODS, _table),
    "dining_table": FurnitureKind("table", (1.2, 2.0), (0.8, 1.0), (0.72, 0.76), WOODS, _table),
    "kitchen_table": FurnitureKind("table", (0.8, 1.2), (0.7, 0.8), (0.72, 0.76), WOODS, _table),
    "chair": FurnitureKind("chair", (0.42, 0.48), (0.42, 0.5), (0.85, 0.95), WOODS, _chair),
    "desk": FurnitureKind("desk", (1.1, 1.6), (0.6, 0.75), (0.73, 0.76), WOODS + ((226, 226, 222),), _desk),
    "cabinet": FurnitureKind("cabinet", (0.6, 1.6), (0.42, 0.6), (0.85, 0.92), WOODS + ((230, 228, 220),),
                             _cabinet),
    "counter": FurnitureKind("cabinet", (1.2, 2.4), (0.58, 0.62), (0.88, 0.92), WOODS + ((230, 228, 220),),
                             _cabinet),
    "refrigerator": FurnitureKind("refrigerator", (0.6, 0.8), (0.65, 0.72), (1.75, 1.9), APPLIANCE,
                                  _refrigerator),
    "stove": FurnitureKind("stove", (0.6, 0.76), (0.58, 0.62), (0.88, 0.92), APPLIANCE, _stove),
    "washing_machine": FurnitureKind("washing_machine", (0.58, 0.62), (0.58, 0.62), (0.84, 0.88), APPLIANCE,
                                     _washing_machine),
    "bookshelf": FurnitureKind("bookshelf", (0.6, 1.2), (0.3, 0.36), (1.5, 2.0), WOODS, _bookshelf),
    "tv_stand": FurnitureKind("tv_stand", (1.2, 1.8), (0.4, 0.5), (0.45, 0.55), WOODS + ((40, 40, 44),),
                              _tv_stand),
    "plant": FurnitureKind("plant", (0.35, 0.5), (0.35, 0.5), (0.8, 1.5),
                           ((176, 96, 64), (220, 216, 206), (80, 80, 84)), _plant),
    "shelf": FurnitureKind("shelf", (0.8, 1.2), (0.3, 0.4), (1.6, 1.9), ((150, 152, 156), (96, 64, 44)), _shelf),
}


@dataclass(frozen=True)
class Step:
    """One step of a room's program: place `kind` with probability `prob`.

    mode: "wall" (back to a wall), "center" (middle of the room), "beside" (next to the last placed `ref`
    along its wall), "front" (in front of `ref`, facing it), "opposite" (on the wall facing `ref`),
    "around" (chairs on the sides of `ref`).
    """

    kind: str
    prob: float = 1.0
    mode: Literal["wall", "center", "beside", "front", "opposite", "around"] = "wall"
    ref: str | None = None
    gap: float = 0.05


PROGRAMS: dict[str, list[Step]] = {
    "bedroom": [Step("bed"), Step("nightstand", 0.9, "beside", "bed"), Step("nightstand", 0.6, "beside", "bed"),
                Step("wardrobe", 0.85), Step("desk", 0.3), Step("chair", 1.0, "front", "desk"),
                Step("plant", 0.3), Step("bookshelf", 0.2)],
    "bathroom": [Step("toilet"), Step("sink"), Step("bathtub", 0.75), Step("cabinet", 0.25), Step("plant", 0.15)],
    "kitchen": [Step("refrigerator"), Step("stove"), Step("counter"), Step("counter", 0.7), Step("sink", 0.6),
                Step("kitchen_table", 0.5, "center"), Step("chair", 1.0, "around", "kitchen_table"),
                Step("plant", 0.2)],
    "living_room": [Step("sofa"), Step("tv_stand", 1.0, "opposite", "sofa"),
                    Step("coffee_table", 0.8, "front", "sofa", gap=0.35), Step("armchair", 0.5),
                    Step("bookshelf", 0.5), Step("plant", 0.6), Step("cabinet", 0.3)],
    "dining_room": [Step("dining_table", 1.0, "center"), Step("chair", 1.0, "around", "dining_table"),
                    Step("cabinet", 0.6), Step("plant", 0.5), Step("bookshelf", 0.2)],
    "office": [Step("desk"), Step("chair", 1.0, "front", "desk"), Step("bookshelf"), Step("bookshelf", 0.5),
               Step("cabinet", 0.4), Step("plant", 0.3)],
    "laundry": [Step("washing_machine"), Step("washing_machine", 0.5, "beside", "washing_machine"),
                Step("shelf", 0.7), Step("sink", 0.4), Step("cabinet", 0.4)],
    "hallway": [Step("plant", 0.5), Step("cabinet", 0.35), Step("shelf", 0.2)],
    "closet": [Step("shelf"), Step("shelf", 0.6), Step("wardrobe", 0.4)],
    "stairwell": [Step("plant", 0.5)],
}

# Plan-view poses: side 0 = wall at y1 (front faces -y), 1 = wall at y0, 2 = wall at x0, 3 = wall at x1.
_ROTATIONS = [np.array(m, np.float64) for m in ([[1, 0], [0, 1]], [[-1, 0], [0, -1]], [[0, -1], [1, 0]],
                                                 [[0, 1], [-1, 0]])]
_OPPOSITE = [1, 0, 3, 2]


def _pose(side: int, coord: float, t: float, d: float) -> tuple[np.ndarray, np.ndarray]:
    """Rotation and offset that put an item of depth d with its back on the line `coord` of wall `side`,
    centred at t along that wall."""
    offset = [np.array([t, coord - d]), np.array([t, coord + d]), np.array([coord + d, t]),
              np.array([coord - d, t])][side]
    return _ROTATIONS[side], offset


def _footprint(rotation: np.ndarray, offset: np.ndarray, w: float, d: float) -> Rect:
    corners = np.array([[-w / 2, 0.0], [w / 2, d]]) @ rotation.T + offset
    lo, hi = corners.min(0), corners.max(0)
    return Rect(float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


@dataclass
class Placed:
    """A piece of furniture in the room: its kind, plan footprint, wall side, and world-frame shape."""

    kind: str
    category: str
    rect: Rect
    side: int
    shape: Shape


class _FreeSpace:
    """Where the centre of an agent of radius AGENT_RADIUS may stand in a room, on a GRID_RES grid."""

    def __init__(self, interior: Rect, anchors: list[tuple[float, float]]):
        self.interior = interior
        nx = max(1, int(np.ceil(interior.width / GRID_RES)))
        ny = max(1, int(np.ceil(interior.depth / GRID_RES)))
        self.xs = interior.x0 + (np.arange(nx) + 0.5) * GRID_RES
        self.ys = interior.y0 + (np.arange(ny) + 0.5) * GRID_RES
        r = CLEARANCE
        inside_x = (self.xs >= interior.x0 + r) & (self.xs <= interior.x1 - r)
        inside_y = (self.ys >= interior.y0 + r) & (self.ys <= interior.y1 - r)
        self.free = inside_y[:, None] & inside_x[None, :]
        self.anchor_cells = [(int(np.clip((y - interior.y0) // GRID_RES, 0, ny - 1)),
                              int(np.clip((x - interior.x0) // GRID_RES, 0, nx - 1))) for x, y in anchors]
        for i, j in self.anchor_cells:
            self.free[i, j] = True  # an anchor near a wall (a door) still counts as reachable
        self.initial_area = int(self.free.sum())

    def without(self, rect: Rect) -> np.ndarray:
        """The free mask once `rect` is an obstacle."""
        grown = rect.inset(-CLEARANCE)
        bx = (self.xs > grown.x0) & (self.xs < grown.x1)
        by = (self.ys > grown.y0) & (self.ys < grown.y1)
        return self.free & ~(by[:, None] & bx[None, :])

    def acceptable(self, free: np.ndarray) -> bool:
        """All anchors free and in one connected piece that keeps most of the room's free space."""
        if any(not free[c] for c in self.anchor_cells):
            return False
        labels, _ = ndimage.label(free)
        anchor_labels = {labels[c] for c in self.anchor_cells}
        if len(anchor_labels) > 1:
            return False
        if not self.anchor_cells:
            return free.sum() >= MIN_FREE_FRACTION * self.initial_area
        reachable = int((labels == anchor_labels.pop()).sum())
        return reachable >= MIN_FREE_FRACTION * self.initial_area


def furnish_room(rng: np.random.Generator, room_type: str, interior: Rect, keepouts: list[Rect],
                 obstacles: list[Rect], anchors: list[tuple[float, float]],
                 tint: tuple[Color, float] | None = None) -> list[Placed]:
    """Furniture for one room, following PROGRAMS[room_type]; shapes are in world plan coordinates (z from 0).

    interior: the room's floor between wall faces; keepouts: rectangles no furniture may overlap;
    obstacles: what already blocks the agent (stairs, stair holes); anchors: points that must stay mutually
    reachable; tint: (colour, weight) blended into every palette.
    """
    space = _FreeSpace(interior, anchors)
    for rect in obstacles:
        space.free = space.without(rect)
    space.initial_area = int(space.free.sum())
    room = _Room(rng, interior, keepouts, space)
    for step in PROGRAMS.get(room_type, []):
        if rng.random() >= step.prob:
            continue
        ref = next((p for p in reversed(room.placed) if p.kind == step.ref), None)
        if step.ref is not None and ref is None:
            continue
        kind, color = _kind_and_color(rng, step, interior, tint)
        _place_step(room, step, ref, kind, color)
    return room.placed


@dataclass
class _Room:
    """One room being furnished: its interior, the rectangles furniture may not overlap, the free space left and
    the pieces placed so far."""

    rng: np.random.Generator
    interior: Rect
    keepouts: list[Rect]
    space: _FreeSpace
    placed: list[Placed] = field(default_factory=list)


def _kind_and_color(rng: np.random.Generator, step: Step, interior: Rect,
                    tint: tuple[Color, float] | None) -> tuple[FurnitureKind, Color]:
    """The kind of furniture a step places (a single bed in a small bedroom) and its colour, tinted."""
    kind = KINDS[step.kind]
    if step.kind == "bed" and interior.width < 3.2 and interior.depth < 3.2:
        kind = KINDS["single_bed"]
    color = kind.palette[int(rng.integers(len(kind.palette)))]
    if tint is not None:
        color = as_color(round((1 - tint[1]) * c + tint[1] * t) for c, t in zip(color, tint[0], strict=True))
    return kind, color


def _place_step(room: _Room, step: Step, ref: Placed | None, kind: FurnitureKind, color: Color) -> None:
    """Place one step's piece (every chair of an "around" step), trying smaller sizes in later attempts."""
    attempts = 24 if step.prob >= 1.0 and step.ref is None else 10
    for attempt in range(attempts):
        shrink = 1.0 - 0.5 * attempt / attempts  # later attempts try the smaller end of the size range
        w, d, h = (lo + (hi - lo) * room.rng.random() * shrink for lo, hi in (kind.width, kind.depth, kind.height))
        if _place_at_poses(room, step, ref, kind, color, (w, d, h)):
            break


def _place_at_poses(room: _Room, step: Step, ref: Placed | None, kind: FurnitureKind, color: Color,
                    size: tuple[float, float, float]) -> int:
    """Place the piece at the step's first pose that fits (every pose that fits for "around"); returns the count."""
    w, d, h = size
    count = 0
    for side, rotation, offset in _candidate_poses(room.rng, step, room.interior, ref, w, d):
        rect = _footprint(rotation, offset, w, d)
        if not room.interior.contains(rect) or any(rect.overlaps(k) for k in room.keepouts):
            continue
        if any(rect.overlaps(p.rect) for p in room.placed):
            continue
        free = room.space.without(rect)
        if not room.space.acceptable(free):
            continue
        shape = Shape()
        kind.build(shape, w, d, h, color, room.rng)
        room.space.free = free
        room.placed.append(Placed(step.kind, kind.category, rect, side, shape.placed(rotation, offset)))
        count += 1
        if step.mode != "around":  # "around" seats a chair at every free place
            break
    return count


def _candidate_poses(rng: np.random.Generator, step: Step, interior: Rect, ref: Placed | None, w: float,
                     d: float) -> list[tuple[int, np.ndarray, np.ndarray]]:
    """Poses (side, rotation, offset) to try for one step, in order of preference."""
    r = interior.inset(WALL_GAP)
    walls = [(0, r.y1, r.x0, r.x1), (1, r.y0, r.x0, r.x1), (2, r.x0, r.y0, r.y1), (3, r.x1, r.y0, r.y1)]
    poses: list[tuple[int, float, float]] = []
    if step.mode == "wall":
        lengths = np.array([hi - lo for _, _, lo, hi in walls])
        for k in rng.choice(4, size=4, replace=False, p=lengths / lengths.sum()):
            side, coord, lo, hi = walls[k]
            if hi - lo > w:
                poses.append((side, coord, float(rng.uniform(lo + w / 2, hi - w / 2))))
    elif step.mode == "center":
        cx, cy = interior.center
        side = int(rng.integers(2)) if interior.width >= interior.depth else int(rng.integers(2, 4))
        jitter = rng.uniform(-0.2, 0.2, 2)
        along = (cx if side < 2 else cy) + jitter[0]
        across = (cy if side < 2 else cx) + jitter[1] + (d / 2 if side in (0, 3) else -d / 2)
        poses.append((side, across, along))
    elif ref is None:
        raise AssertionError(f"a {step.mode!r} step of {step.kind!r} needs a ref (every such step in PROGRAMS has one)")
    elif step.mode == "beside":
        side, coord = ref.side, walls[ref.side][1]
        lo, hi = (ref.rect.x0, ref.rect.x1) if side < 2 else (ref.rect.y0, ref.rect.y1)
        ends = [lo - step.gap - w / 2, hi + step.gap + w / 2]
        for k in rng.permutation(2):
            poses.append((side, coord, ends[k]))
    elif step.mode == "opposite":
        side, coord = _OPPOSITE[ref.side], walls[_OPPOSITE[ref.side]][1]
        center = ref.rect.center[0] if side < 2 else ref.rect.center[1]
        poses.append((side, coord, center))
    elif step.mode == "front":
        side = ref.side
        center = ref.rect.center[0] if side < 2 else ref.rect.center[1]
        front = [ref.rect.y0, ref.rect.y1, ref.rect.x1, ref.rect.x0][side]
        toward = -1.0 if side in (0, 3) else 1.0
        facing = _OPPOSITE[side]  # the item faces back towards ref
        poses.append((facing, front + toward * (step.gap + d), center))
    elif step.mode == "around":
        poses.extend(_chairs_around(ref.rect, w, d, step.gap))
    return [(side, *_pose(side, coord, t, d)) for side, coord, t in poses]


def _chairs_around(table: Rect, w: float, d: float, gap: float) -> list[tuple[int, float, float]]:
    """One chair pose per seat along the long sides (and the ends of a long table), each facing the table."""
    seats: list[tuple[int, float, float]] = []
    long_x = table.width >= table.depth
    length = table.width if long_x else table.depth
    per_side = max(1, int(length / 0.6))
    lo = table.x0 if long_x else table.y0
    for k in range(per_side):
        t = lo + (k + 0.5) * length / per_side
        seats += [(1, table.y0 - gap - d, t), (0, table.y1 + gap + d, t)] if long_x else \
                 [(2, table.x0 - gap - d, t), (3, table.x1 + gap + d, t)]
    if length >= 1.4:
        cx, cy = table.center
        seats += [(2, table.x0 - gap - d, cy), (3, table.x1 + gap + d, cy)] if long_x else \
                 [(1, table.y0 - gap - d, cx), (0, table.y1 + gap + d, cx)]
    return seats
