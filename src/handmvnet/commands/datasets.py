"""``handmvnet datasets check PATH --format F``: validate a dataset tree, count samples, draw samples."""

from __future__ import annotations

import argparse
import sys

NAME = "datasets"
HELP = "check a dataset tree (counts per split, missing or corrupt files) and draw samples"
DESCRIPTION = (
    "Validate a dataset in its released layout: prints the sample count of each split and every "
    "missing, truncated or corrupt file with its path (exit status 1 if any). --show N --out F.png "
    "draws N samples with their 2D joints. See docs/datasets.md for the expected trees."
)
FORMATS = ("dexycb", "ho3d", "ho3d-tar", "dexycb-tar", "mvhand", "native")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    c = sub.add_parser("check", help="validate a dataset tree")
    c.add_argument("path", help="dataset root folder")
    c.add_argument("--format", required=True, choices=FORMATS, help="dataset layout")
    c.add_argument("--split", default=None, help="check only this split")
    c.add_argument("--decode", action="store_true", help="fully decode every image (slow)")
    c.add_argument("--show", type=int, default=0, metavar="N", help="draw N samples into --out")
    c.add_argument("--out", default=None, help="PNG written by --show")
    c.add_argument("--mano-dir", default=None, help="dexycb: MANO model folder (for vertices)")
    c.add_argument("--cache-dir", default=None, help="dexycb: keep the label index here between runs")
    c.add_argument("--cam-order-convention", default="toolkit", choices=("toolkit", "poem"),
                   help="ho3d: how cam_orders.txt maps cameras to trans files")
    c.add_argument("--seed", type=int, default=0, help="mvhand: split seed")


def _adapter_kwargs(args: argparse.Namespace) -> dict:
    if args.format == "dexycb":
        return {k: v for k, v in (("mano_dir", args.mano_dir), ("cache_dir", args.cache_dir)) if v}
    if args.format == "ho3d":
        return {"cam_order_convention": args.cam_order_convention}
    if args.format == "mvhand":
        return {"seed": args.seed}
    return {}


def run(args: argparse.Namespace) -> int:
    from ..data.check import check_dataset, show_samples
    from ..errors import InputError

    if args.show and not args.out:
        raise InputError("--show needs --out FILE.png")
    kwargs = _adapter_kwargs(args)
    report = check_dataset(args.path, args.format, [args.split] if args.split else None,
                           decode=args.decode, **kwargs)
    for line in report.lines():
        print(line)
    if args.show:
        try:
            out = show_samples(args.path, args.format, args.out, args.show, args.split, **kwargs)
            print(f"wrote {out}")
        except InputError as e:
            print(f"cannot draw samples: {e}", file=sys.stderr)
            return 1
    return 0 if report.ok else 1
