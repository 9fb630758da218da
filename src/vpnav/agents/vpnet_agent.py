"""The VPNet agent: a trained policy (VPNet, or any vpnav.models.policy.NavigationPolicy) acting greedily.

``vpnet_agent`` is the factory the agent registry names ("vpnet"); it is handed the trained policy (the command
line reads it from a checkpoint of ``vpnav train``). In the continuous setting (``vpnet_ce_agent``) the same
agent acts on the places of a topological map (``TopologicalAgent``: the runner steps it in a
vpnav.agents.topo_env.TopoEnv around the continuous environment, with the agent's waypoint source). The policy
keeps what it knows of each episode in its episode context (VPNet: the known graph, vpnav.models.vpnet_policy),
the same code path as in training.
"""

from __future__ import annotations

import contextlib

import torch

from vpnav.agents.topo_env import MAX_HIGH_LEVEL_STEPS, TopoEnv, WaypointSource
from vpnav.env.continuous import ContinuousEnv
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError
from vpnav.models.policy import EpisodeContext, NavigationPolicy, device_of
from vpnav.models.vpnet_policy import STOP


class VPNetAgent:
    """Greedy policy: each step the action with the highest score (VPNet: its fused score, stop or a known
    unvisited node). A policy whose weights are bf16 runs under bf16 autocast (its inputs stay fp32; layer norms
    and softmaxes run in fp32)."""

    def __init__(self, policy: NavigationPolicy):
        self.policy = policy.eval()
        self.bf16 = next(policy.parameters()).dtype == torch.bfloat16
        self.context: EpisodeContext | None = None  # the running episodes, from reset

    def inference_context(self) -> contextlib.AbstractContextManager:
        """What reset and act run under: no gradients, and bf16 autocast when the weights are bf16 (for callers
        that drive the policy directly)."""
        stack = contextlib.ExitStack()
        stack.enter_context(torch.no_grad())
        if self.bf16:
            stack.enter_context(torch.autocast(device_of(self.policy).type, dtype=torch.bfloat16))
        return stack

    def reset(self, observations: list[Observation]) -> None:
        with self.inference_context():
            self.context = self.policy.start(observations)

    def scores(self, observations: list[Observation]) -> tuple[list[int], torch.Tensor | None]:
        """The running episodes (indices) and the policy's scores of their actions, one row each (None when
        every episode is done)."""
        if self.context is None:
            raise RuntimeError("VPNetAgent.act before reset")
        active = [i for i, obs in enumerate(observations) if not obs.done]
        if not active:
            return active, None
        with self.inference_context():
            return active, self.policy.step(self.context, observations, active).logits.float()

    def act(self, observations: list[Observation]) -> list[Action]:
        actions = [Action.stop()] * len(observations)
        active, logits = self.scores(observations)
        if logits is not None:
            assert self.context is not None, "scores checked it"
            for i, choice in zip(active, logits.argmax(-1).tolist(), strict=True):
                actions[i] = self.context.action(i, choice)
        return actions


def vpnet_agent(seed: int = 0, policy: NavigationPolicy | None = None) -> VPNetAgent:
    """The registry's factory: a greedy agent of a trained policy (vpnav.train.checkpoint.load_for_inference
    reads one from a checkpoint of `vpnav train`, as `vpnav eval --ckpt` does).

    The agent is deterministic (greedy), so ``seed`` changes nothing; it is accepted as every agent's option.
    """
    if policy is None:
        raise VpnavError("the vpnet agent needs a checkpoint of a trained policy: pass --ckpt RUN/best.pt")
    return VPNetAgent(policy)


class TopologicalAgent:
    """VPNet in the continuous setting: it acts on the places of the topological map its waypoint source builds
    (``high_level_env`` wraps the continuous environment the runner holds). As ETPNav, stopping goes back to the
    visited node where stopping scored highest (the policy's stop probability at each visit), then stops; so does
    the last high-level step, instead of a move the step limit would end wherever it leads. ``view_size``: the
    pixels per side of the views its policy was trained on, which ``high_level_env`` renders (None: the
    environment's own)."""

    def __init__(self, agent: VPNetAgent, waypoints: WaypointSource, max_steps: int = MAX_HIGH_LEVEL_STEPS,
                 view_size: int | None = None):
        self.agent = agent
        self.waypoints = waypoints
        self.max_steps = max_steps
        self.view_size = view_size
        self._best_stop: list[tuple[float, str]] = []  # per episode: (highest stop probability, at which node)
        self._returning: list[bool] = []

    def high_level_env(self, env: ContinuousEnv) -> TopoEnv:
        """The environment it steps in: ``env`` seen through its topological map, walking every move."""
        if self.view_size is not None:
            env.view_size = self.view_size
        return TopoEnv(env, self.waypoints, max_steps=self.max_steps)

    def reset(self, observations: list[Observation]) -> None:
        self.agent.reset(observations)
        self._best_stop = [(-1.0, obs.viewpoint) for obs in observations]
        self._returning = [False] * len(observations)

    def act(self, observations: list[Observation]) -> list[Action]:
        actions = [Action.stop()] * len(observations)
        active, logits = self.agent.scores(observations)
        if logits is None:
            return actions
        context = self.agent.context
        assert context is not None, "scores checked it"
        probabilities = logits.softmax(-1)[:, STOP].tolist()
        for i, row, p_stop in zip(active, logits, probabilities, strict=True):
            if self._returning[i]:  # back at the best place to stop
                continue
            here = observations[i].viewpoint
            if p_stop > self._best_stop[i][0]:
                self._best_stop[i] = (p_stop, here)
            action = context.action(i, int(row.argmax()))
            best = self._best_stop[i][1]
            last = observations[i].step + 1 >= self.max_steps  # the episode ends after this action
            if (action.is_stop or last) and best != here:
                action = Action.move(best)
                self._returning[i] = True
            elif last:
                action = Action.stop()
            actions[i] = action
        return actions


def vpnet_ce_agent(seed: int = 0, policy: NavigationPolicy | None = None, waypoints: WaypointSource | None = None,
                   high_level_steps: int = MAX_HIGH_LEVEL_STEPS, view_size: int | None = None) -> TopologicalAgent:
    """The continuous setting's factory: VPNet-CE (a policy of `vpnav train --setting ce`) on the topological map
    of ``waypoints`` (the command line builds the source the checkpoint trained with, or the one it is given),
    seeing views of ``view_size`` pixels (the checkpoint's config's)."""
    if waypoints is None:
        raise VpnavError("the continuous vpnet agent needs a waypoint source (geometric or a waypoint checkpoint)")
    return TopologicalAgent(vpnet_agent(seed, policy), waypoints, high_level_steps, view_size)
