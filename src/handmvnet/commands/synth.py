"""``handmvnet synth``: render a synthetic multi-view hand dataset in the native format."""

from __future__ import annotations

import argparse
import sys

from ._units import add_units_argument

NAME = "synth"
HELP = "render a synthetic multi-view hand dataset (native format)"
DESCRIPTION = (
    "Render posed hands (open template) in random scenes seen by a camera rig and write a native "
    "dataset (docs/native_format.md). Deterministic for a seed, parallel, resumable: re-running with the "
    "same arguments skips complete samples and finishes interrupted ones.\n\n"
    "With --rig FILE the hands go where that rig's cameras look: around the point closest to all their "
    "optical axes, offset by up to a spread derived from how much the cameras see there (or --target "
    "X,Y,Z in the rig's world frame and --spread R, metres). The run reports how many views see the "
    "whole hand and warns when most do not."
)
EPILOG = """examples:
  handmvnet synth --out data/synth --samples 1000 --rig dexycb --workers 2
  handmvnet synth --out data/random4 --samples 500 --rig random --views 4 --image-size 320x240
  handmvnet synth --out data/myrig --samples 500 --rig calib/rig.json
  handmvnet synth --out data/myrig --samples 500 --rig calib/rig.json --target 0,0.05,0.6 --spread 0.03
  handmvnet synth --out data/quick --samples 3000 --rig mvhand --image-size 320x240 --style classic"""


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH (e.g. 640x480), got {text!r}") from None
    if w < 8 or h < 8:
        raise argparse.ArgumentTypeError(f"image size must be at least 8x8, got {text!r}")
    return w, h


def _fractions(text: str) -> tuple[float, float, float]:
    try:
        parts = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}") from None
    if len(parts) != 3 or min(parts) < 0 or abs(sum(parts) - 1) > 1e-6:
        raise argparse.ArgumentTypeError(f"expected 3 non-negative fractions summing to 1, got {text!r}")
    return parts  # type: ignore[return-value]


