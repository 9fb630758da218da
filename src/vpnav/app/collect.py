"""Routes drawn on the page saved as episodes of a dataset folder that `vpnav eval` reads as the split `collected`.

The collect folder COLLECT (`vpnav serve --collect COLLECT`) is laid out as a dataset folder:

| path | content |
|---|---|
| `connectivity`, `maps` (`features.h5`, `scenes`, `occupancy` when the data has them) | links to the data's |
| `R2R_collected.json` | the discrete setting's episodes (R2R schema; each record also keeps its raw `taps`) |
| `prompts/e_{S}/collected/` | `index.json` and `{path_id}_{k}.png`, their prompts exactly as the page showed them |
| `R2R-CE_collected.json.gz` | the continuous setting's episodes (R2R-CE schema; each also keeps its raw `taps`) |
| `collected_gt.json.gz` | their dense ground truth: the taps joined by the grid's geodesics, every 0.25 m |
| `prompts/ce_e_{S}/collected/` | their prompt images, in the layout of `vpnav prompts build --continuous` |

so `vpnav eval --data COLLECT --split collected --agent AGENT --out OUT` scores an agent on the human-drawn
prompts of the discrete setting and `vpnav eval --setting ce --data COLLECT --split collected ...` on those of
the continuous one (eval reads the stored images: they are the prompts of `vpnav prompts build`'s layout). A
discrete episode's path is the route joining the tapped viewpoints by shortest paths, a continuous one's
reference path the tapped points on the walkable area; the prompt is the one drawn from the taps themselves.
Episode ids (`tap_0001`, ...) are unique across both settings. Every file is written atomically, the images
first, the ground truth next and the episode file last, so an episode is listed only once everything it needs
is there; one export runs at a time.
"""

from __future__ import annotations

import os
import re
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import cv2

from vpnav.data.episodes import (
    GroundTruth,
    load_continuous_episodes,
    load_episodes,
    load_ground_truth,
    read_json_any,
    save_ground_truth,
    write_json_any,
)
from vpnav.data.prompts import DEFAULT_FORM, INDEX_FILE, PrecomputedPrompts, PromptImage, prompt_dir
from vpnav.errors import VpnavError
from vpnav.fileio import atomic_path, check_output_path, read_json, remove_temporaries, write_json

SPLIT = "collected"
PATH_ID_PREFIX = "tap_"
LINKED = ("connectivity", "maps", "features.h5", "scenes", "occupancy")
CONTINUOUS = "continuous"


@dataclass
class _Part:
    """One setting's share of the collect folder: its episode file, its prompts (and their index) and, in the
    continuous setting, its ground-truth file; the records and ground truth written so far."""

    episodes_file: Path
    prompts: Path
    size: int
    ground_truth_file: Path | None
    records: list[dict] = field(default_factory=list)
    index: dict = field(default_factory=dict)
    ground_truth: dict[int | str, GroundTruth] = field(default_factory=dict)


