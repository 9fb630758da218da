"""The VPNet agent: greedy actions of a trained policy and `vpnav eval --agent vpnet` (the known graph it keeps
and its model inputs: tests/models/test_vpnet_policy.py); it and the follower act on what an agent may use alone."""

from __future__ import annotations

import json
from dataclasses import dataclass, replace

import numpy as np
import pytest
import torch
from tiny_vpnet import TINY, build_world, make_env

from vpnav.agents.base import make_agent
from vpnav.agents.vpnet_agent import VPNetAgent
from vpnav.cli import main
from vpnav.data.episodes import Episode, load_episodes
from vpnav.data.features import FeatureStore
from vpnav.data.maps import MapStore
from vpnav.data.prompts import DrawnPrompts
from vpnav.env.discrete import DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.eval.runner import run_agent
from vpnav.models.vpnet import VPNet, VPNetConfig
from vpnav.models.vpnet_policy import Navigator, VPNetPolicy
from vpnav.train.checkpoint import load_for_inference, save_checkpoint
from vpnav.train.config import TrainConfig
from vpnav.world.graph import GraphStore


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("vpnet_agent") / "world")


def test_agent_refuses_other_feature_dimensions(world):
    env, episodes = make_env(world)
    agent = VPNetAgent(VPNetPolicy(VPNetConfig.preset("small", **{**TINY.__dict__, "view_feature_dim": 16})))
    with pytest.raises(VpnavError, match="expects 16-D view features but the environment gives 152-D"):
        agent.reset(env.reset(episodes[:2]))


def test_eval_scores_the_undrawn_start_call(world, tmp_path, capsys, monkeypatch):
    """With the undrawn-start rule the evaluation records, per episode, whether the drawn route began one move after
    the start (the truth, drop-first noise) and the agent's call, and the share of calls right. (The rule itself:
    tests/models/test_vpnet_policy.py; here no arrow fits anywhere, so every route is called undrawn.)"""
    monkeypatch.setattr(Navigator, "_drawn_direction", lambda self, i, move: np.array([1.0, 0.0]))
    monkeypatch.setattr(Navigator, "_fitting", lambda self, memory, rows, direction: rows[:0])
    cfg = TrainConfig(model=TINY)  # with the compass, as `small`
    ckpt = save_checkpoint(tmp_path / "best.pt", {"config": cfg.to_dict(), "model": VPNet(TINY).state_dict(),
                                                  "iteration": 0})
    for noise in (None, "drop-first"):
        out = tmp_path / f"eval_{noise}"
        assert main(["eval", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet", "--ckpt", str(ckpt),
                     "--undrawn-start-angle", "20", "--out", str(out), "--batch", "4", "--pictures", "0",
                     *(["--noise", noise] if noise else [])]) == 0
        assert "--undrawn-start-angle 20.0" in (out / "metrics.md").read_text()
        averages = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        rows = json.loads((out / "metrics_per_episode.json").read_text())
        assert all(r["start_called"] for r in rows) and all(r["start_undrawn"] == (noise is not None) for r in rows)
        assert averages["start_called_right"] == (0.0 if noise is None else 100.0)
        assert "Undrawn start: called right" in (out / "metrics.md").read_text()


