"""Shared test settings."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def one_torch_thread():
    """Tiny models run fastest on one intra-op thread on a shared 2-core machine; restore the count after."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def success_rate():
    """SR recomputed from the trajectories alone: the percentage of predictions (in episode order, R2R submission
    format) whose last viewpoint lies within 3 m of the episode's goal along the full graph's shortest paths."""
    from vpnav.eval.metrics import THRESHOLD

    def compute(graphs, episodes, predictions) -> float:
        reached = []
        for episode, prediction in zip(episodes, predictions, strict=True):
            graph = graphs[episode.scan]
            last = graph.idx(prediction["trajectory"][-1][0])
            reached.append(graph.distances[last, graph.idx(episode.path[-1])] < THRESHOLD)
        return 100.0 * sum(reached) / len(reached)

    return compute
