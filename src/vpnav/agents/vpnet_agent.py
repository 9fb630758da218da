"""The VPNet agent: a trained VPNet plus, for every running episode, the agent's known graph.

Two pieces are shared with training (vpnav.train.loop), so that both run one code path:

- ``GraphMemory`` is one episode's known graph, built from observations only: the viewpoints seen so far (rows
  in order of discovery), their positions in the episode frame, the visit order, the edges observed from
  visited viewpoints and all-pairs shortest paths over them (updated in O(n^2) per visit, no cubic loop), and
  the Eq. 5 node features (``NodeFeatureBank``).
- ``Navigator`` turns a batch of observations into VPNet inputs: it encodes the prompts once at ``start``,
  then at every ``step`` encodes the panoramas of the running episodes in one batch, updates their memories,
  collates the known graphs and runs the model. Logit k >= 1 of an episode is row k - 1 of its memory; 0 is
  stop. The environment's global planner walks to a chosen node that is not a neighbour. The model's angles
  (views, node directions) are egocentric, relative to the agent's heading, as in DUET; with the compass
  (``Observation.heading`` set) they are relative to the world's +y instead, the up direction of the maps.

``VPNetAgent`` drives a Navigator greedily (argmax of the fused logits) without gradients; ``vpnet_agent``
is the factory the agent registry names ("vpnet"), loading a checkpoint written by ``vpnav train``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError
from vpnav.models.vpnet import (
    EpisodeGraph,
    NodeFeatureBank,
    PromptMemory,
    RouteQueries,
    VPNet,
    VPNetOutput,
    collate_steps,
    panorama_tokens,
)

STOP = 0  # logit index of the stop action


class GraphMemory:
    """One episode's known graph (rows = viewpoints in order of discovery) and its node features."""

    def __init__(self, hidden: int):
        self.rows: dict[str, int] = {}
        self.ids: list[str] = []
        self.xyz = np.zeros((0, 3))
        self.dist = np.zeros((0, 0))  # (n, n) shortest paths over the known edges, metres
        self.step_ids = np.zeros(0, np.int64)  # (n,) visit order, 1 = start, 0 = not visited
        self.current = -1
        self.heading = 0.0  # the heading the model's angles are relative to (see Navigator)
        self.bank = NodeFeatureBank(hidden)

    def __len__(self) -> int:
        return len(self.ids)

    def _add(self, viewpoint: str, position: np.ndarray) -> int:
        row = self.rows.get(viewpoint)
        if row is None:
            row = self.rows[viewpoint] = len(self.ids)
            self.ids.append(viewpoint)
            self.xyz = np.vstack([self.xyz, position[None]])
        return row

    def observe(self, obs: Observation) -> np.ndarray:
        """Arrive at ``obs.viewpoint``: add it and its candidates, their edges and the visit; returns the rows of
        the candidates (in ``obs.candidate_ids`` order)."""
        current = self._add(obs.viewpoint, obs.position)
        neighbours = np.array([self._add(c, p) for c, p in zip(obs.candidate_ids, obs.candidate_positions,
                                                                  strict=True)], np.int64)
        n, old = len(self.ids), self.dist.shape[0]
        dist = np.full((n, n), np.inf)
        dist[:old, :old] = self.dist
        np.fill_diagonal(dist, 0.0)
        # Every new edge touches the current node c: d'(c, y) = min(d(c, y), min_j l(c, j) + d(j, y)), then any
        # pair either avoids c or passes through it once: d'(x, y) = min(d(x, y), d'(x, c) + d'(c, y)).
        from_current = dist[current]
        if len(neighbours):
            from_current = np.minimum(from_current, (obs.candidate_distances[:, None] + dist[neighbours]).min(0))
        self.dist = np.minimum(dist, from_current[:, None] + from_current[None, :])
        self.step_ids = np.pad(self.step_ids, (0, n - len(self.step_ids)))
        if self.step_ids[current] == 0:
            self.step_ids[current] = self.step_ids.max() + 1
        self.current = current
        self.heading = 0.0 if obs.heading is not None else float(obs.frame_heading)
        return neighbours

    def viewpoint(self, logit_index: int) -> str | None:
        """The viewpoint of a logit index (None for stop)."""
        return None if logit_index == STOP else self.ids[logit_index - 1]

    def logit_index(self, viewpoint: str | None) -> int:
        """The logit index of a known viewpoint (STOP for None)."""
        return STOP if viewpoint is None else 1 + self.rows[viewpoint]


