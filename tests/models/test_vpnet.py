"""VPNet: presets, shapes, masks, floor handling, the local-to-global mapping, gradients and a small learning check."""

from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)

from vpnav.errors import VpnavError
from vpnav.models.route_reader import MOVE_ARROW, MOVE_END, RouteQueries
from vpnav.models.vit import explicit_attention, save_hf_vit
from vpnav.models.vpnet import StepInputs, VPNet, VPNetConfig, angle_features, build_vpnet, load_pretrained_vit
from vpnav.models.vpnet_policy import EpisodeGraph, NodeFeatureBank, collate_steps

TINY = dict(hidden=32, n_heads=2, dropout=0.0, image_size=32, patch_size=16, prompt_layers=1, pano_layers=1,
            graph_layers=1, local_layers=1, view_feature_dim=8, prompt_stem="patch", route_tokens=0)  # the paper's
V = 6  # view tokens per panorama in the tiny tests



def tiny(seed: int = 0, **overrides) -> VPNet:
    return build_vpnet("small", seed=seed, **{**TINY, **overrides}).eval()


def random_graph(gen: torch.Generator, hidden: int, n: int, visited: int) -> EpisodeGraph:
    """n known nodes, the first ``visited`` of them visited (the last of those is current); the current node's
    first views lead to the unvisited nodes and to the previous node."""
    steps = torch.zeros(n, dtype=torch.long)
    steps[:visited] = torch.arange(1, visited + 1)
    current = visited - 1
    view_nodes = torch.full((V,), -1)
    unvisited = torch.arange(visited, n)[: V - 1]
    view_nodes[: len(unvisited)] = unvisited
    if current > 0:
        view_nodes[V - 1] = current - 1
    return EpisodeGraph(node_feats=torch.randn(n, hidden, generator=gen), node_step_ids=steps,
                        node_xyz=torch.randn(n, 3, generator=gen) * 3, pair_dist=torch.rand(n, n, generator=gen) * 8,
                        current=current, heading=0.4, view_embeds=torch.randn(V, hidden, generator=gen),
                        view_nodes=view_nodes)


def batch(model: VPNet, sizes=((5, 1), (7, 3), (4, 2)), floors=(1, 2, 1), seed: int = 0):
    """Random prompts (B, K, 3, S, S), floor mask, a collated step and its episode graphs for len(sizes) episodes."""
    gen = torch.Generator().manual_seed(seed)
    S = model.cfg.image_size
    K = max(floors)
    images = torch.rand(len(floors), K, 3, S, S, generator=gen)
    floor_mask = torch.arange(K)[None, :] < torch.tensor(floors)[:, None]
    graphs = [random_graph(gen, model.cfg.hidden, n, visited) for n, visited in sizes]
    return images, floor_mask, collate_steps(graphs), graphs


def run(model: VPNet, images, floor_mask, step: StepInputs):
    with torch.no_grad():
        return model(model.encode_prompts(images, floor_mask), step)


def test_presets_and_parameter_counts():
    with torch.device("meta"):
        paper = build_vpnet("paper")
    assert 150e6 < paper.num_parameters() < 200e6  # 178.65 M; the reference implementation has 178.7 M
    assert (paper.cfg.prompt_layers, paper.cfg.pano_layers, paper.cfg.graph_layers, paper.cfg.local_layers) == (
        12, 2, 4, 4)
    small = build_vpnet("small")
    assert small.num_parameters() < 5e6
    assert build_vpnet("small", hidden=64).cfg.hidden == 64
    with pytest.raises(VpnavError, match="unknown VPNet config 'huge'"):
        VPNetConfig.preset("huge")
    with pytest.raises(VpnavError, match="layerz"):
        VPNetConfig.preset("small", layerz=3)


