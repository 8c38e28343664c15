"""``handmvnet baseline``: triangulation baselines on a dataset split, in the table of ``handmvnet eval``.

Methods (rows), each giving absolute 3D joints in view 0's camera frame (metres):

* ``MediaPipe-DLT``: MediaPipe Hands' 2D joints in every view (full image, or inside the ground-truth
  crop box with ``--boxes gt``), confidence-weighted linear DLT with the sample's cameras (the paper's
  Table 1 baseline);
* ``MediaPipe-RANSAC``: the same detections, RANSAC over views, then Levenberg–Marquardt refinement with
  distortion (:mod:`handmvnet.detectors.multiview`);
* ``HandMvNet`` (with ``--checkpoint``): the network's root-relative joints placed on the DLT of its own
  2D joints (:func:`handmvnet.predictor.root_from_joints`, as ``eval`` and ``infer`` place it);
  ``DLT of HandMvNet's 2D``: the DLT of all its 2D joints (what ``handmvnet eval`` reports).

A detector misses views; a joint seen in fewer than two views cannot be triangulated, and a sample counts
as covered only when all 21 joints are. **Coverage** (covered / all samples) is a column, each method is
scored on the samples it covers, and every method again on the common subset that all of them cover.
Vertex columns: the open hand template fitted to each method's joints by inverse kinematics against the
dataset's own vertices (when it has them for that template), as ``handmvnet eval`` does.

Files written to ``--out DIR``: ``gt.npz`` (all samples), ``<method>.npz`` + ``<method>_gt.npz`` (the
covered samples; ``handmvnet metrics --pred DIR/<method>.npz --gt DIR/<method>_gt.npz`` reproduces the
row), ``detections.npz`` (per-view 2D, confidence, side; ``--detections`` reuses it), ``baseline.json``
and ``baseline.md``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .detector import add_detector_arguments

NAME = "baseline"
HELP = "MediaPipe-DLT / -RANSAC and DLT baselines on a dataset split (with coverage)"
DESCRIPTION = __doc__.split("\n\n", 1)[1].replace("``", "'")

TRIANGULATIONS = {"dlt": ("mediapipe_dlt", "MediaPipe-DLT", "dlt", False),
                  "ransac": ("mediapipe_ransac", "MediaPipe-RANSAC", "ransac", True)}


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, metavar="PATH", help="dataset root")
    p.add_argument("--format", default="native", help="dataset format (native, dexycb, ho3d, mvhand, ...)")
    p.add_argument("--split", default="test", help="split (test)")
    p.add_argument("--views", default=None, metavar="LIST",
                   help="view subset, e.g. 0,2,4 (first = reference)")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="the first N samples only")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="write prediction files, JSON and Markdown here")
    p.add_argument("--protocol", default=None, help="AUC protocol (default: the format's; native: dexycb)")
    p.add_argument("--no-vertices", action="store_true", help="skip the mesh columns")
    p.add_argument("--threshold", type=float, default=None, metavar="PX",
                   help="RANSAC inlier threshold in pixels (default 25)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _detector_options(p: argparse.ArgumentParser) -> None:
    add_detector_arguments(p)
    p.add_argument("--boxes", choices=["none", "gt"], default="none",
                   help="where the detector searches: none = the whole image (default); gt = inside the "
                        "ground-truth crop box (2 x the joints' extent)")
    p.add_argument("--side", choices=["auto", "right", "left"], default="auto",
                   help="hand side to select (auto: the dataset's, else right)")
    p.add_argument("--detections", default=None, metavar="FILE",
                   help="reuse a detections.npz of an earlier run instead of running the detector")


def _network_options(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument("--checkpoint", required=required, default=None, metavar="C",
                   help="a .ckpt from 'handmvnet train' or a .pt" + ("" if required else
                                                                      ": also the HandMvNet rows"))
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--device", default="auto", help="cpu, cuda or auto")


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="baseline", metavar="BASELINE", required=True)
    m = sub.add_parser("mediapipe-dlt", help="MediaPipe 2D in every view, triangulated",
                       description="MediaPipe-DLT / MediaPipe-RANSAC; see 'handmvnet baseline --help'.")
    _common(m)
    m.add_argument("--triangulation", default="dlt,ransac", metavar="LIST",
                   help="dlt, ransac or both (default dlt,ransac): DLT = weighted linear; RANSAC = over "
                        "views, then LM refinement with distortion")
    _detector_options(m)
    _network_options(m, required=False)
    d = sub.add_parser("dlt", help="a network's 2D triangulated, beside the network itself",
                       description="HandMvNet and the DLT of its 2D joints; --detector mediapipe adds the "
                                   "MediaPipe rows. See 'handmvnet baseline --help'.")
    _common(d)
    _network_options(d, required=True)
    d.add_argument("--detector", choices=["none", "mediapipe"], default="none",
                   help="also MediaPipe-DLT and MediaPipe-RANSAC rows")
    _detector_options(d)


# ------------------------------------------------------------------------------------------------ run
def run(args: argparse.Namespace) -> int:
    from ..errors import InputError

    if args.threshold is not None and not args.threshold > 0:
        raise InputError(f"--threshold must be positive, got {args.threshold}")
    if args.limit is not None and args.limit < 1:
        raise InputError(f"--limit must be >= 1, got {args.limit}")
    if args.baseline == "mediapipe-dlt":
        tri = _parse_triangulations(args.triangulation)
    else:
        tri = ["dlt", "ransac"] if args.detector == "mediapipe" else []
    result = run_baselines(args, tri)
    print(result["table"])
    for path in result["written"]:
        print(f"wrote {path}")
    return 0


def _parse_triangulations(text: str) -> list[str]:
    from ..errors import InputError

    items = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in items if t not in TRIANGULATIONS]
    if not items or bad:
        raise InputError(f"--triangulation must be dlt, ransac or dlt,ransac, got {text!r}")
    return list(dict.fromkeys(items))


def _views(text: str | None) -> list[int] | None:
    from ..errors import InputError

    if text is None:
        return None
    try:
        views = [int(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise InputError(f"--views must be comma-separated view indices, got {text!r}") from None
    if len(views) < 2:
        raise InputError(f"--views needs at least 2 views, got {text!r}")
    return views


def _dataset_side(data: str, format: str) -> str:
    if format == "native":
        from ..data.native import read_meta

        side = read_meta(data).get("hand_side", "right")
        return side if side in ("right", "left") else "right"
    return "right"


def run_baselines(args: argparse.Namespace, triangulations: list[str]) -> dict[str, Any]:
    """What ``handmvnet baseline`` does; returns {"table", "results", "written"}."""
    import json

    from ..data.registry import build_dataset
    from ..detectors.multiview import THRESHOLD_PX
    from ..errors import DatasetError, InputError
    from ..metrics import resolve_thresholds

    protocol = args.protocol or {"dexycb": "dexycb", "ho3d": "ho3d", "mvhand": "mvhand"}.get(args.format,
                                                                                          "dexycb")
    resolve_thresholds(protocol)
    if not Path(args.data).exists():
        raise DatasetError("dataset folder not found", args.data)
    views = _views(args.views)
    ds = build_dataset(args.format, args.data, args.split, views=views)
    n = len(ds) if args.limit is None else min(args.limit, len(ds))
    if n == 0:
        raise InputError(f"split '{args.split}' has no samples", args.data)
    threshold = THRESHOLD_PX if args.threshold is None else float(args.threshold)
    samples = _Samples(ds, n, progress=not args.quiet)
    methods: dict[str, dict[str, Any]] = {}  # name -> {"label", "joints" (N, J, 3) NaN rows}
    written: list[str] = []
    out = Path(args.out) if args.out else None

    if getattr(args, "checkpoint", None):
        net = network_outputs(args.checkpoint, args.data, args.format, args.split, views, n,
                              args.batch_size, args.device, progress=not args.quiet)
        if net["keys"] != samples.keys:
            raise DatasetError("the network's samples and the raw samples differ in order", args.data)
        _add_network_methods(methods, net, samples, threshold)
    if triangulations:
        side = _dataset_side(args.data, args.format) if args.side == "auto" else args.side
        det = _detections(args, samples, side)
        det["wanted"] = side
        if out is not None and not args.detections:
            written.append(_save(out / "detections.npz", det))
        for t in triangulations:
            key, label, method, refine = TRIANGULATIONS[t]
            methods[key] = {"label": label, **_triangulate_all(det, samples, method, refine, threshold)}
    if not methods:
        raise InputError("nothing to evaluate: give --checkpoint or a detector")

    hand_model = None
    gt_v = None
    if not args.no_vertices:
        from ..handmodel import load_hand_model

        hand_model = load_hand_model("open")
        gt_v = samples.vertices(int(hand_model.template_vertices.shape[0]))
        if gt_v is None:
            hand_model = None
    results, table = score_methods(methods, samples.joints, gt_v, hand_model, protocol,
                                   f"{args.format}:{Path(str(args.data)).name}", threshold)
    if out is not None:
        written += _write_predictions(out, methods, samples, gt_v)
        info = {"data": str(args.data), "format": args.format, "split": args.split, "views": views,
                "num_samples": n, "protocol": protocol, "threshold_px": threshold,
                "boxes": getattr(args, "boxes", None), "results": results}
        (out / "baseline.json").write_text(json.dumps(info, indent=2) + "\n")
        (out / "baseline.md").write_text(table + "\n")
        written += [str(out / "baseline.json"), str(out / "baseline.md")]
    return {"table": table, "results": results, "written": written}


class _Samples:
    """The raw samples of the split (labels and cameras kept; images read on demand, never stored)."""

    def __init__(self, ds, n: int, progress: bool):
        import numpy as np

        self.ds, self.n, self.progress = ds, n, progress
        self.keys: list[str] = []
        cams: dict[str, list] = {"K": [], "dist": [], "cam": [], "j2d": [], "vis": [], "sizes": []}
        joints, verts = [], []
        for i in range(n):
            s = ds.get_raw(i)
            self.keys.append(str(s["key"]))
            joints.append(np.asarray(s["joints_ref"], np.float64))
            verts.append(None if s.get("vertices_ref") is None else np.asarray(s["vertices_ref"], np.float64))
            cams["K"].append(np.asarray(s["intrinsics"], np.float64))
            cams["dist"].append(np.asarray(s["dist"], np.float64))
            cams["cam"].append(np.asarray(s["cam_from_ref"], np.float64))
            cams["j2d"].append(np.asarray(s["joints_2d"], np.float64))
            cams["vis"].append(np.asarray(s["joints_vis"], np.float64))
        self.joints = np.stack(joints)  # (N, J, 3) view-0 frame
        self._verts = verts
        self.K, self.dist, self.cam_from_ref = cams["K"], cams["dist"], cams["cam"]
        self.joints_2d, self.joints_vis = cams["j2d"], cams["vis"]

    def images(self, i: int) -> list:
        return self.ds.get_raw(i)["images"]

    def vertices(self, count: int):
        import numpy as np

        if any(v is None or v.shape != (count, 3) for v in self._verts):
            return None
        return np.stack(self._verts)


def _detections(args: argparse.Namespace, samples: _Samples, side: str) -> dict[str, Any]:
    """Per-sample, per-view MediaPipe detections (run now, or read from ``--detections``)."""
    import numpy as np
    from tqdm import tqdm

    from ..detectors import build_detector, detect_views, stack_joints_3d
    from ..errors import InputError

    if args.detections:
        from ..io import load_npz

        d = load_npz(args.detections, ["keys", "joints_2d", "confidence"],
                     ["side", "side_score", "joints_3d"])
        keys = [str(k) for k in d["keys"]]
        if keys[:samples.n] != samples.keys:
            raise InputError("its samples are not those of this split (keys differ)", args.detections)
        out = {"keys": samples.keys, "joints_2d": list(d["joints_2d"][:samples.n]),
               "confidence": list(d["confidence"][:samples.n]), "side": None, "side_score": None}
        if "side" in d and "side_score" in d:
            out["side"], out["side_score"] = list(d["side"][:samples.n]), list(d["side_score"][:samples.n])
        if "joints_3d" in d:
            out["joints_3d"] = list(d["joints_3d"][:samples.n])
        return out
    from ..codec import InputConfig, InputSpec

    gt_boxes = InputSpec.of(InputConfig(), 256, 32).boxes  # the paper's box rule: 2 × the joints' extent
    pts, conf, sides, scores, boxes, world = [], [], [], [], [], []
    with build_detector("mediapipe", model=args.detector_model, cache=args.cache_dir) as det:
        for i in tqdm(range(samples.n), desc="detecting", unit="sample", disable=not samples.progress):
            images = samples.images(i)
            b = (gt_boxes(samples.joints_2d[i], samples.joints_vis[i] > 0) if args.boxes == "gt"
                 else np.full((len(images), 4), np.nan))
            found = detect_views(det, images, b, side=side)
            pts.append(np.stack([f.joints_2d if f else np.full((21, 2), np.nan) for f in found]))
            conf.append(np.stack([f.confidence if f else np.zeros(21) for f in found]))
            sides.append([f.side if f else "" for f in found])
            scores.append([f.side_score if f else np.nan for f in found])
            world.append(stack_joints_3d(found))
            boxes.append(b)
    out = {"keys": samples.keys, "joints_2d": pts, "confidence": conf, "side": sides, "side_score": scores,
           "search_boxes": boxes}
    if any(np.isfinite(w).any() for w in world):  # the detector's own 3D hands (keypoint fusion's use_world)
        out["joints_3d"] = [w.astype(np.float32) for w in world]
    return out


def _triangulate_all(det: dict[str, Any], samples: _Samples, method: str, refine: bool, threshold: float
                     ) -> dict[str, Any]:
    import numpy as np

    from ..detectors import triangulate_joints

    joints, views = [], []
    for i in range(samples.n):
        w = np.asarray(det["confidence"][i], np.float64)
        if det.get("side") is not None:  # × the probability that each view's hand is the side asked for
            sides, p = np.asarray(det["side"][i]), np.asarray(det["side_score"][i], np.float64)
            w = w * np.nan_to_num(np.where(sides == det["wanted"], p, 1.0 - p))[:, None]
        t = triangulate_joints(det["joints_2d"][i], w, samples.K[i], samples.dist[i],
                               samples.cam_from_ref[i], method=method, refine=refine, threshold_px=threshold)
        joints.append(t.joints_world)
        views.append(t.num_views)
    return {"joints": np.stack(joints), "num_views": np.stack(views)}


def network_outputs(checkpoint: str, data: str, format: str, split: str, views: list[int] | None, n: int,
                    batch_size: int, device: str, progress: bool = True) -> dict[str, Any]:
    """The network on the first ``n`` samples, crops from the ground-truth 2D joints (the paper's
    protocol): keys, ``joints_rel`` (N, J, 3) root-relative metres in view 0's frame and ``joints_2d``
    (N, V, J, 2) full-image px. Through the shared :class:`~handmvnet.predictor.Predictor`."""
    import numpy as np
    import torch
    from tqdm import tqdm

    from ..data.registry import build_dataset
    from ..data.transforms import MultiViewTransform, collate_multiview
    from ..network.checkpoint import load_model
    from ..predictor import Predictor

    predictor = Predictor(load_model(checkpoint), None, device, dlt=False)
    ds = build_dataset(format, data, split, views=views,
                       transform=MultiViewTransform(spec=predictor.spec, augment=None))
    ds = torch.utils.data.Subset(ds, list(range(n)))
    loader = torch.utils.data.DataLoader(ds, batch_size=batch_size, collate_fn=collate_multiview)
    keys, rel, j2d = [], [], []
    for b in tqdm(loader, desc="network", unit="batch", disable=not progress):
        p = predictor.predict(b["images"], b["boxes"], b["intrinsics"], view_mask=b["view_mask"], mesh=False)
        rel.append(p.joints_rel.double().numpy())
        j = torch.where(p.view_mask[..., None, None], p.joints_2d.double(), float("nan"))
        j2d.extend(j.numpy())
        keys.extend(str(k) for k in b["key"])
    return {"keys": keys, "joints_rel": np.concatenate(rel), "joints_2d": j2d}


def _add_network_methods(methods: dict, net: dict, samples: _Samples, threshold: float) -> None:
    import numpy as np
    import torch

    from ..detectors import triangulate_joints
    from ..predictor import root_from_joints

    dlt = []
    for i in range(samples.n):
        pts = net["joints_2d"][i][: len(samples.K[i])]
        t = triangulate_joints(pts, None, samples.K[i], samples.dist[i], samples.cam_from_ref[i],
                               method="dlt", refine=False, threshold_px=threshold)
        dlt.append(t.joints_world)
    dlt = np.stack(dlt)  # (N, J, 3) view 0's frame, as the root-relative joints
    rel = torch.as_tensor(net["joints_rel"], dtype=torch.float64)
    root = root_from_joints(rel, torch.as_tensor(dlt, dtype=torch.float64)).numpy()
    methods["handmvnet"] = {"label": "HandMvNet", "joints": net["joints_rel"] + root[:, None]}
    methods["handmvnet_dlt"] = {"label": "DLT of HandMvNet's 2D", "joints": dlt}


# --------------------------------------------------------------------------------------------- scores
def _meshes(hand_model, joints):
    """Vertices (n, N, 3) of the hand model fitted to complete joints (n, J, 3) by inverse kinematics."""
    import numpy as np
    import torch

    from ..handmodel.ik import joints_to_mesh

    out = []
    with torch.no_grad():
        for i in range(0, len(joints), 256):
            j = torch.as_tensor(joints[i:i + 256], dtype=torch.float32)
            out.append(joints_to_mesh(hand_model, j, check_side=False).vertices.double().numpy())
    return np.concatenate(out) if out else np.zeros((0, int(hand_model.template_vertices.shape[0]), 3))


def score_methods(methods: dict[str, dict[str, Any]], gt_joints, gt_vertices, hand_model, protocol: str,
                  dataset: str, threshold: float) -> tuple[dict[str, Any], str]:
    """Metrics of every method on the samples it covers and on the common subset; the Markdown table.

    ``methods[name]["joints"]`` (N, J, 3) with NaN rows where not covered; gt (N, J, 3) [(N, M, 3)].
    Each method's vertices (IK of its joints) are stored as ``methods[name]["vertices"]`` (covered rows).
    """
    import numpy as np

    from ..metrics import evaluate, paper_header, paper_row

    n = len(gt_joints)
    common = np.ones(n, bool)
    for m in methods.values():
        m["covered"] = np.isfinite(m["joints"]).all((1, 2))
        common &= m["covered"]
        if hand_model is not None:
            m["vertices"] = _meshes(hand_model, m["joints"][m["covered"]])
    results: dict[str, Any] = {"num_samples": n, "num_common": int(common.sum()), "methods": {}}
    rows_all, rows_common = [], []
    for name, m in methods.items():
        cov = m["covered"]
        entry: dict[str, Any] = {"label": m["label"], "covered": int(cov.sum()),
                                 "coverage": float(cov.mean())}
        cover_text = f"{int(cov.sum())}/{n} ({100 * cov.mean():.0f} %)"
        for subset, mask, rows in (("all", cov, rows_all), ("common", common, rows_common)):
            if not mask.any():
                entry[subset] = None
                rows.append(f"| {subset} | {m['label']} | {cover_text} | – " + "| – " * 6 + "|")
                continue
            verts = gt_v = None
            if hand_model is not None:
                verts = m["vertices"][mask[cov]]
                gt_v = gt_vertices[mask]
            r = evaluate(m["joints"][mask], gt_joints[mask], verts, gt_v, protocol=protocol)
            entry[subset] = {k: v for k, v in r.items() if not k.startswith("pck_") and k != "thresholds_mm"}
            rows.append(paper_row(r, f"{subset} ({int(mask.sum())})", m["label"], cover_text,
                                  f"{r['mpjpe_mm']:.2f}"))
        results["methods"][name] = entry
    lines = [f"### {dataset}: triangulation baselines", "",
             paper_header("samples", "method", "coverage", "MPJPE"), *rows_all, *rows_common, ""]
    notes = [f"{n} samples; errors in mm, 3D in view 0's camera frame; AUC over the {protocol} protocol's "
             "range. Coverage: samples with all 21 joints triangulated (each joint in >= 2 views); rows "
             "'all' score each method on the samples it covers, rows 'common' on the "
             f"{int(common.sum())} samples every method covers.",
             "MediaPipe-DLT: linear DLT weighted by each view's confidence × the probability that its "
             f"hand is the side asked for; MediaPipe-RANSAC: the same weights, RANSAC over view pairs per "
             f"joint ({threshold:g} px inliers; a joint without a consensus falls back to DLT), then LM "
             "refinement with distortion. HandMvNet's joints are placed on the DLT of its own 2D joints "
             "(the mean offset of the triangulated joints, one outlier-trimming step), as in eval and "
             "infer."]
    if hand_model is not None:
        notes.append("Vertex columns: the open hand template fitted to each method's joints by inverse "
                     "kinematics, against the dataset's vertices.")
    return results, "\n".join(lines) + "\n" + "\n".join(notes)


# --------------------------------------------------------------------------------------------- files
def _save(path: Path, arrays: dict[str, Any]) -> str:
    import os

    import numpy as np

    from ..errors import InputError

    clean = {}
    for k, v in arrays.items():
        if v is None:
            continue
        a = np.asarray(v)
        clean[k] = a.astype(np.float32) if a.dtype.kind == "f" else a
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.tmp.npz")
        np.savez(tmp, **clean)
        os.replace(tmp, path)
    except OSError as e:
        raise InputError(f"cannot write ({e.strerror})", path) from None
    return str(path)


def _write_predictions(out: Path, methods: dict, samples: _Samples, gt_v) -> list[str]:
    import numpy as np

    keys = np.array(samples.keys)
    written = [_save(out / "gt.npz", {"joints": samples.joints, "keys": keys, "vertices": gt_v})]
    for name, m in methods.items():
        cov = m["covered"]
        if not cov.any():
            continue
        pred = {"joints": m["joints"][cov], "keys": keys[cov], "vertices": m.get("vertices")}
        if "num_views" in m:
            pred["num_views"] = m["num_views"][cov]
        gt = {"joints": samples.joints[cov], "keys": keys[cov],
              "vertices": None if gt_v is None or "vertices" not in m else gt_v[cov]}
        written += [_save(out / f"{name}.npz", pred), _save(out / f"{name}_gt.npz", gt)]
    return written
