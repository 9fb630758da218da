"""Atomic file writes, output-path checks, file names made from ids and small JSON helpers shared by every stage."""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from vpnav.errors import VpnavError, shorten


def _umask() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return umask


_UMASK = _umask()
_FILE_MODE = 0o666 & ~_UMASK  # the modes a plain open() and mkdir() give
_DIR_MODE = 0o777 & ~_UMASK

MAX_ID_BYTES = 200
"""The longest id (in UTF-8 bytes) that may name a file: with a suffix and a temporary prefix it stays under the
255 bytes a file name may have."""


def safe_name(value: object, what: str = "id") -> str:
    """`value` (an episode or scan id) as text fit to name one file inside a folder, or a one-line VpnavError:
    empty, '.', '..', a path separator, a control character, or more than MAX_ID_BYTES bytes. Every path made
    from an id goes through it, so an id can never leave its folder."""
    text = str(value)
    if text in ("", ".", ".."):
        raise VpnavError(f"{what} {text!r} cannot name a file")
    if "/" in text or "\\" in text:
        raise VpnavError(f"{what} {shorten(text)!r} would leave its folder: an id may not hold '/' or '\\'")
    if any(ord(c) < 32 or ord(c) == 127 for c in text):
        raise VpnavError(f"{what} {shorten(text)!r} holds a control character")
    try:
        size = len(text.encode("utf-8"))
    except UnicodeEncodeError:
        raise VpnavError(f"{what} {shorten(text)!r} is not valid Unicode") from None
    if size > MAX_ID_BYTES:
        raise VpnavError(f"{what} {shorten(text)!r} is {size} bytes long; an id has at most {MAX_ID_BYTES}")
    return text


def check_output_path(path: str | os.PathLike, folder: bool, what: str = "output") -> Path:
    """Refuse, before any work, an output path that cannot be written: a file where a folder is wanted (or the
    reverse), or a path below a file. Returns the path."""
    path = Path(path)
    above = next((p for p in path.parents if p.exists() or p.is_symlink()), None)
    if above is not None and not above.is_dir():
        raise VpnavError(f"{what} {path}: {above} is not a folder")
    if folder and (path.exists() or path.is_symlink()) and not path.is_dir():
        raise VpnavError(f"{what} {path} is not a folder")
    if not folder and path.is_dir():
        raise VpnavError(f"{what} {path} is a folder, not a file")
    return path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside `path`; it is renamed onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, _FILE_MODE)  # mkstemp creates 0600; give the file the mode a plain open() would
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


@contextlib.contextmanager
def staging_dir(target: str | os.PathLike) -> Iterator[Path]:
    """Yield a new empty folder beside `target` to fill; whatever replace_dir did not move onto `target` is removed
    at the end, so a failure leaves nothing behind."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent))
    os.chmod(staging, _DIR_MODE)  # mkdtemp creates 0700
    try:
        yield staging
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def replace_dir(new: str | os.PathLike, target: str | os.PathLike) -> None:
    """Put the folder `new` at `target` by two renames, then delete what was at `target` (a folder or a file)."""
    new, target = Path(new), Path(target)
    old = new.with_name(new.name + ".old")
    if target.exists() or target.is_symlink():
        target.rename(old)
    new.rename(target)
    remove_path(old)


def remove_path(path: str | os.PathLike) -> None:
    """Delete a file or a folder tree; nothing when absent."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


# atomic_path's temporary beside NAME: "." NAME "." 8 characters of mkstemp ".tmp" NAME's suffix.
_TEMPORARY = re.compile(r"\.(?P<name>.+)\.[a-z0-9_]{8}\.tmp(?P<suffix>(\.[^.]*)?)")


def is_temporary(path: str | os.PathLike) -> bool:
    """Whether ``path`` is named as atomic_path names its temporaries."""
    match = _TEMPORARY.fullmatch(Path(path).name)
    return match is not None and match["suffix"] == Path(match["name"]).suffix


def remove_temporaries(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporaries of atomic_path in ``folder`` (not below it), which a killed writer leaves behind;
    returns them. Call it on a folder the caller alone writes, before it writes there."""
    folder = Path(folder)
    stale = sorted(p for p in folder.glob(".*") if p.is_file() and is_temporary(p)) if folder.is_dir() else []
    for path in stale:
        path.unlink()
    return stale


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = None) -> None:
    """Write `obj` as JSON atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=indent)


def read_json(path: str | os.PathLike, what: str = "file",
              object_pairs_hook: Callable[[list[tuple[str, Any]]], Any] | None = None) -> Any:
    """Read JSON, turning a missing or malformed file into a one-line VpnavError; `object_pairs_hook` as in
    json.load (to see a key given twice)."""
    path = Path(path)
    if not path.is_file():
        raise VpnavError(f"{what} not found: {path}")
    try:
        with open(path) as f:
            return json.load(f, object_pairs_hook=object_pairs_hook)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise VpnavError(f"{what} {path} is not valid JSON: {e}") from None
