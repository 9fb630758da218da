"""The agent protocol and the registry of agents the command line can name.

An agent maps a batch of observations to a batch of actions. It is a plain object: the evaluation runner, the
trainer or a web server drives it one step at a time (reset once per batch of episodes, then act until every
episode is done). Observations of finished episodes still come in (``obs.done``); their actions are ignored.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from vpnav.env.discrete import Action, DiscreteEnv, Observation
from vpnav.errors import VpnavError


@runtime_checkable
class Agent(Protocol):
    def reset(self, observations: list[Observation]) -> None:
        """Start a new batch of episodes; `observations` are their first observations."""

    def act(self, observations: list[Observation]) -> list[Action]:
        """One action per observation."""


# name -> "module:factory"; a factory is called as factory(env, **options) and returns an Agent.
# The options in OFFERED_OPTIONS go to every agent whose factory takes them (an agent without randomness need
# not take a seed; `mpp` and `form` describe the prompts: the maps' metres per pixel and the prompt form);
# any other option is the agent's own and an error when its factory does not take it.
OFFERED_OPTIONS = ("seed", "mpp", "form")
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


def make_agent(name: str, env: DiscreteEnv, **options) -> Agent:
    """Build the agent called `name` for `env`; a VpnavError for an unknown agent or an option it does not take."""
    factory = agent_factory(name)
    parameters = inspect.signature(factory).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    options = {k: v for k, v in options.items() if takes_any or k in parameters or k not in OFFERED_OPTIONS}
    try:
        return factory(env, **options)
    except TypeError as e:
        raise VpnavError(f"agent {name}: {e}") from None
