"""The Embree renderer on a box room whose walls sit at known distances and have known colours."""

import numpy as np
import pytest
from PIL import Image

from vpnav.cli import main
from vpnav.cli.render import panorama_sheet
from vpnav.errors import VpnavError
from vpnav.render.raycast import Renderer
from vpnav.world.graph import NavGraph, save_graph
from vpnav.world.meshio import save_scene
from vpnav.world.scene import LABEL_ID, Floor, Scene

X_MIN, X_MAX, Y_MIN, Y_MAX, Z_TOP = -3.0, 3.0, -4.0, 5.0, 2.5
CAMERA = np.array([0.0, 0.0, 1.5])
RED, BLUE, GREEN, YELLOW = (200, 0, 0), (0, 0, 200), (0, 200, 0), (200, 200, 0)
FLOOR, CEILING = (90, 60, 30), (240, 240, 240)


def box_room() -> Scene:
    """A room: red wall at x = 3, blue at y = 5, green at x = -3, yellow at y = -4, floor z = 0, ceiling z = 2.5."""
    corners = np.array([[x, y, z] for z in (0.0, Z_TOP) for y in (Y_MIN, Y_MAX) for x in (X_MIN, X_MAX)])
    # corner index = 4 * (z is top) + 2 * (y is max) + (x is max)
    quads = {  # (corner ids, colour, label)
        "+x": ((1, 3, 7, 5), RED, "wall"),
        "+y": ((2, 6, 7, 3), BLUE, "wall"),
        "-x": ((0, 4, 6, 2), GREEN, "wall"),
        "-y": ((0, 1, 5, 4), YELLOW, "wall"),
        "floor": ((0, 2, 3, 1), FLOOR, "floor"),
        "ceiling": ((4, 5, 7, 6), CEILING, "ceiling"),
    }
    faces, colors, labels = [], [], []
    for (a, b, c, d), color, label in quads.values():
        faces += [[a, b, c], [a, c, d]]
        colors += [color, color]
        labels += [LABEL_ID[label]] * 2
    n = len(faces)
    return Scene("box", corners, np.array(faces), np.array(colors, np.uint8), np.array(labels, np.int16),
                 np.zeros(n, np.int16), [Floor(0, 0.0, Z_TOP - 0.1)])


@pytest.fixture(scope="module")
def renderer() -> Renderer:
    return Renderer(box_room())


