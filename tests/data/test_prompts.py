"""Visual prompts at pixel level: arrows, crops, forms, floor order, rotation, noise, taps, sources, bad input."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from vpnav.cli import main
from vpnav.data.episodes import ContinuousEpisode, Episode, save_episodes
from vpnav.data.maps import MapStore, write_all_entries
from vpnav.data.prompts import (
    ARROW_SHORTEN,
    ARROW_TIP,
    CROP_MARGIN,
    DrawnPrompts,
    Noise,
    PrecomputedPrompts,
    continuous_waypoints,
    crop_box,
    draw_prompt,
    fill_holes,
    floor_runs,
    parse_noise,
    prompt_dir,
    prompt_from_taps,
    render_floor,
    repair_salt_and_pepper,
    rotate_prompts,
    route_prompt_from_taps,
    salt_and_pepper,
)
from vpnav.errors import VpnavError
from vpnav.world.mapframe import MapFrame, floor_image_path, write_floor_image

GREY = 150
POINTS = np.array([[100.0, 100.0], [250.0, 130.0], [200.0, 280.0]])


def grey_map(height: int = 400, width: int = 400) -> np.ndarray:
    return np.full((height, width, 3), GREY, np.uint8)


def green_mask(image: np.ndarray, margin: int = 40) -> np.ndarray:
    img = image.astype(int)
    return (img[..., 1] - img[..., 0] > margin) & (img[..., 1] - img[..., 2] > margin)


def red_mask(image: np.ndarray) -> np.ndarray:
    img = image.astype(int)
    return (img[..., 0] - img[..., 1] > 60) & (img[..., 0] - img[..., 2] > 60)


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1)


def identity_render(floor_map: np.ndarray, points: np.ndarray, form: str, **kw) -> tuple[np.ndarray, tuple]:
    """Render with the output size equal to the crop side, so no resampling: pixels map 1:1 to the crop."""
    box = crop_box(points, floor_map.shape[1], floor_map.shape[0])
    assert box[2] - box[0] == box[3] - box[1]
    return render_floor(floor_map, points, np.arange(1, len(points) + 1), form, box[2] - box[0], **kw), box


def test_arrows_are_green_between_consecutive_waypoints_and_not_on_them():
    lines, box = identity_render(grey_map(), POINTS, "e")
    bare, _ = identity_render(grey_map(), POINTS, "b")
    changed = (lines != bare).any(2)
    assert changed.sum() > 300
    pixels = lines[changed].astype(int)
    assert (pixels[:, 1] > pixels[:, 0]).all() and (pixels[:, 1] > pixels[:, 2]).all()
    assert ((pixels == [0, 255, 0]).all(1)).sum() > 200
    xy = np.argwhere(changed)[:, ::-1] + np.array(box[:2])
    to_waypoints = np.linalg.norm(xy[:, None, :] - POINTS[None], axis=-1).min(1)
    assert to_waypoints.min() > 6.0  # shortened by 9 px: only the anti-aliased tip edge comes nearer than 9
    for i in range(2):  # each arrow's pixels lie along its own segment
        wing = ARROW_TIP * np.linalg.norm(POINTS[i + 1] - POINTS[i]) * np.sqrt(0.5) + 3
        near_i = segment_distance(xy.astype(float), POINTS[i], POINTS[i + 1]) <= wing
        assert near_i.sum() > 100
    to_segments = np.minimum(segment_distance(xy.astype(float), POINTS[0], POINTS[1]),
                             segment_distance(xy.astype(float), POINTS[1], POINTS[2]))
    assert to_segments.max() <= ARROW_TIP * 181 * np.sqrt(0.5) + 3
    midpoint_wrong_pair = np.round((POINTS[0] + POINTS[2]) / 2 - box[:2]).astype(int)
    assert not changed[midpoint_wrong_pair[1] - 3: midpoint_wrong_pair[1] + 4,
                       midpoint_wrong_pair[0] - 3: midpoint_wrong_pair[0] + 4].any()
    assert ARROW_SHORTEN == 9


def test_crop_side_and_centre_follow_the_rule():
    pts = np.array([[300.0, 200.0], [450.0, 280.0]])  # w = 150, h = 80
    assert crop_box(pts, 1000, 800) == (270, 136, 480, 346)  # 375 - 104.5 and 240 - 104.5, rounded half-even
    side = 150 + CROP_MARGIN
    x0, y0, x1, y1 = crop_box(pts, 1000, 800)
    assert (x1 - x0, y1 - y0) == (side, side)
    assert x0 + (side - 1) / 2 == pytest.approx(375, abs=0.5) and y0 + (side - 1) / 2 == pytest.approx(240, abs=0.5)
    assert crop_box(np.array([[5.0, 10.0], [40.0, 20.0]]), 1000, 800) == (0, 0, 71, 63)  # clamped at the corner

    rng = np.random.default_rng(0)
    textured = rng.integers(10, 250, (800, 1000, 3)).astype(np.uint8)  # no pixel has grey value <= 1
    image = render_floor(textured, pts, np.arange(1, 3), "b", side)
    np.testing.assert_array_equal(image, textured[y0:y1, x0:x1])


def test_tight_crop_keeps_only_non_black_pixels_including_the_drawing():
    floor_map = np.zeros((400, 400, 3), np.uint8)
    floor_map[120:260, 90:240] = GREY  # the walkable part; the trajectory crop also covers black around it
    pts = np.array([[110.0, 140.0], [220.0, 240.0]])
    box = crop_box(pts, 400, 400)
    assert box[0] < 90 and box[2] > 240
    bare = render_floor(floor_map, pts, np.arange(1, 3), "b", 150)  # tight crop is 150 x 140, resized to 150
    assert (bare.reshape(-1, 3) == GREY).all()
    black = np.zeros((400, 400, 3), np.uint8)  # only the arrow is non-black: the crop is its bounding box
    image = render_floor(black, pts, np.arange(1, 3), "e", 64)
    assert green_mask(image)[[0, -1], :].any() and green_mask(image)[:, [0, -1]].any()
    assert (render_floor(black, pts, np.arange(1, 3), "b", 64) == 0).all()  # nothing non-black: crop kept


def test_drawing_on_the_crop_equals_drawing_on_the_whole_map():
    rng = np.random.default_rng(3)
    floor_map = rng.integers(0, 256, (300, 360, 3)).astype(np.uint8)
    for _ in range(40):
        pts = rng.uniform(0, [359, 299], (int(rng.integers(1, 6)), 2))
        numbers = np.arange(1, len(pts) + 1)
        for form in "bcde":
            fast = render_floor(floor_map, pts, numbers, form, 96)
            full = render_floor(floor_map, pts, numbers, form, 96, full_canvas=True)
            np.testing.assert_array_equal(fast, full)


def test_floor_images_follow_traversal_order_and_single_waypoint_floors_get_a_ring():
    maps = {0: grey_map(), 1: grey_map()}
    floors = [0, 0, 1, 1, 0, 1]
    waypoints = [(f, tuple(p)) for f, p in zip(floors, [[50, 50], [150, 60], [160, 160], [250, 170], [300, 300],
                                                        [350, 350]], strict=True)]
    assert [f for f, _, _ in floor_runs(waypoints)] == [0, 1, 0, 1]
    prompts = draw_prompt(maps, waypoints, size=96)
    assert [p.floor for p in prompts] == [0, 1, 0, 1]
    assert all(p.image.shape == (96, 96, 3) and p.image.dtype == np.uint8 for p in prompts)
    assert all(green_mask(p.image).any() for p in prompts)  # the two one-waypoint runs show a ring
    assert not green_mask(draw_prompt(maps, waypoints, form="b", size=96)[2].image).any()


def test_forms_differ_as_specified():
    floor_map = grey_map(500, 500)
    floor_map[440:490, 440:490] = (0, 0, 255)  # a blue square far from the path
    waypoints = [(0, tuple(p)) for p in POINTS]
    images = {form: draw_prompt({0: floor_map}, waypoints, form=form, size=128)[0].image for form in "abcde"}
    blue = {f: ((im[..., 2].astype(int) - im[..., 1]) > 60).any() for f, im in images.items()}
    assert blue == {"a": True, "b": False, "c": False, "d": False, "e": False}  # only (a) keeps the whole map
    assert green_mask(images["a"]).any() and not red_mask(images["a"]).any()
    assert not green_mask(images["b"]).any() and not red_mask(images["b"]).any()
    assert not green_mask(images["c"]).any() and red_mask(images["c"]).any()
    assert green_mask(images["d"]).any() and red_mask(images["d"]).any()
    assert green_mask(images["e"]).any() and not red_mask(images["e"]).any()
    assert (images["b"] == GREY).all()


def test_drawing_is_deterministic():
    waypoints = [(0, tuple(p)) for p in POINTS]
    noise = Noise(salt_pepper=0.1, jitter=2.0)
    a = draw_prompt({0: grey_map()}, waypoints, noise=noise, rng=np.random.default_rng(5))
    b = draw_prompt({0: grey_map()}, waypoints, noise=noise, rng=np.random.default_rng(5))
    c = draw_prompt({0: grey_map()}, waypoints, noise=noise, rng=np.random.default_rng(6))
    np.testing.assert_array_equal(a[0].image, b[0].image)
    assert (a[0].image != c[0].image).any()


def test_rotation_is_rot90_of_the_final_images():
    waypoints = [(0, (60.0, 60.0)), (0, (200.0, 90.0)), (1, (210.0, 200.0)), (1, (320.0, 330.0))]
    maps = {0: grey_map(), 1: grey_map()}
    base = draw_prompt(maps, waypoints)
    for k in (1, 2, 3):
        rotated = draw_prompt(maps, waypoints, rotation=90 * k)
        assert [p.floor for p in rotated] == [p.floor for p in base]
        for r, p in zip(rotated, base, strict=True):
            np.testing.assert_array_equal(r.image, np.rot90(p.image, k))
    with pytest.raises(VpnavError, match="rotation"):
        draw_prompt(maps, waypoints, rotation=45)


def test_rotating_the_image_equals_drawing_with_rotated_points():
    """The crops turn exactly with the map; cv2's anti-aliased strokes and bilinear rounding differ at edges only."""
    rng = np.random.default_rng(2)
    floor_map = rng.integers(20, 200, (300, 420, 3)).astype(np.uint8)
    pts = np.array([[40.0, 50.0], [170.0, 70.0], [200.0, 200.0]])
    width = floor_map.shape[1]
    turned_map = np.ascontiguousarray(np.rot90(floor_map))
    turned_pts = np.stack([pts[:, 1], width - 1 - pts[:, 0]], 1)  # where np.rot90 moves pixel (u, v)
    x0, y0, x1, y1 = crop_box(pts, width, 300)
    assert crop_box(turned_pts, 300, width) == (y0, width - x1, y1, width - x0)
    # exact without strokes: crop, tight crop and (identity) resize commute with the rotation
    bare, _ = identity_render(floor_map, pts, "b")
    turned_bare, _ = identity_render(turned_map, turned_pts, "b")
    np.testing.assert_array_equal(turned_bare, np.rot90(bare))
    # with strokes at 224 px: the same arrows up to anti-aliasing
    image = np.rot90(draw_prompt({0: floor_map}, [(0, tuple(p)) for p in pts])[0].image)
    redrawn = draw_prompt({0: turned_map}, [(0, tuple(p)) for p in turned_pts])[0].image
    assert np.abs(image.astype(int) - redrawn).mean() < 0.5
    a, b = green_mask(image), green_mask(redrawn)
    assert (a & b).sum() / (a | b).sum() > 0.95


