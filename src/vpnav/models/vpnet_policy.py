"""VPNet as a navigation policy (vpnav.models.policy): the network plus what it keeps of each episode.

``GraphMemory`` is one episode's known graph, built from observations only, with the Eq. 5 node features
(``NodeFeatureBank``); ``Navigator`` turns a batch of observations into the network's inputs (``panorama_tokens``,
``collate_steps``) and runs it; ``VPNetPolicy`` is the network with the policy interface, the one code path of
training and of the VPNet agent. Design notes: docs/architecture.md, "VPNet".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)
from torch import Tensor
from torch.nn.utils.rnn import pad_sequence

from vpnav.data.prompts import PromptImage, repair_salt_and_pepper
from vpnav.env.discrete import Action, Observation, prompt_pixels
from vpnav.errors import VpnavError
from vpnav.models.policy import ROUTE_READING, ParameterGroup, StepScores, device_of
from vpnav.models.route_reader import (
    MOVE_ARROW,
    RouteQueries,
    RouteSupervision,
    reading_accuracy,
    route_loss,
    route_supervision,
)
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
START_CHECKS = 4  # arrows that must fit where they are due before the undrawn-start search takes a beginning
PROMPT_SIDE = ("vit.", "floor_order.", "route_reader.")  # parameter names of the prompt encoder and route reader


# --------------------------------------------------------------------------------------------------------------
# The known graph of an episode and the network's per-step inputs
# --------------------------------------------------------------------------------------------------------------


@dataclass
class _NodeTensors:
    """A NodeFeatureBank's tensors: one row per episode, one column per known node (zeros beyond its graph)."""

    sums: Tensor  # (E, C, H) sum of partial views per node
    counts: Tensor  # (E, C) number of partial views
    visited_feats: Tensor  # (E, C, H)
    visited: Tensor  # (E, C) bool


class NodeFeatureBank:
    """The Eq. 5 view averages of a batch of episodes' known nodes, updated once per visit, for every running
    episode with a few batched operations.

    A visited node's feature is the mean of all its contextual view tokens at the visit; an unvisited node's is
    the mean of the candidate view tokens that pointed at it, from every visit so far. Out-of-place updates keep
    the autograd graph, so a training loop can back-propagate through every stored view.
    """

    def __init__(self, hidden: int, episodes: int):
        self.hidden = hidden
        self.episodes = episodes
        self._nodes: _NodeTensors | None = None  # made at the first visit, on its views' device and dtype

    @property
    def capacity(self) -> int:
        """Node columns held per episode (the largest known graph so far)."""
        return 0 if self._nodes is None else self._nodes.sums.shape[1]

    def _grown(self, num_nodes: int, like: Tensor) -> _NodeTensors:
        """The tensors with at least ``num_nodes`` columns (new columns zero)."""
        nodes = self._nodes
        E = self.episodes
        if nodes is None:
            nodes = _NodeTensors(like.new_zeros(E, 0, self.hidden), like.new_zeros(E, 0),
                                 like.new_zeros(E, 0, self.hidden),
                                 torch.zeros(E, 0, dtype=torch.bool, device=like.device))
        extra = num_nodes - nodes.sums.shape[1]
        if extra > 0:
            nodes = _NodeTensors(F.pad(nodes.sums, (0, 0, 0, extra)), F.pad(nodes.counts, (0, extra)),
                                 F.pad(nodes.visited_feats, (0, 0, 0, extra)), F.pad(nodes.visited, (0, extra)))
        return nodes

    def visit(self, episodes: Tensor, nodes: Tensor, view_embeds: Tensor, view_counts: Tensor, view_nodes: Tensor,
              num_nodes: int) -> None:
        """Record one visit of each episode in ``episodes`` (R,) long, to its node ``nodes`` (R,) long:
        ``view_embeds`` (R, V, H) its view tokens, the first ``view_counts`` (R,) of each row real,
        ``view_nodes`` (R, V) long the known-node index each token leads to (-1 = none, and for padding);
        ``num_nodes`` at least the largest of their known graphs after the visit (so above every node index)."""
        state = self._grown(num_nodes, view_embeds)
        E, C, H = state.sums.shape
        leads = view_nodes >= 0
        targets = (episodes[:, None] * C + view_nodes)[leads]  # flat (episode, node) cells
        sums = state.sums.reshape(E * C, H).index_add(0, targets, view_embeds[leads].to(state.sums.dtype))
        counts = state.counts.reshape(E * C).index_add(0, targets, torch.ones_like(targets, dtype=state.counts.dtype))
        real = torch.arange(view_embeds.shape[1], device=view_embeds.device)[None, :] < view_counts[:, None]
        means = view_embeds.masked_fill(~real[:, :, None], 0.0).sum(1) / view_counts[:, None]  # (R, H)
        cells = episodes * C + nodes
        visited_feats = state.visited_feats.reshape(E * C, H).index_copy(0, cells, means.to(sums.dtype))
        visited = state.visited.reshape(E * C).index_fill(0, cells, True)
        self._nodes = _NodeTensors(sums.view(E, C, H), counts.view(E, C), visited_feats.view(E, C, H),
                                   visited.view(E, C))

    def features(self, episodes: Tensor, num_nodes: int) -> Tensor:
        """(R, num_nodes, H) node features of ``episodes`` (R,) long: visited -> full panorama mean, others ->
        mean of partial views (0 if none, and beyond an episode's graph)."""
        if self._nodes is None:
            raise ValueError("no node has been visited yet")
        if num_nodes > self.capacity:
            raise ValueError(f"{num_nodes} nodes asked of a bank holding {self.capacity}")
        nodes = self._nodes
        sums, counts, visited, visited_feats = (t[:, :num_nodes].index_select(0, episodes)
                                                for t in (nodes.sums, nodes.counts, nodes.visited, nodes.visited_feats))
        partial = sums / counts.clamp(min=1)[:, :, None]
        return torch.where(visited[:, :, None], visited_feats, partial)