def centre_pixel(rgb: np.ndarray) -> np.ndarray:
    h, w = rgb.shape[:2]
    return rgb[h // 2, w // 2].astype(int)


def dominant_channel(pixel: np.ndarray) -> int:
    return int(np.argmax(pixel))


def test_depth_is_z_depth_to_the_wall(renderer):
    # At heading pi/2 the camera faces the red wall 3 m away: every pixel on it has z-depth 3 m.
    view = renderer.render(CAMERA, np.pi / 2, 0.0, 90.0, 64, 48)
    assert view.rgb.shape == (48, 64, 3) and view.rgb.dtype == np.uint8
    assert view.depth.shape == (48, 64) and view.depth.dtype == np.float32
    # A 90 deg vertical FOV at 3 m spans 6 m; the wall is 2.5 m tall so rows near the centre see it.
    rows = slice(20, 28)
    assert np.abs(view.depth[rows] - 3.0).max() < 0.01
    # Off-centre pixels see the wall farther along the ray but at the same z-depth.
    assert np.abs(view.depth[24, 0] - 3.0) < 0.01 and np.abs(view.depth[24, 63] - 3.0) < 0.01


def test_depth_to_floor_off_centre(renderer):
    # Looking straight down from 1.5 m: the floor is a plane at z-depth 1.5 everywhere.
    view = renderer.render(CAMERA, 0.0, -np.pi / 2 + 1e-6, 60.0, 32, 32)
    assert np.abs(view.depth - 1.5).max() < 0.01


def test_heading_convention(renderer):
    red = renderer.render(CAMERA, np.pi / 2, 0.0, 60.0, 32, 32).rgb
    blue = renderer.render(CAMERA, 0.0, 0.0, 60.0, 32, 32).rgb
    assert dominant_channel(centre_pixel(red)) == 0 and centre_pixel(red)[1] == 0
    assert dominant_channel(centre_pixel(blue)) == 2 and centre_pixel(blue)[0] == 0


def test_image_right_is_plus_x_at_heading_zero(renderer):
    # Near the corner of the blue (+y) and red (+x) walls with a wide view, the red wall fills the right edge
    # and the green (-x) wall the left edge.
    view = renderer.render(np.array([0.5, 3.5, 1.5]), 0.0, 0.0, 120.0, 64, 32)
    left, right = view.rgb[16, 0].astype(int), view.rgb[16, -1].astype(int)
    assert dominant_channel(right) == 0 and right[1] == 0
    assert dominant_channel(left) == 1 and left[0] == 0


def test_elevation_sees_ceiling_and_floor(renderer):
    up = renderer.render(CAMERA, 0.0, np.radians(89.0), 30.0, 16, 16)
    down = renderer.render(CAMERA, 0.0, np.radians(-89.0), 30.0, 16, 16)
    assert np.abs(up.depth - 1.0).max() < 0.02 and np.abs(down.depth - 1.5).max() < 0.02
    assert (centre_pixel(up.rgb) == centre_pixel(up.rgb)[0]).all()  # ceiling is grey
    assert centre_pixel(down.rgb)[0] > centre_pixel(down.rgb)[2]  # floor is brown
    # Image up is world up: looking at the horizon, the top row sees the ceiling and the bottom row the floor.
    level = renderer.render(CAMERA, 0.0, 0.0, 150.0, 8, 64)
    top, bottom = level.rgb[0, 4].astype(int), level.rgb[-1, 4].astype(int)
    assert top[0] == top[1] == top[2] and bottom[0] > bottom[2]


def test_shading_is_brighter_when_near(renderer):
    near = renderer.render(np.array([2.0, 0.0, 1.5]), np.pi / 2, 0.0, 60.0, 16, 16)
    far = renderer.render(np.array([-1.5, 0.0, 1.5]), np.pi / 2, 0.0, 60.0, 16, 16)
    assert centre_pixel(near.rgb)[0] > centre_pixel(far.rgb)[0] > 0


def test_panorama_view_indices(renderer):
    rgb, depth = renderer.panorama(CAMERA, base_heading=0.0, size=(25, 25))  # odd: pixel 12 is the centre
    assert rgb.shape == (36, 25, 25, 3) and depth.shape == (36, 25, 25)
    # Views 0-11 look down (floor at the centre), 24-35 up (ceiling), 12 faces the base heading (+y, blue)
    # and 15 = 12 + 3 faces base + 90 deg (+x, red).
    assert dominant_channel(centre_pixel(rgb[15])) == 0 and centre_pixel(rgb[15])[1] == 0
    assert dominant_channel(centre_pixel(rgb[12])) == 2
    # The central ray of a view at -30 deg meets the floor 1.5 / sin(30 deg) = 3 m away, that of a view at
    # +30 deg the ceiling at 1 / sin(30 deg) = 2 m; along the optical axis range equals z-depth.
    assert np.abs(depth[:12, 12, 12] - 3.0).max() < 0.01
    assert np.abs(depth[24:, 12, 12] - 2.0).max() < 0.01
    # Rotating the base heading by 90 deg shifts the views by three headings.
    turned, _ = renderer.panorama(CAMERA, base_heading=np.pi / 2, size=(25, 25))
    np.testing.assert_array_equal(turned[12], rgb[15])


def test_render_many_equals_render(renderer):
    rng = np.random.default_rng(0)
    positions = rng.uniform([-1.5, -3.5, 0.3], [2.5, 4.5, 2.2], size=(5, 3))
    headings = rng.uniform(0, 2 * np.pi, 5)
    elevations = rng.uniform(-1.0, 1.0, 5)
    many = renderer.render_many(positions, headings, elevations, 75.0, 20, 14)
    for i in range(5):
        one = renderer.render(positions[i], headings[i], elevations[i], 75.0, 20, 14)
        np.testing.assert_array_equal(many.rgb[i], one.rgb)
        np.testing.assert_array_equal(many.depth[i], one.depth)


def test_panoramas_batch_equals_single(renderer):
    positions = np.array([[0.0, 0.0, 1.5], [1.0, 2.0, 1.2]])
    rgb, depth = renderer.panoramas(positions, np.array([0.0, 1.0]), size=(8, 8))
    one_rgb, one_depth = renderer.panorama(positions[1], 1.0, size=(8, 8))
    np.testing.assert_array_equal(rgb[1], one_rgb)
    np.testing.assert_array_equal(depth[1], one_depth)


def test_miss_is_black_with_zero_depth():
    # An open scene: one floor quad; rays towards the sky hit nothing.
    scene = box_room()
    keep = scene.face_category == LABEL_ID["floor"]
    open_scene = Scene("open", scene.vertices, scene.faces[keep], scene.face_colors[keep],
                       scene.face_category[keep], scene.face_room[keep], scene.floors)
    view = Renderer(open_scene).render(CAMERA, 0.0, np.radians(60.0), 60.0, 8, 8)
    assert (view.rgb == 0).all() and (view.depth == 0).all()


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"position": np.array([10.0, 0.0, 1.5])}, "outside scene box"),
        ({"position": np.array([np.nan, 0.0, 1.5])}, "finite"),
        ({"position": np.array([0.0, 1.5])}, "3 coordinates"),
        ({"width": 0}, "width"),
        ({"height": 5000}, "height"),
        ({"width": 12.5}, "integer"),
        ({"vfov_deg": 0.0}, "field of view"),
        ({"vfov_deg": 180.0}, "field of view"),
    ],
)
def test_bad_input_raises(renderer, kwargs, message):
    args = {"position": CAMERA, "heading": 0.0, "elevation": 0.0, "vfov_deg": 60.0, "width": 8, "height": 8}
    with pytest.raises(VpnavError, match=message):
        renderer.render(**{**args, **kwargs})


