"""``handmvnet synth-meter --data DIR``: how realistic a rendered set looks to MediaPipe Hands."""

from __future__ import annotations

import argparse
import json

from ..synth.meter import SEARCHES
from .detector import add_detector_arguments

NAME = "synth-meter"
HELP = "measure a rendered set with MediaPipe Hands (detection rate, 2D error, MediaPipe-DLT error)"
DESCRIPTION = (
    "Run MediaPipe Hands (the mediapipe extra and 'handmvnet detector setup') on every view of a native "
    "dataset, typically one from 'handmvnet synth', and report how often it finds the hand in the views "
    "that contain the whole hand, its 2D error there (px: all joints, per view, per joint) and the "
    "MediaPipe-DLT error (mm) of the samples it triangulates. A detector nobody here trained is the "
    "judge: the closer the figures come to those on real photographs, the more a model trained on the "
    "renders can be expected to transfer. See docs/native_format.md for what is measured."
)
EPILOG = """examples:
  handmvnet synth --out data/look --rig dexycb --samples 64 --style realistic
  handmvnet synth-meter --data data/look
  handmvnet synth-meter --data data/look --max-samples 32 --json look.json"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, metavar="DIR", help="native dataset folder")
    p.add_argument("--max-samples", type=int, default=None, metavar="N", help="the first N samples (all)")
    p.add_argument("--side", choices=("right", "left"), default=None,
                   help="the hand to look for (default: the dataset's hand_side)")
    p.add_argument("--search", choices=SEARCHES, default="image",
                   help="where the detector looks: the whole image (default); only the labelled hand's "
                        "box (then the misses are about the hand's look, not its size in the frame); or "
                        "the whole image as MediaPipe's tracker sees a hand it holds (its crop from its "
                        "own landmarks of a first pass, not from the palm detector)")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the figures as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_detector_arguments(p)


def run(args: argparse.Namespace) -> int:
    from ..data.native import read_meta
    from ..detectors import build_detector
    from ..errors import InputError
    from ..skeleton import JOINT_NAMES
    from ..synth.meter import measure

    if args.max_samples is not None and args.max_samples < 1:
        raise InputError(f"--max-samples must be at least 1, got {args.max_samples}")
    read_meta(args.data)  # a one-line error for a folder that is not a native dataset
    with build_detector("mediapipe", model=args.detector_model, cache=args.cache_dir) as det:
        result = measure(args.data, det, args.max_samples, args.side, progress=not args.quiet,
                         search=args.search)
    print(result.table(str(args.data)))
    print("2D median per joint (px): " + ", ".join(f"{n} {e:.1f}" for n, e in zip(JOINT_NAMES,
                                                                                    result.per_joint_px)))
    print(result.notes())
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"data": str(args.data), "search": args.search, **result.to_dict()}, f, indent=1)
        print(f"wrote {args.json}")
    return 0
