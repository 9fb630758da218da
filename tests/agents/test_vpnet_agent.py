"""The VPNet agent: the known graph it keeps, its model inputs, greedy actions and `vpnav eval --agent vpnet`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from scipy.sparse.csgraph import shortest_path

from vpnav.agents.base import make_agent
from vpnav.agents.baselines import RandomAgent
from vpnav.agents.vpnet_agent import STOP, GraphMemory, Navigator, VPNetAgent, prompt_tensors
from vpnav.cli import main
from vpnav.data.episodes import load_episodes
from vpnav.data.features import FeatureStore
from vpnav.data.maps import MapStore
from vpnav.data.prompts import DrawnPrompts, PromptImage
from vpnav.env.discrete import DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.experiments.synth import SynthConfig, build_synth
from vpnav.models.vpnet import VPNet, VPNetConfig
from vpnav.train.checkpoint import save_checkpoint
from vpnav.train.config import TrainConfig
from vpnav.world.graph import GraphStore

WORLD = dict(seed=5, train_scenes=1, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=0, view_size=16,
             episodes_per_scene={"train": 2, "val_seen": 2, "val_unseen": 6, "test": 0, "aug_in": 0, "aug_out": 0})
TINY = VPNetConfig.preset("small", hidden=32, n_heads=2, dropout=0.0, image_size=32, prompt_layers=1, pano_layers=1,
                          graph_layers=1, local_layers=1, view_feature_dim=152)



@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("vpnet_agent") / "world"
    build_synth(out, SynthConfig(**WORLD), workers=1)
    return out


def make_env(world, size: int = 32, **options) -> tuple[DiscreteEnv, list]:
    graphs = GraphStore(world / "connectivity")
    env = DiscreteEnv(graphs, FeatureStore(world / "features.h5"), DrawnPrompts(MapStore(world / "maps"), "e", size),
                      **options)
    return env, load_episodes(world / "R2R_val_unseen.json")


def test_graph_memory_matches_the_environments_known_graph(world):
    env, episodes = make_env(world, max_steps=8)
    observations = env.reset(episodes)
    memories = [GraphMemory(hidden=4) for _ in episodes]
    walker = RandomAgent(seed=0, min_moves=8, max_moves=8)
    walker.reset(observations)
    while True:
        for memory, obs in zip(memories, observations, strict=True):
            if memory.current < 0 or memory.ids[memory.current] != obs.viewpoint:  # arrived somewhere new
                rows = memory.observe(obs)
                assert [memory.ids[r] for r in rows] == list(obs.candidate_ids)
        if all(obs.done for obs in observations):
            break
        observations, _, _ = env.step(walker.act(observations))
    for i, memory in enumerate(memories):
        graph = env.tables(episodes[i].scan).graph
        assert set(memory.ids) == set(env.seen(i))
        visited = [memory.ids[r] for r in np.flatnonzero(memory.step_ids)]
        assert set(visited) == set(env.visited(i))
        # Known edges: those with a visited end; their all-pairs shortest paths, computed independently.
        index = np.array([graph.index[v] for v in memory.ids])
        lengths = graph.edge_lengths[np.ix_(index, index)]
        known = graph.edge_mask[np.ix_(index, index)] & (memory.step_ids[:, None] > 0 | (memory.step_ids[None, :] > 0))
        expected = shortest_path(np.where(known, lengths, 0.0), directed=False)
        np.testing.assert_allclose(memory.dist, expected, rtol=1e-9, atol=1e-9)
        assert sorted(memory.step_ids[memory.step_ids > 0].tolist()) == list(range(1, len(visited) + 1))
        assert memory.viewpoint(STOP) is None and memory.viewpoint(memory.logit_index(memory.ids[-1])) == memory.ids[-1]


def test_prompt_tensors_pad_floors_and_resize():
    prompts = [[PromptImage(np.full((64, 64, 3), 200, np.uint8), 0)],
               [PromptImage(np.zeros((32, 32, 3), np.uint8), 0), PromptImage(np.full((32, 32, 3), 9, np.uint8), 1)]]
    images, mask = prompt_tensors(prompts, 32)
    assert images.shape == (2, 2, 3, 32, 32) and images.dtype == torch.uint8
    assert mask.tolist() == [[True, False], [True, True]]
    assert int(images[0, 0].min()) == 200 and int(images[1, 1].max()) == 9
    with pytest.raises(VpnavError, match="no prompt images"):
        prompt_tensors([[]], 32)


def test_navigator_scores_only_what_the_agent_may_choose(world):
    env, episodes = make_env(world, size=64)  # prompts of another size are resized to the model's
    model = VPNet(TINY).eval()
    navigator = Navigator(model)
    observations = env.reset(episodes[:3])
    with torch.no_grad():
        navigator.start(observations)
        out = navigator.step(observations, [0, 2])
    assert out.fused_logits.shape[0] == 2
    for row, i in enumerate([0, 2]):
        memory = navigator.memories[i]
        logits = out.fused_logits[row]
        allowed = torch.isfinite(logits).nonzero().squeeze(1).tolist()
        # Stop and every candidate of the start; the start itself (visited) and padding are masked.
        assert allowed == [STOP] + [memory.logit_index(c) for c in observations[i].candidate_ids]
        assert navigator.action(i, STOP).is_stop
        assert navigator.action(i, allowed[1]).viewpoint == observations[i].candidate_ids[0]
    assert len(navigator.memories[1]) == 0  # not stepped


def test_agent_refuses_other_feature_dimensions(world):
    env, episodes = make_env(world)
    agent = VPNetAgent(VPNet(VPNetConfig.preset("small", **{**TINY.__dict__, "view_feature_dim": 16})))
    with pytest.raises(VpnavError, match="expects 16-D view features but the environment gives 152-D"):
        agent.reset(env.reset(episodes[:2]))


def test_eval_command_runs_the_vpnet_agent(world, tmp_path, capsys):
    cfg = TrainConfig(model=TINY, compass=False)  # trained without the compass, as make_env's environment runs
    ckpt = save_checkpoint(tmp_path / "best.pt", {"config": cfg.to_dict(), "model": VPNet(TINY).state_dict(),
                                                  "iteration": 0})
    out = tmp_path / "eval"
    code = main(["eval", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet", "--ckpt", str(ckpt),
                 "--out", str(out), "--batch", "4", "--pictures", "1"])
    assert code == 0
    averages = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert averages["episodes"] == 6 and 0 <= averages["SR"] <= 100
    predictions = json.loads((out / "preds.json").read_text())
    assert len(predictions) == 6 and all(len(p["trajectory"]) <= 1 + 15 * 30 for p in predictions)
    assert (out / "metrics.md").is_file()
    # The same agent twice gives the same trajectories (greedy decoding), with prompts drawn at the size the
    # checkpoint was trained at (eval's default for vpnet).
    env, episodes = make_env(world, size=TINY.image_size)
    agent = make_agent("vpnet", env, seed=3, ckpt=ckpt)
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


@pytest.mark.parametrize("compass", [True, False])
def test_with_the_compass_the_inputs_are_allocentric(world, compass):
    """Turning the agent in place by whole view steps changes nothing the model sees when it has the compass
    (angles relative to the maps' up), and changes its egocentric inputs without it."""
    from dataclasses import replace

    env, episodes = make_env(world, compass=compass)
    model = VPNet(TINY).eval()
    turned = [replace(episodes[0], heading=0.0), replace(episodes[0], heading=np.pi / 2)]
    navigator = Navigator(model)
    observations = env.reset(turned)
    with torch.no_grad():
        navigator.start(observations)
        logits = navigator.step(observations, [0, 1]).fused_logits
    if compass:
        torch.testing.assert_close(logits[0], logits[1], rtol=1e-4, atol=1e-4)
    else:
        assert not torch.allclose(logits[0], logits[1], atol=1e-3)


def test_an_agent_with_bf16_weights_runs_under_autocast_and_agrees_with_fp32(world):
    env, episodes = make_env(world)
    model = VPNet(TINY, seed=1).eval()
    scores = {}
    for name, weights in (("fp32", model), ("bf16", VPNet(TINY, seed=1).to(torch.bfloat16))):
        agent = VPNetAgent(weights)
        observations = env.reset(episodes[:4])
        agent.reset(observations)
        with agent.inference_context():
            scores[name] = agent.navigator.step(observations, [0, 1, 2, 3]).fused_logits.float()
        assert agent.bf16 == (name == "bf16")
        assert all(action.is_stop or action.viewpoint for action in agent.act(observations))
    finite = torch.isfinite(scores["fp32"])
    assert torch.equal(finite, torch.isfinite(scores["bf16"]))
    assert torch.allclose(scores["bf16"][finite], scores["fp32"][finite], atol=0.1, rtol=0.05)