def test_eval_command_runs_the_vpnet_agent(world, tmp_path, capsys, success_rate):
    cfg = TrainConfig(model=TINY, compass=False)  # trained without the compass, as make_env's environment runs
    ckpt = save_checkpoint(tmp_path / "best.pt", {"config": cfg.to_dict(), "model": VPNet(TINY).state_dict(),
                                                  "iteration": 0})
    out = tmp_path / "eval"
    code = main(["eval", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet", "--ckpt", str(ckpt),
                 "--out", str(out), "--batch", "4", "--pictures", "1"])
    assert code == 0
    averages = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    predictions = json.loads((out / "preds.json").read_text())
    episodes = load_episodes(world / "R2R_val_unseen.json")
    assert averages["episodes"] == 6
    printed = 1e-4  # the command prints its averages rounded to 4 decimals
    assert averages["SR"] == pytest.approx(success_rate(GraphStore(world / "connectivity"), episodes, predictions),
                                           abs=printed)
    assert len(predictions) == 6 and all(len(p["trajectory"]) <= 1 + 15 * 30 for p in predictions)
    assert (out / "metrics.md").is_file()
    # TINY reads routes: the evaluator scores each episode's reading, and splits SR by it.
    rows = json.loads((out / "metrics_per_episode.json").read_text())
    assert all(0 <= r["route_moves_right"] <= r["route_moves"] and r["route_moves"] > 0 for r in rows)
    read = [r for r in rows if r["route_moves_right"] == r["route_moves"]]
    assert [r["route_read"] for r in rows] == [100.0 if r in read else 0.0 for r in rows]
    assert averages["route_read"] == pytest.approx(100.0 * len(read) / 6, abs=printed)
    assert averages["route_moves_read"] == pytest.approx(
        100.0 * sum(r["route_moves_right"] for r in rows) / sum(r["route_moves"] for r in rows), abs=printed)
    split = len(read) * np.nan_to_num(averages["SR_read"]) + (6 - len(read)) * np.nan_to_num(averages["SR_misread"])
    assert split == pytest.approx(6 * averages["SR"], abs=12 * printed)
    assert "Route reading:" in (out / "metrics.md").read_text()
    # The same agent twice gives the same trajectories (greedy decoding), with prompts drawn at the size the
    # checkpoint was trained at (eval's default for vpnet).
    env, episodes = make_env(world, size=TINY.image_size)
    agent = make_agent("vpnet", seed=3, max_steps=env.max_steps, policy=load_for_inference(ckpt)[0])
    observations = env.reset(episodes)
    agent.reset(observations)
    while not all(o.done for o in observations):
        observations, _, _ = env.step(agent.act(observations))
    assert [env.prediction(i)["trajectory"] for i in range(6)] == [p["trajectory"] for p in predictions]
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00" * 64)
    assert main(["eval", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet", "--ckpt", str(bad),
                 "--out", str(tmp_path / "e2")]) == 2
    assert "is not a vpnav VPNet checkpoint" in capsys.readouterr().err
    assert main(["eval", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet",
                 "--out", str(tmp_path / "e3")]) == 2
    assert "needs a checkpoint" in capsys.readouterr().err



def test_eval_defaults_to_the_compass_setting_the_checkpoint_trained_with(world, tmp_path, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", {"config": TrainConfig(model=TINY, compass=True).to_dict(),
                                                  "model": VPNet(TINY).state_dict(), "iteration": 0})
    for flags, expected in (([], "on"), (["--no-compass"], "off")):
        out = tmp_path / f"eval_{expected}"
        assert main(["eval", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet", "--ckpt", str(ckpt),
                     "--out", str(out), "--batch", "4", "--pictures", "0", *flags]) == 0
        assert f"compass {expected}" in (out / "metrics.md").read_text()
    capsys.readouterr()


def test_eval_reads_the_route_in_the_turns_asked_for(world, tmp_path, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", {"config": TrainConfig(model=TINY, compass=False).to_dict(),
                                                  "model": VPNet(TINY).state_dict(), "iteration": 0})
    base = ["eval", "--data", str(world), "--split", "val_unseen", "--batch", "4", "--pictures", "0"]
    for turns in ("1", "4"):
        out = tmp_path / f"turns_{turns}"
        assert main([*base, "--agent", "vpnet", "--ckpt", str(ckpt), "--route-turns", turns, "--out", str(out)]) == 0
        assert f"--route-turns {turns}" in (out / "metrics.md").read_text()
        rows = json.loads((out / "metrics_per_episode.json").read_text())
        assert len(rows) == 6 and all(0 <= r["route_moves_right"] <= r["route_moves"] for r in rows)
    plain = replace(TINY, route_tokens=0)
    no_reader = save_checkpoint(tmp_path / "plain.pt", {"config": TrainConfig(model=plain).to_dict(),
                                                        "model": VPNet(plain).state_dict(), "iteration": 0})
    capsys.readouterr()
    assert main([*base, "--agent", "vpnet", "--ckpt", str(no_reader), "--route-turns", "4",
                 "--out", str(tmp_path / "e1")]) == 2
    assert "has no route reader" in capsys.readouterr().err
    assert main([*base, "--agent", "follower", "--route-turns", "4", "--out", str(tmp_path / "e2")]) == 2
    assert "--route-turns is an option of the vpnet agent" in capsys.readouterr().err


