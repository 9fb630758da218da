"""Embree ray casting of a Scene: egocentric RGB-D views at any pose and 36-view MatterSim panoramas.

Camera: a pinhole with square pixels. At heading h and elevation e it looks along
`geometry.direction(h, e)`; image right is the horizontal vector (cos h, -sin h, 0) (so at heading 0,
looking +y, image right is +x) and image up is right x forward (world up at elevation 0).

Depth is the z-buffer depth Habitat gives: the distance along the optical axis, not along the ray,
in metres; 0 where a ray hits nothing. Rays leave the camera with direction forward + x right + y up
(forward component 1), so Embree's ray parameter at the hit is that depth directly.

Shading is deterministic and cheap: face colour x (ambient + (1 - ambient) |cos|) / (1 + (r / d0)^2),
where cos is the angle between the face normal and the ray (a head light at the camera) and r the
distance along the ray. The factor is at most 1, so the product is truncated to uint8 without clipping.
The background is black. All of it is float32, in this order (VPNet's inputs depend on the bits), with a ray
from o along d hitting the face plane n . x = c, and n . x summed as (n0 x0 + n1 x1) + n2 x2:
t = fmax((c - n . o) / (n . d), 0) (z-depth), distance = ((t |d|) (1 / d0))^2 + 1,
factor = (|n . d| ((1 - ambient) / |d|) + ambient) / distance, rgb = uint8(colour x factor).

Speed: a batch of views is cast and shaded a chunk at a time, consecutive views at one position and at most
CHUNK_RAYS rays (whole views, at least one), so that a chunk's arrays stay in the core's cache from its
Embree call to its last shading step, and its ray origins are one position broadcast, never copied.
Everything a hit needs of its face (plane and colour) is one 32-byte row of a table, so a chunk gathers
its faces with one `np.take`; a run of views at one position with more rays than the scene has faces first
computes every face's c - n . o into a copy of that table, once, instead of n . o for each ray. The outputs
are those of the whole batch shaded at once, bit for bit. Embree and numpy release the GIL, so with
`set_render_threads(n)` a call's chunks are cast and shaded by n threads, with the same outputs.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

from vpnav.errors import VpnavError
from vpnav.world.geometry import NUM_VIEWS, PANO_VFOV_DEG, direction, view_angles
from vpnav.world.scene import Scene

MAX_IMAGE_SIZE = 4096
AMBIENT = 0.3
ATTENUATION_DISTANCE = 6.0  # d0: brightness halves at this distance along the ray
CHUNK_RAYS = 8192  # at most this many rays are cast and shaded together (whole views, at least one)
# Columns of the per-face table: the plane n . x = c, the colour (RGB 0..255) and a pad to 32 bytes.
NORMAL, OFFSET, COLOR, FACE_TABLE_WIDTH = (0, 1, 2), 3, (4, 5, 6), 8


@dataclass
class View:
    """Rendered view(s): rgb (..., H, W, 3) uint8 and z-depth (..., H, W) float32 metres (0 = no hit)."""

    rgb: np.ndarray
    depth: np.ndarray


class _RenderThreads:
    """The process's rendering threads (set_render_threads): Embree and numpy release the GIL, so chunks of one
    render_many call are cast and shaded side by side."""

    def __init__(self) -> None:
        self.count = 1
        self._pool: ThreadPoolExecutor | None = None

    def pool(self) -> ThreadPoolExecutor:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.count, thread_name_prefix="vpnav-render")
        return self._pool

    def set(self, count: int) -> None:
        if count < 1:
            raise VpnavError(f"rendering needs at least one thread, got {count}")
        if count != self.count and self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        self.count = count


_THREADS = _RenderThreads()


def set_render_threads(count: int) -> None:
    """Cast and shade with `count` threads (1, the default: in the calling thread). The outputs do not depend on
    it: every chunk's rays are cast and shaded on their own."""
    _THREADS.set(count)


def render_threads() -> int:
    return _THREADS.count


