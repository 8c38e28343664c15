"""DexYCB-MV adapter on a fixture tree in the official release layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from _datafix import (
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
from handmvnet.data.dexycb import MASTER_SERIAL, SERIALS, SUBJECTS, s0_split_of
from handmvnet.errors import DatasetError

NUM_FRAMES = 2
SEQS_PER_SUBJECT = 5


def write_dexycb(root: Path, seed: int = 0) -> dict:
    """Subjects 01 (val for seq 4) and 03 (test for seq 4), 5 sequences each, 2 frames, 8 cameras.

    Returns the ground truth: {(subject, seq_name, frame): (joints_master (21, 3), no-hand serials)}.
    """
    rng = np.random.default_rng(seed)
    cam_from_world = ring_cameras(8, radius=0.7, seed=seed)
    mi = SERIALS.index(MASTER_SERIAL)
    master_from_world = cam_from_world[mi]
    cam_from_master = cam_from_world @ inv(master_from_world)
    cam_from_master[mi] = np.eye(4)
    ks = {s: intrinsics(jitter=20, seed=i) for i, s in enumerate(SERIALS)}
    calib = root / "calibration"
    for s, k in ks.items():
        p = calib / "intrinsics" / f"{s}_640x480.yml"
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(yaml.safe_dump({"color": {"fx": float(k[0, 0]), "fy": float(k[1, 1]),
                                               "ppx": float(k[0, 2]), "ppy": float(k[1, 2])},
                                     "depth": {"fx": 1.0, "fy": 1.0, "ppx": 0.0, "ppy": 0.0}}))
    extr = {s: inv(cam_from_master[i])[:3].reshape(-1).tolist() for i, s in enumerate(SERIALS)}
    extr["apriltag"] = np.eye(4)[:3].reshape(-1).tolist()
    (calib / "extrinsics_20200702_151821").mkdir(parents=True)
    (calib / "extrinsics_20200702_151821" / "extrinsics.yml").write_text(
        yaml.safe_dump({"extrinsics": extr, "master": MASTER_SERIAL}))
    (calib / "mano_20200709-subject-01_right").mkdir(parents=True)
    (calib / "mano_20200709-subject-01_right" / "mano.yml").write_text(
        yaml.safe_dump({"betas": np.linspace(-1, 1, 10).tolist()}))
    truth = {}
    serial_order = list(SERIALS)
    rng.shuffle(serial_order)  # meta.yml order is not the sorted order
    for subj in (SUBJECTS[0], SUBJECTS[2]):
        for q in range(SEQS_PER_SUBJECT):
            seq = root / subj / f"20200709_1{q:05d}"
            seq.mkdir(parents=True)
            side = "left" if q == 1 else "right"
            (seq / "meta.yml").write_text(yaml.safe_dump({
                "serials": serial_order, "num_frames": NUM_FRAMES, "extrinsics": "20200702_151821",
                "ycb_ids": [1], "ycb_grasp_ind": 0, "mano_sides": [side],
                "mano_calib": ["20200709-subject-01_right"]}))
            for f in range(NUM_FRAMES):
                joints = transform(master_from_world, posed_hand(rng))  # master frame
                no_hand = set()
                if q == 0 and f == 0:
                    no_hand = {serial_order[0]} - {MASTER_SERIAL} or {serial_order[1]}
                if q == 2 and f == 1:
                    no_hand = {MASTER_SERIAL}
                if q == 3 and f == 0:
                    no_hand = set(SERIALS)  # no view left: not a sample
                truth[(subj, seq.name, f)] = (joints, no_hand)
                pose_m = rng.normal(size=(1, 51)).astype(np.float32)
                for s in SERIALS:
                    i = SERIALS.index(s)
                    jc = transform(cam_from_master[i], joints)
                    j2d = project(ks[s], jc)
                    if s in no_hand:
                        jc, j2d = -np.ones_like(jc), -np.ones_like(j2d)
                    d = seq / s
                    d.mkdir(exist_ok=True)
                    np.savez(d / f"labels_{f:06d}.npz", seg=np.zeros((48, 64), np.uint8),
                             pose_y=np.zeros((1, 3, 4), np.float32), pose_m=pose_m,
                             joint_3d=jc[None].astype(np.float32), joint_2d=j2d[None].astype(np.float32))
                    write_jpeg(d / f"color_{f:06d}.jpg", image(64, 48, seed=i))
    return {"truth": truth, "cam_from_master": cam_from_master, "serial_order": serial_order}


@pytest.fixture(scope="module")
def dex(tmp_path_factory):
    root = tmp_path_factory.mktemp("dexycb")
    return root, write_dexycb(root)


def test_s0_rule():
    assert s0_split_of(0, 3) == "train" and s0_split_of(9, 0) == "train"
    assert s0_split_of(0, 4) == "val" and s0_split_of(1, 99) == "val"
    assert s0_split_of(2, 4) == "test" and s0_split_of(9, 9) == "test"


def test_split_counts_and_dropping(dex):
    root, info = dex
    truth = info["truth"]
    counts = {s: len(build_dataset("dexycb", root, s)) for s in ("train", "val", "test")}
    # train: seqs 0, 2, 3 of each subject (seq 1 is left-handed) x 2 frames, minus seq 3 frame 0 (no hand)
    assert counts == {"train": 2 * (3 * 2 - 1), "val": 2, "test": 2}
    ds = build_dataset("dexycb", root, "train")
    for i in range(len(ds)):
        s = ds.load_raw(i, decode=False)
        subj, seq, frame = s["key"].split("/")
        joints_master, no_hand = truth[(subj, seq, int(frame))]
        assert set(s["view_names"]) == set(SERIALS) - no_hand
        if MASTER_SERIAL in s["view_names"]:
            assert s["view_names"][0] == MASTER_SERIAL
        else:
            assert s["view_names"][0] == [x for x in info["serial_order"] if x not in no_hand][0]
        assert "1" not in seq[-1:] or int(seq[-1]) != 1  # no left-hand sequence
        # frames: joints_ref = the reference camera's view of the master-frame joints
        ref = SERIALS.index(s["view_names"][0])
        want = transform(info["cam_from_master"][ref], joints_master)
        np.testing.assert_allclose(s["joints_ref"], want, atol=1e-5)
        assert 0.07 < middle_mcp_bone(s["joints_ref"]) < 0.11
        assert np.abs(reprojection_px(s)).max() < 1e-3
        np.testing.assert_allclose(s["cam_from_ref"][0], np.eye(4), atol=1e-6)
        assert s["mano_pose"].shape == (48,) and s["mano_betas"].shape == (10,)
        assert "vertices_ref" not in s


def test_images_and_transform(dex):
    from handmvnet.data import MultiViewTransform

    root, _ = dex
    ds = build_dataset("dexycb", root, "val", transform=MultiViewTransform(size=64, heatmap_size=16))
    out = ds[0]
    v = out["images"].shape[0]
    assert out["images"].shape == (v, 3, 64, 64) and out["heatmaps"].shape == (v, 21, 16, 16)


def test_missing_label_names_file(dex, tmp_path):
    import shutil

    root, _ = dex
    copy = tmp_path / "dex"
    shutil.copytree(root, copy)
    victim = sorted((copy / SUBJECTS[0]).iterdir())[0] / SERIALS[0] / "labels_000001.npz"
    victim.write_bytes(b"not a zip")
    with pytest.raises(DatasetError) as e:
        build_dataset("dexycb", copy, "train")
    assert str(victim) in str(e.value)


def test_vertices_with_mano_files(dex, tmp_path):
    """With (MANO-shaped, synthetic) model files, vertices_ref = MANO(pose_m, betas) + translation."""
    import pickle

    import torch

    from handmvnet.handmodel import load_hand_model
    from handmvnet.handmodel.synthetic import synthetic_mano_arrays

    root, _ = dex
    mano = tmp_path / "mano"
    mano.mkdir()
    with open(mano / "MANO_RIGHT.pkl", "wb") as f:
        pickle.dump(synthetic_mano_arrays(), f)
    ds = build_dataset("dexycb", root, "val", mano_dir=mano)
    s = ds.load_raw(0, decode=False)
    assert s["vertices_ref"].shape == (778, 3)
    seq, frame = root / s["key"].rsplit("/", 1)[0], int(s["key"].rsplit("/", 1)[1])
    pose_m = np.load(seq / s["view_names"][0] / f"labels_{frame:06d}.npz")["pose_m"][0]
    model = load_hand_model("mano", mano_dir=mano)
    p = torch.as_tensor(pose_m)[None]
    rot = model.rotations_from_pca(p[:, 3:48], p[:, :3], flat_hand_mean=False)
    no_trans = model(rot, betas=torch.as_tensor(s["mano_betas"])[None]).vertices[0].detach().numpy()
    np.testing.assert_allclose(s["vertices_ref"], no_trans + pose_m[48:51], atol=1e-5)
    assert "vertices_ref" not in build_dataset("dexycb", root, "val").load_raw(0, decode=False)


def test_index_cache(dex, tmp_path):
    root, _ = dex
    cache = tmp_path / "cache"
    a = build_dataset("dexycb", root, "train", cache_dir=cache)
    files = sorted(cache.glob("dexycb-*.npy"))
    assert len(files) == 6  # 3 right-hand train sequences x 2 subjects
    b = build_dataset("dexycb", root, "train", cache_dir=cache)
    assert [x[:3] for x in a.index] == [x[:3] for x in b.index]
    np.testing.assert_array_equal(a.load_raw(3, decode=False)["joints_2d"],
                                  b.load_raw(3, decode=False)["joints_2d"])
    fresh = build_dataset("dexycb", root, "train").load_raw(3, decode=False)
    np.testing.assert_array_equal(b.load_raw(3, decode=False)["joints_2d"], fresh["joints_2d"])
    # the cache is really what a second build reads
    for f in files:
        arr = np.load(f)
        np.save(f, np.where(arr == -1, arr, arr + 1.0))
    c = build_dataset("dexycb", root, "train", cache_dir=cache)
    np.testing.assert_allclose(c.load_raw(3, decode=False)["joints_2d"],
                               a.load_raw(3, decode=False)["joints_2d"] + 1.0)


def test_view_subset_by_serial(dex):
    root, info = dex
    other = SERIALS[5]
    ds = build_dataset("dexycb", root, "val", views=[other, MASTER_SERIAL])
    full = build_dataset("dexycb", root, "val")
    s, f = ds.get_raw(0), full.load_raw(0)
    assert s["view_names"] == [other, MASTER_SERIAL]
    i = f["view_names"].index(other)
    np.testing.assert_array_equal(s["images"][0], f["images"][i])
    np.testing.assert_array_equal(s["joints_2d"][0], f["joints_2d"][i])
    subj, seq, frame = s["key"].split("/")
    want = transform(info["cam_from_master"][5], info["truth"][(subj, seq, int(frame))][0])
    np.testing.assert_allclose(s["joints_ref"], want, atol=1e-5)
    assert reprojection_px(s).max() < 1e-3
