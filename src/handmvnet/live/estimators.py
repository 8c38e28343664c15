r"""What turns one multi-camera frame into a 3D hand: the :class:`Estimator` protocol and its three
implementations (HandMvNet, keypoint fusion, the detector alone).

The live pipeline (:mod:`handmvnet.live.pipeline`) owns capture, crop boxes, the temporal filter, the
mesh and the outputs; an estimator owns the rest. Symbols: V views, J = 21 joints.

``estimate(images, boxes, present, cameras)`` takes V RGB images (None where a view is missing), the
crop boxes (V, 4) xyxy px, ``present`` (V,) bool and the :class:`~handmvnet.inference.cameras.Cameras`
(K, distortion, ``cam_from_world`` or None), and returns an :class:`Estimate` (or None when the frame
cannot be estimated, with the reason in :attr:`Estimator.last_skip`). It reports how long its own
stages took in ``Estimate.timings`` (ms, keys among :data:`ESTIMATOR_STAGES`; the pipeline puts them in
its latency breakdown). ``min_views``: the fewest present views a frame needs (the pipeline skips and
counts frames with fewer).

Implementations:

* :class:`NetworkEstimator`: a HandMvNet checkpoint through the package's
  :class:`~handmvnet.predictor.Predictor` (crops by the model's input spec; the network; the wrist
  triangulated with distortion by :func:`~handmvnet.predictor.place_in_world`). A missing view is masked
  out of the fusion (``view_mask``); a missing reference view hands the reference to the first present
  view (with calibrated cameras the output is in the world frame anyway). Stages: ``crop``,
  ``network``, ``triangulation``.
* :class:`FusionEstimator`: a keypoint-fusion checkpoint (``handmvnet train --config
  configs/keypoint_fusion.yaml``): a :mod:`handmvnet.detectors` detector in every present view, the
  detections fused by :func:`handmvnet.keypoints.fuse_keypoints` (with the rig's K, distortion and
  extrinsics; the wrist triangulated with distortion). The output is in view 0's frame even when view 0
  is missing (the model knows the views' poses); a model trained without calibration needs the hand
  found in view 0 and gives it root-relative. One present view can be enough (``min_views = 1``); with
  a rig the frame is skipped when the wrist was found in fewer than two views (no world position).
  Stages: ``detector``, ``fusion`` (the network and the wrist's triangulation).
* :class:`DetectorEstimator`: the detector alone: every present view detected, the detections
  triangulated (RANSAC over views + LM with distortion, :func:`handmvnet.detectors.triangulate_joints`),
  which needs a rig; a frame where some joint was found in fewer than two views is skipped. Stages:
  ``detector``, ``triangulation``.

The two detector estimators have ``spec = None``: they need no crop boxes, so the pipeline does no box
tracking for them; the detector searches each whole image, and the boxes reported
(``Estimate.boxes``) are the detections' crop boxes (NaN rows where the hand was not found).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import torch

from ..codec import InputSpec, make_crops
from ..detectors import (
    HandDetection,
    HandDetector,
    detect_views,
    detection_boxes,
    stack_detections,
    stack_joints_3d,
)
from ..detectors.multiview import THRESHOLD_PX, triangulate_joints
from ..errors import InputError
from ..inference.cameras import Cameras
from ..keypoints import fuse_keypoints
from ..predictor import Predictor, place_in_world

#: The stages an estimator may time (``Estimate.timings`` keys), in pipeline order.
ESTIMATOR_STAGES = ("detector", "crop", "network", "fusion", "triangulation")


@dataclass
class Estimate:
    """One frame's hand: ``joints_rel`` (J, 3) m root-relative in the reference view's camera frame;
    ``joints_2d`` (V, J, 2) image px (NaN rows for missing views); ``joints`` (J, 3) m in the rig's world
    frame (None without calibration); ``reference_view``; ``timings`` {stage: ms}; ``boxes`` (V, 4) xyxy
    px the estimator used itself (the detector estimators: the detections' crop boxes), else None (the
    pipeline's crop boxes)."""

    joints_rel: np.ndarray
    joints_2d: np.ndarray
    joints: np.ndarray | None
    reference_view: int
    timings: dict[str, float] = field(default_factory=dict)
    boxes: np.ndarray | None = None


class Estimator(Protocol):
    """See the module docstring."""

    #: the crop contract (box rule, crop size) the pipeline tracks boxes for, or None (no crops)
    spec: InputSpec | None
    #: why the last ``estimate`` returned None
    last_skip: str | None
    #: the fewest present views a frame needs
    min_views: int

    def estimate(self, images: Sequence[np.ndarray | None], boxes: np.ndarray, present: np.ndarray,
                 cameras: Cameras) -> Estimate | None: ...


class NetworkEstimator:
    """A HandMvNet network (plain or prepared by :func:`handmvnet.network.optimize.prepare_for_inference`)
    through :class:`~handmvnet.predictor.Predictor` (see the module docstring). ``dlt``: also triangulate
    all 21 2D joints (not needed for the output; costs a little)."""

    def __init__(self, predictor: Predictor, dlt: bool = False):
        self.predictor = predictor
        self.dlt = dlt
        self.spec: InputSpec | None = predictor.spec
        self.last_skip: str | None = None
        self.min_views = 2
        self.model_reference = int(predictor.model.config.reference_view)

    def estimate(self, images: Sequence[np.ndarray | None], boxes: np.ndarray, present: np.ndarray,
                 cameras: Cameras) -> Estimate | None:
        self.last_skip = None
        present = np.asarray(present, bool)
        v = len(images)
        if present.sum() < 2:
            self.last_skip = "fewer than 2 views"
            return None
        ref = self.model_reference if present[self.model_reference] else int(np.flatnonzero(present)[0])
        if ref != self.model_reference and cameras.cam_from_world is None:
            self.last_skip = "reference view missing (without a rig the 3D is in its frame)"
            return None
        spec = self.spec
        t0 = time.perf_counter()
        idx = np.flatnonzero(present)
        crops = torch.zeros(v, 3, spec.crop_size, spec.crop_size)
        crops[torch.as_tensor(idx)] = make_crops([images[i] for i in idx], np.asarray(boxes)[idx], spec)
        t1 = time.perf_counter()
        K = torch.as_tensor(cameras.K, dtype=torch.float64)[None]
        dist = torch.as_tensor(cameras.dist, dtype=torch.float64)[None]
        mask = torch.as_tensor(present)[None]
        pred = self.predictor.predict(crops[None], torch.as_tensor(boxes, dtype=torch.float32)[None], K, dist,
                                      None, view_mask=None if present.all() else mask, mesh=False,
                                      reference_view=ref)
        t2 = time.perf_counter()
        joints = None
        if cameras.cam_from_world is not None:
            model = self.predictor.model
            learned = None if model.config.root.triangulate else pred.root
            c = torch.as_tensor(cameras.cam_from_world, dtype=torch.float64)[None]
            _, j, _ = place_in_world(pred.joints_rel, pred.joints_2d, mask, K, dist, c, ref=ref,
                                     root_ref=learned, dlt=self.dlt)
            joints = j[0].double().numpy()
        t3 = time.perf_counter()
        j2d = pred.joints_2d[0].double().numpy()
        j2d[~present] = np.nan
        ms = {"crop": (t1 - t0) * 1e3, "network": (t2 - t1) * 1e3, "triangulation": (t3 - t2) * 1e3}
        return Estimate(pred.joints_rel[0].double().numpy(), j2d, joints, ref, ms)


def detect_present(detector: HandDetector, images: Sequence[np.ndarray | None], present: np.ndarray,
                   side: str) -> list[HandDetection | None]:
    """One detection (or None) per view: ``detector`` on every present view's whole image; None for a
    missing view (it is never searched)."""
    idx = [v for v in range(len(images)) if present[v] and images[v] is not None]
    found = detect_views(detector, [images[v] for v in idx], side=side)
    out: list[HandDetection | None] = [None] * len(images)
    for v, d in zip(idx, found):
        out[v] = d
    return out


def _reference(present: np.ndarray) -> int:
    return 0 if present[0] else int(np.flatnonzero(present)[0])


class FusionEstimator:
    """A keypoint-fusion network on a detector's per-view 2D joints (see the module docstring).

    Args:
        model: a :class:`~handmvnet.network.keypoint_fusion.KeypointFusionNet`
            (:func:`handmvnet.keypoints.load_keypoint_fusion`).
        detector: a :class:`~handmvnet.detectors.HandDetector` (image mode: one for all views).
        side: the hand to follow; it must be the side the model was trained for.
        device: where the network runs.
    """

    def __init__(self, model: torch.nn.Module, detector: HandDetector, side: str = "right",
                 device: str | torch.device = "cpu"):
        cfg = model.config
        if side != cfg.side:
            raise InputError(f"this keypoint-fusion model was trained on {cfg.side} hands, not {side} ones")
        self.model = model.to(device).eval()
        self.detector, self.side, self.device = detector, side, device
        self.spec: InputSpec | None = None
        self.last_skip: str | None = None
        self.min_views = 1

    def estimate(self, images: Sequence[np.ndarray | None], boxes: np.ndarray, present: np.ndarray,
                 cameras: Cameras) -> Estimate | None:
        self.last_skip = None
        cfg = self.model.config
        cfw = cameras.cam_from_world
        if cfg.use_camera and cfw is None:
            self.last_skip = f"the keypoint-fusion model {cfg.name} needs calibrated cameras (a rig)"
            return None
        present = np.asarray(present, bool)
        t0 = time.perf_counter()
        dets = detect_present(self.detector, images, present, self.side)
        pts, conf = stack_detections(dets, self.side)
        t1 = time.perf_counter()
        K = None if cfw is None and not cfg.use_camera else cameras.K
        hands = fuse_keypoints(self.model, pts, conf, K, None if K is None else cameras.dist, cfw,
                               device=self.device, joints_3d=stack_joints_3d(dets))
        t2 = time.perf_counter()
        ms = {"detector": (t1 - t0) * 1e3, "fusion": (t2 - t1) * 1e3}
        if not bool(hands.covered[0]):
            found = [d is not None for d in dets]
            self.last_skip = ("hand not found in view 0 (a model without calibration needs it)" if any(found)
                              else "hand found in no view")
            return None
        joints = None
        if cfw is not None:
            joints = hands.joints[0].double().numpy()
            if not np.isfinite(joints).all():
                self.last_skip = "wrist found in fewer than 2 views (no world position)"
                return None
        return Estimate(hands.joints_rel[0].double().numpy(), pts, joints, 0, ms, detection_boxes(dets))


class DetectorEstimator:
    """The detector alone, its detections triangulated with the rig (see the module docstring).

    Args:
        detector: a :class:`~handmvnet.detectors.HandDetector` (image mode: one for all views).
        side: the hand to follow (selects the hand in each view and weights the views).
        method, threshold_px: the triangulation (:func:`handmvnet.detectors.triangulate_joints`).
    """

    def __init__(self, detector: HandDetector, side: str = "right", method: str = "ransac",
                 threshold_px: float = THRESHOLD_PX):
        self.detector, self.side, self.method, self.threshold_px = detector, side, method, threshold_px
        self.spec: InputSpec | None = None
        self.last_skip: str | None = None
        self.min_views = 2

    def estimate(self, images: Sequence[np.ndarray | None], boxes: np.ndarray, present: np.ndarray,
                 cameras: Cameras) -> Estimate | None:
        self.last_skip = None
        cfw = cameras.cam_from_world
        if cfw is None:
            self.last_skip = "the detector alone needs calibrated cameras (a rig) for 3D"
            return None
        present = np.asarray(present, bool)
        t0 = time.perf_counter()
        dets = detect_present(self.detector, images, present, self.side)
        pts, conf = stack_detections(dets, self.side)
        t1 = time.perf_counter()
        hand = triangulate_joints(pts, conf, cameras.K, cameras.dist, cfw, method=self.method,
                                  threshold_px=self.threshold_px)
        t2 = time.perf_counter()
        if not hand.complete:
            found = sum(d is not None for d in dets)
            self.last_skip = ("hand found in fewer than 2 views" if found < 2
                              else "a joint triangulated from fewer than 2 views")
            return None
        joints = hand.joints_world
        ref = _reference(present)
        rel = (joints - joints[0]) @ np.asarray(cfw[ref])[:3, :3].T
        ms = {"detector": (t1 - t0) * 1e3, "triangulation": (t2 - t1) * 1e3}
        return Estimate(rel, pts, joints, ref, ms, detection_boxes(dets))