@dataclass
class EpisodeGraph:
    """One episode's known graph at one step (no stop node; node i = row i), for graphs built one at a time:
    ``collate_steps`` batches them."""

    node_feats: Tensor  # (n, H) node features (Eq. 5)
    node_step_ids: Tensor  # (n,) long visit order (1 = start); the current node is visited, 0 = unvisited
    node_xyz: Tensor  # (n, 3) camera centres
    pair_dist: Tensor  # (n, n) shortest-path distances in the known graph, metres
    current: int  # row of the current node
    heading: float  # the agent's heading in the frame of node_xyz, radians
    view_embeds: Tensor  # (V, H) the current node's contextual view tokens
    view_nodes: Tensor  # (V,) long row of the node each view token leads to, -1 = none


@dataclass
class KnownGraphs:
    """A batch of episodes' known graphs at one step, padded (no stop node; node i = column i; padding zero, and
    -1 in ``view_nodes``). ``step_inputs`` turns them into the network's StepInputs."""

    node_feats: Tensor  # (B, n, H)
    sizes: Tensor  # (B,) long known nodes per episode
    node_step_ids: Tensor  # (B, n) long visit order (1 = start), 0 = unvisited or padding
    node_xyz: Tensor  # (B, n, 3) camera centres
    pair_dist: Tensor  # (B, n, n) shortest-path distances, metres
    current: Tensor  # (B,) long column of the current node
    heading: Tensor  # (B,) the agent's heading in the frame of node_xyz, radians
    view_embeds: Tensor  # (B, V, H) the current node's contextual view tokens
    view_counts: Tensor  # (B,) long real view tokens per episode
    view_nodes: Tensor  # (B, V) long column of the node each view token leads to, -1 = none or padding

    def step_inputs(self) -> StepInputs:
        """The network's inputs: the stop node prepended at index 0, padding masked; visited = a step id above 0."""
        B, n, _ = self.node_feats.shape
        device, dtype = self.node_feats.device, self.node_feats.dtype
        rows = torch.arange(B, device=device)
        real = torch.arange(n, device=device)[None, :] < self.sizes[:, None]  # (B, n)
        xyz = self.node_xyz.to(dtype)
        positions = relative_position_features(xyz, xyz[rows, self.current][:, None], self.heading.to(dtype)[:, None],
                                               self.pair_dist[rows, self.current].to(dtype))  # (B, n, P)
        step_ids = F.pad(self.node_step_ids.long(), (1, 0))
        view_mask = torch.arange(self.view_embeds.shape[1], device=device)[None, :] < self.view_counts[:, None]
        return StepInputs(node_feats=F.pad(self.node_feats, (0, 0, 1, 0)), node_step_ids=step_ids,
                          node_pos=F.pad(torch.where(real[:, :, None], positions, 0.0), (0, 0, 1, 0)),
                          node_mask=F.pad(real, (1, 0), value=True), visited_mask=step_ids > 0,
                          pair_dist=F.pad(self.pair_dist.to(dtype), (1, 0, 1, 0)), view_embeds=self.view_embeds,
                          view_mask=view_mask, view_to_node=self.view_nodes.long() + 1)  # -1 -> 0 = none


