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
                     "--threads", "1", "--matmul", "256"]) == 0
        train = capsys.readouterr().out
    finally:
        torch.set_num_threads(threads)
    assert "inference episodes/s" in infer and " | fp32 | 2 | 3 | " in infer.splitlines()[-1]
    assert "fraction of that" in train and "| small | one behaviour-cloning iteration (s) |" in train
    small_row = next(line for line in train.splitlines() if line.startswith("| small | "))
    assert float(small_row.rstrip(" |").rsplit("|", 1)[1]) > 0  # the route-pretraining iteration was timed