def test_small_preset_shapes():
    model = build_vpnet("small").eval()
    cfg = model.cfg
    images, floor_mask, *_ = batch(model, floors=(1, 2, 1))
    prompt = model.encode_prompts(images, floor_mask)
    T, R = cfg.vit_config().n_tokens, cfg.route_tokens  # floor tokens, then the route reader's move tokens
    assert R == 7 and prompt.tokens.shape == (3, 2 * T + R, cfg.hidden) and prompt.mask.shape == (3, 2 * T + R)
    assert prompt.mask.sum(1).tolist() == [T + R, 2 * T + R, T + R]
    views = model.encode_panorama(torch.randn(3, 36, cfg.view_feature_dim), torch.randn(3, 36, 4),
                                  torch.randint(0, 2, (3, 36)))
    assert views.shape == (3, 36, cfg.hidden)
    gen = torch.Generator().manual_seed(1)
    graphs = [random_graph(gen, cfg.hidden, n, 1) for n in (4, 9, 6)]
    for g, v in zip(graphs, views, strict=True):
        g.view_embeds, g.view_nodes = v, F.pad(g.view_nodes, (0, 36 - V), value=-1)
    out = model(prompt, collate_steps(graphs))
    for logits in (out.global_logits, out.local_logits, out.fused_logits):
        assert logits.shape == (3, 10)
    assert out.sigma.shape == (3, 1) and bool(((out.sigma > 0) & (out.sigma < 1)).all())
    assert out.view_logits.shape == (3, 37)


def test_geometry_only_views_without_visual_features():
    model = tiny(view_feature_dim=0)
    angles = angle_features(torch.linspace(-3, 3, V).expand(2, V), torch.zeros(2, V))
    views = model.encode_panorama(torch.zeros(2, V, 0), angles, torch.tensor([[1, 0, 0, 0, 0, 0]] * 2))
    assert views.shape == (2, V, model.cfg.hidden) and bool(torch.isfinite(views).all())
    assert model.view_proj is None


def test_masks_visited_current_padding_and_stop():
    model = tiny()
    images, floor_mask, step, graphs = batch(model, sizes=((5, 1), (7, 3), (4, 2)))
    out = run(model, images, floor_mask, step)
    allowed = step.node_mask & ~step.visited_mask
    assert bool(allowed[:, 0].all())  # stop is a real, unvisited node
    for logits in (out.global_logits, out.local_logits, out.fused_logits):
        assert bool(torch.isfinite(logits[allowed]).all())
        assert bool(torch.isneginf(logits[~allowed]).all())
    # Episode 1 has visited nodes 1..3 (current = 3) and padding after its 7 nodes is absent; episode 0 pads 6, 7.
    assert torch.isneginf(out.fused_logits[1, 1:4]).all() and torch.isneginf(out.fused_logits[0, 6:]).all()
    # Non-navigable views get -inf in the local view scores, stop never.
    navigable = F.pad(step.view_to_node > 0, (1, 0), value=True)
    assert bool(torch.isneginf(out.view_logits[~navigable]).all()) and bool(torch.isfinite(out.view_logits[:, 0]).all())
    probs = out.fused_logits.softmax(-1)
    assert torch.allclose(probs.sum(-1), torch.ones(3))


def test_padded_floor_and_padded_nodes_change_nothing():
    model = tiny()
    images, floor_mask, step, graphs = batch(model, floors=(1, 2, 1))
    base = run(model, images, floor_mask, step).fused_logits
    # A third, padded floor image (random pixels) for every episode.
    extra = torch.cat([images, torch.rand(images[:, :1].shape, generator=torch.Generator().manual_seed(9))], dim=1)
    padded = run(model, extra, F.pad(floor_mask, (0, 1)), step).fused_logits
    torch.testing.assert_close(padded, base, rtol=1e-5, atol=1e-5)
    # An episode alone gives the same scores as inside a padded batch.
    alone = run(model, images[:1, :1], floor_mask[:1, :1], collate_steps(graphs[:1])).fused_logits
    torch.testing.assert_close(alone[0], base[0, :6], rtol=1e-5, atol=1e-5)


