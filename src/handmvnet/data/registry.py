"""``build_dataset(format, root, split, ...)``: the one place a format name becomes an adapter."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..errors import DatasetError
from .base import MultiViewDataset

FORMATS: tuple[str, ...] = ("dexycb", "ho3d", "ho3d-tar", "dexycb-tar", "mvhand", "native")
#: Splits each format defines.
FORMAT_SPLITS: dict[str, tuple[str, ...]] = {
    "dexycb": ("train", "val", "test"), "ho3d": ("train", "test"), "ho3d-tar": ("train", "test"),
    "dexycb-tar": ("train", "test"), "mvhand": ("train", "val", "test"), "native": ("train", "val", "test"),
}  # fmt: skip


def build_dataset(format: str, root: str | Path, split: str = "train", **kwargs: Any) -> MultiViewDataset:
    """The dataset adapter for ``format`` on ``root``; ``kwargs`` go to the adapter
    (``views``, ``transform``, and per format: dexycb ``mano_dir``; ho3d ``cam_order_convention``;
    mvhand ``seed``)."""
    if format == "dexycb":
        from .dexycb import DexYCBMultiView

        return DexYCBMultiView(root, split, **kwargs)
    if format == "ho3d":
        from .ho3d import HO3DMultiView

        return HO3DMultiView(root, split, **kwargs)
    if format in ("ho3d-tar", "dexycb-tar"):
        from .webdataset_tar import WebDatasetTarMultiView

        return WebDatasetTarMultiView(root, split, format=format, **kwargs)
    if format == "mvhand":
        from .mvhand import MVHandMultiView

        return MVHandMultiView(root, split, **kwargs)
    if format == "native":
        from .native_adapter import NativeMultiView

        return NativeMultiView(root, split, **kwargs)
    raise DatasetError(f"unknown dataset format '{format}' (expected one of {', '.join(FORMATS)})")
