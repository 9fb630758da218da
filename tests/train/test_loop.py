"""Training: a real overfit check, exact resume, config overrides, batches, the `vpnav train` command and a second
policy trained by the same loop."""

from __future__ import annotations

import csv
import json
import math
import os
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn
from torch.nn.utils.rnn import pad_sequence

from vpnav.agents.vpnet_agent import VPNetAgent
from vpnav.bench.infer import SCAN, SyntheticWorld
from vpnav.cli import main
from vpnav.data.episodes import load_episodes, save_episodes
from vpnav.data.prompts import DrawnPrompts
from vpnav.env.continuous import ContinuousEnv
from vpnav.env.discrete import Action, DiscreteEnv
from vpnav.errors import VpnavError
from vpnav.eval.runner import run_agent, score
from vpnav.experiments.synth import SynthConfig, build_synth
from vpnav.models.policy import POLICIES, ROUTE_READING, ParameterGroup, StepScores
from vpnav.models.vpnet import VPNet
from vpnav.models.vpnet_policy import VPNetPolicy
from vpnav.train.checkpoint import load_checkpoint, load_model, save_checkpoint, take_weights
from vpnav.train.config import TrainConfig, apply_overrides, config_differences, preset
from vpnav.train.loop import (
    Batch,
    EpisodeSampler,
    RolloutLoss,
    auxiliary_accuracy,
    draw_batch,
    load_train_data,
    make_env,
    make_optimizer,
    resume_config,
    set_up,
    train,
    validation_episodes,
)

WORLD = dict(seed=3, train_scenes=2, val_unseen_scenes=1, test_scenes=0, aug_out_scenes=1, view_size=16,
             episodes_per_scene={"train": 6, "val_seen": 2, "val_unseen": 6, "test": 0, "aug_in": 8, "aug_out": 4})
TINY_MODEL = ["model.hidden=32", "model.n_heads=2", "model.image_size=32", "model.prompt_layers=1",
              "model.pano_layers=1", "model.graph_layers=1", "model.local_layers=1"]


def tiny_config(*overrides: str) -> TrainConfig:
    return apply_overrides(preset("small"), [*TINY_MODEL, "batch_size=4", "warmup_iters=2", "bc_only_iters=0",
                                             "route_pretrain_iters=0", "aug_in_ratio=0",
                                             "val_episodes=4", "log_every=2", *overrides])



