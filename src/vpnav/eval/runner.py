"""The evaluation runner: an agent over a split in batches, scored with the R2R metrics, written to a folder.

Inputs follow the VPN-Synth layout of DIR (connectivity/, maps/, features.h5, R2R_{split}.json,
optionally prompts/{form}_{size}/{split} built by `vpnav prompts build`), each overridable on its own: the
real-data benchmark uses the MP3D graphs, the R2R episodes and schematic maps, with no view features.

Outputs in OUT: preds.json (R2R submission format), metrics_per_episode.json, metrics.md (averages and the
command line) and trajectories/{path_id}.png for a sample of episodes. An earlier evaluation's outputs in OUT
are replaced, its trajectories/ folder as a whole (no stale pictures stay); other files in OUT are left alone.
The pictures are drawn first, so a failure leaves OUT as it was.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeGuard

import numpy as np
from tqdm import tqdm

from vpnav.agents.base import Agent, agent_factory, make_agent
from vpnav.agents.vpnet_agent import VPNetAgent
from vpnav.data.episodes import ContinuousEpisode, Episode, load_episodes, validate_episodes
from vpnav.data.maps import MapStore
from vpnav.data.prompts import (
    DEFAULT_FORM,
    DEFAULT_SIZE,
    DrawnPrompts,
    Noise,
    PrecomputedPrompts,
    episode_key,
    parse_noise,
    prompt_dir,
)
from vpnav.env.discrete import DiscreteEnv, FeatureProvider, PromptProvider
from vpnav.errors import VpnavError
from vpnav.eval.metrics import PER_EPISODE_FILE, Prediction, Scores, reading_averages, score_predictions
from vpnav.eval.report import write_metrics_markdown, write_trajectory_picture
from vpnav.fileio import check_output_path, remove_path, replace_dir, safe_name, staging_dir, write_json
from vpnav.models.policy import ROUTE_READING
from vpnav.models.vpnet_policy import Navigator
from vpnav.world.graph import GraphStore

FEATURES_FILE = "features.h5"
PICTURES_DIR = "trajectories"


@dataclass
class EvalConfig:
    """Where the data is and how to run; paths left None come from `data` (DIR)."""

    agent: str
    out: Path
    data: Path | None = None
    split: str | None = None
    connectivity: Path | None = None
    episodes: Path | None = None
    maps: Path | None = None
    compass: bool = False
    noise: str | None = None
    form: str = DEFAULT_FORM
    size: int = DEFAULT_SIZE
    batch: int = 32
    seed: int = 0
    pictures: int = 8
    max_steps: int = 15
    agent_options: dict = field(default_factory=dict)
    command: str = ""
    shuffle_prompts: bool = False  # the control of prompt reading: every episode gets another episode's prompt


@dataclass
class EvalData:
    graphs: GraphStore
    episodes: list[Episode]
    maps: MapStore
    features: FeatureProvider | None
    prompts: PromptProvider


class NoisyPrompts:
    """A prompt source with evaluation noise; each episode's noise is seeded by the seed and its path_id."""

    def __init__(self, source: DrawnPrompts | PrecomputedPrompts, noise: Noise, seed: int = 0):
        self.source, self.noise, self.seed = source, noise, seed

    def get(self, episode: Episode | ContinuousEpisode, rotation: int = 0) -> list:
        rng = np.random.default_rng([self.seed, zlib.crc32(episode_key(episode).encode())])
        return self.source.get(episode, rotation, self.noise, rng)


