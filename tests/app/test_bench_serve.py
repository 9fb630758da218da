"""`vpnav bench serve` runs its measurements against a dataset folder and leaves the process as it was."""

from __future__ import annotations

import os

import torch

from vpnav.cli import main


def test_bench_serve_reports_map_prompt_and_first_step_latency_in_both_settings(world, ckpt, capsys):
    affinity, threads = os.sched_getaffinity(0), torch.get_num_threads()
    assert main(["bench", "serve", "--data", str(world), "--ckpt", str(ckpt), "--requests", "4",
                 "--navigations", "2", "--steps", "3", "--actions", "6"]) == 0
    out = capsys.readouterr().out
    assert out.count("map request      median") == 3 and out.count("prompt render    median") == 3
    for agent, setting, size in (("vpnet", "discrete", 32), ("follower", "discrete", 224),
                                 ("follower", "continuous", 224)):
        assert f"{agent}, {setting} setting (prompts at {size} px)" in out
    assert "vpnet, continuous" not in out  # a discrete checkpoint: VPNet in the discrete setting only
    assert out.count("first nav. step  median") == 3 and "of at most 3 steps, first-person views rendered" in out
    assert "of at most 6 low-level actions, a step event every 4 actions, first-person views rendered" in out
    assert os.sched_getaffinity(0) == affinity and torch.get_num_threads() == threads


def test_bench_serve_measures_a_ce_checkpoint_in_the_continuous_setting(world, tmp_path, capsys):
    from vpnav.bench.serve import _untrained_small

    ckpt = _untrained_small(world, tmp_path / "small_ce.pt", "ce")  # the default VPNet-CE small, untrained
    assert main(["bench", "serve", "--data", str(world), "--ckpt", str(ckpt), "--requests", "2",
                 "--navigations", "1", "--steps", "3", "--actions", "6"]) == 0
    out = capsys.readouterr().out
    assert "vpnet, continuous setting (prompts at 112 px)" in out and "vpnet, discrete" not in out
    assert out.count("first nav. step  median") == 3  # the followers of both settings, VPNet-CE
