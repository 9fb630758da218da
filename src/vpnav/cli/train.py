"""`vpnav train`: train VPNet (BC + DAgger) on a dataset folder into a run folder; `vpnav train waypoints`: the
waypoint predictor of the continuous setting."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vpnav.cli.args import existing_dir, positive_int

if TYPE_CHECKING:
    from vpnav.train.config import TrainConfig


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "train", help="train VPNet with behaviour cloning and DAgger",
        description="Train VPNet on DIR (VPN-Synth layout). Writes RUN/config.json, RUN/log.csv, RUN/curves.png, "
                    "RUN/last.pt (for --resume), RUN/pretrained.pt (the end of route pretraining, for "
                    "--from-pretraining) and RUN/best.pt (best SPL on val_unseen; use it with "
                    "`vpnav eval --agent vpnet --ckpt RUN/best.pt`). Under torchrun every process trains a shard of "
                    "each batch. `vpnav train waypoints ...` trains the waypoint predictor of the continuous setting "
                    "instead (RUN/best.pt: best recall on val_unseen; config small).")
    parser.add_argument("model", nargs="?", choices=("vpnet", "waypoints"), default="vpnet",
                        help="what to train: vpnet (default) or waypoints, the waypoint predictor")
    parser.add_argument("--data", type=existing_dir, required=True, help="dataset folder")
    parser.add_argument("--config", default=None, help="preset: small (default; a 2-core CPU) or paper")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--iters", type=positive_int,
                        help="total iterations (default: the preset's); the route-pretraining and behaviour-cloning "
                             "phases scale with it unless set with --set")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config field, e.g. --set lr=3e-4 --set model.hidden=192 (repeatable)")
    parser.add_argument("--setting", choices=("discrete", "ce"), default=None,
                        help="vpnet: discrete (default; graph moves) or ce, VPNet-CE in the continuous setting on "
                             "ETPNav's topological map (R2R-CE episodes, DIR/scenes; no local branch unless "
                             "--set model.local_branch=true)")
    parser.add_argument("--waypoints", default=None, metavar="SOURCE",
                        help="ce: the waypoint source, geometric (default) or a checkpoint of `vpnav train waypoints`")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    parser.add_argument("--from-pretraining", type=Path, metavar="CKPT",
                        help="vpnet: start at the end of another run's route pretraining (its RUN/pretrained.pt), "
                             "as if this run had trained it; the config may differ from that run's only in what "
                             "acts after route pretraining (random_heading, prompt_rotation, compass, max_steps, "
                             "bc_weight, bc_only_iters, branch_loss_weight, prompt_lr_in_navigation, view_size) and in "
                             "logging and threads")
    parser.add_argument("--init-from", type=Path, metavar="CKPT",
                        help="vpnet: start the policy from the weights of another run's checkpoint of either "
                             "setting, e.g. VPNet-CE from the discrete VPNet's RUN/best.pt (the config's "
                             "init_weights); every weight of the new policy must be there with its size")
    parser.add_argument("--device", choices=("cpu", "cuda"), help="default: cuda when available (vpnet)")
    parser.add_argument("--processes", type=positive_int, default=1, metavar="N",
                        help="vpnet: train in N processes on this machine, each a shard of every batch (as "
                             "`torchrun --standalone --nproc_per_node N` would; gloo on the CPU, one GPU each with "
                             "cuda), each with threads = the CPU count / N unless --set threads=... says otherwise; "
                             "the continuous setting, whose rollouts are mostly Python, trains about 1.3 x faster "
                             "with 2 on 2 cores (docs/benchmarks.md)")
    parser.add_argument("--cache", type=Path, help="waypoints: folder of the sampled panoramas and targets, "
                        "shared by runs on one world (default RUN/cache)")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vpnav.errors import VpnavError
    from vpnav.fileio import check_output_path
    from vpnav.train.config import apply_overrides, preset
    from vpnav.train.loop import resume_config

    check_output_path(args.out, folder=True, what="run folder")
    if args.model == "waypoints":
        if any(value is not None for value in (args.setting, args.waypoints, args.from_pretraining, args.init_from)) \
                or args.processes > 1:
            raise VpnavError("--setting, --waypoints, --from-pretraining, --init-from and --processes are options of "
                             "`vpnav train` (VPNet), not of waypoints")
        return run_waypoints(args)
    if args.cache is not None:
        raise VpnavError("--cache is an option of `vpnav train waypoints`")
    chosen = _chosen_overrides(args)
    if args.processes > 1 and not any(item.split("=", 1)[0].strip() == "threads" for item in args.overrides):
        chosen.append(f"threads={max(1, (os.cpu_count() or 1) // args.processes)}")
    if args.resume:
        cfg = resume_config(args.out, chosen + args.overrides, args.iters)
        if args.config is not None and args.config != cfg.preset:
            raise VpnavError(f"--resume: the run in {args.out} uses config {cfg.preset}, not {args.config}")
    else:
        cfg = preset(args.config or "small")
        cfg = apply_overrides(cfg if args.iters is None else cfg.scaled_to(args.iters), chosen + args.overrides)
    if cfg.setting == "ce" and cfg.waypoints not in ("geometric", "truth"):
        from vpnav.train.waypoints import load_waypoint_checkpoint

        load_waypoint_checkpoint(cfg.waypoints)  # a wrong file fails before any data is read
    start = {"resume": args.resume, "device": args.device, "start_from": args.from_pretraining}
    if args.processes > 1:
        from vpnav.train.processes import run_processes, under_torchrun

        if under_torchrun():
            raise VpnavError("--processes starts its own processes: leave it out under torchrun")
        import torch

        on_gpus = args.device == "cuda" or args.device is None and torch.cuda.is_available()
        if on_gpus and torch.cuda.device_count() < args.processes:
            raise VpnavError(f"--processes {args.processes} with cuda needs a GPU each; this machine has "
                             f"{torch.cuda.device_count()}")
        summary = run_processes(train_summary, (cfg, args.data, args.out, start), args.processes)
    else:
        summary = train_summary(cfg, args.data, args.out, start)
    if summary is None:  # a rank other than 0 under torchrun
        return 0
    print(f"wrote {args.out}/last.pt, best.pt, log.csv, curves.png, config.json")
    print(json.dumps(summary))
    return 0


def train_summary(cfg: TrainConfig, data: Path, out: Path, start: dict[str, Any]) -> dict[str, Any] | None:
    """Train (``start``: train's resume, device and start_from); rank 0's summary of the best validation, None on
    the other ranks."""
    from vpnav.train.loop import train

    result = train(cfg, data, out, **start)
    if result.rank != 0:
        return None
    best = result.best
    return {"iterations": result.iteration, "best_val_spl": round(best["spl"], 2),
            "best_val_sr": None if best["sr"] is None else round(best["sr"], 2), "best_iteration": best["iteration"]}


def _chosen_overrides(args: argparse.Namespace) -> list[str]:
    """The config overrides that `vpnav train`'s own options (not --set) stand for, checked."""
    from vpnav.errors import VpnavError

    if args.from_pretraining is not None and args.resume:
        raise VpnavError("--from-pretraining starts a new run; --resume continues one: pass one of them")
    from vpnav.train.config import setting_overrides

    chosen = []
    if args.setting:  # a resumed run keeps its model as saved
        chosen = [f"setting={args.setting}"] if args.resume else setting_overrides(args.setting)
    if args.init_from is not None:
        if args.resume or args.from_pretraining is not None:
            raise VpnavError("--init-from starts a new run from another's weights: not with --resume or "
                             "--from-pretraining")
        if not args.init_from.is_file():
            raise VpnavError(f"--init-from: no such checkpoint {args.init_from}")
        chosen.append(f"init_weights={args.init_from}")
    if args.waypoints is not None:
        if args.waypoints not in ("geometric", "truth") and not Path(args.waypoints).is_file():
            raise VpnavError(f"--waypoints: no such checkpoint {args.waypoints} (or say geometric or truth)")
        chosen.append(f"waypoints={args.waypoints}")
    return chosen


def run_waypoints(args: argparse.Namespace) -> int:
    from vpnav.errors import VpnavError
    from vpnav.train.config import apply_overrides
    from vpnav.train.waypoints import preset, resume_config, train_waypoints

    if args.device == "cuda":
        raise VpnavError("`vpnav train waypoints` trains on the CPU")
    if args.resume:
        cfg = resume_config(args.out, args.overrides, args.iters)
        if args.config is not None and args.config != cfg.preset:
            raise VpnavError(f"--resume: the run in {args.out} uses config {cfg.preset}, not {args.config}")
    else:
        cfg = preset(args.config or "small")
        cfg = apply_overrides(cfg, args.overrides + ([] if args.iters is None else [f"iters={args.iters}"]))
    result = train_waypoints(cfg, args.data, args.out, resume=args.resume, cache=args.cache)
    best = result.best
    print(f"wrote {args.out}/last.pt, best.pt, log.csv, config.json")
    print(json.dumps({"iterations": result.iteration, "best_val_recall": round(best["recall"], 2),
                      "best_val_precision": round(best["precision"], 2), "best_iteration": best["iteration"]}))
    return 0
