r"""The labels of a rendered (or any) dataset split and a detector's per-view detections of it.

Symbols: N samples, V views, J = 21 joints. 3D in view 0's camera frame (the dataset schema's ``_ref``),
metres; 2D distorted full-image pixels.

Detections file (``detections.npz``, no pickles; the layout ``handmvnet baseline`` writes and reads, so
either command can reuse the other's): ``keys`` (N,) str, ``joints_2d`` (N, V, J, 2) float (NaN = not
found), ``confidence`` (N, V, J) (0 = not found), optional ``side`` (N, V) str ("" = not found),
``side_score`` (N, V), optional ``joints_3d`` (N, V, J, 3) m (the detector's own metric 3D hand in each
camera's axes, NaN where not found or not given: :attr:`handmvnet.detectors.HandDetection.joints_3d`),
``detector`` 0-d str.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..skeleton import NUM_JOINTS


@dataclass
class Labels:
    """True joints and cameras of N samples: ``keys``; ``joints_ref`` (N, J, 3); ``intrinsics``
    (N, V, 3, 3); ``dist`` (N, V, 5); ``cam_from_ref`` (N, V, 4, 4); ``image_size`` (N, V, 2) [W, H];
    ``vertices_ref`` (N, M, 3) or None."""

    keys: list[str]
    joints_ref: np.ndarray
    intrinsics: np.ndarray
    dist: np.ndarray
    cam_from_ref: np.ndarray
    image_size: np.ndarray
    vertices_ref: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def num_views(self) -> int:
        return int(self.intrinsics.shape[1])


@dataclass
class Detections:
    """Per-view detections of N samples: ``keys``; ``joints_2d`` (N, V, J, 2) px, NaN where not found;
    ``confidence`` (N, V, J), 0 there; ``side`` (N, V) str or None; ``detector`` a description;
    ``joints_3d`` (N, V, J, 3) the detector's metric 3D hands or None (module docstring)."""

    keys: list[str]
    joints_2d: np.ndarray
    confidence: np.ndarray
    side: np.ndarray | None = None
    detector: str = ""
    joints_3d: np.ndarray | None = None

    @property
    def found(self) -> np.ndarray:
        """(N, V) bool: the hand was found in that view."""
        return (np.isfinite(self.joints_2d).all(-1) & (self.confidence > 0)).any(-1)

    def subset(self, views: list[int]) -> Detections:
        """The same detections restricted to ``views`` (their order; the first becomes view 0)."""
        return Detections(
            self.keys,
            self.joints_2d[:, views],
            self.confidence[:, views],
            None if self.side is None else self.side[:, views],
            self.detector,
            None if self.joints_3d is None else self.joints_3d[:, views],
        )


def _dataset(data: str | Path, format: str, split: str, views: list[int] | None):
    from ..data.registry import build_dataset
    from ..errors import DatasetError

    if not Path(data).exists():
        raise DatasetError("dataset folder not found", data)
    return build_dataset(format, data, split, views=views)


