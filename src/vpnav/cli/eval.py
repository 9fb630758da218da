"""`vpnav eval`: run an agent over a split and write predictions, metrics, a table and trajectory pictures."""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vpnav.cli.args import existing_dir, existing_file, non_negative_int, positive_int

if TYPE_CHECKING:
    from vpnav.models.policy import NavigationPolicy
    from vpnav.train.config import TrainConfig

FORM_CHOICES = ("a", "b", "c", "d", "e")


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "eval", help="run an agent (random, oracle, follower, ...) over a split and score it",
        description="Run an agent over the episodes of a split in the discrete environment. Writes OUT/preds.json "
                    "(R2R submission format), OUT/metrics_per_episode.json, OUT/metrics.md and "
                    "OUT/trajectories/{path_id}.png, replacing an earlier evaluation's (other files in OUT stay); "
                    "the last line of output is one JSON object of the averages. `vpnav eval waypoints --data DIR "
                    "[--ckpt RUN/best.pt] --out OUT` scores the waypoint predictor and the geometric baseline on "
                    "sampled positions of a split (default val_unseen) instead: OUT/waypoints.json and "
                    "OUT/waypoints.md.")
    parser.add_argument("what", nargs="?", choices=("agent", "waypoints"), default="agent",
                        help="what to evaluate: an agent (default) or the waypoint predictors")
    parser.add_argument("--setting", choices=("discrete", "ce"), default="discrete",
                        help="discrete (graph moves, R2R_{split}.json) or ce, the continuous setting (low-level "
                             "actions on the meshes, R2R-CE_{split}.json.gz)")
    parser.add_argument("--data", type=existing_dir, help="a dataset folder (VPN-Synth layout)")
    parser.add_argument("--split", help="split name: episodes from DIR/R2R_{split}.json")
    parser.add_argument("--agent", help="agent name (random, oracle, follower, ...); required for agents")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--compass", action=argparse.BooleanOptionalAction, default=None,
                        help="give the agent its absolute heading (default: as a vpnet checkpoint was trained, "
                             "else off)")
    parser.add_argument("--noise", help="prompt noise: salt-pepper:P, drop-first or jitter:SIGMA (comma-separated)")
    parser.add_argument("--shuffle-prompts", action="store_true",
                        help="the control of prompt reading: give every episode another episode's prompt (of the "
                             "same scan where it has another); discrete setting")
    parser.add_argument("--form", choices=FORM_CHOICES, default="e", help="prompt form (default e: lines only)")
    parser.add_argument("--size", type=positive_int, help="prompt image side in pixels (default: the size a vpnet "
                        "checkpoint was trained at, else 224)")
    parser.add_argument("--connectivity", type=existing_dir, help="graphs folder (default DIR/connectivity)")
    parser.add_argument("--episodes", type=existing_file, help="R2R-schema episode file (default DIR/R2R_{split}.json)")
    parser.add_argument("--maps", type=existing_dir, help="LED-layout map folder (default DIR/maps)")
    parser.add_argument("--batch", type=positive_int, default=32, help="episodes run together (default 32)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pictures", type=non_negative_int, default=8, help="trajectory pictures (default 8)")
    parser.add_argument("--max-steps", type=positive_int,
                        help="moves before a forced stop (default 15; ce: low-level actions, default 500)")
    parser.add_argument("--gt", type=existing_file,
                        help="ce: dense ground-truth file (default DIR/{split}_gt.json.gz)")
    parser.add_argument("--view-size", type=positive_int, help="ce: pixels per side of the 12 views (default: the "
                        "vpnet checkpoint's, else 64); waypoints: the size the panoramas are rendered at before "
                        "the predictors (default: the one the predictor trained on, else 64)")
    parser.add_argument("--ckpt", type=existing_file, help="checkpoint of a trained agent (vpnet), or of the waypoint "
                        "predictor (waypoints)")
    parser.add_argument("--route-turns", type=int, choices=(1, 2, 4), help="vpnet: decode the drawn route from "
                        "the prompt turned by 1, 2 or 4 quarter turns, averaging the reader's scores (default: as "
                        "the checkpoint trained)")
    parser.add_argument("--prompt-repair", action=argparse.BooleanOptionalAction, help="vpnet: mend the prompt's "
                        "salt-and-pepper pixels before encoding, or not (default: as the checkpoint trained)")
    parser.add_argument("--undrawn-start-angle", type=float, metavar="DEG", help="vpnet, with the compass: search "
                        "where the drawn route begins (the start, or a neighbour of it when its first arrow is "
                        "missing), an arrow fitting a move within DEG degrees; 0 turns it off (default: the "
                        "checkpoint's)")
    parser.add_argument("--waypoints", metavar="SOURCE", help="ce, vpnet and teacher: the waypoint source, "
                        "geometric, truth or a checkpoint of `vpnav train waypoints` (vpnet's default: the one the "
                        "checkpoint trained with; the teacher's: geometric)")
    parser.add_argument("--per-scene", type=positive_int, help="waypoints: samples per scene (default: as the "
                        "checkpoint validated, else 48)")
    parser.set_defaults(func=run)


