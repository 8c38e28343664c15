r"""MediaPipe Hands (Tasks API ``HandLandmarker``) as a :class:`~handmvnet.detectors.base.HandDetector`.

Needs the ``mediapipe`` extra (``pip install 'handmvnet[mediapipe]'``) and the model bundle
(``handmvnet detector setup``, or a ``hand_landmarker.task`` of your own); :mod:`mediapipe` is imported
only here, when a detector is built.

What MediaPipe gives and how it is turned into a :class:`HandDetection`:

* Landmarks: 21 points in MediaPipe's hand order, which *is* MANO21's order (wrist; thumb CMC, MCP, IP,
  tip = MANO21's thumb MCP, PIP, DIP, tip; then index, middle, ring, little, MCP → tip). Their x, y are
  normalised by the image width and height with 0 and 1 at the image's outer edges, so a full-image pixel
  is ``x·W − 0.5`` in the pixel-centre convention of :mod:`handmvnet.geometry.crops`.
* Handedness: the Tasks API's label is the hand's real side in the image as given (measured on renders of
  right and of left hands); the legacy ``mp.solutions.hands`` assumed a mirrored selfie image and reported
  the opposite. ``handedness="mirrored"`` swaps the label for input in that convention (e.g. a mirrored
  webcam feed), so :attr:`HandDetection.side` is always what the hand really is.
* Confidence: the Tasks result has no presence or per-landmark score (both are thresholded inside the
  task). ``score`` is the handedness score (a detected hand passed ``min_hand_presence_confidence``);
  per-joint ``confidence`` is 1 for joints inside the searched region and ``outside_confidence`` for
  joints the model extrapolated beyond it.
* Metric 3D: the Tasks result's world landmarks (metres, origin at the hand's approximate centre, the
  camera's axes) become :attr:`HandDetection.joints_3d`; the keypoint fusion can use their shape.
* Detection in a box: the square of side ``box_scale`` × the box's larger side around the box centre is
  cut out (zero padding outside the image) and resized to ``crop_size`` pixels, MediaPipe runs on that
  crop and the points are mapped back (:mod:`handmvnet.geometry.crops`). It finds hands too small for the
  full-image palm detector, whose input is 192 × 192 pixels for the whole frame.
"""

from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from ..errors import HandMvNetError, InputError
from ..skeleton import NUM_JOINTS
from .base import SIDES, HandDetection, HandDetector, tight_box
from .bundle import ModelMissingError, resolve_model

HANDEDNESS_CONVENTIONS = ("tasks", "mirrored")


class ExtraMissingError(HandMvNetError, ImportError):
    """An optional dependency (extra) is not installed."""


def import_mediapipe():
    """The :mod:`mediapipe` module, or :class:`ExtraMissingError` saying how to install it."""
    # MediaPipe's native code logs every model load at INFO level through glog; keep warnings only.
    os.environ.setdefault("GLOG_minloglevel", "2")
    try:
        import mediapipe as mp
        from mediapipe.tasks.python import vision  # noqa: F401  (the Tasks API, mediapipe >= 0.10.30)
    except ImportError as e:
        raise ExtraMissingError("the MediaPipe detector needs the 'mediapipe' extra: pip install "
                                f"'handmvnet[mediapipe]' ({e})") from None
    return mp


#: One redirection of descriptor 2 at a time (threads would tangle them); re-entrant because a detector's
#: ``__del__`` may close it, inside the block, while the same thread builds another.
_STDERR_LOCK = threading.RLock()


@contextlib.contextmanager
def native_info_filtered() -> Iterator[None]:
    """Drop the ``INFO:`` lines that native code writes to the process's stderr inside the block.

    MediaPipe >= 1.5 loads its models through LiteRT, which prints a dozen ``INFO:`` lines per detector
    straight to file descriptor 2 (no environment variable turns them off, unlike glog's). The block's
    descriptor 2, whatever Python's ``sys.stderr`` is, goes to a temporary file; afterwards every other
    line (warnings, errors) is written back.
    """
    with _STDERR_LOCK, tempfile.TemporaryFile() as tmp:
        if sys.stderr is not None:
            sys.stderr.flush()
        try:
            saved = os.dup(2)
        except OSError:  # no descriptor 2 (a detached process): nothing to filter
            yield
            return
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        finally:
            if sys.stderr is not None:
                sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            kept = [ln for ln in tmp.read().splitlines(keepends=True) if not ln.startswith(b"INFO: ")]
            if kept:
                os.write(2, b"".join(kept))


