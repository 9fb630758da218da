"""`vpnav ablate`: the paper's VPNet ablation grid (train and evaluate every setting), written up as a table."""

from __future__ import annotations

import argparse
from pathlib import Path

from vpnav.cli.args import existing_dir, positive_int

GROUPS = {"view": "view augmentation", "trajectory": "trajectory augmentation", "form": "prompt form",
          "noise": "noise", "floors": "floor fusion", "preset": "preset"}
PAPER_GROUPS = ("view", "trajectory", "form", "noise", "floors")  # the default; "preset" is the preset alone


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "ablate", help="train and evaluate VPNet over the paper's ablation grid",
        description="Train VPNet small once per distinct setting of the ablation grid (view augmentation, "
                    "trajectory augmentation, prompt forms, noise, floor fusion) and evaluate each row's best "
                    "checkpoint on each split. Writes OUT/runs/, OUT/eval/SPLIT/, OUT/logs/ and the table "
                    "OUT/ablations.md (with OUT/ablations.json). Finished runs and evaluations are kept, so running "
                    "it again resumes.")
    parser.add_argument("--data", type=existing_dir, required=True, help="dataset folder (VPN-Synth layout)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--iters", type=positive_int, default=400, help="iterations per training run (default 400)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override applied to every run, e.g. --set bc_only_iters=250 (repeatable)")
    parser.add_argument("--groups", default=",".join(PAPER_GROUPS),
                        help=f"comma-separated groups to run (default the paper's: {','.join(PAPER_GROUPS)}; "
                             "'preset' is the preset alone, e.g. for --seeds)")
    parser.add_argument("--split", default="val_unseen",
                        help="comma-separated splits every row is evaluated on (default val_unseen)")
    parser.add_argument("--seeds", type=seed_list, default=None,
                        help="comma-separated training seeds: every row is trained with each, and the table gives "
                             "mean ± standard deviation (default: the preset's seed only)")
    parser.add_argument("--jobs", type=positive_int, default=1, help="runs at the same time (default 1)")
    parser.set_defaults(func=run)


def seed_list(text: str) -> list[int]:
    """``--seeds``: distinct non-negative integers, comma-separated."""
    try:
        seeds = [int(word) for word in text.split(",") if word.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integer seeds, got {text!r}") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise argparse.ArgumentTypeError(f"expected distinct non-negative seeds, got {text!r}")
    return seeds


def run(args: argparse.Namespace) -> int:
    from vpnav.errors import VpnavError
    from vpnav.experiments.ablations import paper_grid, run_grid
    from vpnav.fileio import check_output_path
    from vpnav.train.config import apply_overrides, preset

    check_output_path(args.out, folder=True, what="output folder")
    chosen = [g.strip() for g in args.groups.split(",") if g.strip()]
    unknown = sorted(set(chosen) - set(GROUPS))
    if unknown or not chosen:
        raise VpnavError(f"unknown group(s) {', '.join(unknown) or '(none given)'}; choose from {', '.join(GROUPS)}")
    splits = [s.strip() for s in args.split.split(",") if s.strip()]
    for split in splits or [""]:
        if not (args.data / f"R2R_{split}.json").is_file():
            raise VpnavError(f"unknown split {split!r}: no {args.data / f'R2R_{split}.json'}")
    base = apply_overrides(preset("small").scaled_to(args.iters), args.overrides)  # as `vpnav train --iters`
    rows = [row for row in paper_grid(base) if row.group in {GROUPS[g] for g in chosen}]
    rows = [row.with_seed(seed, base.seed) for row in rows for seed in (args.seeds or [base.seed])]
    for row in rows:  # every run's config must be valid before hours of training start
        apply_overrides(base, list(row.train_overrides)).validate()
    table = run_grid(rows, args.data, args.out, args.iters, args.overrides, splits, args.jobs)
    print(f"wrote {table}")
    return 0