def test_prompt_points_are_where_the_waypoints_are_drawn():
    """Form c draws a red dot on every waypoint: its centroid is the point, through crops, resize and rotation."""
    waypoints = [(0, (60.0, 60.0)), (0, (200.0, 90.0)), (0, (150.0, 210.0)), (1, (210.0, 200.0))]
    maps = {0: grey_map(), 1: grey_map(300, 500)}
    for rotation in (0, 90, 270):
        prompts = draw_prompt(maps, waypoints, "c", size=224, rotation=rotation)
        assert [len(p.points) for p in prompts] == [3, 1]
        for prompt in prompts:
            blobs, labels = cv2.connectedComponents(red_mask(prompt.image).astype(np.uint8))[:2]
            centroids = np.array([np.argwhere(labels == k)[:, ::-1].mean(0) for k in range(1, blobs)])
            nearest = np.linalg.norm(prompt.points[:, None] - centroids[None], axis=-1).min(1)
            assert nearest.max() < 1.0, (rotation, nearest)
    unrotated = draw_prompt(maps, waypoints, "c", size=224)[0].points
    quarter = draw_prompt(maps, waypoints, "c", size=224, rotation=90)[0].points
    np.testing.assert_allclose(quarter, np.stack([unrotated[:, 1], 223 - unrotated[:, 0]], 1))


