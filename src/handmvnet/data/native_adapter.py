"""The handmvnet native multi-view format (``--format native``; layout in docs/DEVELOPING.md).

Wraps the raw reader of :mod:`handmvnet.data.native` (world frame) and re-bases each sample onto view
0: ``cam_from_ref[v] = cam_from_world[v] @ inv(cam_from_world[0])``, ``joints_ref = cam_from_world[0]
· joints_world`` (vertices likewise). Splits come from ``splits.json``; without one, every sample is
in every split.

Visibility: the native ``joints_vis`` says whether a joint is *seen* (not hidden behind an object or
the hand; docs/native_format.md). The schema's ``joints_vis`` means "labelled and inside the image"
(as DexYCB's and HO3D's adapters give it), which is what 2D supervision wants: a network must place
an occluded joint too, for feature sampling and for triangulation. So the adapter gives
``joints_vis`` = inside the image and in front of the camera, and passes the native flag on as
``joints_seen``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError
from ..geometry import crops
from ..geometry.projection import invert_rigid, transform_points
from . import native
from .base import MultiViewDataset

SPLITS = ("train", "val", "test")


def labelled_inside(raw: dict[str, Any]) -> np.ndarray:
    """(V, 21) float32: 1 where a joint is in front of the camera and its 2D label inside the image
    (:func:`handmvnet.geometry.crops.inside`)."""
    j2d = np.asarray(raw["joints_2d"], np.float64)
    pts_cam = transform_points(np.asarray(raw["cam_from_world"], np.float64), raw["joints_world"][None])
    ok = np.isfinite(j2d).all(-1) & (pts_cam[..., 2] > 0)
    size = raw.get("image_size")
    if size is None and raw.get("images") is not None and all(im is not None for im in raw["images"]):
        size = [[im.shape[1], im.shape[0]] for im in raw["images"]]
    if size is not None:
        wh = np.asarray(size, np.float64)[:, None]  # (V, 1, 2)
        ok &= crops.inside(j2d, wh)
    return ok.astype(np.float32)


def rebase_native(raw: dict[str, Any]) -> dict[str, Any]:
    """A raw native sample (world frame) → the schema's raw sample (view-0 frame)."""
    cam_from_world = np.asarray(raw["cam_from_world"], np.float64)
    ref_from_world = cam_from_world[0]
    cam_from_ref = cam_from_world @ invert_rigid(ref_from_world)
    cam_from_ref[0] = np.eye(4)
    out: dict[str, Any] = {
        "images": raw.get("images", [None] * len(cam_from_world)),
        "intrinsics": np.asarray(raw["intrinsics"], np.float32),
        "dist": np.asarray(raw["dist"], np.float32),
        "cam_from_ref": cam_from_ref.astype(np.float32),
        "joints_2d": np.asarray(raw["joints_2d"], np.float32),
        "joints_vis": labelled_inside(raw),
        "joints_seen": np.asarray(raw["joints_vis"], np.float32),
        "joints_ref": transform_points(ref_from_world, raw["joints_world"]).astype(np.float32),
        "view_names": list(raw.get("view_names", [])),
        "image_paths": list(raw.get("image_paths", [])),
        "key": str(raw["key"]),
    }
    if "boxes" in raw:
        out["boxes"] = np.asarray(raw["boxes"], np.float32)
    if "vertices_world" in raw:
        out["vertices_ref"] = transform_points(ref_from_world, raw["vertices_world"]).astype(np.float32)
    for key in ("masks", "object_masks"):
        if key in raw:
            out[key] = list(raw[key])
    return out


class NativeMultiView(MultiViewDataset):
    """Samples of one split of a native dataset (``split=None``: all samples). ``masks``: also read the
    hand masks (``mask_<v>.png``; a sample without them is an error)."""

    format_name = "native"

    def __init__(self, root: str | Path, split: str | None = "train",
                 views: Sequence[int | str] | None = None, transform: Any = None, masks: bool = False):
        super().__init__(views, transform)
        self.root, self.split, self.masks = Path(root), split, bool(masks)
        self.meta = native.read_meta(self.root)
        available = set(native.list_samples(self.root))
        if (self.root / "splits.json").is_file() and split is not None:
            splits = native.read_splits(self.root)
            if split not in splits:
                raise DatasetError(f"no split '{split}' (has: {', '.join(splits)})",
                                   self.root / "splits.json")
            ids = [native.sample_id(i) for i in splits[split]]
            missing = [i for i in ids if i not in available]
            if missing:
                raise DatasetError(f"split '{split}' lists {len(missing)} sample(s) with no folder, "
                                   f"e.g. {missing[0]}", self.root / "samples" / missing[0])
        else:
            ids = sorted(available)
        self.ids = ids

    def __len__(self) -> int:
        return len(self.ids)

    def sample_files(self, index: int) -> list[Path]:
        folder = self.root / "samples" / self.ids[index]
        imgs = [p for i in range(self.meta["num_views"])
                for p in [next((folder / f"view_{i}{e}" for e in (".jpg", ".jpeg", ".png")
                                if (folder / f"view_{i}{e}").is_file()), folder / f"view_{i}.jpg")]]
        return [folder / "labels.npz", *imgs]

    def load_raw(self, index: int, decode: bool = True) -> dict[str, Any]:
        raw = native.read_sample(self.root, self.ids[index], decode=decode, masks=self.masks and decode)
        if self.masks and decode and "masks" not in raw:
            raise DatasetError("no hand masks (mask_<v>.png) in this sample: render it with masks (handmvnet "
                               "synth without --no-masks) or turn data.context_swap off",
                               self.root / "samples" / self.ids[index])
        return rebase_native(raw)
