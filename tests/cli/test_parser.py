"""The command line's parser: cheap to build, and a benchmark's options there when that benchmark is asked for."""

from __future__ import annotations

import subprocess
import sys

import pytest

from vpnav.cli import build_parser


def test_building_the_parser_imports_neither_torch_nor_matplotlib():
    code = ("import sys; from vpnav.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'matplotlib', 'trimesh') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_a_benchmark_gets_its_own_options_and_runner_when_asked_for():
    args = build_parser().parse_args(["bench", "train", "--config", "small", "--repeats", "2"])
    assert (args.command, args.bench, args.config, args.repeats) == ("bench", "train", "small", 2)
    from vpnav.bench import train

    assert args.func is train.run


def test_a_benchmark_refuses_another_benchmarks_option(capsys):
    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["bench", "render", "--config", "small"])
    assert exit_info.value.code == 2
    assert "unrecognized arguments: --config small" in capsys.readouterr().err