def test_floor_order_matters_and_max_floors_keeps_the_last():
    model = tiny()
    images, floor_mask, step, _ = batch(model, floors=(2, 2, 2))
    allowed = step.node_mask & ~step.visited_mask
    with torch.no_grad():  # order embeddings as large as after training; at init (std 0.02) the effect is ~1e-6
        model.floor_order.weight.copy_(torch.randn(model.floor_order.weight.shape,
                                                   generator=torch.Generator().manual_seed(0)))
    with torch.no_grad():  # Eq. 1: a floor's tokens are ViT(P_k) + b_k with k its place in the order
        ab = model.encode_prompts(images, floor_mask).tokens
        ba = model.encode_prompts(images.flip(1), floor_mask).tokens
    T = model.cfg.vit_config().n_tokens
    order = model.floor_order.weight
    torch.testing.assert_close(ab[:, :T] - ba[:, T:], (order[0] - order[1]).expand(3, T, -1), rtol=1e-5, atol=1e-5)
    base = run(model, images, floor_mask, step).fused_logits
    swapped = run(model, images.flip(1), floor_mask, step).fused_logits
    assert float((base - swapped)[allowed].abs().max()) > 1e-5  # float noise is ~1e-7 (attention nearly uniform)
    with torch.no_grad():  # without order embeddings the floors are an unordered set of tokens
        model.floor_order.weight.zero_()
    torch.testing.assert_close(run(model, images.flip(1), floor_mask, step).fused_logits,
                               run(model, images, floor_mask, step).fused_logits, rtol=1e-5, atol=1e-5)
    last_only = tiny(max_floors=1)
    kept = run(last_only, images, floor_mask, step).fused_logits
    torch.testing.assert_close(kept, run(last_only, images[:, 1:], floor_mask[:, 1:], step).fused_logits)
    with pytest.raises(ValueError, match="real images first"):
        model.encode_prompts(images, torch.tensor([[False, True]] * 3))


def test_determinism_by_seed():
    images, floor_mask, step, graphs = batch(tiny())
    first = run(tiny(seed=3), images, floor_mask, step).fused_logits
    torch.testing.assert_close(run(tiny(seed=3), images, floor_mask, step).fused_logits, first, rtol=0, atol=0)
    assert not torch.allclose(run(tiny(seed=4), images, floor_mask, step).fused_logits, first)


def test_local_scores_map_to_the_global_space_with_backtracking():
    # Nodes: 0 stop, 1 previous (visited), 2 current (visited), 3-4 unvisited neighbours, 5 unvisited elsewhere.
    view_scores = torch.tensor([[0.5, 2.0, 3.0, -1.0, 7.0, 9.0]])  # stop, then 5 view tokens
    view_to_node = torch.tensor([[3, 4, 1, 0, 1]])  # two views lead back to node 1, one leads nowhere
    visited = torch.tensor([[False, True, True, False, False, False]])
    mapped = VPNet._map_local_to_global(view_scores, view_to_node, visited, 6)
    backtrack = -1.0 + 9.0  # the sum over the views that lead to visited neighbours (Eq. 11, DUET)
    assert mapped[0, 0] == 0.5 and mapped[0, 3] == 2.0 and mapped[0, 4] == 3.0 and mapped[0, 5] == backtrack


def test_gradient_reaches_every_parameter_through_the_whole_pipeline():
    model = tiny().train()
    cfg = model.cfg
    gen = torch.Generator().manual_seed(0)
    images, floor_mask, *_ = batch(model, floors=(2, 1))
    prompt = model.encode_prompts(images, floor_mask)
    graphs = []
    for b in range(2):
        bank = NodeFeatureBank(cfg.hidden, episodes=1)
        nav_types = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 1, 0, 0, 0]])
        views = model.encode_panorama(torch.randn(2, V, cfg.view_feature_dim, generator=gen),
                                      angle_features(torch.rand(2, V, generator=gen) * 6, torch.zeros(2, V)), nav_types)
        first = torch.tensor([0])
        bank.visit(first, torch.tensor([0]), views[:1], torch.tensor([V]), torch.tensor([[1, 2, -1, -1, -1, -1]]), 3)
        bank.visit(first, torch.tensor([1]), views[1:], torch.tensor([V]), torch.tensor([[0, 3, 4, -1, -1, -1]]), 5)
        dist = torch.rand(5, 5, generator=gen) * 5
        graphs.append(EpisodeGraph(bank.features(first, 5)[0], torch.tensor([1, 2, 0, 0, 0]),
                                   torch.randn(5, 3, generator=gen),
                                   dist + dist.T, current=1, heading=0.1 * b, view_embeds=views[1],
                                   view_nodes=torch.tensor([0, 3, 4, -1, -1, -1])))
    out = model(prompt, collate_steps(graphs))
    loss = F.cross_entropy(out.fused_logits, torch.tensor([3, 0]))
    loss.backward()
    assert [name for name, p in model.named_parameters() if p.grad is None] == []
    # A bias that adds the same amount to every logit of a softmax (the score heads' LayerNorm and output biases,
    # the per-head offset of the graph-distance bias) has a gradient of exactly zero in exact arithmetic; in
    # floats it is rounding noise, zero or not depending on the CPU's kernels. Every other parameter learns.
    invariant = {f"{head}.net.{i}.bias" for head in ("global_head", "local_head") for i in (2, 3)} | {
        "graph_dist.bias"}
    grads = {name: float(p.grad.abs().max()) for name, p in model.named_parameters()}
    assert [name for name, g in grads.items() if name not in invariant and not g > 1e-7] == []
    assert all(grads[name] < 1e-6 for name in invariant)


