"""VPNet as a policy: the known graph it keeps, the node features and per-step inputs it builds, the policy
interface the trainer and the agent use."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.sparse.csgraph import shortest_path
from tiny_vpnet import TINY, build_world, make_env

from vpnav.agents.baselines import RandomAgent
from vpnav.data.prompts import PromptImage, salt_and_pepper
from vpnav.env.discrete import Action, Observation
from vpnav.errors import VpnavError
from vpnav.models.policy import ROUTE_READING, NavigationPolicy, StepScores, build_policy
from vpnav.models.route_reader import MOVE_ARROW, MOVE_END
from vpnav.models.vpnet import VPNet, VPNetConfig, VPNetOutput
from vpnav.models.vpnet_policy import (
    STOP,
    EpisodeGraph,
    GraphMemory,
    Navigator,
    NodeFeatureBank,
    VPNetPolicy,
    collate_steps,
    panorama_tokens,
    prompt_tensors,
)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return build_world(tmp_path_factory.mktemp("vpnet_policy") / "world")


def test_node_feature_bank_and_collate():
    bank = NodeFeatureBank(hidden=2, episodes=3)
    views = torch.tensor([[1.0, 0.0], [3.0, 0.0], [0.0, 6.0]])
    other = torch.tensor([[2.0, 2.0], [4.0, 0.0], [9.0, 9.0]])  # episode 2: one view of padding (9, 9)
    # Episode 0 visits node 0, which sees nodes 1 and 2; episode 2, visiting at the same time, sees its node 1.
    bank.visit(torch.tensor([0, 2]), torch.tensor([0, 0]), torch.stack([views, other]), torch.tensor([3, 2]),
               torch.tensor([[1, 2, -1], [1, -1, -1]]), num_nodes=3)
    bank.visit(torch.tensor([0]), torch.tensor([1]), torch.tensor([[[5.0, 5.0], [7.0, 1.0]]]), torch.tensor([2]),
               torch.tensor([[0, 2]]), num_nodes=3)
    feats = bank.features(torch.tensor([0]), 3)[0]
    torch.testing.assert_close(feats[0], views.mean(0))  # visited: all its views, not the later partial view
    torch.testing.assert_close(feats[1], torch.tensor([6.0, 3.0]))  # visited at the second visit
    torch.testing.assert_close(feats[2], torch.tensor([5.0, 0.5]))  # mean of the partial views [3, 0], [7, 1]
    # Episode 2's start averages its two real views only; its node 1 has the one partial view; episode 1 nothing.
    torch.testing.assert_close(bank.features(torch.tensor([2, 1]), 2),
                               torch.tensor([[[3.0, 1.0], [2.0, 2.0]], [[0.0, 0.0], [0.0, 0.0]]]))
    with pytest.raises(ValueError, match="4 nodes asked"):
        bank.features(torch.tensor([0]), 4)

    graph = EpisodeGraph(node_feats=feats, node_step_ids=torch.tensor([1, 2, 0]),
                         node_xyz=torch.tensor([[0.0, 0.0, 0.0], [0.0, 2.0, 0.0], [3.0, 2.0, 0.0]]),
                         pair_dist=torch.tensor([[0.0, 2.0, 5.0], [2.0, 0.0, 3.0], [5.0, 3.0, 0.0]]), current=1,
                         heading=0.0, view_embeds=torch.zeros(2, 2), view_nodes=torch.tensor([0, 2]))
    step = collate_steps([graph, EpisodeGraph(feats[:1], torch.tensor([1]), torch.zeros(1, 3), torch.zeros(1, 1), 0,
                                              0.0, torch.zeros(1, 2), torch.tensor([-1]))])
    assert step.node_feats.shape == (2, 4, 2) and step.view_embeds.shape == (2, 2, 2)
    assert step.node_mask.tolist() == [[True] * 4, [True, True, False, False]]
    assert step.visited_mask.tolist() == [[False, True, True, False], [False, True, False, False]]
    assert step.view_to_node.tolist() == [[1, 3], [0, 0]] and step.view_mask.tolist() == [[True, True], [True, False]]
    torch.testing.assert_close(step.pair_dist[0, 1:, 1:], graph.pair_dist)
    assert float(step.pair_dist[0, 0].abs().sum()) == 0.0
    # Node 3 (row 2) is 3 m to the right of the current node (agent faces +y): heading +90 deg, path 3 m.
    torch.testing.assert_close(step.node_pos[0, 3], torch.tensor([1.0, 0.0, 0.0, 1.0, 3.0, 3.0]), atol=1e-6, rtol=0)


def test_panorama_tokens_keep_one_token_per_candidate():
    feats = np.arange(36, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32)
    headings = np.linspace(-np.pi, np.pi, 36, endpoint=False)
    tokens, angles, nav_types, cand = panorama_tokens(feats, headings, np.zeros(36), np.array([14, 14, 20]),
                                                      np.array([0.1, 0.2, 0.3]), np.array([0.0, 0.0, 0.1]))
    assert tokens.shape == (36 + 3 - 2, 3) and angles.shape == (37, 4)
    assert tokens[:3, 0].tolist() == [14, 14, 20] and 14 not in tokens[3:, 0] and 20 not in tokens[3:, 0]
    assert nav_types.tolist() == [1, 1, 1] + [0] * 34 and cand[:4].tolist() == [0, 1, 2, -1]
    np.testing.assert_allclose(angles[1], [np.sin(0.2), np.cos(0.2), 0.0, 1.0], atol=1e-6)


def test_graph_memory_matches_the_environments_known_graph(world):
    env, episodes = make_env(world, max_steps=8)
    observations = env.reset(episodes)
    memories = [GraphMemory() for _ in episodes]
    walker = RandomAgent(seed=0, min_moves=8, max_moves=8)
    walker.reset(observations)
    while True:
        for memory, obs in zip(memories, observations, strict=True):
            if memory.current < 0 or memory.ids[memory.current] != obs.viewpoint:  # arrived somewhere new
                rows = memory.observe(obs)
                assert [memory.ids[r] for r in rows] == list(obs.candidate_ids)
        if all(obs.done for obs in observations):
            break
        observations, _, _ = env.step(walker.act(observations))
    for i, memory in enumerate(memories):
        graph = env.tables(episodes[i].scan).graph
        assert set(memory.ids) == set(env.seen(i))
        visited = [memory.ids[r] for r in np.flatnonzero(memory.step_ids)]
        assert set(visited) == set(env.visited(i))
        # Known edges: those with a visited end; their all-pairs shortest paths, computed independently.
        index = np.array([graph.index[v] for v in memory.ids])
        lengths = graph.edge_lengths[np.ix_(index, index)]
        known = graph.edge_mask[np.ix_(index, index)] & (memory.step_ids[:, None] > 0 | (memory.step_ids[None, :] > 0))
        expected = shortest_path(np.where(known, lengths, 0.0), directed=False)
        np.testing.assert_allclose(memory.dist, expected, rtol=1e-9, atol=1e-9)
        assert sorted(memory.step_ids[memory.step_ids > 0].tolist()) == list(range(1, len(visited) + 1))
        assert memory.viewpoint(STOP) is None and memory.viewpoint(memory.logit_index(memory.ids[-1])) == memory.ids[-1]


def test_prompt_tensors_pad_floors_and_resize():
    prompts = [[np.full((64, 64, 3), 200, np.uint8)],
               [np.zeros((32, 32, 3), np.uint8), np.full((32, 32, 3), 9, np.uint8)]]
    images, mask = prompt_tensors(prompts, 32)
    assert images.shape == (2, 2, 3, 32, 32) and images.dtype == torch.uint8
    assert mask.tolist() == [[True, False], [True, True]]
    assert int(images[0, 0].min()) == 200 and int(images[1, 1].max()) == 9
    with pytest.raises(VpnavError, match="no prompt images"):
        prompt_tensors([[]], 32)


def test_prompt_tensors_mend_salt_and_pepper_before_resizing_when_asked():
    image = np.full((64, 64, 3), 120, np.uint8)
    noisy = salt_and_pepper(image, 0.2, np.random.default_rng(0))
    assert int(prompt_tensors([[noisy]], 32)[0].max()) > 120  # the noise survives the area filter ...
    mended = prompt_tensors([[noisy]], 32, repair=True)[0]
    assert int(mended.min()) == int(mended.max()) == 120  # ... unless mended first
    assert VPNetConfig.preset("small").prompt_repair and not VPNetConfig.preset("paper").prompt_repair


def test_navigator_scores_only_what_the_agent_may_choose(world):
    env, episodes = make_env(world, size=64)  # prompts of another size are resized to the model's
    model = VPNet(TINY).eval()
    navigator = Navigator(model)
    observations = env.reset(episodes[:3])
    with torch.no_grad():
        navigator.start(observations)
        out = navigator.step(observations, [0, 2])
    assert out.fused_logits.shape[0] == 2
    for row, i in enumerate([0, 2]):
        memory = navigator.memories[i]
        logits = out.fused_logits[row]
        allowed = torch.isfinite(logits).nonzero().squeeze(1).tolist()
        # Stop and every candidate of the start; the start itself (visited) and padding are masked.
        assert allowed == [STOP] + [memory.logit_index(c) for c in observations[i].candidate_ids]
        assert navigator.action(i, STOP).is_stop
        assert navigator.action(i, allowed[1]).viewpoint == observations[i].candidate_ids[0]
    assert len(navigator.memories[1]) == 0  # not stepped


def test_copies_share_the_steps_while_their_inputs_are_the_same(world):
    """Training rolls out k copies of a batch side by side; while a copy has had the first copy's inputs at every
    step, the network runs once for both and hands its output to each. The scores, the later steps and the
    gradients are those of k separate rows."""
    env, episodes = make_env(world)
    model = VPNet(TINY).train()
    runs, encoded = {}, []
    encode_panorama = model.encode_panorama
    model.encode_panorama = lambda feats, *rest: encoded.append(len(feats)) or encode_panorama(feats, *rest)
    for copies in (1, 2):  # copies=1: the same 4 rows, each computed on its own
        model.zero_grad()
        observations = env.reset(episodes[:2] * 2)
        navigator = Navigator(model)
        navigator.start(observations, copies=copies)
        first = navigator.step(observations, [0, 1, 2, 3]).fused_logits
        assert encoded[-1] == 4 // copies  # panoramas encoded at the first step
        same = [Action.move(obs.candidate_ids[0]) for obs in observations]
        observations, _, _ = env.step([same[0], same[1], same[0], Action.stop()])  # episode 1's copy stops
        together = navigator.step(observations, [0, 1, 2]).fused_logits
        assert encoded[-1] == (3 if copies == 1 else 2)  # episode 0's copy still has the same inputs
        moves = [Action.move(obs.candidate_ids[-1]) for obs in observations[:2]]
        observations, _, _ = env.step([*moves, Action.move(observations[2].candidate_ids[0]), None])  # they part
        second = navigator.step(observations, [0, 1, 2]).fused_logits
        assert encoded[-1] == 3
        sum(torch.where(torch.isfinite(x), x, 0.0).sum() for x in (together, second)).backward()
        runs[copies] = (first, together, second,
                        {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    (first, together, second, grads), (first_1, together_1, second_1, grads_1) = runs[2], runs[1]
    torch.testing.assert_close(first, first_1)
    torch.testing.assert_close(first[:2], first[2:], rtol=0, atol=0)  # one computation for both copies
    torch.testing.assert_close(together[0], together[2], rtol=0, atol=0)  # and again at the second step
    torch.testing.assert_close(together, together_1)
    torch.testing.assert_close(second, second_1)
    assert grads.keys() == grads_1.keys()
    for name, grad in grads.items():
        torch.testing.assert_close(grad, grads_1[name], rtol=1e-4, atol=1e-6, msg=name)

    # Copies that start apart (here: another heading, without the compass) are computed row by row.
    from dataclasses import replace

    env, _ = make_env(world, compass=False)
    turned = [episodes[0], replace(episodes[0], heading=np.pi / 2)]
    with torch.no_grad():
        navigator = Navigator(model.eval())
        observations = env.reset(turned)
        navigator.start(observations, copies=2)
        logits = navigator.step(observations, [0, 1]).fused_logits
        alone = Navigator(model)
        alone.start(observations[1:])
        torch.testing.assert_close(logits[1:], alone.step(observations[1:], [0]).fused_logits)


@pytest.mark.parametrize("compass", [True, False])
def test_with_the_compass_the_inputs_are_allocentric(world, compass):
    """Turning the agent in place by whole view steps changes nothing the model sees when it has the compass
    (angles relative to the maps' up), and changes its egocentric inputs without it."""
    from dataclasses import replace

    env, episodes = make_env(world, compass=compass)
    model = VPNet(TINY).eval()
    turned = [replace(episodes[0], heading=0.0), replace(episodes[0], heading=np.pi / 2)]
    navigator = Navigator(model)
    observations = env.reset(turned)
    with torch.no_grad():
        navigator.start(observations)
        logits = navigator.step(observations, [0, 1]).fused_logits
    if compass:
        torch.testing.assert_close(logits[0], logits[1], rtol=1e-4, atol=1e-4)
    else:
        assert not torch.allclose(logits[0], logits[1], atol=1e-3)


def test_vpnet_is_a_navigation_policy_with_vpnets_weights(world):
    policy = build_policy(TINY, seed=1)  # model.kind "vpnet"
    assert isinstance(policy, VPNetPolicy) and isinstance(policy, NavigationPolicy) and policy.training
    plain = VPNet(TINY, seed=1).state_dict()
    assert list(policy.state_dict()) == list(plain)  # checkpoints of either load into the other
    assert all(torch.equal(value, plain[name]) for name, value in policy.state_dict().items())
    assert policy.auxiliary_tasks == (ROUTE_READING,)
    assert build_policy(VPNetConfig.preset("small", **{**TINY.__dict__, "route_tokens": 0})).auxiliary_tasks == ()
    # The groups of the phases schedule: every parameter once, each group in the policy's parameter order.
    groups = policy.parameter_groups()
    assert [(g.name, g.learns_in_pretraining) for g in groups] == [("prompt", True), ("navigation", False)]
    order = {id(p): k for k, p in enumerate(policy.parameters())}
    assert sorted(id(p) for g in groups for p in g.params) == sorted(order)
    assert all([order[id(p)] for p in g.params] == sorted(order[id(p)] for p in g.params) for g in groups)
    prompt_side = [*policy.vit.parameters(), policy.floor_order.weight, *policy.route_reader.parameters()]
    assert {id(p) for p in groups[0].params} == {id(p) for p in prompt_side}

    # A step through the interface gives the navigator's fused logits, the branches to train alongside.
    env, episodes = make_env(world)
    observations = env.reset(episodes[:2])
    with torch.no_grad():
        context = policy.eval().start(observations)
        scores = policy.step(context, observations, [0, 1])
        navigator = Navigator(policy)
        navigator.start(observations)
        out = navigator.step(observations, [0, 1])
    assert isinstance(scores, StepScores) and isinstance(context, Navigator)
    torch.testing.assert_close(scores.logits, out.fused_logits)
    torch.testing.assert_close(scores.branch_logits[0], out.global_logits)
    torch.testing.assert_close(scores.branch_logits[1], out.local_logits)
    assert context.logit_index(0, None) == STOP
    assert context.action(0, context.logit_index(0, observations[0].candidate_ids[0])).viewpoint == \
        observations[0].candidate_ids[0]


def test_vpnet_policy_route_supervision_losses_and_accuracy(world):
    policy = VPNetPolicy(VPNetConfig.preset("small", **{**TINY.__dict__, "route_tokens": 3}), seed=0)
    env, episodes = make_env(world)
    prompts = [env.prompts.get(e) for e in episodes[:3]]
    draws = torch.Generator().manual_seed(0)
    supervision = policy.auxiliary_supervision(prompts, 3.0, draws)
    assert supervision.queries.xy.shape == (3, 3, 2)
    again = policy.auxiliary_supervision(prompts, 3.0, torch.Generator().manual_seed(0))
    assert torch.equal(supervision.queries.xy, again.queries.xy)  # the jitter comes from the generator
    pretraining = policy.pretraining_losses(prompts, supervision)
    assert set(pretraining) == {ROUTE_READING} and pretraining[ROUTE_READING] > 0
    observations = env.reset(episodes[:3] * 2)
    context = policy.start(observations, copies=2, supervision=supervision)
    rollout = policy.auxiliary_losses(context, supervision)
    torch.testing.assert_close(rollout[ROUTE_READING], pretraining[ROUTE_READING])  # the same reader, teacher-forced
    policy.eval()
    with torch.no_grad():
        per_episode = policy.auxiliary_accuracy(prompts)[ROUTE_READING]
        acted = policy.start(env.reset(episodes[:3]))
        assert policy.auxiliary_accuracy(prompts, acted)[ROUTE_READING] == per_episode  # its reading, not a new one
    assert len(per_episode) == len(prompts) and all(0 <= right <= total and total > 0 for right, total in per_episode)
    with pytest.raises(VpnavError, match="drawn prompts"):
        policy.auxiliary_supervision([[PromptImage(p.image, p.floor) for p in prompts[0]]], 0.0, draws)
    without = VPNetPolicy(VPNetConfig.preset("small", **{**TINY.__dict__, "route_tokens": 0}))
    untouched = torch.Generator().manual_seed(0)
    assert without.auxiliary_supervision(prompts, 3.0, untouched) is None
    assert torch.equal(untouched.get_state(), torch.Generator().manual_seed(0).get_state())  # nothing drawn
    assert without.auxiliary_accuracy(prompts) == {} and without.auxiliary_losses(context, None) == {}


def test_a_first_arrow_that_fits_no_neighbour_shifts_the_route_one_move(world):
    """With the compass, at the first step: a first arrow read along a neighbour of the start keeps the drawn route
    as the agent's; one pointing the rule's angle or more away from every neighbour makes its moves come one move
    later. Without the compass, and in training, there is no call."""
    policy = VPNetPolicy(VPNetConfig.preset("small", **{**TINY.__dict__, "undrawn_start_angle": 20.0}), seed=0)
    env, episodes = make_env(world, compass=True)
    starts = env.reset(episodes[:2])
    offsets = np.asarray(starts[0].candidate_positions)[:, :2] - np.asarray(starts[0].position)[:2]
    headings = np.arctan2(offsets[:, 1], offsets[:, 0])
    grid = np.radians(np.arange(360.0))
    gaps = np.degrees(np.abs((grid[:, None] - headings[None, :] + np.pi) % (2 * np.pi) - np.pi).min(1))
    assert gaps.max() > 20.0  # a direction this far from every neighbour exists
    away = np.array([np.cos(grid[gaps.argmax()]), np.sin(grid[gaps.argmax()])])
    policy.eval()
    for direction, lag in ((offsets[0], 0), (away, 1)):
        with torch.no_grad():
            context = policy.start(starts)
            context.prompt.route.moves[0, 0] = torch.tensor([MOVE_ARROW, 10 * direction[0], -10 * direction[1]])
            policy.step(context, starts, [0, 1])
            assert int(context.route_lags[0]) == lag and bool(context.undrawn_starts[0]) == bool(lag)
    without_compass = make_env(world)[0].reset(episodes[:2])
    with torch.no_grad():
        context = policy.start(without_compass)
        context.prompt.route.moves[0, 0] = torch.tensor([MOVE_ARROW, 10 * away[0], -10 * away[1]])
        policy.step(context, without_compass, [0, 1])
    assert int(context.route_lags[0]) == 0
    assert policy.train().start(starts).route_lags is None  # an inference rule: training rollouts make no call


def _arrive(memory: GraphMemory, place: str, places: dict[str, tuple[float, float]],
            neighbours: tuple[str, ...]) -> np.ndarray:
    """The memory arrives at ``place`` of a hand-made flat graph (compass on); returns the neighbours' rows."""
    def at(name: str) -> np.ndarray:
        return np.array([*places[name], 0.0])
    k, empty = len(neighbours), np.zeros(0)
    obs = Observation(0, "scan", place, 0, False, at(place), 0.0, 0.0, np.zeros((36, 1), np.float32), np.zeros(36),
                      np.zeros(36), neighbours, np.zeros(k, np.int64), empty, empty,
                      np.array([np.linalg.norm(at(n) - at(place)) for n in neighbours]),
                      np.array([at(n) for n in neighbours]).reshape(k, 3), ())
    return memory.observe(obs)


PLACES = {"S": (0, 0), "A": (2, 0), "B": (0, 2), "C": (-2, 0), "D": (2.2, 0.4), "A1": (2, -2), "A2": (4, 0),
          "A3": (4, 2), "B1": (1.5, 3.5), "B2": (3.5, 3.5), "D1": (2.2, 2.4)}


@pytest.mark.parametrize("arrows, around, walk, lags, restricted, undrawn", [
    # the first arrow (north-east) fits no neighbour of S, so the route begins at one of them: A is tried and
    # refuted (none of its neighbours is on that arrow), leaving B and C; B1 is on the arrow from B, B2 on the
    # second from B1, and then the route ends: it begins at B, two moves after the start
    (((1, 1), (1, 0)), {"A": ("S", "A1"), "B": ("S", "B1"), "B1": ("B", "B2")}, ("S", "A", "B", "B1", "B2"),
     (1, 2, 2, 2, 2), (("A", "B", "C"), ("B", "C"), ("B1",), ("B2",), ()), True),
    # the same, but nothing of B1's is on the second arrow: B is refuted a move later, and C is left
    (((1, 1), (1, 0)), {"A": ("S", "A1"), "B": ("S", "B1"), "B1": ("B",)}, ("S", "A", "B", "B1"), (1, 2, 2, 4),
     (("A", "B", "C"), ("B", "C"), ("B1",), ("C",)), True),
    # the first arrow fits A, and the second fits A's neighbour A2 (east): the route begins at the start
    (((1, 0), (1, 0)), {"A": ("S", "A1", "A2")}, ("S", "A", "A2"), (0, 0, 0), (("A",), ("A2",), ()), False),
    # the first arrow fits A, the second (north) fits nothing at A but the first fits A2, and the second A3 from
    # there: it begins at A
    (((1, 0), (0, 1)), {"A": ("S", "A1", "A2"), "A2": ("A", "A3")}, ("S", "A", "A2", "A3"), (0, 1, 1, 1),
     (("A",), ("A2",), ("A3",), ()), True),
    # the first arrow fits A and D; the second fits nothing at A, so D, the other place on the first arrow, is
    # next, and the route goes on from there (one move late, for the move to A)
    (((1, 0), (0, 1)), {"S": ("A", "B", "C", "D"), "A": ("S", "A1"), "D": ("S", "D1")}, ("S", "A", "D"), (0, 1, 1),
     (("A", "D"), ("D",), ("D1",)), False),
    # nothing fits anywhere: every neighbour of S is tried, then the search ends at the last one
    (((1, 1), (0, -1)), {"A": ("S",), "B": ("S",), "C": ("S",)}, ("S", "A", "B", "C"), (1, 2, 3, 3),
     (("A", "B", "C"), ("B", "C"), ("C",), ()), True),
])
def test_the_undrawn_start_search_tries_the_starts_neighbours_until_one_fits(world, arrows, around, walk, lags,
                                                                              restricted, undrawn):
    """A hand-made flat graph, the compass on, arrows as the route reader reads them (image y down): as the agent
    arrives, the depth-first search keeps, shifts or refutes where the drawn route begins, and allows only the
    places its next option names."""
    around = {"S": ("A", "B", "C"), "A2": ("A",), "A3": ("A2",), "B2": ("B1",), "D1": ("D",), **around}
    policy = VPNetPolicy(VPNetConfig.preset("small", **{**TINY.__dict__, "undrawn_start_angle": 20.0}), seed=0).eval()
    env, episodes = make_env(world, compass=True)
    with torch.no_grad():
        context = policy.start(env.reset(episodes[:1]))
    moves = context.prompt.route.moves
    moves[0] = torch.tensor([MOVE_END, 0.0, 0.0])  # the route's end after its arrows: the search stops there
    for k, (dx, dy) in enumerate(arrows):
        moves[0, k] = torch.tensor([MOVE_ARROW, 10.0 * dx, -10.0 * dy])
    memory = context.memories[0] = GraphMemory()
    for place, lag, allowed in zip(walk, lags, restricted, strict=True):
        context._search_route_start(0, _arrive(memory, place, PLACES, around[place]))
        assert int(context.route_lags[0]) == lag, place
        rows = context._restricted.get(0, np.zeros(0, np.int64))
        assert sorted(memory.ids[r] for r in rows) == sorted(allowed), place
    assert bool(context.undrawn_starts[0]) == undrawn  # the call the evaluation scores


def test_a_restricted_episode_scores_only_the_starts_untried_neighbours(world):
    """While the undrawn-start search refutes a beginning, that episode's every other action (stop included) is
    masked; the other episodes' scores are untouched."""
    policy = VPNetPolicy(VPNetConfig.preset("small", **{**TINY.__dict__, "undrawn_start_angle": 20.0}), seed=0).eval()
    env, episodes = make_env(world, compass=True)
    with torch.no_grad():
        context = policy.start(env.reset(episodes[:2]))
    logits = torch.randn(2, 6)
    out = VPNetOutput(logits, logits + 1, logits + 2, torch.ones(2, 1), torch.zeros(2, 1), torch.zeros(2, 6, 1))
    context._restricted[1] = np.array([1, 3])  # memory rows 1 and 3: logits 2 and 4
    masked = context._restrict(out, [0, 1])
    for name, shift in (("global_logits", 0), ("local_logits", 1), ("fused_logits", 2)):
        scores = getattr(masked, name)
        assert torch.equal(scores[0], logits[0] + shift)
        assert torch.isfinite(scores[1]).tolist() == [False, False, True, False, True, False]
        assert torch.equal(scores[1, [2, 4]], logits[1, [2, 4]] + shift)