class ShuffledPrompts:
    """The control of prompt reading: every episode gets the prompt of another episode, of the same scan where
    the scan has another (a seeded derangement), so an agent that reads the route loses what it read and one that
    ignores it loses nothing."""

    def __init__(self, source: PromptProvider, episodes: Sequence[Episode], seed: int = 0):
        rng = np.random.default_rng(seed)
        by_scan: dict[str, list[Episode]] = {}
        for episode in episodes:
            by_scan.setdefault(episode.scan, []).append(episode)
        groups = [group for group in by_scan.values() if len(group) > 1]
        alone = [group[0] for group in by_scan.values() if len(group) == 1]
        if len(alone) > 1:
            groups.append(alone)  # the scans with one episode swap prompts among themselves
        self.source = source
        self.other: dict[str, Episode] = {}
        for group in groups:
            order = rng.permutation(len(group))
            self.other.update((episode_key(group[i]), group[j]) for i, j in zip(order, np.roll(order, -1),
                                                                                  strict=True))
        if len(alone) == 1:
            if not groups:
                raise VpnavError("shuffled prompts need at least two episodes")
            self.other[episode_key(alone[0])] = groups[0][0]  # the one scan with one episode borrows a prompt

    def get(self, episode: Episode | ContinuousEpisode, rotation: int = 0) -> list:
        return self.source.get(self.other[episode_key(episode)], rotation)


def _resolve(explicit: Path | None, data: Path | None, relative: str, what: str) -> Path:
    if explicit is not None:
        return Path(explicit)
    if data is None:
        raise VpnavError(f"no {what}: pass --data DIR or --{what}")
    return Path(data) / relative


def load_eval_data(cfg: EvalConfig) -> EvalData:
    """Graphs, episodes, maps, features and prompts of the evaluation; a VpnavError naming what is missing."""
    if cfg.data is not None and not Path(cfg.data).is_dir():
        raise VpnavError(f"data folder not found: {cfg.data}")
    if cfg.episodes is None and cfg.split is None:
        raise VpnavError("no episodes: pass --split S (with --data DIR) or --episodes FILE")
    episodes_path = _resolve(cfg.episodes, cfg.data, f"R2R_{cfg.split}.json", "episodes")
    if cfg.episodes is None and not episodes_path.is_file():
        raise VpnavError(f"unknown split {cfg.split!r}: no {episodes_path}")
    episodes = load_episodes(episodes_path)
    if not episodes:
        raise VpnavError(f"episode file {episodes_path} holds no episodes")
    graphs = GraphStore(_resolve(cfg.connectivity, cfg.data, "connectivity", "connectivity"))
    problems = validate_episodes(episodes, graphs)
    if problems:
        more = f" and {len(problems) - 3} more" if len(problems) > 3 else ""
        raise VpnavError(f"invalid episodes in {episodes_path}: {'; '.join(problems[:3])}{more}")
    maps = MapStore(_resolve(cfg.maps, cfg.data, "maps", "maps"))
    missing = sorted({e.scan for e in episodes} - set(maps.scans()))
    if missing:
        raise VpnavError(f"maps {maps.root} have no entry for scan(s) {', '.join(missing[:5])}")
    noise = parse_noise(cfg.noise)
    source: DrawnPrompts | PrecomputedPrompts = DrawnPrompts(maps, cfg.form, cfg.size)
    if cfg.data is not None and cfg.split is not None and cfg.episodes is None and not noise.redraws:
        built = prompt_dir(cfg.data, cfg.split, cfg.form, cfg.size)
        if built.is_dir():
            source = PrecomputedPrompts(built)
    prompts: PromptProvider = NoisyPrompts(source, noise, cfg.seed) if noise != Noise() else source
    if cfg.shuffle_prompts:
        prompts = ShuffledPrompts(prompts, episodes, cfg.seed)
    features = None
    if cfg.data is not None and (Path(cfg.data) / FEATURES_FILE).is_file():
        from vpnav.data.features import FeatureStore

        features = FeatureStore(Path(cfg.data) / FEATURES_FILE)
    return EvalData(graphs, episodes, maps, features, prompts)


def run_agent(env: DiscreteEnv, agent: Agent, episodes: Sequence[Episode], batch: int = 32,
              desc: str = "episodes", after_batch: Callable[[DiscreteEnv, int], None] | None = None) -> list[dict]:
    """Run `agent` over `episodes`, `batch` at a time, to the end of each; the predictions (submission format).
    ``after_batch(env, n)`` is called when the n episodes of a batch are done, before the next reset."""
    predictions: list[dict] = []
    with tqdm(total=len(episodes), desc=desc, unit="ep", disable=None) as bar:
        for start in range(0, len(episodes), batch):
            chunk = episodes[start:start + batch]
            observations = env.reset(chunk)
            agent.reset(observations)
            while not all(obs.done for obs in observations):
                observations, _, _ = env.step(agent.act(observations))
            predictions.extend(env.prediction(i) for i in range(len(chunk)))
            if after_batch is not None:
                after_batch(env, len(chunk))
            bar.update(len(chunk))
    return predictions


