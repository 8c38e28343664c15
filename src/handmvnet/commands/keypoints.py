"""``handmvnet keypoints``: detections of rendered samples, the detector error model, and keypoint fusion's
scores against triangulation."""

from __future__ import annotations

import argparse

NAME = "keypoints"
HELP = "detector error model and keypoint-fusion evaluation (detect, fit-errors, eval, bench)"
DESCRIPTION = (
    "Tools of the keypoint-fusion network (a HandMvNet fusion on detected 2D joints, trained on generated "
    "data by 'handmvnet train --config configs/keypoint_fusion.yaml').\n\n"
    "  detect      run a 2D detector on every view of a dataset split; writes detections.npz with the\n"
    "              split's labels (a detection cache: 'generator.detections' of a training config)\n"
    "  fit-errors  fit the detector error model (configs/keypoints/*.yaml) to a detector's detections of\n"
    "              rendered samples ('handmvnet synth' output)\n"
    "  eval        keypoint fusion vs MediaPipe-DLT / -RANSAC of the same detections (coverage, common\n"
    "              subset)\n"
    "  bench       frames per second of detector -> fusion -> mesh"
)


def _data(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--data", required=True, metavar="PATH", help="dataset root (e.g. 'handmvnet synth' output)"
    )
    p.add_argument("--format", default="native", help="dataset format (native)")
    p.add_argument("--split", default="test", help="split (test)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="the first N samples only")


def _detector(p: argparse.ArgumentParser) -> None:
    p.add_argument("--detector", default="mediapipe", help="2D detector (mediapipe)")
    p.add_argument(
        "--detector-model",
        default=None,
        metavar="FILE",
        help="the detector's model file (default: the one 'handmvnet detector setup' built)",
    )


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    d = sub.add_parser("detect", help="detector on every view of a split -> detections.npz")
    _data(d)
    _detector(d)
    d.add_argument("--out", required=True, metavar="FILE", help="detections file to write (.npz)")
    d.add_argument(
        "--detections",
        default=None,
        metavar="FILE",
        help="attach the labels to these detections of the split (e.g. 'baseline' output) instead of "
        "running the detector",
    )
    d.add_argument("--workers", type=int, default=1, metavar="N",
                   help="detector processes, each on a part of the samples (1); the same result, "
                   "faster on several cores (1.4x with 2 on a 2-core CPU)")
    f = sub.add_parser("fit-errors", help="fit the detector error model to detections of rendered samples")
    _data(f)
    _detector(f)
    f.add_argument(
        "--detections",
        default=None,
        metavar="FILE",
        help="detections.npz of this split (from 'keypoints detect' or 'baseline'); else run the detector",
    )
    f.add_argument("--out", required=True, metavar="YAML", help="error model to write")
    f.add_argument("--stats", default=None, metavar="JSON", help="also write the diagnostics here")
    e = sub.add_parser("eval", help="keypoint fusion vs triangulation of the same detections")
    _data(e)
    e.add_argument("--detections", required=True, metavar="FILE", help="detections.npz of this split")
    e.add_argument("--checkpoint", nargs="+", default=[], metavar="C", help="keypoint-fusion checkpoint(s)")
    e.add_argument("--views", default=None, metavar="LIST", help="view subset, e.g. 0,2,4,6 (first = view 0)")
    e.add_argument("--protocol", default="dexycb", help="AUC protocol (dexycb)")
    e.add_argument("--threshold", type=float, default=15.0, metavar="PX", help="RANSAC inlier threshold (15)")
    e.add_argument("--out", default=None, metavar="JSON", help="also write the scores here")
    b = sub.add_parser("bench", help="frames per second of detector -> fusion -> mesh")
    _data(b)
    _detector(b)
    b.add_argument("--checkpoint", required=True, metavar="C", help="keypoint-fusion checkpoint")
    b.add_argument(
        "--views",
        nargs="+",
        default=["0,1,2,3"],
        metavar="LIST",
        help="view subsets to time, e.g. 0,1,2,3 0,1,2,3,4,5,6,7",
    )
    b.add_argument("--frames", type=int, default=20, help="frames timed per subset (20)")
    b.add_argument("--no-mesh", action="store_true", help="leave the mesh out")


def _views(text: str | None, path: str):
    from ..errors import InputError

    if text is None:
        return None
    try:
        views = [int(v) for v in text.replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise InputError(f"--views must be comma-separated view indices, got {text!r}") from None
    if not views:
        raise InputError(f"--views names no view: {text!r}")
    return views


def _build_detector(args: argparse.Namespace):
    from ..errors import InputError

    try:
        from ..detectors import build_detector
    except ImportError:
        raise InputError(
            "running a detector needs handmvnet.detectors (the real-images feature); give "
            "--detections FILE instead"
        ) from None
    return build_detector(args.detector, model=args.detector_model)


def run(args: argparse.Namespace) -> int:
    import json

    from ..errors import InputError

    if getattr(args, "limit", None) is not None and args.limit < 1:
        raise InputError(f"--limit must be >= 1, got {args.limit}")
    if args.action == "detect":
        from ..keypoints.cache import save_detection_cache
        from ..keypoints.data import detect_split, load_detections, read_labels

        if args.workers < 1:
            raise InputError(f"--workers must be >= 1, got {args.workers}")
        if args.detections:
            labels = read_labels(args.data, args.format, args.split, limit=args.limit)
            d = load_detections(args.detections, labels)
        elif args.workers > 1:
            _build_detector(args).close()  # a missing extra or model: one line here, not in a worker
            labels, d = detect_split(args.detector, args.data, args.format, args.split, limit=args.limit,
                                     workers=args.workers, model=args.detector_model)
        else:
            with _build_detector(args) as det:
                labels, d = detect_split(det, args.data, args.format, args.split, limit=args.limit)
        save_detection_cache(args.out, labels, d)
        print(
            f"{len(labels)} samples, hand found in {100 * d.found.mean():.1f} % of the views; "
            f"wrote {args.out}"
        )
        return 0
    if args.action == "fit-errors":
        import yaml

        from ..config import to_dict
        from ..keypoints.data import detect_split, load_detections, read_labels
        from ..keypoints.fit import fit_error_model

        if args.detections:
            labels = read_labels(args.data, args.format, args.split, limit=args.limit)
            d = load_detections(args.detections, labels)
        else:
            with _build_detector(args) as det:
                labels, d = detect_split(det, args.data, args.format, args.split, limit=args.limit)
        model, stats = fit_error_model(
            labels, d, detector=args.detector, fitted_on=f"{args.data} ({args.split}, {len(labels)} samples)"
        )
        text = (
            "# Detector error model fitted by 'handmvnet keypoints fit-errors' "
            "(see handmvnet/keypoints/error_model.py for each number)\n"
        )
        from pathlib import Path

        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(
            text + yaml.safe_dump(to_dict(model), sort_keys=False, default_flow_style=None, width=120)
        )
        if args.stats:
            Path(args.stats).write_text(json.dumps(stats, indent=2) + "\n")
        print(
            f"{stats['found_views']}/{stats['views']} views found; median 2D error "
            f"{stats['median_error_px']:.1f} px; outliers {stats['outlier_rates']}; wrote {args.out}"
        )
        return 0
    if args.action == "eval":
        from ..keypoints.data import load_detections, read_labels
        from ..keypoints.evaluate import compare_methods
        from ..keypoints.fuse import load_keypoint_fusion

        views = _views(args.views, args.data)
        det = load_detections(args.detections)
        labels = read_labels(args.data, args.format, args.split, views=views, limit=args.limit)
        if views:
            if max(views) >= det.joints_2d.shape[1]:
                raise InputError(
                    f"--views {args.views}: it has {det.joints_2d.shape[1]} views", args.detections
                )
            det = det.subset(views)
        n = len(labels)
        if det.joints_2d.shape[1] != labels.num_views or det.keys[:n] != labels.keys:
            raise InputError("its samples or views are not those of this split", args.detections)
        det.keys, det.joints_2d, det.confidence = det.keys[:n], det.joints_2d[:n], det.confidence[:n]
        # one table per checkpoint, each with the triangulations and its own common subset
        results = (
            [compare_methods(labels, det, None, args.protocol, args.threshold)]
            if not args.checkpoint
            else [
                compare_methods(labels, det, load_keypoint_fusion(c), args.protocol, args.threshold)
                for c in args.checkpoint
            ]
        )
        print("\n\n".join(r["table"] for r in results))
        result = {
            "checkpoints": args.checkpoint,
            "results": [{k: v for k, v in r.items() if k != "table"} for r in results],
        }
        if args.out:
            from pathlib import Path

            Path(args.out).write_text(json.dumps(result, indent=2, default=float) + "\n")
        return 0
    # bench
    from ..handmodel import load_hand_model
    from ..keypoints.bench import benchmark_pipeline
    from ..keypoints.data import iter_samples
    from ..keypoints.fuse import load_keypoint_fusion

    model = load_keypoint_fusion(args.checkpoint)
    samples = list(iter_samples(args.data, args.format, args.split, limit=args.frames))
    hand = None if args.no_mesh else load_hand_model("open")
    with _build_detector(args) as det:
        for text in args.views:
            views = _views(text, args.data)
            r = benchmark_pipeline(det, samples, model, hand, views)
            print(
                f"{r['views']} views, {r['frames']} frames: detector {r['detect_ms_per_view']:.1f} ms/view, "
                f"fusion {r['fusion_ms']:.1f} ms, mesh {r['mesh_ms']:.1f} ms -> {r['fps']:.1f} frames/s"
            )
    return 0
