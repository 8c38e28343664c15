"""Native format writer and readers: round trips, atomic writes, bad files (DatasetError naming them)."""

import json

import numpy as np
import pytest

from handmvnet.data.native import (
    NativeWriter,
    list_samples,
    read_meta,
    read_sample,
    read_splits,
    sample_id,
    split_ids,
)
from handmvnet.errors import DatasetError
from handmvnet.geometry import CameraRig

V, W, H = 2, 40, 30


def make_rig():
    K = np.array([[[50.0, 0, 19.5], [0, 52.0, 14.5], [0, 0, 1]]] * V)
    cfw = np.tile(np.eye(4), (V, 1, 1))
    cfw[1, :3, 3] = [-0.1, 0.0, 0.0]
    dist = np.array([[0.0] * 5, [-0.1, 0.01, 0.0, 0.0, 0.0]])
    return CameraRig.from_arrays(K, cfw, np.array([[W, H]] * V), dist, names=["left", "right"])


def sample_arrays(rng):
    images = [rng.integers(0, 256, (H, W, 3), dtype=np.uint8) for _ in range(V)]
    joints = rng.normal(0, 0.03, (21, 3)) + [0, 0, 0.5]
    return {
        "images": images,
        "joints_world": joints,
        "joints_2d": rng.uniform(0, 30, (V, 21, 2)),
        "joints_vis": rng.integers(0, 2, (V, 21)),
    }


@pytest.fixture
def dataset(tmp_path, rng):
    root = tmp_path / "ds"
    w = NativeWriter(root, make_rig(), V, image_format="png")
    arrays = [sample_arrays(rng) for _ in range(3)]
    masks = [np.zeros((H, W), bool) for _ in range(V)]
    masks[1][5:10, 3:8] = True
    for i, a in enumerate(arrays):
        w.write_sample(i, a["images"], a["joints_world"], a["joints_2d"], a["joints_vis"],
                       boxes=np.tile([1.0, 2.0, 30.0, 29.0], (V, 1)), masks=masks if i == 0 else None,
                       vertices_world=np.ones((10, 3)) if i == 0 else None)
    w.write_splits({"train": [0, 1], "val": [2]})
    return root, arrays


def test_round_trip_with_rig(dataset):
    root, arrays = dataset
    assert list_samples(root) == ["000000", "000001", "000002"]
    meta = read_meta(root)
    assert meta["num_views"] == V and meta["camera_names"] == ["left", "right"]
    s = read_sample(root, 0)
    a = arrays[0]
    for v in range(V):
        np.testing.assert_array_equal(s["images"][v], a["images"][v])  # png: lossless
    np.testing.assert_allclose(s["joints_world"], a["joints_world"], atol=1e-6)
    np.testing.assert_allclose(s["joints_2d"], a["joints_2d"], atol=1e-5)
    np.testing.assert_array_equal(s["joints_vis"], a["joints_vis"])
    assert s["joints_vis"].dtype == np.float32
    rig = make_rig()
    np.testing.assert_allclose(s["intrinsics"], np.stack([c.K for c in rig.cameras]), atol=1e-6)
    np.testing.assert_allclose(s["dist"][1], [-0.1, 0.01, 0, 0, 0], atol=1e-7)
    np.testing.assert_allclose(s["cam_from_world"][1, :3, 3], [-0.1, 0, 0], atol=1e-7)
    assert s["image_size"].tolist() == [[W, H]] * V
    assert s["masks"][1][5:10, 3:8].min() == 255 and s["masks"][1].sum() == 25 * 255
    assert s["masks"][0].max() == 0
    assert s["vertices_world"].shape == (10, 3) and s["boxes"].shape == (V, 4)
    s1 = read_sample(root, "000001", decode=False)
    assert "images" not in s1 and "masks" not in s1 and "vertices_world" not in s1
    assert [p.name for p in s1["image_paths"]] == ["view_0.png", "view_1.png"]
    assert read_splits(root) == {"train": ["000000", "000001"], "val": ["000002"], "test": []}


