"""`vpnav bench NAME`: run one benchmark; each lives in vpnav.bench.NAME with add_arguments() and run()."""

from __future__ import annotations

import argparse
import importlib

BENCHMARKS = {
    "render": "panoramas and rays per second against the raw Embree ray rate",
    "prompts": "visual prompts drawn per second, on the fly with rotation",
    "env": "discrete environment steps per second at batch 64, no model",
    "train": "VPNet training episodes per second (small and paper), peak memory, matmul fraction",
    "infer": "VPNet inference episodes per second (small and paper), peak memory",
    "ce": "the continuous simulator: agent-steps/s, panoramas/s, geodesic queries/s, occupancy build time",
    "serve": "the tap-to-navigate server: map and prompt latency, time to VPNet's first navigation step",
}


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("bench", help="measure performance (results go to docs/benchmarks.md)")
    benches = parser.add_subparsers(dest="bench", metavar="NAME")
    for name, help_text in BENCHMARKS.items():
        try:
            module = importlib.import_module(f"vpnav.bench.{name}")
        except ModuleNotFoundError:
            continue
        p = benches.add_parser(name, help=help_text)
        module.add_arguments(p)
        p.set_defaults(func=module.run)
