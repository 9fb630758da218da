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
The background is black. Everything is cast in one Embree call per batch.
"""

from __future__ import annotations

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


@dataclass
class View:
    """Rendered view(s): rgb (..., H, W, 3) uint8 and z-depth (..., H, W) float32 metres (0 = no hit)."""

    rgb: np.ndarray
    depth: np.ndarray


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
        # Face planes n . x = c as rows (n, c). The last row (index F, also reached as -1) is the "no hit"
        # entry: zero plane, black colour.
        num_faces = len(faces)
        self._planes = np.zeros((num_faces + 1, 4), np.float32)
        self._planes[:num_faces, :3] = normals
        self._planes[:num_faces, 3] = np.einsum("ij,ij->i", normals, tri[:, 0])
        self.face_colors = np.zeros((num_faces + 1, 3), np.float32)  # RGB 0..255, last row black
        self.face_colors[:num_faces] = scene.face_colors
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
        planes = np.take(self._planes, face, axis=0)  # face -1 takes the zero "no hit" row
        normals = planes[:, :3]
        n_dot_d = np.einsum("ij,ij->i", normals, directions)
        t = planes[:, 3] - np.einsum("ij,ij->i", normals, origins)
        with np.errstate(divide="ignore", invalid="ignore"):
            t /= n_dot_d
        np.fmax(t, 0.0, out=t)  # misses are 0 / 0 = nan, which fmax turns into 0
        return face, t, n_dot_d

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

    def view_rays(self, positions: np.ndarray, headings: np.ndarray, elevations: np.ndarray,
                  vfov_deg: float, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        """The rays of N views, checked: origins and directions (N * H * W, 3) float32, view-major, row-major.

        A direction's component along its view's optical axis is 1, so the ray parameter at a hit is z-depth.
        """
        positions = self.check_positions(positions)
        n = len(positions)
        headings, elevations = np.broadcast_to(headings, n), np.broadcast_to(elevations, n)
        if not (np.isfinite(headings).all() and np.isfinite(elevations).all()):
            raise VpnavError("camera headings and elevations must be finite")
        cam = camera_rays(vfov_deg, width, height)
        frames = camera_frames(headings.astype(np.float64), elevations.astype(np.float64)).astype(np.float32)
        directions = np.matmul(cam[None], frames).reshape(-1, 3)
        origins = np.repeat(positions.astype(np.float32), len(cam), axis=0)
        return origins, directions

    def render_many(self, positions: np.ndarray, headings: np.ndarray, elevations: np.ndarray,
                    vfov_deg: float, width: int, height: int) -> View:
        """N views in one Embree call: positions (N, 3), headings and elevations (N,) radians (or scalars).

        Returns a View with rgb (N, H, W, 3) uint8 and depth (N, H, W) float32.
        """
        origins, directions = self.view_rays(positions, headings, elevations, vfov_deg, width, height)
        pixels = width * height
        n = len(origins) // pixels
        face, depth, n_dot_d = self.cast(origins, directions)
        # Shading per pixel, with the per-pixel ray length broadcast over the views.
        ray_length = np.linalg.norm(camera_rays(vfov_deg, width, height), axis=1)
        distance = depth.reshape(n, pixels) * ray_length
        distance *= 1.0 / ATTENUATION_DISTANCE
        np.square(distance, out=distance)
        distance += 1.0
        gain = np.abs(n_dot_d).reshape(n, pixels)
        gain *= (1.0 - AMBIENT) / ray_length
        gain += AMBIENT
        gain /= distance
        rgb = np.take(self.face_colors, face, axis=0)
        rgb *= gain.reshape(-1, 1)
        rgb = rgb.astype(np.uint8)
        return View(rgb.reshape(n, height, width, 3), depth.reshape(n, height, width))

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
        """36-view panoramas at P positions in one Embree call: rgb (P, 36, H, W, 3), depth (P, 36, H, W).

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
