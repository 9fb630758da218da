"""VPNet as a navigation policy (vpnav.models.policy): the network plus what it keeps of each episode.

``GraphMemory`` is one episode's known graph, built from observations only, with the Eq. 5 node features
(``NodeFeatureBank``); ``Navigator`` turns a batch of observations into the network's inputs (``panorama_tokens``,
``collate_steps``) and runs it; ``VPNetPolicy`` is the network with the policy interface, the one code path of
training and of the VPNet agent. Design notes: docs/architecture.md, "VPNet".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor
from torch.nn.utils.rnn import pad_sequence

from vpnav.data.prompts import PromptImage
from vpnav.env.discrete import Action, Observation, prompt_pixels
from vpnav.errors import VpnavError
from vpnav.models.policy import ROUTE_READING, ParameterGroup, StepScores, device_of
from vpnav.models.route_reader import RouteQueries, RouteSupervision, reading_accuracy, route_loss, route_supervision
from vpnav.models.vpnet import (
    PromptMemory,
    StepInputs,
    VPNet,
    VPNetConfig,
    VPNetOutput,
    load_pretrained_vit,
    relative_position_features,
)

STOP = 0  # logit index of the stop action
PROMPT_SIDE = ("vit.", "floor_order.", "route_reader.")  # parameter names of the prompt encoder and route reader


# --------------------------------------------------------------------------------------------------------------
# The known graph of an episode and the network's per-step inputs
# --------------------------------------------------------------------------------------------------------------


@dataclass
class _NodeTensors:
    """A NodeFeatureBank's tensors, one row per known node."""

    sums: Tensor  # (n, H) sum of partial views per node
    counts: Tensor  # (n,) number of partial views
    visited_feats: Tensor  # (n, H)
    visited: Tensor  # (n,) bool


class NodeFeatureBank:
    """The Eq. 5 view averages of one episode's known nodes, updated once per visit.

    A visited node's feature is the mean of all its contextual view tokens at the visit; an unvisited node's is
    the mean of the candidate view tokens that pointed at it, from every visit so far. Out-of-place updates keep
    the autograd graph, so a training loop can back-propagate through every stored view.
    """

    def __init__(self, hidden: int):
        self.hidden = hidden
        self._nodes: _NodeTensors | None = None  # made at the first visit, on its views' device and dtype

    def __len__(self) -> int:
        return 0 if self._nodes is None else self._nodes.sums.shape[0]

    def _grown(self, num_nodes: int, like: Tensor) -> _NodeTensors:
        """The tensors with at least ``num_nodes`` rows (new rows zero)."""
        nodes = self._nodes
        if nodes is None:
            nodes = _NodeTensors(like.new_zeros(0, self.hidden), like.new_zeros(0), like.new_zeros(0, self.hidden),
                                 torch.zeros(0, dtype=torch.bool, device=like.device))
        extra = num_nodes - nodes.sums.shape[0]
        if extra > 0:
            nodes = _NodeTensors(F.pad(nodes.sums, (0, 0, 0, extra)), F.pad(nodes.counts, (0, extra)),
                                 F.pad(nodes.visited_feats, (0, 0, 0, extra)), F.pad(nodes.visited, (0, extra)))
        return nodes

    def visit(self, node: int, view_embeds: Tensor, view_nodes: Tensor, num_nodes: int) -> None:
        """Record a visit to ``node``: ``view_embeds`` (V, H) its real view tokens, ``view_nodes`` (V,) long the
        known-node index each token leads to (-1 = none); ``num_nodes`` the known graph's size after the visit."""
        nodes = self._grown(max(num_nodes, node + 1), view_embeds)
        leads = view_nodes >= 0
        targets = view_nodes[leads]
        sums = nodes.sums.index_add(0, targets, view_embeds[leads].to(nodes.sums.dtype))
        counts = nodes.counts.index_add(0, targets, torch.ones_like(targets, dtype=nodes.counts.dtype))
        is_node = torch.arange(sums.shape[0], device=view_embeds.device) == node
        visited_feats = torch.where(is_node[:, None], view_embeds.mean(0).to(sums.dtype), nodes.visited_feats)
        self._nodes = _NodeTensors(sums, counts, visited_feats, nodes.visited | is_node)

    def features(self) -> Tensor:
        """(n, H) node features: visited -> full panorama mean, others -> mean of partial views (0 if none)."""
        if self._nodes is None:
            raise ValueError("no node has been visited yet")
        nodes = self._nodes
        partial = nodes.sums / nodes.counts.clamp(min=1)[:, None]
        return torch.where(nodes.visited[:, None], nodes.visited_feats, partial)


@dataclass
class EpisodeGraph:
    """One episode's known graph at one step, as a graph memory hands it over (no stop node; node i = row i)."""

    node_feats: Tensor  # (n, H) e.g. NodeFeatureBank.features()
    node_step_ids: Tensor  # (n,) long visit order (1 = start); the current node is visited, 0 = unvisited
    node_xyz: Tensor  # (n, 3) camera centres
    pair_dist: Tensor  # (n, n) shortest-path distances in the known graph, metres
    current: int  # row of the current node
    heading: float  # the agent's heading in the frame of node_xyz, radians
    view_embeds: Tensor  # (V, H) the current node's contextual view tokens
    view_nodes: Tensor  # (V,) long row of the node each view token leads to, -1 = none


