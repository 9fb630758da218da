"""The vpnav command line: one subcommand module per stage, user errors as one line and a non-zero exit."""

from __future__ import annotations

import argparse
import importlib
import sys

from vpnav.errors import VpnavError

# Each module defines register(subparsers), adding its subcommand(s) with set_defaults(func=...).
COMMAND_MODULES = (
    "vpnav.cli.synth",
    "vpnav.cli.ablate",
    "vpnav.cli.bench",
    "vpnav.cli.demo",
    "vpnav.cli.metrics",
    "vpnav.cli.eval",
    "vpnav.cli.pretrain",
    "vpnav.cli.prompts",
    "vpnav.cli.render",
    "vpnav.cli.serve",
    "vpnav.cli.train",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vpnav", description="Visual Prompt Navigation toolkit.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        result = args.func(args)
    except VpnavError as e:
        print(f"vpnav {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vpnav {args.command}: interrupted", file=sys.stderr)
        return 130
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
