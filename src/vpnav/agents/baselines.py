"""Baselines that need no training: the random walker (lower bound) and the oracle (upper bound)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vpnav.env.discrete import Action, Observation

Teacher = Callable[[int], str | None]
"""The truth the oracle is given: agent i's next viewpoint on its shortest path to the goal, None at the goal
(the environment's ``teacher_next``)."""


class RandomAgent:
    """The R2R random baseline: a uniformly random neighbour each step, then a stop.

    Each episode draws its number of moves uniformly in [min_moves, max_moves] (3 to 6 by default: R2R's
    reference paths have 4 to 7 viewpoints). Deterministic for a seed and a sequence of batches.
    """

    def __init__(self, seed: int = 0, min_moves: int = 3, max_moves: int = 6):
        if not 0 <= min_moves <= max_moves:
            raise ValueError(f"need 0 <= min_moves <= max_moves, got {min_moves} and {max_moves}")
        self.rng = np.random.default_rng(seed)
        self.min_moves = min_moves
        self.max_moves = max_moves
        self._budgets = np.zeros(0, int)

    def reset(self, observations: list[Observation]) -> None:
        self._budgets = self.rng.integers(self.min_moves, self.max_moves + 1, size=len(observations))

    def act(self, observations: list[Observation]) -> list[Action]:
        picks = self.rng.random(len(observations))
        actions = []
        for obs, budget, pick in zip(observations, self._budgets, picks, strict=True):
            if obs.done or obs.step >= budget or not obs.candidate_ids:
                actions.append(Action.stop())
            else:
                actions.append(Action.move(obs.candidate_ids[int(pick * len(obs.candidate_ids))]))
        return actions


class OracleAgent:
    """Follows the shortest path to the goal and stops there: the upper bound (SR 100).

    The one agent allowed to see the truth: it asks its `teacher` (the environment's ``teacher_next``) for the
    next viewpoint on the shortest path, so agent i of the batch must be the environment's agent i.
    """

    def __init__(self, teacher: Teacher):
        self.teacher = teacher

    def reset(self, observations: list[Observation]) -> None:
        """Nothing to remember: the teacher knows where each agent is."""

    def act(self, observations: list[Observation]) -> list[Action]:
        actions = []
        for i, obs in enumerate(observations):
            target = None if obs.done else self.teacher(i)
            actions.append(Action.stop() if target is None else Action.move(target))
        return actions


def random_agent(seed: int = 0) -> RandomAgent:
    return RandomAgent(seed=seed)


def oracle_agent(teacher: Teacher) -> OracleAgent:
    """The oracle, with the truth passed by name: ``teacher=env.teacher_next``."""
    return OracleAgent(teacher)
