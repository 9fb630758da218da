"""Training configurations: the ``TrainConfig`` dataclass, its presets and ``--set key=value`` overrides.

A config holds everything that decides a training run (the model's sizes included, as ``model``), so a
checkpoint that stores it can be resumed or evaluated without any other input. Overrides are typed by the
dataclass fields: ``--set lr=3e-4 --set prompt_rotation=false --set model.hidden=192 --set
model.max_floors=none``. Fields annotated with a ``Literal`` hold one of its values and float fields finite
numbers (checked on construction, ``vpnav.checks``); ``validate`` checks the ranges before a run.
"""

from __future__ import annotations

import dataclasses
import os
import typing
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from types import NoneType
from typing import Any, Literal, TypeVar

from vpnav.checks import check_field_kinds, first_failure, kind_name, type_options
from vpnav.data.prompts import Noise, PromptForm, parse_noise
from vpnav.env.continuous import DEFAULT_VIEW_SIZE, MIN_VIEW_SIZE
from vpnav.errors import VpnavError
from vpnav.models.vpnet import VPNetConfig

Schedule = Literal["constant", "cosine", "phases"]
Setting = Literal["discrete", "ce"]
EVAL_NOISES = "salt-pepper:0.2;drop-first;jitter:2"  # the evaluation's prompt noises, as a train_noises value
C = TypeVar("C")  # a training config: a dataclass whose field ``model`` is its model's config dataclass