def collate_steps(graphs: Sequence[EpisodeGraph]) -> StepInputs:
    """Pad a batch of episode graphs into StepInputs (stop node prepended at index 0, padding masked).

    All tensors of the graphs are expected on one device (the model's); visited = a step id above 0."""
    if not graphs:
        raise ValueError("collate_steps needs at least one episode")
    sizes = [g.node_feats.shape[0] for g in graphs]
    B, N = len(graphs), 1 + max(sizes)
    ref = graphs[0].node_feats
    node_feats = pad_sequence([F.pad(g.node_feats, (0, 0, 1, 0)) for g in graphs], batch_first=True)
    step_ids = pad_sequence([F.pad(g.node_step_ids.long(), (1, 0)) for g in graphs], batch_first=True)

    def positions(g: EpisodeGraph) -> Tensor:  # (1 + n, P), zeros for the stop node
        xyz = g.node_xyz.to(ref.dtype)
        return F.pad(relative_position_features(xyz, xyz[g.current], g.heading, g.pair_dist[g.current].to(ref.dtype)),
                     (0, 0, 1, 0))

    node_pos = pad_sequence([positions(g) for g in graphs], batch_first=True)
    pair_dist = ref.new_zeros(B, N, N)
    for b, g in enumerate(graphs):
        pair_dist[b, 1:sizes[b] + 1, 1:sizes[b] + 1] = g.pair_dist
    node_mask = torch.arange(N, device=ref.device)[None, :] <= torch.tensor(sizes, device=ref.device)[:, None]
    view_embeds = pad_sequence([g.view_embeds for g in graphs], batch_first=True)
    view_counts = torch.tensor([g.view_embeds.shape[0] for g in graphs], device=ref.device)
    view_mask = torch.arange(view_embeds.shape[1], device=ref.device)[None, :] < view_counts[:, None]
    view_to_node = pad_sequence([g.view_nodes.long() + 1 for g in graphs], batch_first=True)  # -1 -> 0 = none
    return StepInputs(node_feats=node_feats, node_step_ids=step_ids, node_pos=node_pos, node_mask=node_mask,
                      visited_mask=step_ids > 0, pair_dist=pair_dist, view_embeds=view_embeds, view_mask=view_mask,
                      view_to_node=view_to_node)


