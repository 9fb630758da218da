"""`vpnav serve`: the tap-to-navigate web page (vpnav.app) on uvicorn."""

from __future__ import annotations

import argparse
from pathlib import Path

from vpnav.cli.args import existing_dir, existing_file


def port_number(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a port number, got {text!r}") from None
    if not 0 < value < 65536:
        raise argparse.ArgumentTypeError(f"expected a port number in 1..65535, got {value}")
    return value


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser(
        "serve", help="the tap-to-navigate web page: draw a route on a floor map, watch an agent follow it",
        description="Serve the tap-to-navigate page for a dataset folder: choose a scene and floor, tap waypoints "
                    "(in the discrete setting they snap to viewpoints; in the continuous one, offered where the "
                    "data has scene meshes, they stay free points on the walkable area), see the prompt the agent "
                    "will read, and run the follower or a trained VPNet along it (a VPNet checkpoint in the "
                    "setting it was trained in). Binds to 127.0.0.1 unless --host says otherwise.")
    parser.add_argument("--data", type=existing_dir, required=True,
                        help="dataset folder (connectivity/, maps/; features.h5, scenes/ and occupancy/ when "
                             "present; occupancy grids missing there are built into it on first use)")
    parser.add_argument("--ckpt", type=existing_file, help="a VPNet checkpoint (RUN/best.pt) to offer as an agent: "
                        "of `vpnav train` in the discrete setting, of `vpnav train --setting ce` in the continuous one")
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine "
                        "only; 0.0.0.0 opens the page to the network)")
    parser.add_argument("--port", type=port_number, default=8000, help="TCP port (default 8000)")
    parser.add_argument("--collect", type=Path, help="folder that Export saves routes into, as the split "
                        "`collected` of a dataset folder that `vpnav eval [--setting ce] --data COLLECT` reads")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from vpnav.app.server import create_app
    from vpnav.app.service import TapService

    service = TapService(args.data, ckpt=args.ckpt, collect=args.collect)
    settings = "; ".join(f"{s}: {', '.join(service.agents(s))}, prompts at {service.prompt_sizes[s]} px"
                         for s in service.settings)
    print(f"vpnav serve: {len(service.floors)} scans of {args.data} ({settings}); open "
          f"http://{args.host}:{args.port}/")
    uvicorn.run(create_app(service), host=args.host, port=args.port, log_level="warning")
    return 0
