"""MVHand adapter on a fixture tree in its release layout (mm, homogeneous world joints, calib.pkl)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from _datafix import (
    EvilPickle,
    image,
    inv,
    middle_mcp_bone,
    posed_hand,
    project,
    reprojection_px,
    ring_cameras,
    transform,
    write_jpeg,
)

from handmvnet.data import build_dataset
from handmvnet.data.mvhand import INTRINSICS, SERIALS, SPLIT_COUNTS, split_frames
from handmvnet.errors import DatasetError, UnsafePickleError
from handmvnet.skeleton import MVHAND_TO_MANO21

SEQS = ("7-14-1-2", "9-10-1-2")
F = 10


def write_mvhand(root: Path, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    truth = {}
    for si, seq in enumerate(SEQS):
        cam_from_world = ring_cameras(4, radius=0.6, seed=seed + si)
        cam_from_world = cam_from_world @ inv(cam_from_world[0])  # root camera = world (identity)
        d = root / seq
        (d / "mlresults").mkdir(parents=True)
        # serial keys in a shuffled order: the view index comes from the sorted serial list
        calib = {s: inv(cam_from_world[SERIALS.index(s)]) for s in (SERIALS[2], SERIALS[0], SERIALS[3],
                                                                    SERIALS[1])}
        with open(d / "calib.pkl", "wb") as f:
            pickle.dump(calib, f)
        rows = []
        for fr in range(F):
            joints_world = posed_hand(rng, centre=(0.0, 0.0, 0.6))  # in front of the root camera
            truth[(seq, fr)] = (joints_world, cam_from_world)
            mv = np.zeros_like(joints_world)
            mv[list(MVHAND_TO_MANO21)] = joints_world  # MVHand joint order
            w = 2.0  # homogeneous scale
            hom = np.concatenate([mv * 1000.0 * w, np.full((21, 1), w)], -1)  # (21, 4) mm
            rows.append(hom.reshape(-1))
            for v in range(4):
                write_jpeg(d / "rgb" / f"{fr:05d}_{v}.jpg", image(64, 48, seed=v))
        np.save(d / "mlresults" / f"{seq}-joints.npy", np.stack(rows).astype(np.float32))
    return truth


@pytest.fixture(scope="module")
def mvh(tmp_path_factory):
    root = tmp_path_factory.mktemp("mvhand")
    return root, write_mvhand(root)


def test_split_rule():
    parts = split_frames(21200, seed=0)
    assert {k: len(v) for k, v in parts.items()} == SPLIT_COUNTS
    allidx = np.concatenate(list(parts.values()))
    assert len(np.unique(allidx)) == 21200
    again = split_frames(21200, seed=0)
    assert all(np.array_equal(parts[k], again[k]) for k in parts)
    assert not np.array_equal(split_frames(21200, seed=1)["test"], parts["test"])


def test_counts_units_frames_order(mvh):
    root, truth = mvh
    sets = {s: build_dataset("mvhand", root, s) for s in ("train", "val", "test")}
    n = 2 * F
    n_train, n_val = round(n * 15417 / 21200), round(n * 1927 / 21200)
    assert [len(sets[s]) for s in ("train", "val", "test")] == [n_train, n_val, n - n_train - n_val]
    keys = [sets[s].load_raw(i, decode=False)["key"] for s in sets for i in range(len(sets[s]))]
    assert len(set(keys)) == n
    ds = sets["train"]
    for i in range(3):
        s = ds.load_raw(i)
        seq, fr = s["key"].split("/")
        joints_world, cam_from_world = truth[(seq, int(fr))]
        np.testing.assert_allclose(s["joints_ref"], transform(cam_from_world[0], joints_world), atol=1e-5)
        assert 0.07 < middle_mcp_bone(s["joints_ref"]) < 0.11  # mm -> m
        assert reprojection_px(s).max() < 1e-3
        k = np.array([[INTRINSICS[SERIALS[2]][0], 0, INTRINSICS[SERIALS[2]][2]],
                      [0, INTRINSICS[SERIALS[2]][1], INTRINSICS[SERIALS[2]][3]], [0, 0, 1]])
        want_2d = project(k, transform(cam_from_world[2], joints_world))
        np.testing.assert_allclose(s["joints_2d"][2], want_2d, atol=1e-3)
        assert s["view_names"] == list(SERIALS) and len(s["images"]) == 4


def test_bad_files(tmp_path):
    root = tmp_path / "mvhand"
    write_mvhand(root)
    marker = tmp_path / "pwned"
    calib = root / SEQS[0] / "calib.pkl"
    calib.write_bytes(pickle.dumps({SERIALS[0]: EvilPickle(marker)}))
    ds = build_dataset("mvhand", root, "train")
    seq0 = next(i for i in range(len(ds)) if ds.index[i][0] == SEQS[0])
    with pytest.raises(UnsafePickleError) as e:
        ds.load_raw(seq0, decode=False)
    assert str(calib) in str(e.value) and not marker.exists()
    joints = root / SEQS[1] / "mlresults" / f"{SEQS[1]}-joints.npy"
    np.save(joints, np.zeros((3, 80)))
    with pytest.raises(DatasetError) as e:
        build_dataset("mvhand", root, "train")
    assert str(joints) in str(e.value)
