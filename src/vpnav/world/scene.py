"""The Scene: a coloured, labelled triangle mesh, its floors and its navigation graph."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vpnav.world.graph import NavGraph

# Semantic vocabulary of face labels. Structure first, then room types, then object categories.
STRUCTURE = ["unknown", "floor", "wall", "ceiling", "door_frame", "stairs", "railing", "window"]
ROOM_TYPES = [
    "bedroom", "bathroom", "kitchen", "living_room", "dining_room", "hallway", "office", "laundry",
    "closet", "stairwell",
]
OBJECT_CATEGORIES = [
    "bed", "toilet", "sink", "bathtub", "sofa", "table", "chair", "desk", "cabinet", "wardrobe",
    "refrigerator", "stove", "washing_machine", "bookshelf", "tv_stand", "plant", "nightstand", "shelf",
]
LABELS = STRUCTURE + ROOM_TYPES + OBJECT_CATEGORIES
LABEL_ID = {name: i for i, name in enumerate(LABELS)}


@dataclass
class Floor:
    """One storey: its walking surface height and the height above which the top-view map clips."""

    index: int
    z_floor: float
    z_ceiling: float


@dataclass
class Scene:
    """A triangle mesh with per-face RGB colour, category label and room label, plus floors and graph.

    `face_category` holds LABEL_ID of the face's structure or object category (floor, wall, bed, ...);
    `face_room` holds LABEL_ID of the room type the face belongs to (0 = unknown, e.g. a real scan).
    """

    scan: str
    vertices: np.ndarray  # (V, 3) float64, z-up metres
    faces: np.ndarray  # (F, 3) int64
    face_colors: np.ndarray  # (F, 3) uint8 RGB
    face_category: np.ndarray  # (F,) int16
    face_room: np.ndarray  # (F,) int16
    floors: list[Floor]
    graph: NavGraph | None = None
    style: str = "unknown"
    metadata: dict = field(default_factory=dict)

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) min and max corner of the mesh."""
        return np.stack([self.vertices.min(0), self.vertices.max(0)])

    def floor_of_height(self, z: float) -> int:
        """Index of the floor whose walking surface is the highest one at or below z (+0.5 m slack)."""
        best = 0
        for f in self.floors:
            if f.z_floor <= z + 0.5:
                best = f.index
        return best