def collate_steps(graphs: Sequence[EpisodeGraph]) -> StepInputs:
    """Pad a batch of episode graphs into StepInputs (KnownGraphs.step_inputs). All tensors of the graphs are
    expected on one device (the model's)."""
    if not graphs:
        raise ValueError("collate_steps needs at least one episode")
    sizes = [g.node_feats.shape[0] for g in graphs]
    B, n = len(graphs), max(sizes)
    ref = graphs[0].node_feats
    pair_dist = ref.new_zeros(B, n, n)
    for b, g in enumerate(graphs):
        pair_dist[b, :sizes[b], :sizes[b]] = g.pair_dist
    device = ref.device
    return KnownGraphs(
        node_feats=pad_sequence([g.node_feats for g in graphs], batch_first=True),
        sizes=torch.tensor(sizes, device=device),
        node_step_ids=pad_sequence([g.node_step_ids.long() for g in graphs], batch_first=True),
        node_xyz=pad_sequence([g.node_xyz.to(ref.dtype) for g in graphs], batch_first=True), pair_dist=pair_dist,
        current=torch.tensor([g.current for g in graphs], device=device),
        heading=torch.tensor([g.heading for g in graphs], device=device, dtype=ref.dtype),
        view_embeds=pad_sequence([g.view_embeds for g in graphs], batch_first=True),
        view_counts=torch.tensor([g.view_embeds.shape[0] for g in graphs], device=device),
        view_nodes=pad_sequence([g.view_nodes.long() for g in graphs], batch_first=True, padding_value=-1),
    ).step_inputs()