class RouteReadingScores:
    """The evaluator's scoring of a route-reading agent's reading (``after_batch`` of run_agent): per episode,
    the moves of the prompt it was given that its policy decodes right (ROUTE_READING), and with the undrawn-start
    search (model.undrawn_start_angle) whether it took the route as beginning after its start, and whether it
    did. The truth (the prompt as drawn) goes to the scoring only, never to the acting agent."""

    def __init__(self, agent: VPNetAgent):
        self.agent = agent
        self.per_episode: list[tuple[int, int]] = []
        self.starts: list[tuple[bool, bool]] = []  # per episode with the rule: (undrawn start, the agent's call)

    @staticmethod
    def applies(agent: Agent) -> TypeGuard[VPNetAgent]:
        """Whether ``agent`` acts with a policy that reads routes (VPNet with a route reader)."""
        return isinstance(agent, VPNetAgent) and ROUTE_READING in agent.policy.auxiliary_tasks

    def __call__(self, env: DiscreteEnv, n: int) -> None:
        drawn = [env.drawn_prompts(i) for i in range(n)]
        with self.agent.inference_context():
            scored = self.agent.policy.auxiliary_accuracy(drawn, self.agent.context)
        self.per_episode.extend(scored[ROUTE_READING])
        context = self.agent.context
        if isinstance(context, Navigator) and context.undrawn_starts is not None:
            self.starts.extend((any(p.undrawn_start for p in prompts), bool(called))
                               for prompts, called in zip(drawn, context.undrawn_starts[:n], strict=True))

    def add_to(self, scores: Scores) -> None:
        """Per-episode route_moves_right, route_moves and route_read (100: every move read right, else 0), with
        the rule start_undrawn and start_called, and their averages (vpnav.eval.metrics.reading_averages)."""
        for row, (right, total) in zip(scores.per_episode, self.per_episode, strict=True):
            row.update(route_moves_right=right, route_moves=total, route_read=100.0 * (total > 0 and right == total))
        if self.starts:
            for row, (undrawn, called) in zip(scores.per_episode, self.starts, strict=True):
                row.update(start_undrawn=undrawn, start_called=called)
        scores.averages.update(reading_averages(scores.per_episode))


def score(episodes: Sequence[Episode], predictions: Sequence[dict], graphs: GraphStore) -> Scores:
    """The R2R metrics of predictions written by `run_agent`."""
    parsed = [Prediction(p["instr_id"], [step[0] for step in p["trajectory"]], p["instr_id"].rsplit("_", 1)[0])
              for p in predictions]
    return score_predictions(episodes, parsed, graphs)


def evaluate(cfg: EvalConfig) -> dict[str, float]:
    """Run, score and write everything of one evaluation to cfg.out; returns the averaged metrics."""
    out = check_output_path(cfg.out, folder=True, what="output folder")
    agent_factory(cfg.agent)  # an unknown agent fails before any data is read
    data = load_eval_data(cfg)
    env = DiscreteEnv(data.graphs, data.features, data.prompts, max_steps=cfg.max_steps, compass=cfg.compass,
                      seed=cfg.seed)
    agent = make_agent(cfg.agent, seed=cfg.seed, max_steps=cfg.max_steps, form=cfg.form, teacher=env.teacher_next,
                       **prompt_scale(data.maps, data.episodes), **cfg.agent_options)
    reading = RouteReadingScores(agent) if RouteReadingScores.applies(agent) else None  # VPNet with a reader
    predictions = run_agent(env, agent, data.episodes, cfg.batch, desc=f"{cfg.agent} on {cfg.split or 'episodes'}",
                            after_batch=reading)
    scores = score(data.episodes, predictions, data.graphs)
    if reading is not None:
        reading.add_to(scores)
    with staging_dir(out / PICTURES_DIR) as pictures:
        drawn = write_pictures(pictures, data, predictions, cfg.pictures, cfg.seed)
        write_json(out / "preds.json", predictions)
        write_json(out / PER_EPISODE_FILE, scores.per_episode, indent=1)
        write_metrics_markdown(out / "metrics.md", scores.averages, title=_title(cfg), command=cfg.command,
                               options=_options(cfg), notes=reading_lines(scores.averages))
        if drawn:
            replace_dir(pictures, out / PICTURES_DIR)
        else:
            remove_path(out / PICTURES_DIR)
    return scores.averages