def panorama_tokens(view_features: np.ndarray, view_headings: np.ndarray, view_elevations: np.ndarray,
                    candidate_views: np.ndarray, candidate_headings: np.ndarray,
                    candidate_elevations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """DUET's view-token layout for one panorama: one token per candidate (the feature of the view it is seen in,
    its exact direction), then the views that see no candidate.

    Returns features (V, F), angle features (V, 4), navigability types (V,) and candidate index per token (V,)
    (-1 for plain views); V = K + 36 - (distinct candidate views).
    """
    candidate_views = np.asarray(candidate_views, dtype=np.int64)
    plain = np.setdiff1d(np.arange(len(view_features)), candidate_views)
    feats = np.concatenate([view_features[candidate_views], view_features[plain]], axis=0)
    heading = np.concatenate([candidate_headings, view_headings[plain]])
    elevation = np.concatenate([candidate_elevations, view_elevations[plain]])
    angles = np.stack([np.sin(heading), np.cos(heading), np.sin(elevation), np.cos(elevation)], -1)
    k = len(candidate_views)
    nav_types = np.concatenate([np.ones(k, np.int64), np.zeros(len(plain), np.int64)])
    candidate_index = np.concatenate([np.arange(k), np.full(len(plain), -1)])
    return feats.astype(np.float32), angles.astype(np.float32), nav_types, candidate_index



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
        """The row of ``viewpoint``, added when new; a known one takes its latest position (a place of the
        continuous setting's topological map moves as its sightings are averaged; a graph viewpoint never does)."""
        row = self.rows.get(viewpoint)
        if row is None:
            row = self.rows[viewpoint] = len(self.ids)
            self.ids.append(viewpoint)
            self.xyz = np.vstack([self.xyz, position[None]])
        else:
            self.xyz[row] = position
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
    """Builds VPNet's per-step inputs for a batch of episodes and runs the model (training and inference): VPNet's
    episode context (vpnav.models.policy.EpisodeContext).

    It encodes the prompts once at ``start``, then at every ``step`` encodes the panoramas of the running
    episodes in one batch, updates their memories, collates the known graphs and runs the model. Logit k >= 1 of
    an episode is row k - 1 of its memory; 0 is stop. The model's angles (views, node directions) are egocentric,
    relative to the agent's heading, as in DUET; with the compass (``Observation.heading`` set) they are relative
    to the world's +y instead, the up direction of the maps.
    """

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
        prompt = self.prompt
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
        return self.model(self._prompts_of(prompt, tuple(active)), collate_steps(graphs))

    def _prompts_of(self, prompt: PromptMemory, active: tuple[int, ...]) -> PromptMemory:
        """The prompt memory of the running episodes (selected again only when that set changes)."""
        if self._selected is None or self._selected[0] != active:
            self._selected = (active, prompt.select(torch.as_tensor(active, device=self.device)))
        return self._selected[1]

    def _encode_panoramas(self, tokens: Sequence[tuple[np.ndarray, ...]]) -> tuple[Tensor, list[int]]:
        """Pad the view tokens of several panoramas and encode them in one batch -> (B, V, H), real counts."""
        counts = [len(t[0]) for t in tokens]
        B, V, D = len(tokens), max(counts), tokens[0][0].shape[1]
        feats = np.zeros((B, V, D), np.float32)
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


    def logit_index(self, i: int, viewpoint: str | None) -> int:
        """The logit of moving episode i to ``viewpoint``, a viewpoint it has seen (stop for None)."""
        return self.memories[i].logit_index(viewpoint)


# --------------------------------------------------------------------------------------------------------------
# The policy
# --------------------------------------------------------------------------------------------------------------


class VPNetPolicy(VPNet):
    """VPNet with the policy interface (vpnav.models.policy.NavigationPolicy); the same weights as VPNet.

    Its auxiliary task is the route reader's (ROUTE_READING, when ``route_tokens`` > 0): its supervision comes from
    the waypoints the prompts were drawn with, its loss is ``route_loss`` of the reader teacher-forced there.
    """

    @property
    def auxiliary_tasks(self) -> tuple[str, ...]:
        return () if self.route_reader is None else (ROUTE_READING,)

    def start(self, observations: Sequence[Observation], copies: int = 1,
              supervision: RouteSupervision | None = None) -> Navigator:
        navigator = Navigator(self, device_of(self))
        navigator.start(observations, copies=copies, route_queries=None if supervision is None else supervision.queries)
        return navigator

    def step(self, context: Navigator, observations: Sequence[Observation], active: Sequence[int]) -> StepScores:
        out = context.step(observations, active)
        return StepScores(out.fused_logits, (out.global_logits, out.local_logits))

    def auxiliary_supervision(self, prompts: Sequence[Sequence[PromptImage]], jitter: float,
                              generator: torch.Generator) -> RouteSupervision | None:
        if self.route_reader is None:
            return None
        rng = np.random.default_rng(int(torch.randint(2 ** 62, (1,), generator=generator)))
        return route_supervision(prompts, self.route_reader, device_of(self), jitter, rng)

    def auxiliary_losses(self, context: Navigator, supervision: RouteSupervision | None) -> dict[str, Tensor]:
        if supervision is None:
            return {}
        taught = None if context.prompt is None else context.prompt.route_taught
        assert taught is not None and self.route_reader is not None, "started with the reader's supervision"
        first = torch.arange(supervision.moves.shape[0], device=device_of(self))  # the first copy's prompts
        return {ROUTE_READING: route_loss(taught.select(first), supervision, self.route_reader)}

    def pretraining_losses(self, prompts: Sequence[Sequence[PromptImage]], supervision: RouteSupervision | None
                           ) -> dict[str, Tensor]:
        if supervision is None:
            return {}
        images, floor_mask = prompt_tensors([prompt_pixels(p) for p in prompts], self.cfg.image_size,
                                            device_of(self))
        reading = self.read_route(images, floor_mask, supervision.queries)
        assert self.route_reader is not None, "read_route has checked it"
        return {ROUTE_READING: route_loss(reading, supervision, self.route_reader)}

    def auxiliary_accuracy(self, prompts: Sequence[Sequence[PromptImage]]) -> dict[str, tuple[int, int]]:
        if self.route_reader is None:
            return {}
        images, floor_mask = prompt_tensors([prompt_pixels(p) for p in prompts], self.cfg.image_size,
                                            device_of(self))
        route = self.encode_prompts(images, floor_mask).route
        assert route is not None, "a VPNet with a route reader reads every prompt's route"
        read = route.moves.float().cpu()  # (B, R, 3)
        return {ROUTE_READING: reading_accuracy(read, route_supervision(prompts, self.route_reader), self.route_reader)}

    def parameter_groups(self) -> list[ParameterGroup]:
        """The prompt encoder with the route reader, which prompt-only pretraining trains, and the navigation
        layers, which it leaves untouched."""
        named = list(self.named_parameters())
        return [ParameterGroup("prompt", [p for n, p in named if n.startswith(PROMPT_SIDE)], True),
                ParameterGroup("navigation", [p for n, p in named if not n.startswith(PROMPT_SIDE)], False)]


def vpnet_policy(cfg: VPNetConfig, seed: int = 0, pretrained: str | None = None) -> VPNetPolicy:
    """The registry's factory (model.kind "vpnet"): a VPNetPolicy, its prompt encoder from a local Hugging Face
    ViT folder when ``pretrained`` is given (vpnav.models.vpnet.load_pretrained_vit)."""
    policy = VPNetPolicy(cfg, seed=seed)
    if pretrained:
        load_pretrained_vit(policy, pretrained)
    return policy
