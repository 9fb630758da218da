"""The paper's VPNet ablations as one grid of `vpnav train` and `vpnav eval` runs, written up as a table.

Every row is a training run (``--set`` overrides on top of a common base) and an evaluation of its best
checkpoint on one split (with extra `vpnav eval` options for the noise rows). Rows that train the same config
share one run, so the base run is trained once for all the groups it appears in; a run that differs from an
earlier one only in what acts after route pretraining (the view augmentations) starts from that run's
pretrained.pt instead of computing the same route pretraining again. Each run and evaluation is an
ordinary command line, executed as a subprocess (``jobs`` runs at a time, each run's evaluations as soon as it
is trained) and skipped when its output exists, so an interrupted grid continues where it stopped (a
training run cut short resumes from its last.pt); the table lists the command of every row.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from vpnav.errors import VpnavError
from vpnav.eval.metrics import PER_EPISODE_FILE
from vpnav.fileio import atomic_path, remove_temporaries

if TYPE_CHECKING:
    from vpnav.train.config import TrainConfig

TABLE_KEYS = ("SR", "SPL", "nDTW", "NE")


@dataclass(frozen=True)
class Ablation:
    """One row: a group of the paper's ablation table, the setting's label, its training overrides, its extra
    evaluation options."""

    group: str
    setting: str
    overrides: tuple[str, ...] = ()
    eval_options: tuple[str, ...] = ()
    seed: int | None = None  # the training seed, when it is not the base config's (with_seed)

    @property
    def run_name(self) -> str:
        """The training run's folder: one per distinct override set and seed."""
        words = self.train_overrides
        return "base" if not words else "_".join(o.replace("=", "-").replace(".", "-") for o in sorted(words))

    @property
    def eval_name(self) -> str:
        extra = "_".join(o.strip("-").replace(":", "-") for o in self.eval_options)
        return self.run_name + (f"__{extra}" if extra else "")

    @property
    def train_overrides(self) -> tuple[str, ...]:
        """The row's `vpnav train --set` overrides, its seed included."""
        return (*self.overrides, *([f"seed={self.seed}"] if self.seed is not None else []))

    def with_seed(self, seed: int, base_seed: int) -> Ablation:
        """The row trained with ``seed`` (the base config's seed: the row as it is)."""
        return replace(self, seed=None if seed == base_seed else seed)


def paper_grid(base: TrainConfig | None = None) -> list[Ablation]:
    """The ablations of issue 5 / the paper's tables. Every row names the values of its group; an override the
    base config (default: the `small` preset) already has is dropped, so rows that train the base share its run."""
    from vpnav.train.config import apply_overrides, config_differences, preset

    base = base or preset("small")
    rows = [
        Ablation("preset", base.preset),
        Ablation("view augmentation", "none", ("prompt_rotation=false", "random_heading=false")),
        Ablation("view augmentation", "agent heading", ("prompt_rotation=false", "random_heading=true")),
        Ablation("view augmentation", "prompt rotation", ("prompt_rotation=true", "random_heading=false")),
        Ablation("view augmentation", "both", ("prompt_rotation=true", "random_heading=true")),
        Ablation("trajectory augmentation", "train only", ("aug_in_ratio=0", "aug_out_ratio=0")),
        Ablation("trajectory augmentation", "+ aug_in", ("aug_in_ratio=0.5", "aug_out_ratio=0")),
        Ablation("trajectory augmentation", "+ aug_in + aug_out", ("aug_in_ratio=0.4", "aug_out_ratio=0.2")),
    ]
    rows += [Ablation("prompt form", form, (f"prompt_form={form}",), ("--form", form) if form != "e" else ())
             for form in "abcde"]
    rows += [Ablation("noise", "clean"),
             Ablation("noise", "salt-and-pepper 0.2", eval_options=("--noise", "salt-pepper:0.2")),
             Ablation("noise", "first step removed", eval_options=("--noise", "drop-first")),
             Ablation("floor fusion", "all floors, ordered", ("model.max_floors=none",)),
             # the route reader reads every floor image, so the last-map-only run goes without it
             Ablation("floor fusion", "last map only", ("model.max_floors=1", "model.route_tokens=0",
                                                        "route_loss_weight=0", "route_pretrain_iters=0"))]

    def effective(row: Ablation) -> Ablation:
        changed = set(config_differences(base, apply_overrides(base, list(row.overrides))))
        return replace(row, overrides=tuple(o for o in row.overrides if o.partition("=")[0] in changed))

    return [effective(row) for row in rows]


def _vpnav(*words: str) -> list[str]:
    return [sys.executable, "-m", "vpnav", *words]


def train_command(row: Ablation, data: Path, out: Path, iters: int, base: Sequence[str],
                  resume: bool = False, start_from: Path | None = None) -> list[str]:
    words = ["train", "--data", str(data), "--config", "small", "--out", str(out / "runs" / row.run_name),
             "--iters", str(iters), *(["--resume"] if resume else []),
             *(["--from-pretraining", str(start_from)] if start_from is not None else [])]
    for item in (*base, *row.train_overrides):
        words += ["--set", item]
    return words


