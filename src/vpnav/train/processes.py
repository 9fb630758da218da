"""Run a function in N local processes that form one process group, as `torchrun --standalone` would."""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import socket
import sys
from collections.abc import Callable, Sequence
from multiprocessing.connection import wait
from typing import Any

from vpnav.errors import VpnavError


def under_torchrun() -> bool:
    """Whether this process is one rank of a group some launcher started (torchrun, or ``run_processes``)."""
    return int(os.environ.get("WORLD_SIZE", "1")) > 1


def run_processes(function: Callable[..., Any], args: tuple, processes: int) -> Any:
    """``function(*args)`` in ``processes`` fresh processes, ranks 0 .. processes-1 of one group on this machine
    (the rendezvous variables torchrun sets, on a free local port); returns rank 0's result. A VpnavError in any
    rank is raised here with its message (rank 0's first); a rank that dies otherwise stops the others and
    raises a VpnavError naming its exit status. The ranks die with this process (Linux), so a killed launch
    leaves no rank writing."""
    if processes < 1:
        raise VpnavError(f"processes must be at least 1, got {processes}")
    context = multiprocessing.get_context("spawn")
    results = context.SimpleQueue()
    port = _free_port()
    ranks = [context.Process(target=_rank_main, args=(function, args, rank, processes, port, results),
                             name=f"vpnav-rank-{rank}") for rank in range(processes)]
    for process in ranks:
        process.start()
    try:
        failed = _wait_for(ranks)
    finally:
        for process in ranks:
            if process.is_alive():
                process.terminate()
            process.join()
    reports: dict[int, tuple[str, Any]] = {}
    while not results.empty():
        rank, kind, value = results.get()
        reports[rank] = (kind, value)
    errors = [reports[rank][1] for rank in sorted(reports) if reports[rank][0] == "error"]
    if errors:
        raise VpnavError(errors[0])
    if failed is not None:
        raise VpnavError(f"training process {failed.name} ended with exit status {failed.exitcode}")
    if 0 not in reports:
        raise VpnavError("rank 0 ended without a result")
    return reports[0][1]


def _wait_for(ranks: Sequence[multiprocessing.process.BaseProcess]) -> multiprocessing.process.BaseProcess | None:
    """Wait until every rank has ended, or until one ends with a non-zero status (returned)."""
    running = list(ranks)
    while running:
        ended = wait([process.sentinel for process in running])
        for process in [p for p in running if p.sentinel in ended]:
            process.join()
            running.remove(process)
            if process.exitcode != 0:
                return process
    return None


def _rank_main(function: Callable[..., Any], args: tuple, rank: int, world: int, port: int,
               results: Any) -> None:
    _die_with_parent()
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    try:
        value = function(*args)
    except VpnavError as e:
        results.put((rank, "error", str(e)))
        sys.exit(2)
    except KeyboardInterrupt:
        sys.exit(130)
    results.put((rank, "result", value if rank == 0 else None))


def _die_with_parent() -> None:
    """Ask Linux to kill this process when its parent dies (PR_SET_PDEATHSIG); elsewhere nothing."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    pr_set_pdeathsig = 1
    libc.prctl(pr_set_pdeathsig, signal.SIGKILL)
    if os.getppid() == 1:  # the parent died before the request took effect
        os._exit(1)


def _free_port() -> int:
    """A TCP port on 127.0.0.1 free now, for a group's rendezvous."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
