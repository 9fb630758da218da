"""The page's continuous setting through the API (FastAPI's test client): free taps on the walkable area, their
prompt, a continuous navigation's stream and scores, and the bad requests."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import decode, events
from fastapi.testclient import TestClient

from vpnav.app.continuous import MIN_SEPARATION, SNAP_RADIUS
from vpnav.app.server import create_app
from vpnav.app.service import ACTIONS_PER_EVENT, Limits, TapService
from vpnav.data.episodes import STOP
from vpnav.data.maps import MapStore
from vpnav.data.prompts import floor_of_heights, route_prompt_from_taps
from vpnav.env.continuous import ContinuousObservation
from vpnav.env.occupancy import load_occupancy
from vpnav.world.geometry import heading_of

CE = "continuous"


@pytest.fixture(scope="module")
def service(world):
    return TapService(world)


@pytest.fixture(scope="module")
def client(service):
    return TestClient(create_app(service))


@pytest.fixture(scope="module")
def grid(world, episode):
    return load_occupancy(world, episode.scan)


@pytest.fixture(scope="module")
def maps(world, episode):
    return MapStore(world / "maps")[episode.scan]


def body(episode, taps, **extra) -> dict:
    return {"scan": episode.scan, "setting": CE, "taps": taps, **extra}


def node_tap(grid, maps, node: int) -> dict:
    """A tap at the centre of a grid node's cell."""
    (u, v), = maps.frame.to_pixels(grid.node_xy[node][None])
    return {"floor": int(floor_of_heights(grid.node_z[node:node + 1], maps.floors)[0]), "u": float(u), "v": float(v)}


def test_free_taps_stay_where_they_were_tapped_and_the_prompt_is_the_tapped_prompt_function_s(
        client, episode, route_taps, grid, maps):
    route = client.post("/api/prompt", json=body(episode, route_taps)).json()
    assert route["setting"] == CE and route["complete"] and len(route["snapped"]) == 3
    for tap, point in zip(route_taps, route["snapped"], strict=True):
        assert point["moved"] == 0.0 and point["floor"] == tap["floor"]  # on the walkable area: not moved
        assert (point["u"], point["v"]) == pytest.approx((tap["u"], tap["v"]), abs=0.01)
        assert grid.locate(np.array(point["position"])[None])[0] >= 0
    assert [p["tap"] for p in route["snapped"]] == [0, 1, 2] and "viewpoint" not in route["snapped"][0]
    taps = [(t["floor"], (t["u"], t["v"])) for t in route_taps]
    expected, _ = route_prompt_from_taps({f: maps.floor_image(f) for f, _ in taps}, taps, None, CE)
    assert len(route["prompts"]) == len(expected) == 1
    np.testing.assert_array_equal(decode(route["prompts"][0]["image"]), expected[0].image)  # PNG: lossless


def test_a_tap_just_off_the_walkable_area_moves_onto_it_and_one_far_off_is_refused(
        client, episode, route_taps, grid, maps):
    floor = route_taps[0]["floor"]
    on_floor = floor_of_heights(grid.node_z, maps.floors) == floor
    east = grid.slot_node[:, grid.node_cell + 1]  # the nodes of the cell east of each node
    edge = on_floor & ~((east >= 0) & on_floor[np.maximum(east, 0)]).any(0)  # walkable, its east cell not
    xy = grid.node_xy[np.flatnonzero(edge)[0]] + [grid.resolution, 0.0]  # the east cell's centre
    (u, v), = maps.frame.to_pixels(xy[None])
    route = client.post("/api/prompt", json=body(episode, [{"floor": floor, "u": u, "v": v}])).json()
    (point,) = route["snapped"]
    assert 0.0 < point["moved"] <= SNAP_RADIUS and not route["complete"] and route["prompts"] == []
    node = grid.locate(np.array(point["position"])[None])[0]
    assert node >= 0 and np.allclose(grid.node_xy[node], point["position"][:2])  # the nearest cell's centre
    response = client.post("/api/prompt", json=body(episode, [route_taps[0], {"floor": floor, "u": 0.0, "v": 0.0}]))
    assert response.status_code == 400
    assert response.json()["error"] == (f"tap 1 at (0.0, 0.0) on floor {floor} is off the walkable area: no place "
                                        f"the agent can stand on lies within {SNAP_RADIUS} m of it")