@dataclass
class TrainConfig:
    """One training run of VPNet (BC + DAgger, paper Eq. 9-10). The defaults are the ``small`` preset.

    ``small`` fits a 2-core CPU within the demo budget (docs/results.md): 1,500 route-pretraining iterations of 32
    prompts (about 0.15 s each: the reader gains more from updates than from prompts per update), then 600 of
    behaviour cloning (about 0.6 s) and 100 of BC + DAgger (0.9 s; batch 16), two threads; the navigation layers get
    their own warm-up and cosine from iteration 1,500 (schedule "phases"), the prompt side's rate doubled there, where
    the run's cosine has brought it to a quarter. SR grows with the navigation iterations more than with the
    reader's last ones (docs/results.md). With the
    compass and unrotated prompts: the arrows' directions on the map are directions in the world. Trajectory
    augmentation (aug_in) adds prompts the route reader has not seen; 30 % of every batch is drawn with one of the
    evaluation's prompt noises. No dropout: a few hundred updates underfit. Its matrices are too small to gain
    from bf16 on a CPU.
    """

    preset: str = "small"  # the preset this config started from (informative)
    model: VPNetConfig = field(default_factory=lambda: VPNetConfig.preset("small", dropout=0.0))
    iters: int = 2200  # optimiser updates
    batch_size: int = 16  # episodes per update (split across DDP ranks)
    lr: float = 3e-3
    weight_decay: float = 0.01  # AdamW, on matrices only (not biases, norms, embeddings of size 1)
    prompt_lr_scale: float = 1.0  # the prompt encoder's (and route reader's) learning rate is lr times this; 0
    # freezes them (a pretrained ViT, `vpnav pretrain prompt`)
    prompt_lr_in_navigation: float = 2.0  # ... times this too once route pretraining is over (0: the reader
    # stays as pretraining left it while the navigation layers learn)
    schedule: Schedule = "phases"  # learning rate after warm-up: constant, cosine decay to 0, or phases (as
    # cosine, but the navigation layers warm up and decay again from the end of route pretraining: they start
    # learning then)
    warmup_iters: int = 50  # linear learning-rate warm-up
    grad_clip: float = 5.0  # max gradient norm, 0 = off
    bc_weight: float = 0.5  # lambda of L = lambda L_BC + (1 - lambda) L_DAG
    bc_only_iters: int = 2100  # behaviour-cloning warm-up: lambda = 1 for the first iterations
    branch_loss_weight: float = 0.0  # extra cross-entropy on the global and local logits (DUET's loss_nav_3)
    route_loss_weight: float = 1.0  # auxiliary loss of the route reader (needs model.route_tokens > 0)
    route_pretrain_iters: int = 1500  # first iterations: prompts only, the route reader's loss (part of iters)
    route_pretrain_batch: int = 32  # episodes' prompts per route-pretraining iteration
    route_jitter: float = 3.0  # px (at the model's image size) the route reader's teacher-forced points move
    route_pretrain_rotation: bool = True  # rotate route-pretraining prompts by 0/90/180/270 (even without
    # prompt_rotation: the reader reads moves in the image's frame, so turned prompts are four times the data)
    max_steps: int = 15  # moves per episode before a forced stop
    compass: bool = True  # give the agent its absolute heading (episode frame aligned with the world, as maps)
    prompt_form: PromptForm = "e"  # prompt form a-e; prompts are drawn at the model's image size
    prompt_rotation: bool = False  # view-level augmentation: rotate an episode's prompts by 0/90/180/270
    random_heading: bool = True  # view-level augmentation: initial agent heading uniform in [0, 2 pi)
    aug_in_ratio: float = 0.5  # trajectory-level augmentation: fraction of a batch from R2R_aug_in.json
    aug_out_ratio: float = 0.0  # ... and from R2R_aug_out.json
    noise_ratio: float = 0.3  # prompt-noise augmentation: the share of each batch whose prompts are drawn with one
    # of train_noises (each noised episode one of them, uniformly)
    train_noises: str = EVAL_NOISES  # the noises of noise_ratio, ";"-separated, each a
    # `vpnav eval --noise` spec (the evaluation's noises; jitter in pixels of the model's prompt size)
    val_every: int = 250  # validation on val_unseen every N iterations (and at the end)
    val_episodes: int = 200  # val_unseen episodes scored (a fixed seeded subset), 0 = all
    ckpt_every: int = 100  # RUN/last.pt every N iterations (and at the end)
    log_every: int = 10  # RUN/log.csv row every N iterations
    seed: int = 0
    threads: int = 2  # torch CPU threads per process (0 = torch default)
    amp: bool = False  # bf16 autocast on GPU and on CPUs with AMX tiles (vpnav.models.precision.bf16_is_fast)
    prompt_weights: str | None = None  # local Hugging Face ViT folder the prompt encoder starts from (paper: ViT-B/16)
    init_weights: str | None = None  # a trained VPNet checkpoint (RUN/best.pt, either setting) the whole policy starts
    # from: VPNet-CE from the discrete VPNet, as ETPNav starts from its discrete pretraining
    setting: Setting = "discrete"  # discrete (graph moves) or ce: the continuous setting through the topological
    # map (vpnav.agents.topo_env), R2R-CE episodes
    waypoints: str = "geometric"  # ce: the waypoint source, "geometric" (free-space peaks of the depth panorama)
    # or a checkpoint of `vpnav train waypoints`
    teleport: bool = True  # ce: training rollouts set the agent down at the chosen place (ETPNav's option);
    # validation always walks with the low-level actions
    view_size: int = DEFAULT_VIEW_SIZE  # ce: pixels per side of the 12 rendered views the policy sees, in training
    # and wherever it runs after (32: fewer rays, a faster iteration; docs/benchmarks.md)

    def __post_init__(self) -> None:
        check_field_kinds(self, "training config")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """The config saved by ``to_dict`` of this version (a checkpoint's older configs are migrated first,
        see vpnav.train.checkpoint); unknown or missing fields raise VpnavError."""
        if not isinstance(data, dict) or not isinstance(data.get("model"), dict):
            raise VpnavError("not a vpnav training config (no model)")
        values, model_values = {k: v for k, v in data.items() if k != "model"}, data["model"]
        check_field_names(cls, values, "", skip="model")
        check_field_names(VPNetConfig, model_values, "model.")
        return cls(model=VPNetConfig(**model_values), **values)

    def scaled_to(self, iters: int) -> TrainConfig:
        """This config with ``iters`` iterations and its phases (route pretraining, behaviour cloning only)
        scaled by the same factor, so a shorter or longer run keeps the recipe (``vpnav train --iters``)."""
        def scale(n: int) -> int:
            return round(n * iters / self.iters)

        return replace(self, iters=iters, route_pretrain_iters=min(iters - 1, scale(self.route_pretrain_iters)),
                       bc_only_iters=scale(self.bc_only_iters))

    def validate(self) -> TrainConfig:
        """Raise VpnavError on values no run can use; returns self."""
        first_failure("training config", [
            (self.iters >= 1, "iters must be at least 1"),
            (self.batch_size >= 1, "batch_size must be at least 1"),
            (self.lr > 0, "lr must be positive"),
            (self.prompt_lr_scale >= 0 and self.prompt_lr_in_navigation >= 0,
             "prompt_lr_scale and prompt_lr_in_navigation must be non-negative"),
            (self.weight_decay >= 0, "weight_decay must be non-negative"),
            (self.warmup_iters >= 0 and self.bc_only_iters >= 0, "warmup_iters and bc_only_iters must be >= 0"),
            (self.grad_clip >= 0, "grad_clip must be non-negative"),
            (0.0 <= self.bc_weight <= 1.0, "bc_weight must lie in [0, 1]"),
            (self.branch_loss_weight >= 0, "branch_loss_weight must be non-negative"),
            (self.route_loss_weight >= 0 and self.route_jitter >= 0,
             "route_loss_weight and route_jitter must be non-negative"),
            (self.route_loss_weight == 0 or self.model.route_tokens > 0,
             "route_loss_weight needs a route reader: set model.route_tokens above 0"),
            (self.route_pretrain_iters == 0 or self.model.route_tokens > 0,
             "route_pretrain_iters needs a route reader: set model.route_tokens above 0"),
            (0 <= self.route_pretrain_iters <= self.iters,
             f"route_pretrain_iters ({self.route_pretrain_iters}) must lie in [0, iters = {self.iters}]: lower it "
             f"with --set route_pretrain_iters=N"),
            (self.route_pretrain_batch >= 1, "route_pretrain_batch must be at least 1"),
            (0.0 <= self.noise_ratio <= 1.0, "noise_ratio must lie in [0, 1]"),
            (self.max_steps >= 1, "max_steps must be at least 1"),
            (self.view_size >= MIN_VIEW_SIZE, f"view_size must be at least {MIN_VIEW_SIZE} pixels"),
            (self.aug_in_ratio >= 0 and self.aug_out_ratio >= 0 and self.aug_in_ratio + self.aug_out_ratio < 1,
             "aug_in_ratio and aug_out_ratio must be >= 0 and sum to less than 1"),
            (min(self.val_every, self.ckpt_every, self.log_every) >= 1,
             "val_every, ckpt_every and log_every must be at least 1"),
            (min(self.val_episodes, self.threads, self.seed) >= 0, "val_episodes, threads and seed must be >= 0"),
            (self.noise_ratio == 0 or bool(self.noise_choices()), "noise_ratio needs a noise in train_noises"),
            (self.init_weights is None or self.prompt_weights is None,
             "init_weights and prompt_weights both give the prompt encoder its weights: set one of them"),
        ])
        return self

    def noise_choices(self) -> list[Noise]:
        """The noises of the noise augmentation (``train_noises`` parsed); a bad spec raises VpnavError."""
        return [parse_noise(spec) for spec in self.train_noises.split(";") if spec.strip()]


