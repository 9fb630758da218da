"""Atomic file writes and small JSON helpers shared by every stage."""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from vpnav.errors import VpnavError


def _default_file_mode() -> int:
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


_FILE_MODE = _default_file_mode()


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


def read_json(path: str | os.PathLike, what: str = "file") -> Any:
    """Read JSON, turning a missing or malformed file into a one-line VpnavError."""
    path = Path(path)
    if not path.is_file():
        raise VpnavError(f"{what} not found: {path}")
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise VpnavError(f"{what} {path} is not valid JSON: {e}") from None
