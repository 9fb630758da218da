"""VPNet-CE on the page: a checkpoint of `vpnav train --setting ce` loaded at start offers vpnet in the continuous
setting only; it navigates through its topological map (a TopoEnv around the navigation's ContinuousEnv) as the
evaluation runs it, each high-level move streamed as step events of its low-level actions; a checkpoint that
does not fit the data folder is refused at start."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import decode, events
from fastapi.testclient import TestClient

from vpnav.agents.base import make_continuous_agent
from vpnav.agents.vpnet_agent import TopologicalAgent
from vpnav.app.continuous import route_episode
from vpnav.app.server import create_app
from vpnav.app.service import ACTIONS_PER_EVENT, FixedPrompts, Limits, TapService
from vpnav.cli import main
from vpnav.data.features import world_encoder
from vpnav.env.continuous import ContinuousEnv
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError
from vpnav.eval.runner_ce import run_continuous_agent
from vpnav.models.vpnet import VPNet, VPNetConfig
from vpnav.train.checkpoint import load_for_inference, save_checkpoint
from vpnav.train.config import TrainConfig, apply_overrides, preset
from vpnav.train.loop import train, waypoint_source

CE = "continuous"
TINY_CE = ["setting=ce", "model.hidden=32", "model.n_heads=2", "model.image_size=32", "model.prompt_layers=1",
           "model.pano_layers=1", "model.graph_layers=1", "model.local_layers=1", "model.view_feature_dim=152",
           "model.local_branch=false", "batch_size=4", "warmup_iters=2", "route_pretrain_iters=0", "aug_in_ratio=0",
           "iters=1", "bc_only_iters=1", "val_every=1", "ckpt_every=1", "log_every=1", "val_episodes=1",
           "seed=2"]  # seed 2's model walks several moves on the route below rather than stopping at once
MAX_ACTIONS = 150


@pytest.fixture(scope="module")
def ce_ckpt(world, tmp_path_factory):
    """A VPNet-CE checkpoint trained by the training loop for one iteration on the app world."""
    run = tmp_path_factory.mktemp("app_ce") / "run"
    train(apply_overrides(preset("small"), TINY_CE), world, run, progress=False)
    return run / "best.pt"


@pytest.fixture(scope="module")
def service(world, ce_ckpt):
    return TapService(world, ckpt=ce_ckpt)


@pytest.fixture(scope="module")
def client(service):
    return TestClient(create_app(service))


def body(episode, taps, setting: str = CE, **extra) -> dict:
    return {"scan": episode.scan, "setting": setting, "taps": taps, "agent": "vpnet", **extra}


def test_a_ce_checkpoint_offers_vpnet_in_the_continuous_setting_only(world, ckpt, client, episode, route_taps):
    info = client.get("/api/info").json()
    assert info["agents"] == {"discrete": ["follower"], "continuous": ["follower", "vpnet"]}
    assert info["prompt_size"] == {"discrete": 224, "continuous": 32}  # the checkpoint's size, in its setting
    response = client.post("/api/navigate", json=body(episode, route_taps, "discrete"))
    assert response.status_code == 400
    assert response.json()["error"] == ("the loaded VPNet checkpoint was trained in the continuous setting: it "
                                        "navigates in that setting only")
    discrete = TestClient(create_app(TapService(world, ckpt=ckpt)))  # and a discrete one in the discrete setting
    assert discrete.get("/api/info").json()["agents"] == {"discrete": ["follower", "vpnet"], "continuous": ["follower"]}
    response = discrete.post("/api/navigate", json=body(episode, route_taps))
    assert response.status_code == 400 and "trained in the discrete setting" in response.json()["error"]


def test_vpnet_navigates_in_the_continuous_setting_as_the_evaluation_runs_it(service, client, world, ce_ckpt,
                                                                              episode, route_taps):
    stream = events(client, body(episode, route_taps, max_steps=MAX_ACTIONS))
    start, steps, end = stream[0], stream[1:-1], stream[-1]
    # The same checkpoint, waypoint source and prompt through `vpnav eval --setting ce`'s runner.
    route = service.route(episode.scan, [(t["floor"], (t["u"], t["v"])) for t in route_taps], CE)
    policy, trained = load_for_inference(ce_ckpt)
    env = ContinuousEnv(service.world, FixedPrompts(route.prompts), encoder=world_encoder(world),
                        compass=trained.compass, max_steps=MAX_ACTIONS)
    agent = make_continuous_agent("vpnet", policy=policy, waypoints=waypoint_source(trained.waypoints),
                                  high_level_steps=trained.max_steps)
    (run,) = run_continuous_agent(env, agent, [route_episode(route, "tap")])
    assert start["event"] == "start" and start["position"] == np.round(run.positions[0], 3).tolist()
    assert [p for s in steps for p in s["points"]] == service.map_points(episode.scan, run.positions[1:])
    for step in steps:
        assert step["position"] == np.round(run.positions[step["step"]], 3).tolist()
        assert step["heading"] == pytest.approx(run.headings[step["step"]], abs=1e-4)
    assert end["event"] == "end" and end["steps"] == len(run.positions) - 1
    assert run.stopped == (end["reason"] in ("stop", "moves"))
    assert end["moves"] == steps[-1]["move"] > 1  # it walked several moves (seed 2's model)


class Walker:
    """Stands in for the VPNetAgent of a TopologicalAgent: it scores moving to the last place it is offered (a
    ghost it sees) above stopping every step (stop when none is offered), and keeps the observations it is
    handed. It is its own episode context (`action`)."""

    def __init__(self):
        self.seen: list[Observation] = []
        self.context = self

    def reset(self, observations):
        self.seen += observations

    def scores(self, observations):
        self.seen += observations
        active = [i for i, o in enumerate(observations) if not o.done]
        return active, torch.tensor([[0.0, 1.0 if observations[i].candidate_ids else -1.0] for i in active])

    def action(self, i: int, index: int) -> Action:
        offered = self.seen[-1].candidate_ids
        return Action.move(offered[-1]) if index == 1 else Action.stop()


def walking(service, monkeypatch, moves: int) -> Walker:
    """Make the service's continuous vpnet a TopologicalAgent of a Walker on the checkpoint's waypoint source,
    `moves` moves at most."""
    walker = Walker()
    agent = TopologicalAgent(walker, service.vpnet_options["waypoints"], moves)  # type: ignore[arg-type]
    monkeypatch.setattr(service, "make_agent", lambda *request: (agent, True))
    return walker


def test_each_move_streams_as_step_events_of_its_low_level_actions(service, client, episode, route_taps,
                                                                    monkeypatch):
    walker = walking(service, monkeypatch, 3)
    stream = events(client, body(episode, route_taps))
    steps, end = stream[1:-1], stream[-1]
    assert end["reason"] == "moves" and end["moves"] == 3  # stopped at the move limit, not by the agent
    assert [o.step for o in walker.seen] == [0, 0, 1, 2]  # reset, then each move's act
    for observation in walker.seen:  # the topological map's observation, with the world encoder's view features
        assert type(observation) is Observation and observation.view_features.shape == (12, 152)
    by_move = [[s for s in steps if s["move"] == move] for move in (1, 2, 3)]
    for events_of_move in by_move:
        counts = [len(s["points"]) for s in events_of_move]
        assert counts and all(n == ACTIONS_PER_EVENT for n in counts[:-1]) and 1 <= counts[-1] <= ACTIONS_PER_EVENT
    assert any(len(events_of_move) > 1 for events_of_move in by_move)  # a move's walk is cut into several events
    assert steps == [s for events_of_move in by_move for s in events_of_move]  # in move order
    counts = [len(s["points"]) for s in steps]
    assert [s["step"] for s in steps] == np.cumsum(counts).tolist() and sum(counts) == end["steps"]
    for step in steps:
        assert step["point"] == step["points"][-1] and decode(step["view"]).shape == (240, 320, 3)
    assert end["collisions"] == steps[-1]["collisions"]


def test_the_action_and_time_limits_bound_a_vpnet_navigation(world, ce_ckpt, service, client, episode, route_taps,
                                                             monkeypatch):
    walking(service, monkeypatch, 3)
    end = events(client, body(episode, route_taps, max_steps=3))[-1]
    assert end["reason"] == "max_steps" and end["steps"] == 3 and end["moves"] == 1
    timed = TestClient(create_app(TapService(world, ckpt=ce_ckpt, limits=Limits(seconds=0.0))))
    stream = events(timed, body(episode, route_taps))
    assert len(stream) == 2 and stream[-1]["reason"] == "time" and stream[-1]["steps"] == 0


def ce_checkpoint(path, view_feature_dim: int, **config) -> str:
    """An untrained tiny VPNet-CE checkpoint over `view_feature_dim`-D view features."""
    model = VPNetConfig.preset("small", hidden=32, n_heads=2, image_size=32, prompt_layers=1, pano_layers=1,
                               graph_layers=1, local_layers=1, local_branch=False, view_feature_dim=view_feature_dim)
    return save_checkpoint(path, {"config": TrainConfig(model=model, setting="ce", **config).to_dict(),
                                  "model": VPNet(model).state_dict(), "iteration": 0})


def test_a_ce_checkpoint_that_does_not_fit_the_data_folder_is_refused_at_start(world, ce_ckpt, tmp_path, capsys):
    misfit = ce_checkpoint(tmp_path / "best.pt", 16)
    assert main(["serve", "--data", str(world), "--ckpt", str(misfit)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"vpnav serve: error: checkpoint {misfit} expects 16-D view features but data folder {world}: its "
                   "view encoder makes 152-D ones (serve the dataset it was trained on)")
    flat = tmp_path / "flat"  # no scene meshes: no continuous setting
    flat.mkdir()
    for name in ("connectivity", "maps", "features.h5"):
        (flat / name).symlink_to(world / name)
    with pytest.raises(VpnavError, match=f"checkpoint {ce_ckpt} was trained in the continuous setting, which data "
                                         f"folder {flat} does not offer: data folder {flat} has no scenes/ folder"):
        TapService(flat, ckpt=ce_ckpt)
    gone = tmp_path / "waypoints" / "best.pt"
    lost = ce_checkpoint(tmp_path / "lost.pt", 152, waypoints=str(gone))  # its waypoint predictor is not there
    with pytest.raises(VpnavError, match=f"checkpoint {lost} navigates on the waypoints of {gone}: checkpoint not "
                                         f"found: {gone}"):
        TapService(world, ckpt=lost)