def test_eval_mends_salt_and_pepper_pixels_when_asked(world, tmp_path, capsys):
    ckpt = save_checkpoint(tmp_path / "best.pt", {"config": TrainConfig(model=TINY, compass=False).to_dict(),
                                                  "model": VPNet(TINY).state_dict(), "iteration": 0})
    assert load_for_inference(ckpt)[1].model.prompt_repair == TINY.prompt_repair  # as the checkpoint trained
    assert load_for_inference(ckpt, prompt_repair=not TINY.prompt_repair)[1].model.prompt_repair != TINY.prompt_repair
    base = ["eval", "--data", str(world), "--split", "val_unseen", "--batch", "4", "--pictures", "0", "--noise",
            "salt-pepper:0.2"]
    for flag in ("--prompt-repair", "--no-prompt-repair"):
        out = tmp_path / flag
        assert main([*base, "--agent", "vpnet", "--ckpt", str(ckpt), flag, "--out", str(out)]) == 0
        assert flag in (out / "metrics.md").read_text()
    capsys.readouterr()
    assert main([*base, "--agent", "follower", "--prompt-repair", "--out", str(tmp_path / "e")]) == 2
    assert "--prompt-repair is an option of the vpnet agent" in capsys.readouterr().err


def test_an_agent_with_bf16_weights_runs_under_autocast_and_agrees_with_fp32(world):
    env, episodes = make_env(world)
    model = VPNetPolicy(TINY, seed=1).eval()
    scores = {}
    for name, weights in (("fp32", model), ("bf16", VPNetPolicy(TINY, seed=1).to(torch.bfloat16))):
        agent = VPNetAgent(weights)
        observations = env.reset(episodes[:4])
        agent.reset(observations)
        with agent.inference_context():
            scores[name] = agent.context.step(observations, [0, 1, 2, 3]).fused_logits.float()
        assert agent.bf16 == (name == "bf16")
        assert all(action.is_stop or action.viewpoint for action in agent.act(observations))
    finite = torch.isfinite(scores["fp32"])
    assert torch.equal(finite, torch.isfinite(scores["bf16"]))
    assert torch.allclose(scores["bf16"][finite], scores["fp32"][finite], atol=0.1, rtol=0.05)


@dataclass(frozen=True)
class PixelsOnly:
    """A prompt image reduced to what an agent may use: its pixels (its place in the list is its order)."""

    image: np.ndarray


class PixelPrompts:
    """A prompt source whose images carry neither the floor index nor the waypoints they were drawn with."""

    def __init__(self, source: DrawnPrompts):
        self.source = source

    def get(self, episode: Episode, rotation: int = 0) -> list[PixelsOnly]:
        return [PixelsOnly(p.image) for p in self.source.get(episode, rotation)]


class TruthRaises(DiscreteEnv):
    """An environment whose truth cannot be read while the agents run."""

    def _truth(self, *args, **kwargs):
        raise AssertionError("an agent read the environment's truth")

    episode = drawn_prompts = distance_to_goal = teacher_next = pseudo_label = _truth


def floor_changing_episodes(world, count: int) -> list[Episode]:
    """The first `count` shortest paths of 4 to 7 viewpoints that change floor, on the val_unseen scan."""
    scan = load_episodes(world / "R2R_val_unseen.json")[0].scan
    graph, node2pix = GraphStore(world / "connectivity")[scan], MapStore(world / "maps")[scan].node2pix
    episodes = []
    for i in range(len(graph)):
        for j in range(i + 1, len(graph)):
            path = [graph.ids[k] for k in graph.shortest_path(i, j)]
            if 4 <= len(path) <= 7 and len({node2pix[v][2] for v in path}) > 1:
                episodes.append(Episode(len(episodes), scan, path, 0.5 * len(episodes)))
                if len(episodes) == count:
                    return episodes
    raise AssertionError("the world has too few floor-changing paths")


@pytest.mark.parametrize("compass", [True, False])
def test_agents_act_on_what_an_agent_may_use(world, compass):
    """The follower and VPNet give the same trajectories when the prompts are reduced to their pixels in order and
    every truth method of the environment raises (floor changes included)."""
    episodes = floor_changing_episodes(world, 4) + load_episodes(world / "R2R_val_unseen.json")[:4]
    source = DrawnPrompts(MapStore(world / "maps"), "e", TINY.image_size)
    graphs, features = GraphStore(world / "connectivity"), FeatureStore(world / "features.h5")
    agents = {"follower": lambda: make_agent("follower", max_steps=15, mpp=0.05),
              "vpnet": lambda: VPNetAgent(VPNetPolicy(TINY, seed=2))}
    for name, build in agents.items():
        normal = run_agent(DiscreteEnv(graphs, features, source, compass=compass), build(), episodes, batch=3)
        blind = run_agent(TruthRaises(graphs, features, PixelPrompts(source), compass=compass), build(), episodes,
                          batch=3)
        assert blind == normal, name
        assert any(len(p["trajectory"]) > 1 for p in normal), name