def run_config(row: Ablation, iters: int, base: Sequence[str]) -> TrainConfig:
    """The training config of the row's run (what its train_command trains)."""
    from vpnav.train.config import apply_overrides, preset

    return apply_overrides(preset("small").scaled_to(iters), [*base, *row.train_overrides])


def pretraining_sources(rows: Sequence[Ablation], iters: int, base: Sequence[str]) -> dict[str, str]:
    """Runs that compute another run's route pretraining (they differ from it only in what acts after it, see
    vpnav.train.loop.AFTER_PRETRAINING_KEYS): run name -> the first such run's name, whose pretrained.pt they
    start from."""
    from vpnav.train.config import config_differences
    from vpnav.train.loop import FREE_AFTER_PRETRAINING

    firsts: list[tuple[str, TrainConfig]] = []
    sources: dict[str, str] = {}
    for row in rows:
        cfg = run_config(row, iters, base)
        if cfg.route_pretrain_iters == 0:
            continue
        source = next((name for name, other in firsts
                       if set(config_differences(other, cfg)) <= set(FREE_AFTER_PRETRAINING)), None)
        if source is None:
            firsts.append((row.run_name, cfg))
        else:
            sources[row.run_name] = source
    return sources


def eval_dir(row: Ablation, out: Path, split: str) -> Path:
    """Where the evaluation of ``row`` on ``split`` goes."""
    return out / "eval" / split / row.eval_name


def eval_command(row: Ablation, data: Path, out: Path, split: str, compass: bool, size: int) -> list[str]:
    words = ["eval", "--data", str(data), "--split", split, "--agent", "vpnet",
             "--ckpt", str(out / "runs" / row.run_name / "best.pt"), "--size", str(size), "--pictures", "0",
             "--out", str(eval_dir(row, out, split)), *row.eval_options]
    return words + (["--compass"] if compass else [])


