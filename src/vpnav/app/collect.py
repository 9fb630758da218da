"""Routes drawn on the page saved as episodes of a dataset folder that `vpnav eval` reads as the split `collected`.

The collect folder COLLECT (`vpnav serve --collect COLLECT`) is laid out as a dataset folder:

| path | content |
|---|---|
| `connectivity`, `maps` (and `features.h5`, `scenes` when the data has them) | links to the served data folder's |
| `R2R_collected.json` | the exported episodes (R2R schema; each record also keeps its raw `taps`) |
| `prompts/e_{S}/collected/` | `index.json` and `{path_id}_{k}.png`, the prompt images exactly as the page showed them |

so `vpnav eval --data COLLECT --split collected --agent AGENT --out OUT` scores an agent on human-drawn prompts
(eval reads the stored images: they are the prompts of `vpnav prompts build`'s layout). An episode's path is the
route joining the tapped viewpoints by shortest paths, its prompt the one drawn from the taps themselves. Every
file is written atomically, the images first and the episode file last, so an episode is listed only once its
prompt is there; one export runs at a time.
"""

from __future__ import annotations

import os
import re
import threading
from collections.abc import Callable
from pathlib import Path

import cv2

from vpnav.data.episodes import load_episodes
from vpnav.data.prompts import DEFAULT_FORM, INDEX_FILE, PrecomputedPrompts, prompt_dir
from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, check_output_path, read_json, remove_temporaries, write_json

SPLIT = "collected"
PATH_ID_PREFIX = "tap_"
LINKED = ("connectivity", "maps", "features.h5", "scenes")


class Collection:
    """The collect folder of one served data folder, its prompts drawn at `size` px (form e)."""

    def __init__(self, root: str | os.PathLike, data: str | os.PathLike, size: int):
        self.root = check_output_path(root, folder=True, what="collect folder")
        self.data = Path(data).resolve()
        self.size = size
        if self.root.resolve() == self.data:
            raise VpnavError(f"collect folder {root} is the data folder itself: choose another folder")
        self.root.mkdir(parents=True, exist_ok=True)
        for name in LINKED:
            self._link(name)
        self.prompts = prompt_dir(self.root, SPLIT, DEFAULT_FORM, size)
        self.episodes_file = self.root / f"R2R_{SPLIT}.json"
        others = sorted(p.parent.name for p in (self.root / "prompts").glob(f"*/{SPLIT}") if p != self.prompts)
        if others:
            raise VpnavError(f"collect folder {root} holds prompts drawn as {others[0]}, not "
                             f"{self.prompts.parent.name} (another checkpoint's prompt size): collect into another "
                             "folder")
        remove_temporaries(self.root)
        remove_temporaries(self.prompts)
        self._records: list[dict] = []
        if self.episodes_file.is_file():
            load_episodes(self.episodes_file)  # a damaged file is refused now, not at the next export
            self._records = read_json(self.episodes_file, "episode file")
            if not isinstance(self._records, list):
                raise VpnavError(f"episode file {self.episodes_file} is not a list of episodes: collect into another "
                                 "folder")
        self._index = self._read_index()
        self._lock = threading.Lock()

    def _link(self, name: str) -> None:
        target, link = self.data / name, self.root / name
        if not (target.exists() or link.is_symlink()):
            return
        if link.is_symlink() and link.resolve() == target.resolve():
            return
        if link.exists() or link.is_symlink():
            raise VpnavError(f"collect folder {self.root}: {name} is not a link to {target} (a folder collected "
                             "for another data folder?): collect into another folder")
        link.symlink_to(target, target_is_directory=target.is_dir())

    def _read_index(self) -> dict:
        if not (self.prompts / INDEX_FILE).is_file():
            return {"form": DEFAULT_FORM, "size": self.size, "split": SPLIT, "continuous": False, "episodes": {},
                    "skipped": {}}
        PrecomputedPrompts(self.prompts)  # a malformed index is refused now, not at the next export
        return read_json(self.prompts / INDEX_FILE, "prompt index")

    def count(self) -> int:
        """Episodes exported so far."""
        with self._lock:
            return len(self._records)

    def next_path_id(self) -> str:
        pattern = re.compile(rf"{PATH_ID_PREFIX}(\d+)")
        numbers = [int(m[1]) for r in self._records if (m := pattern.fullmatch(str(r.get("path_id"))))]
        return f"{PATH_ID_PREFIX}{max(numbers, default=0) + 1:04d}"

    def export(self, record: Callable[[str], dict], prompts: list) -> dict:
        """Save one episode, `record(path_id)` (its R2R record), and its prompt images under the next free
        path_id; returns what was written: {"path_id", "split", "episodes_file", "prompt_files"}."""
        with self._lock:
            path_id = self.next_path_id()
            episode = record(path_id)
            files = []
            for k, prompt in enumerate(prompts):
                path = self.prompts / f"{path_id}_{k}.png"
                with atomic_path(path) as tmp:
                    if not cv2.imwrite(str(tmp), cv2.cvtColor(prompt.image, cv2.COLOR_RGB2BGR)):
                        raise VpnavError(f"cannot write prompt image {path}")
                files.append({"file": path.name, "floor": prompt.floor})
            index = {**self._index, "episodes": {**self._index["episodes"], path_id: files}}
            write_json(self.prompts / INDEX_FILE, index)
            records = [*self._records, episode]
            write_json(self.episodes_file, records, indent=1)
            self._index, self._records = index, records
        return {"path_id": path_id, "split": SPLIT, "episodes_file": str(self.episodes_file),
                "prompt_files": [str(self.prompts / f["file"]) for f in files]}