def test_salt_and_pepper_ratio_and_halves():
    image = np.full((224, 224, 3), GREY, np.uint8)
    noisy = salt_and_pepper(image, 0.2, np.random.default_rng(0))
    black = (noisy == 0).all(2).sum()
    white = (noisy == 255).all(2).sum()
    total = 224 * 224
    assert black + white == round(0.2 * total) and abs(black - white) <= 1
    assert ((noisy == GREY).all(2) | (noisy == 0).all(2) | (noisy == 255).all(2)).all()
    prompt = draw_prompt({0: grey_map()}, [(0, tuple(p)) for p in POINTS], form="b",
                         noise=parse_noise("salt-pepper:0.2"), rng=np.random.default_rng(1))[0].image
    assert abs(((prompt == 0).all(2) | (prompt == 255).all(2)).mean() - 0.2) < 0.005


def test_repair_mends_salt_and_pepper_and_leaves_clean_prompts_alone():
    clean = draw_prompt({0: grey_map()}, [(0, tuple(p)) for p in POINTS], form="e", size=112)[0].image
    assert repair_salt_and_pepper(clean) is clean  # its few white pixels (the dots' digits) are no noise
    noisy = salt_and_pepper(clean, 0.2, np.random.default_rng(0))
    mended = repair_salt_and_pepper(noisy)
    error = np.abs(mended.astype(int) - clean).mean(), np.abs(noisy.astype(int) - clean).mean()
    assert error[0] < 0.25 * error[1]
    arrows = green_mask(clean)
    assert (green_mask(mended) == arrows).mean() > 0.98 and green_mask(mended)[arrows].mean() > 0.9


