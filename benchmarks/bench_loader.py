"""Loader throughput: multi-view samples per second per worker (8 views of 640×480 JPEGs → 256² crops
with 32² heatmaps), on a DexYCB-layout fixture written to a temp dir.

    .venv/bin/python benchmarks/bench_loader.py [--samples 52] [--workers 0 1 2] [--augment]

Target: ≥ 25 samples/s per CPU core. If ``handmvnet.build_model`` exists, also times one forward +
backward training step of ``dexycb_handmvnet`` on the same batch, to compare (the loader must not be
the bottleneck: the loader's time per sample × batch / workers < the step time).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

from handmvnet.data import Augmentation, MultiViewTransform, build_dataset
from handmvnet.data.dexycb import MASTER_SERIAL, SERIALS, SUBJECTS


def _look_at(eye: np.ndarray) -> np.ndarray:
    z = -eye / np.linalg.norm(eye)
    x = np.cross([0.0, -1.0, 0.0], z)
    x /= np.linalg.norm(x)
    t = np.eye(4)
    t[:3, :3] = np.stack([x, np.cross(z, x), z])
    t[:3, 3] = -t[:3, :3] @ eye
    return t


def write_fixture(root: Path, samples: int, seed: int = 0) -> None:
    """DexYCB release layout: one subject, train sequences (index % 5 != 4), 8 cameras, 640×480 JPEGs."""
    rng = np.random.default_rng(seed)
    cams = np.stack([_look_at(0.7 * np.array([np.sin(a), 0.2 * np.cos(3 * a), -np.cos(a)]))
                     for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)])
    mi = SERIALS.index(MASTER_SERIAL)
    cam_from_master = cams @ np.linalg.inv(cams[mi])
    k = np.array([[615.0, 0, 320], [0, 615.0, 240], [0, 0, 1]])
    cal = root / "calibration"
    (cal / "intrinsics").mkdir(parents=True)
    for s in SERIALS:
        (cal / "intrinsics" / f"{s}_640x480.yml").write_text(
            yaml.safe_dump({"color": {"fx": 615.0, "fy": 615.0, "ppx": 320.0, "ppy": 240.0}}))
    (cal / "extrinsics_x").mkdir()
    (cal / "extrinsics_x" / "extrinsics.yml").write_text(yaml.safe_dump(
        {"extrinsics": {s: np.linalg.inv(cam_from_master[i])[:3].reshape(-1).tolist()
                        for i, s in enumerate(SERIALS)}, "master": MASTER_SERIAL}))
    (cal / "mano_m").mkdir()
    (cal / "mano_m" / "mano.yml").write_text(yaml.safe_dump({"betas": [0.0] * 10}))
    frames = 13
    n_seq = -(-samples // frames)
    base = (rng.integers(0, 255, (30, 40, 3))).astype(np.uint8)
    photo = cv2.resize(base, (640, 480), interpolation=cv2.INTER_CUBIC)
    q = 0
    made = 0
    while made < n_seq:
        seq = root / SUBJECTS[0] / f"20200709_1{q:05d}"
        q += 1
        seq.mkdir(parents=True)
        if (q - 1) % 5 == 4:  # an S0 val sequence: keep the layout honest, not benchmarked
            continue
        made += 1
        (seq / "meta.yml").write_text(yaml.safe_dump({"serials": list(SERIALS), "num_frames": frames,
                                                      "extrinsics": "x", "mano_sides": ["right"],
                                                      "mano_calib": ["m"]}))
        for f in range(frames):
            joints = rng.normal(0, 0.04, (21, 3))
            joints[9] = joints[0] + [0, 0.09, 0]
            joints_master = joints @ np.linalg.inv(cam_from_master[mi])[:3, :3].T
            for i, s in enumerate(SERIALS):
                jc = joints_master @ cam_from_master[i][:3, :3].T + cam_from_master[i][:3, 3]
                j2d = (jc[:, :2] / jc[:, 2:]) @ k[:2, :2].T + k[:2, 2]
                d = seq / s
                d.mkdir(exist_ok=True)
                np.savez(d / f"labels_{f:06d}.npz", joint_3d=jc[None].astype(np.float32),
                         joint_2d=j2d[None].astype(np.float32), pose_m=np.zeros((1, 51), np.float32))
                noise = rng.integers(-12, 12, photo.shape)
                img = np.clip(photo.astype(int) + noise, 0, 255).astype(np.uint8)
                cv2.imwrite(str(d / f"color_{f:06d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 90])


def _worker_init(_: int) -> None:
    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def time_loader(ds: torch.utils.data.Dataset, workers: int, batch: int, passes: int) -> float:
    """Samples per second of a DataLoader over ``ds`` (after one warm-up batch)."""
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, num_workers=workers, shuffle=True,
                                         worker_init_fn=_worker_init if workers else None,
                                         persistent_workers=workers > 0)
    it = iter(loader)
    next(it)
    n, t0 = 0, time.perf_counter()
    for _ in range(passes):
        for b in it:
            n += b["images"].shape[0]
        it = iter(loader)
    return n / (time.perf_counter() - t0)


def time_cpu(ds: torch.utils.data.Dataset, passes: int) -> tuple[float, float]:
    """(samples per CPU-second, samples per wall-second) of ``ds[i]`` in this process.

    CPU time is what one core spends per sample, independent of other load on the machine.
    """
    ds[0]
    n = 0
    c0, t0 = time.process_time(), time.perf_counter()
    for _ in range(passes):
        for i in range(len(ds)):
            ds[i]
            n += 1
    return n / (time.process_time() - c0), n / (time.perf_counter() - t0)


def time_train_step(batch: dict) -> float | None:
    try:
        import handmvnet

        model = handmvnet.build_model("dexycb_handmvnet")  # type: ignore[attr-defined]
    except Exception as e:  # optional: the network may not be there yet
        print(f"(no model step timing: {type(e).__name__}: {e})")
        return None
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        out = model(batch["images"], batch["boxes"], intrinsics=batch["intrinsics"])
        loss = out.joints.abs().mean() + out.heatmaps.float().pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    return float(np.median(times[1:]))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=52)
    p.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--batch", type=int, default=2)
    p.add_argument("--passes", type=int, default=1)
    p.add_argument("--augment", action="store_true", help="photometric + geometric augmentation on")
    args = p.parse_args()
    torch.set_num_threads(2)
    cv2.setNumThreads(1)
    aug = None
    if args.augment:
        aug = Augmentation.default_train()
        aug.scale, aug.shift, aug.rotation_deg = 0.1, 0.05, 20.0
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        write_fixture(root, args.samples)
        print(f"fixture: {time.perf_counter() - t0:.1f} s to write")
        t0 = time.perf_counter()
        ds = build_dataset("dexycb", root, "train", transform=MultiViewTransform(size=256, heatmap_size=32,
                                                                                  augment=aug))
        print(f"index: {len(ds)} samples of {len(ds.index[0][2])} views in {time.perf_counter() - t0:.2f} s")
        cpu_rate, wall_rate = time_cpu(ds, args.passes)
        print(f"one core: {cpu_rate:6.1f} samples per CPU-second ({1000 / cpu_rate:.1f} ms CPU per 8-view "
              f"sample; {wall_rate:.1f} samples/s wall under the current load)")
        results = {}
        for w in args.workers:
            rate = time_loader(ds, w, args.batch, args.passes)
            per = rate / max(w, 1)
            results[w] = rate
            print(f"workers={w}: {rate:6.1f} samples/s total, {per:6.1f} samples/s per worker "
                  f"({1000 / per:.1f} ms per 8-view sample)")
        batch = torch.utils.data.default_collate([ds[i] for i in range(args.batch)])
        step = time_train_step(batch)
        if step is not None:
            best = max(results.values())
            print(f"train step (batch {args.batch}, 8 views, CPU): {step * 1000:.0f} ms = "
                  f"{args.batch / step:.2f} samples/s; loader best {best:.1f} samples/s "
                  f"({best * step / args.batch:.0f}x the step's demand)")
    print(f"uptime load: {os.getloadavg()}")


if __name__ == "__main__":
    main()