def test_depth_round_trip(tmp_path, rng):
    root = tmp_path / "depth"
    w = NativeWriter(root, make_rig(), V)
    a = sample_arrays(rng)
    depths = [rng.uniform(0.3, 2.0, (H, W)) for _ in range(V)]
    depths[0][:3] = np.inf  # nothing drawn
    w.write_sample(0, a["images"], a["joints_world"], a["joints_2d"], a["joints_vis"], depths=depths)
    s = read_sample(root, 0)
    assert np.isnan(s["depths"][0][:3]).all()
    np.testing.assert_allclose(s["depths"][0][3:], depths[0][3:], atol=5e-4)  # millimetre steps
    np.testing.assert_allclose(s["depths"][1], depths[1], atol=5e-4)
    assert "depths" not in read_sample(root, 0, depths=False)
    (root / "samples" / "000000" / "depth_1.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    with pytest.raises(DatasetError, match="depth_1.png"):
        read_sample(root, 0)


def test_per_sample_cameras_without_rig(tmp_path, rng):
    root = tmp_path / "own"
    w = NativeWriter(root, None, V)  # jpg
    a = sample_arrays(rng)
    cams = {"intrinsics": np.tile([[60.0, 0, 19.5], [0, 60.0, 14.5], [0, 0, 1]], (V, 1, 1)),
            "dist": np.zeros((V, 5)), "cam_from_world": np.tile(np.eye(4), (V, 1, 1))}
    with pytest.raises(DatasetError, match="no rig"):
        w.write_sample(0, a["images"], a["joints_world"], a["joints_2d"], a["joints_vis"])
    w.write_sample("take_a", a["images"], a["joints_world"], a["joints_2d"], a["joints_vis"], cameras=cams)
    assert not (root / "rig.json").exists()
    s = read_sample(root, "take_a")
    np.testing.assert_allclose(s["intrinsics"], cams["intrinsics"])
    assert np.abs(s["images"][0].astype(int) - a["images"][0]).mean() < 60  # lossy but the same picture
    assert s["view_names"] == ["cam0", "cam1"]


def test_write_is_atomic(tmp_path, rng, monkeypatch):
    root = tmp_path / "ds"
    w = NativeWriter(root, make_rig(), V)
    a = sample_arrays(rng)

    def boom(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(OSError):
        w.write_sample(0, a["images"], a["joints_world"], a["joints_2d"], a["joints_vis"])
    assert list((root / "samples").iterdir()) == []  # neither the sample nor its .tmp dir


def test_reopen_cleans_leftovers_and_checks_views(dataset):
    root, _ = dataset
    (root / "samples" / ".tmp-000003").mkdir()
    assert list_samples(root) == ["000000", "000001", "000002"]
    NativeWriter(root, make_rig(), V, image_format="png")
    assert not (root / "samples" / ".tmp-000003").exists()
    with pytest.raises(DatasetError, match="num_views"):
        NativeWriter(root, None, 3)
    w = NativeWriter.open(root)
    assert w.exists(1) and not w.exists(7)
    with pytest.raises(DatasetError, match="already exists"):
        w.write_sample(1, [np.zeros((H, W, 3), np.uint8)] * V, np.zeros((21, 3)), np.zeros((V, 21, 2)),
                       np.zeros((V, 21)))


def test_missing_labels(dataset):
    root, _ = dataset
    path = root / "samples" / "000001" / "labels.npz"
    path.unlink()
    with pytest.raises(DatasetError) as e:
        read_sample(root, 1)
    assert str(path) in str(e.value) and "not found" in str(e.value)


def test_truncated_image(dataset):
    root, _ = dataset
    path = root / "samples" / "000000" / "view_1.png"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError) as e:
        read_sample(root, 0)
    assert str(path) in str(e.value) and "truncated" in str(e.value)
    read_sample(root, 0, decode=False, masks=False)  # labels alone still read


def test_missing_image(dataset):
    root, _ = dataset
    (root / "samples" / "000002" / "view_0.png").unlink()
    with pytest.raises(DatasetError, match="view_0"):
        read_sample(root, 2)


@pytest.mark.parametrize("problem", ["garbage", "missing_key", "bad_shape", "nan", "pickle"])
def test_bad_labels(dataset, problem):
    root, arrays = dataset
    path = root / "samples" / "000001" / "labels.npz"
    good = dict(np.load(path))
    if problem == "garbage":
        path.write_bytes(b"not a zip file at all")
    elif problem == "missing_key":
        good.pop("joints_2d")
        np.savez(path, **good)
    elif problem == "bad_shape":
        good["joints_vis"] = np.zeros((V + 1, 21))
        np.savez(path, **good)
    elif problem == "nan":
        good["joints_world"][3, 1] = np.nan
        np.savez(path, **good)
    else:
        good["hand_side"] = np.array([{"x": 1}], dtype=object)
        np.savez(path, **good)
    with pytest.raises(DatasetError) as e:
        read_sample(root, 1)
    assert str(path) in str(e.value)


def test_bad_meta_and_splits(dataset, tmp_path):
    root, _ = dataset
    meta = root / "meta.json"
    meta.write_text("{ nope")
    with pytest.raises(DatasetError, match="meta.json"):
        read_meta(root)
    meta.write_text(json.dumps({"format": "handmvnet-native", "version": 99, "num_views": 2}))
    with pytest.raises(DatasetError, match="version"):
        read_meta(root)
    meta.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(DatasetError, match="not a handmvnet-native"):
        read_meta(root)
    (root / "splits.json").write_text(json.dumps({"train": "000001"}))
    with pytest.raises(DatasetError, match="splits.json"):
        read_splits(root)
    with pytest.raises(DatasetError, match="not found"):
        read_meta(tmp_path / "nothing")


def test_corrupt_rig_names_the_file(dataset):
    root, _ = dataset
    (root / "rig.json").write_text('{"cameras": [{"name": "a"}]}')
    with pytest.raises(DatasetError) as e:
        read_sample(root, 0)
    assert "rig.json" in str(e.value)


def test_ids_and_splits():
    assert sample_id(42) == "000042" and sample_id("take_1") == "take_1"
    for bad in (".hidden", "a/b", -1, ""):
        with pytest.raises(DatasetError):
            sample_id(bad)
    s = split_ids(range(10), (0.6, 0.2, 0.2), seed=3)
    assert sorted(s["train"] + s["val"] + s["test"]) == [sample_id(i) for i in range(10)]
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (6, 2, 2)
    assert split_ids(range(10), (0.6, 0.2, 0.2), seed=3) == s
    with pytest.raises(DatasetError):
        split_ids(range(3), (0.5, 0.2, 0.2))