def test_taps_no_walkable_path_joins_are_refused(client, episode, route_taps, grid, maps):
    components, counts = np.unique(grid.components, return_counts=True)
    island = components[np.argsort(-counts)[1]]  # the tiny world's houses have pockets walled in by furniture
    tap = node_tap(grid, maps, int(np.flatnonzero(grid.components == island)[0]))
    response = client.post("/api/prompt", json=body(episode, [route_taps[0], tap]))
    assert response.status_code == 400
    assert response.json()["error"].startswith("tap 1 cannot be reached from tap 0: no walkable path joins them")


def test_a_tap_next_to_the_one_before_adds_nothing(client, episode, route_taps, maps):
    near = {**route_taps[0], "u": route_taps[0]["u"] + 0.5 * MIN_SEPARATION / maps.frame.mpp}
    route = client.post("/api/prompt", json=body(episode, [route_taps[0], near, route_taps[1]])).json()
    assert [p["tap"] for p in route["snapped"]] == [0, 2] and route["complete"]


def test_a_continuous_navigation_streams_its_actions_views_and_vln_ce_scores(client, episode, route_taps, grid,
                                                                            maps):
    route = client.post("/api/prompt", json=body(episode, route_taps)).json()
    stream = events(client, body(episode, route_taps))
    first, steps, end = stream[0], stream[1:-1], stream[-1]
    points = np.array([p["position"] for p in route["snapped"]])
    assert first["event"] == "start" and np.linalg.norm(np.array(first["position"]) - points[0]) < 0.05
    assert first["heading"] == pytest.approx(np.mod(heading_of(*(points[1, :2] - points[0, :2])), 2 * np.pi), abs=1e-3)
    assert decode(first["view"]).shape == (240, 320, 3)
    counts = [len(s["points"]) for s in steps]
    assert steps and all(1 <= n <= ACTIONS_PER_EVENT for n in counts) and sum(counts) == end["steps"]
    assert [s["step"] for s in steps] == np.cumsum(counts).tolist()
    for step in steps:
        assert step["event"] == "step" and step["point"] == step["points"][-1]
        assert decode(step["view"]).shape == (240, 320, 3)
    final = np.array(steps[-1]["position"])
    assert end["event"] == "end" and end["reason"] in ("stop", "max_steps") and end["collisions"] == steps[-1][
        "collisions"]
    assert end["goal"] == [route["snapped"][-1][k] for k in ("floor", "u", "v")]
    ne = grid.distance_field(points[-1])(final[None])[0]  # geodesic on the grid, as eval.metrics_ce measures it
    assert end["NE"] == pytest.approx(ne, abs=1e-3)
    assert end["SR"] == (100.0 if end["reason"] == "stop" and ne < 3.0 else 0.0) and end["path_length"] > 0
    assert end == events(client, body(episode, route_taps))[-1]  # deterministic


class Recorder:
    """A continuous agent that keeps what it is handed and stops at once."""

    def __init__(self):
        self.seen: list[ContinuousObservation] = []

    def reset(self, observations):
        self.seen += observations

    def act(self, observations):
        self.seen += observations
        return [STOP for _ in observations]