def check_image_size(width: int, height: int) -> None:
    """A VpnavError unless both sides are integers in 1..MAX_IMAGE_SIZE."""
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise VpnavError(f"image {name} must be an integer, got {value!r}")
        if not 0 < value <= MAX_IMAGE_SIZE:
            raise VpnavError(f"image {name} must be in 1..{MAX_IMAGE_SIZE}, got {value}")


def image_size(size: tuple[int, int]) -> tuple[int, int]:
    """A checked (width, height) pair."""
    if not isinstance(size, tuple | list) or len(size) != 2:
        raise VpnavError(f"image size must be a (width, height) pair, got {size!r}")
    check_image_size(*size)
    return size[0], size[1]


def camera_rays(vfov_deg: float, width: int, height: int) -> np.ndarray:
    """(H * W, 3) float32 camera-frame ray directions (right, up, forward = 1), row-major from the top left."""
    check_image_size(width, height)
    if not 0.0 < float(vfov_deg) < 180.0:
        raise VpnavError(f"vertical field of view must be in (0, 180) degrees, got {vfov_deg}")
    focal = (height / 2.0) / np.tan(np.radians(vfov_deg) / 2.0)
    x = (np.arange(width) + 0.5 - width / 2.0) / focal
    y = (height / 2.0 - np.arange(height) - 0.5) / focal
    xx, yy = np.meshgrid(x, y)
    return np.stack([xx, yy, np.ones_like(xx)], -1).reshape(-1, 3).astype(np.float32)


