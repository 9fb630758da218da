"""`run_processes` (`vpnav train --processes`): N local ranks of one group, rank 0's result, a rank's error as one
line, and no rank left running when a rank or the launcher dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from vpnav.cli import main
from vpnav.errors import VpnavError
from vpnav.train.processes import run_processes


def _group_report(tag: str) -> dict:
    dist.init_process_group("gloo")
    total = torch.tensor([dist.get_rank() + 1.0])
    dist.all_reduce(total)
    report = {"tag": tag, "rank": dist.get_rank(), "world": dist.get_world_size(), "sum": total.item(),
              "local_rank": int(os.environ["LOCAL_RANK"])}
    dist.destroy_process_group()
    return report


def test_the_ranks_form_one_group_and_rank_zero_answers():
    assert run_processes(_group_report, ("x",), 3) == {"tag": "x", "rank": 0, "world": 3, "sum": 6.0,
                                                        "local_rank": 0}


def _refuse_on_rank_one(folder: str) -> None:
    if os.environ["RANK"] == "1":
        raise VpnavError("rank one refuses")
    time.sleep(120)  # as a rank waiting for the other in a collective would
    Path(folder, "rank0-finished").touch()


def _die_on_rank_one(folder: str) -> None:
    if os.environ["RANK"] == "1":
        os._exit(3)
    time.sleep(120)
    Path(folder, "rank0-finished").touch()


def test_an_error_in_one_rank_stops_the_others_and_reads_as_its_message(tmp_path):
    with pytest.raises(VpnavError, match="^rank one refuses$"):
        run_processes(_refuse_on_rank_one, (str(tmp_path),), 2)
    assert not (tmp_path / "rank0-finished").exists()


def test_a_rank_that_dies_is_named_with_its_exit_status(tmp_path):
    with pytest.raises(VpnavError, match="vpnav-rank-1 ended with exit status 3"):
        run_processes(_die_on_rank_one, (str(tmp_path),), 2)
    assert not (tmp_path / "rank0-finished").exists()


LAUNCHER = """
import os, sys, time
from pathlib import Path
from vpnav.train.processes import run_processes

def record(folder):
    Path(folder, os.environ["RANK"]).write_text(str(os.getpid()))
    time.sleep(120)

if __name__ == "__main__":
    run_processes(record, (sys.argv[1],), 2)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie waits for its reaper, it runs no more
        return f.read().split(") ")[-1][0] != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the ranks die with their parent on Linux")
def test_a_killed_launcher_leaves_no_rank_running(tmp_path):
    script = tmp_path / "launch.py"
    script.write_text(LAUNCHER)
    launcher = subprocess.Popen([sys.executable, str(script), str(tmp_path)],
                                env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    deadline = time.monotonic() + 60
    while not all((tmp_path / rank).exists() for rank in ("0", "1")):
        assert time.monotonic() < deadline and launcher.poll() is None, "the ranks did not start"
        time.sleep(0.1)
    time.sleep(0.2)  # the pid files are written; let their writes finish
    pids = [int((tmp_path / rank).read_text()) for rank in ("0", "1")]
    launcher.send_signal(signal.SIGKILL)
    launcher.wait()
    deadline = time.monotonic() + 30
    while any(_alive(pid) for pid in pids):
        assert time.monotonic() < deadline, "a rank outlived its killed launcher"
        time.sleep(0.1)


def test_processes_is_refused_where_it_cannot_apply(tmp_path, capsys, monkeypatch):
    data = tmp_path / "data"
    data.mkdir()
    assert main(["train", "waypoints", "--data", str(data), "--out", str(tmp_path / "run"), "--processes", "2"]) == 2
    assert "--processes are options of `vpnav train` (VPNet)" in capsys.readouterr().err
    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "run"), "--processes", "2"]) == 2
    assert "leave it out under torchrun" in capsys.readouterr().err
