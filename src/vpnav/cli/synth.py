"""`vpnav synth build`: write a VPN-Synth dataset folder."""

from __future__ import annotations

import argparse
import json
import os

from vpnav.cli.args import non_negative_int, positive_float, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("synth", help="the procedural VPN-Synth world")
    commands = parser.add_subparsers(dest="synth_command", metavar="SUBCOMMAND")
    build = commands.add_parser("build", help="build scenes, graphs, maps, features and episodes into DIR")
    build.add_argument("--out", required=True, help="output folder (an interrupted build resumes in it)")
    build.add_argument("--train-scenes", type=positive_int, default=60)
    build.add_argument("--val-unseen-scenes", type=positive_int, default=10)
    build.add_argument("--test-scenes", type=non_negative_int, default=5)
    build.add_argument("--aug-out-scenes", type=non_negative_int, default=10,
                       help="extra scenes of --aug-out-style for the aug_out episodes")
    build.add_argument("--seed", type=int, default=0)
    build.add_argument("--style", default="mp3d", help="style of train/val/test scenes (mp3d or hm3d)")
    build.add_argument("--aug-out-style", default="hm3d")
    build.add_argument("--view-size", type=positive_int, default=64, help="pixels per side of each of the 36 views")
    build.add_argument("--mpp", type=positive_float, default=0.05, help="metres per pixel of the floor maps")
    build.add_argument("--encoder", default="pixstats", help="view feature encoder: pixstats (default) or vit-b16")
    build.add_argument("--encoder-weights", default=None, help="local folder of ViT weights for --encoder vit-b16")
    build.add_argument("--no-continuous", dest="continuous", action="store_false",
                       help="skip the occupancy grids and the R2R-CE episodes of the continuous setting")
    build.add_argument("--workers", type=positive_int, default=min(2, os.cpu_count() or 1))
    build.set_defaults(func=run_build)


def run_build(args: argparse.Namespace) -> int:
    from vpnav.experiments.synth import SynthConfig, build_synth
    from vpnav.fileio import check_output_path

    check_output_path(args.out, folder=True, what="output folder")

    cfg = SynthConfig(seed=args.seed, train_scenes=args.train_scenes, val_unseen_scenes=args.val_unseen_scenes,
                      test_scenes=args.test_scenes, aug_out_scenes=args.aug_out_scenes, style=args.style,
                      aug_out_style=args.aug_out_style, view_size=args.view_size, mpp=args.mpp,
                      encoder=args.encoder, encoder_weights=args.encoder_weights,
                      continuous=args.continuous)
    manifest = build_synth(args.out, cfg, workers=args.workers)
    print(json.dumps(manifest["counts"]))
    return 0
