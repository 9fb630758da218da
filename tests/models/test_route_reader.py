"""The route reader on its own: its supervision from the drawn waypoints, its loss, its look at the fine map and
its reading accuracy (the reader inside VPNet: tests/models/test_vpnet.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812 (the usual torch alias)

from vpnav.data.prompts import PromptImage
from vpnav.errors import VpnavError
from vpnav.models.policy import IGNORE
from vpnav.models.route_reader import (
    MOVE_ARROW,
    MOVE_END,
    MOVE_NEXT_FLOOR,
    RouteReader,
    RouteReading,
    reading_accuracy,
    route_loss,
    route_supervision,
    soft_cell_loss,
)
from vpnav.models.vpnet import VPNetConfig

TINY = dict(hidden=32, n_heads=2, dropout=0.0, image_size=32, patch_size=16, prompt_layers=1, pano_layers=1,
            graph_layers=1, local_layers=1, view_feature_dim=8, prompt_stem="conv", route_tokens=2)


def two_episodes() -> list[list[PromptImage]]:
    """Prompts drawn at 224 px: episode 0 crosses two floor images (3 waypoints), episode 1 stays on one (2)."""
    size = 224
    first = PromptImage(np.zeros((size, size, 3), np.uint8), 0, np.array([[10.5, 20.5], [100.5, 40.5]]))
    second = PromptImage(np.zeros((size, size, 3), np.uint8), 1, np.array([[60.5, 60.5]]))
    return [[first, second], [first]]


def test_route_supervision_reads_the_drawn_waypoints():
    reader = RouteReader(VPNetConfig.preset("small", route_tokens=4, prompt_stem="conv"))  # 112 px, 4 px cells
    prompts = two_episodes()  # drawn at twice the model's size: points are rescaled
    first = prompts[0][0]
    sup = route_supervision(prompts, reader)
    C = reader.num_cells
    to_model = lambda uv: (np.asarray(uv) + 0.5) / 2 - 0.5  # noqa: E731
    assert torch.allclose(sup.queries.xy[0, :3], torch.tensor(to_model([[10.5, 20.5], [100.5, 40.5], [60.5, 60.5]]),
                                                               dtype=torch.float32))
    assert sup.queries.image[0, :3].tolist() == [0, 0, 1] and sup.queries.valid.tolist() == [
        [True, True, True, False], [True, True, False, False]]
    next_cell = int(reader.cell_of(torch.tensor(to_model([100.5, 40.5]), dtype=torch.float32)))
    assert sup.moves.tolist() == [[next_cell, C, C + 1, IGNORE], [next_cell, C + 1, IGNORE, IGNORE]]
    assert sup.starts[1, 1] == IGNORE and sup.starts[0, 1] == reader.cell_of(torch.tensor(to_model([60.5, 60.5])))
    shaken = route_supervision(prompts, reader, jitter=3.0, rng=np.random.default_rng(1))
    moved = (shaken.queries.xy - sup.queries.xy)[sup.queries.valid].norm(dim=-1)
    assert 0 < moved.mean() < 10 and torch.equal(shaken.moves, sup.moves) and torch.equal(shaken.starts, sup.starts)
    with pytest.raises(VpnavError, match="drawn prompts"):
        route_supervision([[PromptImage(first.image, 0)]], reader)


def test_soft_cell_loss_spreads_cell_targets_and_ignores_padding():
    cells = torch.tensor([[0.0, 0.0], [4.0, 0.0], [40.0, 0.0]])
    logits = torch.tensor([[0.0, 0.0, -9.0, -9.0], [0.0, 0.0, 0.0, 5.0], [1.0, 1.0, 1.0, 1.0]])
    targets = torch.tensor([0, 3, IGNORE])
    loss = soft_cell_loss(logits, targets, cells, sigma=4.0)
    spread = torch.tensor([1.0, math.exp(-0.5), math.exp(-50.0)])
    spread = torch.cat([spread / spread.sum(), torch.zeros(1)])
    expected = -(spread * logits[0].log_softmax(-1)).sum() - logits[1].log_softmax(-1)[3]
    torch.testing.assert_close(loss, expected / 2)


def test_route_loss_adds_the_refined_start_when_the_reader_refines():
    reader = RouteReader(VPNetConfig.preset("small", route_refine_start=True, route_turns=1))
    C, gen = reader.num_cells, torch.Generator().manual_seed(0)
    first = PromptImage(np.zeros((112, 112, 3), np.uint8), 0, np.array([[10.0, 20.0], [60.0, 40.0]]))
    sup = route_supervision([[first]], reader)
    reading = RouteReading(torch.randn(1, 1, C, generator=gen), torch.randn(1, reader.moves, C + 2, generator=gen),
                           torch.zeros(1, reader.moves, 3), torch.zeros(1, reader.moves, 8))
    refined = torch.randn(1, 1, C + 2, generator=gen)
    sigma = float(reader.cell_xy[1, 0] - reader.cell_xy[0, 0])
    extra = soft_cell_loss(refined.flatten(0, 1), sup.starts.flatten(), reader.cell_xy, sigma)
    torch.testing.assert_close(route_loss(replace(reading, refined_start_logits=refined), sup, reader),
                               route_loss(reading, sup, reader) + extra)


def test_route_reader_looks_at_the_fine_map_as_grid_sample_does():
    reader = RouteReader(VPNetConfig.preset("small", **TINY))
    gen = torch.Generator().manual_seed(0)
    fine = torch.randn(3, 8, 4, 4, generator=gen)  # 3 images, 8 channels, a 4 x 4 map of a 32 px image
    image = torch.tensor([2, 0, 2, 1])
    points = torch.rand(4, 5, 2, generator=gen) * 44 - 6  # inside and up to 6 px outside the image
    where = (points + 0.5) / reader.size * 2.0 - 1.0
    expected = F.grid_sample(fine[image], where[:, None], align_corners=False)[:, :, 0].transpose(1, 2)
    looked = reader._look(fine.permute(0, 2, 3, 1).contiguous(), image, points)
    torch.testing.assert_close(looked, expected, rtol=1e-5, atol=1e-6)


def test_decoding_moves_to_the_next_image_only_before_the_last_and_ends_only_on_it():
    reader = RouteReader(VPNetConfig.preset("small", **{**TINY, "route_tokens": 3, "route_turns": 1})).eval()
    with torch.no_grad():
        reader.special_head.bias.copy_(torch.tensor([50.0, 100.0]))  # every step prefers the end, then next floor
    gen = torch.Generator().manual_seed(0)
    patches, fine = torch.randn(3, 2, 4, 32, generator=gen), torch.randn(3, 2, 32, 4, 4, generator=gen)
    with torch.no_grad():
        every_image_real = reader(patches, fine).moves[..., 0].long()
        moves = reader(patches, fine, floors=torch.tensor([2, 1, 2])).moves[..., 0].long()
    crossing = [MOVE_NEXT_FLOOR, MOVE_END, MOVE_END]  # no end before the last image, no next image after it
    assert every_image_real.tolist() == [crossing] * 3
    assert moves.tolist() == [crossing, [MOVE_END] * 3, crossing]  # episode 1 has one image: it may end at once


def test_reading_accuracy_counts_the_kinds_and_the_arrows_directions():
    reader = RouteReader(VPNetConfig.preset("small", route_tokens=4, prompt_stem="conv"))
    truth = route_supervision(two_episodes(), reader)
    xy = truth.queries.xy
    right = torch.zeros(2, reader.moves, 3)  # what a reader that reads every drawn move right decodes
    right[0, 0] = torch.tensor([MOVE_ARROW, *(xy[0, 1] - xy[0, 0])])
    right[0, 1, 0], right[0, 2, 0] = MOVE_NEXT_FLOOR, MOVE_END
    right[1, 0] = torch.tensor([MOVE_ARROW, *(xy[1, 1] - xy[1, 0])])
    right[1, 1, 0] = MOVE_END
    assert reading_accuracy(right, truth, reader) == [(3, 3), (2, 2)]  # padding moves past a route: not scored
    turned = right.clone()
    turned[0, 0, 1:] = torch.tensor([-right[0, 0, 2], right[0, 0, 1]])  # 90 degrees off
    c, s = math.cos(0.3), math.sin(0.3)  # about 17 degrees off: still right
    turned[1, 0, 1:] = torch.tensor([[c, -s], [s, c]]) @ right[1, 0, 1:]
    turned[0, 2, 0] = MOVE_NEXT_FLOOR  # the end read as another floor
    assert reading_accuracy(turned, truth, reader) == [(1, 3), (2, 2)]
    short = RouteReader(VPNetConfig.preset("small", route_tokens=1, prompt_stem="conv"))
    # A reader of one move: both routes go on past it, so their first arrows have no drawn end point to compare.
    assert reading_accuracy(right[:, :1], route_supervision(two_episodes(), short), short) == [(0, 0), (0, 0)]


def test_the_patch_head_learns_which_move_crosses_each_patch_and_its_direction():
    reader = RouteReader(VPNetConfig(**{**TINY, "route_tokens": 3, "route_patch_head": True}))  # 2 x 2 patches
    blank = np.zeros((32, 32, 3), np.uint8)
    east_then_south = PromptImage(blank, 0, np.array([[2.0, 2.0], [29.0, 2.0], [29.0, 29.0]]))
    upstairs = PromptImage(blank, 1, np.array([[2.0, 29.0], [2.0, 2.0]]))  # move 2 is the floor change
    supervision = route_supervision([[east_then_south, upstairs], [east_then_south]], reader)
    R = 3
    assert supervision.patch_moves.tolist() == [[[0, 0, R, 1], [IGNORE, R, IGNORE, R]],
                                                [[0, 0, R, 1], [IGNORE] * 4]]
    east, south = 0, 2  # 45-degree bins, image y down
    assert supervision.patch_directions[0, 0].tolist() == [east, east, IGNORE, south]
    assert supervision.patch_directions[0, 1].tolist() == [IGNORE] * 4  # move 3 is past the reader's last
    patches = torch.zeros(2, 2, 4, 32, requires_grad=True)
    reading = reader(patches, torch.zeros(2, 2, 32, 4, 4), supervision.queries)
    assert reading.patch_logits.shape == (2, 2, 4, R + 1 + 8)
    route_loss(reading, supervision, reader).backward()
    assert patches.grad.abs().sum() > 0  # the loss reaches the tokens through the linear head
