"""The contract between a trainable navigation policy and the trainer, and the registry of policies.

A policy is a torch module that scores the actions of a batch of episodes step by step: ``start`` begins the
episodes (encoding their prompts once) and returns the policy's own episode context (its memory of each
episode), ``step`` scores the actions of the running episodes, and the context maps an action index to an
environment action and back. The trainer (vpnav.train.loop) only talks to this contract; what a policy reads
from the truth (VPNet: the waypoints a prompt was drawn with, for its route reader) it turns into its own
supervision (``auxiliary_supervision``) and losses. ``model.kind`` names the policy a config builds
(``POLICIES``). See docs/architecture.md, "Training and the policy interface".
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, TypeVar, runtime_checkable

import torch
from torch import Tensor, nn

from vpnav.data.prompts import PromptImage
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError

IGNORE = -100  # the target of a cross-entropy term left out (torch's default ignore_index)
ROUTE_READING = "route"  # the auxiliary task of reading the drawn route (TrainConfig's route_* fields train it)


@dataclass
class StepScores:
    """A policy's scores of the actions of one step of a batch of episodes (row r: the r-th running episode)."""

    logits: Tensor  # (B, A) scores of the policy's action indices (EpisodeContext); -inf = not allowed now
    branch_logits: tuple[Tensor, ...] = ()  # (B, A) each: scores of parts of the policy trained on the same targets
    # (VPNet: its global and local branches; TrainConfig.branch_loss_weight)


@dataclass
class ParameterGroup:
    """Parameters of a policy that share a learning-rate schedule under ``schedule=phases``."""

    name: str
    params: list[nn.Parameter]  # in the policy's parameters() order
    learns_in_pretraining: bool  # True: prompt-only pretraining trains them, False: they start learning after it


class EpisodeContext(Protocol):
    """A policy's memory of a batch of running episodes (what ``NavigationPolicy.start`` returns)."""

    def logit_index(self, i: int, viewpoint: str | None) -> int | None:
        """The action index of moving episode i to ``viewpoint`` (of stopping for None); None when the policy
        cannot choose it now (e.g. a viewpoint it has not seen)."""

    def action(self, i: int, index: int) -> Action:
        """The environment action of action index ``index`` for episode i."""


ContextT = TypeVar("ContextT", bound=EpisodeContext)


@runtime_checkable
class NavigationPolicy(Protocol[ContextT]):
    """A trainable discrete navigation policy: a torch module with these members, ``ContextT`` its EpisodeContext
    (a bare ``NavigationPolicy`` is one of any context: the trainer only hands back what ``start`` returned).

    ``auxiliary_tasks`` names what the policy learns besides navigating (VPNet: ROUTE_READING, when it has a
    route reader); each task gets a loss in training (``auxiliary_losses``, and
    ``pretraining_losses`` from prompts alone) and a validation score (``auxiliary_accuracy``). The trainer runs
    every call under its precision (autocast) and, where nothing is learned, without gradients.
    """

    cfg: Any  # the model config the policy was built from (TrainConfig.model; its ``kind`` names the policy)
    training: bool

    @property
    def auxiliary_tasks(self) -> tuple[str, ...]: ...

    def start(self, observations: Sequence[Observation], copies: int = 1,
              supervision: Any | None = None) -> ContextT:
        """Start episodes at their first observations. With ``copies`` = k the batch is k repetitions of the same
        episodes in the same order (training rolls out each episode twice); ``supervision`` (training, from
        ``auxiliary_supervision`` of the first repetition) lets the policy prepare its auxiliary losses."""

    def step(self, context: ContextT, observations: Sequence[Observation], active: Sequence[int]
             ) -> StepScores:
        """Scores of the episodes ``active`` (indices into the batch) at their current observations."""

    def auxiliary_supervision(self, prompts: Sequence[Sequence[PromptImage]], jitter: float,
                              generator: torch.Generator) -> Any | None:
        """The supervision of the auxiliary tasks from each episode's prompt images as drawn (the truth: with their
        waypoints), teacher-forced points moved by N(0, jitter) px (TrainConfig.route_jitter) drawn from a seed
        taken from ``generator``; None (and no draw) for a policy without auxiliary tasks."""

    def auxiliary_losses(self, context: ContextT, supervision: Any | None) -> dict[str, Tensor]:
        """Each auxiliary task's loss for the episodes started with ``supervision``."""

    def pretraining_losses(self, prompts: Sequence[Sequence[PromptImage]], supervision: Any | None
                           ) -> dict[str, Tensor]:
        """Each auxiliary task's loss from the prompts alone (prompt-only pretraining, no rollout)."""

    def auxiliary_accuracy(self, prompts: Sequence[Sequence[PromptImage]], context: ContextT | None = None
                           ) -> dict[str, list[tuple[int, int]]]:
        """Per auxiliary task and per episode, how many items of its drawn prompt the policy gets right, and how
        many it was scored on (validation, and the reading statistics of an evaluation). ``context``: the
        episode context that ran on these prompts, in order (its reading is scored, not computed again)."""

    def parameter_groups(self) -> list[ParameterGroup]:
        """Every parameter in exactly one group (for the ``phases`` learning-rate schedule)."""

    def parameters(self, recurse: bool = True) -> Iterator[nn.Parameter]: ...

    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, Any]: ...

    def load_state_dict(self, state_dict: Any, strict: bool = True) -> Any: ...

    def to(self, *args: Any, **kwargs: Any) -> Any: ...

    def train(self, mode: bool = True) -> Any: ...

    def eval(self) -> Any: ...


PolicyFactory = Callable[..., NavigationPolicy]
POLICIES: dict[str, str] = {"vpnet": "vpnav.models.vpnet_policy:vpnet_policy"}
"""model.kind -> "module:factory"; a factory is called as factory(cfg, seed=..., pretrained=...) with the model
config, the seed of its initial weights and a local folder of pretrained weights (or None), and returns a
NavigationPolicy in training mode on the CPU."""


def policy_factory(kind: str) -> PolicyFactory:
    """The factory of a registered policy; a VpnavError naming the registered ones when ``kind`` is unknown."""
    if kind not in POLICIES:
        raise VpnavError(f"unknown model.kind {kind!r} (registered policies: {', '.join(POLICIES)})")
    module, name = POLICIES[kind].split(":")
    return getattr(importlib.import_module(module), name)


def build_policy(cfg: Any, seed: int = 0, pretrained: str | None = None) -> NavigationPolicy:
    """The policy ``cfg.kind`` names, built from the model config ``cfg`` with initial weights from ``seed``, its
    pretrained part from the local folder ``pretrained`` when given."""
    return policy_factory(cfg.kind)(cfg, seed=seed, pretrained=pretrained)


def device_of(policy: NavigationPolicy) -> torch.device:
    """The device a policy's weights are on."""
    return next(policy.parameters()).device
