"""Frames per second of the whole detector → keypoint fusion → mesh pipeline, one multi-view frame at a
time."""

from __future__ import annotations

import time
from typing import Any

import numpy as np


def benchmark_pipeline(
    detector: Any,
    samples: list[dict[str, Any]],
    model: Any,
    hand_model: Any,
    views: list[int],
    repeats: int = 1,
    side: str | None = "right",
) -> dict[str, float]:
    """Time ``detector`` on every view, :func:`~.fuse.fuse_keypoints` (batch 1, with the sample's cameras)
    and the mesh, frame by frame over raw ``samples`` (:mod:`handmvnet.data.schema`) restricted to
    ``views``; the first frame is a warm-up and not counted. Returns mean milliseconds per stage
    (``detect_ms`` per frame, ``detect_ms_per_view``, ``fusion_ms``, ``mesh_ms``, ``total_ms``) and
    ``fps``."""
    import torch

    from ..detectors import detect_views, stack_detections, stack_joints_3d
    from .fuse import fuse_keypoints

    use_ext = model.config.use_extrinsics
    t_det, t_fuse, t_mesh = [], [], []
    for r in range(repeats):
        for i, s in enumerate(samples):
            images = [s["images"][v] for v in views]
            K, dist = np.asarray(s["intrinsics"])[views], np.asarray(s["dist"])[views]
            cfw = np.asarray(s["cam_from_ref"])[views]
            t0 = time.perf_counter()
            dets = detect_views(detector, images, None, side=side)
            pts, conf = stack_detections(dets)
            t1 = time.perf_counter()
            fused = fuse_keypoints(model, pts, conf, K, dist, cfw if use_ext else None,
                                   joints_3d=stack_joints_3d(dets))
            t2 = time.perf_counter()
            if hand_model is not None:
                from ..predictor import mesh_of

                with torch.no_grad():
                    mesh_of(hand_model, fused.joints if fused.joints is not None else fused.joints_rel)
            t3 = time.perf_counter()
            if r == 0 and i == 0 and len(samples) > 1:
                continue  # the first frame warms up (allocations, first kernels)
            t_det.append(t1 - t0)
            t_fuse.append(t2 - t1)
            t_mesh.append(t3 - t2)
    det, fus, mesh = (1000 * float(np.mean(x)) for x in (t_det, t_fuse, t_mesh))
    total = det + fus + mesh
    return {
        "views": len(views),
        "frames": len(t_det),
        "detect_ms": det,
        "detect_ms_per_view": det / len(views),
        "fusion_ms": fus,
        "mesh_ms": mesh,
        "total_ms": total,
        "fps": 1000.0 / total,
    }
