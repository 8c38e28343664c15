"""``handmvnet infer``: a trained network, a hand detector, or both over synchronised multi-camera frames.

Three modes, chosen by what is given:

* **HandMvNet checkpoint** (``--checkpoint C``, optionally ``--detector`` for the first boxes and
  re-detection): per frame, the shared :class:`~handmvnet.predictor.Predictor` crops every view by the
  checkpoint's own input spec (box rule, crop size, normalisation), runs the network, maps the 2D joints
  to image pixels, places the hand in the rig's world frame (on its joints triangulated with distortion) and
  fits the mesh.
* **keypoint-fusion checkpoint + detector** (``--detector mediapipe --checkpoint K``, K from
  ``handmvnet train --config configs/keypoint_fusion.yaml``): the detector in every view, the detections
  fused by the network (:func:`handmvnet.keypoints.fuse_keypoints`, with the rig's K, distortion and
  extrinsics), the hand placed on its triangulated joints, the mesh fitted. A model trained with calibration
  needs ``--rig``; one trained without (``configs/keypoint_fusion_wo_cam.yaml``) runs without a rig and
  gives the hand root-relative in view 0's frame (it then needs the hand detected in view 0).
* **detector alone** (``--detector``): the detections triangulated (RANSAC over views + LM with
  distortion, :mod:`handmvnet.detectors`), which needs a rig for 3D.

In both detector modes a boxes file, when given, restricts each view's search to its box.

Crop boxes, in order of preference:

1. a boxes file (``.npz`` with ``boxes`` (F, V, 4) for all F frames and V selected views);
2. tracking (:class:`~handmvnet.predictor.BoxTracker`): the next frame's box is the model's box rule on
   this frame's predicted 2D joints, clamped to the image and to a plausible size and growth; a view
   whose prediction is implausible keeps its last good box (the run reports how often);
3. the first frame without a boxes file: a centred square of the image's shorter side, refined by
   ``first_frame_refine`` extra passes that re-crop around the prediction (the hand should be near the
   image centre and fill a good part of it for this start to work; otherwise give a boxes file).

Cameras: a rig file gives intrinsics, distortion and extrinsics (its camera count must match the input's
views, or name them). Without one, each view gets a pinhole K with focal length = the image's larger side
(said on stderr); the 3D output then stays root-relative in view 0's frame.

``predictions.npz`` (F frames, V views, N vertices; metres, pixels):

* ``joints`` (F, 21, 3): with a rig, absolute in the rig's world frame; without, = ``joints_rel``;
* ``joints_rel`` (F, 21, 3): root-relative (wrist at 0), in view 0's camera frame (OpenCV axes);
* ``joints_2d`` (F, V, 21, 2): the network's 2D joints in each view's full-image pixels (distorted);
  in the detector modes the detections (NaN rows for a view where the hand was not found);
* ``joints_dlt`` (F, 21, 3): with a rig, the DLT triangulation of ``joints_2d`` (world frame; NaN for a
  joint seen in fewer than two views);
* ``boxes`` (F, V, 4): the crop boxes used, xyxy image pixels (detector modes: the detections' crop
  boxes, NaN where not found);
* ``vertices`` (F, N, 3) and ``faces`` (M, 3): the hand mesh, in the frame of ``joints``;
* ``views_found`` (F, V) bool, detector modes: the views where the hand was found;
* ``camera_names`` (V,), ``frame_names`` (F,), ``frame_ok`` (F,) bool (False = a bad frame skipped,
  its rows NaN), ``frame`` ("world" or "view0_root_relative"), ``side`` ("right" or "left").

A frame the keypoint fusion cannot cover (no view found the hand; without calibration, view 0 did not)
has NaN rows; with a rig, a frame whose wrist was found in fewer than two views has NaN ``joints`` and
``vertices`` but its ``joints_rel``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from ..codec import InputSpec
from ..detectors import (
    build_detector,
    detect_views,
    detection_boxes,
    select_hand,
    stack_detections,
    stack_joints_3d,
    triangulate_detections,
    triangulate_joints,
)
from ..errors import InputError
from ..handmodel import load_hand_model
from ..keypoints import fuse_keypoints
from ..network.checkpoint import load_model
from ..network.keypoint_fusion import KeypointFusionNet
from ..predictor import BoxTracker, Predictor, centre_boxes, mesh_of, resolve_device
from ..skeleton import WRIST
from .cameras import load_boxes, load_cameras
from .outputs import OutputFolder, Videos, export_mesh, frame_pictures, write_pictures, write_summary
from .readers import open_input

ARRAY_KEYS = ("joints_rel", "joints_2d", "boxes", "joints", "joints_dlt", "vertices", "views_found")


@dataclass
class InferOptions:
    """What ``handmvnet infer`` takes besides checkpoint, input and output (see its ``--help``)."""

    rig: str | Path | None = None
    units: str | None = None
    boxes: str | Path | None = None
    views: list[int | str] | None = None
    mano_dir: str | Path | None = None
    side: str = "right"
    device: str = "auto"
    pictures: bool = True
    videos: bool = True
    meshes: bool = True
    first_frame_refine: int = 2
    overwrite: bool = False
    on_bad_frame: str = "stop"
    fps: float = 30.0
    progress: bool = True
    quiet: bool = False
    detector: str | None = None
    detector_model: str | Path | None = None


class InferRun:
    """One ``infer`` run: inputs opened and checked, then :meth:`run` frame by frame.

    With a HandMvNet checkpoint the network predicts (a detector, when given, finds the first boxes and
    re-detects a view whose tracking is lost); with a keypoint-fusion checkpoint the detector's 2D joints
    of every view are fused by it; with a detector and no checkpoint, the detector's 2D joints are
    triangulated (RANSAC over views + LM with distortion, :mod:`handmvnet.detectors`), which needs a rig.
    (See the module docstring.)
    """

    def __init__(self, checkpoint: str | Path | None, input: str | Path, out: str | Path, opts: InferOptions):
        if opts.on_bad_frame not in ("skip", "stop"):
            raise InputError(f"--on-bad-frame must be 'skip' or 'stop', got {opts.on_bad_frame!r}")
        if checkpoint is None and opts.detector is None:
            raise InputError("give --checkpoint, --detector, or both")
        self.opts = opts
        model = None if checkpoint is None else load_model(checkpoint)
        self.fusion = model if isinstance(model, KeypointFusionNet) else None
        if self.fusion is not None:
            self._check_fusion(checkpoint, opts)
        self.source = open_input(input, opts.views)
        self.cams = load_cameras(self.source, opts.rig, opts.units, quiet=opts.quiet)
        n, v = self.source.num_frames, self.source.num_views
        self.box_file = load_boxes(opts.boxes, n, v) if opts.boxes is not None else None
        net = model if self.fusion is None else self.fusion
        if net is not None and v > net.config.num_views:
            raise InputError(f"the model takes at most {net.config.num_views} views, the input has {v} "
                             "(choose some with --views)", input)
        self.hand_model = None
        if opts.meshes or opts.pictures:
            self.hand_model = load_hand_model("mano" if opts.mano_dir else "open", mano_dir=opts.mano_dir,
                                              side=opts.side)
        self.faces = None if self.hand_model is None else self.hand_model.faces.cpu().numpy()
        self.detector = None if opts.detector is None else build_detector(opts.detector, opts.detector_model)
        self.predictor = None if model is None or self.fusion is not None else \
            Predictor(model, self.hand_model, opts.device)
        self.device = resolve_device(opts.device) if self.fusion is not None else None
        spec = self.predictor.spec if self.predictor is not None else InputSpec(256, 32)
        self.tracker = BoxTracker(spec, self.source.image_sizes,
                                  redetect=self.redetect if self.detector is not None else None)
        self._images: list[np.ndarray] | None = None
        if self.predictor is None and self.fusion is None and self.cams.rig is None and not opts.quiet:
            print("handmvnet infer: note: a detector without --rig gives per-view 2D joints only: 3D needs "
                  "calibrated cameras (give --rig) or a network (--checkpoint)", file=sys.stderr)
        self.folder = OutputFolder(out, opts.overwrite)

    def _check_fusion(self, checkpoint: str | Path, opts: InferOptions) -> None:
        """The keypoint fusion's needs: a detector, a rig for a calibrated model, its hand side."""
        cfg = self.fusion.config
        if opts.detector is None:
            raise InputError("this is a keypoint-fusion checkpoint: it fuses a detector's 2D joints, give "
                             "--detector (e.g. --detector mediapipe)", checkpoint)
        if cfg.use_camera and opts.rig is None:
            raise InputError(f"this keypoint-fusion model ({cfg.name}) was trained with calibrated cameras: "
                             "give --rig (a model trained without calibration, "
                             "configs/keypoint_fusion_wo_cam.yaml, runs without one)", checkpoint)
        if opts.side != cfg.side:
            raise InputError(f"this keypoint-fusion model was trained on {cfg.side} hands, not --side "
                             f"{opts.side}", checkpoint)

    def redetect(self, view: int) -> np.ndarray | None:
        """A fresh crop box for ``view`` from the detector on the current frame (tracking was lost)."""
        if self._images is None:
            return None
        found = select_hand(self.detector.detect(self._images[view]), self.opts.side)
        return None if found is None else found.crop_box(self.tracker.spec.box_scale)

    def predict(self, images: list[np.ndarray], boxes: np.ndarray, mesh: bool = True
                ) -> dict[str, np.ndarray]:
        c = self.cams
        p = self.predictor.predict_frames(images, boxes, c.K, c.dist, c.cam_from_world, mesh=mesh)
        return p.numpy(0)

    def fuse(self, f: int, images: list[np.ndarray]) -> dict[str, np.ndarray]:
        """Keypoint-fusion frame: the detector in every view, the detections fused by the network; with a
        rig the hand in the world frame and the DLT of the detections (see the module docstring)."""
        side, c = self.opts.side, self.cams
        dets = detect_views(self.detector, images, None if self.box_file is None else self.box_file[f],
                            side=side)
        pts, conf = stack_detections(dets, side)
        cfw = c.cam_from_world
        K = c.K if (cfw is not None or self.fusion.config.use_camera) else None
        hands = fuse_keypoints(self.fusion, pts, conf, K, None if K is None else c.dist, cfw,
                               hand_model=self.hand_model, device=self.device,
                               joints_3d=stack_joints_3d(dets)).numpy(0)
        res = {"joints_2d": pts, "boxes": detection_boxes(dets), "joints_rel": hands["joints_rel"],
               "views_found": hands["view_mask"]}
        if cfw is not None:
            res["joints"] = hands["joints"]
            res["joints_dlt"] = triangulate_joints(pts, conf, c.K, c.dist, cfw, method="dlt",
                                                   refine=False).joints_world
        if "vertices" in hands:
            res["vertices"] = hands["vertices"]
        return res

    def detect(self, f: int, images: list[np.ndarray]) -> dict[str, np.ndarray]:
        """Detector-only frame: per-view 2D; with a rig the triangulated hand (NaN where incomplete)."""
        side = self.opts.side
        dets = detect_views(self.detector, images, None if self.box_file is None else self.box_file[f],
                            side=side)
        j2d, _ = stack_detections(dets)
        v = len(images)
        res = {"joints_2d": j2d, "boxes": detection_boxes(dets), "joints_rel": np.full((21, 3), np.nan)}
        if self.cams.rig is None:
            return res
        hand = triangulate_detections(dets, self.cams.rig, side=side)
        res["joints"] = hand.joints_world
        wrist = hand.joints_world[WRIST]
        res["joints_rel"] = (hand.joints_world - wrist) @ self.cams.cam_from_world[0][:3, :3].T
        if self.hand_model is not None:
            joints = torch.as_tensor(hand.joints_world if hand.complete else np.full((21, 3), np.nan))[None]
            res["vertices"] = mesh_of(self.hand_model, joints)[0].double().numpy()
        res["views_found"] = np.array([d is not None for d in dets]) if v else np.zeros(0, bool)
        return res

    def boxes_for(self, f: int, images: list[np.ndarray], current: np.ndarray | None) -> np.ndarray:
        if self.box_file is not None:
            return self.box_file[f]
        if current is not None:
            return current
        boxes = centre_boxes(self.source.image_sizes)
        if self.detector is not None:  # the detector's boxes where it finds the hand
            found = detection_boxes(detect_views(self.detector, images, side=self.opts.side),
                                    self.tracker.spec.box_scale)
            ok = np.isfinite(found).all(-1)
            boxes[ok] = self.tracker.clamp(found[ok]) if ok.any() else boxes[ok]
            if ok.all():
                return boxes
        for _ in range(self.opts.first_frame_refine):
            pre = self.predict(images, boxes, mesh=False)
            boxes = self.tracker.clamp(self.predictor.spec.boxes(pre["joints_2d"]))
        return boxes

    def frame(self, f: int, images: list[np.ndarray], current: np.ndarray | None, videos: Videos | None
              ) -> tuple[dict[str, np.ndarray], np.ndarray | None]:
        """Predict and write one frame; returns its arrays and the next frame's tracked boxes."""
        self._images = images
        nxt = None
        if self.fusion is not None:
            res = self.fuse(f, images)
        elif self.predictor is None:
            res = self.detect(f, images)
        else:
            boxes = self.boxes_for(f, images, current)
            res = self.predict(images, boxes)
            if self.box_file is None:
                nxt = self.tracker.next_boxes(res["joints_2d"], boxes, res["joints_rel"])
        stage = self.folder.stage
        if self.opts.meshes and np.isfinite(res.get("vertices", np.nan)).all():
            export_mesh(res["vertices"], self.faces, stage / "meshes" / f"{f:06d}")
        if self.opts.pictures or videos is not None:
            pics = frame_pictures(images, res, self.faces, self.cams)
            if self.opts.pictures:
                write_pictures(stage / "pictures", f, self.source.names, pics)
            if videos is not None:
                videos.add(pics)
        return res, nxt

    def run(self) -> dict[str, Any]:
        try:
            summary = self._run()
        except BaseException:
            self.folder.abort()
            raise
        finally:
            if self.detector is not None:
                self.detector.close()
        self.folder.commit()
        return summary

    def _run(self) -> dict[str, Any]:
        src, opts = self.source, self.opts
        videos = Videos(self.folder.stage / "videos", src.names, opts.fps) if opts.videos else None
        rows: list[dict[str, np.ndarray] | None] = []
        skipped: list[dict[str, Any]] = []
        current = None
        try:
            for f, images in tqdm(src.frames(), total=src.num_frames, desc="infer", unit="frame",
                                  disable=not opts.progress):
                if isinstance(images, InputError):
                    if opts.on_bad_frame == "stop":
                        raise images
                    skipped.append({"frame": f, "error": str(images)})
                    rows.append(None)
                    continue
                res, current = self.frame(f, images, current, videos)
                rows.append(res)
        finally:
            if videos is not None:
                videos.close()
        arrays = self.collect(rows)
        np.savez(self.folder.stage / "predictions.npz", **arrays)
        summary = {"frames": src.num_frames, "views": src.names, "out": str(self.folder.out),
                   "predictions": str(self.folder.out / "predictions.npz"),
                   "absolute": self.cams.cam_from_world is not None, "skipped_frames": skipped,
                   "tracking": dict(self.tracker.events), "side": opts.side, "frame": str(arrays["frame"]),
                   "focal_length_guessed": self.cams.guessed, "detector": opts.detector,
                   "network": self.predictor is not None or self.fusion is not None,
                   "model": self.model_kind(), "frames_with_3d": int(np.isfinite(
                       arrays["joints"]).all((-1, -2)).sum())}
        write_summary(self.folder.stage / "summary.json", summary)
        return summary

    def model_kind(self) -> str:
        """What ran: "handmvnet", "keypoint_fusion" or "detector" (alone)."""
        return "handmvnet" if self.predictor is not None else "keypoint_fusion" if self.fusion else "detector"

    def collect(self, rows: list[dict[str, np.ndarray] | None]) -> dict[str, np.ndarray]:
        """Per-frame arrays stacked (skipped frames as NaN rows) plus names and frame tags."""
        good = next((r for r in rows if r is not None), None)
        if good is None:
            raise InputError("no frame could be read", self.source.root)
        arrays: dict[str, np.ndarray] = {}
        for key in ARRAY_KEYS:
            if key in good:
                blank = np.full_like(good[key], np.nan)
                arrays[key] = np.stack([blank if r is None else r[key] for r in rows]).astype(np.float32)
        arrays["frame_ok"] = np.array([r is not None for r in rows])
        absolute = self.cams.cam_from_world is not None
        if not absolute:
            arrays["joints"] = arrays["joints_rel"]
        arrays["frame"] = np.array("world" if absolute else "view0_root_relative")
        arrays["camera_names"] = np.array(self.source.names)
        arrays["frame_names"] = np.array(self.source.frame_names())
        arrays["side"] = np.array(self.opts.side)
        if "vertices" in arrays and self.faces is not None:
            arrays["faces"] = self.faces.astype(np.int32)
        return arrays


def run_inference(checkpoint: str | Path, input: str | Path, out: str | Path, **options: Any
                  ) -> dict[str, Any]:
    """What ``handmvnet infer`` does (``options``: the fields of :class:`InferOptions`); returns the
    summary also written to ``OUT/summary.json``."""
    return InferRun(checkpoint, input, out, InferOptions(**options)).run()
