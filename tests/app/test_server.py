"""The tap-to-navigate server's endpoints (FastAPI's test client), good requests and bad ones."""

from __future__ import annotations

import json
import threading

import httpx
import numpy as np
import pytest
from conftest import decode, events, taps_on
from fastapi.testclient import TestClient

from vpnav.app.server import background_server, create_app
from vpnav.app.service import Limits, TapService
from vpnav.cli import main
from vpnav.data.maps import MapStore
from vpnav.data.prompts import route_prompt_from_taps
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError
from vpnav.world.graph import GraphStore


@pytest.fixture(scope="module")
def service(world):
    return TapService(world)


@pytest.fixture(scope="module")
def client(service):
    return TestClient(create_app(service))


def test_the_page_and_its_files_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and '<script src="/static/app.js">' in page.text
    for name, kind in (("app.js", "javascript"), ("style.css", "text/css")):
        response = client.get(f"/static/{name}")
        assert response.status_code == 200 and kind in response.headers["content-type"]
    for outside in ("/static/../service.py", "/static/%2e%2e/service.py", "/docs", "/nothing"):
        response = client.get(outside)
        assert response.status_code == 404 and "error" in response.json()


def test_info_lists_the_settings_and_each_one_s_agents(client):
    info = client.get("/api/info").json()
    assert info["settings"] == info["known"] == ["discrete", "continuous"] and info["pending"] == {}
    assert info["agents"] == {"discrete": ["follower"], "continuous": ["follower"]}
    assert info["prompt_size"] == {"discrete": 224, "continuous": 224} and info["collect"] is False
    assert info["limits"]["actions"] == 500 and info["limits"]["steps"] == 30


def test_scans_floors_and_floor_maps_come_from_the_dataset(client, world):
    maps = MapStore(world / "maps")
    scans = client.get("/api/scans").json()
    assert [s["scan"] for s in scans] == maps.scans()
    for entry in scans:
        scan = entry["scan"]
        info = client.get(f"/api/scans/{scan}").json()
        assert [f["floor"] for f in info["floors"]] == entry["floors"] and info["views"] is True
        assert info["settings"] == ["discrete", "continuous"]
        for floor in info["floors"]:
            response = client.get(f"/api/scans/{scan}/floors/{floor['floor']}/map.png")
            assert response.headers["content-type"] == "image/png"
            assert response.content == maps[scan].floor_image_path(floor["floor"]).read_bytes()
            image = maps[scan].floor_image(floor["floor"])
            assert (floor["height"], floor["width"]) == image.shape[:2]
            expected = {vp for vp, e in maps.node2pix[scan].items() if e[2] == floor["floor"]}
            assert {vp for vp, _, _ in floor["viewpoints"]} == expected


