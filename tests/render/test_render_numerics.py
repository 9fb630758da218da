"""The renderer's RGB and depth, bit for bit, against a ray-by-ray float32 reference of its documented shading.

VPNet's training inputs and the discrete demo's results depend on these bits, so any faster path must give
exactly what this reference gives. The reference follows the module docstring one ray at a time with float32
scalars, in the documented order of operations: t = (c - n . o) / (n . d) with n . x = (n0 x0 + n1 x1) + n2 x2,
and colour x (ambient + (1 - ambient) |n . d| / |d|) / (1 + (t |d| / d0)^2) truncated to uint8.
The scene is the box room turned off the axes, so that the walls' normals have no zero component and the order
of every product and sum shows in the result.
"""

import zlib

import numpy as np
import pytest

from tests.render.test_raycast import CAMERA, box_room
from vpnav.errors import VpnavError
from vpnav.render import raycast
from vpnav.render.raycast import Renderer, camera_frames, camera_rays, panorama_poses
from vpnav.render.topview import render_floor_maps
from vpnav.world.scene import Scene

f32 = np.float32


def turn(points: np.ndarray) -> np.ndarray:
    """Points rotated 0.4 rad about z and 0.15 rad about x, around the box room's camera."""
    cz, sz, cx, sx = np.cos(0.4), np.sin(0.4), np.cos(0.15), np.sin(0.15)
    about_z = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
    about_x = np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]])
    return (points - CAMERA) @ (about_x @ about_z).T + CAMERA


@pytest.fixture(scope="module")
def tilted() -> tuple[Scene, Renderer]:
    """The box room turned, each face a bright colour of its own, so that every channel shows the shading."""
    room = box_room()
    colors = np.random.default_rng(0).integers(100, 256, size=(len(room.faces), 3)).astype(np.uint8)
    scene = Scene("tilted", turn(room.vertices), room.faces, colors, room.face_category, room.face_room,
                  room.floors)
    return scene, Renderer(scene)


def face_planes(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Per face: the float32 unit normal n and float32 offset c of its plane n . x = c (computed in float64)."""
    tri = np.asarray(scene.vertices, np.float32)[scene.faces].astype(np.float64)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    offsets = [(n[0] * v[0] + n[1] * v[1]) + n[2] * v[2] for n, v in zip(normals, tri[:, 0], strict=True)]
    return normals.astype(np.float32), np.array(offsets).astype(np.float32)


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise float32 dot products of (..., 3) arrays, summed left to right."""
    a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
    return (a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]) + a[..., 2] * b[..., 2]


