"""Rig files: handmvnet JSON / YAML (read and write) and aniposelib calibration TOML (read and write).

handmvnet rig file (JSON or YAML, same structure)::

    {"cameras": [
      {"name": "cam0", "width": 1280, "height": 720,
       "fx": 900.0, "fy": 900.0, "cx": 640.0, "cy": 360.0,
       "dist": [k1, k2, p1, p2, k3],            # optional, default zeros; fewer values are zero-padded
       "cam_from_world": [[r, r, r, t], [r, r, r, t], [r, r, r, t], [0, 0, 0, 1]]},   # metres
      ...]}

Other top-level keys are ignored; an unknown key inside a camera is an error (it is usually a typo).
Floats are written with ``repr``, so write → read gives back the same numbers bit for bit.

aniposelib calibration TOML: one table per camera (``[cam_0]``, ``[cam_1]``, ... in numeric order;
``[metadata]`` is skipped) with ``name``, ``size = [w, h]``, ``matrix`` (3×3), ``distortions`` (up to 5,
zero-padded), ``rotation`` (Rodrigues 3-vector) and ``translation`` (3-vector). aniposelib stores the
translation in the unit of its calibration board's square size — often millimetres — so pass
``units="mm"`` (or the metres per file unit as a number) to get metres; the default is metres.
Fisheye calibrations are refused.

``units`` applies to every format, on read (file unit → metres) and on write (metres → file unit).
Every problem raises :class:`~handmvnet.errors.GeometryError` (or ``InputError`` for unreadable
files) with one line naming the file and the camera.
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import GeometryError, InputError
from .camera import Camera, CameraRig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
RIG_SUFFIXES = (".json", ".yaml", ".yml", ".toml")
KEYS = ("name", "width", "height", "fx", "fy", "cx", "cy", "dist", "cam_from_world")
REQUIRED = tuple(k for k in KEYS if k != "dist")


def unit_scale(units: str | float) -> float:
    """Metres per file unit: "m" → 1, "cm" → 0.01, "mm" → 0.001, or a positive number as given."""
    if isinstance(units, str):
        if units.lower() not in UNITS:
            raise InputError(f"unknown units {units!r} (use m, cm, mm or metres per unit)")
        return UNITS[units.lower()]
    scale = float(units)
    if not math.isfinite(scale) or scale <= 0:
        raise InputError(f"units must be a positive number of metres per unit, got {units!r}")
    return scale


def _format(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in RIG_SUFFIXES:
        raise InputError(f"unknown rig file type {path.suffix!r} (use {', '.join(RIG_SUFFIXES)})", path)
    return {".yml": ".yaml"}.get(suffix, suffix)[1:]


def _scaled(m: np.ndarray, scale: float) -> np.ndarray:
    m = np.array(m, dtype=np.float64)
    if scale != 1.0:
        m[:3, 3] *= scale
    return m


def camera_from_dict(item: Any, index: int, scale: float = 1.0) -> Camera:
    """A :class:`Camera` from one ``cameras`` item of a handmvnet rig file (GeometryError without path)."""
    what = f"camera #{index}"
    if not isinstance(item, dict):
        raise GeometryError(f"{what} must be a mapping, got {type(item).__name__}")
    if "name" in item:
        what = f"camera {item['name']!r}"
    missing = [k for k in REQUIRED if k not in item]
    if missing:
        raise GeometryError(f"{what}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(item) - set(KEYS))
    if unknown:
        raise GeometryError(f"{what}: unknown key(s) {', '.join(map(str, unknown))} "
                            f"(allowed: {', '.join(KEYS)})")
    if not isinstance(item["name"], str):
        raise GeometryError(f"{what}: name must be a string")
    dist = item.get("dist", [0.0] * 5)
    if dist is None:
        dist = [0.0] * 5
    if not isinstance(dist, (list, tuple)) or not all(_is_number(d) for d in dist):
        raise GeometryError(f"{what}: dist must be a list of up to 5 numbers")
    c = item["cam_from_world"]
    rows_ok = isinstance(c, (list, tuple)) and len(c) == 4 and all(
        isinstance(r, (list, tuple)) and len(r) == 4 and all(_is_number(x) for x in r) for r in c)
    if not rows_ok:
        raise GeometryError(f"{what}: cam_from_world must be a 4x4 nested list of numbers")
    return Camera(item["name"], item["width"], item["height"], item["fx"], item["fy"], item["cx"], item["cy"],
                  tuple(dist), _scaled(c, scale))


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def camera_to_dict(camera: Camera, scale: float = 1.0) -> dict[str, Any]:
    """The rig-file mapping of a camera; translations divided by ``scale`` (metres per file unit)."""
    m = np.array(camera.cam_from_world)
    if scale != 1.0:
        m[:3, 3] /= scale
    return {"name": camera.name, "width": camera.width, "height": camera.height, "fx": camera.fx,
            "fy": camera.fy, "cx": camera.cx, "cy": camera.cy, "dist": list(camera.dist),
            "cam_from_world": m.tolist()}


def rig_from_dict(data: Any, scale: float = 1.0) -> CameraRig:
    """A rig from the parsed contents of a handmvnet rig file (GeometryError without path)."""
    if not isinstance(data, dict) or "cameras" not in data:
        raise GeometryError("a rig file needs a top-level 'cameras' list")
    cams = data["cameras"]
    if not isinstance(cams, list) or not cams:
        raise GeometryError("'cameras' must be a non-empty list")
    return CameraRig([camera_from_dict(item, i, scale) for i, item in enumerate(cams)])


def rig_to_dict(rig: CameraRig, scale: float = 1.0) -> dict[str, Any]:
    return {"cameras": [camera_to_dict(c, scale) for c in rig]}


def _rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def _matrix_to_rodrigues(rot: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.Rodrigues(np.asarray(rot, dtype=np.float64))[0].ravel()


def _natural_key(name: str) -> tuple:
    return tuple(int(p) if p.isdigit() else p for p in re.split(r"(\d+)", name))


def rig_from_anipose(data: dict[str, Any], scale: float = 1.0) -> CameraRig:
    """A rig from a parsed aniposelib calibration TOML (GeometryError without path)."""
    keys = sorted((k for k, v in data.items() if k != "metadata" and isinstance(v, dict)), key=_natural_key)
    if not keys:
        raise GeometryError("no camera tables ([cam_0], ...) in the aniposelib calibration")
    cams = []
    for key in keys:
        t = data[key]
        what = f"camera {str(t.get('name', key))!r}"
        missing = [k for k in ("size", "matrix", "rotation", "translation") if k not in t]
        if missing:
            raise GeometryError(f"{what} ([{key}]): missing key(s) {', '.join(missing)}")
        if t.get("fisheye", False):
            raise GeometryError(f"{what}: fisheye calibrations are not supported")
        try:
            size = np.asarray(t["size"], dtype=np.float64)
            k = np.asarray(t["matrix"], dtype=np.float64)
            rvec = np.asarray(t["rotation"], dtype=np.float64)
            tvec = np.asarray(t["translation"], dtype=np.float64)
            dist = np.asarray(t.get("distortions", [0.0] * 5), dtype=np.float64).ravel()
        except (TypeError, ValueError):
            raise GeometryError(f"{what}: size, matrix, rotation, translation and distortions must be "
                                "numbers") from None
        for arr, name, shape in ((size, "size", (2,)), (k, "matrix", (3, 3)), (rvec, "rotation", (3,)),
                                 (tvec, "translation", (3,))):
            if arr.shape != shape:
                raise GeometryError(f"{what}: {name} must have shape {shape}, got {arr.shape}")
            if not np.isfinite(arr).all():
                raise GeometryError(f"{what}: {name} has NaN or infinite values")
        if dist.size > 5:
            raise GeometryError(f"{what}: distortions must have up to 5 values, got {dist.size}")
        if not np.isfinite(k).all():
            raise GeometryError(f"{what}: matrix has NaN or infinite values")
        if k[0, 1] != 0 or k[1, 0] != 0 or np.any(k[2] != [0, 0, 1]):
            raise GeometryError(f"{what}: matrix must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")
        m = np.eye(4)
        m[:3, :3] = _rodrigues_to_matrix(rvec)
        m[:3, 3] = tvec * scale
        name = str(t.get("name", key))
        cams.append(Camera(name, size[0], size[1], k[0, 0], k[1, 1], k[0, 2], k[1, 2], tuple(dist), m))
    return CameraRig(cams)


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return repr(float(v))


def anipose_text(rig: CameraRig, scale: float = 1.0) -> str:
    """aniposelib calibration TOML text of a rig (translations divided by ``scale``)."""
    lines = []
    for i, c in enumerate(rig):
        m = c.cam_from_world
        lines += [f"[cam_{i}]", f"name = {_toml_value(c.name)}", f"size = {_toml_value([c.width, c.height])}",
                  f"matrix = {_toml_value(c.K.tolist())}", f"distortions = {_toml_value(list(c.dist))}",
                  f"rotation = {_toml_value(_matrix_to_rodrigues(m[:3, :3]).tolist())}",
                  f"translation = {_toml_value((m[:3, 3] / scale).tolist())}", ""]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    return "\n".join(lines)


def _json_text(data: dict[str, Any]) -> str:
    """Readable JSON: one camera field per line, matrix rows on one line each."""
    cams = []
    for cam in data["cameras"]:
        fields = [f'"{k}": {json.dumps(v)}' for k, v in cam.items() if k != "cam_from_world"]
        rows = ",\n        ".join(json.dumps(r) for r in cam["cam_from_world"])
        fields.append(f'"cam_from_world": [\n        {rows}]')
        cams.append("    {\n      " + ",\n      ".join(fields) + "\n    }")
    return '{\n  "cameras": [\n' + ",\n".join(cams) + "\n  ]\n}\n"


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise InputError("file not found" if not path.exists() else "not a file", path)
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise InputError("not a text rig file (cannot decode as UTF-8)", path) from None
    except OSError as e:
        raise InputError(f"cannot read ({e.strerror})", path) from None


def read_rig(path: str | Path, units: str | float = "m") -> CameraRig:
    """Read a ``.json`` / ``.yaml`` / ``.yml`` handmvnet rig or an aniposelib ``.toml`` calibration.

    ``units``: unit of the file's translations (see the module docstring). Errors name the file.
    """
    path = Path(path)
    kind = _format(path)
    scale = unit_scale(units)
    text = _read_text(path)
    try:
        if kind == "json":
            try:
                data = json.loads(text)
            except json.JSONDecodeError as e:
                raise InputError(f"not valid JSON ({e.msg} at line {e.lineno})", path) from None
            return rig_from_dict(data, scale)
        if kind == "yaml":
            import yaml

            try:
                data = yaml.safe_load(text)
            except yaml.YAMLError as e:
                mark = getattr(e, "problem_mark", None)
                where = f" at line {mark.line + 1}" if mark is not None else ""
                raise InputError(f"not valid YAML{where}", path) from None
            return rig_from_dict(data, scale)
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise InputError(f"not valid TOML ({e})", path) from None
        return rig_from_anipose(data, scale)
    except GeometryError as e:
        if e.path is not None:
            raise
        raise GeometryError(e.reason, path) from None


def write_rig(rig: CameraRig, path: str | Path, units: str | float = "m") -> None:
    """Write ``rig`` as ``.json`` / ``.yaml`` / ``.yml`` (handmvnet) or ``.toml`` (aniposelib)."""
    path = Path(path)
    kind = _format(path)
    scale = unit_scale(units)
    if kind == "toml":
        text = anipose_text(rig, scale)
    elif kind == "json":
        text = _json_text(rig_to_dict(rig, scale))
    else:
        import yaml

        text = yaml.safe_dump(rig_to_dict(rig, scale), sort_keys=False, default_flow_style=None, width=200)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as e:
        raise InputError(f"cannot write ({e.strerror})", path) from None