def iter_samples(
    data: str | Path,
    format: str = "native",
    split: str = "test",
    views: list[int] | None = None,
    limit: int | None = None,
    shard: tuple[int, int] = (0, 1),
):
    """Raw samples (:mod:`handmvnet.data.schema`) of a split, the first ``limit`` ones; with ``shard``
    (k, n) only the k-th of n contiguous, nearly equal parts of them."""
    ds = _dataset(data, format, split, views)
    n = len(ds) if limit is None else min(limit, len(ds))
    if n == 0:
        raise InputError(f"split '{split}' has no samples", data)
    k, parts = shard
    for i in range(k * n // parts, (k + 1) * n // parts):
        yield ds.get_raw(i)


def labels_of(samples: list[dict[str, Any]]) -> Labels:
    """:class:`Labels` of raw samples (their images give the image sizes)."""
    verts = [s.get("vertices_ref") for s in samples]
    have_v = all(v is not None for v in verts) and len({np.shape(v) for v in verts}) == 1
    return Labels(
        keys=[str(s["key"]) for s in samples],
        joints_ref=np.stack([np.asarray(s["joints_ref"], np.float64) for s in samples]),
        intrinsics=np.stack([np.asarray(s["intrinsics"], np.float64) for s in samples]),
        dist=np.stack([np.asarray(s["dist"], np.float64) for s in samples]),
        cam_from_ref=np.stack([np.asarray(s["cam_from_ref"], np.float64) for s in samples]),
        image_size=np.stack([[[im.shape[1], im.shape[0]] for im in s["images"]] for s in samples]).astype(
            np.float64
        ),
        vertices_ref=np.stack([np.asarray(v, np.float64) for v in verts]) if have_v else None,
    )


def read_labels(
    data: str | Path,
    format: str = "native",
    split: str = "test",
    views: list[int] | None = None,
    limit: int | None = None,
) -> Labels:
    """:class:`Labels` of a dataset split (images are read for their sizes, then dropped)."""
    out = []
    for s in iter_samples(data, format, split, views, limit):
        s = dict(s)
        s["images"] = [np.empty((im.shape[0], im.shape[1], 0), np.uint8) for im in s["images"]]
        out.append(s)
    return labels_of(out)


def detect_split(
    detector: Any,
    data: str | Path,
    format: str = "native",
    split: str = "test",
    views: list[int] | None = None,
    limit: int | None = None,
    side: str | None = "right",
    progress: bool = True,
    workers: int = 1,
    model: str | Path | None = None,
) -> tuple[Labels, Detections]:
    """Run ``detector`` (a ``handmvnet.detectors.HandDetector``) on every view of a split, the whole image
    each time; returns the labels and the detections (the hand of ``side`` where several are found).

    ``workers`` > 1: ``detector`` is a detector's name (``handmvnet.detectors.build_detector``, ``model``
    its model file) built in that many processes, each on a contiguous part of the samples; the parts
    are joined in order, so the result is the one of a single process."""
    where = (data, format, split, views, limit)
    if workers > 1:
        rows, name = _detect_parallel(detector, model, where, side, workers)
    else:
        rows = _detect_rows(detector, where, side, progress)
        name = getattr(detector, "name", type(detector).__name__)
    return _assemble(rows, name)


def _detect_rows(detector: Any, where: tuple, side: str | None, progress: bool = False,
                 shard: tuple[int, int] = (0, 1)) -> list[tuple[dict, tuple]]:
    """Per sample of ``where`` = (data, format, split, views, limit), only its ``shard``
    (:func:`iter_samples`): the sample without its pixels and its row of detections
    (2D joints, confidences, sides, world joints; NaN, 0 and "" where a view has no hand)."""
    from tqdm import tqdm

    from ..detectors import detect_views

    rows = []
    data, format, split, views, limit = where
    for s in tqdm(iter_samples(data, format, split, views, limit, shard), desc="detecting", unit="sample",
                  disable=not progress):
        found = detect_views(detector, s["images"], None, side=side)
        row = (
            np.stack([f.joints_2d if f else np.full((NUM_JOINTS, 2), np.nan) for f in found]),
            np.stack([f.confidence if f else np.zeros(NUM_JOINTS) for f in found]),
            [f.side if f else "" for f in found],
            np.stack([f.joints_3d if f is not None and f.joints_3d is not None
                      else np.full((NUM_JOINTS, 3), np.nan) for f in found]),
        )
        s = dict(s)
        s["images"] = [np.empty((im.shape[0], im.shape[1], 0), np.uint8) for im in s["images"]]
        rows.append((s, row))
    return rows


def _assemble(rows: list[tuple[dict, tuple]], detector: str) -> tuple[Labels, Detections]:
    """The labels and detections of :func:`_detect_rows`' rows, in their order."""
    labels = labels_of([s for s, _ in rows])
    pts, conf, sides, world = (list(x) for x in zip(*(r for _, r in rows)))
    world = np.stack(world)
    det = Detections(labels.keys, np.stack(pts), np.stack(conf), np.array(sides, dtype=str), detector,
                     world if np.isfinite(world).any() else None)
    return labels, det


def _detect_shard(job: tuple) -> tuple[list[tuple[dict, tuple]], str]:
    """One worker of :func:`_detect_parallel`: its own detector on its shard."""
    from ..detectors import build_detector

    name, model, where, side, shard = job
    with build_detector(name, model=model) as det:
        return _detect_rows(det, where, side, shard=shard), getattr(det, "name", type(det).__name__)


def _detect_parallel(name: str, model: str | Path | None, where: tuple, side: str | None, workers: int
                     ) -> tuple[list[tuple[dict, tuple]], str]:
    """:func:`_detect_rows` of ``where`` in ``workers`` processes (spawned), each with its own detector
    ``name`` on a contiguous shard; the rows in order and the detector's name."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    data, format, split, views, limit = where
    n = len(_dataset(data, format, split, views))
    n = n if limit is None else min(n, limit)
    if n == 0:
        raise InputError(f"split '{split}' has no samples", data)
    workers = min(workers, n)
    jobs = [(name, model, where, side, (k, workers)) for k in range(workers)]
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        parts = list(pool.map(_detect_shard, jobs))
    return [r for rows, _ in parts for r in rows], parts[0][1]


def save_detections(path: str | Path, det: Detections) -> Path:
    """Write a detections file (module docstring)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    extra = _optional_arrays(det, len(det.keys))
    np.savez_compressed(
        path,
        keys=np.array(det.keys, dtype=str),
        joints_2d=det.joints_2d,
        confidence=det.confidence,
        detector=np.array(det.detector),
        **extra,
    )
    return path


def _optional_arrays(det: Detections, n: int) -> dict[str, np.ndarray]:
    """The optional arrays of a detections file (module docstring), first ``n`` samples."""
    extra = {}
    if det.side is not None:
        extra["side"] = np.asarray(det.side[:n]).astype(str)
    if det.joints_3d is not None:
        extra["joints_3d"] = np.asarray(det.joints_3d[:n], np.float32)
    return extra


def load_detections(path: str | Path, labels: Labels | None = None) -> Detections:
    """Read a detections file; with ``labels``, check it holds the same samples (keys) and views."""
    from ..io import load_npz

    d = load_npz(path, ["keys", "joints_2d", "confidence"], ["side", "detector", "joints_3d"])
    keys = [str(k) for k in d["keys"]]
    pts, conf = np.asarray(d["joints_2d"], np.float64), np.asarray(d["confidence"], np.float64)
    n = len(keys)
    if pts.ndim != 4 or pts.shape[0] != n or pts.shape[2:] != (NUM_JOINTS, 2):
        raise InputError(f"'joints_2d' must be ({n}, V, {NUM_JOINTS}, 2), got {pts.shape}", path)
    if conf.shape != pts.shape[:3]:
        raise InputError(f"'confidence' must be {pts.shape[:3]}, got {conf.shape}", path)
    if np.isinf(pts).any() or not np.isfinite(conf).all():
        raise InputError("infinite 2D points or non-finite confidences", path)
    world = None
    if "joints_3d" in d:
        world = np.asarray(d["joints_3d"])
        if world.dtype.kind != "f" or world.shape != (*pts.shape[:3], 3):
            raise InputError(f"'joints_3d' must be float {(*pts.shape[:3], 3)}, got {world.dtype} "
                             f"{world.shape}", path)
        if np.isinf(world).any():
            raise InputError("'joints_3d' has infinite values", path)
        world = world.astype(np.float64)
    if labels is not None:
        if keys[: len(labels)] != labels.keys:
            raise InputError("its samples are not those of this split (keys differ)", path)
        if pts.shape[1] != labels.num_views:
            raise InputError(f"it has {pts.shape[1]} views, the split {labels.num_views}", path)
        m = len(labels)
        pts, conf, keys = pts[:m], conf[:m], keys[:m]
        side = d["side"][:m] if "side" in d else None
        world = None if world is None else world[:m]
    else:
        side = d.get("side")
    return Detections(keys, pts, conf, side, str(d.get("detector", "")), world)