def panorama_tokens(view_features: np.ndarray, view_headings: np.ndarray, view_elevations: np.ndarray,
                    candidate_views: np.ndarray, candidate_headings: np.ndarray,
                    candidate_elevations: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """DUET's view-token layout for one panorama: one token per candidate (the feature of the view it is seen in,
    its exact direction), then the views that see no candidate.

    Returns features (V, F), angle features (V, 4), navigability types (V,) and candidate index per token (V,)
    (-1 for plain views); V = K + 36 - (distinct candidate views).
    """
    candidate_views = np.asarray(candidate_views, dtype=np.int64)
    is_plain = np.ones(len(view_features), bool)
    is_plain[candidate_views] = False
    plain = np.flatnonzero(is_plain)
    feats = np.concatenate([view_features[candidate_views], view_features[plain]], axis=0)
    heading = np.concatenate([candidate_headings, view_headings[plain]])
    elevation = np.concatenate([candidate_elevations, view_elevations[plain]])
    angles = np.stack([np.sin(heading), np.cos(heading), np.sin(elevation), np.cos(elevation)], -1)
    k = len(candidate_views)
    nav_types = np.concatenate([np.ones(k, np.int64), np.zeros(len(plain), np.int64)])
    candidate_index = np.concatenate([np.arange(k), np.full(len(plain), -1)])
    return feats.astype(np.float32), angles.astype(np.float32), nav_types, candidate_index



class GraphMemory:
    """One episode's known graph (rows = viewpoints in order of discovery); its node features are the
    Navigator's NodeFeatureBank row of the episode."""

    def __init__(self) -> None:
        self.rows: dict[str, int] = {}
        self.ids: list[str] = []
        self.xyz = np.zeros((0, 3))
        self.dist = np.zeros((0, 0))  # (n, n) shortest paths over the known edges, metres
        self.step_ids = np.zeros(0, np.int64)  # (n,) visit order, 1 = start, 0 = not visited
        self.current = -1
        self.heading = 0.0  # the heading the model's angles are relative to (see Navigator)
        self.compass = False  # whether that heading is the world's (the observations carry the compass)

    def __len__(self) -> int:
        return len(self.ids)

    def _add(self, viewpoints: Sequence[str], positions: np.ndarray) -> np.ndarray:
        """The rows of ``viewpoints`` (positions (k, 3)), added when new; a known one takes its latest position (a
        place of the continuous setting's topological map moves as its sightings are averaged; a graph viewpoint
        never does)."""
        rows = np.empty(len(viewpoints), np.int64)
        for k, viewpoint in enumerate(viewpoints):
            row = self.rows.get(viewpoint)
            if row is None:
                row = self.rows[viewpoint] = len(self.ids)
                self.ids.append(viewpoint)
            rows[k] = row
        xyz = np.empty((len(self.ids), 3))
        xyz[:len(self.xyz)] = self.xyz
        xyz[rows] = positions
        self.xyz = xyz
        return rows

    def observe(self, obs: Observation) -> np.ndarray:
        """Arrive at ``obs.viewpoint``: add it and its candidates, their edges and the visit; returns the rows of
        the candidates (in ``obs.candidate_ids`` order)."""
        current = int(self._add([obs.viewpoint], np.asarray(obs.position)[None])[0])
        neighbours = self._add(obs.candidate_ids, np.asarray(obs.candidate_positions).reshape(-1, 3))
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
        step_ids = np.zeros(n, np.int64)
        step_ids[:len(self.step_ids)] = self.step_ids
        if step_ids[current] == 0:
            step_ids[current] = step_ids.max() + 1
        self.step_ids = step_ids
        self.current = current
        self.compass = obs.heading is not None
        self.heading = 0.0 if self.compass else float(obs.frame_heading)
        return neighbours

    def viewpoint(self, logit_index: int) -> str | None:
        """The viewpoint of a logit index (None for stop)."""
        return None if logit_index == STOP else self.ids[logit_index - 1]

    def logit_index(self, viewpoint: str | None) -> int:
        """The logit index of a known viewpoint (STOP for None)."""
        return STOP if viewpoint is None else 1 + self.rows[viewpoint]



def _same_inputs(a: GraphMemory, b: GraphMemory, tokens_a: tuple[np.ndarray, ...],
                 tokens_b: tuple[np.ndarray, ...]) -> bool:
    """Whether two episodes' known graphs and current view tokens are the same."""
    return (a.ids == b.ids and a.heading == b.heading and np.array_equal(a.xyz, b.xyz)
            and np.array_equal(a.dist, b.dist) and np.array_equal(a.step_ids, b.step_ids)
            and all(np.array_equal(x, y) for x, y in zip(tokens_a, tokens_b, strict=True)))


def prompt_tensors(prompts: Sequence[Sequence[np.ndarray]], size: int, device: torch.device | str = "cpu",
                   repair: bool = False) -> tuple[Tensor, Tensor]:
    """Episodes' prompt images (their pixels, H x W x 3 uint8, in traversal order, as observations carry them) ->
    uint8 images (B, K, 3, S, S) and a mask (B, K) of the real images (from how many each episode has); images
    of another size are resized to S (area filter). ``repair``: salt-and-pepper pixels are mended first
    (vpnav.data.prompts.repair_salt_and_pepper)."""
    if any(len(p) == 0 for p in prompts):
        raise VpnavError("an episode has no prompt images (the environment needs a prompt source)")
    floors = max(len(p) for p in prompts)
    images = np.zeros((len(prompts), floors, size, size, 3), np.uint8)
    mask = np.zeros((len(prompts), floors), bool)
    for b, episode_prompts in enumerate(prompts):
        for k, image in enumerate(episode_prompts):
            if repair:
                image = repair_salt_and_pepper(image)
            if image.shape[:2] != (size, size):
                image = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
            images[b, k] = image
            mask[b, k] = True
    images_t = torch.from_numpy(images).permute(0, 1, 4, 2, 3).to(device)
    return images_t, torch.from_numpy(mask).to(device)


class StartOption(NamedTuple):
    """A place to try in the undrawn-start search: go to one of ``rows`` (memory rows), where drawn move ``due``
    is due, ``fitted`` arrows having fitted in a row on arrival; ``undrawn``: whether the drawn route is then taken
    to begin after the start."""

    rows: np.ndarray
    due: int
    fitted: int
    undrawn: bool


@dataclass
class StartSearch:
    """One episode's search for where its drawn route begins (Navigator._search_route_start): the first drawn
    arrow's direction, the options left, latest last, and the hypothesis followed now (the arrows fitted in a row,
    whether it begins after the start)."""

    first: np.ndarray  # (2,) unit direction in the world's xy
    options: list[StartOption]
    fitted: int = 0
    undrawn: bool = False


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
        self.bank = NodeFeatureBank(model.cfg.hidden, 0)
        self._copies = 1  # the batch's copies
        self._in_step: set[int] = set()  # slots of a later copy that have had their first copy's inputs at
        # every step so far (their memories hold the same), so they take that row's computation
        self.prompt: PromptMemory | None = None
        self.route_lags: np.ndarray | None = None  # (E,) int, with undrawn_start_angle: the moves the drawn route
        # lags the moves made (0: it begins at the start and the agent has not left it)
        self.undrawn_starts: np.ndarray | None = None  # (E,) bool, with undrawn_start_angle: whether the drawn route
        # is taken to begin after the start (its first arrow undrawn)
        self._start_searches: dict[int, StartSearch] = {}  # episodes still testing where their drawn route begins
        self._restricted: dict[int, np.ndarray] = {}  # episodes whose move now must go to one of these rows (the
        # places of the search's option followed)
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
        images, floor_mask = prompt_tensors([obs.prompts for obs in unique], cfg.image_size, self.device,
                                            cfg.prompt_repair)
        prompt = self.model.encode_prompts(images, floor_mask, route_queries)
        if copies > 1:
            prompt = prompt.select(torch.arange(len(unique), device=self.device).repeat(copies))
        self.prompt = prompt
        self.memories = [GraphMemory() for _ in observations]
        self.bank = NodeFeatureBank(cfg.hidden, len(observations))
        self._copies = copies
        self._in_step = set(range(len(observations) // copies, len(observations)))
        self._selected = (tuple(range(len(observations))), self.prompt)
        calls = cfg.undrawn_start_angle > 0 and not self.model.training  # an inference rule: training teaches none
        self.route_lags = np.zeros(len(observations), np.int64) if calls else None
        self.undrawn_starts = np.zeros(len(observations), bool) if calls else None
        self._start_searches, self._restricted = {}, {}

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
            if self.route_lags is not None:
                self._search_route_start(i, neighbours)
            turn = obs.frame_heading - memory.heading  # 0 without a compass
            feats, angles, nav_types, candidate = panorama_tokens(
                obs.view_features, obs.view_headings + turn, obs.view_elevations, obs.candidate_views,
                obs.candidate_headings + turn, obs.candidate_elevations)
            tokens.append((feats, angles, nav_types, np.append(neighbours, -1)[candidate]))
        # k copies of a batch (training's rollouts side by side) see the same inputs for as long as a later copy's
        # episode takes the same actions as the first copy's: the network runs on that row once for both.
        source = self._sources(active, tokens)  # (R,) the row whose computation each row takes
        unique = sorted(set(source))
        place = {r: k for k, r in enumerate(unique)}  # row -> its row among the computed ones
        shared = len(unique) < len(active)
        gather = torch.as_tensor([place[r] for r in source], device=self.device) if shared else None
        views, unique_counts = self._encode_panoramas([tokens[r] for r in unique])  # (U, V, H)
        counts = [unique_counts[place[r]] for r in source]
        if gather is not None:
            views = views.index_select(0, gather)  # (R, V, H)
        R, V, n = len(active), views.shape[1], max(len(self.memories[i]) for i in active)
        step_ids, xyz, dist = np.zeros((R, n), np.int64), np.zeros((R, n, 3)), np.zeros((R, n, n))
        view_nodes = np.full((R, V), -1, np.int64)
        for r, i in enumerate(active):
            memory, size = self.memories[i], len(self.memories[i])
            step_ids[r, :size], xyz[r, :size], dist[r, :size, :size] = memory.step_ids, memory.xyz, memory.dist
            view_nodes[r, :counts[r]] = tokens[r][3]
        to = self.device
        rows = torch.as_tensor(active, device=to)
        current = torch.as_tensor([self.memories[i].current for i in active], device=to)
        view_counts, view_nodes_t = torch.as_tensor(counts, device=to), torch.from_numpy(view_nodes).to(to)
        self.bank.visit(rows, current, views, view_counts, view_nodes_t, n)
        u = torch.as_tensor(unique, device=to)
        graphs = KnownGraphs(
            node_feats=self.bank.features(rows.index_select(0, u), n),
            sizes=torch.as_tensor([len(self.memories[active[r]]) for r in unique], device=to),
            node_step_ids=torch.from_numpy(step_ids[unique]).to(to),
            node_xyz=torch.from_numpy(xyz[unique]).float().to(to),
            pair_dist=torch.from_numpy(dist[unique]).float().to(to), current=current[u],
            heading=torch.as_tensor([self.memories[active[r]].heading for r in unique], dtype=torch.float32,
                                    device=to),
            view_embeds=views.index_select(0, u) if shared else views, view_counts=view_counts[u],
            view_nodes=view_nodes_t[u])
        inputs = graphs.step_inputs()
        if self.route_lags is not None:
            lags = self.route_lags[[active[r] for r in unique]]
            inputs = replace(inputs, route_lag=torch.from_numpy(lags).to(to))
        out = self.model(self._prompts_of(prompt, tuple(active[r] for r in unique)), inputs)
        out = out if gather is None else out.select(gather)
        return self._restrict(out, active) if self._restricted.keys() & set(active) else out

    def _search_route_start(self, i: int, neighbours: np.ndarray) -> None:
        """The undrawn-start rule (VPNetConfig.undrawn_start_angle), at episode i's arrival at a place, its memory
        updated (``neighbours``: the rows of the place's neighbours).

        With the compass a drawn route's arrows lie along the graph's edges, up to the reader's error, so where
        the route begins is tested as the agent goes, depth first (docs/architecture.md):
        - at the start the first arrow read must fit a neighbour; when none does, the route is taken to begin at a
          neighbour of the start (its first arrow undrawn, drop-first noise) and its moves come one move later;
        - at each arrival the arrow due there must fit a neighbour not visited yet, and the next move goes to one
          that fits (the highest scored); the place the route's first move reaches may also be its beginning,
          when the first arrow fits there: an option tried once the route taken from the start fails;
        - an arrow that fits nowhere refutes the latest choice: the agent goes to the latest option left (the
          other places that fit where it passed, that beginning), the start's untried neighbours as the route's
          beginning last, and the lag follows from the arrow due there.
        The search ends once START_CHECKS arrows in a row fit where they are due, at a floor change or the end,
        and when nothing is left to try."""
        assert self.route_lags is not None, "called with the rule on"
        memory = self.memories[i]
        self._restricted.pop(i, None)
        moves = int(memory.step_ids.max()) - 1  # every step reaches a place not visited before
        if moves == 0:
            first = self._drawn_direction(i, 0)
            if first is None or not memory.compass or not len(neighbours):
                return
            fitting = self._fitting(memory, neighbours, first)
            options = [StartOption(neighbours.copy(), 0, 0, True)]  # the start's neighbours as the beginning, last
            if len(fitting):
                options.append(StartOption(fitting, 1, 1, False))
            self._start_searches[i] = search = StartSearch(first, options)
            self._go_on(i, search, moves)
            return
        if i not in self._start_searches:
            return
        search = self._start_searches[i]
        due = moves - int(self.route_lags[i])
        direction = self._drawn_direction(i, due)
        if direction is None:
            del self._start_searches[i]
            return
        if due == 1 and not search.undrawn:  # the route's first move made: here may be its beginning instead
            beginning = self._fitting(memory, neighbours, search.first)
            if len(beginning):
                search.options.append(StartOption(beginning, 1, 1, True))
        fitting = self._fitting(memory, neighbours, direction)
        if len(fitting):
            search.fitted += 1
            if search.fitted >= START_CHECKS:
                del self._start_searches[i]
                self._restricted[i] = fitting
                return
            search.options.append(StartOption(fitting, due + 1, search.fitted, search.undrawn))
        self._go_on(i, search, moves)

    def _go_on(self, i: int, search: StartSearch, moves: int) -> None:
        """Episode i's next move (after ``moves`` moves) goes to the latest option left (places not visited yet),
        with the lag that makes that option's move due there; with no option left the search ends where it stands."""
        assert self.route_lags is not None and self.undrawn_starts is not None, "called with the rule on"
        memory = self.memories[i]
        while search.options:
            option = search.options.pop()
            rows = option.rows[memory.step_ids[option.rows] == 0]
            if len(rows):
                search.options.append(option._replace(rows=rows))  # the places left of it stay an option
                self.route_lags[i] = moves + 1 - option.due
                search.fitted, search.undrawn = option.fitted, option.undrawn
                self.undrawn_starts[i] = option.undrawn
                self._restricted[i] = rows
                return
        del self._start_searches[i]

    def _drawn_direction(self, i: int, move: int) -> np.ndarray | None:
        """The unit direction of episode i's drawn move ``move`` as the route reader read it, in the world's xy
        (image x right, y down; the maps' up is the world's +y), or None when that move is no arrow."""
        route = None if self.prompt is None else self.prompt.route
        if route is None or move >= route.moves.shape[1]:
            return None
        kind, dx, dy = route.moves[i, move].tolist()
        if int(kind) != MOVE_ARROW or dx == dy == 0:
            return None
        return np.array([dx, -dy]) / np.hypot(dx, dy)

    def _fitting(self, memory: GraphMemory, rows: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """The places of ``rows`` not visited yet that lie within ``undrawn_start_angle`` degrees of ``direction``
        seen from the memory's current place (a drawn route never returns to a place it has passed)."""
        rows = rows[memory.step_ids[rows] == 0]
        offsets = memory.xyz[rows, :2] - memory.xyz[memory.current, :2]
        cosines = offsets @ direction / np.maximum(np.linalg.norm(offsets, axis=1), 1e-9)
        return rows[cosines >= np.cos(np.radians(self.model.cfg.undrawn_start_angle))]

    def _restrict(self, out: VPNetOutput, active: Sequence[int]) -> VPNetOutput:
        """``out`` with the rows of restricted episodes (the undrawn-start search) scoring only their allowed
        places: every other action, stop included, -inf."""
        allowed = torch.ones_like(out.fused_logits, dtype=torch.bool)
        for r, i in enumerate(active):
            rows = self._restricted.get(i)
            if rows is not None:
                allowed[r] = False
                allowed[r, torch.from_numpy(rows + 1).to(allowed.device)] = True
        return replace(out, **{name: getattr(out, name).masked_fill(~allowed, -torch.inf)
                               for name in ("global_logits", "local_logits", "fused_logits")})

    def _sources(self, active: Sequence[int], tokens: Sequence[tuple[np.ndarray, ...]]) -> list[int]:
        """For each row of ``active``, the row whose computation it takes: its first copy's, while that slot runs
        and every input so far has been the same (the known graph and the view tokens), else its own. A slot that
        once differs is computed on its own from then on (its feature bank row holds other visits)."""
        unique = len(self.memories) // self._copies
        row_of = {i: r for r, i in enumerate(active)}
        source = list(range(len(active)))
        for r, i in enumerate(active):
            first = row_of.get(i % unique) if i in self._in_step else None
            if first is not None and _same_inputs(self.memories[i % unique], self.memories[i], tokens[first],
                                                  tokens[r]):
                source[r] = first
            else:
                self._in_step.discard(i)
        return source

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
                                            device_of(self), self.cfg.prompt_repair)
        reading = self.read_route(images, floor_mask, supervision.queries)
        assert self.route_reader is not None, "read_route has checked it"
        return {ROUTE_READING: route_loss(reading, supervision, self.route_reader)}

    def auxiliary_accuracy(self, prompts: Sequence[Sequence[PromptImage]], context: Navigator | None = None
                           ) -> dict[str, list[tuple[int, int]]]:
        if self.route_reader is None:
            return {}
        route = None if context is None or context.prompt is None else context.prompt.route
        if route is None or route.moves.shape[0] != len(prompts):
            images, floor_mask = prompt_tensors([prompt_pixels(p) for p in prompts], self.cfg.image_size,
                                                device_of(self), self.cfg.prompt_repair)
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
