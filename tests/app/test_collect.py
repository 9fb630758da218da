"""Export: routes drawn on the page saved as episodes of a collect folder, which `vpnav eval` reads as a split."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import decode, taps_on
from fastapi.testclient import TestClient

from vpnav.app.collect import SPLIT
from vpnav.app.server import create_app
from vpnav.app.service import TapService
from vpnav.cli import main
from vpnav.data.episodes import load_episodes
from vpnav.data.prompts import PrecomputedPrompts, prompt_dir
from vpnav.errors import VpnavError
from vpnav.eval.runner import EvalConfig, load_eval_data


def test_exported_routes_are_a_split_that_eval_scores_with_the_drawn_prompts(world, episode, route_taps, tmp_path,
                                                                            capsys):
    collect = tmp_path / "collect"
    client = TestClient(create_app(TapService(world, collect=collect)))
    assert client.get("/api/info").json()["collect"] is True
    routes = [route_taps, taps_on(world, episode.scan, [episode.path[0], episode.path[-1]])]
    saved = [client.post("/api/export", json={"scan": episode.scan, "taps": taps}).json() for taps in routes]
    assert [s["path_id"] for s in saved] == ["tap_0001", "tap_0002"] and saved[0]["split"] == SPLIT
    shown = [client.post("/api/prompt", json={"scan": episode.scan, "taps": taps}).json() for taps in routes]

    episodes = load_episodes(collect / f"R2R_{SPLIT}.json")
    assert [e.path for e in episodes] == [s["path"] for s in shown]
    assert all(e.scan == episode.scan and e.path[-1] == episode.path[-1] for e in episodes)
    records = json.loads((collect / f"R2R_{SPLIT}.json").read_text())
    assert records[0]["taps"] == [[t["floor"], t["u"], t["v"]] for t in route_taps]

    data = load_eval_data(EvalConfig(agent="follower", out=tmp_path / "unused", data=collect, split=SPLIT))
    assert isinstance(data.prompts, PrecomputedPrompts)  # eval reads the stored images, not a redrawing
    assert data.prompts.directory == prompt_dir(collect, SPLIT)
    for e, route in zip(episodes, shown, strict=True):
        stored = data.prompts.get(e)
        assert len(stored) == len(route["prompts"])
        for image, page in zip(stored, route["prompts"], strict=True):
            np.testing.assert_array_equal(image.image, decode(page["image"]))

    out = tmp_path / "eval"
    assert main(["eval", "--data", str(collect), "--split", SPLIT, "--agent", "follower", "--compass",
                 "--out", str(out), "--pictures", "1"]) == 0
    averages = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert averages["episodes"] == 2
    assert [p["instr_id"] for p in json.loads((out / "preds.json").read_text())] == ["tap_0001_0", "tap_0002_0"]

    again = TestClient(create_app(TapService(world, collect=collect)))  # a restarted server continues the split
    assert again.post("/api/export", json={"scan": episode.scan, "taps": route_taps}).json()["path_id"] == "tap_0003"
    assert len(load_episodes(collect / f"R2R_{SPLIT}.json")) == 3


def test_export_needs_a_collect_folder_and_a_complete_route(world, episode, route_taps, tmp_path):
    client = TestClient(create_app(TapService(world)))
    response = client.post("/api/export", json={"scan": episode.scan, "taps": route_taps})
    assert response.status_code == 400 and "started without --collect DIR" in response.json()["error"]
    client = TestClient(create_app(TapService(world, collect=tmp_path / "c")))
    response = client.post("/api/export", json={"scan": episode.scan, "taps": route_taps[:1]})
    assert response.status_code == 400 and "at least two" in response.json()["error"]
    assert not (tmp_path / "c" / f"R2R_{SPLIT}.json").exists()


def test_a_collect_folder_of_another_dataset_or_prompt_size_is_refused_at_start(world, ckpt, tmp_path):
    other = tmp_path / "other"
    (other / "maps").mkdir(parents=True)
    with pytest.raises(VpnavError, match="maps is not a link to"):
        TapService(world, collect=other)
    collect = tmp_path / "collect"
    TapService(world, collect=collect)  # prompts at 224 px
    (prompt_dir(collect, SPLIT)).mkdir(parents=True)
    with pytest.raises(VpnavError, match="holds prompts drawn as e_224, not e_32"):
        TapService(world, ckpt=ckpt, collect=collect)
    with pytest.raises(VpnavError, match="is the data folder itself"):
        TapService(world, collect=world)
    (tmp_path / "file").write_text("")
    with pytest.raises(VpnavError, match="is not a folder"):
        TapService(world, collect=tmp_path / "file")


def test_continuous_routes_export_as_an_r2r_ce_split_that_the_ce_runner_scores(world, episode, route_taps, tmp_path,
                                                                               capsys):
    from vpnav.data.episodes import load_continuous_episodes, load_ground_truth, read_json_any
    from vpnav.env.continuous import FORWARD_STEP
    from vpnav.env.occupancy import load_occupancy
    from vpnav.eval.runner_ce import ContinuousEvalConfig, load_continuous_eval_data

    collect = tmp_path / "collect"
    client = TestClient(create_app(TapService(world, collect=collect)))
    discrete = client.post("/api/export", json={"scan": episode.scan, "taps": route_taps}).json()
    routes = [route_taps, [route_taps[0], route_taps[-1]]]
    bodies = [{"scan": episode.scan, "setting": "continuous", "taps": taps} for taps in routes]
    saved = [client.post("/api/export", json=b).json() for b in bodies]
    assert discrete["path_id"] == "tap_0001" and [s["path_id"] for s in saved] == ["tap_0002", "tap_0003"]
    assert saved[0]["setting"] == "continuous" and saved[0]["episodes_file"] == str(collect / f"R2R-CE_{SPLIT}.json.gz")
    shown = [client.post("/api/prompt", json=b).json() for b in bodies]

    episodes = load_continuous_episodes(collect / f"R2R-CE_{SPLIT}.json.gz")
    truth = load_ground_truth(collect / f"{SPLIT}_gt.json.gz")
    grid = load_occupancy(world, episode.scan)
    assert [e.episode_id for e in episodes] == ["tap_0002", "tap_0003"] and set(truth) == {"tap_0002", "tap_0003"}
    for e, route in zip(episodes, shown, strict=True):
        points = np.array([p["position"] for p in route["snapped"]])
        np.testing.assert_allclose(e.reference_path, points, atol=1e-3)
        np.testing.assert_allclose(e.goal, points[-1], atol=1e-3)
        assert e.goal_radius == 3.0 and e.geodesic_distance == pytest.approx(
            grid.distance_field(points[-1])(points[:1])[0], abs=1e-3)
        dense = truth[e.episode_id].locations  # the taps joined by walkable paths, every 0.25 m
        np.testing.assert_allclose(dense[[0, -1]], points[[0, -1]], atol=1e-3)
        assert np.all(np.linalg.norm(np.diff(dense[:, :2], axis=0), axis=1) <= FORWARD_STEP + 1e-6)
        assert np.all(grid.locate(dense) >= 0)
    records = read_json_any(collect / f"R2R-CE_{SPLIT}.json.gz", "episodes")["episodes"]
    assert records[0]["taps"] == [[t["floor"], t["u"], t["v"]] for t in route_taps]

    data = load_continuous_eval_data(ContinuousEvalConfig(agent="follower", out=tmp_path / "unused", data=collect,
                                                          split=SPLIT))
    assert isinstance(data.prompts, PrecomputedPrompts)  # the stored images, not a redrawing
    assert data.prompts.directory == prompt_dir(collect, SPLIT, continuous=True)
    for e, route in zip(episodes, shown, strict=True):
        for image, page in zip(data.prompts.get(e), route["prompts"], strict=True):
            np.testing.assert_array_equal(image.image, decode(page["image"]))

    out = tmp_path / "eval"
    assert main(["eval", "--setting", "ce", "--data", str(collect), "--split", SPLIT, "--agent", "follower",
                 "--compass", "--max-steps", "20", "--out", str(out), "--pictures", "1"]) == 0
    averages = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert averages["episodes"] == 2 and set(json.loads((out / "preds.json").read_text())) == {"tap_0002", "tap_0003"}
    again = TestClient(create_app(TapService(world, collect=collect)))  # a restarted server continues the ids
    assert again.post("/api/export", json=bodies[0]).json()["path_id"] == "tap_0004"
    assert len(load_continuous_episodes(collect / f"R2R-CE_{SPLIT}.json.gz")) == 3
    assert len(load_episodes(collect / f"R2R_{SPLIT}.json")) == 1