def test_the_prompt_shown_is_the_one_the_tapped_prompt_function_draws(client, world, episode, route_taps):
    response = client.post("/api/prompt", json={"scan": episode.scan, "taps": route_taps})
    assert response.status_code == 200
    route = response.json()
    path = episode.path
    assert [s["viewpoint"] for s in route["snapped"]] == [path[0], path[len(path) // 2], path[-1]]
    assert route["complete"] and route["path"][0] == path[0] and route["path"][-1] == path[-1]
    graph = GraphStore(world / "connectivity")[episode.scan]
    graph.path_length(route["path"])  # consecutive viewpoints are joined
    maps = MapStore(world / "maps")[episode.scan]
    taps = [(t["floor"], (t["u"], t["v"])) for t in route_taps]
    expected, _ = route_prompt_from_taps({f: maps.floor_image(f) for f, _ in taps}, taps, maps.node2pix)
    assert len(route["prompts"]) == len(expected) == 1
    np.testing.assert_array_equal(decode(route["prompts"][0]["image"]), expected[0].image)  # PNG: lossless


def test_fewer_than_two_viewpoints_give_no_prompt(client, episode, route_taps):
    for taps in ([], route_taps[:1], [route_taps[0], {**route_taps[0], "u": route_taps[0]["u"] + 0.5}]):
        route = client.post("/api/prompt", json={"scan": episode.scan, "taps": taps}).json()
        assert not route["complete"] and route["prompts"] == [] and len(route["snapped"]) == min(len(taps), 1)
    response = client.post("/api/navigate", json={"scan": episode.scan, "taps": route_taps[:1]})
    assert response.status_code == 400 and "at least two" in response.json()["error"]


def test_a_route_across_floors_gives_its_floors_in_traversal_order(client, world):
    maps = MapStore(world / "maps")
    scan = next(s for s in maps.scans() if len(maps[s].floors) > 2)
    by_floor: dict[int, list[str]] = {}
    for vp, (_, _, floor) in maps.node2pix[scan].items():
        by_floor.setdefault(floor, []).append(vp)
    viewpoints = [by_floor[0][0], by_floor[0][-1], by_floor[1][0], by_floor[0][len(by_floor[0]) // 2]]
    route = client.post("/api/prompt", json={"scan": scan, "taps": taps_on(world, scan, viewpoints)}).json()
    assert [p["floor"] for p in route["prompts"]] == [0, 1, 0]
    assert [s["viewpoint"] for s in route["snapped"]] == viewpoints


def test_navigate_streams_every_step_on_the_map_with_its_view_and_the_scores(client, world, episode, route_taps):
    stream = events(client, {"scan": episode.scan, "taps": route_taps, "agent": "follower", "max_steps": 15})
    first, steps, end = stream[0], stream[1:-1], stream[-1]
    node2pix = MapStore(world / "maps").node2pix[episode.scan]
    assert first["event"] == "start" and first["viewpoint"] == episode.path[0]
    assert first["point"] == [node2pix[episode.path[0]][2], *node2pix[episode.path[0]][0]]
    assert [s["step"] for s in steps] == list(range(1, len(steps) + 1)) and end["steps"] == len(steps)
    for step in steps:
        assert step["event"] == "step" and step["points"][-1] == [node2pix[step["viewpoint"]][2],
                                                                  *node2pix[step["viewpoint"]][0]]
        assert decode(step["view"]).shape == (240, 320, 3)
    graph = GraphStore(world / "connectivity")[episode.scan]
    last = steps[-1]["viewpoint"] if steps else episode.path[0]
    assert end["event"] == "end" and end["goal"] == episode.path[-1]
    assert end["NE"] == pytest.approx(graph.distances[graph.idx(last), graph.idx(episode.path[-1])])
    assert end["SR"] == (100.0 if end["NE"] < 3.0 else 0.0)
    assert end["reason"] in ("stop", "max_steps") and end["path_length"] > 0


class PromptRecorder:
    """An agent that keeps what it is handed and stops at once."""

    def __init__(self):
        self.seen: list[Observation] = []

    def reset(self, observations):
        self.seen += observations

    def act(self, observations):
        self.seen += observations
        return [Action.stop() for _ in observations]


def test_the_agent_gets_exactly_the_prompt_pixels_the_page_shows_and_nothing_of_the_route(
        service, client, episode, route_taps, monkeypatch):
    recorder = PromptRecorder()
    monkeypatch.setattr(service, "make_agent", lambda *request: (recorder, True))
    shown = client.post("/api/prompt", json={"scan": episode.scan, "taps": route_taps}).json()["prompts"]
    stream = events(client, {"scan": episode.scan, "taps": route_taps})
    assert stream[-1]["reason"] == "stop" and stream[-1]["steps"] == 0
    for observation in recorder.seen:
        assert len(observation.prompts) == len(shown)
        for pixels, image in zip(observation.prompts, shown, strict=True):
            np.testing.assert_array_equal(pixels, decode(image["image"]))
            assert type(pixels) is np.ndarray and not pixels.flags.writeable
        assert type(observation) is Observation


def test_a_navigation_past_its_time_limit_ends_with_reason_time(world, episode, route_taps):
    client = TestClient(create_app(TapService(world, limits=Limits(seconds=0.0))))
    end = events(client, {"scan": episode.scan, "taps": route_taps})[-1]
    assert end["reason"] == "time" and end["steps"] == 0


def test_navigations_beyond_the_limit_are_refused_while_one_runs(world, episode, route_taps):
    service = TapService(world, limits=Limits(navigations=1))
    client = TestClient(create_app(service))
    running = service.navigate(service.route(episode.scan, [(t["floor"], (t["u"], t["v"])) for t in route_taps]),
                               "follower", 15)
    assert next(running)["event"] == "start" and service.running() == 1
    response = client.post("/api/navigate", json={"scan": episode.scan, "taps": route_taps})
    assert response.status_code == 429 and "navigations are running" in response.json()["error"]
    running.close()
    assert service.running() == 0
    assert events(client, {"scan": episode.scan, "taps": route_taps})[-1]["event"] == "end"


class BlockedAgent(PromptRecorder):
    """Stops only once `release` is set: a navigation that takes as long as the test wants."""

    def __init__(self):
        super().__init__()
        self.started, self.release = threading.Event(), threading.Event()

    def act(self, observations):
        self.started.set()
        assert self.release.wait(30)
        return super().act(observations)


def test_a_slow_navigation_does_not_block_map_and_prompt_requests(service, world, episode, route_taps, monkeypatch):
    agent = BlockedAgent()
    monkeypatch.setattr(service, "make_agent", lambda *request: (agent, True))
    body = {"scan": episode.scan, "taps": route_taps}
    with background_server(create_app(service)) as url:
        results = {}
        navigation = threading.Thread(target=lambda: results.update(nav=httpx.post(f"{url}/api/navigate", json=body,
                                                                                   timeout=30)))
        navigation.start()
        try:
            assert agent.started.wait(30)
            floor = route_taps[0]["floor"]
            assert httpx.get(f"{url}/api/scans/{episode.scan}/floors/{floor}/map.png", timeout=10).status_code == 200
            assert httpx.post(f"{url}/api/prompt", json=body, timeout=10).json()["complete"]
            assert "nav" not in results  # the navigation is still running
        finally:
            agent.release.set()
            navigation.join(30)
    assert json.loads(results["nav"].text.splitlines()[-1])["reason"] == "stop"


def test_vpnet_runs_with_the_checkpoint_loaded_at_start(world, ckpt, episode, route_taps):
    client = TestClient(create_app(TapService(world, ckpt=ckpt)))
    info = client.get("/api/info").json()
    assert info["agents"] == {"discrete": ["follower", "vpnet"], "continuous": ["follower"]}
    assert info["prompt_size"] == {"discrete": 32, "continuous": 224}  # the checkpoint's size is VPNet's own
    route = client.post("/api/prompt", json={"scan": episode.scan, "taps": route_taps}).json()
    assert decode(route["prompts"][0]["image"]).shape == (32, 32, 3)  # drawn at the size VPNet reads
    stream = events(client, {"scan": episode.scan, "taps": route_taps, "agent": "vpnet", "max_steps": 5})
    assert stream[0]["event"] == "start" and stream[-1]["event"] == "end" and stream[-1]["steps"] <= 5
    assert stream == events(client, {"scan": episode.scan, "taps": route_taps, "agent": "vpnet", "max_steps": 5})


def test_a_checkpoint_that_does_not_fit_the_dataset_is_refused_at_start(world, tmp_path):
    from tiny_vpnet import TINY

    from vpnav.models.vpnet import VPNet, VPNetConfig
    from vpnav.train.checkpoint import save_checkpoint
    from vpnav.train.config import TrainConfig

    other = VPNetConfig.preset("small", **{**TINY.__dict__, "view_feature_dim": 16})
    ckpt = save_checkpoint(tmp_path / "best.pt", {"config": TrainConfig(model=other).to_dict(),
                                                  "model": VPNet(other).state_dict(), "iteration": 0})
    with pytest.raises(VpnavError, match="expects 16-D view features but .*features.h5 holds 152-D"):
        TapService(world, ckpt=ckpt)


@pytest.mark.parametrize(("body", "status", "message"), [
    ({"scan": "../../etc", "taps": []}, 400, "would leave its folder"),
    ({"scan": "nope", "taps": []}, 404, "unknown scan 'nope'"),
    ({"scan": "SCAN", "taps": [{"floor": 9, "u": 1, "v": 1}]}, 404, "has no floor 9"),
    ({"scan": "SCAN", "taps": [{"floor": 0, "u": 1e6, "v": 1}]}, 400, "tap 0 at (1000000.0, 1.0) lies outside"),
    ({"scan": "SCAN", "taps": [{"floor": 0, "u": -1, "v": 1}]}, 400, "lies outside"),
    ({"scan": "SCAN", "taps": [{"floor": 0, "u": "NaN", "v": 1}]}, 422, "taps.0.u: Input should be a finite number"),
    ({"scan": "SCAN", "taps": [{"floor": 0, "u": 1}]}, 422, "taps.0.v: Field required"),
    ({"scan": "SCAN", "taps": [{"floor": -1, "u": 1, "v": 1}]}, 422, "taps.0.floor"),
    ({"scan": "SCAN", "taps": [], "path": ["a", "b"]}, 422, "path: Extra inputs are not permitted"),
    ({"scan": "SCAN", "taps": [], "setting": "flying"}, 400, "unknown setting 'flying': the page knows the discrete "
                                                             "and continuous settings"),
    ({"scan": "SCAN", "taps": [{"floor": 0, "u": 1, "v": 1}] * 65}, 400, "at most 64 taps, got 65"),
    ({"scan": "x" * 500, "taps": []}, 422, "scan: String should have at most 200 characters"),
    ({"taps": []}, 422, "scan: Field required"),
])
def test_bad_prompt_requests_get_a_json_error_naming_the_problem(client, episode, body, status, message):
    body = {**body, "scan": body["scan"].replace("SCAN", episode.scan)} if "scan" in body else body
    for endpoint in ("/api/prompt", "/api/navigate", "/api/export"):
        response = client.post(endpoint, json=body)
        assert response.status_code == status, (endpoint, response.text)
        assert message in response.json()["error"], (endpoint, response.text)


@pytest.mark.parametrize(("extra", "message"), [
    ({"agent": "vpnet"}, "no VPNet checkpoint is loaded: start `vpnav serve` with --ckpt"),
    ({"agent": "oracle"}, "unknown agent 'oracle' (available: follower)"),
    ({"max_steps": 31}, "max_steps must lie in 1..30, got 31"),
])
def test_bad_navigation_requests_are_refused_before_anything_runs(client, episode, route_taps, extra, message):
    response = client.post("/api/navigate", json={"scan": episode.scan, "taps": route_taps, **extra})
    assert response.status_code == 400 and message in response.json()["error"]


def test_bodies_that_are_too_large_or_not_json_are_refused(client, episode):
    huge = json.dumps({"scan": episode.scan, "taps": [{"floor": 0, "u": 1, "v": 1}] * 3000})
    response = client.post("/api/prompt", content=huge, headers={"content-type": "application/json"})
    assert response.status_code == 413 and "larger than 65536 bytes" in response.json()["error"]
    chunked = client.post("/api/prompt", content=iter([huge[:40000].encode(), huge[40000:].encode()]),
                          headers={"content-type": "application/json"})
    assert chunked.status_code == 413
    response = client.post("/api/prompt", content=b"{not json", headers={"content-type": "application/json"})
    assert response.status_code == 422 and "JSON" in response.json()["error"]
    for path in (f"/api/scans/{episode.scan}/floors/x/map.png", "/api/scans/nope/floors/0/map.png",
                 "/api/scans/..%2f..%2fetc"):
        response = client.get(path)
        assert response.status_code in (404, 422) and response.json()["error"]


def test_serve_refuses_an_unfit_checkpoint_with_one_line(world, tmp_path, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 64)
    assert main(["serve", "--data", str(world), "--ckpt", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("vpnav serve: error:") and "is not a vpnav VPNet checkpoint" in err and "\n" not in err


def test_an_unexpected_failure_is_a_json_500_and_the_server_keeps_answering(world, monkeypatch):
    service = TapService(world)
    client = TestClient(create_app(service), raise_server_exceptions=False)
    monkeypatch.setattr(service, "scan_info", lambda scan: 1 / 0)
    response = client.get(f"/api/scans/{next(iter(service.floors))}")
    assert response.status_code == 500 and response.json()["error"].startswith("internal error (ZeroDivisionError)")
    assert client.get("/api/scans").status_code == 200


def test_serve_listens_on_this_machine_only_unless_told(world, tmp_path, monkeypatch, capsys):
    import uvicorn

    calls = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **options: calls.append((app, options)))
    assert main(["serve", "--data", str(world)]) == 0
    assert main(["serve", "--data", str(world), "--host", "0.0.0.0", "--port", "8123",
                 "--collect", str(tmp_path / "c")]) == 0
    assert [(o["host"], o["port"]) for _, o in calls] == [("127.0.0.1", 8000), ("0.0.0.0", 8123)]
    assert TestClient(calls[1][0]).get("/api/info").json()["collect"] is True
    assert "open http://127.0.0.1:8000/" in capsys.readouterr().out
