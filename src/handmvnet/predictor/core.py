r"""The one prediction path: views → network → 2D in image pixels → 3D → mesh.

``handmvnet eval``, ``handmvnet infer``, the training pictures and the live pipeline all call
:class:`Predictor`; nothing else turns network outputs into image-pixel joints, triangulates them or
fits a mesh.

Symbols: B batch, V views, J = 21 joints, N mesh vertices, S crop side. Frames: ``_ref`` is the
reference view's camera (view 0 unless the model's ``reference_view`` says otherwise), ``_world`` the
frame of the given ``cam_from_world`` (with a dataset batch that is the reference camera itself).

Per batch:

1. the network on crops (B, V, 3, S, S) cut by the model's input spec (:mod:`handmvnet.codec`);
2. its 2D joints mapped from crop to full-image pixels (:func:`handmvnet.geometry.crops.img_from_crop`);
3. root-relative 3D joints (B, J, 3) in the reference camera frame, as the network predicts them;
4. with calibrated cameras (K, distortion, ``cam_from_world``): the 21 predicted 2D joints triangulated
   across the present views *with distortion* (:func:`handmvnet.geometry.triangulation.triangulate_cameras`)
   and the hand placed onto them in the world frame (:func:`root_from_joints`; ``root.triangulate``, the
   default), or else the learned root branch; that DLT is also the triangulation baseline;
5. a mesh by inverse kinematics + skinning of the hand model (:func:`handmvnet.handmodel.ik.joints_to_mesh`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ..codec import InputSpec, make_crops
from ..errors import InputError
from ..geometry.crops import img_from_crop
from ..geometry.projection import invert_rigid, transform_points
from ..geometry.triangulation import triangulate_cameras
from ..handmodel.ik import joints_to_mesh


@dataclass
class Prediction:
    """What :class:`Predictor` returns (torch tensors on the CPU, float32 unless said otherwise).

    joints_rel (B, J, 3) m, root-relative, reference camera frame; joints_2d (B, V, J, 2) full-image
    px (distorted, as the images); joints_2d_crop (B, V, J, 2) crop px; boxes (B, V, 4) xyxy px;
    view_mask (B, V) bool; root (B, 3) the absolute wrist in the world frame or None; joints (B, J, 3)
    absolute, world frame, or None (no cameras); joints_dlt (B, J, 3) world, the DLT of ``joints_2d``
    (NaN where a joint has fewer than two views) or None; vertices (B, N, 3) the mesh of ``joints``
    (world) when it exists, else of ``joints_rel``, or None; vertices_dlt (B, N, 3) the mesh of
    ``joints_dlt`` root-relative (NaN rows where the DLT failed) or None; heatmaps (B, V, J, h, h)
    logits.
    """

    joints_rel: Tensor
    joints_2d: Tensor
    joints_2d_crop: Tensor
    boxes: Tensor
    view_mask: Tensor
    heatmaps: Tensor
    root: Tensor | None = None
    joints: Tensor | None = None
    joints_dlt: Tensor | None = None
    vertices: Tensor | None = None
    vertices_dlt: Tensor | None = None

    def numpy(self, index: int | None = None) -> dict[str, np.ndarray]:
        """The fields as NumPy arrays (float64 for floats), all of them or sample ``index`` only."""
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            value = value if index is None else value[index]
            out[f.name] = value.double().numpy() if value.is_floating_point() else value.numpy()
        return out


def resolve_device(device: str | torch.device) -> torch.device:
    """``auto`` → CUDA when available, else CPU; anything else as torch reads it."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def mesh_of(hand_model: nn.Module, joints: Tensor, chunk: int = 256) -> Tensor:
    """Vertices (B, N, 3) of the hand model fitted to joints (B, J, 3) by ``joints_to_mesh``.

    Rows with non-finite joints (a DLT joint seen in fewer than two views) give NaN vertices. No side
    check: a mispredicted (mirrored) palm must not stop a run.
    """
    j = joints.float().cpu()
    bad = ~torch.isfinite(j).all(-1).all(-1)
    j = torch.where(bad[:, None, None], torch.zeros_like(j), j)
    out = [joints_to_mesh(hand_model, j[i:i + chunk], check_side=False).vertices.float()
           for i in range(0, len(j), chunk)]
    v = torch.cat(out) if out else torch.zeros(0, 0, 3)
    v[bad] = float("nan")
    return v


