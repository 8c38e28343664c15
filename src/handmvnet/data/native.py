r"""The native multi-view dataset format (version 1): a small writer and the low-level readers.

Layout (the specification is in docs/DEVELOPING.md, the user guide in docs/native_format.md)::

    <root>/meta.json                  {"format": "handmvnet-native", "version": 1, "num_views": V,
                                       "camera_names": [...], "hand_side": "right", ...}
    <root>/rig.json                   the rig (handmvnet rig file), when all samples share one
    <root>/splits.json                {"train": [ids], "val": [ids], "test": [ids]}
    <root>/samples/<id>/view_<v>.jpg  (or .png) full-frame RGB of view v, v = 0..V-1
    <root>/samples/<id>/mask_<v>.png  optional hand mask (uint8, 255 = hand)
    <root>/samples/<id>/objects_<v>.png  optional object mask (uint8, 255 = an object: held, standing or
                                      floating in front of the hand)
    <root>/samples/<id>/labels.npz    joints_world (21, 3), joints_2d (V, 21, 2), joints_vis (V, 21), and
                                      optional intrinsics / dist / cam_from_world / image_size overriding
                                      rig.json, boxes (V, 4), vertices_world (N, 3), hand_side

Symbols: V views, J = 21 joints (MANO21), N vertices. Units: metres for 3D, pixels for 2D (pixel (i, j)'s
centre at (i, j), distorted image coordinates). ``cam_from_world`` maps world points into each camera
(OpenCV axes).

A sample directory appears only complete: :class:`NativeWriter` writes ``samples/.tmp-<id>`` and renames
it, so an interrupted writer leaves only a hidden ``.tmp-`` directory, which the readers ignore and the
next writer removes. The readers return the data raw (world frame, full images, numpy); re-basing to view
0, crops and heatmaps are the dataset adapter's business.
"""

from __future__ import annotations

import json
import os
import shutil
import zipfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import DatasetError
from ..skeleton import NUM_JOINTS

FORMAT_NAME = "handmvnet-native"
FORMAT_VERSION = 1
SPLIT_NAMES = ("train", "val", "test")
IMAGE_FORMATS = ("jpg", "png")
#: Per-sample camera keys that override rig.json.
CAMERA_KEYS = ("intrinsics", "dist", "cam_from_world", "image_size")


def sample_id(key: int | str) -> str:
    """The directory name of a sample: ints are zero-padded to six digits, strings kept (checked)."""
    if isinstance(key, (int, np.integer)):
        if key < 0:
            raise DatasetError(f"sample id must be non-negative, got {key}")
        return f"{int(key):06d}"
    key = str(key)
    if not key or key.startswith(".") or "/" in key or "\\" in key:
        raise DatasetError(f"invalid sample id {key!r} (no leading dot, no path separators)")
    return key


# ---------------------------------------------------------------------------------------------- rigs
def rig_arrays(rig: Any) -> dict[str, Any]:
    """Per-view arrays of a :class:`~handmvnet.geometry.CameraRig`: ``names``, ``intrinsics`` (V, 3, 3),
    ``dist`` (V, 5), ``cam_from_world`` (V, 4, 4) float64 and ``image_size`` (V, 2) int [W, H]."""
    cams = list(rig.cameras)
    return {
        "names": [c.name for c in cams],
        "intrinsics": np.stack([c.K for c in cams]),
        "dist": np.array([c.dist for c in cams], np.float64).reshape(len(cams), 5),
        "cam_from_world": np.stack([np.array(c.cam_from_world, np.float64) for c in cams]),
        "image_size": np.array([[c.width, c.height] for c in cams], np.int64).reshape(len(cams), 2),
    }


def _load_rig(path: Path) -> Any:
    from ..errors import InputError
    from ..geometry import CameraRig

    try:
        return CameraRig.from_file(path)
    except InputError as e:  # geometry's own error: keep its reason, report it as a dataset problem
        raise DatasetError(e.reason, e.path or path) from None


_RIG_CACHE: dict[tuple[str, float], dict[str, Any]] = {}


