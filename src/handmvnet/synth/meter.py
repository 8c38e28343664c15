r"""Realism meter: how well a detector nobody here trained (MediaPipe Hands) finds the rendered hands.

Every view of a native dataset in which the whole hand is labelled inside the image (all 21 joints in
front of the camera and inside it, :func:`handmvnet.data.native_adapter.labelled_inside`) counts. The
detector runs on the full image and :func:`handmvnet.detectors.select_hand` picks its hand of the
dataset's side; the view is **found** when that hand's joint box overlaps the labelled joints' box with
IoU ≥ :data:`MIN_IOU` (a hand found elsewhere in the picture, e.g. in a background photograph, is a
miss). Reported (:class:`MeterResult`):

* detection rate: found / views with the whole hand;
* 2D error (px) over the found views: the median of all their joint errors, the median of the per-view
  medians, and the median of each joint (a systematic part: MediaPipe puts the knuckles a few
  millimetres nearer the wrist than the open template's MCP joints; docs/native_format.md measures it);
* the same two figures over the views where the whole hand is also **unhidden**: at least
  :data:`MIN_UNHIDDEN` of the hand mesh's vertices fall on hand pixels of the stored mask
  (:func:`unhidden_fraction`; the vertices on the far side of the hand fall on its own pixels, so only
  what another object hides counts), which leaves out the views where a held object covers the hand.
  NaN when the set has no masks or vertices (``--no-masks``, ``--no-vertices``);
* the 2D error relative to the hand's size in the view (median over the found views of the view's median
  error over the labelled joints' box diagonal), and the median over the joints whose landmark
  definitions are unambiguous (wrist, MCP, PIP and DIP joints of the fingers, the thumb's MCP and IP:
  :data:`AGREED_JOINTS`), which leaves out MediaPipe's thumb CMC and the four fingertips, the joints
  whose placement in a hand model is a convention;
* MediaPipe-DLT: each sample's selected detections in every view (found or not, as the baseline uses
  them) triangulated by the same weighted DLT as ``handmvnet baseline mediapipe-dlt``, MPJPE (mm) over the
  samples with all 21 joints triangulated, and that coverage.

With ``search="labels"`` (``--search labels``) the detector looks only inside a crop around the labelled
hand (twice its extent, as a tracker's crop):
what is left of the misses is then the look of the hand, not the size of the hand in the frame. With
``search="tracked"`` (``--search tracked``) every view is seen as a live camera sees a hand it already
holds: MediaPipe's tracker crops the hand from its own landmarks of a first pass instead of from the palm
detector's box (``MediaPipeHandDetector.detect_tracked``); that separates the landmark model's error from
the palm detector's crop.

Python: ``measure(root, detector)``; command line: ``handmvnet synth-meter --data DIR``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

#: Box overlap (IoU) from which a detection is the labelled hand.
MIN_IOU = 0.3
#: Fraction of the hand's vertices on its own mask pixels from which a view's hand counts as unhidden.
MIN_UNHIDDEN = 0.9
#: MANO21 joints whose MediaPipe landmark means the same anatomical point: the wrist, the thumb's MCP and
#: IP, each finger's MCP, PIP and DIP (not the thumb CMC, 1, nor the tips 4, 8, 12, 16, 20).
AGREED_JOINTS = (0, 2, 3, 5, 6, 7, 9, 10, 11, 13, 14, 15, 17, 18, 19)
#: Where the detector looks (see :func:`measure`).
SEARCHES = ("image", "labels", "tracked")
#: MANO21 index of the middle finger's MCP (the wrist → middle-MCP direction points into the hand).
MIDDLE_MCP = 9


@dataclass
class MeterResult:
    """The meter's figures (see the module docstring); ``per_joint_px`` (21,) MANO21 order."""

    samples: int
    views: int
    views_whole_hand: int
    found: int
    detection_rate: float
    median_2d_px: float
    median_view_2d_px: float
    per_joint_px: list[float]
    dlt_mpjpe_mm: float
    dlt_samples: int
    views_unhidden: int = 0
    found_unhidden: int = 0
    detection_rate_unhidden: float = float("nan")
    median_2d_px_unhidden: float = float("nan")
    median_2d_agreed_px: float = float("nan")
    median_view_2d_rel: float = float("nan")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def table(self, name: str = "") -> str:
        """A Markdown table of the headline figures."""
        head = ("| set | views (whole hand) | detection rate | 2D median px | 2D median of view medians px "
                "| MediaPipe-DLT MPJPE mm (coverage) |")
        row = (f"| {name} | {self.views_whole_hand} of {self.views} | {self.detection_rate:.1%} | "
               f"{self.median_2d_px:.1f} | {self.median_view_2d_px:.1f} | {self.dlt_mpjpe_mm:.1f} "
               f"({self.dlt_samples}/{self.samples}) |")
        lines = [head, "|---|---|---|---|---|---|", row]
        if self.views_unhidden:
            lines.append(f"| {name} (hand unhidden) | {self.views_unhidden} of {self.views} | "
                         f"{self.detection_rate_unhidden:.1%} | {self.median_2d_px_unhidden:.1f} | | |")
        return "\n".join(lines)

    def notes(self) -> str:
        """One line on the 2D error's parts: joints of unambiguous definition, relative to the hand."""
        return (f"2D median over the joints of agreed definition (no thumb CMC, no tips): "
                f"{self.median_2d_agreed_px:.1f} px; per-view median / hand box diagonal: "
                f"{self.median_view_2d_rel:.3f}")


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two xyxy boxes (4,)."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    inter = max(w, 0.0) * max(h, 0.0)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