def test_fill_holes_takes_the_mean_of_the_other_neighbours():
    values = np.arange(25, dtype=np.float32).reshape(5, 5)
    holes = np.zeros((5, 5), bool)
    holes[2, 2] = holes[0, 0] = True
    filled = fill_holes(values, holes)
    assert filled[2, 2] == pytest.approx((values[1:4, 1:4].sum() - 12) / 8)
    assert filled[0, 0] == pytest.approx((1 + 5 + 6) / 3)  # the border counts no pixels outside the image
    assert (filled[~holes] == values[~holes]).all()
    rgb = np.stack([values, 2 * values, values + 1], -1)
    np.testing.assert_allclose(fill_holes(rgb, holes), np.stack([filled, 2 * filled, filled + 1], -1), rtol=1e-6)
    assert fill_holes(values, np.ones((5, 5), bool)).max() == 0  # no pixel to take from: 0


def test_drop_first_removes_exactly_the_first_arrow():
    pts = np.array([[60.0, 60.0], [200.0, 60.0], [200.0, 200.0], [60.0, 200.0]])
    full, box = identity_render(grey_map(), pts, "e")
    dropped, _ = identity_render(grey_map(), pts, "e", skip_first_arrow=True)
    components = [cv2.connectedComponents(green_mask(im).astype(np.uint8))[0] - 1 for im in (full, dropped)]
    assert components == [3, 2]
    gone = np.argwhere((full != dropped).any(2))[:, ::-1] + np.array(box[:2])
    assert segment_distance(gone.astype(float), pts[0], pts[1]).max() <= ARROW_TIP * 140 * np.sqrt(0.5) + 3
    waypoints = [(0, tuple(p)) for p in pts]
    via_noise = draw_prompt({0: grey_map()}, waypoints, size=box[2] - box[0], noise=parse_noise("drop-first"))
    np.testing.assert_array_equal(via_noise[0].image, dropped)
    assert via_noise[0].undrawn_start and rotate_prompts(via_noise, 90)[0].undrawn_start  # the truth, for training
    assert not draw_prompt({0: grey_map()}, waypoints)[0].undrawn_start
    assert not draw_prompt({0: grey_map()}, waypoints, form="d", noise=parse_noise("drop-first"))[0].undrawn_start