def reading_lines(averages: dict[str, float]) -> list[str]:
    """What metrics.md says of the route reading (nothing for an agent that does not read routes)."""
    if "route_read" not in averages:
        return []
    return [f"Route reading: {averages['route_read']:.2f} % of the routes read wholly right "
            f"({averages['route_moves_read']:.2f} % of the moves); SR {averages['SR_read']:.2f} on the routes read "
            f"right, {averages['SR_misread']:.2f} on those misread."] + (
        [f"Undrawn start: called right in {averages['start_called_right']:.2f} % of the episodes (whether the drawn "
         f"route begins after the start, its first arrow undrawn)."] if "start_called_right" in averages else [])


def prompt_scale(maps: MapStore, episodes: Sequence[Episode | ContinuousEpisode]) -> dict[str, float]:
    """{"mpp": metres per pixel} when the maps' meta.json gives one value for every scan evaluated, else {}."""
    values = {maps.meta[scan]["mpp"] for scan in {e.scan for e in episodes} if scan in maps.meta}
    if len(values) > 1:
        raise VpnavError(f"maps {maps.root} mix several metres-per-pixel values ({sorted(values)}); "
                         "evaluate scans of one resolution at a time")
    return {"mpp": float(values.pop())} if values else {}


def picture_sample(episodes: int, count: int, seed: int) -> np.ndarray:
    """The indices of the `count` episodes (of `episodes`) that get a trajectory picture: drawn at random
    (seeded), in episode-file order."""
    count = min(count, episodes)
    if count == 0:
        return np.zeros(0, int)
    return np.sort(np.random.default_rng(seed).choice(episodes, size=count, replace=False))


def split_label(split: str | None, episodes: Path | None) -> str:
    """What an evaluation ran on, for titles: the split, else the episode file's name."""
    return split or (Path(episodes).name if episodes else "episodes")


def write_pictures(directory: Path, data: EvalData, predictions: Sequence[dict], count: int, seed: int) -> list[Path]:
    """Trajectory pictures of the episodes `picture_sample` picks."""
    paths = []
    for k in tqdm(picture_sample(len(data.episodes), count, seed), desc="pictures", unit="pic", disable=None):
        episode, prediction = data.episodes[k], predictions[k]
        predicted = [step[0] for step in prediction["trajectory"]]
        path = directory / f"{safe_name(episode.path_id, 'path_id')}.png"
        write_trajectory_picture(path, data.maps[episode.scan], episode.path, predicted,
                                 title=f"episode {episode.path_id} (scan {episode.scan})")
        paths.append(path)
    return paths


def _title(cfg: EvalConfig) -> str:
    return f"Evaluation: agent {cfg.agent} on {split_label(cfg.split, cfg.episodes)}"


def _options(cfg: EvalConfig) -> dict[str, str]:
    options = options_summary(cfg.compass, cfg.noise, cfg.form, cfg.size, cfg.max_steps, cfg.seed, cfg.data)
    return {**options, "prompts": "shuffled (another episode's)"} if cfg.shuffle_prompts else options


def options_summary(compass: bool, noise: str | None, form: str, size: int, max_steps: int, seed: int,
                    data: Path | None) -> dict[str, str]:
    """The options line of metrics.md."""
    return {"compass": "on" if compass else "off", "noise": noise or "none", "prompt form": form,
            "prompt size": str(size), "max steps": str(max_steps), "seed": str(seed),
            "data": os.fspath(data) if data else "-"}