def measure(root: str | Path, detector: Any, max_samples: int | None = None, side: str | None = None,
            progress: bool = False, search: str = "image") -> MeterResult:
    """The meter's figures for ``detector`` (a :class:`~handmvnet.detectors.HandDetector`) on the first
    ``max_samples`` samples (None: all) of the native dataset ``root``; ``side`` None = the dataset's.

    ``search`` "image": the detector searches the whole image (the headline figure); "labels": only
    a square crop of twice the labelled joints' extent, which separates "is this a hand"
    from "can the full-image palm detector find a hand this small"; "tracked": the whole image through
    the detector's ``detect_tracked`` (MediaPipe's tracking crop on a still frame)."""
    from tqdm import tqdm

    from ..data.native import list_samples, read_meta, read_sample
    from ..data.native_adapter import labelled_inside
    from ..detectors import select_hand, stack_detections, triangulate_joints
    from ..detectors.base import tight_box

    if search not in SEARCHES:
        raise ValueError(f"search must be one of {SEARCHES}, got {search!r}")
    if search == "tracked" and not hasattr(detector, "detect_tracked"):
        raise ValueError(f"search='tracked' needs a detector with a tracker (MediaPipe), got "
                         f"{type(detector).__name__}")
    side = side or read_meta(root).get("hand_side", "right")
    ids = list_samples(root)[: max_samples or None]
    views = whole = 0
    errors, view_medians, view_rel, mpjpe, unhidden_found = [], [], [], [], []
    unhidden_views = 0
    for sid in tqdm(ids, desc="meter", unit="sample", disable=not progress):
        s = read_sample(root, sid, masks=True, depths=False)
        inside = labelled_inside(s).astype(bool).all(-1)  # (V,) the whole hand in view
        unhidden = unhidden_fraction(s)  # (V,) or None
        if search == "tracked":
            chosen = [select_hand(detector.detect_tracked(img), side) for img in s["images"]]
        else:
            boxes = [_search_box(j) if search == "labels" else None for j in s["joints_2d"]]
            chosen = [select_hand(detector.detect(img, box), side) for img, box in zip(s["images"], boxes)]
        views += len(chosen)
        for v, det in enumerate(chosen):
            if not inside[v]:
                continue
            whole += 1
            clear = unhidden is not None and unhidden[v] >= MIN_UNHIDDEN
            unhidden_views += int(clear)
            truth = s["joints_2d"][v].astype(np.float64)
            box = tight_box(truth)
            if det is not None and box_iou(det.box, box) >= MIN_IOU:
                err = np.linalg.norm(det.joints_2d - truth, axis=1)  # (21,)
                errors.append(err)
                view_medians.append(float(np.median(err)))
                view_rel.append(view_medians[-1] / max(float(np.hypot(*(box[2:] - box[:2]))), 1e-9))
                if clear:
                    unhidden_found.append(err)
        pts, conf = stack_detections(chosen, side)
        if (conf.max(1) > 0).sum() >= 2:
            f64 = {k: s[k].astype(np.float64) for k in ("intrinsics", "dist", "cam_from_world")}
            t = triangulate_joints(pts, conf, f64["intrinsics"], f64["dist"], f64["cam_from_world"],
                                   method="dlt", refine=False)
            if np.isfinite(t.joints_world).all():
                mpjpe.append(float(np.linalg.norm(t.joints_world - s["joints_world"], axis=1).mean() * 1000))
    err = np.stack(errors) if errors else np.full((0, 21), np.nan)
    clear_err = np.stack(unhidden_found) if unhidden_found else np.full((0, 21), np.nan)
    return MeterResult(
        samples=len(ids), views=views, views_whole_hand=whole, found=len(errors),
        detection_rate=len(errors) / max(whole, 1), median_2d_px=_median(err.ravel()),
        median_view_2d_px=_median(view_medians),
        per_joint_px=[_median(err[:, j]) for j in range(21)],
        dlt_mpjpe_mm=float(np.mean(mpjpe)) if mpjpe else float("nan"), dlt_samples=len(mpjpe),
        views_unhidden=unhidden_views, found_unhidden=len(unhidden_found),
        detection_rate_unhidden=len(unhidden_found) / unhidden_views if unhidden_views else float("nan"),
        median_2d_px_unhidden=_median(clear_err.ravel()),
        median_2d_agreed_px=_median(err[:, list(AGREED_JOINTS)].ravel()),
        median_view_2d_rel=_median(view_rel))