def test_bf16_autocast_forward():
    model = tiny()
    images, floor_mask, step, graphs = batch(model)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(model.encode_prompts(images, floor_mask), step)
    allowed = step.node_mask & ~step.visited_mask
    assert bool(torch.isfinite(out.fused_logits[allowed]).all())
    assert bool(torch.isneginf(out.fused_logits[~allowed]).all())


def test_learns_to_pick_the_node_the_prompt_points_at():
    """Each prompt is tinted with one of four colours; each graph's four unvisited nodes carry four fixed codes
    in a random order, and the target is the node whose code belongs to the prompt's colour. Every graph appears
    with two prompts, so the scores must come from the prompt, not from memorising graphs."""
    gen = torch.Generator().manual_seed(0)
    model = tiny(seed=0).train()
    H, S = model.cfg.hidden, model.cfg.image_size
    codes = torch.randn(4, H, generator=gen)
    palette = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0]])
    graphs, images, targets = [], [], []
    for _ in range(4):
        order = torch.randperm(4, generator=gen)  # node row 1 + i carries code order[i]
        graph = random_graph(gen, H, 5, 1)  # row 0 is the current node (global index 1)
        graph.node_feats = torch.cat([torch.randn(1, H, generator=gen), codes[order]])
        graph.view_embeds = torch.cat([codes[order], torch.randn(V - 4, H, generator=gen)])
        graph.view_nodes = torch.tensor([1, 2, 3, 4, -1, -1])
        for code in torch.randperm(4, generator=gen)[:2].tolist():
            graphs.append(graph)
            images.append(torch.rand(3, S, S, generator=gen) * 0.3 + palette[code][:, None, None] * 0.7)
            targets.append(2 + int((order == code).nonzero()))  # node rows 1..4 are global indices 2..5
    images = torch.stack(images)[:, None]
    floor_mask = torch.ones(len(images), 1, dtype=torch.bool)
    step, targets = collate_steps(graphs), torch.tensor(targets)
    first = None
    optimiser = torch.optim.Adam(model.parameters(), lr=2e-3)
    for _ in range(200):  # converges in about 60 updates
        out = model(model.encode_prompts(images, floor_mask), step)
        loss = F.cross_entropy(out.fused_logits, targets)
        first = loss.item() if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        if loss.item() < 0.05:
            break
    assert first > 1.0 and loss.item() < 0.05
    assert torch.equal(out.fused_logits.argmax(-1), targets)


def test_load_pretrained_vit_from_a_local_folder(tmp_path):
    transformers = pytest.importorskip("transformers")
    hf_cfg = transformers.ViTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=128,
                                    image_size=32, patch_size=16, hidden_act="gelu", layer_norm_eps=1e-6)
    torch.manual_seed(0)  # the Hugging Face model initialises from the global generator
    hf = transformers.ViTModel(hf_cfg, add_pooling_layer=False).eval()
    hf.save_pretrained(tmp_path / "vit")
    model = tiny()
    load_pretrained_vit(model, tmp_path / "vit")
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = hf(pixel_values=images * 2 - 1).last_hidden_state
        torch.testing.assert_close(model.vit(images), expected, rtol=1e-4, atol=1e-4)
    with pytest.raises(VpnavError, match="no ViT checkpoint"):
        load_pretrained_vit(model, tmp_path / "missing")
    with pytest.raises(VpnavError, match="does not fit"):
        load_pretrained_vit(tiny(image_size=48), tmp_path / "vit")
    save_hf_vit(model.vit, tmp_path / "again")  # and back: the same weights in the installed transformers' layout
    again = transformers.ViTModel.from_pretrained(str(tmp_path / "again"), add_pooling_layer=False).state_dict()
    assert again.keys() == hf.state_dict().keys()
    assert all(torch.equal(value, hf.state_dict()[key]) for key, value in again.items())
    with pytest.raises(ValueError, match="plain patch embedding"):
        save_hf_vit(tiny(prompt_stem="conv").vit, tmp_path / "conv")
    assert not (tmp_path / "conv").exists()


