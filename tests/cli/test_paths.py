"""Every command that writes to --out (or --per-episode) refuses, in one line and before any work, an output path it
cannot use; ids given on the command line cannot reach outside their folders."""

from __future__ import annotations

from pathlib import Path

import pytest

from vpnav.cli import main

# argv before the output option, and whether the output is a folder
COMMANDS = {
    "eval": (["eval", "--data", "{data}", "--split", "val", "--agent", "oracle", "--out"], True),
    "prompts build": (["prompts", "build", "--data", "{data}", "--split", "val", "--out"], True),
    "prompts show": (["prompts", "show", "--data", "{data}", "--split", "val", "--episode", "1", "--out"], False),
    "prompts schematic": (["prompts", "schematic", "--connectivity", "{data}", "--out"], True),
    "render": (["render", "--data", "{data}", "--scan", "s", "--viewpoint", "v", "--out"], False),
    "metrics": (["metrics", "--connectivity", "{data}", "--episodes", "{file}", "--preds", "{file}",
                 "--per-episode"], False),
    "synth build": (["synth", "build", "--out"], True),
    "train": (["train", "--data", "{data}", "--out"], True),
    "ablate": (["ablate", "--data", "{data}", "--split", "val", "--out"], True),
    "demo": (["demo", "--out"], True),
}


def tree(root: Path) -> dict[str, str | None]:
    return {p.relative_to(root).as_posix(): p.read_text() if p.is_file() else None for p in root.rglob("*")}


@pytest.mark.parametrize("below_a_file", [False, True], ids=["wrong kind", "below a file"])
@pytest.mark.parametrize("command", list(COMMANDS))
def test_an_output_path_that_cannot_be_written_is_refused_first(tmp_path, capsys, command, below_a_file):
    argv, folder = COMMANDS[command]
    data, file = tmp_path / "data", tmp_path / "file.json"
    data.mkdir()
    file.write_text("[]")
    if below_a_file:
        out, message = file / "sub", f"{file} is not a folder"
    elif folder:
        out, message = file, f"{file} is not a folder"
    else:
        out, message = data, f"{data} is a folder, not a file"
    before = tree(tmp_path)
    code = main([a.format(data=data, file=file) for a in argv] + [str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and err.startswith(f"vpnav {command.split()[0]}: error: ") and message in err
    assert tree(tmp_path) == before


def test_render_refuses_a_scan_id_that_cannot_name_a_file(tmp_path, capsys):
    for name in ("scenes", "connectivity"):
        (tmp_path / name).mkdir()
    for scan, message in (("s" * 300, f"scan '{'s' * 60}...' is 300 bytes long"),
                          ("../../outside", "scan '../../outside' would leave its folder")):
        code = main(["render", "--data", str(tmp_path), "--scan", scan, "--viewpoint", "v",
                     "--out", str(tmp_path / "pano.png")])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1 and message in err
    assert not (tmp_path / "pano.png").exists()
