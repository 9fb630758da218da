"""`vpnav eval` end to end on a tiny dataset written to a temporary folder."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from vpnav.cli import main
from vpnav.data.episodes import Episode, load_episodes, save_episodes
from vpnav.data.features import write_features
from vpnav.data.maps import write_all_entries
from vpnav.errors import VpnavError
from vpnav.eval.runner import ShuffledPrompts
from vpnav.world.graph import GraphStore, NavGraph, save_graph
from vpnav.world.mapframe import MapFrame, write_floor_image

MPP = 0.05


def grid_graph(scan: str, rows: int, cols: int, floors: int = 1) -> NavGraph:
    """`floors` stacked rows x cols grids (3 m apart), joined by one stair edge between consecutive floors."""
    per = rows * cols
    k = np.arange(per * floors)
    floor, cell = np.divmod(k, per)
    r, c = np.divmod(cell, cols)
    positions = np.stack([c * 2.0, r * 2.0, 1.5 + 3.0 * floor], 1)
    same_floor = floor[:, None] == floor[None, :]
    adjacency = same_floor & (np.abs(r[:, None] - r[None, :]) + np.abs(c[:, None] - c[None, :]) == 1)
    stairs = (cell[:, None] == per - 1) & (cell[None, :] == per - 1) & (np.abs(floor[:, None] - floor[None, :]) == 1)
    return NavGraph(scan, [f"{scan}_{i}" for i in k], positions, np.full(len(k), 1.5), adjacency | stairs)


def write_maps(root: Path, graphs: list[NavGraph]) -> None:
    entries = {}
    for graph in graphs:
        xy = graph.positions[:, :2]
        frame = MapFrame.around(xy.min(0), xy.max(0), MPP, margin=1.5)
        floor_of = np.round((graph.positions[:, 2] - 1.5) / 3.0).astype(int)
        uv = frame.to_pixels(xy)
        floors = []
        for f in np.unique(floor_of):
            image = np.zeros((frame.height, frame.width, 3), np.uint8)
            image[10:-10, 10:-10] = 120 + 40 * f
            write_floor_image(root, graph.scan, int(f), image)
            floors.append({"index": int(f), "z_floor": 3.0 * f, "z_ceiling": 3.0 * f + 2.8})
        node2pix = {vp: [[float(u), float(v)], float(z), int(f)]
                    for vp, (u, v), z, f in zip(graph.ids, uv, graph.positions[:, 2], floor_of, strict=True)}
        entries[graph.scan] = (frame, floors, node2pix)
    write_all_entries(root, entries)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("vpn")
    graphs = [grid_graph("flat", 4, 5), grid_graph("tower", 3, 3, floors=2)]
    rng = np.random.default_rng(0)
    episodes = []
    for graph in graphs:
        save_graph(graph, root / "connectivity")
        write_features(root / f"features_{graph.scan}.h5", graph.scan,
                       {vp: rng.normal(size=(36, 8)).astype(np.float32) for vp in graph.ids})
        for _ in range(6):
            start, goal = rng.choice(len(graph), size=2, replace=False)
            path = [graph.ids[j] for j in graph.shortest_path(int(start), int(goal))]
            episodes.append(Episode(len(episodes) + 100, graph.scan, path, float(rng.uniform(0, 2 * np.pi))))
    from vpnav.data.features import merge_feature_parts

    merge_feature_parts([root / f"features_{g.scan}.h5" for g in graphs], root / "features.h5")
    for graph in graphs:
        (root / f"features_{graph.scan}.h5").unlink()
    # the tower needs a floor change: make one episode climb the stairs
    tower = graphs[1]
    episodes.append(Episode(999, "tower", [tower.ids[j] for j in tower.shortest_path(0, 9)], 0.0))
    write_maps(root / "maps", graphs)
    save_episodes(root / "R2R_val_unseen.json", episodes)
    return root


def run_cli(capsys, *argv: str) -> tuple[int, list[str], str]:
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out.strip().splitlines(), captured.err.strip()


def test_oracle_end_to_end(dataset, tmp_path, capsys):
    out = tmp_path / "oracle"
    code, lines, _ = run_cli(capsys, "eval", "--data", str(dataset), "--split", "val_unseen", "--agent", "oracle",
                             "--out", str(out), "--batch", "4", "--pictures", "3")
    assert code == 0
    averages = json.loads(lines[-1])
    assert averages["SR"] == 100.0 and averages["SPL"] == pytest.approx(100.0) and averages["episodes"] == 13
    preds = json.loads((out / "preds.json").read_text())
    assert len(preds) == 13 and preds[0]["instr_id"] == "100_0"
    assert all(len(step) == 3 and isinstance(step[0], str) for p in preds for step in p["trajectory"])
    per_episode = json.loads((out / "metrics_per_episode.json").read_text())
    assert [row["path_id"] for row in per_episode] == [int(p["instr_id"][:-2]) for p in preds]
    report = (out / "metrics.md").read_text()
    assert "| TL | NE | SR |" in report and "vpnav eval" in report and "compass off" in report
    pictures = sorted((out / "trajectories").glob("*.png"))
    assert len(pictures) == 3
    with Image.open(pictures[0]) as im:
        assert im.size[0] > 200 and im.size[1] > 200


def test_random_with_compass_and_noise(dataset, tmp_path, capsys, success_rate):
    out = tmp_path / "random"
    argv = ["eval", "--data", str(dataset), "--split", "val_unseen", "--agent", "random", "--compass", "--noise",
            "salt-pepper:0.2", "--form", "d", "--size", "96", "--out", str(out), "--pictures", "0", "--seed", "3"]
    code, lines, _ = run_cli(capsys, *argv)
    assert code == 0
    averages = json.loads(lines[-1])
    first = json.loads((out / "preds.json").read_text())
    episodes = load_episodes(dataset / "R2R_val_unseen.json")
    assert averages["SR"] == pytest.approx(success_rate(GraphStore(dataset / "connectivity"), episodes, first))
    assert averages["TL"] > 0
    assert run_cli(capsys, *argv)[0] == 0
    assert json.loads((out / "preds.json").read_text()) == first
    assert not (out / "trajectories").exists()


def test_multi_floor_picture(dataset, tmp_path, capsys):
    episodes = [e for e in json.loads((dataset / "R2R_val_unseen.json").read_text()) if e["path_id"] == 999]
    episodes_file = tmp_path / "climb.json"
    episodes_file.write_text(json.dumps(episodes))
    out = tmp_path / "climb"
    code, lines, _ = run_cli(capsys, "eval", "--connectivity", str(dataset / "connectivity"), "--episodes",
                             str(episodes_file), "--maps", str(dataset / "maps"), "--agent", "oracle",
                             "--out", str(out))
    assert code == 0 and json.loads(lines[-1])["SR"] == 100.0
    with Image.open(out / "trajectories" / "999.png") as im:
        assert im.size[0] > 1.8 * im.size[1]  # two floor panels side by side


@pytest.mark.parametrize(("argv", "message"), [
    (["--split", "val_nowhere", "--agent", "oracle"], "unknown split 'val_nowhere'"),
    (["--split", "val_unseen", "--agent", "walker"], "unknown agent 'walker'"),
    (["--split", "val_unseen", "--agent", "random", "--noise", "blur:3"], "bad noise spec"),
    (["--agent", "random"], "no episodes"),
])
def test_bad_input_is_one_line_and_exit_2(dataset, tmp_path, capsys, argv, message):
    code, _, err = run_cli(capsys, "eval", "--data", str(dataset), "--out", str(tmp_path / "x"), *argv)
    assert code == 2 and message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x" / "preds.json").exists()


def test_agents_get_the_maps_scale_and_the_prompt_form(dataset):
    from types import SimpleNamespace

    from vpnav.agents.base import make_agent
    from vpnav.env.discrete import DiscreteEnv
    from vpnav.errors import VpnavError
    from vpnav.eval.runner import prompt_scale

    episodes = [SimpleNamespace(scan="a"), SimpleNamespace(scan="b")]
    one = SimpleNamespace(meta={"a": {"mpp": 0.1}, "b": {"mpp": 0.1}}, root=Path("maps"))
    assert prompt_scale(one, episodes) == {"mpp": 0.1}
    assert prompt_scale(SimpleNamespace(meta={}, root=Path("m")), episodes) == {}
    mixed = SimpleNamespace(meta={"a": {"mpp": 0.1}, "b": {"mpp": 0.05}}, root=Path("maps"))
    with pytest.raises(VpnavError, match="several metres-per-pixel"):
        prompt_scale(mixed, episodes)

    follower = make_agent("follower", seed=0, max_steps=9, mpp=0.1, form="a", teacher=DiscreteEnv({}).teacher_next)
    assert (follower.mpp, follower.max_steps, follower.cropped) == (0.1, 9, False)
    make_agent("random", seed=0, max_steps=9, mpp=0.1, form="e")  # offered options an agent does not take are dropped


def tree(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*")}


def test_an_earlier_evaluation_in_the_folder_is_replaced_without_stale_pictures(dataset, tmp_path, capsys):
    out = tmp_path / "again"
    base = ["eval", "--data", str(dataset), "--split", "val_unseen", "--agent", "oracle", "--out", str(out)]
    assert run_cli(capsys, *base, "--pictures", "4")[0] == 0
    (out / "notes.txt").write_text("mine")
    assert len(list((out / "trajectories").glob("*.png"))) == 4
    assert run_cli(capsys, *base, "--pictures", "1", "--seed", "5")[0] == 0
    assert len(list((out / "trajectories").glob("*.png"))) == 1
    assert run_cli(capsys, *base, "--pictures", "0")[0] == 0
    assert tree(out) == {"preds.json", "metrics_per_episode.json", "metrics.md", "notes.txt"}
    assert (out / "notes.txt").read_text() == "mine"


def write_episodes(dataset: Path, path: Path, change: dict) -> list[str]:
    """The val_unseen episodes with `change` applied to the first; the options to evaluate them."""
    records = json.loads((dataset / "R2R_val_unseen.json").read_text())
    records[0].update(change)
    path.write_text(json.dumps(records))
    return ["eval", "--connectivity", str(dataset / "connectivity"), "--maps", str(dataset / "maps"),
            "--episodes", str(path), "--agent", "oracle", "--pictures", "13"]


@pytest.mark.parametrize(("change", "message"), [
    ({"path_id": "../../escaped"}, "record 0: path_id '../../escaped' would leave its folder"),
    ({"path_id": "/tmp/escaped"}, "record 0: path_id '/tmp/escaped' would leave its folder"),
    ({"path_id": "x" * 300}, "is 300 bytes long; an id has at most 200"),
    ({"path_id": 101}, "path_id 101 is in records 0 and 1"),
])
def test_bad_episode_ids_are_refused_before_anything_is_written(dataset, tmp_path, capsys, change, message):
    out = tmp_path / "a" / "b" / "out"
    argv = write_episodes(dataset, tmp_path / "episodes.json", change)
    code, _, err = run_cli(capsys, *argv, "--out", str(out))
    assert code == 2 and message in err and len(err.splitlines()) == 1 and len(err) < 300
    assert tree(tmp_path) == {"episodes.json"}


def test_shuffled_prompts_are_another_episodes_of_the_same_scan(dataset, tmp_path, capsys):
    episodes = load_episodes(dataset / "R2R_val_unseen.json")
    shuffled = ShuffledPrompts(IdentityPrompts(), episodes, seed=1)
    given = [shuffled.get(e) for e in episodes]
    assert all(g is not e and g.scan == e.scan for g, e in zip(given, episodes, strict=True))
    assert len({g.path_id for g in given}) == len(episodes)  # a permutation: every prompt is used once
    lone = [*episodes[:3], Episode(7, "elsewhere", episodes[0].path, 0.0)]
    assert ShuffledPrompts(IdentityPrompts(), lone).get(lone[3]).scan == "flat"  # its scan has no other episode
    with pytest.raises(VpnavError, match="at least two episodes"):
        ShuffledPrompts(IdentityPrompts(), episodes[:1])
    # The follower reads the route: with another episode's prompt it ends elsewhere.
    results = {}
    for flags in ((), ("--shuffle-prompts",)):
        code, lines, _ = run_cli(capsys, "eval", "--data", str(dataset), "--split", "val_unseen", "--agent",
                                 "follower", "--compass", "--out", str(tmp_path / str(len(flags))), "--pictures", "0",
                                 *flags)
        assert code == 0
        results[flags] = json.loads(lines[-1])["SR"]
    assert results[()] >= 90 and results[("--shuffle-prompts",)] <= 40
    report = (tmp_path / "1" / "metrics.md").read_text()
    assert "shuffled (another episode's)" in report and "--shuffle-prompts" in report


class IdentityPrompts:
    """A prompt source whose prompt of an episode is the episode itself."""

    def get(self, episode: Episode, rotation: int = 0) -> Episode:
        return episode
