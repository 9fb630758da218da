"""`vpnav pretrain prompt`: pretrain the prompt encoder (ViT) on the drawn routes of a dataset's train episodes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vpnav.cli.args import existing_dir, positive_int


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "pretrain", help="pretrain the prompt encoder on drawn routes",
        description="Pretrain the prompt ViT of a VPNet preset with the route reader's objective (the route drawn "
                    "on each train episode's prompt, read waypoint by waypoint; rotated prompts, jittered teacher "
                    "forcing) and write it to RUN/vit in the Hugging Face layout, for `vpnav train --set "
                    "prompt_weights=RUN/vit`. Also RUN/config.json, RUN/log.csv (val_route: the val_unseen route "
                    "moves read right) and RUN/last.pt (for --resume).")
    parser.add_argument("part", choices=("prompt",), help="what to pretrain: prompt, the prompt encoder")
    parser.add_argument("--data", type=existing_dir, required=True, help="dataset folder")
    parser.add_argument("--config", default=None, help="the preset whose ViT to pretrain: small (default) or paper")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--iters", type=positive_int, help="iterations (default 900)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. --set route_pretrain_batch=32 (repeatable)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vpnav.errors import VpnavError
    from vpnav.fileio import check_output_path
    from vpnav.train.config import apply_overrides
    from vpnav.train.loop import resume_config
    from vpnav.train.pretrain import PRETRAIN_ITERS, VIT_FOLDER, pretrain_config, pretrain_prompt

    check_output_path(args.out, folder=True, what="run folder")
    if args.resume:
        if args.iters is not None:
            raise VpnavError("--iters cannot change a pretraining run on --resume (its schedule spans the run)")
        cfg = resume_config(args.out, args.overrides)
        if args.config is not None and args.config != cfg.preset:
            raise VpnavError(f"--resume: the run in {args.out} uses config {cfg.preset}, not {args.config}")
    else:
        cfg = apply_overrides(pretrain_config(args.config or "small", args.iters or PRETRAIN_ITERS), args.overrides)
    result = pretrain_prompt(cfg, args.data, args.out, resume=args.resume, device=args.device)
    if result.rank != 0:
        return 0
    route = next((row["val_route"] for row in reversed(result.history) if row.get("val_route") is not None), None)
    print(f"wrote {args.out}/{VIT_FOLDER} (use --set prompt_weights={args.out}/{VIT_FOLDER}), last.pt, log.csv, "
          f"config.json")
    print(json.dumps({"iterations": result.iteration, "val_route": route}))
    return 0
