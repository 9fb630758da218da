"""The agent protocol and the registry of agents the command line can name.

An agent maps a batch of observations to a batch of actions. It is a plain object: the evaluation runner, the
trainer or a web server drives it one step at a time (reset once per batch of episodes, then act until every
episode is done). Observations of finished episodes still come in (``obs.done``); their actions are ignored.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError


@runtime_checkable
class Agent(Protocol):
    def reset(self, observations: list[Observation]) -> None:
        """Start a new batch of episodes; `observations` are their first observations."""

    def act(self, observations: list[Observation]) -> list[Action]:
        """One action per observation."""


# name -> "module:factory"; a factory takes keyword options only and returns an Agent. No agent is handed the
# environment: what it needs of the task comes as plain values, the options in OFFERED_OPTIONS, which go to every
# agent whose factory takes them: `seed` (an agent without randomness need not take it), `max_steps` (the
# environment's step limit), `mpp` and `form` (the maps' metres per pixel and the prompt form). The truth is one
# more offered option, `teacher` (the environment's teacher_next: agent i's next viewpoint on the shortest path
# to its goal, None there), which only the oracle's factory names. Any other option is the agent's own and an
# error when its factory does not take it.
OFFERED_OPTIONS = ("seed", "max_steps", "mpp", "form", "teacher")
AGENTS = {
    "random": "vpnav.agents.baselines:random_agent",
    "oracle": "vpnav.agents.baselines:oracle_agent",
    "follower": "vpnav.agents.follower:follower_agent",
    "vpnet": "vpnav.agents.vpnet_agent:vpnet_agent",
}


def _factory(name: str) -> Callable[..., Agent] | None:
    module_name, attribute = AGENTS[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name != module_name:
            raise
        return None
    return getattr(module, attribute, None)


def agent_names() -> list[str]:
    """The registered agents whose code is present."""
    return [name for name in AGENTS if _factory(name) is not None]


def agent_factory(name: str) -> Callable[..., Agent]:
    """The factory of a registered agent; a VpnavError naming the available ones when it is unknown."""
    factory = _factory(name) if name in AGENTS else None
    if factory is None:
        raise VpnavError(f"unknown agent {name!r} (available: {', '.join(agent_names())})")
    return factory


def make_agent(name: str, **options: Any) -> Agent:
    """Build the agent called `name` from its options (see OFFERED_OPTIONS); a VpnavError for an unknown agent or
    an option it does not take."""
    factory = agent_factory(name)
    parameters = inspect.signature(factory).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    options = {k: v for k, v in options.items() if takes_any or k in parameters or k not in OFFERED_OPTIONS}
    try:
        return factory(**options)
    except TypeError as e:
        raise VpnavError(f"agent {name}: {e}") from None