def test_prompt_memory_select():
    model = tiny()
    images, floor_mask, step, graphs = batch(model)
    with torch.no_grad():
        memory = model.encode_prompts(images, floor_mask)
        some = memory.select(torch.tensor([2, 0]))
        torch.testing.assert_close(model(some, collate_steps([graphs[2], graphs[0]])).fused_logits[:, :5],
                                   model(memory, step).fused_logits[[2, 0], :5], rtol=1e-5, atol=1e-5)
    assert len(some.graph_kv) == model.cfg.graph_layers and some.local_kv[0].shape[0] == 2


def test_route_reader_appends_route_tokens_and_decodes_a_chain():
    model = tiny(route_tokens=3, prompt_stem="conv", route_cells=2)
    reader = model.route_reader
    images, floor_mask, step, _ = batch(model)
    with torch.no_grad():
        memory = model.encode_prompts(images, floor_mask)
        out = model(memory, step)
    T = (model.cfg.image_size // model.cfg.patch_size) ** 2 + 1
    C = reader.num_cells
    assert C == 4 * 4  # 2 x 2 patches of 2 x 2 cells
    assert memory.tokens.shape == (3, 2 * T + 3, model.cfg.hidden)
    assert memory.mask[:, -3:].all() and not memory.mask[0, T:2 * T].any()  # episode 0 has one floor
    route = memory.route
    assert route.start_logits.shape == (3, 2, C) and route.move_logits.shape == (3, 3, C + 2)
    kinds = route.moves[..., 0].long()
    ended = torch.cummax((kinds == MOVE_END).long(), dim=1).values.bool()
    assert (kinds[ended] == MOVE_END).all()  # once the route ends, every later move is the end
    arrows = route.moves[kinds == MOVE_ARROW]
    assert torch.all(arrows[:, 1:].abs() <= model.cfg.image_size)
    assert memory.select(torch.tensor([1])).route.tokens.shape == (1, 3, model.cfg.hidden)
    assert torch.isfinite(out.fused_logits[:, 0]).all()
    assert torch.equal(reader.cell_of(reader.cell_xy), torch.arange(C))  # cell centres map back to their cells
    assert tiny().encode_prompts(images, floor_mask).route is None


def test_a_route_lag_takes_the_drawn_moves_one_move_later():
    """Under drop-first the drawn route begins one move after the start: with route_lag 1 the move due after m
    moves is drawn move m - 1 (move 0 at the start too), and 0 is none."""
    model = tiny(route_tokens=3, prompt_stem="conv")
    images, floor_mask, step, _ = batch(model)  # 0, 2 and 1 moves made
    rows = [0, 1, 2]
    with torch.no_grad():
        memory = model.encode_prompts(images, floor_mask)
        tokens = memory.route.tokens
        now = model._route_now(memory, step)[:, 0]
        torch.testing.assert_close(now, tokens[rows, [0, 2, 1]])
        lagged = model._route_now(memory, replace(step, route_lag=torch.ones(3, dtype=torch.long)))[:, 0]
        torch.testing.assert_close(lagged, tokens[rows, [0, 1, 0]])
        mixed = model._route_now(memory, replace(step, route_lag=torch.tensor([1, 0, 1])))[:, 0]
        torch.testing.assert_close(mixed, tokens[rows, [0, 2, 0]])
        out = model(memory, replace(step, route_lag=torch.zeros(3, dtype=torch.long)))
        torch.testing.assert_close(out.fused_logits, model(memory, step).fused_logits)
    with pytest.raises(VpnavError, match=r"undrawn_start_angle must lie in \[0, 180\)"):
        tiny(route_tokens=3, undrawn_start_angle=180.0)


def test_route_reader_teacher_forcing_stands_at_the_given_waypoints():
    model = tiny(route_tokens=2, prompt_stem="conv")
    images, floor_mask, _, _ = batch(model)
    xy = torch.tensor([[[3.0, 4.0], [20.0, 9.0]]]).expand(3, 2, 2)
    queries = RouteQueries(torch.zeros(3, 2, dtype=torch.long), xy, torch.tensor([[True, False]]).expand(3, 2))
    with torch.no_grad():
        memory = model.encode_prompts(images, floor_mask, queries)
    route = memory.route_taught
    assert memory.route.moves.shape == route.moves.shape  # the decoded route (what navigation uses) as well
    assert (route.moves[:, 1, 0] == MOVE_END).all()  # past the route's last waypoint
    arrows = route.moves[:, 0, 0] == MOVE_ARROW
    landed = xy[:, 0][arrows] + route.moves[:, 0, 1:][arrows]
    assert torch.all(torch.isclose(landed[:, None], model.route_reader.cell_xy[None]).all(-1).any(-1))
    with pytest.raises(VpnavError, match="max_floors=None"):
        tiny(route_tokens=2, max_floors=1)


def test_route_reader_on_the_plain_patch_embedding_looks_at_the_patch_tokens():
    model = tiny(route_tokens=2)  # the stem of the paper's ViT (`vpnav pretrain prompt`)
    images, floor_mask, _, _ = batch(model)
    tokens, fine, _ = model._floor_tokens(images, floor_mask)
    G = model.cfg.image_size // model.cfg.patch_size
    assert fine.shape == (*tokens.shape[:2], model.cfg.hidden, G, G)
    assert torch.equal(fine[:, :, :, 1, 0], tokens[:, :, 1 + G])  # channels first, patch (x 0, y 1) row-major
    queries = RouteQueries(torch.zeros(3, 2, dtype=torch.long), torch.full((3, 2, 2), 9.0),
                           torch.ones(3, 2, dtype=torch.bool))
    reading = model.read_route(images, floor_mask, queries)
    reading.move_logits.sum().backward()
    assert model.vit.patch.weight.grad is not None and model.vit.patch.weight.grad.abs().sum() > 0


def test_route_reader_refines_the_start_from_the_start_heads_guess():
    model = tiny(route_tokens=2, prompt_stem="conv", route_refine_start=True, route_turns=1)
    reader = model.route_reader
    images, floor_mask, _, _ = batch(model)
    C = reader.num_cells
    with torch.no_grad():
        tokens, fine, _ = model._floor_tokens(images, floor_mask)
        start_logits, refined, starts = reader.place_starts(tokens[:, :, 1:], fine)
        memory = model.encode_prompts(images, floor_mask)
    assert start_logits.shape == (3, 2, C) and refined.shape == (3, 2, C + 2)
    assert torch.equal(starts, reader.cell_xy[refined[..., :C].argmax(-1)])
    torch.testing.assert_close(memory.route.refined_start_logits, refined)
    with torch.no_grad():  # the first move is read standing at the refined start
        per_image = reader._per_image(tokens[:, :, 1:], fine)
        step_0 = reader.step_query.weight[:1].expand(3, -1)
        first, _ = reader._step(*per_image, torch.arange(3) * 2, starts[:, 0], step_0)  # image 0 of each episode
    torch.testing.assert_close(memory.route.move_logits[:, 0], first)
    plain = tiny(route_tokens=2, prompt_stem="conv")
    assert plain.encode_prompts(images, floor_mask).route.refined_start_logits is None


def test_explicit_attention_matches_fused_attention():
    gen = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(2, 3, n, 8, generator=gen) for n in (5, 7, 7))
    keep = torch.rand(2, 1, 1, 7, generator=gen) > 0.3
    keep[..., 0] = True
    additive = torch.randn(2, 3, 5, 7, generator=gen)
    for mask in (None, keep, additive):
        expected = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        assert torch.allclose(explicit_attention(q, k, v, mask), expected, atol=1e-5)


