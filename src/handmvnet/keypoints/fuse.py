r"""Per-view detections (+ cameras) → one 3D hand with a trained keypoint-fusion network.

The entry point for ``infer --detector mediapipe --checkpoint K`` and for the baseline table:
:func:`fuse_keypoints`. Symbols: B frames (samples), V views, J = 21 joints, N mesh vertices.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..errors import InputError
from ..skeleton import NUM_JOINTS


@dataclass
class FusedHands:
    """What :func:`fuse_keypoints` returns (float32 CPU tensors; NaN rows where not covered).

    joints_rel (B, J, 3) m, root-relative, view 0's camera frame; covered (B,) bool: the network could
    predict (some view has a detection; with a model without extrinsics, view 0 must have one);
    view_mask (B, V) bool: views with a detection; root (B, 3) and joints (B, J, 3) absolute, in the
    frame of ``cam_from_world``: the root that puts the whole hand onto the joints triangulated from
    the views (the model's own hint, else RANSAC; :func:`handmvnet.predictor.place_in_world`); NaN
    where no joint was seen by two views, or None without cameras;
    vertices (B, N, 3) the hand model fitted to ``joints`` (else ``joints_rel``) or None.
    """

    joints_rel: Tensor
    covered: Tensor
    view_mask: Tensor
    root: Tensor | None = None
    joints: Tensor | None = None
    vertices: Tensor | None = None

    def numpy(self, index: int | None = None) -> dict[str, np.ndarray]:
        """The fields as NumPy arrays, all frames or frame ``index`` only."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None:
                value = value if index is None else value[index]
                out[f.name] = value.double().numpy() if value.is_floating_point() else value.numpy()
        return out


def load_keypoint_fusion(path: str | Path, map_location: Any = "cpu") -> nn.Module:
    """A trained :class:`~handmvnet.network.keypoint_fusion.KeypointFusionNet` from a checkpoint
    (``.pt`` or ``.ckpt`` of ``handmvnet train --config configs/keypoint_fusion.yaml``), in eval mode."""
    from ..network.checkpoint import load_model
    from ..network.keypoint_fusion import KeypointFusionNet

    model = load_model(path, map_location)
    if not isinstance(model, KeypointFusionNet):
        raise InputError("this is a HandMvNet checkpoint, not a keypoint-fusion one", path)
    return model


def _tensor(a: Any, name: str, shape: tuple[int, ...]) -> Tensor:
    t = torch.as_tensor(np.asarray(a, np.float64)) if not isinstance(a, Tensor) else a.double().cpu()
    if tuple(t.shape) != shape:
        raise InputError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    return t


@torch.no_grad()
def fuse_keypoints(
    model: nn.Module,
    joints_2d: Any,
    confidence: Any,
    intrinsics: Any = None,
    dist: Any = None,
    cam_from_world: Any = None,
    hand_model: nn.Module | None = None,
    batch_size: int = 256,
    device: str | torch.device = "cpu",
    joints_3d: Any = None,
) -> FusedHands:
    """Fuse per-view 2D detections into 3D hands.

    Args:
        model: a :class:`~handmvnet.network.keypoint_fusion.KeypointFusionNet` (:func:`load_keypoint_fusion`).
        joints_2d: (B, V, J, 2) or (V, J, 2) detected joints, distorted full-image pixels, MANO21 order;
            NaN = not detected (e.g. ``handmvnet.detectors.stack_detections``).
        confidence: (B, V, J) or (V, J) in [0, 1]; 0 = not detected.
        intrinsics: (B, V, 3, 3) / (V, 3, 3) K, needed by models with ``use_camera``.
        dist: (B, V, 5) / (V, 5) OpenCV distortion or None.
        cam_from_world: (B, V, 4, 4) / (V, 4, 4) extrinsics (metres) or None; needed by models with
            ``use_extrinsics`` and for the absolute hand. View 0 is the reference view.
        hand_model: a hand model (``handmvnet.handmodel.load_hand_model``) for meshes, or None.
        batch_size: frames per network call.
        joints_3d: (B, V, J, 3) / (V, J, 3) the detector's own metric 3D hands in each camera's axes
            (``handmvnet.detectors.stack_joints_3d``; NaN where a view has none), used by models with
            ``use_world`` (such a model still runs without them, less accurately).

    Returns:
        :class:`FusedHands` (batch dimension B = 1 when the inputs had none).
    """
    from ..geometry.projection import invert_rigid, transform_points
    from ..network.keypoint_fusion import hint_points
    from ..predictor import mesh_of, place_in_world

    pts = (
        torch.as_tensor(np.asarray(joints_2d, np.float64))
        if not isinstance(joints_2d, Tensor)
        else joints_2d.double().cpu()
    )
    if pts.ndim == 3:
        pts = pts[None]
        add = True
    else:
        add = False
    if pts.ndim != 4 or pts.shape[2:] != (NUM_JOINTS, 2):
        raise InputError(
            f"joints_2d must be (B, V, {NUM_JOINTS}, 2) or (V, {NUM_JOINTS}, 2), got {tuple(pts.shape)}"
        )
    b, v = pts.shape[:2]

    def arg(a: Any, name: str, tail: tuple[int, ...]) -> Tensor | None:
        if a is None:
            return None
        t = torch.as_tensor(np.asarray(a, np.float64)) if not isinstance(a, Tensor) else a.double().cpu()
        return _tensor(t[None] if add else t, name, (b, v, *tail))

    conf = arg(confidence, "confidence", (NUM_JOINTS,))
    if conf is None:
        raise InputError("confidence is required (use 1 for every detected joint)")
    K, d, cfw = (
        arg(intrinsics, "intrinsics", (3, 3)),
        arg(dist, "dist", (5,)),
        arg(cam_from_world, "cam_from_world", (4, 4)),
    )
    c = model.config
    world = arg(joints_3d, "joints_3d", (NUM_JOINTS, 3)) if getattr(c, "use_world", False) else None
    if c.use_camera and K is None:
        raise InputError(f"this model ({c.name}) needs the cameras' intrinsics")
    if c.use_extrinsics and cfw is None:
        raise InputError(
            f"this model ({c.name}) needs the cameras' extrinsics; a model trained without "
            "calibration (keypoint_fusion_wo_cam) takes detections alone"
        )
    cam_from_ref = None if cfw is None else cfw @ invert_rigid(cfw[:, :1])
    model = model.to(device).eval()
    rel, hinted = [], []
    for i in range(0, b, batch_size):
        sl = slice(i, i + batch_size)
        out = model(
            pts[sl].float(),
            conf[sl].float(),
            None if K is None else K[sl].float(),
            None if d is None else d[sl].float(),
            None if cam_from_ref is None else cam_from_ref[sl].float(),
            None if world is None else world[sl].float(),
        )
        rel.append(out.joints.float().cpu())
        hinted.append(None if out.points is None else out.points.double().cpu())
    joints_rel = torch.cat(rel) if rel else torch.zeros(0, NUM_JOINTS, 3)
    present = torch.isfinite(pts).all(-1) & (conf > 0)  # (B, V, J)
    view_mask = present.any(-1)
    covered = view_mask.any(1) if c.use_extrinsics else view_mask[:, 0]
    joints_rel = torch.where(covered[:, None, None], joints_rel, torch.full_like(joints_rel, float("nan")))
    result = FusedHands(joints_rel=joints_rel, covered=covered, view_mask=view_mask)
    if cfw is not None and K is not None:
        seen = torch.where(present[..., None], pts, torch.zeros_like(pts))
        # the joints the model's hint triangulated (view 0's frame), else RANSAC of the detections
        if hinted and all(h is not None for h in hinted):
            tri = torch.cat(hinted)
        else:
            tri = hint_points(seen, conf, present, K, d, cam_from_ref, "ransac", c.hint_threshold_px, True)
        tri_world = transform_points(invert_rigid(cfw[:, 0]), tri)
        result.root, result.joints, _ = place_in_world(
            joints_rel, seen, present[..., 0], K, d, cfw, ref=0, dlt=False, points=tri_world
        )
    if hand_model is not None:
        result.vertices = mesh_of(hand_model, result.joints if result.joints is not None else joints_rel)
    return result
