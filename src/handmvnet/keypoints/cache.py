r"""A real detector's detections of rendered samples, with their labels, as training batches.

The generated batches (:mod:`.generator`) draw the detector's errors from a few numbers
(:mod:`.error_model`); those numbers reproduce how large the errors are, not which hands the detector
gets wrong how (MediaPipe on renders returns hands too small, wrists moved towards the fingers, finger
bends pulled towards typical ones: a function of the hand it returns, which a network can learn from its
real detections, docs/keypoint_fusion.md). A *detection cache* is the real thing: a detector run on
every view of rendered samples, saved with the samples' true joints and cameras, so training can mix
real detections into its batches (``generator.detections`` in
``configs/keypoint_fusion_mediapipe.yaml``). It is written by::

    handmvnet synth --out train8 --rig random --views 8 --image-size 640x480 --samples 800 --seed 1600 \
        --split-fractions 0,0,1 --no-masks --no-vertices
    handmvnet keypoints detect --data train8 --out train8/detections.npz   # the cache (and detections)

(``keypoints detect --detections FILE`` attaches the labels to detections made earlier, e.g. by
``handmvnet baseline``.) Never write one from an evaluation set.

File (``.npz``, no pickles): the detections file of :mod:`.data` (``keys``, ``joints_2d``, ``confidence``,
``detector``) plus ``joints_ref`` (N, J, 3) m, ``intrinsics`` (N, V, 3, 3), ``dist`` (N, V, 5),
``cam_from_ref`` (N, V, 4, 4) (view 0's camera frame → view v's) and ``image_size`` (N, V, 2) [W, H].

A cache batch (:func:`cache_batch`) has the keys and meaning of a generated one: each sample is a random
subset of its views in random order (the first becomes view 0; frames and joints re-expressed in it), so
one rendered sample gives many training inputs. A cache may also hold the detector's own 3D hands
(``joints_3d``, :mod:`.data`); a batch has them as ``joints_3d`` (NaN where a view has none).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from ..skeleton import NUM_JOINTS
from .data import Detections, Labels, _optional_arrays

#: The label arrays a cache holds on top of a detections file.
LABEL_KEYS = ("joints_ref", "intrinsics", "dist", "cam_from_ref", "image_size")


@dataclass
class DetectionCache:
    """Detections and labels of N samples of V views (module docstring), float64 arrays."""

    keys: list[str]
    joints_2d: np.ndarray
    confidence: np.ndarray
    joints_ref: np.ndarray
    intrinsics: np.ndarray
    dist: np.ndarray
    cam_from_ref: np.ndarray
    image_size: np.ndarray
    detector: str = ""
    joints_3d: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def num_views(self) -> int:
        return int(self.joints_2d.shape[1])

    @property
    def found(self) -> np.ndarray:
        """(N, V) bool: the detector found the hand in that view."""
        return (np.isfinite(self.joints_2d).all(-1) & (self.confidence > 0)).any(-1)


def save_detection_cache(path: str | Path, labels: Labels, det: Detections) -> Path:
    """Write the detections of a split together with its labels (module docstring)."""
    if det.keys[: len(labels)] != labels.keys or det.joints_2d.shape[1] != labels.num_views:
        raise InputError("the detections are not those of this split (keys or views differ)", path)
    n = len(labels)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = _optional_arrays(det, n)
    np.savez_compressed(
        path,
        keys=np.array(labels.keys, dtype=str),
        joints_2d=det.joints_2d[:n],
        confidence=det.confidence[:n],
        detector=np.array(det.detector),
        joints_ref=labels.joints_ref,
        intrinsics=labels.intrinsics,
        dist=labels.dist,
        cam_from_ref=labels.cam_from_ref,
        image_size=labels.image_size,
        **extra,
    )
    return path


def load_detection_cache(path: str | Path) -> DetectionCache:
    """Read and check a cache (module docstring); a bad file raises a one-line :class:`InputError`."""
    from ..io import load_npz
    from .data import load_detections

    data = load_npz(path, [], LABEL_KEYS)
    missing = [k for k in LABEL_KEYS if k not in data]
    if missing:
        raise InputError(
            f"no labels ({', '.join(missing)}): a detection cache is written by 'handmvnet keypoints detect'",
            path,
        )
    det = load_detections(path)
    n, v = det.joints_2d.shape[:2]
    arrays = {}
    for key, tail in (
        ("joints_ref", (NUM_JOINTS, 3)),
        ("intrinsics", (v, 3, 3)),
        ("dist", (v, 5)),
        ("cam_from_ref", (v, 4, 4)),
        ("image_size", (v, 2)),
    ):
        a = np.asarray(data[key])
        if a.dtype.kind not in "fiu":
            raise InputError(f"'{key}' must be numeric, got dtype {a.dtype}", path)
        if a.shape != (n, *tail):
            raise InputError(f"'{key}' must be {(n, *tail)} like its detections, got {a.shape}", path)
        if not np.isfinite(a).all():
            raise InputError(f"'{key}' has non-finite values", path)
        arrays[key] = a.astype(np.float64)
    if n == 0:
        raise InputError("it holds no samples", path)
    eye = np.abs(arrays["cam_from_ref"][:, 0] - np.eye(4)).max()
    if eye > 1e-4:
        raise InputError(f"'cam_from_ref' of view 0 must be the identity (off by {eye:.3g})", path)
    if not (arrays["intrinsics"][..., 0, 0] > 0).all() or not (arrays["image_size"] >= 1).all():
        raise InputError("non-positive focal lengths or image sizes", path)
    return DetectionCache(det.keys, det.joints_2d, det.confidence, detector=det.detector,
                          joints_3d=det.joints_3d, **arrays)


def load_caches(paths: list[str]) -> list[DetectionCache]:
    """:func:`load_detection_cache` of each path (the config's ``generator.detections``)."""
    return [load_detection_cache(p) for p in paths]


def cache_batch(
    caches: list[DetectionCache], rng: np.random.Generator, batch_size: int, num_views: int
) -> dict[str, Tensor]:
    """``batch_size`` samples drawn uniformly from all caches, each as ``num_views`` of its views in
    random order (module docstring); a sample with fewer views gets the rest as views without a
    detection (copies of its cameras). Keys and shapes of :meth:`.generator.KeypointBatchGenerator.batch`.
    """
    sizes = np.array([len(c) for c in caches])
    pick = rng.integers(0, sizes.sum(), batch_size)
    which = np.searchsorted(np.cumsum(sizes), pick, side="right")
    rows = pick - np.concatenate([[0], np.cumsum(sizes)[:-1]])[which]
    out: dict[str, list[np.ndarray]] = {
        k: [] for k in ("pts", "conf", "K", "dist", "cfr", "size", "joints", "world")
    }
    for ci, i in zip(which, rows):
        c = caches[int(ci)]
        vc = c.num_views
        if num_views <= vc:
            sel = rng.permutation(vc)[:num_views]
            have = np.ones(num_views, bool)
        else:
            sel = np.concatenate([rng.permutation(vc), rng.integers(0, vc, num_views - vc)])
            have = np.arange(num_views) < vc
        cfr = c.cam_from_ref[i, sel]  # view sel[v] ← old reference
        new_ref_from_old = cfr[0]
        cam_from_new = cfr @ np.linalg.inv(new_ref_from_old)
        pts = np.where(have[:, None, None], c.joints_2d[i, sel], np.nan)
        conf = np.where(have[:, None], c.confidence[i, sel], 0.0)
        out["pts"].append(pts)
        out["conf"].append(conf)
        out["K"].append(c.intrinsics[i, sel])
        out["dist"].append(c.dist[i, sel])
        out["cfr"].append(cam_from_new)
        out["size"].append(c.image_size[i, sel])
        out["joints"].append(c.joints_ref[i] @ new_ref_from_old[:3, :3].T + new_ref_from_old[:3, 3])
        nan = np.full((num_views, NUM_JOINTS, 3), np.nan)
        out["world"].append(nan if c.joints_3d is None else np.where(have[:, None, None], c.joints_3d[i, sel],
                                                                     np.nan))

    def t(key: str) -> Tensor:
        return torch.from_numpy(np.stack(out[key]).astype(np.float32))

    pts, conf = t("pts"), t("conf")
    found = (torch.isfinite(pts).all(-1) & (conf > 0)).any(-1)
    joints = t("joints")
    return {
        "joints_2d": pts,
        "confidence": conf,
        "intrinsics": t("K"),
        "dist": t("dist"),
        "cam_from_ref": t("cfr"),
        "image_size": t("size"),
        "joints_ref": joints,
        "joints_rel": joints - joints[:, :1],
        "valid": found.any(1),
        "found": found,
        "joints_3d": t("world"),
    }
