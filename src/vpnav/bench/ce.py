"""`vpnav bench ce`: the continuous simulator on one core: low-level agent-steps per second without
observations (batch 64), 12-view RGB-D panoramas per second, geodesic queries per second from a cached field,
what building a scene's occupancy grid and one distance field costs, VPNet-CE's high-level steps per second and,
on a VPN-Synth folder with R2R-CE episodes, the seconds of a VPNet-CE training iteration.

The scenes are a VPN-Synth folder's (--data: scenes/ and occupancy/), else one generated house. Random
low-level actions (VLN-CE's random shares, without STOP) move the agents; a finished agent restarts at once.
A high-level step is everything one VPNet-CE decision costs (vpnav.agents.topo_env): the panorama, its
features, the waypoint source, the map, the network's step and the low-level walk to the chosen place; the
policy is `small` with fresh weights (or --ckpt's), 16 agents together, blank prompts, the compass on. A training
iteration is `vpnav train --setting ce`'s (vpnav.train.loop.run_iteration, the `small` preset, geometric waypoints,
one thread, from --ckpt's weights when given): a behaviour-cloning one and a BC + DAgger one, each timed after one
untimed iteration, with every training scene's grid and renderer built before the clock starts. A trained
policy's DAgger rollouts keep to their teacher-forced twins' for longer, and share their work while they do.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from vpnav.agents.topo_env import TopoEnv
from vpnav.agents.vpnet_agent import VPNetAgent
from vpnav.bench.cores import one_core
from vpnav.cli.args import existing_dir, non_negative_int, positive_int
from vpnav.data.episodes import MOVE_FORWARD, TURN_LEFT, TURN_RIGHT, ContinuousEpisode
from vpnav.data.features import PixStatsEncoder
from vpnav.data.prompts import PromptImage
from vpnav.env.continuous import ContinuousEnv, SceneWorld
from vpnav.env.occupancy import build_occupancy, load_occupancy
from vpnav.errors import VpnavError
from vpnav.models.policy import NavigationPolicy
from vpnav.world.house import generate_house
from vpnav.world.meshio import load_scene, save_scene

ACTIONS = np.array([MOVE_FORWARD, TURN_LEFT, TURN_RIGHT])
SHARES = np.array([0.7, 0.15, 0.15])


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=existing_dir, help="a VPN-Synth folder with scenes/ (default: one new house)")
    parser.add_argument("--scans", type=positive_int, default=4, help="scenes of --data to use (default 4)")
    parser.add_argument("--batch", type=positive_int, default=64, help="agents stepped together (default 64)")
    parser.add_argument("--steps", type=positive_int, default=100_000, help="agent-steps to time (default 100000)")
    parser.add_argument("--panoramas", type=positive_int, default=256, help="panoramas to render (default 256)")
    parser.add_argument("--view-size", type=positive_int, help="pixels per side of the 12 views (default: --ckpt's, "
                        "else 64)")
    parser.add_argument("--high-level-steps", type=positive_int, default=200,
                        help="VPNet-CE high-level steps to time (default 200)")
    parser.add_argument("--ckpt", type=Path, help="a VPNet-CE checkpoint to time (default: `small`, fresh weights)")
    parser.add_argument("--waypoints", default="geometric", help="waypoint source: geometric (default) or a "
                        "checkpoint of `vpnav train waypoints`")
    parser.add_argument("--train-iterations", type=non_negative_int, default=3,
                        help="VPNet-CE training iterations of each kind to time, with --data (default 3; 0: none)")
    parser.add_argument("--seed", type=int, default=0)


def _start_episodes(world: SceneWorld, scans: list[str], count: int, rng: np.random.Generator
                    ) -> list[ContinuousEpisode]:
    episodes = []
    for k in range(count):
        scan = scans[k % len(scans)]
        occupancy = world.occupancy(scan)
        start = occupancy.node_positions[rng.integers(len(occupancy))]
        episodes.append(ContinuousEpisode(k, k, scan, start[None], start, start_heading=float(rng.uniform(0, 6.28))))
    return episodes


def measure_steps(world: SceneWorld, scans: list[str], batch: int, steps: int, rng: np.random.Generator) -> float:
    """Low-level agent-steps per second of a full batch with no observations."""
    env = ContinuousEnv(world, observe=False, max_steps=200)
    env.reset(_start_episodes(world, scans, batch, rng))
    done = 0
    start = time.perf_counter()
    with tqdm(total=steps, desc="agent-steps", unit="step", disable=None) as bar:
        while done < steps:
            _, dones, _ = env.step(list(rng.choice(ACTIONS, size=batch, p=SHARES)))
            if any(dones):
                env.reset(_start_episodes(world, scans, batch, rng))
            done += batch
            bar.update(batch)
    return done / (time.perf_counter() - start)


def measure_panoramas(world: SceneWorld, scans: list[str], count: int, view_size: int, rng: np.random.Generator
                      ) -> float:
    """12-view RGB + depth panoramas per second, rendered 16 agents of one scene at a time."""
    env = ContinuousEnv(world, view_size=view_size)
    done = 0
    start = time.perf_counter()
    with tqdm(total=count, desc="panoramas", unit="pano", disable=None) as bar:
        while done < count:
            scan = scans[(done // 16) % len(scans)]
            occupancy = world.occupancy(scan)
            positions = occupancy.node_positions[rng.integers(len(occupancy), size=16)]
            env.panoramas(scan, positions, rng.uniform(0, 2 * np.pi, 16))
            done += 16
            bar.update(16)
    return done / (time.perf_counter() - start)


def measure_geodesics(world: SceneWorld, scan: str, rng: np.random.Generator) -> tuple[float, float]:
    """Seconds to compute one distance field, and geodesic queries per second from it (100,000 points)."""
    occupancy = world.occupancy(scan)
    goal = occupancy.node_positions[rng.integers(len(occupancy))]
    start = time.perf_counter()
    field = occupancy.distance_field(goal)
    field_seconds = time.perf_counter() - start
    points = occupancy.node_positions[rng.integers(len(occupancy), size=100_000)]
    points[:, :2] += rng.uniform(-0.02, 0.02, size=(len(points), 2))
    start = time.perf_counter()
    field(points)
    return field_seconds, len(points) / (time.perf_counter() - start)


class BlankPrompts:
    """One blank prompt image per episode: the policy's work does not depend on what the prompt shows."""

    def __init__(self, size: int):
        self.size = size

    def get(self, episode: ContinuousEpisode, rotation: int = 0) -> list[PromptImage]:
        return [PromptImage(np.zeros((self.size, self.size, 3), np.uint8), 0)]