def root_from_joints(joints_rel: Tensor, points: Tensor, trim: float = 3.0, floor_m: float = 0.02) -> Tensor:
    """The root (B, 3) that puts the root-relative hand ``joints_rel`` (B, J, 3) best onto triangulated
    joints ``points`` (B, J, 3; NaN where a joint has none), both in one frame: the mean over the
    joints of ``points - joints_rel``, leaving out joints whose offset is more than ``trim`` times the
    median deviation (and more than ``floor_m``) from the median offset. One misplaced joint, the wrist
    above all, then moves the hand by a 21st of its error instead of all of it. NaN where no joint has
    a point."""
    off = points.double() - joints_rel.double()  # (B, J, 3)
    ok = torch.isfinite(off).all(-1)
    off0 = torch.where(ok[..., None], off, torch.full_like(off, float("nan")))
    med = off0.nanmedian(1, keepdim=True).values  # (B, 1, 3)
    dev = (off0 - med).norm(dim=-1)  # (B, J)
    thr = (trim * dev.nanmedian(1, keepdim=True).values).clamp_min(floor_m)
    keep = ok & (dev <= thr)
    n = keep.sum(1, keepdim=True)
    root = torch.where(keep[..., None], off, torch.zeros_like(off)).sum(1) / n.clamp_min(1)
    return torch.where(n > 0, root, torch.full_like(root, float("nan")))


