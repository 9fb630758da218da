"""Scene mesh files: a binary PLY with per-face colour and labels plus a JSON sidecar, and any mesh trimesh opens.

`save_scene` writes `{scan}.ply` (binary little-endian; vertex x, y, z float32; face vertex_indices, uchar
red, green, blue, short category, short room) and `{scan}.json` (floors, style, the LABELS vocabulary the
label ids index, metadata). trimesh and MeshLab open the PLY with its face colours. `load_scene` reads both
back exactly. `load_mesh_file` turns any mesh (a real HM3D / MP3D .glb, .ply or .obj) into an unlabelled
Scene, with floors given or estimated from the heights of its upward-facing surfaces.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, read_json, safe_name, write_json
from vpnav.world.scene import LABELS, Floor, Scene

if TYPE_CHECKING:
    import trimesh

_VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])
_FACE_DTYPE = np.dtype([("count", "u1"), ("vertex_indices", "<i4", (3,)), ("red", "u1"), ("green", "u1"),
                        ("blue", "u1"), ("category", "<i2"), ("room", "<i2")])
_FACE_PROPERTIES = ["property list uchar int vertex_indices", "property uchar red", "property uchar green",
                    "property uchar blue", "property short category", "property short room"]
_VERTEX_PROPERTIES = ["property float x", "property float y", "property float z"]
DEFAULT_GREY = (128, 128, 128)


def _paths(directory: str | os.PathLike, scan: str) -> tuple[Path, Path]:
    directory, name = Path(directory), safe_name(scan, "scan")
    return directory / f"{name}.ply", directory / f"{name}.json"


def save_scene(scene: Scene, directory: str | os.PathLike) -> Path:
    """Write `{scan}.ply` and `{scan}.json` into directory (atomically); returns the PLY path."""
    ply_path, json_path = _paths(directory, scene.scan)
    vertices = np.empty(len(scene.vertices), _VERTEX_DTYPE)
    vertices["x"], vertices["y"], vertices["z"] = np.asarray(scene.vertices, np.float64).T
    faces = np.empty(len(scene.faces), _FACE_DTYPE)
    faces["count"] = 3
    faces["vertex_indices"] = scene.faces
    faces["red"], faces["green"], faces["blue"] = np.asarray(scene.face_colors, np.uint8).T
    faces["category"] = scene.face_category
    faces["room"] = scene.face_room
    header = "\n".join(["ply", "format binary_little_endian 1.0", f"comment vpnav scene {scene.scan}",
                        f"element vertex {len(vertices)}", *_VERTEX_PROPERTIES, f"element face {len(faces)}",
                        *_FACE_PROPERTIES, "end_header"]) + "\n"
    with atomic_path(ply_path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            f.write(vertices.tobytes())
            f.write(faces.tobytes())
    write_json(json_path, {
        "scan": scene.scan,
        "style": scene.style,
        "floors": [{"index": fl.index, "z_floor": fl.z_floor, "z_ceiling": fl.z_ceiling} for fl in scene.floors],
        "labels": LABELS,
        "metadata": scene.metadata,
    })
    return ply_path


def _read_vpnav_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertex and face records of a PLY written by save_scene; a VpnavError for anything else."""
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise VpnavError(f"{path} is not a PLY file")
    lines = [ln.strip() for ln in data[:end].decode("ascii", errors="replace").splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("comment")]
    try:
        n_vertices = int(lines[2].split()[2])
        n_faces = int(lines[6].split()[2])
    except (IndexError, ValueError):
        raise VpnavError(f"{path} has a malformed PLY header") from None
    expected = ["ply", "format binary_little_endian 1.0", f"element vertex {n_vertices}", *_VERTEX_PROPERTIES,
                f"element face {n_faces}", *_FACE_PROPERTIES]
    if lines != expected:
        raise VpnavError(f"{path} is not a vpnav scene PLY (unexpected header); open it with load_mesh_file")
    body = end + len(b"end_header\n")
    size = n_vertices * _VERTEX_DTYPE.itemsize + n_faces * _FACE_DTYPE.itemsize
    if len(data) - body != size:
        raise VpnavError(f"{path} is truncated or has trailing data ({len(data) - body} bytes, expected {size})")
    vertices = np.frombuffer(data, _VERTEX_DTYPE, n_vertices, body)
    faces = np.frombuffer(data, _FACE_DTYPE, n_faces, body + n_vertices * _VERTEX_DTYPE.itemsize)
    if n_faces and (np.any(faces["count"] != 3) or faces["vertex_indices"].min() < 0
                    or faces["vertex_indices"].max() >= n_vertices):
        raise VpnavError(f"{path} has faces that are not triangles of its vertices")
    return vertices, faces