def _point(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres (e.g. 0,0,0.6), got {text!r}") from None
    return x, y, z


def _spread(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a distance in metres, got {text!r}") from None
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"the spread must be in [0, 1] m, got {text!r}")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", required=True, help="output dataset folder (created; resumed when it exists)")
    p.add_argument("--samples", type=int, default=None,
                   help="number of samples (default: the number of poses given with --poses)")
    p.add_argument("--rig", default="dexycb",
                   help="dexycb | ho3d | mvhand | random | a rig file (.json/.yaml/.toml) (default dexycb)")
    add_units_argument(p, prefix="with --rig FILE: ")
    p.add_argument("--views", type=int, default=4, help="cameras of a random rig (default 4)")
    p.add_argument("--target", type=_point, default=None, metavar="X,Y,Z",
                   help="centre of the hands, metres in the rig's world frame (default: where the cameras "
                        "look for a rig file, 0,0,0.15 for the presets)")
    p.add_argument("--spread", type=_spread, default=None, metavar="R",
                   help="hands are offset from the target by up to R metres per axis (default: derived "
                        "from the rig; 0.04 for presets and random rigs)")
    p.add_argument("--poses", default=None, help=".npz with 'joints' (N, 21, 3) metres, rendered through IK")
    p.add_argument("--seed", type=int, default=0, help="sample i is a function of (seed, i) only")
    p.add_argument("--workers", type=int, default=1, help="parallel rendering processes (default 1)")
    p.add_argument("--image-size", type=_size, default=None, metavar="WxH",
                   help="image size; the rig's intrinsics are rescaled (default: the rig's size)")
    p.add_argument("--split-fractions", type=_fractions, default=(0.8, 0.1, 0.1), metavar="TRAIN,VAL,TEST")
    p.add_argument("--format", choices=("jpg", "png"), default="jpg", help="image format (default jpg)")
    p.add_argument("--backgrounds", default=None, help="folder of background images (else procedural)")
    p.add_argument("--side", choices=("right", "left"), default="right", help="hand side (default right)")
    p.add_argument("--occluders", type=float, default=0.5, metavar="P",
                   help="realistic style: probability that the hand grasps an object (and, on a table, "
                        "half as often an object stands near it); classic: of floating shapes near the "
                        "hand (default 0.5; 0: free hands)")
    p.add_argument("--sleeves", type=float, default=0.0, metavar="P",
                   help="realistic style: probability that the forearm is in a sleeve, its cuff 3-12 cm "
                        "behind the wrist, in a fabric colour (default 0: bare forearms; see "
                        "docs/native_format.md for what it changes)")
    p.add_argument("--wide-poses", type=float, default=0.0, metavar="P",
                   help="realistic style: share of the free (not grasping) hands posed by the classic "
                        "style's wider sampler instead of the prior's gestures, for more varied training "
                        "sets (default 0; see docs/native_format.md for what it changes)")
    p.add_argument("--no-vertices", action="store_true", help="do not store mesh vertices")
    p.add_argument("--no-masks", action="store_true", help="do not store hand masks")
    p.add_argument("--depth", action="store_true", help="also store depth maps (16-bit PNG, millimetres)")
    p.add_argument("--sequence", type=int, default=0, metavar="N",
                   help="render motion sequences of N frames (--samples counts frames; sample s*N+k is "
                        "frame k of sequence s; sequences.json lists the frame order) (default 0: "
                        "independent samples)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate of --sequence (default 30)")
    p.add_argument("--style", choices=("classic", "realistic"), default="realistic",
                   help="realistic: forearm, creases and nails, shadows, ambient occlusion, grasped "
                        "objects, photographs and rooms behind the hand, the anatomical pose prior; "
                        "classic: the renders of earlier versions (their default), unchanged for a seed, "
                        "about a third faster (default realistic)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from ..data.check import coverage
    from ..errors import InputError
    from ..synth.generate import SynthConfig, generate_dataset, load_poses

    samples = args.samples
    if samples is None:
        if args.poses is None:
            raise InputError("give --samples N (or --poses FILE to render each given pose once)")
        samples = len(load_poses(args.poses))
    if args.workers < 1:
        raise InputError(f"--workers must be at least 1, got {args.workers}")
    if args.views < 1:
        raise InputError(f"--views must be at least 1, got {args.views}")
    for flag in ("occluders", "sleeves", "wide_poses"):
        value = getattr(args, flag)
        if not 0 <= value <= 1:
            raise InputError(f"--{flag.replace('_', '-')} must be a probability in [0, 1], got {value}")
    for flag, why in (("sleeves", "the classic hand has no forearm"),
                      ("wide_poses", "the classic style always uses that sampler")):
        if getattr(args, flag) > 0 and args.style != "realistic":
            raise InputError(f"--{flag.replace('_', '-')} needs --style realistic ({why})")
    rig = args.rig
    if args.units is not None:
        from pathlib import Path

        if not Path(rig).is_file():
            raise InputError(f"--units applies to a rig file, and '{rig}' is not one")
    config = SynthConfig(rig=rig, rig_units=args.units, num_views=args.views, image_size=args.image_size,
                         seed=args.seed,
                         image_format=args.format, poses=args.poses, backgrounds=args.backgrounds,
                         side=args.side, occluder_probability=args.occluders,
                         store_vertices=not args.no_vertices, store_masks=not args.no_masks,
                         store_depth=args.depth, target=args.target, spread=args.spread,
                         sequence_frames=args.sequence, fps=args.fps, style=args.style,
                         sleeve_probability=args.sleeves, wide_poses=args.wide_poses)
    result = generate_dataset(config, args.out, samples, workers=args.workers,
                              split_fractions=args.split_fractions, progress=not args.quiet)
    print(f"{result['root']}: {result['generated']} sample(s) rendered, {result['skipped']} already there")
    if result["hand_views"]:
        line, most_miss = coverage(result["hand_views"], result["views"])
        print(f"{line} (of the samples rendered now)")
        if most_miss:
            print("warning: most views do not see the whole hand: the rig's cameras may not share a view of "
                  "the hands; give --target X,Y,Z (and --spread R) in the rig's world frame", file=sys.stderr)
    return 0