def reference_hits(scene: Scene, face: np.ndarray, origins: np.ndarray, directions: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """n . d and the ray parameter t >= 0 of rays (..., 3) that hit `face` (...,): both 0 for a miss (-1)."""
    normals, offsets = face_planes(scene)
    hit = face >= 0
    n = np.where(hit[..., None], normals[face], f32(0.0))
    c = np.where(hit, offsets[face], f32(0.0))
    n_dot_d = dot(n, directions)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (c - dot(n, origins)) / n_dot_d
    return n_dot_d, np.fmax(t, f32(0.0))


def reference_shading(scene: Scene, face: np.ndarray, t: np.ndarray, n_dot_d: np.ndarray, camera: np.ndarray
                      ) -> np.ndarray:
    """Colour x shading factor, (N, H * W, 3) float32 before the cast to uint8, of N views' hits (N, H * W)."""
    length = np.sqrt(dot(camera, camera))
    distance = (t * length) * f32(1.0 / raycast.ATTENUATION_DISTANCE)
    distance = distance * distance + f32(1.0)
    gain = (np.abs(n_dot_d) * (f32(1.0 - raycast.AMBIENT) / length) + f32(raycast.AMBIENT)) / distance
    colors = np.where((face >= 0)[..., None], np.asarray(scene.face_colors, np.float32)[face], f32(0.0))
    return colors * gain[..., None]


def reference_rays(renderer: Renderer, positions, headings, elevations, vfov_deg, width, height):
    """Camera rays (H * W, 3), origins and directions (N, H * W, 3) and hit faces (N, H * W) of N views."""
    camera = camera_rays(vfov_deg, width, height)
    frames = camera_frames(np.asarray(headings, np.float64), np.asarray(elevations, np.float64)).astype(np.float32)
    directions = np.matmul(camera[None], frames)
    origins = np.broadcast_to(np.asarray(positions, np.float32)[:, None], directions.shape)
    face = renderer.raw_first_hit(np.ascontiguousarray(origins).reshape(-1, 3), directions.reshape(-1, 3))
    return camera, origins, directions, face.reshape(directions.shape[:2])


def reference_render(scene: Scene, renderer: Renderer, positions, headings, elevations, vfov_deg, width, height):
    """rgb (N, H, W, 3) uint8 and depth (N, H, W) float32 from the documented camera and shading."""
    camera, origins, directions, face = reference_rays(renderer, positions, headings, elevations, vfov_deg,
                                                       width, height)
    n_dot_d, t = reference_hits(scene, face, origins, directions)
    rgb = reference_shading(scene, face, t, n_dot_d, camera).astype(np.uint8)
    return rgb.reshape(-1, height, width, 3), t.reshape(-1, height, width)


@pytest.mark.parametrize("size", [(33, 25), (3, 3)])
@pytest.mark.parametrize(("chunk_rays", "threads"), [(None, 1), (2000, 1), (2000, 3)])
def test_render_many_is_bit_identical_to_the_reference(tilted, monkeypatch, request, chunk_rays, threads, size):
    """Runs of views at one position, as panoramas and agents render them, in chunks of two views (33 x 25) or
    all at once, in the calling thread or by three threads; at 3 x 3 the single-view runs have fewer rays (9) than
    the room has faces (12), so they take n . o per ray while the others take it from their own table."""
    scene, renderer = tilted
    if chunk_rays is not None:
        monkeypatch.setattr(raycast, "CHUNK_RAYS", chunk_rays)
    raycast.set_render_threads(threads)
    request.addfinalizer(lambda: raycast.set_render_threads(1))
    rng = np.random.default_rng(1)
    runs = [1, 4, 7, 2, 12, 1, 9, 5]
    positions = np.repeat(turn(rng.uniform([-1.5, -3.0, 0.4], [2.5, 4.0, 2.1], size=(len(runs), 3))), runs, axis=0)
    headings, elevations = rng.uniform(0, 2 * np.pi, 41), rng.uniform(-1.2, 1.2, 41)
    view = renderer.render_many(positions, headings, elevations, 75.0, *size)
    rgb, depth = reference_render(scene, renderer, positions, headings, elevations, 75.0, *size)
    assert (rgb > 0).any(axis=-1).mean() > 0.9  # the test sees shaded walls, not the black background
    np.testing.assert_array_equal(view.depth, depth)
    np.testing.assert_array_equal(view.rgb, rgb)


def test_rendering_needs_a_thread():
    with pytest.raises(VpnavError, match="at least one thread"):
        raycast.set_render_threads(0)


def test_views_with_fewer_rays_than_faces_are_bit_identical_too(tilted):
    """One 3 x 3 view at each of 300 positions: every run has fewer rays than the room has faces."""
    scene, renderer = tilted
    rng = np.random.default_rng(3)
    positions = turn(rng.uniform([-1.5, -3.0, 0.4], [2.5, 4.0, 2.1], size=(300, 3)))
    headings, elevations = rng.uniform(0, 2 * np.pi, 300), rng.uniform(-1.2, 1.2, 300)
    view = renderer.render_many(positions, headings, elevations, 90.0, 3, 3)
    rgb, depth = reference_render(scene, renderer, positions, headings, elevations, 90.0, 3, 3)
    np.testing.assert_array_equal(view.depth, depth)
    np.testing.assert_array_equal(view.rgb, rgb)


def test_views_are_chunked_by_position_and_evenly():
    positions = np.repeat(np.arange(4.0)[:, None] * [1.0, 0.0, 0.0], [36, 1, 5, 3], axis=0)
    runs = list(raycast.position_runs(positions))
    assert [(run.start, run.stop) for run in runs] == [(0, 36), (36, 37), (37, 42), (42, 45)]
    chunks = [chunk for run in runs for chunk in raycast.even_chunks(run, 4)]
    assert [c.stop - c.start for c in chunks] == [4] * 9 + [1, 3, 2, 3]
    assert all(a.stop == b.start for a, b in zip(chunks, chunks[1:], strict=False))
    assert [c.stop - c.start for c in raycast.even_chunks(slice(0, 36), 32)] == [18, 18]


def test_panoramas_are_bit_identical_to_the_reference(tilted):
    scene, renderer = tilted
    positions = turn(np.array([[0.0, 0.0, 1.5], [1.0, 2.0, 1.2], [-1.0, -2.5, 0.8], [2.0, 3.5, 2.0]]))
    base_headings = np.array([0.0, 1.0, 2.5, 4.0])
    rgb, depth = renderer.panoramas(positions, base_headings, size=(64, 48))  # 442,368 rays
    poses = panorama_poses(positions, base_headings)
    want_rgb, want_depth = reference_render(scene, renderer, *poses, 60.0, 64, 48)
    np.testing.assert_array_equal(depth.reshape(want_depth.shape), want_depth)
    np.testing.assert_array_equal(rgb.reshape(want_rgb.shape), want_rgb)


def test_cast_is_bit_identical_to_the_reference(tilted):
    scene, renderer = tilted
    rng = np.random.default_rng(2)
    origins = turn(rng.uniform([-1.5, -3.0, 0.4], [2.5, 4.0, 2.1], size=(100_000, 3))).astype(np.float32)
    directions = rng.normal(size=(100_000, 3)).astype(np.float32)
    face, t, n_dot_d = renderer.cast(origins, directions)
    want_n_dot_d, want_t = reference_hits(scene, face, origins, directions)
    np.testing.assert_array_equal(n_dot_d, want_n_dot_d)
    np.testing.assert_array_equal(t, want_t)


def test_shading_factors_are_bit_identical_before_the_cast(tilted):
    """The uint8 cast hides most one-ulp changes of the shading; with a float32 image the renderer's shading step
    keeps its products, which must equal the reference's to the bit."""
    scene, renderer = tilted
    positions = turn(np.array([[0.0, 0.0, 1.5], [1.0, 2.0, 1.2]]))
    poses = panorama_poses(positions, np.array([0.5, 2.0]))
    camera, origins, directions, face = reference_rays(renderer, *poses, 60.0, 40, 30)
    n_dot_d, t = reference_hits(scene, face, origins, directions)
    shaded = np.zeros((*face.shape, 3), np.float32)
    _, length, side_gain = raycast.pixel_tables(60.0, 40, 30)
    renderer._shade(renderer._face_rows(renderer._face_table, face), t, n_dot_d.copy(), length, side_gain, shaded)
    np.testing.assert_array_equal(shaded, reference_shading(scene, face, t, n_dot_d, camera))


def test_floor_maps_keep_their_bits(tilted):
    """The top view shades from cast's outputs; its checksum was taken before the renderer was made faster."""
    scene, renderer = tilted
    _, maps = render_floor_maps(scene, mpp=0.1, renderer=renderer)
    assert [m.shape for m in maps] == [(129, 111, 3)]
    assert zlib.crc32(maps[0].tobytes()) == 805013564


def test_no_views_give_empty_images(tilted):
    _, renderer = tilted
    view = renderer.render_many(np.zeros((0, 3)), np.zeros(0), np.zeros(0), 60.0, 5, 4)
    assert view.rgb.shape == (0, 4, 5, 3) and view.depth.shape == (0, 4, 5)
    assert view.rgb.dtype == np.uint8 and view.depth.dtype == np.float32


def test_runs_split_where_a_coordinate_changes_sign_of_zero():
    """+0 and -0 compare equal but are different origins to the bits of n . o."""
    positions = np.array([[0.0, 1.0, 1.0], [-0.0, 1.0, 1.0], [-0.0, 1.0, 1.0]], np.float32)
    assert [(run.start, run.stop) for run in raycast.position_runs(positions)] == [(0, 1), (1, 3)]
    assert list(raycast.position_runs(positions[:0])) == []