def load_scene(directory: str | os.PathLike, scan: str) -> Scene:
    """Read a scene written by save_scene (graph None: the caller attaches it)."""
    ply_path, json_path = _paths(directory, scan)
    if not ply_path.is_file():
        raise VpnavError(f"scan {scan} has no mesh in {directory} (expected {ply_path.name})")
    sidecar = read_json(json_path, what=f"scene sidecar of scan {scan}")
    try:
        floors = [Floor(int(f["index"]), float(f["z_floor"]), float(f["z_ceiling"])) for f in sidecar["floors"]]
        labels = list(sidecar["labels"])
    except (KeyError, TypeError, ValueError):
        raise VpnavError(f"{json_path} is not a vpnav scene sidecar (needs floors and labels)") from None
    vertices, faces = _read_vpnav_ply(ply_path)
    category = faces["category"].astype(np.int16)
    room = faces["room"].astype(np.int16)
    if labels != LABELS:  # written with another vocabulary: map the ids through the label names
        remap = np.array([LABELS.index(name) if name in LABELS else 0 for name in labels], np.int16)
        if len(faces) and max(category.max(), room.max()) >= len(remap):
            raise VpnavError(f"{ply_path} has label ids outside the vocabulary in {json_path.name}")
        category, room = remap[category], remap[room]
    return Scene(
        scan=scan,
        vertices=np.column_stack([vertices["x"], vertices["y"], vertices["z"]]).astype(np.float64),
        faces=faces["vertex_indices"].astype(np.int64),
        face_colors=np.column_stack([faces["red"], faces["green"], faces["blue"]]).astype(np.uint8),
        face_category=category,
        face_room=room,
        floors=floors,
        style=str(sidecar.get("style", "unknown")),
        metadata=dict(sidecar.get("metadata", {})),
    )


def _face_colors(mesh: trimesh.Trimesh) -> np.ndarray:
    """(F, 3) uint8 face colours of a trimesh mesh: its colours, its texture sampled at the vertices, or grey."""
    from trimesh.visual import ColorVisuals, TextureVisuals

    n = len(mesh.faces)
    visual = mesh.visual
    try:
        if isinstance(visual, TextureVisuals):
            visual = visual.to_color()
        colors = None
        if isinstance(visual, ColorVisuals) and visual.kind is not None:
            colors = np.asarray(visual.face_colors)[:, :3]
    except (AttributeError, ValueError, IndexError, TypeError):
        colors = None
    if colors is None or len(colors) != n:
        return np.tile(np.array(DEFAULT_GREY, np.uint8), (n, 1))
    return colors.astype(np.uint8)


def estimate_floors(vertices: np.ndarray, faces: np.ndarray, min_storey: float = 2.0) -> list[Floor]:
    """Floors from the heights of upward-facing surfaces: area-weighted height peaks at least `min_storey`
    apart whose area is a good share of the largest, less any within 1 m of the mesh top (a roof); each
    clips `min_storey` / 8 under the next floor (the top one 2.5 m above its floor, at most the mesh top)."""
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = np.linalg.norm(normal, axis=1) / 2
    up = (normal[:, 2] > 0.9 * np.maximum(2 * area, 1e-12)) & (area > 0)
    if not up.any():
        z0 = float(vertices[:, 2].min()) if len(vertices) else 0.0
        return [Floor(0, z0, z0 + 2.5)]
    heights, weights = tri[up, :, 2].mean(1), area[up]
    top = float(vertices[:, 2].max())
    bin_size = 0.05
    lo = heights.min()
    bins = ((heights - lo) / bin_size).astype(int)
    hist = np.bincount(bins, weights=weights)
    peaks: list[int] = []
    for b in np.argsort(-hist, kind="stable"):
        if hist[b] < 0.25 * hist.max():
            break
        if all(abs(b - p) * bin_size >= min_storey for p in peaks):
            peaks.append(int(b))
    levels: list[float] = []
    for b in sorted(peaks):
        z = float(np.average(heights[bins == b], weights=weights[bins == b]))
        if z < top - 1.0 or not levels:
            levels.append(z)
    floors = []
    for k, z in enumerate(levels):
        ceiling = levels[k + 1] - min_storey / 8 if k + 1 < len(levels) else min(z + 2.5, top)
        floors.append(Floor(k, float(z), float(ceiling)))
    return floors


def load_mesh_file(path: str | os.PathLike, scan: str | None = None, floors: list[Floor] | None = None,
                   up: str = "z") -> Scene:
    """Any mesh trimesh opens, as an unlabelled Scene (labels 0); up="y" turns a y-up mesh (habitat
    MP3D / HM3D .glb) z-up by (x, y, z) -> (x, -z, y). Floors are estimated when not given."""
    import trimesh

    path = Path(path)
    if up not in ("y", "z"):
        raise VpnavError(f"up axis must be 'y' or 'z', got {up!r}")
    if not path.is_file():
        raise VpnavError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(path, process=False)
    except Exception as e:  # trimesh raises many kinds of errors for unreadable files
        raise VpnavError(f"cannot read mesh {path}: {e}") from None
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump(concatenate=False) if isinstance(g, trimesh.Trimesh)]
    else:
        meshes = [loaded] if isinstance(loaded, trimesh.Trimesh) else []
    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        raise VpnavError(f"mesh file {path} holds no triangles")
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    vertices = np.concatenate([np.asarray(m.vertices, np.float64) for m in meshes])
    faces = np.concatenate([np.asarray(m.faces, np.int64) + o for m, o in zip(meshes, offsets, strict=False)])
    colors = np.concatenate([_face_colors(m) for m in meshes])
    if up == "y":
        vertices = np.column_stack([vertices[:, 0], -vertices[:, 2], vertices[:, 1]])
    n = len(faces)
    return Scene(
        scan=scan or path.stem,
        vertices=vertices,
        faces=faces,
        face_colors=colors,
        face_category=np.zeros(n, np.int16),
        face_room=np.zeros(n, np.int16),
        floors=floors if floors is not None else estimate_floors(vertices, faces),
        style="scan",
        metadata={"source": str(path)},
    )