def place_in_world(joints_rel: Tensor, joints_2d: Tensor, view_mask: Tensor, K: Tensor, dist: Tensor | None,
                   cam_from_world: Tensor, ref: int = 0, root_ref: Tensor | None = None, dlt: bool = True,
                   points: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
    """Absolute hand in the world frame from root-relative joints and 2D joints of calibrated views.

    joints_rel (B, J, 3) m, reference camera frame; joints_2d (B, V, J, 2) distorted image px;
    view_mask (B, V) bool; K (B, V, 3, 3); dist (B, V, 5) or None; cam_from_world (B, V, 4, 4); ref the
    reference view. The hand is put onto its joints triangulated across the present views with
    distortion (the DLT of ``joints_2d``, or ``points`` (B, J, 3) world frame where the caller
    triangulated them otherwise; :func:`root_from_joints`; NaN where no joint has a point), or at
    ``root_ref`` (B, 3) (a learned root, reference frame) when that is given.
    Returns root (B, 3), joints (B, J, 3) and, with ``dlt``, the DLT of all 2D joints (B, J, 3) (NaN
    where fewer than two views), all world frame, float32 on the CPU.
    """
    K, c = K.double().cpu(), cam_from_world.double().cpu()
    d = None if dist is None else dist.double().cpu()
    pts = joints_2d.double().cpu()
    w = view_mask.double().cpu()[..., None].expand(pts.shape[:-1])  # (B, V, J)
    world_from_ref = invert_rigid(c[:, ref])  # (B, 4, 4)
    rel_world = joints_rel.double().cpu() @ world_from_ref[:, :3, :3].transpose(-1, -2)
    need = dlt or (root_ref is None and points is None)
    joints_dlt = triangulate_cameras(pts, K, d, c, weights=w) if need else None
    if root_ref is None:
        root = root_from_joints(rel_world, joints_dlt if points is None else points.double().cpu())
    else:
        root = transform_points(world_from_ref, root_ref.double().cpu()[:, None])[:, 0]
    return root.float(), (rel_world + root[:, None]).float(), joints_dlt.float() if dlt else None


class Predictor:
    """A trained network (and optionally a hand model) as the package's one prediction path.

    Args:
        model: a :class:`~handmvnet.network.model.HandMvNet` (put in eval mode on ``device``).
        hand_model: a hand model (``handmvnet.handmodel.load_hand_model``) for meshes, or None.
        device: ``auto``, ``cpu``, ``cuda``, ...
        dlt: also triangulate all 21 predicted 2D joints (the DLT baseline) when cameras are given.
    """

    def __init__(self, model: nn.Module, hand_model: nn.Module | None = None,
                 device: str | torch.device = "cpu", dlt: bool = True):
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.hand_model = hand_model
        self.dlt = dlt

    @property
    def spec(self) -> InputSpec:
        """The model's input contract (read from its checkpoint's config)."""
        return self.model.input_spec

    @property
    def uses_camera(self) -> bool:
        return bool(self.model.config.use_camera)

    # -- the core ----------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, images: Tensor, boxes: Tensor, intrinsics: Tensor | None = None,
                dist: Tensor | None = None, cam_from_world: Tensor | None = None,
                view_mask: Tensor | None = None, mesh: bool = True, reference_view: int | None = None
                ) -> Prediction:
        """Predict a batch of crops.

        images (B, V, 3, S, S) crops by :attr:`spec`; boxes (B, V, 4) xyxy full-image px; intrinsics
        (B, V, 3, 3) of the full images; dist (B, V, 5) OpenCV distortion or None; cam_from_world
        (B, V, 4, 4) extrinsics or None; view_mask (B, V) bool (True = present) or None;
        reference_view: the view whose frame ``joints_rel`` is in (default: the model's; the live
        pipeline picks another when that camera is missing).
        """
        dev = self.device
        b, v = images.shape[:2]
        mask = torch.ones(b, v, dtype=torch.bool) if view_mask is None else view_mask.bool().cpu()
        k_in = intrinsics.to(dev) if (intrinsics is not None and self.uses_camera) else None
        ref = int(self.model.config.reference_view) if reference_view is None else int(reference_view)
        out = self.model(images.to(dev), boxes.to(dev), intrinsics=k_in,
                         view_mask=None if view_mask is None else mask.to(dev), reference_view=ref)
        s = int(images.shape[-1])
        j2d_crop = out.joints_2d.float().cpu()
        boxes = boxes.float().cpu()
        pred = Prediction(joints_rel=(out.joints - out.joints[:, :1]).float().cpu(),
                          joints_2d=img_from_crop(j2d_crop.double(), boxes.double(), s).float(),
                          joints_2d_crop=j2d_crop, boxes=boxes, view_mask=mask,
                          heatmaps=out.heatmaps.float().cpu())
        if cam_from_world is not None and intrinsics is not None:
            self._place(pred, out, intrinsics, dist, cam_from_world, ref)
        elif out.joints_abs is not None:
            pred.root, pred.joints = out.root.float().cpu(), out.joints_abs.float().cpu()
        if mesh and self.hand_model is not None:
            self._mesh(pred)
        return pred

    def _place(self, pred: Prediction, out: Any, intrinsics: Tensor, dist: Tensor | None,
               cam_from_world: Tensor, ref: int) -> None:
        learned = None if self.model.config.root.triangulate else out.root
        pred.root, pred.joints, pred.joints_dlt = place_in_world(
            pred.joints_rel, pred.joints_2d, pred.view_mask, intrinsics, dist, cam_from_world,
            ref=ref, root_ref=learned, dlt=self.dlt)

    def _mesh(self, pred: Prediction) -> None:
        pred.vertices = mesh_of(self.hand_model, pred.joints if pred.joints is not None else pred.joints_rel)
        if pred.joints_dlt is not None:
            pred.vertices_dlt = mesh_of(self.hand_model, pred.joints_dlt - pred.joints_dlt[:, :1])

    # -- entry points ------------------------------------------------------------------------------
    def predict_batch(self, batch: dict[str, Any], mesh: bool = True) -> Prediction:
        """A collated dataset batch (:func:`handmvnet.data.transforms.collate_multiview`): 3D in the
        reference camera frame (its ``cam_from_ref`` is the world here)."""
        return self.predict(batch["images"], batch["boxes"], batch.get("intrinsics"), batch.get("dist"),
                            batch.get("cam_from_ref"), batch.get("view_mask"), mesh=mesh)

    def predict_frames(self, images: Sequence[np.ndarray], boxes: np.ndarray, intrinsics: np.ndarray,
                       dist: np.ndarray | None = None, cam_from_world: np.ndarray | None = None,
                       view_mask: np.ndarray | None = None, mesh: bool = True) -> Prediction:
        """One multi-camera frame: V RGB uint8 images (H, W, 3), boxes (V, 4) xyxy px, intrinsics
        (V, 3, 3), dist (V, 5), cam_from_world (V, 4, 4) → a :class:`Prediction` of batch 1."""
        crops = make_crops(images, np.asarray(boxes, np.float64), self.spec)[None]

        def t(a: np.ndarray | None) -> Tensor | None:
            return None if a is None else torch.as_tensor(np.asarray(a, np.float64))[None]

        mask = None if view_mask is None else torch.as_tensor(np.asarray(view_mask, bool))[None]
        return self.predict(crops, t(boxes).float(), t(intrinsics), t(dist), t(cam_from_world), mask,
                            mesh=mesh)


def parse_views(text: str | Sequence[int] | None) -> list[int] | None:
    """``"0,2,4"`` → [0, 2, 4] (the views a command keeps; the first is the reference); None stays None."""
    if text is None or isinstance(text, (list, tuple)):
        return None if text is None else [int(v) for v in text]
    try:
        views = [int(v) for v in str(text).replace(" ", "").split(",") if v != ""]
    except ValueError:
        raise InputError(f"--views must be comma-separated view indices, got {text!r}") from None
    if len(views) < 2:
        raise InputError(f"--views needs at least 2 views, got {text!r}")
    return views
