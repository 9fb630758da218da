"""File names made from ids, output-path checks and folder replacement (vpnav.fileio), and shortened values in
messages (vpnav.errors)."""

from __future__ import annotations

import pytest

from vpnav.errors import VpnavError, shorten
from vpnav.fileio import MAX_ID_BYTES, check_output_path, replace_dir, safe_name, staging_dir


@pytest.mark.parametrize("value", [7, "7", "5LpN3gDmAk7", "scan_12_3", ".hidden", "a..b", "é" * (MAX_ID_BYTES // 2),
                                   "x" * MAX_ID_BYTES])
def test_ids_that_name_one_file_pass_as_text(value):
    assert safe_name(value) == str(value)


@pytest.mark.parametrize(("value", "message"), [
    ("", "cannot name a file"),
    (".", "cannot name a file"),
    ("..", "cannot name a file"),
    ("../../escaped", "would leave its folder"),
    ("/tmp/escaped", "would leave its folder"),
    ("a\\b", "would leave its folder"),
    ("two\nlines", "control character"),
    ("nul\0", "control character"),
    ("\ud800", "not valid Unicode"),
    ("x" * (MAX_ID_BYTES + 1), f"201 bytes long; an id has at most {MAX_ID_BYTES}"),
    ("é" * (MAX_ID_BYTES // 2 + 1), "202 bytes long"),
])
def test_ids_that_cannot_name_one_file_are_refused(value, message):
    with pytest.raises(VpnavError, match=message) as caught:
        safe_name(value, "path_id")
    assert str(caught.value).startswith("path_id ")


def test_a_huge_id_is_quoted_short():
    with pytest.raises(VpnavError) as caught:
        safe_name("y" * 100_000)
    assert len(str(caught.value)) < 150 and "y" * 60 + "..." in str(caught.value)


def test_shorten_cuts_long_values_only():
    assert shorten(12) == "12"
    assert shorten("a" * 60) == "a" * 60
    assert shorten("a" * 61) == "a" * 60 + "..."
    assert shorten("abcdef", 3) == "abc..."


def test_output_paths_are_checked_for_their_kind(tmp_path):
    file = tmp_path / "file"
    file.write_text("keep")
    assert check_output_path(tmp_path / "new" / "deeper", folder=True) == tmp_path / "new" / "deeper"
    assert check_output_path(tmp_path, folder=True) == tmp_path
    assert check_output_path(file, folder=False) == file
    with pytest.raises(VpnavError, match="out .*file is not a folder"):
        check_output_path(file, folder=True, what="out")
    with pytest.raises(VpnavError, match="is a folder, not a file"):
        check_output_path(tmp_path, folder=False)
    for folder in (True, False):
        with pytest.raises(VpnavError, match=r"file/a/b: .*file is not a folder"):
            check_output_path(file / "a" / "b", folder=folder)
    assert file.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.parametrize("old", ["folder", "file", None])
def test_replace_dir_puts_the_new_folder_in_place_of_anything(tmp_path, old):
    target = tmp_path / "target"
    if old == "folder":
        target.mkdir()
        (target / "stale.png").write_text("old")
    elif old == "file":
        target.write_text("old")
    with staging_dir(target) as staging:
        (staging / "new.png").write_text("new")
        replace_dir(staging, target)
    assert [p.name for p in target.iterdir()] == ["new.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["target"]  # no temporary or old copy left
    plain = tmp_path / "plain"
    plain.mkdir()
    assert target.stat().st_mode == plain.stat().st_mode  # the mode of a plain mkdir, not mkdtemp's 0700


def test_a_failed_staging_folder_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError):
        with staging_dir(tmp_path / "target") as staging:
            (staging / "half.png").write_text("half")
            raise RuntimeError("drawing failed")
    assert list(tmp_path.iterdir()) == []
