"""Schematic maps from graphs: floor clustering, drawn walkable region, LED layout; real R2R prompts on them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vpnav.cli import main
from vpnav.data.episodes import load_continuous_episodes, load_episodes
from vpnav.data.maps import MapStore
from vpnav.data.prompts import DrawnPrompts, floor_of_heights
from vpnav.data.schematic import WALKABLE_COLOR, assign_floors, build_schematic_maps, floor_levels, schematic_maps
from vpnav.world.graph import NavGraph, save_graph

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def two_storey_graph() -> NavGraph:
    """A corridor on floor 0 (z 0), a staircase of three viewpoints 2.5 m apart, a corridor on floor 1 (z 3.2)."""
    ground = [(x, 0.0, 0.0) for x in np.arange(0.0, 10.0, 2.0)]
    stairs = [(10.0, 1.5, 0.8), (10.0, 4.0, 1.4), (10.0, 6.5, 2.5)]
    upper = [(x, 9.0, 3.2) for x in np.arange(10.0, 0.0, -2.0)]
    floor_points = np.array(ground + stairs + upper)
    n = len(floor_points)
    adjacency = np.zeros((n, n), bool)
    adjacency[np.arange(n - 1), np.arange(1, n)] = True
    adjacency |= adjacency.T
    heights = np.full(n, 1.5)
    positions = floor_points + [0, 0, 1.5]
    return NavGraph("house", [f"v{i}" for i in range(n)], positions, heights, adjacency)


def test_floor_levels_split_storeys_and_stairs_go_to_the_nearest():
    z = np.array([0.0] * 6 + [0.8, 1.6, 2.5] + [3.2] * 5 + [-0.05, 0.1])
    levels = floor_levels(z)
    np.testing.assert_allclose(levels, [0.0, 3.2])
    np.testing.assert_array_equal(assign_floors([0.8, 1.6, 1.7, 2.5], levels), [0, 0, 1, 1])
    np.testing.assert_allclose(floor_levels(np.array([0.0, 0.4, 0.9, 0.2])), [0.2])  # split level: one floor
    np.testing.assert_allclose(floor_levels(np.array([1.0])), [1.0])


def test_schematic_maps_draw_discs_and_same_floor_corridors():
    graph = two_storey_graph()
    frame, floors, node2pix, images = schematic_maps(graph, mpp=0.1)
    assert [f["index"] for f in floors] == [0, 1] and floors[1]["z_floor"] == pytest.approx(3.2)
    assert floors[0]["z_ceiling"] == floors[1]["z_floor"]
    assert [node2pix[f"v{i}"][2] for i in range(len(graph))] == [0] * 5 + [0, 0, 1] + [1] * 5
    uv = frame.to_pixels(graph.positions[:, :2])
    np.testing.assert_allclose([node2pix[f"v{i}"][0] for i in range(len(graph))], uv, atol=0.01)
    for i in range(len(graph)):
        u, v = np.round(uv[i]).astype(int)
        floor = node2pix[f"v{i}"][2]
        assert tuple(images[floor][v, u]) == WALKABLE_COLOR
    mid = np.round((uv[0] + uv[1]) / 2).astype(int)  # a corridor between two floor-0 viewpoints
    assert tuple(images[0][mid[1], mid[0]]) == WALKABLE_COLOR
    cross = np.round((uv[6] + uv[7]) / 2).astype(int)  # the stair step from floor 0 to floor 1: on neither map
    assert not images[0][cross[1], cross[0]].any() and not images[1][cross[1], cross[0]].any()
    upper = np.round((uv[9] + uv[10]) / 2).astype(int)  # a floor-1 corridor: only on floor 1's map
    assert tuple(images[1][upper[1], upper[0]]) == WALKABLE_COLOR and not images[0][upper[1], upper[0]].any()
    assert not images[0][:5, :5].any()  # the margin stays black


def test_schematic_command_writes_led_layout(tmp_path, capsys):
    save_graph(two_storey_graph(), tmp_path / "graphs")
    assert main(["prompts", "schematic", "--connectivity", str(tmp_path / "graphs"), "--out",
                 str(tmp_path / "maps"), "--mpp", "0.1"]) == 0
    store = MapStore(tmp_path / "maps")
    scan = store["house"]
    assert scan.frame.mpp == 0.1 and [f["index"] for f in scan.floors] == [0, 1]
    assert scan.floor_image(1).shape == (scan.frame.height, scan.frame.width, 3)
    assert json.loads((tmp_path / "maps" / "allScans_Node2pix.json").read_text())["house"]["v12"][2] == 1


@pytest.mark.realdata
def test_every_real_val_unseen_episode_yields_prompts_on_schematic_maps(tmp_path):
    r2r = REAL / "r2r" / "R2R_val_unseen.json"
    if not r2r.is_file() or not (REAL / "mp3d_connectivity").is_dir():
        pytest.skip("../shared/data is not available")
    episodes = load_episodes(r2r)
    scans = sorted({e.scan for e in episodes})
    build_schematic_maps(REAL / "mp3d_connectivity", tmp_path, scans=scans)
    source = DrawnPrompts(MapStore(tmp_path))
    floors_per_episode = {}
    for episode in episodes:
        prompts = source.get(episode)
        assert prompts and all(p.image.shape == (224, 224, 3) for p in prompts)
        floors_per_episode[episode.path_id] = [p.floor for p in prompts]
    assert len(floors_per_episode) == 783
    multi = [f for f in floors_per_episode.values() if len(f) > 1]
    assert 50 < len(multi) < 300
    assert all(a != b for f in multi for a, b in zip(f[:-1], f[1:], strict=False))
    stairs_up = floors_per_episode[2390]  # EU6Fwq7SyZv: up the stairs
    assert len(stairs_up) == 2 and stairs_up[0] < stairs_up[1]

    continuous = REAL / "r2r_ce" / "val_unseen.json.gz"
    if continuous.is_file():
        ce = load_continuous_episodes(continuous)[:300]
        meta = json.loads((tmp_path / "meta.json").read_text())
        for episode in ce:
            prompts = source.get(episode)
            assert prompts
            levels = floor_of_heights(episode.reference_path[[0, -1], 2], meta[episode.scan]["floors"])
            assert prompts[0].floor == levels[0] and prompts[-1].floor == levels[1]
