r"""Keypoint fusion against triangulation of the same detections, on the samples each covers and on the
common subset: the goal table of the keypoint-fusion issue.

Methods (all from one :class:`~.data.Detections` of a labelled split, 3D in view 0's frame):

* ``MediaPipe-DLT``: confidence-weighted linear DLT of every detected joint;
* ``MediaPipe-RANSAC``: RANSAC over views (``threshold_px`` inliers), then Levenberg–Marquardt with
  distortion — where :mod:`handmvnet.detectors` is installed its ``triangulate_joints`` (the very function
  of ``handmvnet baseline``), else the same steps from :mod:`handmvnet.geometry.triangulation`;
* ``Keypoint fusion``: :func:`~.fuse.fuse_keypoints` of a trained model.

A triangulation covers a sample when all 21 joints were triangulated; the fusion when it predicted
(a detection in some view; in view 0 for a model without extrinsics). Errors: MPJPE_rel and PA-MPJPE (mm)
of :func:`handmvnet.metrics.evaluate`; MPJPE (absolute, mm) where the method places the hand.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .data import Detections, Labels

#: RANSAC inlier threshold (pixels), as ``handmvnet baseline``'s default.
THRESHOLD_PX = 15.0


def triangulate_all(
    labels: Labels, det: Detections, method: str, threshold_px: float = THRESHOLD_PX
) -> np.ndarray:
    """(N, J, 3) triangulated joints, view 0's frame, NaN where a joint had fewer than two (inlier) views.
    ``method``: ``dlt`` (weighted DLT) or ``ransac`` (RANSAC, then LM refinement)."""
    refine = method == "ransac"
    try:
        from ..detectors import triangulate_joints
    except ImportError:
        triangulate_joints = None
    if triangulate_joints is not None:
        t = triangulate_joints(
            det.joints_2d,
            det.confidence,
            labels.intrinsics,
            labels.dist,
            labels.cam_from_ref,
            method=method,
            refine=refine,
            threshold_px=threshold_px,
        )
        return np.asarray(t.joints_world, np.float64)
    from ..geometry.triangulation import triangulate_cameras

    def t(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.asarray(a, np.float64))

    x = triangulate_cameras(
        t(det.joints_2d),
        t(labels.intrinsics),
        t(labels.dist),
        t(labels.cam_from_ref),
        weights=t(det.confidence),
        method=method,
        refine=refine,
        threshold=threshold_px,
    )
    return x.numpy()


def compare_methods(
    labels: Labels,
    det: Detections,
    model: Any = None,
    protocol: str = "dexycb",
    threshold_px: float = THRESHOLD_PX,
    triangulations: tuple[str, ...] = ("dlt", "ransac"),
) -> dict[str, Any]:
    """Scores of every method (module docstring): ``{"methods": {key: {...}}, "num_samples",
    "num_common", "table"}`` with per method ``label``, ``covered``, ``coverage``, ``all`` / ``common``
    metrics (None where empty) and ``joints`` (N, J, 3) (root-relative for the fusion)."""
    from .fuse import fuse_keypoints

    methods: dict[str, dict[str, Any]] = {}
    labels_of = {"dlt": "MediaPipe-DLT", "ransac": "MediaPipe-RANSAC"}
    for m in triangulations:
        x = triangulate_all(labels, det, m, threshold_px)
        methods[f"mediapipe_{m}"] = {
            "label": labels_of[m],
            "joints": x,
            "absolute": x,
            "covered": np.isfinite(x).all((1, 2)),
        }
    if model is not None:
        cams = model.config.use_extrinsics
        f = fuse_keypoints(
            model,
            det.joints_2d,
            det.confidence,
            labels.intrinsics,
            labels.dist,
            labels.cam_from_ref if cams else None,
            joints_3d=det.joints_3d,
        )
        rel = f.joints_rel.double().numpy()
        methods["fusion"] = {
            "label": f"Keypoint fusion ({model.config.name})",
            "joints": rel,
            "absolute": None if f.joints is None else f.joints.double().numpy(),
            "covered": f.covered.numpy(),
        }
    return score(methods, labels.joints_ref, protocol)


def score(methods: dict[str, dict[str, Any]], gt: np.ndarray, protocol: str = "dexycb") -> dict[str, Any]:
    """Metrics of ``methods`` (``joints`` (N, J, 3), ``covered`` (N,), optional ``absolute``) against gt
    (N, J, 3) on their own coverage and the common subset, and the Markdown table."""
    from ..metrics import evaluate

    n = len(gt)
    common = np.ones(n, bool)
    for m in methods.values():
        common &= m["covered"]
    rows = []
    out: dict[str, Any] = {"num_samples": n, "num_common": int(common.sum()), "methods": {}}
    for subset in ("all", "common"):
        for key, m in methods.items():
            mask = m["covered"] if subset == "all" else common
            cover = f"{int(m['covered'].sum())}/{n} ({100 * m['covered'].mean():.0f} %)"
            entry = out["methods"].setdefault(
                key,
                {
                    "label": m["label"],
                    "covered": int(m["covered"].sum()),
                    "coverage": float(m["covered"].mean()),
                },
            )
            if not mask.any():
                entry[subset] = None
                rows.append(f"| {subset} (0) | {m['label']} | {cover} | – | – | – |")
                continue
            r = evaluate(m["joints"][mask], gt[mask], protocol=protocol)
            absolute = m.get("absolute")
            mpjpe = None
            if absolute is not None:
                ok = mask & np.isfinite(absolute).all((1, 2))
                if ok.any():
                    mpjpe = float(np.linalg.norm(absolute[ok] - gt[ok], axis=-1).mean() * 1000)
            entry[subset] = {
                "n": int(mask.sum()),
                "mpjpe_rel_mm": r["mpjpe_rel_mm"],
                "pa_mpjpe_mm": r["pa_mpjpe_mm"],
                "auc_rel": r.get("auc_rel"),
                "mpjpe_mm": mpjpe,
            }
            rows.append(
                f"| {subset} ({int(mask.sum())}) | {m['label']} | {cover} | {r['mpjpe_rel_mm']:.2f} | "
                f"{r['pa_mpjpe_mm']:.2f} | {'–' if mpjpe is None else f'{mpjpe:.2f}'} |"
            )
    head = "| samples | method | coverage | MPJPE_rel | PA-MPJPE | MPJPE |\n|---|---|---|---|---|---|"
    out["table"] = head + "\n" + "\n".join(rows)
    return out
