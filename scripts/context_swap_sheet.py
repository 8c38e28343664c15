"""Training crops of a native dataset as the context swap shows them, one row per setting, into a PNG.

Usage: python scripts/context_swap_sheet.py DATA OUT.png [--samples 0,1,2,3,5,8,13,21] [--views 0,2]

Rows: the crops as rendered; ``context_swap`` with the realistic bank (every view swapped); with the
random bank; ``occluders`` only. The crops are the quick start's 64 px ones (``InputSpec(64, 16)``),
drawn for epoch 1 of seed 0, and shown at 96 px. docs/context_swap_crops.png is
``python scripts/context_swap_sheet.py data/synth_quickstart docs/context_swap_crops.png`` on the
realistic quick-start renders (``handmvnet synth --style realistic --seed 0``, the quick start's command).
"""

from __future__ import annotations

import argparse

import cv2
import numpy as np

from handmvnet.codec import InputSpec, denormalize_crop
from handmvnet.training.config import ContextSwap, DataConfig
from handmvnet.training.context import ContextSwapper
from handmvnet.training.datamodule import SeededSplit, build_split, build_transform

ROWS = (ContextSwap(0.0), ContextSwap(1.0), ContextSwap(1.0, backgrounds="random"),
        ContextSwap(0.0, occluders=1.0))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data")
    p.add_argument("out")
    p.add_argument("--samples", default="0,1,2,3,5,8,13,21")
    p.add_argument("--views", default="0,2")
    args = p.parse_args()
    samples = [int(x) for x in args.samples.split(",")]
    views = [int(x) for x in args.views.split(",")]
    spec = InputSpec(64, 16)
    rows = []
    for cs in ROWS:
        cfg = DataConfig(root=args.data, augment=False, context_swap=cs)
        raw = build_split(cfg, "train", masks=cs.prob > 0)
        context = ContextSwapper(cs, spec.normalization, 0) if cs.prob or cs.occluders else None
        split = SeededSplit(raw, build_transform(cfg, True, spec), 0, context=context)
        tiles = []
        for i in samples:
            x = split[(i, 1)]
            tiles += [cv2.resize(denormalize_crop(x["images"][v], spec.normalization), (96, 96),
                                 interpolation=cv2.INTER_NEAREST) for v in views]
        rows.append(np.pad(np.concatenate(tiles, 1), ((0, 4), (0, 0), (0, 0)), constant_values=255))
    sheet = np.concatenate(rows, 0)[:-4]
    cv2.imwrite(args.out, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")


if __name__ == "__main__":
    main()
