r"""The one multi-view sample schema every dataset adapter produces, before and after the transform.

Symbols: V views, J = 21 joints (MANO21 order, :mod:`handmvnet.skeleton`), N = 778 MANO vertices,
S crop size in pixels, h heatmap size in cells. Frames: OpenCV camera axes; ``_ref`` = view 0's camera.

Raw sample (a ``dict`` of NumPy values, what every adapter's ``load_raw`` returns)
----------------------------------------------------------------------------------
=================  =======================  ===========================================================
key                shape / type             meaning
=================  =======================  ===========================================================
``images``         list of V (H, W, 3) u8   full RGB frames, view order (view 0 = reference camera)
``intrinsics``     (V, 3, 3) float32        full-image K of each view
``dist``           (V, 5) float32           OpenCV distortion (k1, k2, p1, p2, k3); zeros if none
``cam_from_ref``   (V, 4, 4) float32        maps view-0 camera points into view v's camera; [0] = I
``joints_2d``      (V, J, 2) float32        2D joints, full-image pixels (x, y)
``joints_vis``     (V, J) float32           1 = joint inside that image (and labelled)
``joints_ref``     (J, 3) float32           3D joints, metres, view-0 camera frame
``key``            str                      unique sample key (dataset-specific)
optional:
``vertices_ref``   (N, 3) float32           MANO vertices, metres, view-0 camera frame
``mano_pose``      (48,) float32            MANO pose; ``mano_pose_format`` says which kind
``mano_pose_format`` str                    "axis_angle" (16×3, flat_hand_mean = True) or
                                            "pca45" (3 global + 45 PCA, flat_hand_mean = False)
``mano_betas``     (10,) float32            MANO shape
``boxes``          (V, 4) float32           crop boxes given by the source, xyxy full-image px
``view_names``     list of V str            camera serials / names
``joints_seen``    (V, J) float32           1 = not hidden behind an object or the hand (sources that
                                            know it: native / synthetic); never used by the losses
``masks``          list of V (H, W) uint8   the hand's visible pixels (nonzero; native datasets read with
                                            ``masks=True``, for :mod:`handmvnet.training.context`)
``object_masks``   list of V (H, W) uint8   the objects' visible pixels (nonzero), read with ``masks``
=================  =======================  ===========================================================

The global rotation in ``mano_pose`` (its first 3 numbers) is expressed in the view-0 camera frame.

Transformed sample (``MultiViewTransform`` output; torch tensors; what the training module consumes)
----------------------------------------------------------------------------------------------------
=================  =======================  ===========================================================
``images``         (V, 3, S, S) float32     crops, RGB, ImageNet-normalised
``boxes``          (V, 4) float32           the crop actually used, xyxy px of the (virtual) full image
``intrinsics``     (V, 3, 3) float32        full-image K of the (virtual, augmented) full image
``dist``           (V, 5) float32           distortion, unchanged by the transform
``cam_from_ref``   (V, 4, 4) float32        re-based extrinsics after augmentation; [0] = I
``joints_2d_crop`` (V, J, 2) float32        2D joints in crop pixels
``joints_vis``     (V, J) float32           1 = labelled and inside the crop
``heatmaps``       (V, J, h, h) float32     Gaussian targets (zero for invisible joints)
``joints_ref``     (J, 3) float32           metres, view-0 camera frame (after augmentation)
``joints_rel``     (J, 3) float32           ``joints_ref - joints_ref[wrist]``
``root_ref``       (3,) float32             the wrist, view-0 frame
``view_mask``      (V,) bool                False for padding views (fixed V for batching)
``key``            str
optional: ``vertices_ref`` (N, 3), ``mano_pose`` (48,), ``mano_betas`` (10,); ``hand_masks`` (V, S, S)
uint8, the raw ``masks`` cropped as the images, and ``object_masks`` (V, S, S) uint8 likewise (both taken out
again by the context swap); in training with view
dropout ``fusion_mask`` (V,) bool, the views the fusion sees (:mod:`handmvnet.training.views`)
=================  =======================  ===========================================================

Invariant (tested): ``crop_from_img(project(K, dist, cam_from_ref @ joints_ref), boxes) ==
joints_2d_crop`` for every real view, to 1e-3 px, with or without geometric augmentation.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import DatasetError
from ..skeleton import NUM_JOINTS

#: Per-view keys of a raw sample (indexed together by view selection).
PER_VIEW_KEYS: tuple[str, ...] = (
    "images", "intrinsics", "dist", "cam_from_ref", "joints_2d", "joints_vis", "boxes", "view_names",
    "image_paths", "joints_seen", "masks", "object_masks",
)  # fmt: skip

#: Keys every raw sample must have.
REQUIRED_RAW_KEYS: tuple[str, ...] = (
    "images", "intrinsics", "dist", "cam_from_ref", "joints_2d", "joints_vis", "joints_ref", "key",
)  # fmt: skip

MANO_POSE_FORMATS: tuple[str, ...] = ("axis_angle", "pca45")


def num_views(sample: Mapping[str, Any]) -> int:
    """V of a raw sample."""
    return len(sample["images"])


def validate_raw_sample(sample: Mapping[str, Any], source: str | Path | None = None,
                        check_images: bool = True) -> None:
    """Raise :class:`DatasetError` (naming ``source``) if ``sample`` does not follow the raw schema.

    Checks keys, shapes, finiteness, that ``cam_from_ref[0]`` is the identity and (when
    ``check_images``) that the images are uint8 RGB.
    """
    missing = [k for k in REQUIRED_RAW_KEYS if k not in sample]
    if missing:
        raise DatasetError(f"sample lacks {', '.join(missing)}", source)
    v = num_views(sample)
    if v < 1:
        raise DatasetError("sample has no views", source)
    shapes = {
        "intrinsics": (v, 3, 3), "dist": (v, 5), "cam_from_ref": (v, 4, 4),
        "joints_2d": (v, NUM_JOINTS, 2), "joints_vis": (v, NUM_JOINTS), "joints_ref": (NUM_JOINTS, 3),
        "boxes": (v, 4), "vertices_ref": (None, 3), "mano_pose": (48,), "mano_betas": (10,),
    }  # fmt: skip
    for key, shape in shapes.items():
        if key not in sample:
            continue
        arr = np.asarray(sample[key])
        if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
            raise DatasetError(f"'{key}' has shape {arr.shape}, expected {shape}", source)
        if not np.isfinite(arr).all():
            raise DatasetError(f"'{key}' has non-finite values", source)
    if not np.allclose(sample["cam_from_ref"][0], np.eye(4), atol=1e-5):
        raise DatasetError("cam_from_ref[0] is not the identity (sample not re-based)", source)
    if check_images:
        for i, img in enumerate(sample["images"]):
            if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3
                    and img.shape[2] == 3):
                raise DatasetError(f"image {i} is not a uint8 (H, W, 3) array", source)