def test_bad_panorama_size_raises(renderer):
    with pytest.raises(VpnavError, match="size"):
        renderer.panorama(CAMERA, size=(8,))


def test_panorama_sheet_layout(renderer):
    rgb, _ = renderer.panorama(CAMERA, size=(32, 32))
    sheet = panorama_sheet(rgb, gap=2, labels=False)
    assert sheet.shape == (3 * 32 + 2 * 2, 12 * 32 + 11 * 2, 3)
    # Top row is view 24 (looking up), middle row starts with view 12, bottom row with view 0.
    np.testing.assert_array_equal(sheet[:32, :32], rgb[24])
    np.testing.assert_array_equal(sheet[34:66, 34:66], rgb[13])
    np.testing.assert_array_equal(sheet[68:, :32], rgb[0])
    assert (sheet[32:34] == 255).all()
    labelled = panorama_sheet(rgb)
    assert labelled.shape == sheet.shape and not np.array_equal(labelled, sheet)


def test_render_command_writes_the_sheet(tmp_path, capsys):
    scene = box_room()
    save_scene(scene, tmp_path / "scenes")
    save_graph(NavGraph("box", ["vp"], [CAMERA], [1.5], np.zeros((1, 1), bool)), tmp_path / "connectivity")
    out = tmp_path / "pano.png"
    args = ["render", "--data", str(tmp_path), "--scan", "box", "--viewpoint", "vp", "--size", "40"]
    assert main([*args, "--out", str(out)]) == 0
    with Image.open(out) as im:
        assert im.size == (12 * 40 + 11 * 2, 3 * 40 + 2 * 2)
    assert main([*args[:-4], "--viewpoint", "nope", "--out", str(tmp_path / "x.png")]) == 2
    assert "viewpoint nope is not in scan box" in capsys.readouterr().err
    assert not (tmp_path / "x.png").exists()
