"""R2R-CE episodes and ground-truth files: Habitat's frame and yaw quaternions both ways, the exact schema on
save, the round trip, and one-line refusals naming the file, the episode and the field."""

import copy
import gzip
import json

import numpy as np
import pytest

from vpnav.data.episodes import (
    MOVE_FORWARD,
    STOP,
    TURN_LEFT,
    ContinuousEpisode,
    GroundTruth,
    habitat_rotation_to_heading,
    habitat_to_mp3d,
    habitat_yaw,
    heading_to_habitat_rotation,
    load_continuous_episodes,
    load_ground_truth,
    mp3d_to_habitat,
    save_continuous_episodes,
    save_ground_truth,
)
from vpnav.errors import VpnavError

R2R_CE_KEYS = {"episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "info", "goals",
               "reference_path", "instruction"}


def rotate(q: list[float], v: np.ndarray) -> np.ndarray:
    """v rotated by the unit quaternion q = [x, y, z, w] (v' = v + 2w (u x v) + 2 u x (u x v))."""
    u, w = np.asarray(q[:3]), q[3]
    return v + 2 * w * np.cross(u, v) + 2 * np.cross(u, np.cross(u, v))


def test_positions_convert_both_ways():
    np.testing.assert_array_equal(habitat_to_mp3d([1.0, 2.0, 3.0]), [1.0, -3.0, 2.0])
    np.testing.assert_array_equal(mp3d_to_habitat([1.0, -3.0, 2.0]), [1.0, 2.0, 3.0])
    points = np.random.default_rng(0).normal(size=(20, 3))
    np.testing.assert_array_equal(mp3d_to_habitat(habitat_to_mp3d(points)), points)
    np.testing.assert_array_equal(habitat_to_mp3d(mp3d_to_habitat(points)), points)
    # Habitat's up (+y) is MP3D's up (+z), Habitat's -z (heading 0's forward) is MP3D's +y.
    np.testing.assert_array_equal(habitat_to_mp3d([0.0, 1.0, 0.0]), [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(habitat_to_mp3d([0.0, 0.0, -1.0]), [0.0, 1.0, 0.0])


@pytest.mark.parametrize("heading", [0.0, 0.3, np.pi / 2, np.pi, 4.0, 3 * np.pi / 2, 2 * np.pi - 1e-9])
def test_a_heading_becomes_the_quaternion_that_faces_it(heading):
    q = heading_to_habitat_rotation(heading)
    assert q[0] == 0.0 and q[2] == 0.0 and np.linalg.norm(q) == pytest.approx(1.0)
    forward = habitat_to_mp3d(rotate(q, np.array([0.0, 0.0, -1.0])))  # the agent faces -z in Habitat
    assert forward[2] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(forward[:2], [np.sin(heading), np.cos(heading)], atol=1e-12)
    assert habitat_rotation_to_heading(q) == pytest.approx(heading % (2 * np.pi), abs=1e-12)
    assert habitat_rotation_to_heading([-c for c in q]) == pytest.approx(heading % (2 * np.pi), abs=1e-12)


def test_heading_zero_is_the_identity_and_yaw_negates():
    assert heading_to_habitat_rotation(0.0) == [0.0, 0.0, 0.0, 1.0]
    assert habitat_rotation_to_heading([0.0, 0.0, 0.0, 1.0]) == 0.0
    assert habitat_rotation_to_heading([0, 1, 0, 0]) == pytest.approx(np.pi)  # yaw pi: facing +z, MP3D -y
    assert habitat_yaw(np.pi / 2) == pytest.approx(3 * np.pi / 2)  # facing +x: clockwise in vpnav, not in Habitat
    assert habitat_yaw(habitat_yaw(1.25)) == pytest.approx(1.25)


@pytest.mark.parametrize(("rotation", "message"), [
    ([0, 0.5, 0, 0.5], r"is not a unit quaternion \(norm 0.707107\)"),
    ([np.sqrt(0.5), 0, 0, np.sqrt(0.5)], "is not a yaw about"),
    ([0, 0, np.sqrt(0.5), np.sqrt(0.5)], "is not a yaw about"),
    ([0, 0, 1], "must be a list of 4 numbers"),
    ([0, 0, 0, float("nan")], "holds a non-finite number"),
    ([0, 0, 0, True], "must be a list of 4 numbers"),
    ("identity", "must be a list of 4 numbers"),
])
def test_bad_quaternions_are_refused(rotation, message):
    with pytest.raises(VpnavError, match=f"start_rotation .*{message}"):
        habitat_rotation_to_heading(rotation)


def make_episodes() -> list[ContinuousEpisode]:
    rng = np.random.default_rng(3)
    episodes = []
    for k in range(3):
        path = rng.uniform(-10, 10, size=(4 + k, 3))
        episodes.append(ContinuousEpisode(10 + k, 100 + k, f"scan{k % 2}", path, path[-1], 3.0, f"go {k}",
                                          path[0] + [0.0, 0.0, 0.01 * k], float(rng.uniform(0, 2 * np.pi)),
                                          None if k == 2 else float(rng.uniform(5, 20))))
    return episodes


def test_continuous_episodes_are_written_in_the_r2r_ce_schema_and_read_back(tmp_path):
    episodes = make_episodes()
    path = tmp_path / "R2R-CE_val_unseen.json.gz"
    save_continuous_episodes(path, episodes)
    with gzip.open(path, "rt") as f:
        raw = json.load(f)["episodes"]
    first = raw[0]
    assert set(first) == R2R_CE_KEYS
    assert first["scene_id"] == "mp3d/scan0/scan0.glb"
    assert first["episode_id"] == 10 and first["trajectory_id"] == 100
    assert first["start_position"] == mp3d_to_habitat(episodes[0].start_position).tolist()
    assert first["start_rotation"] == heading_to_habitat_rotation(episodes[0].start_heading)
    assert first["goals"] == [{"position": mp3d_to_habitat(episodes[0].goal).tolist(), "radius": 3.0}]
    assert first["reference_path"] == mp3d_to_habitat(episodes[0].reference_path).tolist()
    assert first["info"] == {"geodesic_distance": episodes[0].geodesic_distance}
    assert first["instruction"] == {"instruction_text": "go 0"}
    assert raw[2]["info"] == {}

    loaded = load_continuous_episodes(path)
    assert len(loaded) == len(episodes)
    for got, want in zip(loaded, episodes, strict=True):
        for name in ("episode_id", "trajectory_id", "scan", "goal_radius", "instruction", "geodesic_distance"):
            assert getattr(got, name) == getattr(want, name)
        for name in ("reference_path", "goal", "start_position"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
        assert got.start_heading == pytest.approx(want.start_heading, abs=1e-12)


def test_the_scene_path_template_and_plain_json(tmp_path):
    path = tmp_path / "episodes.json"
    save_continuous_episodes(path, make_episodes()[:1], "data/scene_datasets/mp3d/{scan}/{scan}.glb")
    assert json.loads(path.read_text())["episodes"][0]["scene_id"] == "data/scene_datasets/mp3d/scan0/scan0.glb"
    assert load_continuous_episodes(path)[0].scan == "scan0"


def test_saving_is_deterministic_and_atomic(tmp_path):
    path = tmp_path / "episodes.json.gz"
    save_continuous_episodes(path, make_episodes())
    first = path.read_bytes()
    save_continuous_episodes(path, make_episodes())
    assert path.read_bytes() == first
    broken = make_episodes()
    broken[1].episode_id = {1, 2}  # type: ignore[assignment]  # not JSON: the write fails half way
    with pytest.raises(TypeError):
        save_continuous_episodes(path, broken)
    assert path.read_bytes() == first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["episodes.json.gz"]


def test_the_start_position_defaults_to_the_reference_paths_first_point():
    path = np.array([[1.0, 2.0, 0.0], [3.0, 2.0, 0.0]])
    episode = ContinuousEpisode(1, 1, "s", path, path[-1])
    np.testing.assert_array_equal(episode.start_position, [1.0, 2.0, 0.0])
    assert episode.start_heading == 0.0 and episode.geodesic_distance is None


def ce_record() -> dict:
    return {"episode_id": 7, "trajectory_id": 3, "scene_id": "mp3d/g/g.glb", "start_position": [0.0, 0.0, 0.0],
            "start_rotation": [0.0, 0.0, 0.0, 1.0], "info": {"geodesic_distance": 1.0},
            "reference_path": [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
            "goals": [{"position": [1.0, 0.0, 0.0], "radius": 3.0}], "instruction": {"instruction_text": "go"}}


def without(key: str):
    return lambda r: r.pop(key)


def setter(value: object, *keys: object):
    def change(record: dict) -> None:
        target = record
        for key in keys[:-1]:
            target = target[key]
        target[keys[-1]] = value
    return change


@pytest.mark.parametrize(("change", "message"), [
    (without("start_position"), "missing start_position"),
    (without("trajectory_id"), "missing trajectory_id"),
    (setter([0.0, 1.0], "start_position"), r"start_position must be a list of 3 numbers, not \[0.0, 1.0\]"),
    (setter([0.0, float("nan"), 1.0], "start_position"), "start_position .* holds a non-finite number"),
    (setter([0.0, float("inf"), 1.0], "reference_path", 1), r"reference_path\[1\] .* holds a non-finite number"),
    (setter(["a", 0, 0], "reference_path", 0), r"reference_path\[0\] must be a list of 3 numbers"),
    (setter([], "reference_path"), "reference_path must be a non-empty list"),
    (setter([0, 0.5, 0, 0.5], "start_rotation"), "start_rotation .* is not a unit quaternion"),
    (setter([1, 0, 0, 0], "start_rotation"), "start_rotation .* is not a yaw about"),
    (setter([], "goals"), "goals must be a list of one"),
    (setter([0, 0], "goals", 0, "position"), r"goals\[0\].position must be a list of 3 numbers"),
    (setter(-1.0, "goals", 0, "radius"), r"goals\[0\].radius must be a finite number >= 0"),
    (setter("far", "info", "geodesic_distance"), "info.geodesic_distance must be a finite number"),
    (setter(1.5, "episode_id"), "episode_id must be an integer or a string, not 1.5"),
    (setter(["a"], "instruction", "instruction_text"), "instruction.instruction_text must be a string"),
    (setter(3, "scene_id"), "scene_id must be a string"),
])
def test_a_malformed_record_names_the_file_the_episode_and_the_field(tmp_path, change, message):
    record = ce_record()
    change(record)
    path = tmp_path / "ce.json"
    path.write_text(json.dumps({"episodes": [ce_record() | {"episode_id": 6}, record]}))
    with pytest.raises(VpnavError, match=rf"R2R-CE episode file .*ce.json, record 1 \(episode .*\): {message}"):
        load_continuous_episodes(path)


def test_a_record_that_is_not_an_object_and_a_file_without_episodes(tmp_path):
    path = tmp_path / "ce.json"
    path.write_text(json.dumps({"episodes": [ce_record(), [1, 2]]}))
    with pytest.raises(VpnavError, match=r"ce.json, record 1: an episode must be a JSON object"):
        load_continuous_episodes(path)
    path.write_text(json.dumps({"episodes": {"1": ce_record()}}))
    with pytest.raises(VpnavError, match="expected an object with an 'episodes' list"):
        load_continuous_episodes(path)
    record = ce_record()
    del record["info"], record["instruction"], record["goals"][0]["radius"]
    path.write_text(json.dumps({"episodes": [record]}))
    episode = load_continuous_episodes(path)[0]
    assert (episode.geodesic_distance, episode.instruction, episode.goal_radius) == (None, "", 3.0)


def test_ground_truth_round_trips_in_habitat_frame(tmp_path):
    locations = np.array([[0.0, 0.0, 0.2], [0.25, 0.0, 0.2], [0.25, 0.25, 0.2]])
    truth = {5: GroundTruth(locations, [TURN_LEFT, MOVE_FORWARD, MOVE_FORWARD, STOP]), "6": GroundTruth(locations[:1])}
    path = tmp_path / "val_unseen_gt.json.gz"
    save_ground_truth(path, truth)
    with gzip.open(path, "rt") as f:
        raw = json.load(f)
    assert raw["5"] == {"locations": mp3d_to_habitat(locations).tolist(), "forward_steps": 2, "actions": [2, 1, 1, 0]}
    loaded = load_ground_truth(path)
    assert list(loaded) == ["5", "6"]
    np.testing.assert_array_equal(loaded["5"].locations, locations)
    assert loaded["5"].actions == [2, 1, 1, 0] and loaded["5"].forward_steps == 2
    assert loaded["6"].forward_steps == 0


@pytest.mark.parametrize(("entry", "message"), [
    ({"forward_steps": 0, "actions": []}, "locations must be a non-empty list"),
    ({"locations": [[0, 0]], "forward_steps": 0, "actions": []}, r"locations\[0\] must be a list of 3 numbers"),
    ({"locations": [[0, 0, 0]], "forward_steps": 0, "actions": [4]}, "actions must be a list of VLN-CE action ids"),
    ({"locations": [[0, 0, 0]], "forward_steps": 1, "actions": [True]}, "actions must be a list of VLN-CE action"),
    ({"locations": [[0, 0, 0]], "forward_steps": 2, "actions": [1, 0]}, "forward_steps 2 is not the 1 MOVE_FORWARD"),
    ({"locations": [[0, 0, 0]], "actions": [0]}, "forward_steps None is not the 0 MOVE_FORWARD"),
    ([[0, 0, 0]], "an entry must be an object"),
])
def test_a_malformed_ground_truth_entry_names_the_episode_and_the_field(tmp_path, entry, message):
    path = tmp_path / "gt.json"
    path.write_text(json.dumps({"1": {"locations": [[0, 0, 0]], "forward_steps": 0, "actions": [0]}, "2": entry}))
    with pytest.raises(VpnavError, match=rf"R2R-CE ground-truth file .*gt.json \(episode 2\): {message}"):
        load_ground_truth(path)
    path.write_text(json.dumps([copy.deepcopy(entry)]))
    with pytest.raises(VpnavError, match="expected an object"):
        load_ground_truth(path)
