"""The VPN-Synth house generator: determinism, styles, rooms, doors, furniture, stairs and navigability."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
import trimesh
from scipy import ndimage
from scipy.sparse.csgraph import connected_components
from trimesh.ray.ray_pyembree import RayMeshIntersector

from vpnav.errors import VpnavError
from vpnav.world.house import DOOR_HEIGHT, HEADROOM, SLAB, STYLES, generate_house
from vpnav.world.scene import LABEL_ID, LABELS, Scene

SEEDS = range(20)


@functools.cache
def house(seed: int, style: str = "mp3d") -> Scene:
    return generate_house(seed, style)


@functools.cache
def intersector(seed: int, style: str = "mp3d") -> RayMeshIntersector:
    scene = house(seed, style)
    return RayMeshIntersector(trimesh.Trimesh(scene.vertices, scene.faces, process=False))


def first_hits(seed: int, origins: np.ndarray, directions: np.ndarray, style: str = "mp3d"):
    """Distance to the first hit (inf on a miss) and the hit face's normal . direction for each ray."""
    scene = house(seed, style)
    ray = intersector(seed, style)
    tri = ray.intersects_first(origins, directions)
    hit = tri >= 0
    corners = scene.vertices[scene.faces[tri[hit]]]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dist = np.full(len(origins), np.inf)
    dist[hit] = np.einsum("ij,ij->i", corners[:, 0] - origins[hit], normals) / np.einsum(
        "ij,ij->i", directions[hit], normals)
    facing = np.zeros(len(origins))
    facing[hit] = np.einsum("ij,ij->i", normals, directions[hit])
    return dist, facing, tri


def multi_floor_seed() -> int:
    return next(s for s in SEEDS if len(house(s).floors) > 1)


def three_floor_seed() -> int:
    return next(s for s in SEEDS if len(house(s).floors) == 3)


