"""`vpnav metrics`: score a prediction file against an episode file, in the discrete setting (R2R submission format
on navigation graphs) or the continuous one (VLN-CE trajectories on R2R-CE episodes, geodesic distances)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence

from vpnav.cli.args import existing_dir, existing_file, positive_float
from vpnav.data.episodes import load_continuous_episodes, load_episodes, load_ground_truth
from vpnav.errors import VpnavError
from vpnav.eval.metrics import METRICS, THRESHOLD, Scores, parse_predictions, score_predictions
from vpnav.eval.metrics_ce import (
    CE_METRICS,
    COLLISIONS,
    load_ce_predictions,
    occupancy_geodesics,
    score_ce_predictions,
)
from vpnav.fileio import check_output_path, read_json, write_json
from vpnav.world.graph import GraphStore

SETTINGS = ("discrete", "ce")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "metrics", help="score predictions: R2R submission format (TL, NE, SR, OSR, SPL, nDTW, SDTW, CLS) or, with "
                        "--setting ce, VLN-CE trajectories (TL, NE, SR, OSR, SPL, nDTW, SDTW, collisions)",
        description="Score predictions against reference episodes. The last line of output is one JSON object of "
                    "the averaged metrics. Discrete: every prediction (instr_id) is one scored run, distances are "
                    "graph shortest paths. Continuous (--setting ce): one run per episode, distances are geodesic "
                    "on each scene's occupancy grid in --data.")
    parser.add_argument("--setting", choices=SETTINGS, default="discrete",
                        help="discrete (navigation graphs, the default) or ce (continuous, R2R-CE)")
    parser.add_argument("--connectivity", type=existing_dir,
                        help="discrete: folder of {scan}_connectivity.json graphs")
    parser.add_argument("--episodes", type=existing_file, required=True,
                        help="R2R-schema episode file (discrete) or R2R-CE episode file (ce)")
    parser.add_argument("--preds", type=existing_file, required=True,
                        help="discrete: a JSON list of {instr_id or path_id, trajectory}; ce: a VLN-CE trajectory "
                             "object {episode_id: [{position, heading, stop, collision (optional)}, ...]}")
    parser.add_argument("--gt", type=existing_file, help="ce: the R2R-CE ground-truth file ({split}_gt.json.gz)")
    parser.add_argument("--data", type=existing_dir, help="ce: the dataset folder whose scenes give the occupancy "
                                                          "grids for geodesic distances")
    parser.add_argument("--per-episode", metavar="OUT.json", help="also write the metrics of every prediction here")
    parser.add_argument("--allow-partial", action="store_true",
                        help="report invalid or missing predictions and score the valid ones instead of failing")
    parser.add_argument("--threshold", type=positive_float, default=THRESHOLD,
                        help=f"success distance in metres (default {THRESHOLD})")
    parser.set_defaults(func=run)


def _require(args: argparse.Namespace, names: Sequence[str]) -> None:
    missing = [f"--{name.replace('_', '-')}" for name in names if getattr(args, name) is None]
    if missing:
        raise VpnavError(f"vpnav metrics --setting {args.setting} needs {' and '.join(missing)}")


def score_continuous(args: argparse.Namespace) -> Scores:
    """The --setting ce scores of the parsed arguments."""
    _require(args, ("gt", "data"))
    episodes = load_continuous_episodes(args.episodes)
    ground_truth = load_ground_truth(args.gt)
    predictions = load_ce_predictions(args.preds)
    return score_ce_predictions(episodes, ground_truth, predictions, occupancy_geodesics(args.data), args.threshold,
                                args.allow_partial)


def score_discrete(args: argparse.Namespace) -> Scores:
    """The --setting discrete scores of the parsed arguments."""
    _require(args, ("connectivity",))
    episodes = load_episodes(args.episodes)
    predictions, malformed = parse_predictions(read_json(args.preds, "prediction file"), f"predictions {args.preds}")
    return score_predictions(episodes, predictions, GraphStore(args.connectivity), args.threshold,
                             args.allow_partial, malformed)


def run(args: argparse.Namespace) -> int:
    if args.per_episode:
        check_output_path(args.per_episode, folder=False, what="--per-episode file")
    if args.setting == "ce":
        scores = score_continuous(args)
        keys = CE_METRICS + ((COLLISIONS,) if COLLISIONS in scores.averages else ())
    else:
        scores = score_discrete(args)
        keys = METRICS
    for kind, ids in scores.problems.items():
        print(f"left out: {len(ids)} x {kind}")
    if args.per_episode:
        write_json(args.per_episode, scores.per_episode, indent=1)
    averages = scores.averages
    print("| " + " | ".join(keys) + " | episodes |")
    print("|" + "---:|" * (len(keys) + 1))
    print("| " + " | ".join(f"{averages[key]:.2f}" for key in keys) + f" | {averages['episodes']} |")
    print(json.dumps({key: round(value, 4) for key, value in averages.items()}))
    return 0
