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

from vpnav.env.continuous import ContinuousObservation
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError


@runtime_checkable
class Agent(Protocol):
    def reset(self, observations: list[Observation]) -> None:
        """Start a new batch of episodes; `observations` are their first observations."""

    def act(self, observations: list[Observation]) -> list[Action]:
        """One action per observation."""


@runtime_checkable
class ContinuousAgent(Protocol):
    def reset(self, observations: list[ContinuousObservation]) -> None:
        """Start a new batch of continuous episodes; `observations` are their first observations."""

    def act(self, observations: list[ContinuousObservation]) -> list[int]:
        """One low-level action id (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT) per observation.

        An agent whose class sets `observes = False` looks at none of the views, and the runner then renders
        none (the random walker, the oracle)."""


@runtime_checkable
class HighLevelAgent(Protocol):
    """An agent of the topological map (VPNet-CE, the map's teacher): it steps in the high-level environment it
    builds around the runner's continuous one, one place (or stop) per observation."""

    def high_level_env(self, env: Any) -> Any:
        """The environment it steps in (a vpnav.agents.topo_env.TopoEnv around ``env``)."""

    def reset(self, observations: list[Observation]) -> None:
        """Start a new batch of episodes."""

    def act(self, observations: list[Observation]) -> list[Action]:
        """One high-level action per observation."""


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
# The continuous setting's agents map ContinuousObservations to low-level action ids (vpnav.env.continuous); the
# oracle's `teacher` is then the environment's teacher_action (agent i's next low-level action on its geodesic).
# The topological map's teacher (the training's pseudo label) takes its truth by name from the high-level
# environment it steps in (vpnav.agents.baselines_ce.TopologicalTeacher).
CE_AGENTS = {
    "random": "vpnav.agents.baselines_ce:random_agent",
    "oracle": "vpnav.agents.baselines_ce:oracle_agent",
    "follower": "vpnav.agents.follower_ce:follower_agent",
    "vpnet": "vpnav.agents.vpnet_agent:vpnet_ce_agent",
    "teacher": "vpnav.agents.baselines_ce:teacher_agent",
}
SETTINGS = {"discrete": AGENTS, "ce": CE_AGENTS}


def _registry(setting: str) -> dict[str, str]:
    if setting not in SETTINGS:
        raise VpnavError(f"unknown setting {setting!r} (discrete or ce)")
    return SETTINGS[setting]


def _factory(name: str, setting: str = "discrete") -> Callable[..., Any] | None:
    module_name, attribute = _registry(setting)[name].split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name != module_name:
            raise
        return None
    return getattr(module, attribute, None)


def agent_names(setting: str = "discrete") -> list[str]:
    """The registered agents of a setting whose code is present."""
    return [name for name in _registry(setting) if _factory(name, setting) is not None]


def agent_factory(name: str, setting: str = "discrete") -> Callable[..., Any]:
    """The factory of a registered agent; a VpnavError naming the available ones when it is unknown."""
    factory = _factory(name, setting) if name in _registry(setting) else None
    if factory is None:
        where = "" if setting == "discrete" else f" in the {setting} setting"
        raise VpnavError(f"unknown agent {name!r}{where} (available: {', '.join(agent_names(setting))})")
    return factory


def make_agent(name: str, **options: Any) -> Agent:
    """Build the discrete agent called `name` from its options (see OFFERED_OPTIONS); a VpnavError for an unknown
    agent or an option it does not take."""
    agent: Agent = _build(name, "discrete", options)
    return agent


def make_continuous_agent(name: str, **options: Any) -> ContinuousAgent:
    """Build the continuous-setting agent called `name` (CE_AGENTS) as make_agent builds a discrete one."""
    agent: ContinuousAgent = _build(name, "ce", options)
    return agent


def _build(name: str, setting: str, options: dict[str, Any]) -> Any:
    factory = agent_factory(name, setting)
    parameters = inspect.signature(factory).parameters
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in parameters.values())
    options = {k: v for k, v in options.items() if takes_any or k in parameters or k not in OFFERED_OPTIONS}
    try:
        return factory(**options)
    except TypeError as e:
        raise VpnavError(f"agent {name}: {e}") from None
