"""View features: DUET HDF5 layout, the pixstats and vit-b16 encoders, panoramas of a scene to features."""

import h5py
import numpy as np
import pytest

from vpnav.data.features import (
    FeatureStore,
    FeatureWriter,
    PixStatsEncoder,
    encode_scene_panoramas,
    get_encoder,
    merge_feature_parts,
    write_features,
)
from vpnav.errors import VpnavError
from vpnav.world.graph import NavGraph
from vpnav.world.scene import LABEL_ID, LABELS, Floor, Scene


def room(labels_seed: int | None = None) -> Scene:
    """A 4 x 6 x 2.5 m room (floor, ceiling, four walls of four colours) with two viewpoints; with a seed, its
    face labels are shuffled so that only the labels differ."""
    corners = np.array([[x, y, z] for z in (0.0, 2.5) for y in (0.0, 6.0) for x in (0.0, 4.0)])
    quads = [(1, 3, 7, 5), (2, 6, 7, 3), (0, 4, 6, 2), (0, 1, 5, 4), (0, 2, 3, 1), (4, 5, 7, 6)]
    colors = [(200, 30, 30), (30, 30, 200), (30, 200, 30), (200, 200, 30), (120, 80, 40), (240, 240, 240)]
    faces = np.array([t for a, b, c, d in quads for t in ([a, b, c], [a, c, d])])
    face_colors = np.repeat(np.array(colors, np.uint8), 2, axis=0)
    category = np.repeat(np.array([LABEL_ID[k] for k in ["wall"] * 4 + ["floor", "ceiling"]], np.int16), 2)
    rooms = np.zeros(len(faces), np.int16)
    if labels_seed is not None:
        rng = np.random.default_rng(labels_seed)
        category = rng.integers(0, len(LABELS), len(faces)).astype(np.int16)
        rooms = rng.integers(0, len(LABELS), len(faces)).astype(np.int16)
    graph = NavGraph("room", ["a", "b"], [[1.0, 1.5, 1.5], [3.0, 4.0, 1.5]], [1.5, 1.5], np.array([[0, 1], [1, 0]]))
    return Scene("room", corners, faces, face_colors, category, rooms, [Floor(0, 0.0, 2.4)], graph)


def random_features(rng, dim=5):
    return rng.normal(size=(36, dim)).astype(np.float32)


def test_hdf5_round_trip_and_key_layout(tmp_path):
    rng = np.random.default_rng(0)
    feats = {"vp1": random_features(rng), "vp2": random_features(rng)}
    path = write_features(tmp_path / "f.h5", "scanA", feats)
    with h5py.File(path, "r") as f:
        assert sorted(f) == ["scanA_vp1", "scanA_vp2"]
        assert f["scanA_vp1"].dtype == np.float32 and f["scanA_vp1"].shape == (36, 5)
    store = FeatureStore(path)
    assert store.dim == 5 and len(store) == 2 and "scanA_vp2" in store
    np.testing.assert_array_equal(store.get("scanA", "vp2"), feats["vp2"])
    assert list(tmp_path.iterdir()) == [path]  # no temporary file left beside it


def test_store_reads_a_file_written_by_plain_h5py(tmp_path):
    # DUET's files: one float32 (36, D) dataset per f"{scan}_{viewpoint}", written by any HDF5 tool.
    data = np.arange(36 * 3, dtype=np.float32).reshape(36, 3)
    with h5py.File(tmp_path / "duet.hdf5", "w") as f:
        f.create_dataset("17DRP5sb8fy_0e92a69a50414253a23043758f111cec", data=data)
    store = FeatureStore(tmp_path / "duet.hdf5", cache=False)
    np.testing.assert_array_equal(store.get("17DRP5sb8fy", "0e92a69a50414253a23043758f111cec"), data)


def test_missing_file_key_and_bad_shape(tmp_path):
    with pytest.raises(VpnavError, match="not found"):
        FeatureStore(tmp_path / "none.h5")
    path = write_features(tmp_path / "f.h5", "s", {"v": np.zeros((36, 2))})
    with pytest.raises(VpnavError, match="s_w"):
        FeatureStore(path).get("s", "w")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(VpnavError, match="cannot be read"):
        FeatureStore(tmp_path / "junk.h5").get("s", "v")
    with pytest.raises(VpnavError, match=r"\(36, D\)"):
        write_features(tmp_path / "bad.h5", "s", {"v": np.zeros((12, 2))})
    assert not (tmp_path / "bad.h5").exists()


def test_failed_write_leaves_no_file(tmp_path):
    with pytest.raises(RuntimeError):
        with FeatureWriter(tmp_path / "f.h5") as writer:
            writer.add("s", "v", np.zeros((36, 4)))
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_writer_used_outside_its_with_block(tmp_path):
    writer = FeatureWriter(tmp_path / "f.h5")
    with pytest.raises(VpnavError, match="not open"):
        writer.add("s", "v", np.zeros((36, 4)))
    with writer:
        writer.add("s", "v", np.zeros((36, 4)))
    with pytest.raises(VpnavError, match="not open"):
        writer.add("s", "w", np.zeros((36, 4)))
    assert FeatureStore(tmp_path / "f.h5").keys() == ["s_v"]