class MediaPipeHandDetector(HandDetector):
    """MediaPipe's palm detector + hand landmark model on one image at a time (see the module docstring).

    Args:
        model: a ``hand_landmarker.task`` bundle; None = the one ``handmvnet detector setup`` built.
        num_hands: most hands returned per image.
        min_detection_confidence, min_presence_confidence, min_tracking_confidence: MediaPipe's thresholds.
        handedness: "tasks" (labels are the real side) or "mirrored" (labels of a mirrored image).
        outside_confidence: per-joint confidence of a joint outside the searched region.
        crop_size, box_scale: the crop taken for detection in a box.
        mode: "image" (every call independent) or "video" (MediaPipe tracks the hand from the previous
            call; one detector per camera, frames in time order, full-image calls only).
        fps: frame rate of the timestamps that ``mode="video"`` feeds MediaPipe.
        cache: cache folder holding the bundle (default :func:`~handmvnet.detectors.bundle.cache_dir`).
    """

    name = "mediapipe"

    def __init__(self, model: str | Path | None = None, num_hands: int = 2,
                 min_detection_confidence: float = 0.5, min_presence_confidence: float = 0.5,
                 min_tracking_confidence: float = 0.5, handedness: str = "tasks",
                 outside_confidence: float = 0.5, crop_size: int = 256, box_scale: float = 1.25,
                 mode: str = "image", fps: float = 30.0, cache: str | Path | None = None):
        if handedness not in HANDEDNESS_CONVENTIONS:
            raise ValueError(f"handedness must be one of {HANDEDNESS_CONVENTIONS}, got {handedness!r}")
        if mode not in ("image", "video"):
            raise ValueError(f"mode must be 'image' or 'video', got {mode!r}")
        if num_hands < 1:
            raise ValueError(f"num_hands must be >= 1, got {num_hands}")
        self.model_path = resolve_model(model, cache)
        self.handedness, self.mode = handedness, mode
        self.outside_confidence = float(outside_confidence)
        self.crop_size, self.box_scale = int(crop_size), float(box_scale)
        self._frame_ms = 1000.0 / float(fps)
        self._frames = 0
        mp = import_mediapipe()
        from mediapipe.tasks.python import BaseOptions

        self._mp = mp
        self._options = dict(
            base_options=BaseOptions(model_asset_path=str(self.model_path)),
            num_hands=int(num_hands), min_hand_detection_confidence=float(min_detection_confidence),
            min_hand_presence_confidence=float(min_presence_confidence),
            min_tracking_confidence=float(min_tracking_confidence))
        self._landmarker = self._new_landmarker(mode)

    def _new_landmarker(self, mode: str):
        from mediapipe.tasks.python import vision

        running = vision.RunningMode.VIDEO if mode == "video" else vision.RunningMode.IMAGE
        try:
            with native_info_filtered():
                return vision.HandLandmarker.create_from_options(
                    vision.HandLandmarkerOptions(running_mode=running, **self._options))
        except (RuntimeError, ValueError) as e:
            first = (str(e).strip().splitlines() or ["unknown error"])[0]
            raise ModelMissingError(f"MediaPipe cannot load this hand model ({first})", self.model_path) \
                from None

    def close(self) -> None:
        lm = getattr(self, "_landmarker", None)
        if lm is not None:
            self._landmarker = None
            with native_info_filtered():
                lm.close()

    def __del__(self) -> None:  # MediaPipe's own finaliser fails at interpreter exit; close earlier
        try:
            self.close()
        except Exception:  # noqa: BLE001 - nothing useful to do while the interpreter shuts down
            pass

    # ---------------------------------------------------------------------------------------------
    def detect(self, image: np.ndarray, box: np.ndarray | Sequence[float] | None = None
               ) -> list[HandDetection]:
        if self._landmarker is None:
            raise RuntimeError("detector is closed")
        image = _check_image(image)
        if box is None:
            return self._run(image)
        if self.mode == "video":
            raise ValueError("detection in a box needs mode='image' (video mode tracks the whole frame)")
        box = np.asarray(box, np.float64).reshape(4)
        if not np.isfinite(box).all() or box[2] <= box[0] or box[3] <= box[1]:
            raise InputError(f"detection box must be finite xyxy with x1 > x0, y1 > y0, got {box.tolist()}")
        return self._run_in_box(image, box)

    def detect_tracked(self, image: np.ndarray) -> list[HandDetection]:
        """Every hand MediaPipe's tracker returns on ``image`` held still, best first.

        In video mode MediaPipe crops each frame's hand from the landmarks of the frame before, not from
        the palm detector's box. A fresh video-mode landmarker sees ``image`` twice: the palm detector
        finds the hand in the first pass, the second pass's crop comes from the first's landmarks. That is
        what a live camera gets once it holds the hand (:mod:`handmvnet.synth.meter`'s
        ``search="tracked"``); each call stands alone, whatever this detector's ``mode``."""
        if self._landmarker is None:
            raise RuntimeError("detector is closed")
        image = _check_image(image)
        mp_image = self._mp_image(image)
        landmarker = self._new_landmarker("video")
        try:
            landmarker.detect_for_video(mp_image, 0)
            result = landmarker.detect_for_video(mp_image, int(round(self._frame_ms)))
        finally:
            with native_info_filtered():
                landmarker.close()
        return self._detections(result, image.shape[:2])

    def _run_in_box(self, image: np.ndarray, box: np.ndarray) -> list[HandDetection]:
        import cv2
        import torch

        from ..geometry.crops import crop_from_img_affine, img_from_crop

        centre = (box[:2] + box[2:]) / 2
        half = (box[2:] - box[:2]).max() * self.box_scale / 2
        square = np.concatenate([centre - half, centre + half])
        s = self.crop_size
        affine = crop_from_img_affine(torch.from_numpy(square), s).numpy()
        crop = cv2.warpAffine(image, affine[:2], (s, s), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT)
        dets = self._run(crop)
        out = []
        sq = torch.from_numpy(square)
        for d in dets:
            pts = img_from_crop(torch.from_numpy(d.joints_2d), sq, s).numpy()
            out.append(HandDetection(pts, d.confidence, d.side, d.side_score, d.score, tight_box(pts),
                                     d.joints_3d))
        return out

    def _run(self, image: np.ndarray) -> list[HandDetection]:
        """MediaPipe on a whole (H, W, 3) image; detections in that image's pixels, best first."""
        mp_image = self._mp_image(image)
        if self.mode == "video":
            result = self._landmarker.detect_for_video(mp_image, int(round(self._frames * self._frame_ms)))
            self._frames += 1
        else:
            result = self._landmarker.detect(mp_image)
        return self._detections(result, image.shape[:2])

    def _mp_image(self, image: np.ndarray):
        """An (H, W, 3) uint8 RGB array as MediaPipe's ``mp.Image``."""
        return self._mp.Image(image_format=self._mp.ImageFormat.SRGB, data=np.ascontiguousarray(image))

    def _detections(self, result, shape: tuple[int, int]) -> list[HandDetection]:
        """A Tasks ``HandLandmarkerResult`` of an image of ``shape`` (H, W) as detections, best first."""
        h, w = shape
        dets = []
        world_all = list(getattr(result, "hand_world_landmarks", None) or [])
        for i, (landmarks, categories) in enumerate(zip(result.hand_landmarks, result.handedness)):
            if len(landmarks) != NUM_JOINTS or not categories:
                continue
            world = None
            if i < len(world_all) and len(world_all[i]) == NUM_JOINTS:
                world = np.array([[lm.x, lm.y, lm.z] for lm in world_all[i]], np.float64)
                if not np.isfinite(world).all():
                    world = None
            xy = np.array([[lm.x, lm.y] for lm in landmarks], np.float64)
            pts = xy * np.array([w, h]) - 0.5
            inside = ((xy >= 0) & (xy <= 1)).all(-1)
            conf = np.where(inside, 1.0, self.outside_confidence)
            label = str(categories[0].category_name or "").lower()
            if label not in SIDES:
                continue
            if self.handedness == "mirrored":
                label = "left" if label == "right" else "right"
            score = float(categories[0].score if categories[0].score is not None else 0.5)
            side_score = min(max(score, 0.5), 1.0)
            dets.append(HandDetection(pts, conf, label, side_score, side_score, tight_box(pts), world))
        dets.sort(key=lambda d: -d.score)
        return dets


def _check_image(image: np.ndarray) -> np.ndarray:
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise InputError(f"a detector takes uint8 (H, W, 3) RGB images, got {image.dtype} {image.shape}")
    return image