def test_drop_first_leaves_no_trace_of_the_removed_waypoint():
    """The crop is centred on the waypoints still drawn: a form-e prompt under drop-first is exactly the prompt of
    the path without the waypoint the first arrow started from (pixels and points), on whichever floor that is;
    form d keeps the removed waypoint's numbered dot, so its crop and points stay those of the clean prompt."""
    shade = (np.indices((400, 400)).sum(0) % 200 + 30).astype(np.uint8)
    maps = {0: grey_map(), 1: np.repeat(shade[..., None], 3, axis=2)}
    waypoints = [(0, (60.0, 200.0)), (1, (40.0, 210.0)), (1, (160.0, 210.0)), (1, (250.0, 150.0)),
                 (1, (300.0, 300.0))]
    dropped = draw_prompt(maps, waypoints, noise=parse_noise("drop-first"))
    without = draw_prompt(maps, waypoints[:1] + waypoints[2:])
    assert len(dropped) == len(without) == 2
    assert not any(p.undrawn_start for p in dropped)  # the start (floor 0) is drawn; the floor run lost its first
    for got, expected in zip(dropped, without, strict=True):
        np.testing.assert_array_equal(got.image, expected.image)
        np.testing.assert_allclose(got.points, expected.points)
    clean_d = draw_prompt(maps, waypoints, form="d")
    dropped_d = draw_prompt(maps, waypoints, form="d", noise=parse_noise("drop-first"))
    np.testing.assert_allclose(dropped_d[1].points, clean_d[1].points)
    assert (dropped_d[1].image != clean_d[1].image).any()


def test_jitter_moves_strokes_reproducibly():
    waypoints = [(0, tuple(p)) for p in POINTS]
    clean = draw_prompt({0: grey_map()}, waypoints)[0].image
    jittered = [draw_prompt({0: grey_map()}, waypoints, noise=parse_noise("jitter:3"),
                            rng=np.random.default_rng(9))[0].image for _ in range(2)]
    np.testing.assert_array_equal(jittered[0], jittered[1])
    assert (jittered[0] != clean).any()
    np.testing.assert_array_equal(draw_prompt({0: grey_map()}, waypoints, noise=parse_noise("jitter:0"))[0].image,
                                  clean)


def test_parse_noise():
    assert parse_noise("salt-pepper:0.2") == Noise(salt_pepper=0.2)
    assert parse_noise("drop-first") == Noise(drop_first=True)
    assert parse_noise("jitter:2.0") == Noise(jitter=2.0)
    assert parse_noise("salt-pepper:0.1,drop-first") == Noise(0.1, True, 0.0)
    assert parse_noise(None) == parse_noise("none") == Noise()
    for bad in ("salt-pepper", "salt-pepper:1.5", "jitter:-1", "jitter:x", "drop-first:1", "blur:2"):
        with pytest.raises(VpnavError, match="bad noise spec"):
            parse_noise(bad)


NODE2PIX = {
    "a": [[100, 100], 1.5, 0], "b": [[250, 130], 1.5, 0], "c": [[200, 280], 1.5, 0],
    "up": [[105, 105], 4.5, 1], "d": [[300, 300], 4.5, 1],
}


def test_taps_snap_to_viewpoints_of_that_floor_or_stay_free():
    prompts, snapped = prompt_from_taps(grey_map(), [(103, 98), (240, 140), (245, 135), (190, 270)], 0, NODE2PIX)
    assert snapped == ["a", "b", "c"]  # "up" is nearer the first tap but on floor 1; repeats collapse
    expected = draw_prompt({0: grey_map()}, [(0, tuple(NODE2PIX[v][0])) for v in snapped])
    np.testing.assert_array_equal(prompts[0].image, expected[0].image)
    prompts, points = prompt_from_taps(grey_map(), [(10.5, 20.0), (300.0, 310.0)], 0, mode="continuous")
    np.testing.assert_array_equal(points, [[10.5, 20.0], [300.0, 310.0]])
    assert len(prompts) == 1 and prompts[0].floor == 0
    with pytest.raises(VpnavError, match="outside"):
        prompt_from_taps(grey_map(), [(10, 10), (400, 10)], 0, NODE2PIX)
    with pytest.raises(VpnavError, match="at least 2"):
        prompt_from_taps(grey_map(), [(100, 100), (101, 99)], 0, NODE2PIX)


