"""HO3D-MV adapter on a fixture tree in the original HO3D v3 layout (OpenGL axes, HO3D joint order)."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
from _datafix import (
    EvilPickle,
    image,
    intrinsics,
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
from handmvnet.data.ho3d import trans_index
from handmvnet.errors import DatasetError, UnsafePickleError
from handmvnet.skeleton import HO3D_TO_MANO21

#: Not its own inverse: index() and [] give different trans files.
CAM_ORDERS = [1, 2, 0, 4, 3]
GL = np.diag([1.0, -1.0, -1.0])
FRAMES = ("0000", "0001", "0002")


def to_ho3d_order(mano21: np.ndarray) -> np.ndarray:
    out = np.zeros_like(mano21)
    out[list(HO3D_TO_MANO21)] = mano21
    return out


def write_ho3d(root: Path, convention: str, seed: int = 0) -> dict:
    """Sequences ABF1 (train) and SB1 (test; SB11 in evaluation/, root-only meta)."""
    rng = np.random.default_rng(seed)
    truth = {}
    for si, seq in enumerate(("ABF1", "SB1")):
        cam_from_world = ring_cameras(5, radius=0.6, seed=seed + si)
        calib = root / "calibration" / seq / "calibration"
        calib.mkdir(parents=True)
        (calib / "cam_orders.txt").write_text(" ".join(map(str, CAM_ORDERS)) + "\n")
        for d in range(5):
            np.savetxt(calib / f"trans_{trans_index(CAM_ORDERS, d, convention)}.txt", inv(cam_from_world[d]))
        ks = [intrinsics(jitter=10, seed=d) for d in range(5)]
        for frame in FRAMES:
            joints_world = posed_hand(rng)
            truth[(seq, frame)] = (joints_world, cam_from_world, ks)
            for d in range(5):
                sub = "evaluation" if (seq, d) == ("SB1", 1) else "train"
                folder = root / sub / f"{seq}{d}"
                jc = transform(cam_from_world[d], joints_world)  # OpenCV camera frame, MANO21
                meta = {"camMat": ks[d], "handBeta": np.zeros(10), "handTrans": np.zeros(3),
                        "handPose": np.concatenate([[0.3, 0.0, 0.0], np.zeros(45)]),
                        "objRot": np.zeros((3, 1)), "objName": "003_cracker_box"}
                if sub == "train":
                    meta["handJoints3D"] = to_ho3d_order(jc) @ GL.T  # OpenGL axes, HO3D order
                else:
                    meta["handJoints3D"] = jc[0] @ GL.T
                    meta["handBoundingBox"] = [0, 0, 10, 10]
                (folder / "meta").mkdir(parents=True, exist_ok=True)
                with open(folder / "meta" / f"{frame}.pkl", "wb") as f:
                    pickle.dump(meta, f, protocol=2)
                write_jpeg(folder / "rgb" / f"{frame}.jpg", image(64, 48, seed=d))
    return truth


@pytest.fixture(scope="module", params=["toolkit", "poem"])
def ho3d(request, tmp_path_factory):
    root = tmp_path_factory.mktemp(f"ho3d_{request.param}")
    return root, request.param, write_ho3d(root, request.param)


def test_cam_orders_permutation_is_not_an_involution():
    inverse = [CAM_ORDERS.index(d) for d in range(5)]
    assert inverse != CAM_ORDERS
    assert [trans_index(CAM_ORDERS, d, "toolkit") for d in range(5)] == inverse
    assert [trans_index(CAM_ORDERS, d, "poem") for d in range(5)] == CAM_ORDERS


def test_counts_order_and_frames(ho3d):
    root, conv, truth = ho3d
    assert len(build_dataset("ho3d", root, "train", cam_order_convention=conv)) == len(FRAMES)
    test = build_dataset("ho3d", root, "test", cam_order_convention=conv)
    assert len(test) == len(FRAMES)
    for ds in (build_dataset("ho3d", root, "train", cam_order_convention=conv), test):
        for i in range(len(ds)):
            s = ds.load_raw(i)
            seq, frame = s["key"].split("/")
            joints_world, cam_from_world, ks = truth[(seq, frame)]
            assert s["view_names"] == [f"{seq}{d}" for d in (2, 0, 1, 3, 4)]
            # camera 2 first; OpenGL flipped (z > 0 in front); thumb tip where MANO21 expects it
            want = transform(cam_from_world[2], joints_world)
            np.testing.assert_allclose(s["joints_ref"], want, atol=1e-5)
            assert (s["joints_ref"][:, 2] > 0).all()
            assert 0.07 < middle_mcp_bone(s["joints_ref"]) < 0.11
            # each view's own 2D labels (from its own annotation) = joints_ref through the calibration
            assert reprojection_px(s).max() < 1e-3
            np.testing.assert_allclose(s["joints_2d"][0], project(ks[2], want), atol=1e-3)
            assert s["images"][0].shape == (48, 64, 3)
            assert s["mano_pose_format"] == "axis_angle"
            # root rotation flipped into OpenCV axes: diag(1,-1,-1) @ R(0.3 about x)
            import cv2

            r = cv2.Rodrigues(s["mano_pose"][:3].astype(np.float64))[0]
            np.testing.assert_allclose(r, GL @ cv2.Rodrigues(np.array([0.3, 0.0, 0.0]))[0], atol=1e-5)


def test_wrong_convention_is_detectably_different(ho3d):
    root, conv, _ = ho3d
    other = "poem" if conv == "toolkit" else "toolkit"
    right = build_dataset("ho3d", root, "train", cam_order_convention=conv)
    wrong = build_dataset("ho3d", root, "train", cam_order_convention=other)
    a, b = right.load_raw(0, decode=False), wrong.load_raw(0, decode=False)
    assert not np.allclose(a["cam_from_ref"], b["cam_from_ref"], atol=1e-3)
    assert right.reprojection_error(0) < 1e-3 and wrong.reprojection_error(0) > 5.0


def test_malicious_meta_pickle_is_refused(tmp_path):
    root = tmp_path / "ho3d"
    write_ho3d(root, "toolkit")
    marker = tmp_path / "pwned"
    evil = root / "train" / "ABF12" / "meta" / "0001.pkl"
    evil.write_bytes(pickle.dumps({"camMat": np.eye(3), "x": EvilPickle(marker)}))
    ds = build_dataset("ho3d", root, "train")
    with pytest.raises(UnsafePickleError) as e:
        ds.load_raw(1, decode=False)
    assert str(evil) in str(e.value)
    assert not marker.exists()


def test_truncated_image_is_reported(tmp_path):
    root = tmp_path / "ho3d"
    write_ho3d(root, "toolkit")
    jpg = root / "train" / "ABF10" / "rgb" / "0000.jpg"
    jpg.write_bytes(jpg.read_bytes()[:-200])
    ds = build_dataset("ho3d", root, "train")
    with pytest.raises(DatasetError) as e:
        ds.load_raw(0)
    assert str(jpg) in str(e.value) and "truncated" in str(e.value)
