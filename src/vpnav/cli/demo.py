"""`vpnav demo`: the whole pipeline on VPN-Synth (vpnav.experiments.demo), from an empty folder to DIR/report.md."""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

from vpnav.cli.args import positive_int


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("demo", help="run the whole pipeline on VPN-Synth and write DIR/report.md")
    parser.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    parser.add_argument("--train-scenes", type=positive_int, default=60)
    parser.add_argument("--val-unseen-scenes", type=positive_int, default=10)
    parser.add_argument("--iters", type=positive_int, default=None, help="VPNet training iterations "
                        "(default: the small config's)")
    parser.add_argument("--no-vpnet", action="store_true", help="skip training and evaluating VPNet")
    parser.add_argument("--setting", choices=("discrete", "ce"), default="discrete",
                        help="discrete (default; DIR/report.md) or ce: the continuous setting end to end, waypoint "
                             "predictor and VPNet-CE, on DIR/world (the discrete demo's, reused) into DIR/ce and "
                             "DIR/report_ce.md")
    parser.add_argument("--seed", type=int, default=0)
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vpnav.cli import main
    from vpnav.experiments.demo import DemoConfig, run_demo
    from vpnav.fileio import check_output_path

    out = check_output_path(args.out, folder=True, what="output folder")
    if args.setting == "ce":
        return run_ce(args, out)
    cfg = DemoConfig(train_scenes=args.train_scenes, val_unseen_scenes=args.val_unseen_scenes, iters=args.iters,
                     vpnet=not args.no_vpnet, seed=args.seed)
    report, results = run_demo(out, cfg, command=main)
    print(f"wrote {report}")
    print(json.dumps({f"{name}/{split}": {k: round(v[k], 2) for k in ("SR", "SPL")}
                      for (name, split), v in results.items()}))
    return 0


def run_ce(args: argparse.Namespace, out: Path) -> int:
    from vpnav.cli import main
    from vpnav.errors import VpnavError
    from vpnav.experiments.demo_ce import ContinuousDemoConfig, run_continuous_demo

    if args.no_vpnet:
        raise VpnavError("--no-vpnet is an option of the discrete demo")
    cfg = ContinuousDemoConfig(train_scenes=args.train_scenes, val_unseen_scenes=args.val_unseen_scenes,
                               seed=args.seed)
    if args.iters:  # the recipe's phases scale with the iterations
        scale = args.iters / cfg.iters
        cfg = replace(cfg, iters=args.iters, route_pretrain_iters=min(args.iters - 1,
                                                                      round(cfg.route_pretrain_iters * scale)),
                      bc_only_iters=round(cfg.bc_only_iters * scale))
    report, rows = run_continuous_demo(out, cfg, command=main)
    print(f"wrote {report}")
    print(json.dumps({label: {k: round(v[k], 2) for k in ("SR", "SPL")} for label, v in rows.items()}))
    return 0
