"""VPN-Synth episode sampling, splits and validation on small grid graphs; ids and duplicates refused at load."""

import json

import numpy as np
import pytest

from vpnav.data.episodes import (
    DEFAULT_EPISODES_PER_SCENE,
    PATH_ID_BLOCK,
    SPLITS,
    Episode,
    hop_counts,
    load_continuous_episodes,
    load_episodes,
    make_splits,
    sample_episodes,
    validate_episodes,
)
from vpnav.errors import VpnavError
from vpnav.world.graph import NavGraph


def grid_graph(scan: str, rows: int = 7, cols: int = 7, spacing: float = 2.0, drop: int = 0) -> NavGraph:
    """A rows x cols grid of viewpoints joined to their 4 neighbours, the first `drop` ones not included."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    positions = np.stack([c * spacing, r * spacing, np.full(rows * cols, 1.5)], axis=1)
    adjacency = np.abs(r[:, None] - r[None]) + np.abs(c[:, None] - c[None]) == 1
    included = np.arange(rows * cols) >= drop
    return NavGraph(scan, [f"{scan}_{i}" for i in range(rows * cols)], positions, np.full(rows * cols, 1.5),
                    adjacency, included)


def endpoints(episodes: list[Episode]) -> set[frozenset]:
    return {frozenset((e.scan, v) for v in (e.path[0], e.path[-1])) for e in episodes}


def test_hop_counts_match_the_shortest_paths():
    graph = grid_graph("g", 5, 6, drop=2)
    hops = hop_counts(graph)
    for i in range(2, len(graph)):
        for j in range(2, len(graph)):
            assert hops[i, j] == len(graph.shortest_path(i, j)) - 1
    assert (hops[:2, 2:] == -1).all()
    limited = hop_counts(graph, max_hops=3)
    assert ((limited == hops) | ((limited == -1) & (hops > 3))).all()


def test_sampled_episodes_are_shortest_paths_within_the_limits():
    graph = grid_graph("g", drop=3)
    episodes = sample_episodes(graph, 60, np.random.default_rng(1), first_path_id=100)
    assert len(episodes) == 60
    assert [e.path_id for e in episodes] == list(range(100, 160))
    assert len(endpoints(episodes)) == 60
    for e in episodes:
        idx = [graph.idx(v) for v in e.path]
        assert 4 <= len(e.path) <= 7
        assert 5.0 <= e.distance <= 20.0
        assert min(idx) >= 3
        assert e.distance == pytest.approx(graph.path_length(e.path), abs=0.005)
        assert graph.path_length(e.path) == pytest.approx(graph.distances[idx[0], idx[-1]])
        assert 0.0 <= e.heading < 2 * np.pi
        assert e.instructions == []
    assert validate_episodes(episodes, {"g": graph}) == []


def test_sampling_is_deterministic_by_seed():
    graph = grid_graph("g")
    first = sample_episodes(graph, 20, np.random.default_rng(5))
    assert first == sample_episodes(graph, 20, np.random.default_rng(5))
    assert first != sample_episodes(graph, 20, np.random.default_rng(6))


def test_a_small_graph_gives_as_many_episodes_as_it_can():
    graph = grid_graph("g", 2, 4)  # 8 viewpoints, 2 m apart
    episodes = sample_episodes(graph, 1000, np.random.default_rng(0))
    # Unordered pairs at >= 5 m whose shortest path has 4..7 viewpoints: 3 to 5 hops apart on a 2 x 4 grid.
    expected = sum(1 for i in range(8) for j in range(i + 1, 8)
                   if 3 <= abs(i // 4 - j // 4) + abs(i % 4 - j % 4) <= 5)
    assert len(episodes) == expected
    assert sample_episodes(grid_graph("tiny", 1, 3), 10, np.random.default_rng(0)) == []


def splits_for(seed: int) -> dict[str, list[Episode]]:
    groups = {"train": [grid_graph("t1"), grid_graph("t2", 6, 8)], "val_unseen": [grid_graph("u1")],
              "test": [grid_graph("x1")], "aug_out": [grid_graph("o1", 8, 8), grid_graph("o2")]}
    counts = {"train": 20, "val_seen": 6, "val_unseen": 10, "test": 12, "aug_in": 50, "aug_out": 15}
    return make_splits(groups, seed, counts)


def test_splits_are_by_scene_disjoint_and_uniquely_numbered():
    splits = splits_for(3)
    assert set(splits) == set(SPLITS)
    scans = {name: {e.scan for e in episodes} for name, episodes in splits.items()}
    assert scans == {"train": {"t1", "t2"}, "val_seen": {"t1", "t2"}, "aug_in": {"t1", "t2"},
                     "val_unseen": {"u1"}, "test": {"x1"}, "aug_out": {"o1", "o2"}}
    sizes = {name: len(episodes) for name, episodes in splits.items()}
    assert sizes == {"train": 40, "val_seen": 12, "val_unseen": 10, "test": 12, "aug_in": 100, "aug_out": 30}
    train, val_seen, aug_in = (endpoints(splits[name]) for name in ("train", "val_seen", "aug_in"))
    assert len(train) == 40 and len(val_seen) == 12 and len(aug_in) == 100
    assert not (train & val_seen) and not (train & aug_in) and not (val_seen & aug_in)
    ids = [e.path_id for episodes in splits.values() for e in episodes]
    assert len(set(ids)) == len(ids)
    for k, name in enumerate(SPLITS):
        assert all(k * PATH_ID_BLOCK <= e.path_id < (k + 1) * PATH_ID_BLOCK for e in splits[name])


def test_splits_are_deterministic_by_seed_and_per_scene():
    assert splits_for(3) == splits_for(3)
    assert splits_for(3)["train"] != splits_for(4)["train"]
    # One scene's episodes do not depend on the other scenes of its group.
    alone = make_splits({"train": [grid_graph("t1")]}, 3, {"train": 20, "val_seen": 6, "aug_in": 50})
    together = splits_for(3)
    assert [e.path for e in alone["aug_in"]] == [e.path for e in together["aug_in"] if e.scan == "t1"]
    assert alone["test"] == []


def test_a_small_scene_shortens_aug_in_before_train():
    splits = make_splits({"train": [grid_graph("small", 2, 4)]}, 0, {"train": 5, "val_seen": 2, "aug_in": 100})
    assert (len(splits["train"]), len(splits["val_seen"])) == (5, 2)
    assert 0 < len(splits["aug_in"]) < 100


def test_make_splits_rejects_unknown_names():
    with pytest.raises(VpnavError, match="val_sean"):
        make_splits({"train": []}, 0, {"val_sean": 3})
    with pytest.raises(VpnavError, match="validation"):
        make_splits({"validation": []}, 0)
    assert set(DEFAULT_EPISODES_PER_SCENE) == set(SPLITS)


def test_validate_episodes_lists_every_problem():
    graph = grid_graph("g", 3, 3)
    episodes = [Episode(1, "g", ["g_0", "g_1", "g_2"], 0.0), Episode(2, "nowhere", ["g_0"], 0.0),
                Episode(3, "g", ["g_0", "g_9"], 0.0), Episode(4, "g", ["g_0", "g_4"], 0.0),
                Episode(5, "g", [], 0.0), Episode(6, "g", ["g_0", "g_0", "g_3"], 0.0)]
    problems = validate_episodes(episodes, {"g": graph})
    assert problems == ["episode 2 (scan nowhere): unknown scan",
                        "episode 3 (scan g): viewpoint(s) not in the scan: g_9",
                        "episode 4 (scan g): consecutive viewpoints not connected: g_0 -> g_4",
                        "episode 5 (scan g): empty path"]


def r2r_record(path_id: object = 1, scan: str = "g") -> dict:
    return {"path_id": path_id, "scan": scan, "path": ["g_0", "g_1"], "heading": 0.0, "instructions": ["go"]}


def ce_record(episode_id: object = 1, scene: str = "mp3d/g/g.glb") -> dict:
    return {"episode_id": episode_id, "trajectory_id": 3, "scene_id": scene, "start_position": [0.0, 0.0, 0.0],
            "start_rotation": [0.0, 0.0, 0.0, 1.0], "reference_path": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            "goals": [{"position": [1.0, 0.0, 0.0], "radius": 3.0}], "instruction": {"instruction_text": "go"}}


@pytest.mark.parametrize(("record", "message"), [
    (r2r_record("../../escaped"), r"record 1: path_id '../../escaped' would leave its folder"),
    (r2r_record("/abs/escaped"), r"record 1: path_id '/abs/escaped' would leave its folder"),
    (r2r_record(2, "../../outside"), r"record 1 \(episode 2\): scan '../../outside' would leave its folder"),
    (r2r_record(".."), r"record 1: path_id '..' cannot name a file"),
    (r2r_record("x" * 300), r"record 1: path_id 'x{60}\.\.\.' is 300 bytes long; an id has at most 200"),
    (r2r_record(2, "s" * 300), r"record 1 \(episode 2\): scan 's{60}\.\.\.' is 300 bytes long"),
])
def test_ids_that_would_leave_their_folder_are_refused_at_load(tmp_path, record, message):
    path = tmp_path / "episodes.json"
    path.write_text(json.dumps([r2r_record(0), record]))
    with pytest.raises(VpnavError, match=message):
        load_episodes(path)


def test_a_huge_id_gives_a_short_error(tmp_path):
    path = tmp_path / "episodes.json"
    path.write_text(json.dumps([r2r_record("y" * 100_000)]))
    with pytest.raises(VpnavError) as caught:
        load_episodes(path)
    assert len(str(caught.value)) < 200 + len(str(path))
    path.write_text(json.dumps([{**r2r_record(), "heading": "z" * 100_000}]))
    with pytest.raises(VpnavError, match="malformed episode record") as caught:
        load_episodes(path)
    assert len(str(caught.value)) < 400 + len(str(path))


def test_a_path_id_used_twice_is_refused(tmp_path):
    path = tmp_path / "episodes.json"
    path.write_text(json.dumps([r2r_record(5), r2r_record(6), r2r_record("5")]))
    with pytest.raises(VpnavError, match=r"episodes.json: path_id 5 is in records 0 and 2; every episode needs its "
                                         "own id"):
        load_episodes(path)
    path.write_text(json.dumps([r2r_record(5), r2r_record(6), r2r_record(5), r2r_record(6)]))
    with pytest.raises(VpnavError, match=r"records 0 and 2 \(1 more repeated\)"):
        load_episodes(path)
    path.write_text(json.dumps([r2r_record(5), r2r_record(6)]))
    assert [e.path_id for e in load_episodes(path)] == [5, 6]


def test_continuous_episode_ids_are_checked_as_r2r_ones(tmp_path):
    path = tmp_path / "ce.json"
    for episodes, message in (([ce_record(1), ce_record("../x")], r"record 1: episode_id '../x' would leave"),
                              ([ce_record(1, "mp3d/../../..")], r"scan '\.\.' cannot name a file"),
                              ([ce_record(1), ce_record(1)], "episode_id 1 is in records 0 and 1")):
        path.write_text(json.dumps({"episodes": episodes}))
        with pytest.raises(VpnavError, match=message):
            load_continuous_episodes(path)
    path.write_text(json.dumps({"episodes": [ce_record(1), ce_record(2)]}))
    assert [e.scan for e in load_continuous_episodes(path)] == ["g", "g"]
