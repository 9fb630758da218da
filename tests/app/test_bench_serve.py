"""`vpnav bench serve` runs its three measurements against a dataset folder and leaves the process as it was."""

from __future__ import annotations

import os

import torch

from vpnav.cli import main


def test_bench_serve_reports_map_prompt_and_first_step_latency(world, ckpt, capsys):
    affinity, threads = os.sched_getaffinity(0), torch.get_num_threads()
    assert main(["bench", "serve", "--data", str(world), "--ckpt", str(ckpt), "--requests", "4",
                 "--navigations", "2", "--steps", "3"]) == 0
    out = capsys.readouterr().out
    assert out.count("map request      median") == 2 and out.count("prompt render    median") == 2
    assert "vpnet (prompts at 32 px)" in out and "follower (prompts at 224 px)" in out
    assert "first nav. step  median" in out and "of at most 3 steps, first-person views rendered" in out
    assert os.sched_getaffinity(0) == affinity and torch.get_num_threads() == threads