def measure_high_level(world: SceneWorld, scans: list[str], count: int, view_size: int, policy: NavigationPolicy,
                       waypoints: str, rng: np.random.Generator) -> float:
    """VPNet-CE's high-level steps per second (module docstring), 16 agents at a time."""
    from vpnav.train.loop import waypoint_source

    env = ContinuousEnv(world, BlankPrompts(policy.cfg.image_size), encoder=PixStatsEncoder(), compass=True,
                        view_size=view_size)
    topo = TopoEnv(env, waypoint_source(waypoints))
    agent = VPNetAgent(policy)
    done = 0
    start = time.perf_counter()
    with tqdm(total=count, desc="high-level steps", unit="step", disable=None) as bar:
        while done < count:
            observations = topo.reset(_start_episodes(world, scans, 16, rng))
            agent.reset(observations)
            while not all(obs.done for obs in observations) and done < count:
                acting = sum(not obs.done for obs in observations)
                observations, _, _ = topo.step(agent.act(observations))
                done += acting
                bar.update(acting)
    return done / (time.perf_counter() - start)


def measure_training(data: Path, iterations: int, seed: int, view_size: int, ckpt: Path | None = None
                     ) -> tuple[float, float]:
    """Seconds of a behaviour-cloning iteration and of a BC + DAgger one of VPNet-CE `small` on views of
    ``view_size`` pixels, from ``ckpt``'s weights when given (module docstring)."""
    from vpnav.train.config import apply_overrides, preset, setting_overrides
    from vpnav.train.loop import run_iteration, set_up

    weights = [] if ckpt is None else [f"init_weights={ckpt}"]
    cfg = apply_overrides(preset("small"), [*setting_overrides("ce"), "threads=1", "val_episodes=1", f"seed={seed}",
                                            f"view_size={view_size}", *weights])
    with tempfile.TemporaryDirectory(prefix="vpnav-bench-ce-train-") as out:
        session = set_up(cfg, data, out)
        world = session.data.world
        assert world is not None, "the continuous setting's data has its world"
        for scan in sorted({episode.scan for pool in session.data.pools.values() for episode in pool}):
            _ = world.occupancy(scan).components, world.renderer(scan)  # built once, before the clock starts
        seconds = []
        with tqdm(total=2 * (iterations + 1), desc="training iterations", unit="it", disable=None) as bar:
            for first in (cfg.route_pretrain_iters, cfg.bc_only_iters):  # behaviour cloning, then BC + DAgger
                run_iteration(session, first)
                bar.update()
                start = time.perf_counter()
                for iteration in range(first + 1, first + 1 + iterations):
                    run_iteration(session, iteration)
                    bar.update()
                seconds.append((time.perf_counter() - start) / iterations)
    return seconds[0], seconds[1]


