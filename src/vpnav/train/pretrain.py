"""Route pretraining of the prompt encoder alone (`vpnav pretrain prompt`): the route reader's objective on the
train episodes' prompts through the trainer, then the ViT in the Hugging Face layout that ``prompt_weights``
loads, so that any VPNet (the paper's architecture included) can start from a ViT that reads drawn routes."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from vpnav.errors import VpnavError
from vpnav.models.vit import save_hf_vit
from vpnav.models.vpnet import VPNet
from vpnav.train.config import TrainConfig, preset
from vpnav.train.loop import TrainResult, train

VIT_FOLDER = "vit"  # RUN/vit: the pretrained ViT, for --set prompt_weights=RUN/vit
READER_MOVES = 7  # the route reader's moves when the preset has none (as `small`: six moves and the end)
PRETRAIN_ITERS = 900  # as long as the `small` preset's route pretraining until 2026-12-22 (docs/results.md)


def pretrain_config(name: str = "small", iters: int = PRETRAIN_ITERS) -> TrainConfig:
    """The trainer's config of a run that only pretrains the prompt ViT of preset ``name``: its ViT with the
    plain patch embedding (the Hugging Face layout has no convolutional stem), a route reader with its patch head
    on top as the objective's head (discarded afterwards), every iteration route pretraining, prompts from
    R2R_train.json."""
    base = preset(name)
    model = replace(base.model, prompt_stem="patch", route_tokens=base.model.route_tokens or READER_MOVES,
                    max_floors=None, route_patch_head=True)
    return replace(base, model=model, iters=iters, route_pretrain_iters=iters, route_loss_weight=1.0,
                   aug_in_ratio=0.0, aug_out_ratio=0.0, val_every=min(base.val_every, iters),
                   ckpt_every=min(base.ckpt_every, iters))


def check_pretrain_config(cfg: TrainConfig) -> None:
    """A VpnavError when ``cfg`` is not a run of route pretraining alone with an exportable ViT."""
    if cfg.route_pretrain_iters != cfg.iters or cfg.model.route_tokens == 0:
        raise VpnavError("not a prompt-pretraining run: every iteration must be route pretraining "
                         "(route_pretrain_iters = iters) with a route reader (model.route_tokens > 0)")
    if cfg.model.prompt_stem != "patch":
        raise VpnavError("prompt pretraining saves the ViT in the Hugging Face layout, which needs "
                         "model.prompt_stem=patch")


def pretrain_prompt(cfg: TrainConfig, data_dir: str | os.PathLike, out: str | os.PathLike, resume: bool = False,
                    device: str | None = None, stop_after: int | None = None, progress: bool = True) -> TrainResult:
    """Pretrain the prompt ViT of ``cfg`` (see ``pretrain_config``) into the run folder ``out``; once the last
    iteration is done, rank 0 writes out/vit (``save_pretrained`` layout)."""
    check_pretrain_config(cfg)
    result = train(cfg, data_dir, out, resume=resume, device=device, stop_after=stop_after, progress=progress)
    if result.rank == 0 and result.iteration == cfg.iters:
        assert isinstance(result.model, VPNet), "a route reader is a VPNet's"
        save_hf_vit(result.model.vit, Path(out) / VIT_FOLDER)
    return result