def check_field_names(cls: type, values: dict[str, Any], prefix: str, skip: str = "") -> None:
    """Raise VpnavError when ``values`` (a saved config) lacks a field of the dataclass ``cls`` or has others."""
    names = {f.name for f in fields(cls)} - {skip}
    problems = [f"{label} {', '.join(prefix + k for k in sorted(keys))}"
                for label, keys in (("missing", names - set(values)), ("unknown", set(values) - names)) if keys]
    if problems:
        raise VpnavError(f"not a vpnav training config ({'; '.join(problems)})")


PRESETS: dict[str, TrainConfig] = {
    "small": TrainConfig(),  # see TrainConfig's docstring
    # The paper: AdamW, lr 1.5e-5, batch 10, 400k iterations, VPNet layers 12/2/4/4 at hidden 768, DUET's
    # lambda = 0.5 from the start; no route reader, rotated prompts, no compass, no trajectory or prompt-noise
    # augmentation, bf16 where it is fast.
    "paper": TrainConfig(preset="paper", model=VPNetConfig.preset("paper"), iters=400_000, batch_size=10, lr=1.5e-5,
                         schedule="constant", warmup_iters=0, grad_clip=40.0, bc_only_iters=0, route_loss_weight=0.0,
                         route_pretrain_iters=0, compass=False, prompt_rotation=True, aug_in_ratio=0.0,
                         noise_ratio=0.0, val_every=2000, val_episodes=0, ckpt_every=2000, log_every=100, threads=0,
                         amp=True, route_pretrain_batch=64, prompt_lr_in_navigation=1.0),
}


