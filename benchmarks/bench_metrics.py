"""Time :func:`handmvnet.metrics.evaluate` on many random hands (target: 100,000 hands' joints < 2 s).

    .venv/bin/python benchmarks/bench_metrics.py [--hands 100000] [--mesh-hands 10000] [--repeats 3]

Prints the best of ``--repeats`` wall-clock times (after one warm-up call) of the whole evaluation:
input checks, absolute / root-relative / Procrustes errors, PCK curves and AUCs.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "2")

import numpy as np  # noqa: E402

from handmvnet import metrics  # noqa: E402


def _hands(rng: np.random.Generator, b: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    gt = rng.normal(scale=0.04, size=(b, k, 3)) + np.array([0.0, 0.0, 0.8])
    return gt + rng.normal(scale=0.008, size=gt.shape), gt


def _time(fn, repeats: int) -> float:
    fn()  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hands", type=int, default=100_000)
    p.add_argument("--mesh-hands", type=int, default=10_000)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    rng = np.random.default_rng(0)
    pj, gj = _hands(rng, args.hands, 21)
    for protocol in ("dexycb", "official"):
        dt = _time(lambda protocol=protocol: metrics.evaluate(pj, gj, protocol=protocol), args.repeats)
        print(f"joints   {args.hands:>7,} hands x 21 joints, {protocol:8s}: {dt:.3f} s "
              f"({1e6 * dt / args.hands:.2f} us/hand)")
    pj, gj = _hands(rng, args.mesh_hands, 21)
    pv, gv = _hands(rng, args.mesh_hands, 778)
    dt = _time(lambda: metrics.evaluate(pj, gj, pv, gv, protocol="official"), args.repeats)
    print(f"vertices {args.mesh_hands:>7,} hands x 21 joints + 778 vertices, official: {dt:.3f} s "
          f"({1e6 * dt / args.mesh_hands:.2f} us/hand)")


if __name__ == "__main__":
    main()
