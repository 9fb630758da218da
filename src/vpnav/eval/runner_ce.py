"""The continuous-setting evaluation runner: an agent over an R2R-CE split in the continuous simulator, scored
with the VLN-CE metrics, written to a folder.

Inputs follow the VPN-Synth layout of DIR (scenes/, occupancy/, maps/, R2R-CE_{split}.json.gz,
{split}_gt.json.gz, optionally prompts/ce_{form}_{size}/{split} from `vpnav prompts build --continuous`), the
episode and ground-truth files overridable on their own. Outputs in OUT as the discrete runner's, with the
predictions in VLN-CE's trajectory format (preds.json, Habitat frame) and trajectory pictures of metric paths.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vpnav.agents.base import ContinuousAgent, HighLevelAgent, agent_factory, make_continuous_agent
from vpnav.agents.vpnet_agent import TopologicalAgent
from vpnav.data.episodes import STOP, ContinuousEpisode, GroundTruth, load_continuous_episodes, load_ground_truth
from vpnav.data.features import world_encoder
from vpnav.data.maps import MapStore
from vpnav.data.prompts import (
    DEFAULT_FORM,
    DEFAULT_SIZE,
    DrawnPrompts,
    Noise,
    PrecomputedPrompts,
    parse_noise,
    prompt_dir,
)
from vpnav.env.continuous import DEFAULT_MAX_STEPS, DEFAULT_VIEW_SIZE, ContinuousEnv, SceneWorld
from vpnav.errors import VpnavError
from vpnav.eval.metrics_ce import (
    CE_METRICS,
    COLLISIONS,
    FLOOR_CHANGE,
    ContinuousPrediction,
    ContinuousPredictions,
    averages_by_floors,
    occupancy_geodesics,
    save_ce_predictions,
    score_ce_predictions,
)
from vpnav.eval.report import write_metric_trajectory_picture, write_metrics_markdown
from vpnav.eval.runner import PICTURES_DIR, NoisyPrompts, options_summary, picture_sample, prompt_scale, split_label
from vpnav.fileio import check_output_path, remove_path, replace_dir, safe_name, staging_dir, write_json


@dataclass
class ContinuousEvalConfig:
    """Where the data is and how to run; paths left None come from `data` (DIR)."""

    agent: str
    out: Path
    data: Path
    split: str | None = None
    episodes: Path | None = None
    gt: Path | None = None
    compass: bool = False
    noise: str | None = None
    form: str = DEFAULT_FORM
    size: int = DEFAULT_SIZE
    batch: int = 16
    seed: int = 0
    pictures: int = 8
    max_steps: int = DEFAULT_MAX_STEPS
    view_size: int = DEFAULT_VIEW_SIZE
    agent_options: dict = field(default_factory=dict)
    command: str = ""


@dataclass
class ContinuousEvalData:
    world: SceneWorld
    episodes: list[ContinuousEpisode]
    ground_truth: dict[str, GroundTruth]
    maps: MapStore
    prompts: DrawnPrompts | PrecomputedPrompts | NoisyPrompts


def load_continuous_eval_data(cfg: ContinuousEvalConfig) -> ContinuousEvalData:
    """Scenes, episodes, ground truth, maps and prompts of the evaluation; a VpnavError naming what is missing."""
    data = Path(cfg.data)
    if not data.is_dir():
        raise VpnavError(f"data folder not found: {data}")
    if cfg.episodes is None and cfg.split is None:
        raise VpnavError("no episodes: pass --split S (with --data DIR) or --episodes FILE")
    episodes_path = Path(cfg.episodes) if cfg.episodes else data / f"R2R-CE_{cfg.split}.json.gz"
    if cfg.episodes is None and not episodes_path.is_file():
        raise VpnavError(f"unknown split {cfg.split!r}: no {episodes_path} (built by `vpnav synth build`)")
    episodes = load_continuous_episodes(episodes_path)
    if not episodes:
        raise VpnavError(f"episode file {episodes_path} holds no episodes")
    gt_path = Path(cfg.gt) if cfg.gt else data / f"{cfg.split}_gt.json.gz"
    if cfg.gt is None and cfg.split is None:
        raise VpnavError("no ground truth: pass --gt FILE with --episodes")
    ground_truth = load_ground_truth(gt_path)
    maps = MapStore(data / "maps")
    missing = sorted({e.scan for e in episodes} - set(maps.scans()))
    if missing:
        raise VpnavError(f"maps {maps.root} have no entry for scan(s) {', '.join(missing[:5])}")
    noise = parse_noise(cfg.noise)
    source: DrawnPrompts | PrecomputedPrompts = DrawnPrompts(maps, cfg.form, cfg.size)
    built = prompt_dir(data, cfg.split or "", cfg.form, cfg.size, continuous=True)
    if cfg.split is not None and cfg.episodes is None and not noise.redraws and built.is_dir():
        source = PrecomputedPrompts(built)
    prompts = NoisyPrompts(source, noise, cfg.seed) if noise != Noise() else source
    return ContinuousEvalData(SceneWorld(data), episodes, ground_truth, maps, prompts)


def run_continuous_agent(env: ContinuousEnv, agent: ContinuousAgent | HighLevelAgent,
                         episodes: Sequence[ContinuousEpisode], batch: int = 16,
                         desc: str = "episodes") -> list[ContinuousPrediction]:
    """Run `agent` over `episodes`, `batch` at a time, to the end of each; one prediction per episode. An agent of
    the topological map steps in its high-level environment around `env`, which records the low-level run."""
    runs: list[ContinuousPrediction] = []
    stepped: Any = agent.high_level_env(env) if isinstance(agent, HighLevelAgent) else env
    with tqdm(total=len(episodes), desc=desc, unit="ep", disable=None) as bar:
        for start in range(0, len(episodes), batch):
            chunk = episodes[start:start + batch]
            observations = stepped.reset(chunk)
            agent.reset(observations)
            while not all(obs.done for obs in observations):
                observations, _, _ = stepped.step(agent.act(observations))
            runs.extend(prediction_of(env, i) for i in range(len(chunk)))
            bar.update(len(chunk))
    return runs


def prediction_of(env: ContinuousEnv, i: int) -> ContinuousPrediction:
    """Agent i's run: its positions (the start, then one per action), headings and collision flags."""
    actions = env.actions(i)
    return ContinuousPrediction(str(env.episode(i).episode_id), env.trajectory(i), env.headings(i),
                                bool(actions) and actions[-1] == STOP, np.concatenate([[False], env.collisions(i)]))


