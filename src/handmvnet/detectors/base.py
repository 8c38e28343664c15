r"""The 2D hand detector contract: one image (optionally a box in it) → every hand found, in MANO21 order.

Symbols: J = 21 joints (MANO21 order, :mod:`handmvnet.skeleton`), V views. 2D points are (x, y) full-image
pixels with pixel (i, j)'s centre at (i, j) (:mod:`handmvnet.geometry.crops` owns that convention); boxes
are xyxy in the same pixels.

A detector implements :class:`HandDetector`: ``detect(image, box=None)`` returns a list of
:class:`HandDetection` (possibly empty), best first. ``box`` restricts the search to a region (the
image is cropped to a square around it and the result mapped back), which is how a tracker re-finds a
hand it lost sight of, or how a small hand far from the camera is found at all.

Handedness: :attr:`HandDetection.side` is what the hand *is* ("right" / "left") in the image as given,
whatever convention the implementation's model reports in (MediaPipe's legacy solution assumed a mirrored
selfie image and called a right hand "Left"; its Tasks API does not). :func:`select_hand` picks the hand
of the side asked for.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..skeleton import NUM_JOINTS

SIDES = ("right", "left")


@dataclass(frozen=True)
class HandDetection:
    """One hand found in one image.

    Attributes:
        joints_2d: (J, 2) float64 full-image pixels (x, y), MANO21 order. Points may lie outside the image
            (the detector extrapolated them).
        confidence: (J,) float64 in [0, 1], per joint; 0 = do not use this joint.
        side: "right" or "left": what the hand really is (already normalised, see the module docstring).
        side_score: probability in [0.5, 1] that ``side`` is right (the detector's handedness score).
        score: hand-level confidence in [0, 1] (implementation-defined; higher is better).
        box: (4,) float64 xyxy pixels, the tight bounding box of ``joints_2d``.
        joints_3d: (J, 3) float64 metres or None: the detector's own metric 3D hand where it gives one
            (MediaPipe's world landmarks), in the camera's axes (x right, y down, z away from the camera),
            origin wherever the detector puts it (MediaPipe: the hand's approximate centre). Its shape,
            not its position, is the information.
    """

    joints_2d: np.ndarray
    confidence: np.ndarray
    side: str
    side_score: float
    score: float
    box: np.ndarray
    joints_3d: np.ndarray | None = None

    def __post_init__(self) -> None:
        j = np.asarray(self.joints_2d, np.float64)
        c = np.asarray(self.confidence, np.float64)
        if j.shape != (NUM_JOINTS, 2) or c.shape != (NUM_JOINTS,):
            raise ValueError(f"a HandDetection needs joints_2d ({NUM_JOINTS}, 2) and confidence "
                             f"({NUM_JOINTS},), got {j.shape} and {c.shape}")
        if self.side not in SIDES:
            raise ValueError(f"side must be one of {SIDES}, got {self.side!r}")
        object.__setattr__(self, "joints_2d", j)
        object.__setattr__(self, "confidence", c)
        object.__setattr__(self, "box", np.asarray(self.box, np.float64).reshape(4))
        if self.joints_3d is not None:
            w = np.asarray(self.joints_3d, np.float64)
            if w.shape != (NUM_JOINTS, 3):
                raise ValueError(f"joints_3d must be ({NUM_JOINTS}, 3), got {w.shape}")
            object.__setattr__(self, "joints_3d", w)

    def probability_of(self, side: str) -> float:
        """Probability that this hand is ``side`` according to the detector's handedness score."""
        return self.side_score if side == self.side else 1.0 - self.side_score

    def crop_box(self, scale: float = 2.0) -> np.ndarray:
        """(4,) square box xyxy px around the joints, side = ``scale`` × their larger extent: the crop
        convention the networks are trained with (:func:`handmvnet.geometry.crops.square_box_from_points`)."""
        from ..geometry.crops import square_box_from_points

        return square_box_from_points(torch.from_numpy(self.joints_2d), scale=scale).numpy()


def tight_box(joints_2d: np.ndarray) -> np.ndarray:
    """(4,) xyxy bounding box of points (J, 2)."""
    return np.concatenate([joints_2d.min(0), joints_2d.max(0)])


class HandDetector(ABC):
    """A 2D hand keypoint detector (see the module docstring). Implementations may hold native resources:
    use them as context managers or call :meth:`close`."""

    #: name used on the command line (``--detector NAME``)
    name: str = "base"

    @abstractmethod
    def detect(self, image: np.ndarray, box: np.ndarray | Sequence[float] | None = None
               ) -> list[HandDetection]:
        """Every hand found in ``image`` (H, W, 3) uint8 RGB, best first; inside ``box`` (4,) xyxy px only
        when given. Returns an empty list when there is none."""

    def close(self) -> None:  # noqa: B027 - optional for detectors without native resources
        """Release native resources (idempotent)."""

    def __enter__(self) -> HandDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def select_hand(detections: Sequence[HandDetection], side: str | None = "right", strict: bool = False
                ) -> HandDetection | None:
    """The detection to use for a hand of ``side``, or None.

    The hand most likely to be ``side`` (highest :meth:`HandDetection.probability_of`, then the higher
    ``score``) is chosen. With ``strict`` a hand reported as the other side is never returned; without it
    (the default) a lone hand of the other side is still returned, because on a single-hand scene the
    handedness score is the less reliable of the two facts (measured on renders: a right hand is called
    "left" in about a third of the views where it is found). ``side=None``: the best-scoring hand.
    """
    if not detections:
        return None
    if side is None:
        return max(detections, key=lambda d: d.score)
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES} or None, got {side!r}")
    pool = [d for d in detections if d.side == side] if strict else list(detections)
    if not pool:
        return None
    return max(pool, key=lambda d: (d.probability_of(side), d.score))


def detect_views(detector: HandDetector | Sequence[HandDetector], images: Sequence[np.ndarray],
                 boxes: np.ndarray | Sequence | None = None, side: str | None = "right",
                 strict: bool = False) -> list[HandDetection | None]:
    """One detection (or None) per view: ``detector`` on each image (inside ``boxes[v]`` where given and
    finite), then :func:`select_hand`.

    Args:
        detector: one detector for all views, or one per view (stateful detectors, e.g. video tracking).
        images: V uint8 (H, W, 3) RGB images.
        boxes: (V, 4) xyxy px or None; a row with a NaN means "search the whole image" for that view.
        side, strict: see :func:`select_hand`.
    """
    dets = list(detector) if isinstance(detector, Sequence) else [detector] * len(images)
    if len(dets) != len(images):
        raise ValueError(f"{len(dets)} detectors for {len(images)} views")
    if boxes is not None:
        boxes = np.asarray(boxes, np.float64)
        if boxes.shape != (len(images), 4):
            raise ValueError(f"boxes must be ({len(images)}, 4), got {boxes.shape}")
    out: list[HandDetection | None] = []
    for v, img in enumerate(images):
        box = None if boxes is None or not np.isfinite(boxes[v]).all() else boxes[v]
        out.append(select_hand(dets[v].detect(img, box), side, strict))
    return out


def stack_detections(detections: Sequence[HandDetection | None], side: str | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per-view detections → points (V, J, 2) image px (NaN for a view without one) and confidences (V, J)
    (0 there): the arrays the triangulation and the networks take.

    With ``side``, each view's confidences are multiplied by the probability that its hand is ``side``
    (:meth:`HandDetection.probability_of`): a hand the detector takes for the other side is more often a
    poor fit (measured on renders: median 2D error 21 px against 12 px), so it counts less.
    """
    v = len(detections)
    pts = np.full((v, NUM_JOINTS, 2), np.nan)
    conf = np.zeros((v, NUM_JOINTS))
    for i, d in enumerate(detections):
        if d is not None:
            pts[i] = d.joints_2d
            conf[i] = d.confidence * (1.0 if side is None else d.probability_of(side))
    return pts, conf


def stack_joints_3d(detections: Sequence[HandDetection | None]) -> np.ndarray:
    """(V, J, 3) the detectors' own metric 3D hands (:attr:`HandDetection.joints_3d`), NaN for a view
    without a detection or without one: what a keypoint-fusion model with ``use_world`` takes."""
    out = np.full((len(detections), NUM_JOINTS, 3), np.nan)
    for i, d in enumerate(detections):
        if d is not None and d.joints_3d is not None:
            out[i] = d.joints_3d
    return out


def detection_boxes(detections: Sequence[HandDetection | None], scale: float = 2.0) -> np.ndarray:
    """(V, 4) crop boxes (:meth:`HandDetection.crop_box`) of per-view detections; NaN rows where None."""
    out = np.full((len(detections), 4), np.nan)
    for i, d in enumerate(detections):
        if d is not None:
            out[i] = d.crop_box(scale)
    return out
