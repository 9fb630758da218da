"""The continuous prompt follower: its pixel-metre model, the registration without the compass on a synthetic
prompt, the obstacle planner, and whole episodes in hand-built scenes (around a corner, up a flight)."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from tests.env.box_scenes import l_corridor, two_storeys
from vpnav.agents.arrows import ParsedPrompt, PromptScale
from vpnav.agents.base import ContinuousAgent, make_continuous_agent
from vpnav.agents.follower import drawn_to_frame
from vpnav.agents.follower_ce import ContinuousFollower, DepthScan, ObstacleMap, follower_agent, frame_to_drawn
from vpnav.data.episodes import STOP, ContinuousEpisode
from vpnav.data.prompts import continuous_waypoints, draw_prompt
from vpnav.env.continuous import ContinuousEnv, SceneWorld
from vpnav.env.occupancy import load_occupancy
from vpnav.world.geometry import wrap_angle
from vpnav.world.mapframe import MapFrame
from vpnav.world.meshio import save_scene

MPP = 0.05


def test_frame_to_drawn_inverts_drawn_to_frame():
    rng = np.random.default_rng(0)
    drawn = rng.normal(0, 40, (6, 2))
    for theta in (0.0, 0.7, 3.5):
        scale = np.array([1.3, 2.1])
        metres = drawn_to_frame(drawn, theta, scale, MPP)
        back = frame_to_drawn(metres, np.array([theta]), scale[None], MPP)[0]
        assert np.allclose(back, drawn)
    # with theta 0 the image's up (-v) is the frame's +y and its right (+u) the frame's +x
    assert np.allclose(drawn_to_frame(np.array([[10.0, -20.0]]), 0.0, np.ones(2), MPP), [[0.5, 1.0]])


def corridor_scan(theta: float) -> DepthScan:
    """What an agent at the west end of a corridor 1 m wide and 6 m long sees, the map turned by `theta` in the
    episode frame (its east there is R(theta) (1, 0)): free points along the corridor, walls either side and
    at the west end."""
    along = np.array([np.cos(theta), np.sin(theta)])
    across = np.array([-along[1], along[0]])
    t = np.linspace(0.2, 5.5, 40)
    free = np.concatenate([t[:, None] * along + s * across for s in (-0.3, 0.0, 0.3)])
    walls = np.concatenate([t[:, None] * along + s * across for s in (-0.5, 0.5)]
                           + [np.linspace(-0.5, 0.5, 11)[:, None] * across - 0.3 * along])
    return DepthScan(walls, free)


def corridor_prompt() -> tuple[ParsedPrompt, np.ndarray]:
    """A 224 px prompt of that corridor (scale 4 prompt px per map px): walkable band along the image's x, one
    arrow from its west end 5 m east."""
    walkable = np.zeros((224, 224), bool)
    walkable[100:124, 10:214] = True
    waypoints = np.array([[16.0, 112.0], [16.0 + 4 * 5.0 / MPP * 0.5, 112.0]])
    scale = PromptScale(np.array([2.0, 2.0]), 1.0, True)
    return ParsedPrompt((224, 224), waypoints, (), scale, 1.0), walkable


@pytest.mark.parametrize("theta_deg", [0.0, 35.0, 140.0, 250.0])
def test_registration_finds_the_map_orientation_without_the_compass(theta_deg):
    prompt, walkable = corridor_prompt()
    theta = np.radians(theta_deg)
    found = ContinuousFollower().register(prompt, walkable, corridor_scan(theta))
    assert abs(float(wrap_angle(found - theta))) <= np.radians(5.0)


def test_the_planner_leads_around_a_wall_through_its_door():
    obstacles = ObstacleMap()
    wall = np.array([[x, 2.0] for x in np.arange(-3.0, 3.0, 0.05) if not 1.0 <= x <= 2.0])
    obstacles.add(wall)
    way = obstacles.way_point(np.array([0.0, 0.0]), np.array([0.0, 4.0]))
    assert way is not None and way[0] > 0.3  # towards the door at x = 1..2, not into the wall
    straight = obstacles.way_point(np.array([0.0, 3.0]), np.array([0.0, 5.0]))
    assert straight is not None and abs(straight[0]) < 0.15 and straight[1] > 3.5


# --- whole episodes in hand-built scenes ----------------------------------------------------------------------

FLOORS = [{"index": 0, "z_floor": 0.0}, {"index": 1, "z_floor": 2.8}]


class BoxPrompts:
    """Prompts of hand-built scenes drawn on plain floor maps: grey where a floor is, black elsewhere."""

    def __init__(self, areas: dict[int, list[tuple[float, float, float, float]]]):
        self.frame = MapFrame.around(np.array([0.0, 0.0]), np.array([6.0, 10.0]), MPP)
        self.maps = {}
        for floor, boxes in areas.items():
            image = np.zeros((self.frame.height, self.frame.width, 3), np.uint8)
            for x0, y0, x1, y1 in boxes:
                (u0, v0), (u1, v1) = self.frame.to_pixels(np.array([[x0, y1], [x1, y0]])).astype(int)
                image[v0:v1, u0:u1] = 120
            self.maps[floor] = image

    def get(self, episode: ContinuousEpisode, rotation: int = 0) -> list:
        waypoints = continuous_waypoints(episode.reference_path, self.frame, FLOORS)
        return draw_prompt(self.maps, waypoints, "e", 224, rotation)


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> SceneWorld:
    root = tmp_path_factory.mktemp("follower_ce_world")
    for scene in (l_corridor(), two_storeys(ceiling=5.4)):
        save_scene(scene, root / "scenes")
        load_occupancy(root, scene.scan)
    return SceneWorld(root)


def run(world: SceneWorld, prompts: BoxPrompts, episode: ContinuousEpisode, compass: bool
        ) -> tuple[ContinuousEnv, int]:
    env = ContinuousEnv(world, prompts, compass=compass, max_steps=300, view_size=32)
    agent = make_continuous_agent("follower", max_steps=300, mpp=MPP, form="e", seed=0)
    assert isinstance(agent, ContinuousAgent)
    obs = env.reset([episode])
    agent.reset(obs)
    while not env.dones()[0]:
        obs, _, _ = env.step(agent.act(obs))
    return env, env.actions(0)[-1]


def corner_episode(heading: float) -> ContinuousEpisode:
    path = np.array([[0.5, 0.5, 0.0], [5.5, 0.5, 0.0], [5.5, 5.5, 0.0]])
    return ContinuousEpisode(1, 1, "corridor", path, path[-1], start_position=path[0], start_heading=heading,
                             geodesic_distance=10.0)


@pytest.mark.parametrize("compass", [True, False])
def test_the_follower_walks_the_l_corridor_and_stops_at_its_end(world, compass):
    prompts = BoxPrompts({0: [(0.0, 0.0, 6.0, 1.0), (5.0, 0.0, 6.0, 6.0)]})
    env, last = run(world, prompts, corner_episode(heading=2.0), compass)
    assert last == STOP
    assert env.distance_to_goal(0) < 1.5
    travelled = np.linalg.norm(np.diff(env.trajectory(0), axis=0), axis=1).sum()
    assert travelled < 1.2 * env.goal_field(0)(env.trajectory(0)[:1])[0]


def test_the_follower_climbs_the_stairs_onto_the_next_image(world):
    """Floor 0's image ends at the flight's foot, floor 1's starts on the flight: the agent walks the flight,
    puts the second image where its height crossed mid-floor and walks on to the goal upstairs."""
    path = np.array([[2.5, 0.5, 0.0], [0.5, 1.0, 0.0], [0.5, 1.8, 0.0], [0.5, 5.0, 2.1], [2.5, 9.0, 2.8]])
    episode = ContinuousEpisode(2, 2, "storeys", path, path[-1], start_position=path[0], start_heading=0.0,
                                geodesic_distance=12.0)
    everywhere = [(-1.0, -1.0, 7.0, 11.0)]  # maps without black: the crops keep their square shape
    prompts = BoxPrompts({0: everywhere, 1: everywhere})
    env, last = run(world, prompts, episode, compass=True)
    assert last == STOP
    assert env.world_position(0)[2] > 2.5
    assert env.distance_to_goal(0) < 1.5


def test_the_factory_takes_no_truth():
    parameters = set(inspect.signature(follower_agent).parameters)
    assert parameters <= {"mpp", "form", "max_steps", "seed"}
    assert follower_agent(form="a").cropped is False