def test_same_seed_same_house_and_different_seed_different_house():
    a, b = generate_house(7), generate_house(7)
    for name in ("vertices", "faces", "face_colors", "face_category", "face_room"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.metadata == b.metadata and a.scan == "synth_mp3d_00007"
    c = generate_house(8)
    assert len(c.faces) != len(a.faces) or not np.array_equal(c.vertices, a.vertices)


def test_bad_style_seed_and_scan_name_are_user_errors():
    with pytest.raises(VpnavError, match="style"):
        generate_house(0, "gibson")
    with pytest.raises(VpnavError, match="seed"):
        generate_house(-1)
    with pytest.raises(VpnavError, match="filename-safe"):
        generate_house(0, scan="../x")


def test_floor_counts_per_style_and_footprint_sides():
    mp3d = [len(house(s).floors) for s in SEEDS]
    hm3d = [len(house(s, "hm3d").floors) for s in SEEDS]
    assert set(mp3d) <= {1, 2, 3} and max(mp3d) >= 2 and min(mp3d) == 1
    assert set(hm3d) == {1}
    for seed, style in itertools.product(SEEDS, STYLES):
        scene = house(seed, style)
        x0, y0, x1, y1 = scene.metadata["footprint"]
        assert 8.0 <= x1 - x0 <= 25.0 and 8.0 <= y1 - y0 <= 25.0
        assert scene.floors[0].z_floor == 0.0
        for lower, upper in zip(scene.floors, scene.floors[1:], strict=False):
            assert 2.8 <= upper.z_floor - lower.z_floor <= 3.0
            assert lower.z_floor < lower.z_ceiling < upper.z_floor - SLAB
        assert 3_000 <= len(scene.faces) <= 80_000


def test_room_types_labels_and_colours():
    types = {r["type"] for s in range(6) for r in house(s).metadata["rooms"]}
    assert len(types & {"bedroom", "bathroom", "kitchen", "living_room", "dining_room", "hallway", "office",
                        "laundry"}) == 8
    scene = house(2)
    floor = scene.face_category == LABEL_ID["floor"]
    means = {}
    for name in {r["type"] for r in scene.metadata["rooms"]}:
        faces = floor & (scene.face_room == LABEL_ID[name])
        assert faces.any(), name
        means[name] = scene.face_colors[faces].astype(float).mean(0)
    for a, b in itertools.combinations(means, 2):
        assert np.abs(means[a] - means[b]).sum() > 20, (a, b)


def test_the_two_styles_have_different_palettes():
    mp3d, hm3d = STYLES["mp3d"], STYLES["hm3d"]
    for room_type in mp3d.floors:
        assert mp3d.floors[room_type].colors != hm3d.floors[room_type].colors
        assert mp3d.walls[room_type] != hm3d.walls[room_type]
    wall = LABEL_ID["wall"]
    mean_wall = [np.mean([house(s, st).face_colors[house(s, st).face_category == wall].mean(0) for s in range(4)], 0)
                 for st in ("mp3d", "hm3d")]
    assert np.abs(mean_wall[0] - mean_wall[1]).sum() > 20


def test_every_floor_is_connected_by_doors_at_least_door_wide():
    for seed, style in itertools.product(range(10), STYLES):
        meta = house(seed, style).metadata
        rooms, doors = meta["rooms"], meta["doors"]
        graph = np.zeros((len(rooms), len(rooms)), bool)
        for d in doors:
            assert d["width"] >= 0.9 and d["height"] >= 2.0
            assert rooms[d["rooms"][0]]["floor"] == rooms[d["rooms"][1]]["floor"] == d["floor"]
            graph[d["rooms"][0], d["rooms"][1]] = True
        _, component = connected_components(graph, directed=False)
        for floor in {r["floor"] for r in rooms}:
            assert len({component[k] for k, r in enumerate(rooms) if r["floor"] == floor}) == 1


def test_door_openings_are_open():
    scene = house(1)
    origins, directions = [], []
    for d in scene.metadata["doors"]:
        (ax, ay), (bx, by) = d["segment"]
        center = np.array([(ax + bx) / 2, (ay + by) / 2, scene.floors[d["floor"]].z_floor + 1.0])
        along = np.array([bx - ax, by - ay, 0.0]) / d["width"]
        normal = np.array([-along[1], along[0], 0.0])
        origins.append(center - 0.3 * normal)
        directions.append(normal)
    dist, _, _ = first_hits(1, np.array(origins), np.array(directions))
    assert len(origins) > 5 and np.all(dist > 0.6)
    # the same rays 0.3 m above the door height meet the lintel
    lifted = np.array(origins) + [0.0, 0.0, DOOR_HEIGHT - 1.0 + 0.3]
    closed = [not d["open_plan"] for d in scene.metadata["doors"]]
    dist, _, _ = first_hits(1, lifted[closed], np.array(directions)[closed])
    assert np.all(dist < 0.4)


def face_centroids(scene: Scene, mask: np.ndarray) -> np.ndarray:
    return scene.vertices[scene.faces[mask]].mean(1)


def test_furniture_categories_and_placement_by_room():
    categories = set()
    expected = {"bed": {"bedroom"}, "nightstand": {"bedroom"}, "toilet": {"bathroom"}, "bathtub": {"bathroom"},
                "stove": {"kitchen"}, "refrigerator": {"kitchen"}, "sofa": {"living_room"},
                "tv_stand": {"living_room"}, "washing_machine": {"laundry"}, "desk": {"office", "bedroom"}}
    for seed, style in itertools.product(range(6), STYLES):
        scene = house(seed, style)
        rooms = scene.metadata["rooms"]
        for category, room_types in expected.items():
            mask = scene.face_category == LABEL_ID[category]
            if not mask.any():
                continue
            categories.add(category)
            assert set(np.unique(scene.face_room[mask])) <= {LABEL_ID[t] for t in room_types}
            centroids = face_centroids(scene, mask)
            boxes = np.array([r["bbox"] for r in rooms if r["type"] in room_types])
            floor_z = np.array([scene.floors[r["floor"]].z_floor for r in rooms if r["type"] in room_types])
            inside = ((centroids[:, None, 0] >= boxes[None, :, 0]) & (centroids[:, None, 0] <= boxes[None, :, 2])
                      & (centroids[:, None, 1] >= boxes[None, :, 1]) & (centroids[:, None, 1] <= boxes[None, :, 3])
                      & (centroids[:, None, 2] >= floor_z[None]) & (centroids[:, None, 2] < floor_z[None] + 2.8))
            assert inside.any(1).all(), (seed, style, category)
        present = np.unique(scene.face_category)
        categories |= {LABELS[c] for c in present if LABELS[c] in set(LABELS[LABEL_ID["bed"]:])}
    assert len(categories) >= 12, categories


def test_faces_are_wound_outward():
    """From points in mid-air inside rooms, every ray's first hit is the front of a face."""
    rng = np.random.default_rng(0)
    scene = house(3)
    origins = []
    for r in scene.metadata["rooms"]:
        x0, y0, x1, y1 = r["bbox"]
        z = scene.floors[r["floor"]].z_floor + 2.4
        origins.append([(x0 + x1) / 2, (y0 + y1) / 2, z])
    origins = np.repeat(np.array(origins), 40, axis=0)
    directions = rng.normal(size=origins.shape)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    dist, facing, _ = first_hits(3, origins, directions)
    assert np.isfinite(dist).all() and np.all(facing < 0)
    walk = (scene.face_category == LABEL_ID["floor"]) & (scene.face_room > 0)
    corners = scene.vertices[scene.faces[walk]]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    assert np.all(normals[:, 2] > 0)


def test_stairs_rise_and_headroom():
    for seed in (multi_floor_seed(), three_floor_seed()):
        scene = house(seed)
        stairs = scene.metadata["stairs"]
        assert len(stairs) == len(scene.floors) - 1
        mask = scene.face_category == LABEL_ID["stairs"]
        corners = scene.vertices[scene.faces[mask]]
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        tops = normals[:, 2] > 0
        heights = np.unique(np.round(corners[tops, 0, 2], 4))
        for s in stairs:
            assert 0.17 <= s["rise"] <= 0.2 and 0.28 <= s["tread"] <= 0.3 and s["width"] >= 1.0
            z0, z1 = scene.floors[s["from_floor"]].z_floor, scene.floors[s["to_floor"]].z_floor
            flight = heights[(heights > z0) & (heights <= z1 + 1e-6)]
            assert np.all(np.diff(np.concatenate([[z0], flight])) <= 0.2 + 1e-6)
            assert abs(flight.max() - z1) < 1e-3  # the last step is flush with the upper floor
        # upward rays from points spread over every step top
        rng = np.random.default_rng(1)
        tri = corners[tops]
        weights = rng.dirichlet(np.ones(3), size=(len(tri), 4))
        points = np.einsum("tkc,tcd->tkd", weights, tri).reshape(-1, 3) + [0.0, 0.0, 0.01]
        dist, _, _ = first_hits(seed, points, np.tile([0.0, 0.0, 1.0], (len(points), 1)))
        assert np.all(dist >= HEADROOM)


def free_floor(seed: int, floor: int, res: float = 0.05, style: str = "mp3d"):
    """Cells of a floor where an agent of radius 0.3 m may stand, from downward rays just under the
    lintels: the first hit must be an upward face at the floor's height."""
    scene = house(seed, style)
    x0, y0, x1, y1 = scene.metadata["footprint"]
    xs, ys = np.arange(x0, x1, res) + res / 2, np.arange(y0, y1, res) + res / 2
    gx, gy = np.meshgrid(xs, ys)
    z = scene.floors[floor].z_floor
    origins = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, z + 2.0)])
    dist, facing, _ = first_hits(seed, origins, np.tile([0.0, 0.0, -1.0], (len(origins), 1)), style)
    walkable = (np.abs(dist - 2.0) < 0.02) & (facing < -0.9)
    r = int(round(0.3 / res))
    disk = np.hypot(*np.mgrid[-r:r + 1, -r:r + 1]) <= r
    free = ndimage.binary_erosion(walkable.reshape(gx.shape), disk)
    return free, (x0, y0, res)