@functools.lru_cache(maxsize=32)
def pixel_tables(vfov_deg: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read-only per-pixel tables of a camera: its (H * W, 3) camera_rays, their float32 lengths and the
    shading's (1 - AMBIENT) / length; computed once per (field of view, size)."""
    rays = camera_rays(vfov_deg, width, height)
    length = np.linalg.norm(rays, axis=1)
    side_gain = (1.0 - AMBIENT) / length
    for table in (rays, length, side_gain):
        table.setflags(write=False)
    return rays, length, side_gain


def dot(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> np.ndarray:
    """(a0 b0 + a1 b1) + a2 b2 of components that broadcast together: the order numpy's einsum sums in."""
    out = np.multiply(a[0], b[0])
    term = np.multiply(a[1], b[1])
    out += term
    np.multiply(a[2], b[2], out=term)
    out += term
    return out


def view_directions(camera: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """(N * H * W, 3) float32 ray directions of N views: camera rays (H * W, 3) turned by frames (N, 3, 3).
    One matrix product per view, so a view's directions are the same whichever batch it is in."""
    return np.matmul(camera[None], frames).reshape(-1, 3)


def position_runs(positions: np.ndarray) -> Iterator[slice]:
    """Slices of the runs of consecutive rows of float32 positions (N, 3) equal to the bit (-0 is not +0), in
    order; none for N = 0."""
    if len(positions) == 0:
        return
    bits = np.ascontiguousarray(positions, np.float32).view(np.uint32)
    moves = (np.flatnonzero((bits[1:] != bits[:-1]).any(axis=1)) + 1).tolist()
    for start, stop in zip([0, *moves], [*moves, len(positions)], strict=True):
        yield slice(start, stop)


def even_chunks(run: slice, most: int) -> Iterator[slice]:
    """A slice cut into the fewest chunks of at most `most` items, as even as they can be, in order."""
    chunks = -(-(run.stop - run.start) // most)
    size = -(-(run.stop - run.start) // chunks)
    for start in range(run.start, run.stop, size):
        yield slice(start, min(start + size, run.stop))


def camera_frames(headings: np.ndarray, elevations: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rows right, up, forward of cameras at the given headings and elevations."""
    forward = direction(headings, elevations)
    right = np.stack([np.cos(headings), -np.sin(headings), np.zeros_like(headings)], -1)
    up = np.cross(right, forward)
    return np.stack([right, up, forward], 1)


def panorama_poses(positions: np.ndarray, base_headings: np.ndarray | float = 0.0
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (P * 36, 3), headings and elevations (P * 36,) of the views of P panoramas, panorama-major."""
    positions = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    p = len(positions)
    base = np.broadcast_to(np.asarray(base_headings, dtype=np.float64), p)
    rel_headings, elevations = view_angles(0.0)
    headings = np.mod(base[:, None] + rel_headings[None], 2 * np.pi).reshape(-1)
    return np.repeat(positions, NUM_VIEWS, axis=0), headings, np.tile(elevations, p)


class Renderer:
    """Ray casts one Scene; the Embree scene and the per-face shading tables are built once."""

    def __init__(self, scene: Scene):
        if len(scene.faces) == 0:
            raise VpnavError(f"scene {scene.scan} has no faces to render")
        self.scene = scene
        self.bounds = scene.bounds
        vertices = np.asarray(scene.vertices, dtype=np.float32)
        faces = np.asarray(scene.faces, dtype=np.int32)
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, vertices, faces)
        tri = vertices[faces].astype(np.float64)
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        # One row per face (columns NORMAL, OFFSET, COLOR). The last row (index F, also reached as -1) is the
        # "no hit" entry: zero plane, black colour.
        num_faces = len(faces)
        self._face_table = np.zeros((num_faces + 1, FACE_TABLE_WIDTH), np.float32)
        self._face_table[:num_faces, NORMAL] = normals
        self._face_table[:num_faces, OFFSET] = np.einsum("ij,ij->i", normals, tri[:, 0])
        self._face_table[:num_faces, COLOR] = scene.face_colors
        self.face_colors = np.ascontiguousarray(self._face_table[:, COLOR])  # (F + 1, 3), last row black
        self.num_faces = num_faces

    # --- ray casting ----------------------------------------------------------------------------

    def raw_first_hit(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """The bare Embree first-hit call: (n,) int32 face index, -1 where nothing is hit."""
        return self._embree.run(origins, directions)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """First hits of rays (n, 3) float32: face index (-1 = miss), ray parameter t (0 = miss) and n . d.

        `t` is in units of the direction's length (metres for unit directions); it comes from the hit face's
        plane, which is cheaper than asking Embree for its own distance output.
        """
        face = self.raw_first_hit(origins, directions)
        t = np.empty(len(face), np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            n_dot_d = self._plane_hits(self._face_rows(self._face_table, face), tuple(directions.T), t,
                                       tuple(origins.T))
        return face, t, n_dot_d

    def _seen_from(self, origin: np.ndarray) -> np.ndarray:
        """The face table with c - n . o in its OFFSET column: the planes as rays from one origin (3,) float32
        need them, for one n . o per face instead of one per ray."""
        table = self._face_table.copy()
        n_dot_o = dot(tuple(table[:, column] for column in NORMAL), tuple(origin))
        np.subtract(table[:, OFFSET], n_dot_o, out=table[:, OFFSET])
        return table

    @staticmethod
    def _face_rows(table: np.ndarray, face: np.ndarray) -> np.ndarray:
        """Rows (..., FACE_TABLE_WIDTH) of a face table at face indices (...); -1 takes the "no hit" row."""
        return np.take(table, face, axis=0, mode="wrap")  # "wrap" skips the default mode's bounds check

    @staticmethod
    def _plane_hits(rows: np.ndarray, direction: tuple, t: np.ndarray, origin: tuple | None = None) -> np.ndarray:
        """n . d of rays whose hit faces have table rows (..., 8); writes their ray parameter into t (...), 0 for a
        miss. direction and origin: the rays' components, three float32 arrays or scalars each, broadcasting
        against the rows' first axes; no origin when the rows come from _seen_from the rays' origin.
        Call it inside np.errstate(divide="ignore", invalid="ignore")."""
        normal = tuple(rows[..., column] for column in NORMAL)
        n_dot_d = dot(normal, direction)
        if origin is None:
            np.divide(rows[..., OFFSET], n_dot_d, out=t)
        else:
            np.subtract(rows[..., OFFSET], dot(normal, origin), out=t)
            t /= n_dot_d
        np.fmax(t, 0.0, out=t)  # misses are 0 / 0 = nan, which fmax turns into 0
        return n_dot_d

    # --- views ----------------------------------------------------------------------------------

    def check_positions(self, positions: np.ndarray) -> np.ndarray:
        """(N, 3) float64 positions; a VpnavError for a bad shape, a non-finite value or a pose outside the mesh."""
        positions = np.asarray(positions, dtype=np.float64)
        if positions.ndim != 2 or positions.shape[1] != 3:
            raise VpnavError(f"camera positions must have shape (N, 3), got {positions.shape}")
        if not np.isfinite(positions).all():
            raise VpnavError("camera positions must be finite")
        outside = np.flatnonzero(((positions < self.bounds[0] - 1e-6) | (positions > self.bounds[1] + 1e-6)).any(1))
        if len(outside):
            p = positions[outside[0]]
            lo, hi = np.round(self.bounds, 3).tolist()
            raise VpnavError(
                f"camera position ({p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}) is outside scene {self.scene.scan} "
                f"(bounds {lo} to {hi})"
            )
        return positions

    def view_frames(self, positions: np.ndarray, headings: np.ndarray, elevations: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Checked positions (N, 3) and camera frames (N, 3, 3) of N views, both float32."""
        positions = self.check_positions(positions)
        n = len(positions)
        headings, elevations = np.broadcast_to(headings, n), np.broadcast_to(elevations, n)
        if not (np.isfinite(headings).all() and np.isfinite(elevations).all()):
            raise VpnavError("camera headings and elevations must be finite")
        frames = camera_frames(headings.astype(np.float64), elevations.astype(np.float64)).astype(np.float32)
        return positions.astype(np.float32), frames

    def view_rays(self, positions: np.ndarray, headings: np.ndarray, elevations: np.ndarray,
                  vfov_deg: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The rays of N views, checked: origins and directions (N * H * W, 3) float32, view-major, row-major.

        A direction's component along its view's optical axis is 1, so the ray parameter at a hit is z-depth.
        These are the rays render_many casts (it makes them a chunk at a time).
        """
        positions, frames = self.view_frames(positions, headings, elevations)
        camera = pixel_tables(vfov_deg, width, height)[0]
        return np.repeat(positions, len(camera), axis=0), view_directions(camera, frames)

    def render_many(self, positions: np.ndarray, headings: np.ndarray, elevations: np.ndarray,
                    vfov_deg: float, width: int, height: int) -> View:
        """N views: positions (N, 3), headings and elevations (N,) radians (or scalars).

        Returns a View with rgb (N, H, W, 3) uint8 and depth (N, H, W) float32.
        """
        positions, frames = self.view_frames(positions, headings, elevations)
        camera, length, side_gain = pixel_tables(vfov_deg, width, height)
        n, pixels = len(positions), len(camera)
        rgb = np.empty((n, pixels, 3), np.uint8)
        depth = np.empty((n, pixels), np.float32)
        views_per_chunk = max(1, CHUNK_RAYS // pixels)
        chunks = []  # (views, face table, ray origin for _plane_hits, origins for Embree) of every chunk
        for run in position_runs(positions):
            origin, run_views = positions[run.start], run.stop - run.start
            # A run with more rays than the scene has faces takes c - n . o from a table of its own.
            table, ray_origin = ((self._seen_from(origin), None) if run_views * pixels > self.num_faces
                                 else (self._face_table, tuple(origin)))
            origins = np.broadcast_to(origin, (min(run_views, views_per_chunk) * pixels, 3))  # no copies
            chunks += [(views, table, ray_origin, origins) for views in even_chunks(run, views_per_chunk)]

        def cast_and_shade(chunk: tuple) -> None:
            views, table, ray_origin, origins = chunk
            directions = view_directions(camera, frames[views])
            face = self.raw_first_hit(origins[:len(directions)], directions)
            rows = self._face_rows(table, face).reshape(-1, pixels, FACE_TABLE_WIDTH)
            directions = directions.reshape(-1, pixels, 3)
            with np.errstate(divide="ignore", invalid="ignore"):
                n_dot_d = self._plane_hits(rows, tuple(directions[..., axis] for axis in range(3)), depth[views],
                                           ray_origin)
                self._shade(rows, depth[views], n_dot_d, length, side_gain, rgb[views])

        if _THREADS.count > 1 and len(chunks) > 1:
            list(_THREADS.pool().map(cast_and_shade, chunks))  # chunks write disjoint views
        else:
            for chunk in chunks:
                cast_and_shade(chunk)
        return View(rgb.reshape(n, height, width, 3), depth.reshape(n, height, width))

    @staticmethod
    def _shade(rows: np.ndarray, depth: np.ndarray, n_dot_d: np.ndarray, length: np.ndarray,
               side_gain: np.ndarray, rgb: np.ndarray) -> None:
        """Writes the module docstring's shading of views (V, H * W) into rgb (V, H * W, 3) uint8, from their
        hit faces' table rows, z-depths and n . d (overwritten) and pixel_tables' lengths and side gains."""
        distance = np.multiply(depth, length)
        distance *= 1.0 / ATTENUATION_DISTANCE
        np.square(distance, out=distance)
        distance += 1.0
        gain = np.abs(n_dot_d, out=n_dot_d)
        gain *= side_gain
        gain += AMBIENT
        gain /= distance
        shaded = distance  # reused for each channel
        for channel, column in enumerate(COLOR):
            np.multiply(rows[..., column], gain, out=shaded)
            rgb[..., channel] = shaded  # truncates to uint8 like astype

    def render(self, position: np.ndarray, heading: float, elevation: float, vfov_deg: float,
               width: int, height: int) -> View:
        """One view: rgb (H, W, 3) uint8, z-depth (H, W) float32 metres (0 = no hit)."""
        position = np.asarray(position, dtype=np.float64)
        if position.shape != (3,):
            raise VpnavError(f"camera position must have 3 coordinates, got shape {position.shape}")
        view = self.render_many(position[None], np.array([heading]), np.array([elevation]), vfov_deg, width, height)
        return View(view.rgb[0], view.depth[0])

    def panoramas(self, positions: np.ndarray, base_headings: np.ndarray | float = 0.0,
                  size: tuple[int, int] = (64, 64)) -> tuple[np.ndarray, np.ndarray]:
        """36-view panoramas at P positions in one renderer call: rgb (P, 36, H, W, 3), depth (P, 36, H, W).

        View i of a panorama has heading base + (i % 12) * 30 deg and elevation (-30, 0, +30)[i // 12] deg,
        with a 60 deg vertical field of view; `size` is (width, height).
        """
        positions = self.check_positions(positions)
        p = len(positions)
        width, height = image_size(size)
        view = self.render_many(*panorama_poses(positions, base_headings), PANO_VFOV_DEG, width, height)
        return (view.rgb.reshape(p, NUM_VIEWS, height, width, 3), view.depth.reshape(p, NUM_VIEWS, height, width))

    def panorama(self, position: np.ndarray, base_heading: float = 0.0,
                 size: tuple[int, int] = (64, 64)) -> tuple[np.ndarray, np.ndarray]:
        """One 36-view panorama: rgb (36, H, W, 3) uint8, depth (36, H, W) float32; view 12 faces base_heading."""
        position = np.asarray(position, dtype=np.float64)
        if position.shape != (3,):
            raise VpnavError(f"camera position must have 3 coordinates, got shape {position.shape}")
        rgb, depth = self.panoramas(position[None], base_heading, size)
        return rgb[0], depth[0]