def test_taps_across_floors_give_one_image_per_floor_run_in_tapping_order():
    floors = {0: grey_map(), 1: grey_map()}
    taps = [(0, (103, 98)), (0, (240, 140)), (1, (100, 100)), (1, (290, 310)), (0, (195, 275))]
    prompts, snapped = route_prompt_from_taps(floors, taps, NODE2PIX)
    assert snapped == ["a", "b", "up", "d", "c"]  # (100, 100) on floor 1 is "up", not "a"
    expected = draw_prompt(floors, [(NODE2PIX[v][2], tuple(NODE2PIX[v][0])) for v in snapped])
    assert [p.floor for p in prompts] == [0, 1, 0]
    for got, want in zip(prompts, expected, strict=True):
        np.testing.assert_array_equal(got.image, want.image)
    with pytest.raises(VpnavError, match="tap 1 is on floor 2, which has no map"):
        route_prompt_from_taps(floors, [(0, (10, 10)), (2, (10, 10))], NODE2PIX)
    with pytest.raises(VpnavError, match="tap 1 at .* outside the 400x400 map of floor 1"):
        route_prompt_from_taps(floors, [(0, (10, 10)), (1, (10, 400))], NODE2PIX)
    free, points = route_prompt_from_taps(floors, [(0, (10.5, 20.0)), (1, (30.0, 40.0))], mode="continuous")
    assert [p.floor for p in free] == [0, 1] and points == [(0, (10.5, 20.0)), (1, (30.0, 40.0))]


def test_continuous_points_use_the_metric_frame_and_floor_heights():
    frame = MapFrame(x_min=-5.0, y_max=5.0, mpp=0.05, width=200, height=200)
    floors = [{"index": 0, "z_floor": 0.0, "z_ceiling": 3.0}, {"index": 1, "z_floor": 3.0, "z_ceiling": 6.0}]
    points = np.array([[0.0, 0.0, 0.05], [1.0, -2.0, 1.2], [1.0, -2.0, 2.0], [2.5, 1.0, 3.1]])
    waypoints = continuous_waypoints(points, frame, floors)
    assert [f for f, _ in waypoints] == [0, 0, 1, 1]
    assert waypoints[0][1] == (100.0, 100.0) and waypoints[1][1] == (120.0, 140.0)


@pytest.fixture
def dataset(tmp_path):
    """A tiny dataset folder: two floors of one scan, node2pix, meta.json and an R2R split."""
    maps = tmp_path / "maps"
    floor0 = grey_map()
    floor1 = grey_map()
    floor1[:, :, 2] = 200
    write_floor_image(maps, "scan", 0, floor0)
    write_floor_image(maps, "scan", 1, floor1)
    frame = MapFrame(0.0, 20.0, 0.05, 400, 400)
    floors = [{"index": 0, "z_floor": 0.0, "z_ceiling": 3.0}, {"index": 1, "z_floor": 3.0, "z_ceiling": 6.0}]
    write_all_entries(maps, {"scan": (frame, floors, NODE2PIX)})
    episodes = [Episode(1, "scan", ["a", "b", "c"], 0.0), Episode(2, "scan", ["c", "a", "up", "d"], 1.0),
                Episode(3, "scan", ["b", "a"], 2.0)]
    save_episodes(tmp_path / "R2R_val.json", episodes)
    return tmp_path, episodes


def test_precomputed_and_on_the_fly_prompts_are_identical(dataset, capsys):
    root, episodes = dataset
    assert main(["prompts", "build", "--data", str(root), "--split", "val"]) == 0
    stored = PrecomputedPrompts(prompt_dir(root, "val"))
    drawn = DrawnPrompts(MapStore(root / "maps"))
    index = json.loads((prompt_dir(root, "val") / "index.json").read_text())
    assert [x["floor"] for x in index["episodes"]["2"]] == [0, 1]
    for episode in episodes:
        for rotation in (0, 90, 180, 270):
            a, b = stored.get(episode, rotation), drawn.get(episode, rotation)
            assert [p.floor for p in a] == [p.floor for p in b]
            for p, q in zip(a, b, strict=True):
                np.testing.assert_array_equal(p.image, q.image)
    noise = parse_noise("salt-pepper:0.2")
    a = stored.get(episodes[1], 90, noise, np.random.default_rng(4))
    b = drawn.get(episodes[1], 90, noise, np.random.default_rng(4))
    np.testing.assert_array_equal(a[1].image, b[1].image)
    with pytest.raises(VpnavError, match="on the fly"):
        stored.get(episodes[0], noise=parse_noise("drop-first"))