@pytest.fixture(scope="module")
def world(tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "world"
    build_synth(out, SynthConfig(**WORLD), workers=1)
    return out


@pytest.fixture(scope="module")
def four_episodes(world, tmp_path_factory):
    """A dataset whose train and val_unseen splits are the same four episodes (for overfitting)."""
    out = tmp_path_factory.mktemp("train") / "four"
    out.mkdir()
    for name in ("connectivity", "maps", "features.h5"):
        os.symlink(world / name, out / name)
    episodes = load_episodes(world / "R2R_train.json")[:4]
    save_episodes(out / "R2R_train.json", episodes)
    save_episodes(out / "R2R_val_unseen.json", episodes)
    return out


def greedy_sr(model: VPNetPolicy, data_dir, cfg: TrainConfig) -> float:
    data = load_train_data(data_dir, cfg)
    env = DiscreteEnv(data.graphs, data.features, DrawnPrompts(data.maps, "e", cfg.model.image_size),
                      max_steps=cfg.max_steps, compass=cfg.compass)  # as the model trained
    predictions = run_agent(env, VPNetAgent(model), data.val)
    return score(data.val, predictions, data.graphs).averages["SR"]


def test_overfits_a_handful_of_episodes(four_episodes, tmp_path):
    # The navigation network alone: a route reader cannot learn to read 32 px prompts from four episodes.
    cfg = tiny_config("model.dropout=0", "iters=60", "bc_only_iters=20", "lr=3e-3", "warmup_iters=0",
                      "schedule=constant", "prompt_rotation=false", "random_heading=false", "val_every=20",
                      "ckpt_every=60", "model.route_tokens=0", "route_loss_weight=0")
    untrained = VPNetPolicy(replace(cfg.model, view_feature_dim=152), seed=cfg.seed)
    assert greedy_sr(untrained, four_episodes, cfg) < 100
    result = train(cfg, four_episodes, tmp_path / "run", progress=False)
    assert result.history[-1]["loss_bc"] < result.history[0]["loss_bc"] / 3  # the navigation loss
    # 100 on the machines tried; float kernels differ between CPUs, so the bar is three of the four episodes.
    assert greedy_sr(result.model, four_episodes, cfg) >= 75.0
    assert result.best["sr"] >= 75.0


def test_resume_continues_exactly(world, tmp_path):
    # Dropout, both view augmentations and a second pool exercise every random state a checkpoint keeps.
    cfg = tiny_config("iters=6", "ckpt_every=3", "val_every=3", "aug_in_ratio=0.5", "model.dropout=0.2",
                      "model.route_tokens=2", "model.prompt_stem=conv", "route_loss_weight=0.5", "noise_ratio=0.5")
    whole = train(cfg, world, tmp_path / "whole", progress=False)
    first = train(cfg, world, tmp_path / "parts", stop_after=3, progress=False)
    assert first.iteration == 3 and len(first.losses) == 3
    with pytest.raises(VpnavError, match="already holds a run"):
        train(cfg, world, tmp_path / "parts", progress=False)
    second = train(cfg, world, tmp_path / "parts", resume=True, progress=False)
    assert first.losses + second.losses == whole.losses
    for a, b in zip(whole.model.parameters(), second.model.parameters(), strict=True):
        assert torch.equal(a, b)
    timeless = [[{k: v for k, v in row.items() if k != "elapsed_s"} for row in run.history] for run in (whole, second)]
    assert timeless[0] == timeless[1]
    with pytest.raises(VpnavError, match="cannot change lr"):
        resume_config(tmp_path / "parts", ["lr=0.05"])
    assert resume_config(tmp_path / "parts", ["val_every=5"], iters=9).iters == 9


def test_a_run_starts_exactly_from_another_runs_route_pretraining(world, tmp_path, capsys):
    # Two runs that differ only after route pretraining: the second takes over the first's pretrained.pt and
    # ends exactly where training it from iteration 0 ends.
    reader = ("iters=5", "route_pretrain_iters=2", "route_pretrain_batch=4", "model.route_tokens=2",
              "model.prompt_stem=conv", "aug_in_ratio=0.5", "val_every=5", "ckpt_every=5")
    first = train(tiny_config(*reader, "prompt_lr_in_navigation=1"), world, tmp_path / "first", progress=False)
    pretrained = tmp_path / "first" / "pretrained.pt"
    assert pretrained.exists() and len(first.losses) == 5
    other = tiny_config(*reader, "random_heading=false", "prompt_rotation=true", "bc_only_iters=3",
                        "prompt_lr_in_navigation=2")  # the fork's first step at its own rate, not first's
    whole = train(other, world, tmp_path / "whole", progress=False)
    forked = train(other, world, tmp_path / "forked", progress=False, start_from=pretrained)
    assert first.losses[:2] == whole.losses[:2] and forked.losses == whole.losses[2:]
    assert json.loads((tmp_path / "forked" / "origin.json").read_text())["from_pretraining"] == str(pretrained)
    for a, b in zip(whole.model.parameters(), forked.model.parameters(), strict=True):
        assert torch.equal(a, b)
    # The rows up to the fork are first's: their lr (the next iteration's) is first's schedule.
    timeless = [[{k: v for k, v in row.items() if k != "elapsed_s" and (k != "lr" or row["iteration"] > 2)}
                 for row in run.history] for run in (whole, forked)]
    assert timeless[0] == timeless[1]
    # What would change the pretraining, and what is no pretraining's end, are refused.
    with pytest.raises(VpnavError, match="differs in aug_in_ratio"):
        train(tiny_config(*reader, "aug_in_ratio=0"), world, tmp_path / "bad", start_from=pretrained)
    train(tiny_config(*reader, "noise_ratio=0.5"), world, tmp_path / "noisy", progress=False, stop_after=2)
    train(tiny_config(*reader, "noise_ratio=0.5", "random_heading=false"), world, tmp_path / "noisy_north",
          progress=False, stop_after=3, start_from=tmp_path / "noisy" / "pretrained.pt")  # same noise draws
    with pytest.raises(VpnavError, match="not the end of a route pretraining"):
        train(other, world, tmp_path / "bad", start_from=tmp_path / "first" / "last.pt")
    data = str(world)
    assert main(["train", "--data", data, "--out", str(tmp_path / "cli"), "--resume", "--from-pretraining",
                 str(pretrained)]) == 2
    assert "pass one of them" in capsys.readouterr().err


def test_overrides_are_typed_and_checked():
    cfg = apply_overrides(preset("small"), ["lr=3e-4", "batch_size=8", "prompt_rotation=on", "model.hidden=64",
                                            "model.max_floors=none", "prompt_form=d"])
    assert (cfg.lr, cfg.batch_size, cfg.prompt_rotation, cfg.model.hidden, cfg.prompt_form) == (3e-4, 8, True, 64,
                                                                                              "d")
    assert cfg.model.max_floors is None
    assert apply_overrides(cfg, ["model.max_floors=2", "model.route_tokens=0"]).model.max_floors == 2
    with pytest.raises(VpnavError, match="max_floors=None"):  # the route reader reads every floor image
        apply_overrides(cfg, ["model.max_floors=2"])
    assert set(config_differences(preset("small"), cfg)) == {"lr", "batch_size", "prompt_rotation", "prompt_form",
                                                            "model.hidden"}
    with pytest.raises(VpnavError, match="unknown config key 'learning_rate'"):
        apply_overrides(cfg, ["learning_rate=1"])
    with pytest.raises(VpnavError, match="unknown config key 'model.width'"):
        apply_overrides(cfg, ["model.width=1"])
    with pytest.raises(VpnavError, match="batch_size=eight: expected an integer"):
        apply_overrides(cfg, ["batch_size=eight"])
    with pytest.raises(VpnavError, match="amp=maybe: expected true or false"):
        apply_overrides(cfg, ["amp=maybe"])
    with pytest.raises(VpnavError, match="key=value"):
        apply_overrides(cfg, ["lr"])
    with pytest.raises(VpnavError, match="bc_weight"):
        apply_overrides(cfg, ["bc_weight=2"]).validate()
    with pytest.raises(VpnavError, match="unknown training config 'large'"):
        preset("large")
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    paper = preset("paper")
    assert (paper.lr, paper.batch_size, paper.iters, paper.model.hidden) == (1.5e-5, 10, 400_000, 768)


def test_batches_mix_pools_and_augment(world):
    cfg = tiny_config("aug_in_ratio=0.3", "aug_out_ratio=0.2", "batch_size=40", "prompt_rotation=true")
    data = load_train_data(world, cfg)
    sampler = EpisodeSampler(data.pools, {"train": 0.5, "aug_in": 0.3, "aug_out": 0.2}, seed=0)
    batch = draw_batch(sampler, cfg, 0)
    ids = [e.path_id for e in batch.episodes]
    in_pool = {name: {e.path_id for e in pool} for name, pool in data.pools.items()}
    counts = {name: sum(pid in pool for pid in ids) for name, pool in in_pool.items()}
    assert all(count > 0 for count in counts.values()) and sum(counts.values()) == 40
    assert set(batch.rotations) <= {0, 90, 180, 270} and len(set(batch.rotations)) > 1
    originals = {e.path_id: e.heading for pool in data.pools.values() for e in pool}
    assert all(e.heading != originals[e.path_id] for e in batch.episodes)
    # Within an epoch a pool hands out every episode once.
    taken = sampler.state_dict()
    assert taken == counts
    plain = draw_batch(EpisodeSampler(data.pools, {"train": 1.0}, 0), tiny_config("prompt_rotation=false",
                                                                                 "random_heading=false",
                                                                                 "batch_size=12"), 0)
    assert sorted(e.path_id for e in plain.episodes) == sorted(in_pool["train"]) and set(plain.rotations) == {0}
    assert len(set(draw_batch(sampler, replace(cfg, prompt_rotation=False), 1, rotate=True).rotations)) > 1
    halves = [batch.shard(r, 2) for r in range(2)]
    assert isinstance(halves[0], Batch) and len(halves[0].episodes) == 20
    assert not {id(e) for e in halves[0].episodes} & {id(e) for e in halves[1].episodes}


def test_noise_augmentation_draws_a_share_of_each_batch_with_the_eval_noises(world):
    cfg = tiny_config("noise_ratio=0.5", "batch_size=60")
    data = load_train_data(world, cfg)
    batch = draw_batch(EpisodeSampler(data.pools, {"train": 1.0}, 0), cfg, 4)
    noised = [n for n in batch.noises if n is not None]
    assert 15 <= len(noised) <= 45 and {n.noise for n in noised} == set(cfg.noise_choices())
    again = draw_batch(EpisodeSampler(data.pools, {"train": 1.0}, 0), cfg, 4)
    assert again.noises == batch.noises  # the iteration decides
    north = draw_batch(EpisodeSampler(data.pools, {"train": 1.0}, 0), replace(cfg, random_heading=False), 4)
    assert north.noises == batch.noises  # ... not whether headings were drawn
    clean = draw_batch(EpisodeSampler(data.pools, {"train": 1.0}, 0), replace(cfg, noise_ratio=0.0), 4)
    assert clean.episodes == batch.episodes and clean.rotations == batch.rotations and not any(clean.noises)
    env = make_env(data, cfg)
    env.reset(batch.episodes, batch.rotations, batch.noises)
    shown = [env.drawn_prompts(i) for i in range(len(batch.episodes))]
    env.reset(batch.episodes, batch.rotations)
    for i, noise in enumerate(batch.noises):
        plain = env.drawn_prompts(i)
        same = all(np.array_equal(a.image, b.image) for a, b in zip(shown[i], plain, strict=True))
        assert same == (noise is None)
        if noise is not None and noise.noise.drop_first:  # the route reader learns the waypoints as drawn
            assert sum(len(p.points) for p in shown[i]) == sum(len(p.points) for p in plain) - 1
    with pytest.raises(VpnavError, match="bad noise spec"):
        tiny_config("noise_ratio=0.5", "train_noises=salt-pepper:0.2;blur").validate()
    with pytest.raises(VpnavError, match="noise_ratio needs a noise"):
        tiny_config("noise_ratio=0.5", "train_noises=;").validate()


def test_scaled_configs_keep_the_recipe():
    small = preset("small")
    half = small.scaled_to(small.iters // 2)
    assert half.iters == small.iters // 2
    assert half.route_pretrain_iters == round(small.route_pretrain_iters / 2)
    assert half.bc_only_iters == round(small.bc_only_iters / 2)
    assert small.scaled_to(small.iters) == small
    tiny = small.scaled_to(2)
    assert tiny.route_pretrain_iters == 1 and tiny.validate()  # pretraining stays shorter than the run
    assert replace(small, route_pretrain_iters=0).scaled_to(9).route_pretrain_iters == 0


def test_learning_rate_schedules():
    model = VPNetPolicy(apply_overrides(preset("small"), TINY_MODEL).model)

    def rates(**values) -> list[list[float]]:
        """Per parameter group, the factor of every iteration (one rate for all unless told: the preset's prompt
        side doubles in navigation)."""
        cfg = replace(preset("small"), iters=20, warmup_iters=2, lr=1.0, route_pretrain_iters=10,
                      **{"prompt_lr_in_navigation": 1.0, **values})
        optimizer, scheduler = make_optimizer(model, cfg)
        assert sum(len(g["params"]) for g in optimizer.param_groups) == len(list(model.parameters()))
        return [[f(step) for step in range(cfg.iters)] for f in scheduler.lr_lambdas]

    (cosine, cosine_no_decay) = rates(schedule="cosine")
    assert cosine == cosine_no_decay and cosine[:3] == [0.5, 1.0, 1.0] and cosine[-1] < 0.01
    assert all(a >= b for a, b in zip(cosine[2:-1], cosine[3:], strict=True))  # one decay over the whole run
    prompt, _, navigation, _ = rates(schedule="phases")
    groups = make_optimizer(model, replace(preset("small"), schedule="phases"))[0].param_groups
    reader = {id(p) for p in [*model.vit.parameters(), *model.route_reader.parameters()]}
    assert {id(p) for g in groups[:2] for p in g["params"]} == reader | {id(model.floor_order.weight)}
    assert prompt == cosine  # the prompt encoder and route reader: as cosine
    assert navigation[:10] == [0.0] * 10 and navigation[10:13] == [0.5, 1.0, 1.0] and navigation[-1] < 0.05
    assert rates(schedule="constant")[0][5:] == [1.0] * 15
    scaled = make_optimizer(model, replace(preset("small"), schedule="cosine", prompt_lr_scale=0.1))[0]
    assert [g["initial_lr"] for g in scaled.param_groups] == pytest.approx([3e-4, 3e-4, 3e-3, 3e-3])
    assert {id(p) for g in scaled.param_groups[:2] for p in g["params"]} == {id(p) for g in groups[:2]
                                                                             for p in g["params"]}
    held, _, navigating, _ = rates(schedule="phases", prompt_lr_in_navigation=0.25)
    assert held[:10] == prompt[:10] and held[10:] == pytest.approx([0.25 * f for f in prompt[10:]])
    assert navigating == navigation  # the navigation layers keep their schedule
    frozen = rates(schedule="cosine", prompt_lr_in_navigation=0.0)[0]
    assert frozen[:10] == cosine[:10] and frozen[10:] == [0.0] * 10


def test_a_zero_prompt_lr_scale_freezes_the_prompt_encoder(world, tmp_path):
    cfg = tiny_config("iters=2", "prompt_lr_scale=0", "model.route_tokens=0", "route_loss_weight=0")
    start = VPNetPolicy(replace(cfg.model, view_feature_dim=152), seed=cfg.seed)
    trained = train(cfg, world, tmp_path / "run", progress=False).model
    assert all(torch.equal(a, b) for a, b in zip(start.vit.parameters(), trained.vit.parameters(), strict=True))
    assert not torch.equal(start.graph_encoder.state_dict()[next(iter(start.graph_encoder.state_dict()))],
                           trained.graph_encoder.state_dict()[next(iter(start.graph_encoder.state_dict()))])


def test_train_command_writes_the_run_folder(world, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--data", str(world), "--out", str(run), "--iters", "2"]
    for item in [*TINY_MODEL, "batch_size=2", "val_every=2", "val_episodes=2", "log_every=1", "route_pretrain_iters=1",
                 "aug_in_ratio=0"]:
        args += ["--set", item]
    assert main(args) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["iterations"] == 2
    for name in ("config.json", "log.csv", "curves.png", "last.pt", "best.pt"):
        assert (run / name).is_file()
    saved = json.loads((run / "config.json").read_text())
    assert saved["model"]["hidden"] == 32 and saved["model"]["view_feature_dim"] == 152
    with open(run / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["iteration"] for r in rows] == ["1", "2"] and rows[1]["val_sr"] != "" and rows[0]["val_sr"] == ""
    assert np.isfinite(float(rows[1]["loss"]))
    assert main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    stale = [run / ".last.pt.k3j4h5g6.tmp.pt", run / ".log.csv.a1b2c3d4.tmp.csv"]  # of a killed session
    for path in stale:
        path.write_bytes(b"half a file")
    assert main(["train", "--data", str(world), "--out", str(run), "--resume", "--iters", "3"]) == 0
    assert not any(path.exists() for path in stale)
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["iterations"] == 3
    assert main(["train", "--data", str(world), "--out", str(run), "--resume", "--set", "lr=1"]) == 2
    assert "cannot change lr" in capsys.readouterr().err
    assert main(["train", "--data", str(world), "--out", str(tmp_path / "x"), "--set", "model.wide=1"]) == 2
    assert "unknown config key 'model.wide'" in capsys.readouterr().err


def test_route_loss_weight_needs_a_route_reader():
    with pytest.raises(VpnavError, match="route_loss_weight"):
        apply_overrides(preset("small"), ["model.route_tokens=0", "route_loss_weight=1"]).validate()


def test_the_prompt_encoder_starts_from_local_vit_weights(world, tmp_path):
    transformers = pytest.importorskip("transformers")
    hf_cfg = transformers.ViTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=128,
                                    image_size=32, patch_size=16, hidden_act="gelu", layer_norm_eps=1e-6)
    torch.manual_seed(1)
    transformers.ViTModel(hf_cfg, add_pooling_layer=False).save_pretrained(tmp_path / "vit")
    hf_state = transformers.ViTModel.from_pretrained(str(tmp_path / "vit"), add_pooling_layer=False).state_dict()
    cfg = tiny_config(f"prompt_weights={tmp_path / 'vit'}", "model.mlp_ratio=4", "model.prompt_stem=patch",
                      "model.route_tokens=0", "route_loss_weight=0")
    model = train(cfg, world, tmp_path / "run", stop_after=0, progress=False).model
    assert torch.equal(model.vit.pos_embed.detach(), hf_state["embeddings.position_embeddings"])
    with pytest.raises(VpnavError, match="no ViT checkpoint"):
        train(tiny_config(f"prompt_weights={tmp_path / 'none'}"), world, tmp_path / "run2", stop_after=0,
              progress=False)


def test_route_pretraining_trains_only_the_prompt_reader_first(world, tmp_path):
    cfg = tiny_config("model.route_tokens=3", "model.prompt_stem=conv", "route_pretrain_iters=2",
                      "route_pretrain_batch=6", "iters=4", "val_every=2", "warmup_iters=0")
    start = VPNet(replace(cfg.model, view_feature_dim=152), seed=cfg.seed).state_dict()
    pretrained = train(cfg, world, tmp_path / "run", stop_after=2, progress=False)
    moved = {name for name, value in pretrained.model.state_dict().items() if not torch.equal(value, start[name])}
    assert moved and all(name.startswith(("vit.", "floor_order", "route_")) for name in moved), moved
    assert {name.split(".")[0] for name in moved} >= {"vit", "route_reader"}
    result = train(cfg, world, tmp_path / "run", resume=True, progress=False)
    rows = {row["iteration"]: row for row in result.history}
    assert rows[2]["loss_bc"] is None and rows[2]["loss_route"] > 0 and rows[2]["val_sr"] is None
    # route reading, validated: the logged accuracy is the model's at iteration 2 on the validation episodes
    data = load_train_data(world, cfg)
    reread = auxiliary_accuracy(pretrained.model, data, validation_episodes(data.val, cfg.val_episodes, cfg.seed),
                                cfg, torch.device("cpu"))[ROUTE_READING]
    assert rows[2]["val_route"] == round(reread, 2) and rows[4]["val_route"] is not None
    assert rows[4]["loss_bc"] > 0 and rows[4]["val_sr"] is not None
    with pytest.raises(VpnavError, match="route_pretrain_iters needs a route reader"):
        tiny_config("model.route_tokens=0", "route_loss_weight=0", "route_pretrain_iters=2").validate()


class CandidateContext:
    """The toy policy's memory of its episodes: each one's candidates at its last step (action k >= 1 moves to
    candidate k - 1, 0 stops)."""

    def __init__(self, episodes: int):
        self.candidates: list[tuple[str, ...]] = [()] * episodes

    def logit_index(self, i: int, viewpoint: str | None) -> int | None:
        if viewpoint is None:
            return 0
        ids = self.candidates[i]
        return 1 + ids.index(viewpoint) if viewpoint in ids else None  # a pseudo label it cannot reach in one move

    def action(self, i: int, index: int) -> Action:
        return Action.stop() if index == 0 else Action.move(self.candidates[i][index - 1])


class CandidateMLP(nn.Module):
    """A second policy (model.kind "toy"): an MLP scores each candidate by the view it is seen in, a learned bias
    scores stopping. Nothing of VPNet: it only implements vpnav.models.policy.NavigationPolicy."""

    def __init__(self, cfg, seed: int = 0, pretrained: str | None = None):
        super().__init__()
        if pretrained:
            raise VpnavError("the toy policy has no pretrained part")
        self.cfg = cfg
        with torch.random.fork_rng():
            torch.manual_seed(seed)
            self.score = nn.Sequential(nn.Linear(cfg.view_feature_dim, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, 1))
        self.stop = nn.Parameter(torch.zeros(1))

    auxiliary_tasks = ()

    def start(self, observations, copies=1, supervision=None) -> CandidateContext:
        return CandidateContext(len(observations))

    def step(self, context: CandidateContext, observations, active) -> StepScores:
        rows = []
        for i in active:
            obs = observations[i]
            context.candidates[i] = tuple(obs.candidate_ids)
            views = torch.from_numpy(obs.view_features[obs.candidate_views])  # (K, F), a copy
            rows.append(torch.cat([self.stop, self.score(views).squeeze(-1)]))
        return StepScores(pad_sequence(rows, batch_first=True, padding_value=-math.inf))

    def auxiliary_supervision(self, prompts, jitter, generator):
        return None

    def auxiliary_losses(self, context, supervision):
        return {}

    def pretraining_losses(self, prompts, supervision):
        return {}

    def auxiliary_accuracy(self, prompts, context=None):
        return {}

    def parameter_groups(self) -> list[ParameterGroup]:
        return [ParameterGroup("all", list(self.parameters()), learns_in_pretraining=False)]


def test_a_second_policy_trains_with_vpnav_train(world, tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(POLICIES, "toy", f"{__name__}:CandidateMLP")
    run = tmp_path / "toy"
    toy = ["model.kind=toy", "route_loss_weight=0", "route_pretrain_iters=0", "bc_only_iters=2", "batch_size=2",
           "val_every=2", "val_episodes=2", "log_every=1", "aug_in_ratio=0", "warmup_iters=0", "lr=0.01"]
    args = ["train", "--data", str(world), "--out", str(run), "--iters", "4"]
    assert main([*args, *(item for setting in toy for item in ("--set", setting))]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["iterations"] == 4
    with open(run / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [r["iteration"] for r in rows] == ["1", "2", "3", "4"]
    assert all(float(r["loss_bc"]) > 0 and r["loss_route"] == "" and r["val_route"] == "" for r in rows)
    assert rows[0]["loss_dag"] == "" and float(rows[3]["loss_dag"]) > 0 and rows[3]["train_sr"] != ""  # DAgger
    assert rows[1]["val_sr"] != "" and rows[3]["val_spl"] != "" and rows[2]["val_sr"] == ""  # the greedy toy
    trained = load_model(run / "last.pt")
    assert type(trained) is CandidateMLP and trained.cfg.kind == "toy"
    start = CandidateMLP(trained.cfg, seed=0)
    assert not torch.equal(trained.score[0].weight, start.score[0].weight)  # it learned
    assert main(["train", "--data", str(world), "--out", str(run), "--resume", "--iters", "5"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["iterations"] == 5
    # What only a policy that reads the drawn route can train is refused up front, in one line.
    code = main([*args[:4], str(tmp_path / "reader"), "--iters", "2",
                 *(item for setting in ["model.kind=toy", "route_pretrain_iters=0"] for item in ("--set", setting))])
    assert code == 2 and "the toy policy does not read the drawn route" in capsys.readouterr().err


def test_route_pretraining_needs_a_prompt_source():
    world = SyntheticWorld(feature_dim=8, image_size=32)
    policy = CandidateMLP(SimpleNamespace(view_feature_dim=8, hidden=4))
    loss = RolloutLoss(policy, DiscreteEnv({SCAN: world.graph}, world))  # view features, no prompt source
    with pytest.raises(VpnavError, match="prompt source"):
        loss(Batch.clean(world.episodes(2, 3)), 1.0, torch.Generator(), prompts_only=True)


def test_ce_training_runs_on_the_topological_map_and_resumes_exactly(world, tmp_path, capsys):
    # BC then BC + DAgger over the geometric waypoints' maps, teleporting; validation walks.
    cfg = tiny_config("setting=ce", "iters=4", "ckpt_every=2", "val_every=2", "bc_only_iters=2", "val_episodes=3",
                      "model.dropout=0.2", "model.view_feature_dim=152", "model.local_branch=false")
    whole = train(cfg, world, tmp_path / "whole", progress=False)
    assert whole.history[-1]["val_sr"] is not None and np.isfinite(whole.losses).all()
    assert whole.history[-1]["loss_dag"] is not None  # DAgger ran (after the two BC iterations)
    first = train(cfg, world, tmp_path / "parts", stop_after=2, progress=False)
    second = train(cfg, world, tmp_path / "parts", resume=True, progress=False)
    assert first.losses + second.losses == whole.losses
    for a, b in zip(whole.model.parameters(), second.model.parameters(), strict=True):
        assert torch.equal(a, b)
    # The run evaluates in the continuous setting; a discrete evaluation of it is refused.
    ckpt = tmp_path / "whole" / "best.pt"
    assert main(["eval", "--setting", "ce", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet",
                 "--ckpt", str(ckpt), "--out", str(tmp_path / "eval"), "--pictures", "1"]) == 0
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["episodes"] == 6 and 0 <= metrics["SR"] <= 100
    assert main(["eval", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet", "--ckpt", str(ckpt),
                 "--out", str(tmp_path / "eval_discrete")]) == 2
    assert "trained in the continuous setting" in capsys.readouterr().err


def test_a_ce_policy_sees_the_view_size_it_trained_on_wherever_it_runs(world, tmp_path, capsys, monkeypatch):
    sizes: list[int] = []
    panoramas = ContinuousEnv.panoramas

    def spy(env: ContinuousEnv, *args):
        sizes.append(env.view_size)
        return panoramas(env, *args)

    monkeypatch.setattr(ContinuousEnv, "panoramas", spy)
    cfg = tiny_config("setting=ce", "iters=2", "bc_only_iters=1", "val_episodes=2", "model.view_feature_dim=152",
                      "model.local_branch=false", "view_size=16")
    train(cfg, world, tmp_path / "run", progress=False)  # rollouts and their validation
    assert sizes and set(sizes) == {16}
    ckpt = tmp_path / "run" / "best.pt"
    for extra, size in (([], 16), (["--view-size", "24"], 24)):  # the checkpoint's size, unless told another
        sizes.clear()
        assert main(["eval", "--setting", "ce", "--data", str(world), "--split", "val_unseen", "--agent", "vpnet",
                     "--ckpt", str(ckpt), "--out", str(tmp_path / f"eval{size}"), "--pictures", "0", *extra]) == 0
        assert set(sizes) == {size}
        assert f"view size {size}" in (tmp_path / f"eval{size}" / "metrics.md").read_text()
    capsys.readouterr()
    assert main(["train", "--setting", "ce", "--data", str(world), "--out", str(tmp_path / "bad"),
                 "--set", "view_size=4"]) == 2
    assert "view_size must be at least 8 pixels" in capsys.readouterr().err


def test_a_ce_run_starts_from_the_weights_of_a_discrete_vpnet(world, tmp_path, capsys):
    train(tiny_config("iters=2"), world, tmp_path / "discrete", progress=False)
    ckpt = tmp_path / "discrete" / "last.pt"
    ce = tiny_config("setting=ce", "iters=1", "model.view_feature_dim=152", "model.local_branch=false",
                     f"init_weights={ckpt}")
    own = set_up(ce, world, tmp_path / "ce").state.policy.state_dict()
    saved = load_checkpoint(ckpt)["model"]
    assert all(torch.equal(tensor, saved[name]) for name, tensor in own.items())
    assert any(name.startswith("local_encoder.") for name in saved)  # the discrete local branch is left out
    assert not any(name.startswith("local_encoder.") for name in own)
    with pytest.raises(VpnavError, match="of another size"):
        set_up(replace(ce, model=replace(ce.model, hidden=48)), world, tmp_path / "wider")
    other = load_checkpoint(ckpt)
    other["config"] = replace(other["config"], model=replace(other["config"].model, kind="another")).to_dict()
    save_checkpoint(tmp_path / "another.pt", other)
    with pytest.raises(VpnavError, match="holds a another policy, not a vpnet"):
        take_weights(VPNet(ce.model), tmp_path / "another.pt")
    args = ["train", "--setting", "ce", "--data", str(world), "--out", str(tmp_path / "cli"), "--init-from"]
    assert main([*args, str(tmp_path / "missing.pt")]) == 2
    assert "--init-from: no such checkpoint" in capsys.readouterr().err
    assert main([*args, str(ckpt), "--from-pretraining", str(ckpt)]) == 2
    assert "not with --resume or --from-pretraining" in capsys.readouterr().err


def test_ce_training_refuses_a_world_without_continuous_files(tmp_path):
    (tmp_path / "maps").mkdir()
    with pytest.raises(VpnavError, match="scenes is missing"):
        train(tiny_config("setting=ce"), tmp_path, tmp_path / "run", progress=False)