def test_gradient_checkpointing_gives_the_same_loss_and_gradients():
    """With dropout on, so the recomputed forward pass must replay the same dropout masks."""
    results = []
    for checkpointed in ("none", "all"):
        model = tiny(dropout=0.2, prompt_dropout=0.2, grad_checkpoint=checkpointed).train()
        images, floor_mask, step, _ = batch(model)
        torch.manual_seed(3)
        out = model(model.encode_prompts(images, floor_mask), step)
        loss = F.cross_entropy(out.fused_logits, torch.tensor([1, 4, 2]))
        loss.backward()
        results.append((loss.detach(), {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}))
    (loss_plain, grads_plain), (loss_ckpt, grads_ckpt) = results
    assert model.vit.encoder.checkpoint and model.graph_encoder.checkpoint
    prompt_only = tiny(grad_checkpoint="prompt")
    assert prompt_only.vit.encoder.checkpoint and not prompt_only.local_encoder.checkpoint
    with pytest.raises(VpnavError, match="grad_checkpoint"):
        VPNetConfig.preset("small", grad_checkpoint="yes")
    assert torch.equal(loss_plain, loss_ckpt)
    assert grads_plain.keys() == grads_ckpt.keys() and len(grads_plain) > 10
    for name, grad in grads_plain.items():
        assert torch.allclose(grad, grads_ckpt[name], atol=1e-6), name