class Collection:
    """The collect folder of one served data folder, its prompts drawn at `sizes[setting]` px (form e)."""

    def __init__(self, root: str | os.PathLike, data: str | os.PathLike, sizes: Mapping[str, int]):
        self.root = check_output_path(root, folder=True, what="collect folder")
        self.data = Path(data).resolve()
        if self.root.resolve() == self.data:
            raise VpnavError(f"collect folder {root} is the data folder itself: choose another folder")
        self.root.mkdir(parents=True, exist_ok=True)
        for name in LINKED:
            self._link(name)
        self.parts = {
            "discrete": _Part(self.root / f"R2R_{SPLIT}.json", prompt_dir(self.root, SPLIT, DEFAULT_FORM,
                                                                          sizes["discrete"]), sizes["discrete"], None),
            CONTINUOUS: _Part(self.root / f"R2R-CE_{SPLIT}.json.gz",
                              prompt_dir(self.root, SPLIT, DEFAULT_FORM, sizes[CONTINUOUS], continuous=True),
                              sizes[CONTINUOUS], self.root / f"{SPLIT}_gt.json.gz"),
        }
        ours = {part.prompts for part in self.parts.values()}
        others = sorted(p.parent.name for p in (self.root / "prompts").glob(f"*/{SPLIT}") if p not in ours)
        if others:
            wanted = " and ".join(part.prompts.parent.name for part in self.parts.values())
            raise VpnavError(f"collect folder {root} holds prompts drawn as {others[0]}, not {wanted} (another "
                             "checkpoint's prompt size): collect into another folder")
        remove_temporaries(self.root)
        for setting, part in self.parts.items():
            remove_temporaries(part.prompts)
            self._read(setting, part)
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

    def _read(self, setting: str, part: _Part) -> None:
        """What an earlier server exported in `setting`; a damaged file is refused now, not at the next export."""
        if part.episodes_file.is_file():
            if setting == CONTINUOUS:
                load_continuous_episodes(part.episodes_file)
                records = read_json_any(part.episodes_file, "R2R-CE episode file")["episodes"]
            else:
                load_episodes(part.episodes_file)
                records = read_json(part.episodes_file, "episode file")
                if not isinstance(records, list):
                    raise VpnavError(f"episode file {part.episodes_file} is not a list of episodes: collect into "
                                     "another folder")
            part.records = records
        if part.ground_truth_file is not None and part.ground_truth_file.is_file():
            part.ground_truth = {key: gt for key, gt in load_ground_truth(part.ground_truth_file).items()}
        part.index = {"form": DEFAULT_FORM, "size": part.size, "split": SPLIT,
                      "continuous": setting == CONTINUOUS, "episodes": {}, "skipped": {}}
        if (part.prompts / INDEX_FILE).is_file():
            PrecomputedPrompts(part.prompts)  # a malformed index is refused now
            part.index = read_json(part.prompts / INDEX_FILE, "prompt index")

    def count(self, setting: str = "discrete") -> int:
        """Episodes exported so far in `setting`."""
        with self._lock:
            return len(self.parts[setting].records)

    def next_path_id(self) -> str:
        pattern = re.compile(rf"{PATH_ID_PREFIX}(\d+)")
        ids = [r.get("path_id", r.get("episode_id")) for part in self.parts.values() for r in part.records]
        numbers = [int(m[1]) for key in ids if (m := pattern.fullmatch(str(key)))]
        return f"{PATH_ID_PREFIX}{max(numbers, default=0) + 1:04d}"

    def export(self, setting: str, record: Callable[[str], dict], prompts: list[PromptImage],
               ground_truth: GroundTruth | None = None) -> dict:
        """Save one episode of `setting`, `record(path_id)` (its R2R or R2R-CE record), its prompt images and,
        in the continuous setting, its dense `ground_truth` under the next free path_id; returns what was
        written: {"path_id", "setting", "split", "episodes_file", "prompt_files"} (and "ground_truth_file")."""
        part = self.parts[setting]
        if (part.ground_truth_file is None) != (ground_truth is None):
            raise VpnavError(f"an episode of the {setting} setting is exported "
                             f"{'without' if ground_truth is None else 'with'} a dense ground truth")
        with self._lock:
            if setting == CONTINUOUS:
                self._link("occupancy")  # built since the server started, on the scan's first continuous route
            path_id = self.next_path_id()
            episode = record(path_id)
            files: list[dict] = []
            for k, prompt in enumerate(prompts):
                path = part.prompts / f"{path_id}_{k}.png"
                with atomic_path(path) as tmp:
                    if not cv2.imwrite(str(tmp), cv2.cvtColor(prompt.image, cv2.COLOR_RGB2BGR)):
                        raise VpnavError(f"cannot write prompt image {path}")
                files.append({"file": path.name, "floor": prompt.floor})
            index = {**part.index, "episodes": {**part.index["episodes"], path_id: files}}
            write_json(part.prompts / INDEX_FILE, index)
            truth = part.ground_truth
            if part.ground_truth_file is not None and ground_truth is not None:
                truth = {**part.ground_truth, path_id: ground_truth}
                save_ground_truth(part.ground_truth_file, truth)
            records = [*part.records, episode]
            if setting == CONTINUOUS:
                write_json_any(part.episodes_file, {"episodes": records})
            else:
                write_json(part.episodes_file, records, indent=1)
            part.index, part.records, part.ground_truth = index, records, truth
        written: dict = {"path_id": path_id, "setting": setting, "split": SPLIT,
                         "episodes_file": str(part.episodes_file),
                         "prompt_files": [str(part.prompts / f["file"]) for f in files]}
        if part.ground_truth_file is not None:
            written["ground_truth_file"] = str(part.ground_truth_file)
        return written