def command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this evaluation: every option given or defaulted, flags when set."""
    words = ["vpnav", "eval"]
    if args.setting != "discrete":
        words += ["--setting", args.setting]
    for name in ("data", "split", "connectivity", "episodes", "gt", "maps", "agent", "ckpt", "route_turns",
                 "undrawn_start_angle", "waypoints", "noise", "form", "size", "batch", "seed", "max_steps", "view_size",
                 "pictures", "out"):
        value = getattr(args, name)
        if value is not None:
            words += [f"--{name.replace('_', '-')}", str(value)]
    if args.prompt_repair is not None:
        words.append("--prompt-repair" if args.prompt_repair else "--no-prompt-repair")
    if args.compass:
        words.append("--compass")
    if args.shuffle_prompts:
        words.append("--shuffle-prompts")
    return shlex.join(words)


def run(args: argparse.Namespace) -> int:
    from vpnav.errors import VpnavError

    if args.what == "waypoints":
        return run_waypoints(args)
    if args.agent is None:
        raise VpnavError("--agent is required (random, oracle, follower, ...)")
    if args.per_scene is not None:
        raise VpnavError("--per-scene is an option of `vpnav eval waypoints`")
    for name, value in (("route-turns", args.route_turns), ("prompt-repair", args.prompt_repair),
                        ("undrawn-start-angle", args.undrawn_start_angle)):
        if value is not None and (args.agent != "vpnet" or args.ckpt is None):
            raise VpnavError(f"--{name} is an option of the vpnet agent with a checkpoint (--ckpt)")
    if args.setting == "ce":
        if args.shuffle_prompts:
            raise VpnavError("--shuffle-prompts is an option of the discrete setting")
        return run_continuous(args)
    if args.waypoints is not None:
        raise VpnavError("--waypoints is an option of the continuous setting (--setting ce)")
    from vpnav.data.prompts import DEFAULT_SIZE
    from vpnav.eval.runner import EvalConfig, evaluate
    from vpnav.fileio import check_output_path

    check_output_path(args.out, folder=True, what="output folder")  # before the checkpoint is read
    size, compass, options = DEFAULT_SIZE, False, {"ckpt": args.ckpt} if args.ckpt else {}
    if args.agent == "vpnet" and args.ckpt:  # read once: the policy, and the prompt size and compass it trained with
        policy, trained = load_vpnet(args, "discrete")
        size, compass, options = trained.model.image_size, trained.compass, {"policy": policy}
    args.size = size if args.size is None else args.size
    args.compass = compass if args.compass is None else args.compass
    args.max_steps = 15 if args.max_steps is None else args.max_steps
    cfg = EvalConfig(agent=args.agent, out=args.out, data=args.data, split=args.split,
                     connectivity=args.connectivity, episodes=args.episodes, maps=args.maps, compass=args.compass,
                     noise=args.noise, form=args.form, size=args.size, batch=args.batch, seed=args.seed,
                     pictures=args.pictures, max_steps=args.max_steps, agent_options=options,
                     command=command_line(args), shuffle_prompts=args.shuffle_prompts)
    averages = evaluate(cfg)
    print(f"wrote {args.out}/preds.json, metrics_per_episode.json, metrics.md, trajectories/")
    print(json.dumps({key: round(value, 4) for key, value in averages.items()}))
    return 0


def run_continuous(args: argparse.Namespace) -> int:
    import torch

    from vpnav.data.prompts import DEFAULT_SIZE
    from vpnav.env.continuous import DEFAULT_MAX_STEPS, DEFAULT_VIEW_SIZE
    from vpnav.errors import VpnavError
    from vpnav.eval.runner_ce import ContinuousEvalConfig, evaluate_continuous
    from vpnav.fileio import check_output_path
    from vpnav.render.raycast import set_render_threads

    check_output_path(args.out, folder=True, what="output folder")
    set_render_threads(torch.get_num_threads())
    for name in ("connectivity", "maps"):
        if getattr(args, name) is not None:
            raise VpnavError(f"--{name} is not an option of the continuous setting (it reads DIR/scenes and DIR/maps)")
    if args.data is None:
        raise VpnavError("the continuous setting needs --data DIR (its scenes, occupancy grids and maps)")
    if args.ckpt is not None and args.agent != "vpnet":
        raise VpnavError("--ckpt is an option of the vpnet agent")
    if args.waypoints is not None and args.agent not in ("vpnet", "teacher"):
        raise VpnavError("--waypoints is an option of the vpnet and teacher agents")
    size, compass = DEFAULT_SIZE, False
    options: dict[str, Any] = {}
    if args.agent in ("teacher", "vpnet"):  # the agents of the topological map
        from vpnav.train.loop import waypoint_source
    if args.agent == "teacher":
        options = {"waypoints": waypoint_source(args.waypoints or "geometric")}
    if args.agent == "vpnet":
        if args.ckpt is None:
            raise VpnavError("the vpnet agent needs a checkpoint of `vpnav train --setting ce` (--ckpt RUN/best.pt)")
        policy, trained = load_vpnet(args, "ce")
        args.waypoints = trained.waypoints if args.waypoints is None else args.waypoints
        size, compass = trained.model.image_size, trained.compass
        args.view_size = trained.view_size if args.view_size is None else args.view_size
        options = {"policy": policy, "waypoints": waypoint_source(args.waypoints),
                   "high_level_steps": trained.max_steps}
    args.size = size if args.size is None else args.size
    args.compass = compass if args.compass is None else args.compass
    args.max_steps = DEFAULT_MAX_STEPS if args.max_steps is None else args.max_steps
    args.view_size = DEFAULT_VIEW_SIZE if args.view_size is None else args.view_size
    cfg = ContinuousEvalConfig(agent=args.agent, out=args.out, data=args.data, split=args.split,
                               episodes=args.episodes, gt=args.gt, compass=args.compass, noise=args.noise,
                               form=args.form, size=args.size, batch=args.batch, seed=args.seed,
                               pictures=args.pictures, max_steps=args.max_steps, view_size=args.view_size,
                               agent_options=options, command=command_line(args))
    averages = evaluate_continuous(cfg)
    print(f"wrote {args.out}/preds.json, metrics_per_episode.json, metrics.md, trajectories/")
    print(json.dumps({key: round(value, 4) for key, value in averages.items()}))
    return 0


def load_vpnet(args: argparse.Namespace, setting: str) -> tuple[NavigationPolicy, TrainConfig]:
    """The policy of ``args.ckpt`` with the command's inference options (--route-turns, --prompt-repair,
    --undrawn-start-angle) and its training config; a VpnavError when it was trained in the other setting."""
    from vpnav.errors import VpnavError
    from vpnav.train.checkpoint import load_for_inference

    policy, trained = load_for_inference(args.ckpt, route_turns=args.route_turns, prompt_repair=args.prompt_repair,
                                         undrawn_start_angle=args.undrawn_start_angle)
    if trained.setting != setting:
        other = "with --setting ce" if trained.setting == "ce" else "without --setting ce"
        raise VpnavError(f"{args.ckpt} was trained in the {'continuous' if trained.setting == 'ce' else 'discrete'} "
                         f"setting: evaluate it {other}")
    return policy, trained


def run_waypoints(args: argparse.Namespace) -> int:
    import torch

    from vpnav.errors import VpnavError
    from vpnav.eval.waypoints import (
        TRUTH_NOTE,
        TRUTH_ROW,
        TrueWaypoints,
        WaypointSource,
        evaluate_predictor,
        load_samples,
        score_by_kind,
        waypoint_table,
    )
    from vpnav.fileio import atomic_path, check_output_path, write_json
    from vpnav.models.waypoints import GeometricWaypoints, WaypointConfig
    from vpnav.render.raycast import set_render_threads
    from vpnav.train.waypoints import WaypointTrainConfig, load_waypoint_checkpoint, load_waypoint_predictor

    check_output_path(args.out, folder=True, what="output folder")
    set_render_threads(torch.get_num_threads())
    if args.data is None:
        raise VpnavError("`vpnav eval waypoints` needs --data DIR (its scenes, occupancy grids and graphs)")
    trained = load_waypoint_checkpoint(args.ckpt)["config"] if args.ckpt else WaypointTrainConfig()
    split = args.split or "val_unseen"
    spec = trained.spec(split)
    spec.per_scene = args.per_scene or spec.per_scene
    samples = load_samples(args.data, spec, WaypointConfig())
    predictors: dict[str, WaypointSource] = {"geometric baseline": GeometricWaypoints()}
    if args.ckpt:
        predictors = {f"learned ({args.ckpt})": load_waypoint_predictor(args.ckpt), **predictors}
    render_size = args.view_size or spec.render_size
    rows = {name: evaluate_predictor(p, args.data, samples, render_size) for name, p in predictors.items()}
    rows[TRUTH_ROW] = score_by_kind(TrueWaypoints.sample_waypoints(samples), samples)
    command = shlex.join(["vpnav", "eval", "waypoints", "--data", str(args.data), "--split", split,
                          *(["--ckpt", str(args.ckpt)] if args.ckpt else []), "--per-scene", str(spec.per_scene),
                          "--view-size", str(render_size), "--out", str(args.out)])
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "waypoints.json", {"command": command, "samples": len(samples), "rows": rows}, indent=1)
    lines = [f"`{command}` ({len(samples)} samples of {split}, {int(samples.at_viewpoint.sum())} at viewpoints)", "",
             *waypoint_table(rows), "", TRUTH_NOTE]
    with atomic_path(args.out / "waypoints.md") as tmp:
        tmp.write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out}/waypoints.json, waypoints.md")
    print(json.dumps({name: {k: round(v, 2) for k, v in r["all"].items()} for name, r in rows.items()}))
    return 0
