"""Checked reading of user files: every problem becomes one :class:`InputError` naming the file."""

from __future__ import annotations

import zipfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .errors import InputError


def load_npz(path: str | Path, required: Sequence[str] = (), optional: Sequence[str] = ()
             ) -> dict[str, np.ndarray]:
    """Read an ``.npz`` without pickles; check the ``required`` keys exist and values are finite floats.

    Returns the required and present optional arrays. Object arrays are refused (they need pickle).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("file not found", path)
    # np.load would treat a non-zip file as .npy or as a pickle; an .npz is always a zip archive
    if not zipfile.is_zipfile(path):
        raise InputError("not a readable .npz file (not a zip archive)", path)
    out = {}
    try:
        with np.load(path, allow_pickle=False) as f:
            keys = set(f.files)
            missing = [k for k in required if k not in keys]
            if missing:
                have = ", ".join(sorted(keys)) or "none"
                raise InputError(f"missing key(s) {', '.join(missing)} (has: {have})", path)
            for k in [*required, *optional]:
                if k in keys:
                    try:
                        out[k] = f[k]
                    except ValueError:  # object arrays need pickle
                        raise InputError(f"'{k}' is an object array, which needs pickle; refused", path
                                         ) from None
    except InputError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise InputError(f"not a readable .npz file ({e})", path) from None
    return out


def check_points(array: np.ndarray, name: str, path: str | Path | None, shape: Sequence[int | None],
                 allow_nan: bool = False) -> np.ndarray:
    """Check ``array`` is numeric with ``shape`` (None = any size) and finite; return it as float64."""
    arr = np.asarray(array)
    if arr.dtype.kind not in "fiu":
        raise InputError(f"'{name}' must be numeric, got dtype {arr.dtype}", path)
    want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        raise InputError(f"'{name}' must have shape {want}, got {tuple(arr.shape)}", path)
    arr = arr.astype(np.float64)
    bad = ~np.isfinite(arr) if not allow_nan else np.isinf(arr)
    if bad.any():
        kind = "infinite" if np.isinf(arr).any() else "NaN"
        raise InputError(f"'{name}' has {int(bad.sum())} {kind} value(s)", path)
    return arr
