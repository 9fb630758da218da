"""Arrow parsing: prompts drawn by vpnav.data.prompts are read back into their waypoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vpnav.agents.arrows import green_weight, parse_prompt, parse_prompts
from vpnav.data.prompts import Noise, crop_box, draw_prompt, floor_runs, nonblack_box

SIZE = 224
DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def grey_map(height: int = 500, width: int = 600, seed: int = 0) -> np.ndarray:
    """A map with no black (so the tight crop keeps the whole trajectory crop) and some texture."""
    rng = np.random.default_rng(seed)
    image = np.full((height, width, 3), 120, np.uint8)
    for _ in range(12):  # "rooms" in colours without saturated green
        x, y = rng.integers(0, [width - 80, height - 80])
        image[y: y + rng.integers(40, 120), x: x + rng.integers(40, 120)] = rng.integers(60, 200, 3) // [1, 2, 1]
    return image


def expected_pixels(floor_image: np.ndarray, points: np.ndarray, size: int = SIZE) -> np.ndarray:
    """Map pixels -> prompt pixels through the trajectory crop, the non-black crop of the map and the resize."""
    h, w = floor_image.shape[:2]
    x0, y0, x1, y1 = crop_box(points, w, h)
    tx0, ty0, tx1, ty1 = nonblack_box(floor_image[y0:y1, x0:x1])
    scale = np.array([size / (tx1 - tx0), size / (ty1 - ty0)])
    return (points - [x0 + tx0, y0 + ty0] + 0.5) * scale - 0.5


def random_path(rng: np.random.Generator, count: int, max_turn: float = 120.0, box=(150, 350)) -> np.ndarray:
    """A path of `count` waypoints, steps of 40-110 px turning at most `max_turn` degrees, not crossing itself."""
    while True:
        heading = rng.uniform(0, 2 * np.pi)
        points = [rng.uniform(*box, 2)]
        for _ in range(count - 1):
            heading += np.radians(rng.uniform(-max_turn, max_turn))
            points.append(points[-1] + rng.uniform(40, 110) * np.array([np.cos(heading), np.sin(heading)]))
        points = np.array(points)
        gaps = np.linalg.norm(points[:, None] - points[None], axis=-1) + 1e3 * np.eye(count)
        if (points > 10).all() and (points < [590, 490]).all() and gaps.min() > 35:
            return points


@pytest.mark.parametrize("form", ["e", "d"])
def test_clean_prompts_within_two_pixels(form):
    rng = np.random.default_rng(7)
    floor_image = grey_map()
    for _ in range(12):
        points = random_path(rng, int(rng.integers(2, 8)))
        prompt = draw_prompt({0: floor_image}, [(0, tuple(p)) for p in points], form=form)[0]
        parsed = parse_prompt(prompt.image)
        assert parsed.waypoints.shape == points.shape
        assert np.abs(parsed.waypoints - expected_pixels(floor_image, points)).max() <= 2.0


def test_whole_map_form_a():
    floor_image = grey_map()
    points = np.array([[120.0, 100.0], [260.0, 110.0], [300.0, 240.0], [450.0, 260.0]])
    prompt = draw_prompt({0: floor_image}, [(0, tuple(p)) for p in points], form="a")[0]
    parsed = parse_prompt(prompt.image, cropped=False)
    scale = np.array([SIZE / floor_image.shape[1], SIZE / floor_image.shape[0]])
    assert np.abs(parsed.waypoints - ((points + 0.5) * scale - 0.5)).max() <= 2.0


def test_path_that_turns_back_keeps_direction_and_order():
    """At a hairpin the two arrows touch; the apex is then found within 3.5 px (the others within 2)."""
    floor_image = grey_map()
    # out east, a hairpin (155 degree turn) back west below the first leg, then south
    points = np.array([[150.0, 200.0], [260.0, 200.0], [340.0, 205.0], [240.0, 245.0], [140.0, 250.0],
                       [140.0, 330.0]])
    prompt = draw_prompt({0: floor_image}, [(0, tuple(p)) for p in points])[0]
    parsed = parse_prompt(prompt.image)
    expected = expected_pixels(floor_image, points)
    tolerance = np.array([2.0, 2.0, 3.5, 2.0, 2.0, 2.0])[:, None]
    assert parsed.waypoints.shape == points.shape
    assert (np.abs(parsed.waypoints - expected) <= tolerance).all()
    reversed_prompt = draw_prompt({0: floor_image}, [(0, tuple(p)) for p in points[::-1]])[0]
    reversed_parse = parse_prompt(reversed_prompt.image)
    assert reversed_parse.waypoints.shape == points.shape
    assert (np.abs(reversed_parse.waypoints - expected[::-1]) <= tolerance[::-1]).all()


def test_short_arrows_touching_at_a_sharp_turn_stay_two():
    """A real R2R start (val_unseen path 3649): steps of 12-18 map px turn by 90 degrees, so two arrows, each
    barely longer than its stroke is wide, touch only by their faint rims; they are two arrows, not one."""
    floor_image = grey_map()
    points = np.array([[216.7, 269.2], [198.9, 265.2], [185.1, 259.8], [188.5, 247.9], [189.2, 235.6],
                       [186.9, 204.2], [157.2, 201.1]])
    prompt = draw_prompt({0: floor_image}, [(0, tuple(p)) for p in points])[0]
    parsed = parse_prompt(prompt.image)
    assert parsed.waypoints.shape == points.shape
    assert np.abs(parsed.waypoints - expected_pixels(floor_image, points)).max() <= 4.5


def test_short_arrow_into_a_hairpin_is_no_wing():
    """A real R2R floor run (val_unseen path 4504): a short step east, then a long one back west-northwest; the
    short arrow's head touches the long arrow's tail, where it looks like a wing but is too long for one."""
    floor_image = grey_map()
    points = np.array([[121.2, 194.6], [144.6, 187.9], [168.3, 185.9], [111.2, 158.4]])
    prompt = draw_prompt({0: floor_image}, [(0, tuple(p)) for p in points])[0]
    parsed = parse_prompt(prompt.image)
    assert parsed.waypoints.shape == points.shape
    assert np.abs(parsed.waypoints - expected_pixels(floor_image, points)).max() <= 4.5


def test_multi_floor_images_in_order():
    maps = {0: grey_map(seed=1), 1: grey_map(seed=2)}
    waypoints = [(0, (100.0, 100.0)), (0, (200.0, 120.0)), (0, (260.0, 200.0)), (1, (270.0, 220.0)),
                 (1, (380.0, 230.0)), (1, (400.0, 330.0)), (0, (420.0, 340.0)), (0, (480.0, 420.0))]
    prompts = draw_prompt(maps, waypoints)
    parsed = parse_prompts([p.image for p in prompts])
    assert len(parsed) == 3
    for p, (floor, points, _) in zip(parsed, floor_runs(waypoints), strict=True):
        assert np.abs(p.waypoints - expected_pixels(maps[floor], points)).max() <= 2.0


def test_single_waypoint_floor_is_its_ring():
    maps = {0: grey_map(seed=1), 1: grey_map(seed=2)}
    waypoints = [(0, (100.0, 100.0)), (0, (200.0, 120.0)), (1, (210.0, 130.0)), (0, (220.0, 140.0)),
                 (0, (300.0, 200.0))]
    parsed = parse_prompts([p.image for p in draw_prompt(maps, waypoints)])
    assert [len(p.waypoints) for p in parsed] == [2, 1, 2]
    ring = parsed[1].waypoints[0]
    assert np.abs(ring - expected_pixels(maps[1], np.array([[210.0, 130.0]]))[0]).max() <= 2.0


def test_salt_and_pepper_keeps_the_parse():
    rng = np.random.default_rng(3)
    floor_image = grey_map()
    for k in range(6):
        points = random_path(rng, 5)
        prompt = draw_prompt({0: floor_image}, [(0, tuple(p)) for p in points], noise=Noise(salt_pepper=0.2),
                             rng=np.random.default_rng(k))[0]
        parsed = parse_prompt(prompt.image)
        assert parsed.waypoints.shape == points.shape
        assert np.abs(parsed.waypoints - expected_pixels(floor_image, points)).max() <= 3.0


def test_no_green_no_waypoints():
    floor_image = grey_map()
    assert green_weight(floor_image).max() < 0.4
    assert parse_prompt(floor_image[:224, :224]).waypoints.shape == (0, 2)


@pytest.mark.realdata
def test_schematic_prompts_of_real_r2r_paths():
    """Real R2R paths on schematic maps (strong, per-axis stretches from the tight crop): nearly every image
    parses to the right number of waypoints, and most within 2 px everywhere."""
    if not (DATA / "r2r" / "R2R_val_unseen.json").is_file():
        pytest.skip("no ../shared/data/r2r")
    from vpnav.data.episodes import load_episodes
    from vpnav.data.prompts import discrete_waypoints
    from vpnav.data.schematic import schematic_maps
    from vpnav.world.graph import load_graph

    episodes = [e for e in load_episodes(DATA / "r2r" / "R2R_val_unseen.json") if e.scan == "2azQ1b91cZZ"][:40]
    _, _, node2pix, images = schematic_maps(load_graph(DATA / "mp3d_connectivity", "2azQ1b91cZZ"))
    counted, close = [], []
    for episode in episodes:
        waypoints = discrete_waypoints(episode.path, node2pix)
        for prompt, (floor, points, _) in zip(draw_prompt(images, waypoints), floor_runs(waypoints), strict=True):
            parsed = parse_prompt(prompt.image)
            counted.append(len(parsed.waypoints) == len(points))
            if counted[-1]:
                close.append(np.abs(parsed.waypoints - expected_pixels(images[floor], points)).max() <= 2.0)
    assert np.mean(counted) >= 0.95
    assert np.mean(close) >= 0.8


def test_a_route_that_closes_a_loop_parses_without_error():
    # Six waypoints round a circle and back next to the first, drawn at 64 px: the stroke is one closed ring,
    # which the shrunk re-parses used to split into no line piece at all (an IndexError in the chaining).
    rng = np.random.default_rng(34)
    centre, radius = rng.uniform(150, 250, 2), rng.uniform(40, 120)
    angles = np.sort(rng.uniform(0, 2 * np.pi, 6))
    angles = np.append(angles, angles[0] + 0.05)
    points = centre + radius * np.stack([np.cos(angles), np.sin(angles)], 1)
    floor = np.full((400, 400, 3), 128, np.uint8)
    prompt = draw_prompt({0: floor}, [(0, (float(x), float(y))) for x, y in points], form="e", size=64)[0]
    parsed = parse_prompt(prompt.image)
    assert parsed.waypoints.shape[1] == 2 and len(parsed.waypoints) >= 2
