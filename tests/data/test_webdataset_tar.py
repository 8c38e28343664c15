"""Packed webdataset tars (HO3D_mv_*.tar / DexYCB_mv_*.tar): layout, frames, safety."""

from __future__ import annotations

import io
import pickle
import tarfile
from pathlib import Path

import numpy as np
import pytest
from _datafix import (
    EvilPickle,
    image,
    intrinsics,
    inv,
    jpeg_bytes,
    middle_mcp_bone,
    posed_hand,
    project,
    reprojection_px,
    ring_cameras,
    transform,
)

from handmvnet.data import build_dataset
from handmvnet.errors import DatasetError, UnsafePickleError


def label_for(joints_world: np.ndarray, world_from_cam: np.ndarray, ks: list, sid: int) -> dict:
    v = len(ks)
    jc = [transform(inv(world_from_cam[i]), joints_world) for i in range(v)]
    j2d = [project(ks[i], jc[i]) for i in range(v)]
    centre = [(p.min(0) + p.max(0)) / 2 for p in j2d]
    scale = [2 * (p.max(0) - p.min(0)).max() for p in j2d]
    return {
        "sample_idx": [sid] * v, "idx": list(range(v)), "cam_serial": [f"cam{i}" for i in range(v)],
        "cam_extr": [world_from_cam[i].astype(np.float32) for i in range(v)],
        "cam_intr": [k.astype(np.float32) for k in ks],
        "bbox_center": [c.astype(np.float32) for c in centre], "bbox_scale": [np.float32(s) for s in scale],
        "joints_2d": [p.astype(np.float32) for p in j2d], "joints_3d": [p.astype(np.float32) for p in jc],
        "verts_3d": [np.repeat(p[:1], 778, 0).astype(np.float32) for p in jc],
        "joints_vis": [np.ones(21, np.float32)] * v,
        "mano_pose": [np.zeros(48, np.float32)] * v, "mano_shape": [np.zeros(10, np.float32)] * v,
        "image_path": [f"x/{i}.jpg" for i in range(v)], "raw_size": [[640, 480]] * v,
    }


def add_member(tar: tarfile.TarFile, name: str, data: bytes) -> None:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    tar.addfile(info, io.BytesIO(data))


def write_shards(root: Path, prefix: str = "HO3D_mv", split: str = "train", shards: int = 2, per: int = 3,
                 v: int = 5, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    # a non-trivial world: the reference camera is not the world origin
    world_from_ring = np.array([[0, -1, 0, 0.3], [1, 0, 0, -0.2], [0, 0, 1, 1.0], [0, 0, 0, 1.0]])
    world_from_cam = world_from_ring @ inv(ring_cameras(v, radius=0.6, seed=seed))
    ks = [intrinsics(jitter=10, seed=i) for i in range(v)]
    truth = {}
    root.mkdir(parents=True, exist_ok=True)
    n = 0
    for s in range(shards):
        with tarfile.open(root / f"{prefix}_{split}-{s:06d}.tar", "w") as tar:
            for _ in range(per):
                key = f"{n:08d}"
                joints_world = posed_hand(rng, centre=world_from_ring[:3, 3])  # the ring's centre
                lab = label_for(joints_world, world_from_cam, ks, n)
                truth[key] = (joints_world, world_from_cam)
                for i in range(v):
                    add_member(tar, f"{key}.image_{i}.jpg", jpeg_bytes(image(64, 48, seed=i)))
                add_member(tar, f"{key}.label.pyd", pickle.dumps(lab))
                n += 1
    return truth


@pytest.fixture(scope="module")
def shards(tmp_path_factory):
    root = tmp_path_factory.mktemp("tars")
    return root, write_shards(root)


def test_index_and_frames(shards):
    root, truth = shards
    ds = build_dataset("ho3d-tar", root, "train")
    assert len(ds) == 6 and len(ds.shards) == 2
    assert len(build_dataset("ho3d-tar", root, "test")) == 0
    for i in (0, 4):
        s = ds.load_raw(i)
        joints_world, world_from_cam = truth[s["key"]]
        want = transform(inv(world_from_cam[0]), joints_world)
        np.testing.assert_allclose(s["joints_ref"], want, atol=1e-5)
        assert 0.07 < middle_mcp_bone(s["joints_ref"]) < 0.11
        assert reprojection_px(s).max() < 1e-3
        np.testing.assert_allclose(s["cam_from_ref"][0], np.eye(4), atol=1e-6)
        assert len(s["images"]) == 5 and s["images"][0].shape == (48, 64, 3)
        assert s["vertices_ref"].shape == (778, 3) and s["boxes"].shape == (5, 4)
        side = s["boxes"][:, 2] - s["boxes"][:, 0]
        extent = (s["joints_2d"].max(1) - s["joints_2d"].min(1)).max(-1)
        np.testing.assert_allclose(side, 2 * extent, rtol=1e-4)


def test_dataloader_workers(shards):
    import torch

    from handmvnet.data import MultiViewTransform

    root, _ = shards
    ds = build_dataset("ho3d-tar", root, "train", transform=MultiViewTransform(size=32, heatmap_size=8))
    loader = torch.utils.data.DataLoader(ds, batch_size=3, num_workers=2)
    keys = [k for b in loader for k in b["key"]]
    assert sorted(keys) == sorted(ds.keys)


def test_malicious_label_is_refused(tmp_path):
    root = tmp_path / "tars"
    write_shards(root, shards=1, per=1)
    marker = tmp_path / "pwned"
    with tarfile.open(root / "HO3D_mv_train-000001.tar", "w") as tar:
        for i in range(5):
            add_member(tar, f"evil.image_{i}.jpg", jpeg_bytes(image(64, 48)))
        add_member(tar, "evil.label.pyd", pickle.dumps({"cam_extr": [EvilPickle(marker)]}))
    ds = build_dataset("ho3d-tar", root, "train")
    with pytest.raises(UnsafePickleError) as e:
        ds.load_raw(ds.keys.index("evil"))
    assert "HO3D_mv_train-000001.tar" in str(e.value) and "evil.label.pyd" in str(e.value)
    assert not marker.exists()


def test_truncated_and_corrupt(tmp_path):
    root = tmp_path / "tars"
    write_shards(root, prefix="DexYCB_mv", split="test", shards=1, per=2)
    shard = root / "DexYCB_mv_test-000000.tar"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError) as e:
        build_dataset("dexycb-tar", root, "test")
    assert str(shard) in str(e.value)
    shard.write_bytes(b"\0garbage" * 10)
    with pytest.raises(DatasetError):
        build_dataset("dexycb-tar", root, "test")
