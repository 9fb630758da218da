"""`vpnav bench train` and `vpnav bench infer` run end to end on tiny settings and print their tables."""

from __future__ import annotations

import torch

from vpnav.bench.infer import PeakMemory, SyntheticWorld
from vpnav.cli import main


def test_synthetic_world_episodes_are_walks_on_the_grid():
    world = SyntheticWorld(feature_dim=8, image_size=32, seed=0)
    for episode in world.episodes(5, 7):
        path = [world.graph.index[v] for v in episode.path]
        assert len(set(path)) == 7
        assert all(world.graph.edge_mask[a, b] for a, b in zip(path[:-1], path[1:], strict=True))
    assert world.get("bench", "vp000").shape == (36, 8)


def test_peak_memory_sees_an_allocation():
    with PeakMemory(torch.device("cpu")) as memory:
        block = torch.ones(64, 2**20 // 4)  # 64 MiB
        del block
    assert memory.peak_bytes > 64 * 2**20


def test_bench_commands_print_their_tables(capsys):
    threads = torch.get_num_threads()
    try:
        assert main(["bench", "infer", "--config", "small", "--batch", "2", "--steps", "3", "--repeats", "1",
                     "--threads", "1"]) == 0
        infer = capsys.readouterr().out
        assert main(["bench", "train", "--config", "small", "--batch", "2", "--steps", "3", "--repeats", "1",
                     "--threads", "1", "--matmul", "256", "--profile", "5"]) == 0
        train = capsys.readouterr().out
    finally:
        torch.set_num_threads(threads)
    assert "inference episodes/s" in infer and " | fp32 | 2 | 3 | " in infer.splitlines()[-1]
    assert "fraction of that" in train and "Against the official model" not in train  # shown for paper only
    small_row = next(line for line in train.splitlines() if line.startswith("| small | "))
    assert float(small_row.rstrip(" |").rsplit("|", 1)[1]) > 0  # the route-pretraining iteration was timed
    profile = train[train.index("Profile of one small training iteration"):].splitlines()
    assert profile[1].startswith("| operator | self CPU time (ms) | share | calls |")
    operators = profile[3:8]
    assert len(operators) == 5 and all(line.startswith("| `") for line in operators)
    shares = [float(line.split("|")[3].strip(" %")) for line in operators]
    assert shares == sorted(shares, reverse=True) and 0 < sum(shares) <= 100
    pretraining = train[train.index("Profile of one small route-pretraining iteration"):].splitlines()
    assert len([line for line in pretraining[3:] if line.startswith("| `")]) == 5


def test_the_official_reference_is_scaled_by_the_ratio_of_matmul_rates():
    from vpnav.bench.train import REFERENCE, official_comparison

    training = {"fp32_matmul_gflops_per_s": 2 * 82.9, "precision": "fp32", "bc_iteration_s": 0.25 * REFERENCE[
        "bc_iteration_s"], "bc_peak_gib": 0.7 * REFERENCE["bc_peak_gib"]}
    inference = {"encode_s": 1.0, "step_s": 0.2, "episode_s": 0.3 * REFERENCE["episode_s"]}
    lines = official_comparison(training, inference, 10, 7)
    assert "scaled here by 82.9 / 165.8 = 0.500" in lines[0]
    rows = {line.split(" | ")[0].lstrip("| "): line for line in lines[3:]}
    # A machine twice as fast halves the reference times: 0.3 x the unscaled time is 0.6 x the scaled one.
    assert "0.60 x (misses the 0.5 x target)" in rows["prompt encoding + 7 steps, no gradients (s)"]
    assert "0.50 x (meets the 0.6 x target)" in rows["one behaviour-cloning iteration (s)"]
    assert "0.70 x (misses the 0.6 x target)" in rows["peak memory of a BC iteration (GiB)"]  # memory unscaled
    assert rows["one navigation step, no gradients (s)"].endswith(" x |")  # no target of its own