def test_floor_maps_are_cached_within_their_byte_budget(dataset):
    root, episodes = dataset
    one_map = MapStore(root / "maps")["scan"].floor_image(0).nbytes
    drawn = DrawnPrompts(MapStore(root / "maps"), floor_map_bytes=one_map)
    first = drawn.get(episodes[0])
    assert list(drawn._floor_maps) == [("scan", 0)]
    drawn.get(episodes[1])  # two floors: the older one goes, the newest one stays
    assert list(drawn._floor_maps) == [("scan", 1)] and drawn._cached_bytes == one_map
    again = drawn.get(episodes[0])
    np.testing.assert_array_equal(first[0].image, again[0].image)
    everything = DrawnPrompts(MapStore(root / "maps"))
    for episode in episodes:
        everything.get(episode)
    assert set(everything._floor_maps) == {("scan", 0), ("scan", 1)}


def test_continuous_episode_draws_like_its_pixels(dataset):
    root, _ = dataset
    drawn = DrawnPrompts(MapStore(root / "maps"))
    frame = MapFrame(0.0, 20.0, 0.05, 400, 400)
    xy = frame.to_world(np.array([[100.0, 100.0], [250.0, 130.0], [105.0, 105.0], [300.0, 300.0]]))
    points = np.column_stack([xy, [0.0, 0.1, 3.0, 3.05]])
    prompts = drawn.get(ContinuousEpisode(7, 7, "scan", points, points[-1]))
    expected = drawn.get(Episode(8, "scan", ["a", "b", "up", "d"], 0.0))
    assert [p.floor for p in prompts] == [0, 1]
    for p, q in zip(prompts, expected, strict=True):
        np.testing.assert_array_equal(p.image, q.image)


def test_bad_inputs_name_the_episode_and_the_cause(dataset):
    root, _ = dataset
    drawn = DrawnPrompts(MapStore(root / "maps"))
    with pytest.raises(VpnavError, match=r"episode 5 \(scan scan\): viewpoint ghost is missing from node2pix"):
        drawn.get(Episode(5, "scan", ["a", "ghost"], 0.0))
    with pytest.raises(VpnavError, match=r"episode 6 .*at least 2 waypoints"):
        drawn.get(Episode(6, "scan", ["a"], 0.0))
    floor_image_path(root / "maps", "scan", 1).write_bytes(b"not a png")
    with pytest.raises(VpnavError, match=r"episode 2 .*cannot be read"):
        drawn.get(Episode(2, "scan", ["c", "a", "up", "d"], 1.0))
    with pytest.raises(VpnavError, match="outside"):
        draw_prompt({0: grey_map()}, [(0, (10.0, 10.0)), (0, (500.0, 10.0))], episode="episode 9")
    with pytest.raises(VpnavError, match="no floor map for floor 3"):
        draw_prompt({0: grey_map()}, [(0, (10.0, 10.0)), (3, (50.0, 10.0))])


def test_build_reports_every_failure_and_writes_nothing_half(dataset, capsys):
    root, episodes = dataset
    bad = episodes + [Episode(4, "scan", ["a", "ghost"], 0.0), Episode(5, "scan", ["b"], 0.0)]
    save_episodes(root / "R2R_val.json", bad)
    assert main(["prompts", "build", "--data", str(root), "--split", "val"]) == 1
    err = capsys.readouterr().err
    assert "episode 4" in err and "ghost" in err and "episode 5" in err and "2 of 5 episodes failed" in err
    assert not prompt_dir(root, "val").exists() and not list((root / "prompts" / "e_224").iterdir())
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--skip-bad"]) == 0
    index = json.loads((prompt_dir(root, "val") / "index.json").read_text())
    assert sorted(index["episodes"]) == ["1", "2", "3"] and sorted(index["skipped"]) == ["4", "5"]
    assert sorted(p.name for p in prompt_dir(root, "val").glob("*.png")) == ["1_0.png", "2_0.png", "2_1.png",
                                                                              "3_0.png"]