def cell(frame, x: float, y: float) -> tuple[int, int]:
    x0, y0, res = frame
    return int((y - y0) // res), int((x - x0) // res)


@pytest.mark.parametrize(("seed", "style"), [(0, "hm3d"), (None, "mp3d")])
def test_every_door_and_stair_end_is_reachable_on_its_floor(seed, style):
    seed = three_floor_seed() if seed is None else seed
    scene = house(seed, style)
    meta = scene.metadata
    for floor in range(len(scene.floors)):
        free, frame = free_floor(seed, floor, style=style)
        labels, _ = ndimage.label(free)
        points = []
        for d in meta["doors"]:
            if d["floor"] != floor:
                continue
            (ax, ay), (bx, by) = d["segment"]
            c = np.array([(ax + bx) / 2, (ay + by) / 2])
            n = np.array([-(by - ay), bx - ax]) / d["width"]
            points += [c + 0.6 * n, c - 0.6 * n]
        points += [s["bottom"][:2] for s in meta["stairs"] if s["from_floor"] == floor]
        points += [s["top"][:2] for s in meta["stairs"] if s["to_floor"] == floor]
        components = {labels[cell(frame, *p)] for p in points}
        assert 0 not in components and len(components) == 1, (floor, components)
        assert free.mean() > 0.3