def test_merge_parts(tmp_path):
    rng = np.random.default_rng(1)
    a = write_features(tmp_path / "a.h5", "A", {"v": random_features(rng)})
    b = write_features(tmp_path / "b.h5", "B", {"v": random_features(rng), "w": random_features(rng)})
    merged = FeatureStore(merge_feature_parts([a, b], tmp_path / "all.h5"))
    assert sorted(merged.keys()) == ["A_v", "B_v", "B_w"]
    np.testing.assert_array_equal(merged.get("B", "w"), FeatureStore(b).get("B", "w"))
    with pytest.raises(VpnavError, match="A_v is written twice"):
        merge_feature_parts([a, a], tmp_path / "dup.h5")
    with pytest.raises(VpnavError, match="part file not found"):
        merge_feature_parts([a, tmp_path / "c.h5"], tmp_path / "x.h5")
    other_dim = write_features(tmp_path / "c.h5", "C", {"v": np.zeros((36, 7))})
    with pytest.raises(VpnavError, match="dimension 7"):
        merge_feature_parts([a, other_dim], tmp_path / "x.h5")


def test_pixstats_shape_determinism_and_sensitivity():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (6, 32, 40, 3), dtype=np.uint8)
    depth = rng.uniform(0.5, 8.0, (6, 32, 40)).astype(np.float32)
    encoder = get_encoder("pixstats")
    feats = encoder.encode(rgb, depth)
    assert feats.shape == (6, encoder.dim) and feats.dtype == np.float32 and np.isfinite(feats).all()
    np.testing.assert_array_equal(feats, encoder.encode(rgb.copy(), depth.copy()))
    np.testing.assert_array_equal(feats[2], encoder.encode(rgb[2:3], depth[2:3])[0])  # per view
    assert not np.allclose(feats[0], encoder.encode(rgb[:1], depth[:1] * 2.0)[0])  # depth matters
    assert np.abs(feats).max() < 10.0  # standardised scale


def test_pixstats_sees_floor_colour():
    # A view whose bottom eighth is brown and the rest grey: the floor-strip features say brown.
    rgb = np.full((1, 32, 32, 3), 128, np.uint8)
    rgb[:, -4:] = (120, 80, 40)
    feats = PixStatsEncoder().encode(rgb, np.ones((1, 32, 32), np.float32))[0]
    grid = PixStatsEncoder.GRID**2 * 5 + PixStatsEncoder.HIST_BINS**3
    floor_a, floor_b, ceiling_a = feats[grid + 1], feats[grid + 2], feats[grid + 4]
    assert floor_a > 0.1 and floor_b > 0.5 and abs(ceiling_a) < 0.01


def test_scene_panoramas_are_label_free(tmp_path):
    encoder = get_encoder("pixstats")
    plain = encode_scene_panoramas(room(), encoder, size=16, out_path=tmp_path / "plain.h5", panoramas_per_batch=1)
    relabelled = encode_scene_panoramas(room(labels_seed=3), encoder, size=16)
    assert sorted(plain) == ["a", "b"] and plain["a"].shape == (36, encoder.dim)
    for vp in plain:
        np.testing.assert_array_equal(plain[vp], relabelled[vp])
    assert not np.allclose(plain["a"], plain["b"])
    np.testing.assert_array_equal(FeatureStore(tmp_path / "plain.h5").get("room", "b"), plain["b"])


def test_encoder_bad_input():
    with pytest.raises(VpnavError, match="unknown image encoder"):
        get_encoder("resnet")
    with pytest.raises(VpnavError, match="no weights"):
        get_encoder("pixstats", weights="somewhere")
    with pytest.raises(VpnavError, match="needs a weights folder"):
        get_encoder("vit-b16")
    with pytest.raises(VpnavError, match="not found"):
        get_encoder("vit-b16", weights="/nonexistent/vit")
    with pytest.raises(VpnavError, match="uint8"):
        PixStatsEncoder().encode(np.zeros((1, 16, 16, 3), np.float32), np.zeros((1, 16, 16)))
    with pytest.raises(VpnavError, match="do not match"):
        PixStatsEncoder().encode(np.zeros((1, 16, 16, 3), np.uint8), np.zeros((1, 8, 16)))


def test_vit_encoder_with_a_tiny_local_model(tmp_path):
    transformers = pytest.importorskip("transformers")
    config = transformers.ViTConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                                    intermediate_size=64, image_size=224, patch_size=16)
    model = transformers.ViTModel(config, add_pooling_layer=False)
    model.save_pretrained(tmp_path / "vit")
    encoder = get_encoder("vit-b16", weights=str(tmp_path / "vit"))
    assert encoder.dim == 32
    rng = np.random.default_rng(4)
    rgb = rng.integers(0, 256, (3, 24, 24, 3), dtype=np.uint8)
    depth = np.ones((3, 24, 24), np.float32)
    feats = encoder.encode(rgb, depth)
    assert feats.shape == (3, 32) and feats.dtype == np.float32 and np.isfinite(feats).all()
    np.testing.assert_allclose(feats[1:2], encoder.encode(rgb[1:2], depth[1:2]), atol=1e-5)
    assert not np.allclose(feats[0], feats[1])


def test_vit_encoder_needs_square_inputs(tmp_path):
    transformers = pytest.importorskip("transformers")
    config = transformers.ViTConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                    intermediate_size=64, image_size=[224, 160], patch_size=16)
    transformers.ViTModel(config, add_pooling_layer=False).save_pretrained(tmp_path / "vit")
    with pytest.raises(VpnavError, match="image_size"):
        get_encoder("vit-b16", weights=str(tmp_path / "vit"))
