"""Scene mesh files: the PLY + JSON round trip, trimesh compatibility, foreign meshes and bad files."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from vpnav.errors import VpnavError
from vpnav.world.house import generate_house
from vpnav.world.meshio import estimate_floors, load_mesh_file, load_scene, save_scene
from vpnav.world.scene import LABEL_ID, LABELS, Floor


@pytest.fixture(scope="module")
def scene():
    return generate_house(4, "mp3d")


def test_round_trip_is_exact(scene, tmp_path):
    path = save_scene(scene, tmp_path)
    assert path == tmp_path / f"{scene.scan}.ply" and (tmp_path / f"{scene.scan}.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{scene.scan}.json", f"{scene.scan}.ply"]
    back = load_scene(tmp_path, scene.scan)
    assert np.array_equal(back.faces, scene.faces)
    assert np.array_equal(back.face_colors, scene.face_colors)
    assert np.array_equal(back.face_category, scene.face_category)
    assert np.array_equal(back.face_room, scene.face_room)
    assert np.allclose(back.vertices, scene.vertices, atol=1e-5)
    assert back.floors == scene.floors and back.style == scene.style and back.graph is None
    assert back.metadata == json.loads(json.dumps(scene.metadata))
    assert json.loads((tmp_path / f"{scene.scan}.json").read_text())["labels"] == LABELS


def test_trimesh_reads_the_ply_with_its_colours_and_labels(scene, tmp_path):
    mesh = trimesh.load(save_scene(scene, tmp_path), process=False)
    assert len(mesh.faces) == len(scene.faces)
    assert np.array_equal(mesh.visual.face_colors[:, :3], scene.face_colors)
    raw = mesh.metadata["_ply_raw"]["face"]["data"]
    assert np.array_equal(raw["category"].ravel(), scene.face_category)
    assert np.array_equal(raw["room"].ravel(), scene.face_room)


def test_older_vocabulary_is_remapped_by_name(scene, tmp_path):
    save_scene(scene, tmp_path)
    sidecar = tmp_path / f"{scene.scan}.json"
    data = json.loads(sidecar.read_text())
    data["labels"] = LABELS[::-1]  # pretend the file was written with the ids in another order
    sidecar.write_text(json.dumps(data))
    back = load_scene(tmp_path, scene.scan)
    assert np.array_equal(back.face_category, len(LABELS) - 1 - scene.face_category)


def two_level_mesh() -> trimesh.Trimesh:
    """Two 6 x 4 m floor slabs 3 m apart, a small table on the lower one and a wall up to 5.8 m, coloured by
    vertex."""
    parts = [trimesh.creation.box(extents=(6, 4, 0.2)), trimesh.creation.box(extents=(6, 4, 0.2)),
             trimesh.creation.box(extents=(1, 1, 0.05)), trimesh.creation.box(extents=(0.1, 4, 6.0))]
    parts[0].apply_translation((0, 0, -0.1))
    parts[1].apply_translation((0, 0, 2.9))
    parts[2].apply_translation((1, 1, 0.75))
    parts[3].apply_translation((2.95, 0, 2.8))
    colors = [(200, 30, 30, 255), (30, 200, 30, 255), (30, 30, 200, 255), (200, 200, 200, 255)]
    for part, color in zip(parts, colors, strict=True):
        part.visual.vertex_colors = np.tile(color, (len(part.vertices), 1))
    return trimesh.util.concatenate(parts)


@pytest.mark.parametrize("up", ["z", "y"])
def test_load_mesh_file_reads_a_glb_in_either_up_axis(tmp_path, up):
    mesh = two_level_mesh()
    if up == "y":  # a habitat-style y-up file: z-up (x, y, z) is stored as (x, z, -y)
        mesh.vertices = np.column_stack([mesh.vertices[:, 0], mesh.vertices[:, 2], -mesh.vertices[:, 1]])
    path = tmp_path / "house.glb"
    trimesh.Scene([mesh]).export(path)
    scene = load_mesh_file(path, up=up)
    assert scene.scan == "house" and len(scene.faces) == len(mesh.faces)
    assert np.allclose(scene.bounds, [[-3, -2, -0.2], [3, 2, 5.8]], atol=1e-5)
    assert [round(f.z_floor, 3) for f in scene.floors] == [0.0, 3.0]
    assert scene.floors[0].z_ceiling < 3.0
    assert not scene.face_category.any() and not scene.face_room.any()
    colors = {tuple(c) for c in scene.face_colors}
    assert colors == {(200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 200)}


def test_load_mesh_file_keeps_given_floors_and_greys_an_uncoloured_mesh(tmp_path):
    path = tmp_path / "plain.obj"
    trimesh.creation.box(extents=(2, 2, 2)).export(path)
    floors = [Floor(0, -1.0, 0.5)]
    scene = load_mesh_file(path, scan="plain_box", floors=floors)
    assert scene.scan == "plain_box" and scene.floors == floors
    assert len(np.unique(scene.face_colors, axis=0)) == 1


def test_estimate_floors_ignores_furniture_and_the_roof(scene):
    floors = estimate_floors(scene.vertices, scene.faces)
    assert [round(f.z_floor, 2) for f in floors] == [f.z_floor for f in scene.floors]


def test_bad_files_are_user_errors(scene, tmp_path):
    with pytest.raises(VpnavError, match="nowhere"):
        load_scene(tmp_path, "nowhere")
    save_scene(scene, tmp_path)
    ply = tmp_path / f"{scene.scan}.ply"
    data = ply.read_bytes()
    ply.write_bytes(data[: len(data) // 2])
    with pytest.raises(VpnavError, match="truncated"):
        load_scene(tmp_path, scene.scan)
    ply.write_bytes(b"not a mesh at all")
    with pytest.raises(VpnavError, match="not a PLY"):
        load_scene(tmp_path, scene.scan)
    (tmp_path / f"{scene.scan}.json").write_text("{broken")
    with pytest.raises(VpnavError, match="not valid JSON"):
        load_scene(tmp_path, scene.scan)
    junk = tmp_path / "junk.glb"
    junk.write_bytes(b"\x00garbage\x01" * 10)
    with pytest.raises(VpnavError, match="junk.glb"):
        load_mesh_file(junk)
    with pytest.raises(VpnavError, match="not found"):
        load_mesh_file(tmp_path / "missing.ply")
    with pytest.raises(VpnavError, match="up axis"):
        load_mesh_file(ply, up="x")


def test_labels_survive_for_every_category(scene, tmp_path):
    save_scene(scene, tmp_path)
    back = load_scene(tmp_path, scene.scan)
    for name in ("floor", "wall", "ceiling", "stairs", "railing", "bed"):
        assert np.array_equal(back.face_category == LABEL_ID[name], scene.face_category == LABEL_ID[name])


def test_scan_ids_never_reach_outside_the_scene_folder(scene, tmp_path):
    save_scene(scene, tmp_path)
    (tmp_path / "scenes").mkdir()
    with pytest.raises(VpnavError, match="would leave its folder"):
        load_scene(tmp_path / "scenes", f"../{scene.scan}")
    with pytest.raises(VpnavError, match="is 300 bytes long"):
        load_scene(tmp_path / "scenes", "s" * 300)
