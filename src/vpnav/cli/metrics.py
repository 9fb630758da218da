"""`vpnav metrics`: score a prediction file (R2R submission format) against an episode file."""

from __future__ import annotations

import argparse
import json

from vpnav.cli.args import existing_dir, existing_file, positive_float
from vpnav.data.episodes import load_episodes
from vpnav.eval.metrics import METRICS, THRESHOLD, parse_predictions, score_predictions
from vpnav.fileio import check_output_path, read_json, write_json
from vpnav.world.graph import GraphStore


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "metrics", help="score predictions (R2R submission format) with TL, NE, SR, OSR, SPL, nDTW, SDTW, CLS",
        description="Score predictions against reference episodes. The last line of output is one JSON object of "
                    "the averaged metrics. Every prediction (instr_id) is one scored run.")
    parser.add_argument("--connectivity", type=existing_dir, required=True,
                        help="folder of {scan}_connectivity.json graphs")
    parser.add_argument("--episodes", type=existing_file, required=True, help="R2R-schema episode file")
    parser.add_argument("--preds", type=existing_file, required=True,
                        help="predictions: a JSON list of {instr_id or path_id, trajectory}")
    parser.add_argument("--per-episode", metavar="OUT.json", help="also write the metrics of every prediction here")
    parser.add_argument("--allow-partial", action="store_true",
                        help="report invalid or missing predictions and score the valid ones instead of failing")
    parser.add_argument("--threshold", type=positive_float, default=THRESHOLD,
                        help=f"success distance in metres (default {THRESHOLD})")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    if args.per_episode:
        check_output_path(args.per_episode, folder=False, what="--per-episode file")
    episodes = load_episodes(args.episodes)
    predictions, malformed = parse_predictions(read_json(args.preds, "prediction file"), f"predictions {args.preds}")
    scores = score_predictions(episodes, predictions, GraphStore(args.connectivity), args.threshold,
                               args.allow_partial, malformed)
    for kind, ids in scores.problems.items():
        print(f"left out: {len(ids)} x {kind}")
    if args.per_episode:
        write_json(args.per_episode, scores.per_episode, indent=1)
    averages = scores.averages
    print("| " + " | ".join(METRICS) + " | episodes |")
    print("|" + "---:|" * (len(METRICS) + 1))
    print("| " + " | ".join(f"{averages[key]:.2f}" for key in METRICS) + f" | {averages['episodes']} |")
    print(json.dumps({key: round(value, 4) for key, value in averages.items()}))
    return 0