def _run(words: list[str], log: Path) -> None:
    """Run `vpnav WORDS` quietly, its output in ``log``; a failure raises VpnavError naming the command."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "w") as handle:
        handle.write(f"$ vpnav {shlex.join(words)}\n")
        handle.flush()
        done = subprocess.run(_vpnav(*words), stdout=handle, stderr=subprocess.STDOUT,
                              env={**os.environ, "TQDM_DISABLE": "1"})
    if done.returncode != 0:
        raise VpnavError(f"`vpnav {shlex.join(words)}` failed (exit {done.returncode}); see {log}")


@dataclass
class _Grid:
    """The runs of a grid being trained and evaluated: what a worker needs to do one run."""

    rows: Sequence[Ablation]
    data: Path
    out: Path
    iters: int
    base: Sequence[str]
    splits: Sequence[str]
    sources: dict[str, str]  # run name -> the run whose route pretraining it takes over (pretraining_sources)
    trained: dict[str, Future[None]]  # run name -> done when the run is trained

    def train(self, row: Ablation) -> None:
        folder = self.out / "runs" / row.run_name
        resume, start_from = (folder / "last.pt").exists(), None
        source = self.sources.get(row.run_name)
        if not resume and source is not None:
            self.trained[source].result()
            if (self.out / "runs" / source / "pretrained.pt").exists():  # absent in runs of older versions
                start_from = self.out / "runs" / source / "pretrained.pt"
        _run(train_command(row, self.data, self.out, self.iters, self.base, resume, start_from),
             self.out / "logs" / f"train_{row.run_name}.log")

    def evaluate(self, row: Ablation, split: str) -> None:
        metrics = eval_dir(row, self.out, split) / PER_EPISODE_FILE
        best = self.out / "runs" / row.run_name / "best.pt"
        if not metrics.exists() or metrics.stat().st_mtime < best.stat().st_mtime:  # none, or of an older best.pt
            config = json.loads((self.out / "runs" / row.run_name / "config.json").read_text())
            _run(eval_command(row, self.data, self.out, split, config["compass"], config["model"]["image_size"]),
                 self.out / "logs" / f"eval_{split}_{row.eval_name}.log")

    def train_and_evaluate(self, run: Ablation) -> None:
        """Train the run unless it is done, then evaluate the rows it serves."""
        from vpnav.train.checkpoint import run_finished

        try:
            if not run_finished(self.out / "runs" / run.run_name, self.iters):
                self.train(run)
        except BaseException as e:
            self.trained[run.run_name].set_exception(e)
            raise
        self.trained[run.run_name].set_result(None)
        for split in self.splits:
            for row in self.rows:
                if row.run_name == run.run_name:
                    self.evaluate(row, split)


def run_grid(rows: Sequence[Ablation], data: Path, out: Path, iters: int, base: Sequence[str] = (),
             splits: Sequence[str] = ("val_unseen",), jobs: int = 1) -> Path:
    """Train every distinct run and evaluate its rows on every split as soon as it is trained (``jobs`` runs at a
    time), then write OUT/ablations.md and OUT/ablations.json."""
    # What an interrupted grid was writing; `vpnav train` clears its run folders itself.
    for folder in (out, *(out / "eval").glob("*/*")):
        remove_temporaries(folder)
    runs = {row.run_name: row for row in rows}
    grid = _Grid(rows, data, out, iters, base, splits, pretraining_sources(list(runs.values()), iters, base),
                 {name: Future() for name in runs})
    # Runs that take over another's route pretraining come last, so their source is under way or done first.
    order = sorted(runs.values(), key=lambda r: r.run_name in grid.sources)
    with ThreadPoolExecutor(max_workers=jobs) as pool, tqdm(total=len(order), desc="train + eval", unit="run") as bar:
        for future in as_completed([pool.submit(grid.train_and_evaluate, run) for run in order]):
            future.result()
            bar.update()
    return write_table(rows, data, out, iters, base, splits)


def _cell(values: Sequence[float]) -> str:
    """A table cell: the value, or the mean and standard deviation over seeds."""
    if len(values) == 1:
        return f"{values[0]:.2f}"
    return f"{np.mean(values):.2f} ± {np.std(values, ddof=1):.2f}"


def write_table(rows: Sequence[Ablation], data: Path, out: Path, iters: int, base: Sequence[str],
                splits: Sequence[str]) -> Path:
    """The table of every row (seeds of a row together: mean ± sample standard deviation) on every split."""
    from vpnav.eval.metrics import average_metrics, reading_averages
    from vpnav.train.loop import ORIGIN_FILE

    settings: dict[tuple[str, str, tuple[str, ...], tuple[str, ...]], list[Ablation]] = {}
    for row in rows:
        settings.setdefault((row.group, row.setting, row.overrides, row.eval_options), []).append(row)
    seeded = any(len(same) > 1 for same in settings.values())
    results = []
    lines = ["# VPNet ablations", "",
             f"Each run: `vpnav train --config small --iters {iters}` with the base overrides "
             f"{', '.join(f'`{b}`' for b in base) or '(none)'} and the row's own; evaluated greedily with its "
             "best checkpoint (best val_unseen SPL during training)"
             + (", over the seeds shown (mean ± sample standard deviation)." if seeded else ".")]
    shared = {name: Path(json.loads(origin.read_text())["from_pretraining"]).parent.name
              for name in dict.fromkeys(row.run_name for row in rows)
              if (origin := out / "runs" / name / ORIGIN_FILE).exists()}
    if shared:
        lines += ["Runs that differ from an earlier one only in what acts after route pretraining took over the "
                  "route pretraining of that run (`vpnav train --from-pretraining RUN/pretrained.pt`, which computes "
                  "the same iterations; the commands below train the same from iteration 0): "
                  + ", ".join(f"{name} from {source}" for name, source in shared.items()) + "."]
    lines.append("")
    for split in splits:
        lines += [f"## {split}", "",
                  "| group | setting | " + " | ".join(TABLE_KEYS) + " | routes read | train overrides | eval options |"
                  + (" seeds |" if seeded else ""),
                  "|---|---|" + "---:|" * (len(TABLE_KEYS) + 1) + "---|---|" + ("---|" if seeded else "")]
        for (group, setting, overrides, eval_options), same in settings.items():
            runs: list[dict[str, Any]] = []
            values: dict[str, list[float]] = {k: [] for k in (*TABLE_KEYS, "route_read")}
            for row in same:
                per_episode = json.loads((eval_dir(row, out, split) / PER_EPISODE_FILE).read_text())
                averages = {**average_metrics(per_episode), **reading_averages(per_episode)}
                reported = [k for k in values if k in averages]
                for k in reported:
                    values[k].append(averages[k])
                runs.append({"seed": row.seed, **{k: averages[k] for k in reported},
                             "train_command": shlex.join(["vpnav", *train_command(row, data, out, iters, base)])})
            values = {k: v for k, v in values.items() if v}  # the reading: of agents with a route reader
            results.append({"split": split, "group": group, "setting": setting, "overrides": list(overrides),
                            "eval_options": list(eval_options),
                            **{k: float(np.mean(v)) for k, v in values.items()},
                            **({f"{k}_std": float(np.std(v, ddof=1)) for k, v in values.items()}
                               if len(runs) > 1 else {}),
                            "runs": runs})
            seeds = ", ".join("base" if r["seed"] is None else str(r["seed"]) for r in runs)
            read = _cell(values["route_read"]) if "route_read" in values else "-"
            lines.append(f"| {group} | {setting} | {' | '.join(_cell(values[k]) for k in TABLE_KEYS)} | {read} | "
                         f"{' '.join(overrides) or '-'} | {' '.join(eval_options) or '-'} |"
                         + (f" {seeds} |" if seeded else ""))
        lines.append("")
    lines += ["SR, SPL, nDTW in percent, NE in metres; routes read: the percentage of routes the route reader "
              "reads wholly right (- without a reader)."]
    for path, text in ((out / "ablations.json", json.dumps(results, indent=1)),
                       (out / "ablations.md", "\n".join(lines) + "\n")):
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    return out / "ablations.md"
