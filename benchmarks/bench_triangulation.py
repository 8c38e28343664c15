"""Benchmark: triangulating 10,000 hands × 21 joints seen by 8 cameras (target < 1 s on 2 CPU cores).

Run: ``.venv/bin/python benchmarks/bench_triangulation.py [--hands 10000] [--views 8] [--threads 2]``.
Prints the median wall time of several runs for the linear DLT on undistorted pixels
(``geometry.triangulation.triangulate``), the full rig path with distortion (``CameraRig.triangulate``:
undistort + DLT), and, for information, RANSAC and LM refinement; plus the error to the true points.

OpenMP's default wait policy lets idle threads spin; on a machine shared with other jobs a spinning
thread takes the CPU its partner needs (CPU time doubles, wall time more), so this script sets
``OMP_WAIT_POLICY=PASSIVE`` unless it is already set. Run with ``OMP_WAIT_POLICY=ACTIVE`` to compare.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import argparse  # noqa: E402
import statistics
import time

import numpy as np
import torch

from handmvnet.geometry import Camera, CameraRig
from handmvnet.geometry.projection import undistort_points
from handmvnet.geometry.triangulation import triangulate


def ring_rig(views: int, rng: np.random.Generator) -> CameraRig:
    cams = []
    for v in range(views):
        a = 2 * np.pi * v / views
        centre = np.array([0.6 * np.cos(a), rng.uniform(-0.2, 0.2), 0.6 * np.sin(a)])
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        rot = np.stack([x, np.cross(z, x), z])
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot, -rot @ centre
        dist = (rng.uniform(-0.2, 0.2), rng.uniform(-0.05, 0.05), 1e-3, -1e-3, 0.01)
        cams.append(Camera(f"cam{v}", 1280, 720, 900.0, 900.0, 640.0, 360.0, dist, m))
    return CameraRig(cams)


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """Median wall time and median process CPU time (s) over ``repeats`` calls, and the last result.

    The CPU time (all of this process's threads together) is printed too because other jobs may share
    the machine: wall time then grows with the load while this process's own CPU time grows less.
    """
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return statistics.median(walls), statistics.median(cpus), out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hands", type=int, default=10_000)
    p.add_argument("--views", type=int, default=8)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--noise", type=float, default=1.0, help="pixel noise (std)")
    p.add_argument("--no-extras", action="store_true", help="skip the RANSAC and refinement timings")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    rig = ring_rig(args.views, rng)
    joints = torch.from_numpy(rng.uniform(-0.08, 0.08, (args.hands, 21, 3)))  # (B, 21, 3) world metres
    uv = rig.project(joints)  # (V, B, 21, 2) distorted pixels
    uv = uv + args.noise * torch.randn(uv.shape, dtype=uv.dtype, generator=torch.Generator().manual_seed(0))
    n_points = args.hands * 21
    print(f"{args.hands} hands x 21 joints x {args.views} views = {n_points * args.views:,} observations, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads, noise {args.noise} px, "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")

    K, dist = rig.intrinsics(), rig.distortion()
    und = undistort_points(uv.movedim(0, 1), K, dist)  # (B, V, 21, 2)
    proj = rig.projection_matrices()

    def row(label: str, fn, repeats: int, note: str = "") -> None:
        wall, cpu, x = timed(fn, repeats)
        err = (x.double() - joints).norm(dim=-1) * 1000
        print(f"{label:<44} wall {wall:7.3f} s  cpu {cpu:7.3f} s  mean error {err.mean():.3f} mm{note}")

    row("DLT on undistorted points (triangulate)", lambda: triangulate(und, proj), args.repeats)
    row("DLT with distortion (CameraRig.triangulate)", lambda: rig.triangulate(uv), args.repeats,
        "   <- target < 1 s")
    uv32 = uv.float()
    row("  same, float32 input", lambda: rig.triangulate(uv32), args.repeats)
    if args.no_extras:
        return
    reps = max(1, args.repeats // 2)
    pairs = args.views * (args.views - 1) // 2
    row(f"RANSAC ({pairs} view pairs) + DLT", lambda: rig.triangulate(uv, method="ransac"), reps)
    row("DLT + LM refinement (5 steps)", lambda: rig.triangulate(uv, refine=True), reps)
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