def test_show_writes_a_side_by_side_picture(dataset, tmp_path):
    root, _ = dataset
    out = tmp_path / "show.png"
    assert main(["prompts", "show", "--data", str(root), "--split", "val", "--episode", "2", "--out", str(out),
                 "--form", "d", "--size", "128"]) == 0
    picture = cv2.imread(str(out))
    assert picture.shape[1] == 2 * (128 + 8) + 8
    assert main(["prompts", "show", "--data", str(root), "--split", "val", "--episode", "99",
                 "--out", str(out)]) == 2


def tree(root) -> set[str]:
    """Every file and folder under `root`, as paths relative to it."""
    return {p.relative_to(root).as_posix() for p in root.rglob("*")}


def test_build_refuses_to_replace_a_folder_or_file_it_did_not_write(dataset, capsys):
    root, _ = dataset
    mine = root / "mine"
    mine.mkdir()
    (mine / "precious.txt").write_text("keep")
    before = tree(root)
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--out", str(mine)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "holds 'precious.txt'" in err and "new or empty folder" in err
    (mine / "index.json").write_text(json.dumps({"form": "e", "size": 224, "episodes": {}}))  # looks built, is not
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--out", str(mine)]) == 2
    assert "holds 'precious.txt'" in capsys.readouterr().err
    afile = root / "afile"
    afile.write_text("keep")
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--out", str(afile)]) == 2
    assert "output folder" in capsys.readouterr().err and afile.read_text() == "keep"
    assert tree(root) == before | {"afile", "mine/index.json"}
    assert (mine / "precious.txt").read_text() == "keep"


def test_build_replaces_an_earlier_build_or_an_empty_folder(dataset, capsys):
    root, _ = dataset
    out = root / "out"
    out.mkdir()
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--out", str(out)]) == 0
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--out", str(out), "--form", "d"]) == 0
    assert json.loads((out / "index.json").read_text())["form"] == "d"
    assert sorted(p.name for p in root.iterdir() if p.name.startswith(".")) == []  # no staging or old copy left


def test_build_refuses_episode_ids_that_would_leave_the_folder(dataset, capsys):
    root, episodes = dataset
    deep = root / "a" / "b"
    deep.mkdir(parents=True)
    records = [e.to_r2r() for e in episodes]
    records[0]["path_id"] = "../../escaped"
    (root / "R2R_val.json").write_text(json.dumps(records))
    before = tree(root)
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--out", str(deep / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "record 0: path_id '../../escaped' would leave its folder" in err
    assert tree(root) == before


def test_build_refuses_a_duplicate_episode_id_even_with_skip_bad(dataset, capsys):
    root, episodes = dataset
    save_episodes(root / "R2R_val.json", [*episodes, Episode(2, "scan", ["a", "b"], 0.0)])
    assert main(["prompts", "build", "--data", str(root), "--split", "val", "--skip-bad"]) == 2
    assert "path_id 2 is in records 1 and 3" in capsys.readouterr().err
    assert not prompt_dir(root, "val").exists()


def test_show_checks_its_output_file_first(dataset, tmp_path, capsys):
    root, _ = dataset
    assert main(["prompts", "show", "--data", str(root), "--split", "val", "--episode", "2", "--out",
                 str(tmp_path)]) == 2
    assert "is a folder, not a file" in capsys.readouterr().err
    assert main(["prompts", "show", "--data", str(root), "--split", "val", "--episode", "e" * 5000, "--out",
                 str(tmp_path / "show.png")]) == 2
    assert len(capsys.readouterr().err) < 200


def test_map_and_prompt_files_never_come_from_outside_their_folder(tmp_path):
    with pytest.raises(VpnavError, match="scan '../scan' would leave its folder"):
        floor_image_path(tmp_path, "../scan", 0)
    with pytest.raises(VpnavError, match="would leave its folder"):
        write_floor_image(tmp_path / "maps", "../outside", 0, grey_map())
    assert tree(tmp_path) == set()
    cv2.imwrite(str(tmp_path / "secret.png"), grey_map(8, 8))
    (tmp_path / "prompts").mkdir()
    (tmp_path / "prompts" / "index.json").write_text(json.dumps(
        {"form": "e", "size": 8, "episodes": {"1": [{"file": "../secret.png", "floor": 0}]}}))
    with pytest.raises(VpnavError, match="prompt image file '../secret.png' would leave its folder"):
        PrecomputedPrompts(tmp_path / "prompts").get(Episode(1, "scan", ["a", "b"], 0.0))
