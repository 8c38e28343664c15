"""Contact sheets of native-format samples: every view with its 2D joints and skeleton drawn.

Used for the pictures in docs/ and for eyeballing a generated or hand-written dataset::

    from handmvnet.synth.preview import contact_sheet
    contact_sheet("data/synth", ["000000", "000001"], "sheet.png")
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..skeleton import BONES, FINGERS

#: RGB colour per finger (thumb, index, middle, ring, little); the wrist is white.
FINGER_COLORS = ((255, 80, 80), (255, 200, 40), (60, 220, 60), (40, 170, 255), (200, 90, 255))


def _joint_color(j: int) -> tuple[int, int, int]:
    for f, joints in enumerate(FINGERS):
        if j in joints:
            return FINGER_COLORS[f]
    return (255, 255, 255)


def draw_joints(image: np.ndarray, joints_2d: np.ndarray, joints_vis: np.ndarray, scale: float = 1.0,
                thickness: int = 1) -> np.ndarray:
    """Draw a hand skeleton on a copy of ``image`` (H, W, 3) uint8 RGB.

    ``joints_2d`` (21, 2) pixels of ``image`` before ``scale`` is applied (the image is resized by it);
    ``joints_vis`` (21,): visible joints are filled dots, hidden ones rings.
    """
    img = image.copy() if scale == 1 else cv2.resize(image, None, fx=scale, fy=scale,
                                                     interpolation=cv2.INTER_AREA)
    pts = (np.asarray(joints_2d, np.float64) + 0.5) * scale - 0.5
    shift = 4  # sub-pixel drawing
    p = np.round(pts * (1 << shift)).astype(np.int64)
    for a, b in BONES:
        cv2.line(img, tuple(int(x) for x in p[a]), tuple(int(x) for x in p[b]), _joint_color(b), thickness,
                 cv2.LINE_AA, shift)
    r = max(2, int(round(2 * thickness)))
    for j in range(len(pts)):
        filled = -1 if joints_vis[j] > 0 else thickness
        cv2.circle(img, tuple(int(x) for x in p[j]), r << shift, _joint_color(j), filled, cv2.LINE_AA, shift)
    return img


def crop_view(image: np.ndarray, joints_2d: np.ndarray, box: np.ndarray, size: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """The square crop of ``box`` (4,) xyxy resized to ``size`` px and the joints (21, 2) in it (the
    crop convention of :mod:`handmvnet.geometry.crops`)."""
    import torch

    from ..geometry.crops import crop_from_img, crop_from_img_affine

    b = torch.as_tensor(np.asarray(box, np.float64))
    a = crop_from_img_affine(b, size).numpy()[:2]
    crop = cv2.warpAffine(image, a, (size, size), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_CONSTANT)
    pts = crop_from_img(torch.as_tensor(np.asarray(joints_2d, np.float64)), b, size).numpy()
    return crop, pts


def sample_sheet(sample: dict[str, Any], view_width: int = 240, columns: int = 4, crop: bool = False
                 ) -> np.ndarray:
    """All views of one sample (as :func:`handmvnet.data.native.read_sample` returns it) in a grid,
    each ``view_width`` pixels wide, with the 2D joints drawn; ``crop`` shows each view's crop box
    (``boxes``) instead of the full frame. Returns (H, W, 3) uint8 RGB."""
    tiles = []
    for v, img in enumerate(sample["images"]):
        if crop:
            c, pts = crop_view(img, sample["joints_2d"][v], sample["boxes"][v], view_width)
            tiles.append(draw_joints(c, pts, sample["joints_vis"][v], 1.0))
            continue
        scale = view_width / img.shape[1]
        tiles.append(draw_joints(img, sample["joints_2d"][v], sample["joints_vis"][v], scale))
    h = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, h - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + columns], 1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, 0)


def contact_sheet(root: str | Path, ids: Sequence[int | str], out: str | Path, view_width: int = 240,
                  columns: int = 4, gap: int = 6, crop: bool = False) -> Path:
    """Write a PNG with one :func:`sample_sheet` per sample id, stacked with ``gap`` pixels between."""
    from ..data.native import read_sample

    sheets = [sample_sheet(read_sample(root, i), view_width, columns, crop) for i in ids]
    w = max(s.shape[1] for s in sheets)
    parts = []
    for k, s in enumerate(sheets):
        parts.append(np.pad(s, ((0, 0), (0, w - s.shape[1]), (0, 0)), constant_values=255))
        if k + 1 < len(sheets):
            parts.append(np.full((gap, w, 3), 255, np.uint8))
    out = Path(out)
    sheet = cv2.cvtColor(np.concatenate(parts, 0), cv2.COLOR_RGB2BGR)
    cv2.imwrite(str(out), sheet, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return out