def test_without_the_local_branch_the_global_scores_act_alone():
    # VPNet-CE (paper): no local encoder, no fusion; the global branch's scores are the policy's.
    full, alone = tiny(seed=4), tiny(seed=4, local_branch=False)
    assert not any(name.startswith(("local_encoder.", "local_head.", "fuse_head.", "stop_view"))
                   for name, _ in alone.named_parameters())
    assert alone.num_parameters() < full.num_parameters()
    images, floor_mask, step, _ = batch(alone)
    out = run(alone, images, floor_mask, step)
    assert torch.equal(out.fused_logits, out.global_logits) and torch.all(out.sigma == 1)
    assert torch.isneginf(out.view_logits).all()
    assert torch.isfinite(out.fused_logits[:, 0]).all()  # stop stays choosable


def test_the_reader_turns_points_and_cells_as_torch_rot90_turns_the_image():
    reader = tiny(route_tokens=2, prompt_stem="conv", image_size=64).route_reader
    S, C = reader.size, reader.num_cells
    image = torch.zeros(S, S)
    image[5, 40] = 1.0  # pixel (x, y) = (40, 5)
    for k in range(4):
        y, x = (int(v) for v in torch.nonzero(torch.rot90(image, k, dims=(-2, -1)))[0])
        assert reader.turn_points(torch.tensor([40.0, 5.0]), k).tolist() == [x, y]
        assert sorted(reader.turned_cells[k].tolist()) == list(range(C))  # the cell grid turns onto itself
    assert torch.equal(reader.turned_cells[0], torch.arange(C))
    assert torch.equal(reader.turned_cells[1][reader.turned_cells[3]], torch.arange(C))


def test_reading_a_turned_prompt_in_all_turns_gives_the_same_scores_turned_back():
    model = tiny(seed=3, route_tokens=3, prompt_stem="conv", image_size=64, route_turns=4)
    reader = model.route_reader
    images, floor_mask, _, _ = batch(model)
    with torch.no_grad():
        drawn = model.encode_prompts(images, floor_mask).route
        turned = model.encode_prompts(torch.rot90(images, 1, dims=(-2, -1)), floor_mask).route
        plain = tiny(seed=3, route_tokens=3, prompt_stem="conv", image_size=64, route_turns=1).encode_prompts(images,
                                                                                                  floor_mask).route
    with torch.no_grad():
        training = model.train().encode_prompts(images, floor_mask).route  # rollouts in training read as drawn
    assert torch.equal(training.start_logits, plain.start_logits)
    cells = reader.turned_cells[1]
    torch.testing.assert_close(turned.start_logits[..., cells], drawn.start_logits, atol=1e-5, rtol=0)
    assert not torch.allclose(plain.start_logits.log_softmax(-1), drawn.start_logits, atol=1e-3)  # turns were read
    same_start = (turned.start_logits.argmax(-1)[:, 0] == cells[drawn.start_logits.argmax(-1)[:, 0]])
    assert int(same_start.sum()) >= 2
    first = turned.move_logits[same_start, 0]  # the first move's scores, standing at the same start
    torch.testing.assert_close(torch.cat([first[:, :-2][:, cells], first[:, -2:]], 1), drawn.move_logits[same_start, 0],
                               atol=1e-5, rtol=0)