def preset(name: str) -> TrainConfig:
    """A copy of a named preset; an unknown name raises VpnavError."""
    if name not in PRESETS:
        raise VpnavError(f"unknown training config {name!r}; choose one of {', '.join(PRESETS)}")
    base = PRESETS[name]
    return replace(base, model=replace(base.model))


def setting_overrides(setting: str) -> list[str]:
    """The overrides that turn a preset into a new run of the setting: VPNet-CE has no local branch, as the paper's,
    and does not search where the drawn route begins (model.undrawn_start_angle: a search over graph
    viewpoints, measured in the discrete setting only)."""
    return [f"setting={setting}"] + (["model.local_branch=false", "model.undrawn_start_angle=0"] if setting == "ce"
                                     else [])


def _parse_value(text: str, kind: Any, key: str) -> Any:
    """``text`` as a value of the annotated type ``kind`` (int, float, bool, str, a Literal of strings, or an
    Optional of one)."""
    options = type_options(kind)
    if NoneType in options and text.strip().lower() in ("none", "null"):
        return None
    for option in (o for o in options if o is not NoneType):
        try:
            if typing.get_origin(option) is Literal:
                if text in typing.get_args(option):
                    return text
                raise ValueError(text)
            if option is bool:
                lowered = text.strip().lower()
                if lowered in ("1", "true", "yes", "on"):
                    return True
                if lowered in ("0", "false", "no", "off"):
                    return False
                raise ValueError(text)
            if option is int:
                return int(text)
            if option is float:
                return float(text)
            if option is str:
                return text
        except ValueError:
            continue
    raise VpnavError(f"--set {key}={text}: expected {' or '.join(map(kind_name, options))}")


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in fields(cls)}


def apply_overrides(cfg: C, overrides: list[str]) -> C:
    """A copy of ``cfg`` (a training config dataclass with its model's config as ``model``) with ``key=value``
    overrides (``model.KEY`` for the model's fields), typed by the dataclass fields; an unknown key or a value of
    the wrong type raises VpnavError naming it."""
    base: Any = cfg
    top: dict[str, Any] = {}
    nested: dict[str, Any] = {}
    top_types, model_types = _field_types(type(base)), _field_types(type(base.model))
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise VpnavError(f"--set expects key=value, got {item!r}")
        if key.startswith("model."):
            name = key.removeprefix("model.")
            if name not in model_types:
                raise VpnavError(f"unknown config key {key!r} (model keys: {', '.join(model_types)})")
            nested[name] = _parse_value(text, model_types[name], key)
        elif key in top_types and key != "model":
            top[key] = _parse_value(text, top_types[key], key)
        else:
            known = ", ".join(k for k in top_types if k != "model")
            raise VpnavError(f"unknown config key {key!r} (keys: {known}, model.KEY)")
    return replace(base, model=replace(base.model, **nested), **top)


def config_differences(a: Any, b: Any) -> list[str]:
    """The keys (``model.KEY`` for the model) whose values differ between two training configs of one kind."""
    da, db = dataclasses.asdict(a), dataclasses.asdict(b)
    keys = [f"model.{k}" for k in da["model"] if da["model"][k] != db["model"][k]]
    return [k for k in da if k != "model" and da[k] != db[k]] + keys


def resumed_config(saved: C, overrides: Sequence[str], iters: int | None, resumable: Sequence[str],
                   out: str | os.PathLike) -> C:
    """A run's saved config with `overrides` (and `iters`) applied, which may change only the `resumable` keys
    (a VpnavError naming the others)."""
    cfg = apply_overrides(saved, list(overrides))
    if iters is not None:
        cfg = replace(cfg, iters=iters)  # type: ignore[type-var]  # every training config has `iters`
    changed = [k for k in config_differences(saved, cfg) if k not in resumable]
    if changed:
        raise VpnavError(f"--resume continues the run in {out} with its config; cannot change {', '.join(changed)} "
                         f"(only {', '.join(resumable)})")
    return cfg
