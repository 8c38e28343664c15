"""2D hand detectors and the triangulation of their detections into a 3D hand.

* :mod:`.base`: the contract: :class:`HandDetector` ``.detect(image, box=None)`` → :class:`HandDetection`
  (21 joints in image px, MANO21 order; per-joint confidence; the hand's real side; a box);
  :func:`select_hand`, :func:`detect_views` (one detection per view), :func:`stack_detections`.
* :mod:`.mediapipe_hands`: MediaPipe Hands (Tasks API), the ``mediapipe`` extra; :mod:`.bundle` builds
  and finds its model bundle (``handmvnet detector setup``).
* :mod:`.multiview`: :func:`triangulate_detections` / :func:`triangulate_joints` (confidence-weighted
  DLT or RANSAC over views, LM refinement with distortion) and :func:`detect_and_triangulate`.

:func:`build_detector` is the one place a detector name (``--detector NAME``) becomes a detector.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .base import (
    SIDES,
    HandDetection,
    HandDetector,
    detect_views,
    detection_boxes,
    select_hand,
    stack_detections,
    stack_joints_3d,
)
from .multiview import TriangulatedHand, detect_and_triangulate, triangulate_detections, triangulate_joints

#: Detector names accepted by :func:`build_detector`.
DETECTORS: tuple[str, ...] = ("mediapipe",)


def build_detector(name: str = "mediapipe", model: str | Path | None = None, **options: Any) -> HandDetector:
    """The detector called ``name`` with its model file (None = the set-up default) and options.

    Raises :class:`~handmvnet.errors.InputError` subclasses with one line when the name is unknown, the
    extra is not installed or the model is missing.
    """
    from ..errors import InputError

    if name == "mediapipe":
        from .mediapipe_hands import MediaPipeHandDetector

        return MediaPipeHandDetector(model=model, **options)
    raise InputError(f"unknown detector '{name}' (expected one of {', '.join(DETECTORS)})")


__all__ = [
    "DETECTORS", "SIDES", "HandDetection", "HandDetector", "TriangulatedHand", "build_detector",
    "detect_and_triangulate", "detect_views", "detection_boxes", "select_hand", "stack_detections",
    "stack_joints_3d",
    "triangulate_detections", "triangulate_joints",
]
