"""The MP3D connectivity loader on the real graphs, and the schema round trip and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vpnav.data.episodes import load_episodes
from vpnav.errors import VpnavError
from vpnav.world.graph import GraphStore, NavGraph, load_graph, save_graph

SHARED = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"
CONNECTIVITY = SHARED / "mp3d_connectivity"
VAL_UNSEEN = SHARED / "r2r" / "R2R_val_unseen.json"


@pytest.mark.skipif(not VAL_UNSEEN.is_file() or not CONNECTIVITY.is_dir(), reason="../shared/data is absent")
def test_summed_edge_lengths_reproduce_every_r2r_val_unseen_distance():
    graphs = GraphStore(CONNECTIVITY)
    episodes = load_episodes(VAL_UNSEEN)
    assert len(episodes) == 783
    errors = np.array([abs(graphs[e.scan].path_length(e.path) - e.distance) for e in episodes])
    assert errors.max() < 0.01


@pytest.mark.skipif(not CONNECTIVITY.is_dir(), reason="../shared/data is absent")
def test_every_real_graph_loads_undirected_with_positions_from_the_pose():
    store = GraphStore(CONNECTIVITY)
    scans = store.scans()
    assert len(scans) == 90
    graph = store[scans[0]]
    record = json.loads((CONNECTIVITY / f"{scans[0]}_connectivity.json").read_text())[0]
    np.testing.assert_allclose(graph.positions[0], [record["pose"][3], record["pose"][7], record["pose"][11]])
    for scan in scans:
        mask = store[scan].edge_mask
        assert (mask == mask.T).all() and not mask.diagonal().any()


def _line_graph() -> NavGraph:
    positions = np.array([[0.0, 0, 1.5], [2, 0, 1.5], [4, 0, 1.5], [4, 3, 1.5]])
    adjacency = np.zeros((4, 4), bool)
    for a, b in [(0, 1), (1, 2), (2, 3)]:
        adjacency[a, b] = adjacency[b, a] = True
    return NavGraph("toy", ["a", "b", "c", "d"], positions, np.full(4, 1.5), adjacency)


def test_schema_round_trip_and_shortest_paths(tmp_path):
    graph = _line_graph()
    save_graph(graph, tmp_path)
    loaded = load_graph(tmp_path, "toy")
    assert loaded.ids == graph.ids
    np.testing.assert_array_equal(loaded.adjacency, graph.adjacency)
    np.testing.assert_allclose(loaded.positions, graph.positions)
    assert loaded.shortest_path(0, 3) == [0, 1, 2, 3]
    assert loaded.distances[0, 3] == pytest.approx(7.0)
    assert loaded.num_components() == 1


def test_bad_input_names_the_problem(tmp_path):
    graph = _line_graph()
    with pytest.raises(VpnavError, match="not connected"):
        graph.path_length(["a", "c"])
    with pytest.raises(VpnavError, match="viewpoint zz is not in scan toy"):
        graph.idx("zz")
    with pytest.raises(VpnavError, match="unknown scan nope"):
        load_graph(tmp_path, "nope")
    (tmp_path / "bad_connectivity.json").write_text('[{"image_id": "a", "pose": [1, 2]}]')
    with pytest.raises(VpnavError, match="record 0 is malformed"):
        load_graph(tmp_path, "bad")
    (tmp_path / "junk_connectivity.json").write_text("{not json")
    with pytest.raises(VpnavError, match="not valid JSON"):
        load_graph(tmp_path, "junk")


def test_scan_ids_never_reach_outside_the_connectivity_folder(tmp_path):
    graph = NavGraph("line", ["a", "b"], [[0.0, 0.0, 1.5], [2.0, 0.0, 1.5]], [1.5, 1.5], [[0, 1], [1, 0]])
    save_graph(graph, tmp_path)
    (tmp_path / "graphs" / "x").mkdir(parents=True)
    store = GraphStore(tmp_path / "graphs" / "x")
    (tmp_path / "outside_connectivity.json").write_text((tmp_path / "line_connectivity.json").read_text())
    with pytest.raises(VpnavError, match="scan '../../outside' would leave its folder"):
        store["../../outside"]
    with pytest.raises(VpnavError, match="scan 'sss.*' is 300 bytes long"):
        load_graph(tmp_path, "s" * 300)
    with pytest.raises(VpnavError, match="would leave its folder"):
        save_graph(NavGraph("../escaped", graph.ids, graph.positions, graph.heights, graph.adjacency),
                   tmp_path / "graphs")
    assert not (tmp_path / "escaped_connectivity.json").exists()