def evaluate_continuous(cfg: ContinuousEvalConfig) -> dict[str, float]:
    """Run, score and write everything of one continuous evaluation to cfg.out; returns the averaged metrics."""
    out = check_output_path(cfg.out, folder=True, what="output folder")
    agent_factory(cfg.agent, "ce")  # an unknown agent fails before any data is read
    data = load_continuous_eval_data(cfg)
    env = ContinuousEnv(data.world, data.prompts, compass=cfg.compass, max_steps=cfg.max_steps,
                        view_size=cfg.view_size)
    agent = make_continuous_agent(cfg.agent, seed=cfg.seed, max_steps=cfg.max_steps, form=cfg.form,
                                  teacher=env.teacher_action, **prompt_scale(data.maps, data.episodes),
                                  **cfg.agent_options)
    env.observe = getattr(agent, "observes", True)  # the baselines look at nothing: no panoramas to render
    if isinstance(agent, TopologicalAgent):  # VPNet-CE reads the views' features, made as the world's were
        env.encoder = world_encoder(cfg.data)
    runs = run_continuous_agent(env, agent, data.episodes, cfg.batch, desc=f"{cfg.agent} on {cfg.split or 'episodes'}")
    predictions = ContinuousPredictions(runs, {}, [run.episode_id for run in runs])
    scores = score_ce_predictions(data.episodes, data.ground_truth, predictions, occupancy_geodesics(cfg.data))
    with staging_dir(out / PICTURES_DIR) as pictures:
        drawn = write_pictures(pictures, data, runs, cfg.pictures, cfg.seed)
        save_ce_predictions(out / "preds.json", runs)
        write_json(out / "metrics_per_episode.json", scores.per_episode, indent=1)
        write_metrics_markdown(out / "metrics.md", scores.averages, title=_title(cfg), command=cfg.command,
                               options=_options(cfg), keys=CE_METRICS + (COLLISIONS,),
                               notes=floors_note(data.episodes, scores.per_episode))
        if drawn:
            replace_dir(pictures, out / PICTURES_DIR)
        else:
            remove_path(out / PICTURES_DIR)
    return scores.averages


def write_pictures(directory: Path, data: ContinuousEvalData, runs: Sequence[ContinuousPrediction], count: int,
                   seed: int) -> list[Path]:
    """Trajectory pictures of the episodes `picture_sample` picks."""
    paths = []
    for k in tqdm(picture_sample(len(data.episodes), count, seed), desc="pictures", unit="pic", disable=None):
        episode, run = data.episodes[k], runs[k]
        path = directory / f"{safe_name(episode.episode_id, 'episode_id')}.png"
        write_metric_trajectory_picture(path, data.maps[episode.scan], episode.reference_path, run.positions,
                                        title=f"episode {episode.episode_id} (scan {episode.scan})")
        paths.append(path)
    return paths


def floors_note(episodes: Sequence[ContinuousEpisode], per_episode: Sequence[dict[str, Any]]) -> list[str]:
    """metrics.md's line on the routes that cross floors against those on one floor (none when no route does)."""
    groups = averages_by_floors(episodes, per_episode)
    if "across floors" not in groups:
        return []
    parts = [f"{name}: {int(g['episodes'])} episodes, SR {g['SR']:.2f}, SPL {g['SPL']:.2f}"
             for name, g in groups.items()]
    return [f"By floors (a route crosses floors when its reference path rises or falls more than {FLOOR_CHANGE:g} m): "
            + "; ".join(parts) + "."]


def _title(cfg: ContinuousEvalConfig) -> str:
    return f"Continuous evaluation (VPN-CE): agent {cfg.agent} on {split_label(cfg.split, cfg.episodes)}"


def _options(cfg: ContinuousEvalConfig) -> dict[str, str]:
    return {**options_summary(cfg.compass, cfg.noise, cfg.form, cfg.size, cfg.max_steps, cfg.seed, cfg.data),
            "view size": str(cfg.view_size)}
