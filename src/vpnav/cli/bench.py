"""`vpnav bench NAME`: run one benchmark; each lives in vpnav.bench.NAME with add_arguments() and run()."""

from __future__ import annotations

import argparse
import importlib
from typing import Any

BENCHMARKS = {
    "render": "panoramas and rays per second against the raw Embree ray rate",
    "prompts": "visual prompts drawn per second, on the fly with rotation",
    "env": "discrete environment steps per second at batch 64, no model",
    "train": "VPNet training episodes per second (small and paper), peak memory, matmul fraction",
    "infer": "VPNet inference episodes per second (small and paper), peak memory",
    "ce": "the continuous simulator: agent-steps/s, panoramas/s, geodesic queries/s, occupancy build time",
    "serve": "the tap-to-navigate server: map and prompt latency, time to VPNet's first navigation step",
}


class _BenchParser(argparse.ArgumentParser):
    """A benchmark's parser: imports vpnav.bench.NAME (torch and the rest) and adds its options only when that
    benchmark is the one asked for, so `vpnav --help` and the other commands do not pay for every benchmark's
    imports."""

    def __init__(self, *args: Any, module: str, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.module = module
        self.loaded = False

    def parse_known_args(self, args: Any = None, namespace: Any = None) -> Any:
        if not self.loaded:
            self.loaded = True
            try:
                module = importlib.import_module(self.module)
            except ModuleNotFoundError as e:
                self.error(f"this benchmark needs the package {e.name!r}, which is not installed")
            module.add_arguments(self)
            self.set_defaults(func=module.run)
        return super().parse_known_args(args, namespace)


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="measure performance (results go to docs/benchmarks.md)")
    benches = parser.add_subparsers(dest="bench", metavar="NAME", parser_class=_BenchParser)
    for name, help_text in BENCHMARKS.items():
        benches.add_parser(name, help=help_text, module=f"vpnav.bench.{name}")
