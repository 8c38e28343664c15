"""Network speed on this CPU: the paper preset, 8 views, batch 1, 256² crops, 2 threads, fp32 and bf16.

Prints, per dtype, ms per 8-view sample, parameters, GFLOP per sample (a multiply-add = 2 FLOP) and the
achieved GFLOP/s as a fraction of a large matmul of the same dtype timed in the same run (targets:
≥ 0.6 fp32, ≥ 0.4 bf16). Usage: python benchmarks/bench_network.py [--preset paper] [--iters 10]
"""

from __future__ import annotations

import argparse
import os
import sys

os.environ.setdefault("OMP_NUM_THREADS", "2")

from handmvnet import cli  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="paper")
    p.add_argument("--views", default="8")
    p.add_argument("--iters", default="10")
    p.add_argument("--warmup", default="3")
    p.add_argument("--compile", action="store_true", help="also pass --compile (TorchInductor)")
    p.add_argument("--json-dir", default=None, help="write bench_<dtype>.json files here")
    a = p.parse_args()
    rc = 0
    for dtype in ("fp32", "bf16"):
        argv = [
            "bench",
            "--preset",
            a.preset,
            "--views",
            a.views,
            "--batch",
            "1",
            "--device",
            "cpu",
            "--dtype",
            dtype,
            "--threads",
            "2",
            "--iters",
            a.iters,
            "--warmup",
            a.warmup,
        ]
        if a.compile:
            argv.append("--compile")
        if a.json_dir:
            argv += ["--json", os.path.join(a.json_dir, f"bench_{dtype}.json")]
        rc = rc or cli.main(argv)
    return rc


if __name__ == "__main__":
    sys.exit(main())