def _policy(ckpt: Path | None) -> tuple[NavigationPolicy, int]:
    """The policy to time and the view size it was trained on (`small`'s fresh weights without ``ckpt``)."""
    from vpnav.models.vpnet_policy import VPNetPolicy
    from vpnav.train.checkpoint import load_for_inference
    from vpnav.train.config import preset

    if ckpt is None:
        cfg = preset("small")
        return VPNetPolicy(replace(cfg.model, view_feature_dim=PixStatsEncoder.dim)), cfg.view_size
    policy, trained = load_for_inference(ckpt)
    if trained.setting != "ce":
        raise VpnavError(f"{ckpt} was trained in the discrete setting, not the continuous one")
    return policy, trained.view_size


def run(args: argparse.Namespace) -> int:
    rng = np.random.default_rng(args.seed)
    policy, trained_size = _policy(args.ckpt)
    view_size = trained_size if args.view_size is None else args.view_size
    with one_core() as cores, tempfile.TemporaryDirectory(prefix="vpnav-bench-ce-") as tmp:
        data = Path(args.data) if args.data else Path(tmp)
        if args.data is None:
            save_scene(generate_house(args.seed, scan="bench_house"), data / "scenes")
        scans = sorted(p.stem for p in (data / "scenes").glob("*.ply"))[: args.scans]
        if not scans:
            raise VpnavError(f"{data}/scenes holds no scene meshes")
        scene = load_scene(data / "scenes", scans[0])
        start = time.perf_counter()
        grid = build_occupancy(scene)
        build_seconds = time.perf_counter() - start
        for scan in scans:
            load_occupancy(data, scan)
        world = SceneWorld(data)
        for scan in scans:
            _ = world.occupancy(scan).graph, world.renderer(scan)  # built once, before the clock starts
        steps = measure_steps(world, scans, args.batch, args.steps, rng)
        panoramas = measure_panoramas(world, scans, args.panoramas, view_size, rng)
        field_seconds, queries = measure_geodesics(world, scans[0], rng)
        high_level = measure_high_level(world, scans, args.high_level_steps, view_size, policy, args.waypoints, rng)
        trains = args.data is not None and args.train_iterations > 0
        training = measure_training(data, args.train_iterations, args.seed, view_size, args.ckpt) if trains else None
    print(f"scenes: {len(scans)} of {data if args.data else 'one generated house'}; {cores}")
    print(f"occupancy grid of {scans[0]}: {len(grid):,} walkable cells in {build_seconds:.2f} s; "
          f"one distance field in {field_seconds * 1000:.0f} ms")
    print("| quantity | measured | target |")
    print("|---|---:|---:|")
    print(f"| agent-steps/s, batch {args.batch}, no observations | {steps:,.0f} | 5,000 |")
    print(f"| panoramas/s (12 views, {view_size} x {view_size}, RGB + depth) | {panoramas:,.1f} | 100 |")
    print(f"| geodesic queries/s from a cached field | {queries:,.0f} | 100,000 |")
    timed = args.ckpt or "small, fresh weights"
    print(f"| VPNet-CE high-level steps/s ({timed}; {args.waypoints} waypoints; 16 agents) | {high_level:,.1f} | 20 |")
    if training is None:
        print("training iterations: timed with --data (a VPN-Synth folder with R2R-CE episodes)")
    else:
        print(f"| VPNet-CE `small` training iteration ({timed}), behaviour cloning (s) | {training[0]:.2f} | - |")
        print(f"| VPNet-CE `small` training iteration ({timed}), BC + DAgger (s) | {training[1]:.2f} | - |")
    return 0