def test_the_continuous_agent_gets_the_prompt_pixels_and_its_own_observations_only(service, client, episode,
                                                                                    route_taps, monkeypatch):
    recorder = Recorder()
    monkeypatch.setattr(service, "make_agent", lambda *request: (recorder, True))
    route = client.post("/api/prompt", json=body(episode, route_taps)).json()
    stream = events(client, body(episode, route_taps))
    assert stream[-1]["reason"] == "stop" and stream[-1]["steps"] == 1 and len(recorder.seen) == 2
    points = np.array([p["position"] for p in route["snapped"]])
    for observation in recorder.seen:
        assert type(observation) is ContinuousObservation and observation.rgb.shape[0] == 12
        assert observation.heading == pytest.approx(np.mod(heading_of(*(points[1, :2] - points[0, :2])), 2 * np.pi))
        for pixels, image in zip(observation.prompts, route["prompts"], strict=True):
            np.testing.assert_array_equal(pixels, decode(image["image"]))
            assert not pixels.flags.writeable


def test_the_continuous_step_limit_and_time_limit_end_a_navigation(world, client, episode, route_taps):
    end = events(client, body(episode, route_taps, max_steps=3))[-1]
    assert end["steps"] <= 3 and end["reason"] in ("stop", "max_steps")
    timed = TestClient(create_app(TapService(world, limits=Limits(seconds=0.0))))
    end = events(timed, body(episode, route_taps))[-1]
    assert end["reason"] == "time" and end["steps"] == 0


@pytest.mark.parametrize(("extra", "message"), [
    ({"max_steps": 501}, "max_steps must lie in 1..500, got 501"),
    ({"agent": "vpnet"}, "no VPNet checkpoint is loaded: start `vpnav serve` with --ckpt RUN/best.pt (of `vpnav train "
                        "--setting ce`)"),
    ({"agent": "oracle"}, "unknown agent 'oracle' in the continuous setting (available: follower)"),
])
def test_bad_continuous_navigations_are_refused_before_anything_runs(client, episode, route_taps, extra, message):
    response = client.post("/api/navigate", json=body(episode, route_taps, **extra))
    assert response.status_code == 400 and message in response.json()["error"]


def test_too_many_or_too_few_continuous_taps_are_refused(client, episode, route_taps):
    for endpoint in ("/api/prompt", "/api/navigate", "/api/export"):
        response = client.post(endpoint, json=body(episode, route_taps * 22))
        assert response.status_code == 400 and "at most 64 taps, got 66" in response.json()["error"]
    response = client.post("/api/navigate", json=body(episode, route_taps[:1]))
    assert response.status_code == 400 and "at least two places of the walkable area" in response.json()["error"]


def test_a_folder_without_meshes_offers_the_discrete_setting_only(world, episode, route_taps, tmp_path):
    flat = tmp_path / "flat"
    flat.mkdir()
    for name in ("connectivity", "maps", "features.h5"):
        (flat / name).symlink_to(world / name)
    client = TestClient(create_app(TapService(flat)))
    info = client.get("/api/info").json()
    assert info["settings"] == ["discrete"] and info["known"] == ["discrete", CE]
    assert "has no scenes/ folder" in info["pending"][CE] and list(info["agents"]) == ["discrete"]
    assert client.get(f"/api/scans/{episode.scan}").json()["settings"] == ["discrete"]
    response = client.post("/api/prompt", json=body(episode, route_taps))
    assert response.status_code == 400 and response.json()["error"].startswith("setting 'continuous' is not offered")

    part = tmp_path / "part"  # meshes of the other scans only
    part.mkdir()
    for name in ("connectivity", "maps", "features.h5"):
        (part / name).symlink_to(world / name)
    (part / "scenes").mkdir()
    for mesh in (world / "scenes").iterdir():
        if not mesh.name.startswith(episode.scan):
            (part / "scenes" / mesh.name).symlink_to(mesh)
    client = TestClient(create_app(TapService(part)))
    assert client.get("/api/info").json()["settings"] == ["discrete", CE]
    assert client.get(f"/api/scans/{episode.scan}").json()["settings"] == ["discrete"]
    response = client.post("/api/prompt", json=body(episode, route_taps))
    assert response.status_code == 400 and f"scan {episode.scan} offers only the discrete setting" in response.text