def prompt_tensors(prompts: Sequence[Sequence[np.ndarray]], size: int,
                   device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
    """Episodes' prompt images (their pixels, H x W x 3 uint8, in traversal order, as observations carry them) ->
    uint8 images (B, K, 3, S, S) and a mask (B, K) of the real images (from how many each episode has); images
    of another size are resized to S (area filter)."""
    if any(len(p) == 0 for p in prompts):
        raise VpnavError("an episode has no prompt images (the environment needs a prompt source)")
    floors = max(len(p) for p in prompts)
    images = np.zeros((len(prompts), floors, size, size, 3), np.uint8)
    mask = np.zeros((len(prompts), floors), bool)
    for b, episode_prompts in enumerate(prompts):
        for k, image in enumerate(episode_prompts):
            if image.shape[:2] != (size, size):
                image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
            images[b, k] = image
            mask[b, k] = True
    images_t = torch.from_numpy(images).permute(0, 1, 4, 2, 3).to(device)
    return images_t, torch.from_numpy(mask).to(device)


class Navigator:
    """Builds VPNet's per-step inputs for a batch of episodes and runs the model (training and inference)."""

    def __init__(self, model: VPNet, device: torch.device | str = "cpu"):
        self.model = model
        self.device = torch.device(device)
        self.memories: list[GraphMemory] = []
        self.prompt: PromptMemory | None = None
        self._selected: tuple[tuple[int, ...], PromptMemory] | None = None  # the running episodes' prompts

    def start(self, observations: Sequence[Observation], copies: int = 1,
              route_queries: RouteQueries | None = None) -> None:
        """New episodes: encode their prompts once and start empty memories.

        With ``copies`` = k the batch is k repetitions of the same episodes in the same order (training rolls
        out each episode twice): only the first repetition's prompts are encoded. ``route_queries`` (training)
        teacher-force the model's route reader for the first repetition.
        """
        cfg = self.model.cfg
        if len(observations) % copies:
            raise ValueError(f"{len(observations)} observations are not {copies} copies of a batch")
        dims = {obs.view_features.shape[1] for obs in observations}
        if dims != {cfg.view_feature_dim}:
            raise VpnavError(f"the model expects {cfg.view_feature_dim}-D view features but the environment gives "
                             f"{', '.join(map(str, sorted(dims)))}-D ones (another feature file?)")
        unique = observations[:len(observations) // copies]
        images, floor_mask = prompt_tensors([obs.prompts for obs in unique], cfg.image_size, self.device)
        prompt = self.model.encode_prompts(images, floor_mask, route_queries)
        if copies > 1:
            prompt = prompt.select(torch.arange(len(unique), device=self.device).repeat(copies))
        self.prompt = prompt
        self.memories = [GraphMemory(cfg.hidden) for _ in observations]
        self._selected = (tuple(range(len(observations))), self.prompt)

    def step(self, observations: Sequence[Observation], active: Sequence[int]) -> VPNetOutput:
        """Scores of the episodes ``active`` (indices into the batch) at their current observations; row r of the
        output belongs to episode active[r]."""
        if self.prompt is None:
            raise RuntimeError("Navigator.step before start")
        tokens = []
        for i in active:
            obs = observations[i]
            memory = self.memories[i]
            neighbours = memory.observe(obs)
            turn = obs.frame_heading - memory.heading  # 0 without a compass
            feats, angles, nav_types, candidate = panorama_tokens(
                obs.view_features, obs.view_headings + turn, obs.view_elevations, obs.candidate_views,
                obs.candidate_headings + turn, obs.candidate_elevations)
            tokens.append((feats, angles, nav_types, np.append(neighbours, -1)[candidate]))
        views, counts = self._encode_panoramas(tokens)
        graphs = []
        for r, i in enumerate(active):
            memory = self.memories[i]
            view_embeds = views[r, :counts[r]]
            view_nodes = torch.from_numpy(tokens[r][3]).to(self.device)
            memory.bank.visit(memory.current, view_embeds, view_nodes, len(memory))
            graphs.append(EpisodeGraph(
                node_feats=memory.bank.features(),
                node_step_ids=torch.from_numpy(memory.step_ids).to(self.device),
                node_xyz=torch.from_numpy(memory.xyz).float().to(self.device),
                pair_dist=torch.from_numpy(memory.dist).float().to(self.device),
                current=memory.current, heading=memory.heading, view_embeds=view_embeds, view_nodes=view_nodes))
        return self.model(self._prompts_of(tuple(active)), collate_steps(graphs))

    def _prompts_of(self, active: tuple[int, ...]) -> PromptMemory:
        """The prompt memory of the running episodes (selected again only when that set changes)."""
        if self._selected is None or self._selected[0] != active:
            self._selected = (active, self.prompt.select(torch.as_tensor(active, device=self.device)))
        return self._selected[1]

    def _encode_panoramas(self, tokens: list[tuple[np.ndarray, ...]]) -> tuple[Tensor, list[int]]:
        """Pad the view tokens of several panoramas and encode them in one batch -> (B, V, H), real counts."""
        counts = [len(t[0]) for t in tokens]
        B, V, F = len(tokens), max(counts), tokens[0][0].shape[1]
        feats = np.zeros((B, V, F), np.float32)
        angles = np.zeros((B, V, 4), np.float32)
        nav_types = np.zeros((B, V), np.int64)
        mask = np.zeros((B, V), bool)
        for b, (f, a, n, _) in enumerate(tokens):
            feats[b, :counts[b]], angles[b, :counts[b]], nav_types[b, :counts[b]] = f, a, n
            mask[b, :counts[b]] = True
        to = self.device
        views = self.model.encode_panorama(torch.from_numpy(feats).to(to), torch.from_numpy(angles).to(to),
                                           torch.from_numpy(nav_types).to(to), torch.from_numpy(mask).to(to))
        return views, counts

    def action(self, i: int, logit_index: int) -> Action:
        """The environment action of logit ``logit_index`` for episode i."""
        viewpoint = self.memories[i].viewpoint(logit_index)
        return Action.stop() if viewpoint is None else Action.move(viewpoint)


class VPNetAgent:
    """Greedy VPNet: each step the action with the highest fused score (stop or a known unvisited node). A model
    whose weights are bf16 runs under bf16 autocast (its inputs stay fp32; layer norms and softmaxes run in fp32)."""

    def __init__(self, model: VPNet, device: torch.device | str = "cpu"):
        self.model = model.eval()
        self.navigator = Navigator(model, device)
        self.bf16 = model.stop_node.dtype == torch.bfloat16

    def inference_context(self) -> contextlib.AbstractContextManager:
        """What reset and act run under: no gradients, and bf16 autocast when the weights are bf16 (for callers
        that drive the navigator directly)."""
        stack = contextlib.ExitStack()
        stack.enter_context(torch.no_grad())
        if self.bf16:
            stack.enter_context(torch.autocast(self.navigator.device.type, dtype=torch.bfloat16))
        return stack

    def reset(self, observations: list[Observation]) -> None:
        with self.inference_context():
            self.navigator.start(observations)

    def act(self, observations: list[Observation]) -> list[Action]:
        actions = [Action.stop()] * len(observations)
        active = [i for i, obs in enumerate(observations) if not obs.done]
        if active:
            with self.inference_context():
                choices = self.navigator.step(observations, active).fused_logits.argmax(-1).tolist()
            for i, choice in zip(active, choices, strict=True):
                actions[i] = self.navigator.action(i, choice)
        return actions


def vpnet_agent(seed: int = 0, ckpt: str | os.PathLike | None = None,
                device: str = "cpu") -> VPNetAgent:
    """The registry's factory: a VPNet agent from a checkpoint of `vpnav train` (e.g. RUN/best.pt).

    The agent is deterministic (greedy), so ``seed`` changes nothing; it is accepted as every agent's option.
    """
    from vpnav.train.checkpoint import load_trained  # the training package imports this module

    if ckpt is None:
        raise VpnavError("the vpnet agent needs a checkpoint: pass --ckpt RUN/best.pt")
    model, cfg = load_trained(Path(ckpt), device=device)
    return VPNetAgent(inference_precision(model, cfg.amp, device), device)


def inference_precision(model: VPNet, amp: bool, device: torch.device | str) -> VPNet:
    """The model in the precision it runs in for inference: with bf16 weights when it was trained in bf16
    autocast (``amp``) and bf16 is fast on ``device`` (no cast of every weight at every step), else as it is."""
    from vpnav.train.loop import bf16_is_fast

    return model.to(torch.bfloat16) if amp and bf16_is_fast(torch.device(device)) else model
