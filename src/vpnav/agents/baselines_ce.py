"""The continuous setting's baselines: the random walker (lower bound), the geodesic oracle (upper bound) and the
topological map's teacher (the upper bound of imitation on a waypoint source)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vpnav.agents.topo_env import MAX_HIGH_LEVEL_STEPS, TopoEnv, WaypointSource
from vpnav.data.episodes import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from vpnav.env.continuous import ContinuousEnv, ContinuousObservation
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError

ContinuousTeacher = Callable[[int], int]
"""The truth the oracle is given: agent i's next low-level action on its geodesic path (the environment's
``teacher_action``)."""

RANDOM_ACTION_SHARES = {STOP: 0.02, MOVE_FORWARD: 0.68, TURN_LEFT: 0.15, TURN_RIGHT: 0.15}
"""VLN-CE's random baseline draws actions with about these shares (those of its training trajectories)."""


class RandomWalker:
    """Low-level actions drawn at random with RANDOM_ACTION_SHARES until it draws STOP (or the step limit comes).
    Deterministic for a seed and a sequence of batches."""

    observes = False  # it looks at nothing, so the runner renders no panoramas for it

    def __init__(self, seed: int = 0):
        self.rng = np.random.default_rng(seed)
        self.actions = np.array(list(RANDOM_ACTION_SHARES))
        self.shares = np.array(list(RANDOM_ACTION_SHARES.values()))

    def reset(self, observations: list[ContinuousObservation]) -> None:
        """Nothing to remember."""

    def act(self, observations: list[ContinuousObservation]) -> list[int]:
        draws = self.rng.choice(self.actions, size=len(observations), p=self.shares)
        return [STOP if obs.done else int(a) for obs, a in zip(observations, draws, strict=True)]


class GeodesicOracle:
    """Follows the geodesic shortest path to the goal with the low-level actions and stops near it: the upper
    bound. The one continuous agent that sees the truth, through its `teacher` (agent i of the batch is the
    environment's agent i)."""

    observes = False

    def __init__(self, teacher: ContinuousTeacher):
        self.teacher = teacher

    def reset(self, observations: list[ContinuousObservation]) -> None:
        """Nothing to remember: the teacher knows where each agent is."""

    def act(self, observations: list[ContinuousObservation]) -> list[int]:
        return [STOP if obs.done else self.teacher(i) for i, obs in enumerate(observations)]


class TopologicalTeacher:
    """Moves to the place the training's teacher names at every high-level step (``TopoEnv.pseudo_label``: the
    ghost or node on the geodesically shortest way to the goal), walking every move, and stops where it says
    stop: what imitation can reach on a waypoint source. It sees the truth through its ``teacher``, taken by name
    from the high-level environment it steps in (agent i of the batch is the environment's agent i)."""

    def __init__(self, waypoints: WaypointSource, max_steps: int = MAX_HIGH_LEVEL_STEPS):
        self.waypoints = waypoints
        self.max_steps = max_steps
        self.teacher: Callable[[int], str | None] | None = None

    def high_level_env(self, env: ContinuousEnv) -> TopoEnv:
        """``env`` seen through the topological maps of the waypoint source, walking every move."""
        topo = TopoEnv(env, self.waypoints, max_steps=self.max_steps)
        self.teacher = topo.pseudo_label
        return topo

    def reset(self, observations: list[Observation]) -> None:
        """Nothing to remember: the teacher knows where each agent is."""

    def act(self, observations: list[Observation]) -> list[Action]:
        if self.teacher is None:
            raise VpnavError("the teacher steps in the high-level environment it builds (high_level_env)")
        labels = [None if obs.done else self.teacher(i) for i, obs in enumerate(observations)]
        return [Action.stop() if label is None else Action.move(label) for label in labels]


def random_agent(seed: int = 0) -> RandomWalker:
    return RandomWalker(seed)


def oracle_agent(teacher: ContinuousTeacher) -> GeodesicOracle:
    """The oracle, with the truth passed by name: ``teacher=env.teacher_action``."""
    return GeodesicOracle(teacher)


def teacher_agent(waypoints: WaypointSource | None = None, high_level_steps: int = MAX_HIGH_LEVEL_STEPS
                  ) -> TopologicalTeacher:
    """The topological map's teacher on ``waypoints`` (the command line's --waypoints, geometric by default)."""
    if waypoints is None:
        raise VpnavError("the teacher needs a waypoint source (geometric, truth or a waypoint checkpoint)")
    return TopologicalTeacher(waypoints, high_level_steps)