def unhidden_fraction(sample: dict[str, Any], tolerance_px: int = 1) -> np.ndarray | None:
    """(V,) the fraction of a sample's hand vertices that project onto hand pixels of its mask, among
    those projecting inside the image (1 = nothing hides the hand; NaN where none does); None without
    ``vertices_world`` or masks.

    A vertex on the far side of the hand lands on the hand's own pixels, so self-occlusion does not
    count; a vertex behind another object (the held one, the forearm, a standing object) lands on that
    object's pixels. Only the vertices on the fingers' side of the wrist count (the plane through the
    wrist joint normal to the wrist → middle-MCP direction): the stub of a mesh behind the wrist lies
    inside the forearm, which rightly covers it. The mask is grown by ``tolerance_px`` pixels so that
    silhouette vertices, which project onto the boundary, count as on it."""
    import cv2
    import torch

    from ..geometry import crops
    from ..geometry.projection import project_points, transform_points

    verts, masks = sample.get("vertices_world"), sample.get("masks")
    if verts is None or masks is None or any(m is None for m in masks):
        return None
    verts = np.asarray(verts, np.float64)
    joints = sample.get("joints_world")
    if joints is not None:
        joints = np.asarray(joints, np.float64)
        verts = verts[(verts - joints[0]) @ (joints[MIDDLE_MCP] - joints[0]) >= 0.0]
    cfw = torch.from_numpy(np.asarray(sample["cam_from_world"], np.float64))
    pts = torch.from_numpy(verts)[None].expand(len(cfw), -1, -1)
    cam = transform_points(cfw, pts)  # (V, N, 3)
    uv = project_points(cam, torch.from_numpy(np.asarray(sample["intrinsics"], np.float64)),
                        torch.from_numpy(np.asarray(sample["dist"], np.float64))).numpy()
    kernel = np.ones((2 * tolerance_px + 1,) * 2, np.uint8)
    out = np.full(len(masks), np.nan)
    for v, m in enumerate(masks):
        grown = cv2.dilate((np.asarray(m) > 0).astype(np.uint8), kernel) > 0
        h, w = grown.shape
        ok = (cam[v, :, 2].numpy() > 0) & crops.inside(uv[v], np.array([w, h], np.float64))
        if ok.any():
            # pixel centres lie at integer coordinates (handmvnet.geometry.crops)
            px = np.clip(np.floor(uv[v][ok] + 0.5).astype(np.int64), 0, [w - 1, h - 1])
            out[v] = float(grown[px[:, 1], px[:, 0]].mean())
    return out


def _search_box(joints_2d: np.ndarray) -> np.ndarray:
    """(4,) the crop a tracker would search for a hand with labelled joints (21, 2) px: the square of
    twice their larger extent (:meth:`handmvnet.detectors.HandDetection.crop_box`'s convention; the palm
    detector needs the margin)."""
    import torch

    from ..geometry.crops import square_box_from_points

    return square_box_from_points(torch.from_numpy(np.asarray(joints_2d, np.float64)), scale=2.0).numpy()


def _median(x: Sequence[float] | np.ndarray) -> float:
    x = np.asarray(x, np.float64)
    return float(np.median(x)) if x.size else float("nan")
