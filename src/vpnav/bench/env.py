"""`vpnav bench env`: discrete environment agent-steps per second with no model.

A batch of agents takes uniformly random moves to neighbours (stopping with a small probability, ending at the
step limit); each finished slot restarts at once on a new random episode, so the batch stays full. The graphs
are the real MP3D ones (../shared/data/mp3d_connectivity) unless --data names a VPN-Synth folder (its
connectivity/); no prompts, and no view features unless --features reads that folder's features.h5 (cached in
memory after the first read, as in training): what is measured is the environment alone.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpnav.cli.args import existing_dir, positive_int
from vpnav.data.episodes import Episode
from vpnav.env.discrete import Action, DiscreteEnv, FeatureProvider
from vpnav.errors import VpnavError
from vpnav.world.graph import GraphStore

REAL_GRAPHS = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "mp3d_connectivity"
STOP_PROBABILITY = 0.1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--batch", type=positive_int, default=64, help="agents stepped together (default 64)")
    parser.add_argument("--steps", type=positive_int, default=200_000, help="agent-steps to time (default 200000)")
    parser.add_argument("--data", type=existing_dir, help="a VPN-Synth folder (its connectivity/ graphs)")
    parser.add_argument("--features", action="store_true", help="with --data: serve DIR/features.h5 view features")
    parser.add_argument("--seed", type=int, default=0)


class _EpisodeSampler:
    """Random single-edge-or-longer episodes: a start with neighbours and any goal in its component."""

    def __init__(self, graphs: GraphStore, rng: np.random.Generator):
        self.graphs = graphs
        self.scans = graphs.scans()
        if not self.scans:
            raise VpnavError(f"no connectivity files in {graphs.directory}")
        self.rng = rng
        self.starts = {}
        for scan in self.scans:
            graph = graphs[scan]
            self.starts[scan] = np.flatnonzero(graph.edge_mask.any(1))
        self.scans = [s for s in self.scans if self.starts[s].size]
        self.count = 0

    def __call__(self) -> Episode:
        scan = self.scans[self.rng.integers(len(self.scans))]
        graph = self.graphs[scan]
        start = int(self.rng.choice(self.starts[scan]))
        reachable = np.flatnonzero(np.isfinite(graph.distances[start]))
        goal = int(self.rng.choice(reachable))
        self.count += 1
        return Episode(self.count, scan, [graph.ids[start], graph.ids[goal]], float(self.rng.uniform(0, 2 * np.pi)))


def measure(graphs: GraphStore, batch: int, steps: int, seed: int = 0, features: FeatureProvider | None = None) -> dict:
    """Time `steps` agent-steps of random moves at the given batch size; returns the numbers for the table."""
    rng = np.random.default_rng(seed)
    sample = _EpisodeSampler(graphs, rng)
    env = DiscreteEnv(graphs, features, seed=seed)
    for scan in sample.scans:
        env.tables(scan)
    observations = env.reset([sample() for _ in range(batch)])
    done_steps = 0
    start = time.perf_counter()
    with tqdm(total=steps, desc="env steps", unit="step", disable=None) as bar:
        while done_steps < steps:
            stops = rng.random(batch) < STOP_PROBABILITY
            picks = rng.random(batch)
            actions = [Action.stop() if stop or not obs.candidate_ids
                       else Action.move(obs.candidate_ids[int(pick * len(obs.candidate_ids))])
                       for obs, stop, pick in zip(observations, stops, picks, strict=True)]
            observations, dones, _ = env.step(actions)
            for i in np.flatnonzero(dones):
                observations[i] = env.replace(int(i), sample())
            done_steps += batch
            bar.update(batch)
    seconds = time.perf_counter() - start
    return {"steps_per_second": done_steps / seconds, "batch": batch, "scans": len(sample.scans),
            "agent_steps": done_steps, "seconds": seconds, "episodes": sample.count,
            "feature_dim": observations[0].view_features.shape[1]}


def run(args: argparse.Namespace) -> int:
    directory = args.data / "connectivity" if args.data else REAL_GRAPHS.resolve()
    if not directory.is_dir():
        raise VpnavError(f"no graphs to benchmark: {directory} not found (pass --data DIR)")
    features = None
    if args.features:
        if args.data is None:
            raise VpnavError("--features needs --data DIR (the real MP3D graphs come without features)")
        from vpnav.data.features import FeatureStore

        features = FeatureStore(args.data / "features.h5")
    result = measure(GraphStore(directory), args.batch, args.steps, args.seed, features)
    print(f"graphs: {directory}")
    print("| agent-steps/s | batch | scans | feature dim | agent-steps | episodes | seconds |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    print(f"| {result['steps_per_second']:,.0f} | {result['batch']} | {result['scans']} | {result['feature_dim']} "
          f"| {result['agent_steps']:,} | {result['episodes']:,} | {result['seconds']:.2f} |")
    return 0