def read_rig(root: str | Path) -> dict[str, Any] | None:
    """The arrays of ``root/rig.json`` (see :func:`rig_arrays`), or None when the dataset has no rig."""
    path = Path(root) / "rig.json"
    if not path.is_file():
        return None
    key = (str(path.resolve()), path.stat().st_mtime)
    if key not in _RIG_CACHE:
        if len(_RIG_CACHE) > 16:
            _RIG_CACHE.clear()
        _RIG_CACHE[key] = rig_arrays(_load_rig(path))
    return _RIG_CACHE[key]


# ------------------------------------------------------------------------------------------- readers
def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError("file not found", path) from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read file ({e})", path) from None
    except json.JSONDecodeError as e:
        raise DatasetError(f"not valid JSON ({e.msg}, line {e.lineno})", path) from None


def read_meta(root: str | Path) -> dict[str, Any]:
    """``root/meta.json``, checked: format name, version, num_views and camera_names."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError("dataset folder not found", root)
    path = root / "meta.json"
    meta = _read_json(path)
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        got = meta.get("format") if isinstance(meta, dict) else None
        raise DatasetError(f"not a {FORMAT_NAME} meta file (format = {got!r})", path)
    if meta.get("version") != FORMAT_VERSION:
        raise DatasetError(f"unsupported native format version {meta.get('version')!r} "
                           f"(this reader: {FORMAT_VERSION})", path)
    v = meta.get("num_views")
    if not isinstance(v, int) or v < 1:
        raise DatasetError(f"'num_views' must be a positive integer, got {v!r}", path)
    names = meta.get("camera_names")
    if names is None:
        meta["camera_names"] = [f"cam{i}" for i in range(v)]
    elif not isinstance(names, list) or len(names) != v:
        raise DatasetError(f"'camera_names' must list {v} names", path)
    meta.setdefault("hand_side", "right")
    return meta


def read_splits(root: str | Path) -> dict[str, list[str]]:
    """``root/splits.json`` as {"train": [...], "val": [...], "test": [...]} (missing splits are empty)."""
    path = Path(root) / "splits.json"
    splits = _read_json(path)
    if not isinstance(splits, dict):
        raise DatasetError("splits file must be a JSON object of lists", path)
    out: dict[str, list[str]] = {}
    for name, ids in splits.items():
        if not isinstance(ids, list) or not all(isinstance(i, (str, int)) for i in ids):
            raise DatasetError(f"split '{name}' must be a list of sample ids", path)
        out[name] = [sample_id(i) for i in ids]
    for name in SPLIT_NAMES:
        out.setdefault(name, [])
    return out


def list_samples(root: str | Path) -> list[str]:
    """Sorted ids of the complete samples under ``root/samples`` (unfinished ``.tmp-`` dirs are skipped)."""
    d = Path(root) / "samples"
    if not d.is_dir():
        raise DatasetError("no samples folder", d)
    return sorted(p.name for p in d.iterdir() if p.is_dir() and not p.name.startswith("."))


def sample_without_masks(root: str | Path) -> Path | None:
    """The first complete sample folder of ``root`` if it has no hand masks (``mask_<v>.png``), else None
    (also None without samples: reading the dataset reports that). ``handmvnet synth`` writes masks for
    every sample or for none, so the first stands for the set: a cheap check before any sample is read."""
    ids = list_samples(root) if (Path(root) / "samples").is_dir() else []
    if not ids:
        return None
    folder = Path(root) / "samples" / ids[0]
    return None if any(folder.glob("mask_*.png")) else folder


def _check_shape(arr: np.ndarray, name: str, shape: Sequence[int | None], path: Path) -> np.ndarray:
    arr = np.asarray(arr)
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        raise DatasetError(f"'{name}' must have shape {want}, got {tuple(arr.shape)}", path)
    if arr.dtype.kind in "fc" and not np.isfinite(arr).all():
        raise DatasetError(f"'{name}' has non-finite values", path)
    return arr


def _as_f32(data: Mapping[str, Any], name: str, shape: Sequence[int | None], path: Path) -> np.ndarray:
    return _check_shape(data[name], name, shape, path).astype(np.float32)


def _read_labels(path: Path) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DatasetError("file not found", path)
    try:
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (zipfile.BadZipFile, OSError, EOFError, KeyError) as e:
        raise DatasetError(f"not a readable .npz file ({e})", path) from None
    except ValueError as e:
        raise DatasetError(f"cannot read arrays without pickle ({e})", path) from None


def _find_image(folder: Path, stem: str) -> Path:
    for ext in (".jpg", ".jpeg", ".png"):
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    return folder / f"{stem}.jpg"  # the error names the expected file


def _read_depth(path: Path) -> np.ndarray:
    """A 16-bit millimetre depth PNG → (H, W) float32 metres, NaN where 0 (no surface)."""
    from .base import check_image_bytes, read_bytes

    data = read_bytes(path)
    check_image_bytes(data, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint16 or img.ndim != 2:
        raise DatasetError("not a 16-bit single-channel depth PNG", path)
    depth = img.astype(np.float32) / 1000.0
    depth[img == 0] = np.nan
    return depth


def read_sample(root: str | Path, key: int | str, decode: bool = True, masks: bool = True,
                depths: bool = True) -> dict[str, Any]:
    """Read one sample of a native dataset, raw: world frame, full distorted images, numpy.

    Returns ``images`` (list of V uint8 (H, W, 3) RGB; omitted when not ``decode``), ``image_paths``
    (V paths), ``intrinsics`` (V, 3, 3), ``dist`` (V, 5), ``cam_from_world`` (V, 4, 4) float32,
    ``image_size`` (V, 2) int [W, H], ``joints_world`` (21, 3) float32 metres, ``joints_2d`` (V, 21, 2)
    float32 px, ``joints_vis`` (V, 21) float32 (1 = visible), ``view_names`` (V str), ``hand_side``,
    ``key`` (the id); optional ``boxes`` (V, 4) float32 xyxy px, ``vertices_world`` (N, 3) float32,
    ``masks`` (list of V uint8 (H, W), 255 = hand; when present and ``masks`` is set), ``object_masks``
    (the same for the objects' pixels, ``objects_<v>.png``; when present and ``masks`` is set),
    ``depths`` (list of V float32 (H, W) camera-frame z in metres, NaN = no surface; when present and
    ``depths`` is set).

    Missing or corrupt files raise :class:`DatasetError` naming the file.
    """
    from .base import read_image

    root = Path(root)
    meta = read_meta(root)
    v = meta["num_views"]
    sid = sample_id(key)
    folder = root / "samples" / sid
    if not folder.is_dir():
        raise DatasetError("sample folder not found", folder)
    lpath = folder / "labels.npz"
    lab = _read_labels(lpath)
    missing = [k for k in ("joints_world", "joints_2d", "joints_vis") if k not in lab]
    if missing:
        have = ", ".join(sorted(lab)) or "none"
        raise DatasetError(f"missing key(s) {', '.join(missing)} (has: {have})", lpath)
    out: dict[str, Any] = {
        "key": sid,
        "joints_world": _as_f32(lab, "joints_world", (NUM_JOINTS, 3), lpath),
        "joints_2d": _as_f32(lab, "joints_2d", (v, NUM_JOINTS, 2), lpath),
        "joints_vis": _as_f32(lab, "joints_vis", (v, NUM_JOINTS), lpath),
        "view_names": list(meta["camera_names"]),
        "hand_side": str(lab["hand_side"]) if "hand_side" in lab else meta["hand_side"],
    }
    rig = None if all(k in lab for k in CAMERA_KEYS[:3]) else read_rig(root)
    for k, shape in (("intrinsics", (v, 3, 3)), ("dist", (v, 5)), ("cam_from_world", (v, 4, 4))):
        if k in lab:
            out[k] = _check_shape(lab[k], k, shape, lpath).astype(np.float32)
        elif rig is not None:
            if len(rig[k]) != v:
                raise DatasetError(f"rig has {len(rig[k])} cameras, meta.json says {v} views",
                                   root / "rig.json")
            out[k] = rig[k].astype(np.float32)
        else:
            raise DatasetError(f"no '{k}' in the labels and no rig.json in {root}", lpath)
    for k, shape in (("boxes", (v, 4)), ("vertices_world", (None, 3))):
        if k in lab:
            out[k] = _check_shape(lab[k], k, shape, lpath).astype(np.float32)
    paths = [_find_image(folder, f"view_{i}") for i in range(v)]
    out["image_paths"] = paths
    if decode:
        out["images"] = [read_image(p) for p in paths]
    if "image_size" in lab:
        out["image_size"] = _check_shape(lab["image_size"], "image_size", (v, 2), lpath).astype(np.int64)
    elif decode:
        out["image_size"] = np.array([[im.shape[1], im.shape[0]] for im in out["images"]], np.int64)
    elif rig is not None and rig["image_size"] is not None:
        out["image_size"] = rig["image_size"].copy()
    if masks:
        mpaths = [folder / f"mask_{i}.png" for i in range(v)]
        if any(p.is_file() for p in mpaths):
            out["masks"] = [read_image(p)[..., 0] for p in mpaths]
        opaths = [folder / f"objects_{i}.png" for i in range(v)]
        if any(p.is_file() for p in opaths):
            out["object_masks"] = [read_image(p)[..., 0] for p in opaths]
    if depths:
        dpaths = [folder / f"depth_{i}.png" for i in range(v)]
        if any(p.is_file() for p in dpaths):
            out["depths"] = [_read_depth(p) for p in dpaths]
    return out


# -------------------------------------------------------------------------------------------- writer
def _encode_image(image: np.ndarray | bytes, fmt: str, quality: int, path: Path) -> tuple[bytes, str]:
    """Encode an RGB uint8 image (or pass encoded bytes through); returns (bytes, extension)."""
    if isinstance(image, (bytes, bytearray)):
        head = bytes(image[:8])
        if head[:2] == b"\xff\xd8":
            return bytes(image), "jpg"
        if head == b"\x89PNG\r\n\x1a\n":
            return bytes(image), "png"
        raise DatasetError("encoded image bytes are neither JPEG nor PNG", path)
    img = np.asarray(image)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise DatasetError(f"image must be uint8 (H, W, 3) RGB, got {img.dtype} {tuple(img.shape)}", path)
    bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if fmt == "jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode("." + fmt, bgr, params)
    if not ok:
        raise DatasetError(f"cannot encode image as {fmt}", path)
    return buf.tobytes(), fmt


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(f".tmp-{path.name}")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)


class NativeWriter:
    """Write a dataset in the native format; usable from any capture pipeline.

    ``root`` the dataset folder (created); ``rig`` a :class:`~handmvnet.geometry.CameraRig` shared by all
    samples (written to rig.json), or None when every sample passes its own ``cameras``; ``num_views`` V;
    ``camera_names`` (default the rig's names or cam0..); ``image_format`` "jpg" or "png";
    ``extra_meta`` more JSON-able keys for meta.json (e.g. how the data was made).

    Re-opening an existing dataset checks that it has the same V and camera names, so a writer can
    resume; unfinished ``samples/.tmp-*`` directories of an interrupted writer are removed.
    """

    def __init__(self, root: str | Path, rig: Any | None, num_views: int,
                 camera_names: Sequence[str] | None = None, hand_side: str = "right",
                 image_format: str = "jpg", jpeg_quality: int = 95,
                 extra_meta: Mapping[str, Any] | None = None):
        if image_format not in IMAGE_FORMATS:
            raise DatasetError(f"image_format must be one of {IMAGE_FORMATS}, got {image_format!r}")
        self.root = Path(root)
        self.num_views = int(num_views)
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self.has_rig = rig is not None
        arrays = rig_arrays(rig) if rig is not None else None
        if arrays is not None and len(arrays["names"]) != self.num_views:
            raise DatasetError(f"rig has {len(arrays['names'])} cameras but num_views = {num_views}")
        if camera_names is None:
            camera_names = arrays["names"] if arrays else [f"cam{i}" for i in range(self.num_views)]
        if len(camera_names) != self.num_views:
            raise DatasetError(f"{len(camera_names)} camera names for {num_views} views")
        meta = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "num_views": self.num_views,
                "camera_names": [str(n) for n in camera_names], "hand_side": hand_side,
                "image_format": image_format}
        meta.update(dict(extra_meta or {}))
        self.samples_dir = self.root / "samples"
        meta_path = self.root / "meta.json"
        if meta_path.is_file():
            old = read_meta(self.root)
            for k in ("num_views", "camera_names"):
                if old.get(k) != meta[k]:
                    raise DatasetError(f"existing dataset has {k} = {old.get(k)!r}, writer wants {meta[k]!r}",
                                       meta_path)
        self.samples_dir.mkdir(parents=True, exist_ok=True)
        for p in self.samples_dir.glob(".tmp-*"):
            shutil.rmtree(p, ignore_errors=True)
        if rig is not None:
            self._write_rig(rig)
        _write_json_atomic(meta_path, meta)
        self.meta = meta

    @classmethod
    def open(cls, root: str | Path, jpeg_quality: int = 95) -> NativeWriter:
        """A writer adding samples to an existing dataset; meta.json and rig.json are left untouched
        (and unfinished samples too: use this from extra processes next to a main writer)."""
        meta = read_meta(root)
        self = cls.__new__(cls)
        self.root = Path(root)
        self.num_views = meta["num_views"]
        self.image_format = meta.get("image_format", "jpg")
        self.jpeg_quality = int(jpeg_quality)
        self.has_rig = (self.root / "rig.json").is_file()
        self.samples_dir = self.root / "samples"
        self.meta = meta
        return self

    def _write_rig(self, rig: Any) -> None:
        path = self.root / "rig.json"
        tmp = self.root / ".tmp-rig.json"
        rig.to_file(tmp)
        os.replace(tmp, path)

    def exists(self, key: int | str) -> bool:
        """True when sample ``key`` is already complete on disk."""
        return (self.samples_dir / sample_id(key)).is_dir()

    def write_sample(self, key: int | str, images: Sequence[np.ndarray | bytes], joints_world: np.ndarray,
                     joints_2d: np.ndarray, joints_vis: np.ndarray,
                     cameras: Mapping[str, np.ndarray] | None = None,
                     boxes: np.ndarray | None = None, vertices_world: np.ndarray | None = None,
                     masks: Sequence[np.ndarray] | None = None, depths: Sequence[np.ndarray] | None = None,
                     hand_side: str | None = None, object_masks: Sequence[np.ndarray] | None = None,
                     overwrite: bool = False) -> Path:
        """Write one sample atomically and return its folder.

        ``images`` V uint8 (H, W, 3) RGB full frames (or already-encoded JPEG/PNG bytes, stored as they
        are); ``joints_world`` (21, 3) metres, MANO21 order; ``joints_2d`` (V, 21, 2) distorted image px;
        ``joints_vis`` (V, 21) 0/1; ``cameras`` per-sample cameras overriding rig.json, a mapping with
        ``intrinsics`` (V, 3, 3), ``dist`` (V, 5), ``cam_from_world`` (V, 4, 4) and optionally
        ``image_size`` (V, 2) [W, H] — required when the writer has no rig; ``boxes`` (V, 4) xyxy px;
        ``vertices_world`` (N, 3) metres; ``masks`` V (H, W) bool/uint8 hand masks (nonzero = hand);
        ``object_masks`` V (H, W) bool/uint8 masks of the objects' visible pixels (nonzero = object);
        ``depths`` V (H, W) camera-frame z in metres (inf / NaN / ≤ 0 = no surface), stored as 16-bit
        millimetre PNGs.
        """
        sid = sample_id(key)
        final = self.samples_dir / sid
        v = self.num_views
        if final.exists() and not overwrite:
            raise DatasetError("sample already exists (pass overwrite=True to replace it)", final)
        if len(images) != v:
            raise DatasetError(f"{len(images)} images for {v} views", final)
        labels: dict[str, np.ndarray] = {
            "joints_world": _as_f32({"joints_world": joints_world}, "joints_world", (NUM_JOINTS, 3), final),
            "joints_2d": _as_f32({"joints_2d": joints_2d}, "joints_2d", (v, NUM_JOINTS, 2), final),
            "joints_vis": (_check_shape(joints_vis, "joints_vis", (v, NUM_JOINTS), final) > 0
                           ).astype(np.uint8),
        }
        if cameras is not None:
            for k, shape in (("intrinsics", (v, 3, 3)), ("dist", (v, 5)), ("cam_from_world", (v, 4, 4))):
                if k not in cameras:
                    raise DatasetError(f"cameras lack '{k}'", final)
                labels[k] = _check_shape(cameras[k], k, shape, final).astype(np.float32)
            if cameras.get("image_size") is not None:
                size = _check_shape(cameras["image_size"], "image_size", (v, 2), final)
                labels["image_size"] = size.astype(np.int32)
        elif not self.has_rig:
            raise DatasetError("writer has no rig: pass cameras= for every sample", final)
        if boxes is not None:
            labels["boxes"] = _check_shape(boxes, "boxes", (v, 4), final).astype(np.float32)
        if vertices_world is not None:
            labels["vertices_world"] = _as_f32({"vertices_world": vertices_world}, "vertices_world",
                                               (None, 3), final)
        if hand_side is not None:
            labels["hand_side"] = np.array(str(hand_side))
        if masks is not None and len(masks) != v:
            raise DatasetError(f"{len(masks)} masks for {v} views", final)
        if object_masks is not None and len(object_masks) != v:
            raise DatasetError(f"{len(object_masks)} object masks for {v} views", final)
        if depths is not None and len(depths) != v:
            raise DatasetError(f"{len(depths)} depth maps for {v} views", final)

        tmp = self.samples_dir / f".tmp-{sid}"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
        try:
            for i, img in enumerate(images):
                data, ext = _encode_image(img, self.image_format, self.jpeg_quality, final / f"view_{i}")
                (tmp / f"view_{i}.{ext}").write_bytes(data)
            for name, group in (("mask", masks), ("objects", object_masks)):
                for i, m in enumerate(group or ()):
                    m8 = np.where(np.asarray(m) > 0, 255, 0).astype(np.uint8)
                    ok, buf = cv2.imencode(".png", m8, [cv2.IMWRITE_PNG_COMPRESSION, 1])
                    if not ok:
                        raise DatasetError("cannot encode mask", final / f"{name}_{i}.png")
                    (tmp / f"{name}_{i}.png").write_bytes(buf.tobytes())
            for i, d in enumerate(depths or ()):
                d = np.asarray(d, np.float64)
                mm = np.where(np.isfinite(d) & (d > 0), np.clip(np.round(d * 1000.0), 1, 65535), 0)
                ok, buf = cv2.imencode(".png", mm.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
                if not ok:
                    raise DatasetError("cannot encode depth", final / f"depth_{i}.png")
                (tmp / f"depth_{i}.png").write_bytes(buf.tobytes())
            np.savez(tmp / "labels.npz", **labels)
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return final

    def write_splits(self, splits: Mapping[str, Sequence[int | str]]) -> Path:
        """Write splits.json from {"train": ids, "val": ids, "test": ids} (ids as ints or strings)."""
        out = {name: [sample_id(i) for i in splits.get(name, [])] for name in SPLIT_NAMES}
        for name in splits:
            if name not in out:
                out[name] = [sample_id(i) for i in splits[name]]
        path = self.root / "splits.json"
        _write_json_atomic(path, out)
        return path


def split_ids(ids: Sequence[int | str], fractions: Sequence[float], seed: int = 0) -> dict[str, list[str]]:
    """Split ``ids`` into train/val/test by ``fractions`` (3 numbers summing to 1) with a seeded shuffle."""
    f = np.asarray(fractions, np.float64)
    if f.shape != (3,) or (f < 0).any() or abs(f.sum() - 1) > 1e-6:
        raise DatasetError(f"split fractions must be 3 non-negative numbers summing to 1, "
                           f"got {list(fractions)}")
    ids = [sample_id(i) for i in ids]
    order = np.random.default_rng(seed).permutation(len(ids))
    n_train = int(round(f[0] * len(ids)))
    n_val = int(round(f[1] * len(ids)))
    parts = (order[:n_train], order[n_train:n_train + n_val], order[n_train + n_val:])
    return {name: sorted(ids[i] for i in part) for name, part in zip(SPLIT_NAMES, parts)}
