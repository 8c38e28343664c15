r"""Backgrounds of the realistic style: photographs, and procedural rooms, tables and labs.

Real captures show a hand in front of an ordinary, mostly unsaturated and often out-of-focus scene, so
behind the rendered hand (where the support surface does not cover the view) goes one of:

* a user image (``--backgrounds DIR``, 70 % of the views when given; :func:`scene.image_background`);
* a **photograph** from scikit-image's ``data`` module, loaded lazily once per process: only the images
  that are free to reuse (:data:`PHOTOS`: CC0 or public domain, as their ``skimage.data`` docstrings
  state; the Middlebury motorcycle pair and the others are left out). Without scikit-image (or when one
  image fails to load) the rest are used, and with none at all every view gets a procedural scene —
  :func:`photo_library` says which, :data:`PHOTO_SHARE` of the views use a photo otherwise;
* a **procedural room** (:func:`procedural_room`): a wall lit by a lamp falloff, a far table or floor
  edge, furniture, shelves, screens, windows and doors as flat shapes, a pegboard or tiles for a lab,
  in the muted colours of real interiors (saturation ≤ 0.35), defocused.

Photographs are cut (random crop, 35–100 % of the image), sometimes mirrored, turned grey-scale ones into
colour with a tint, partially desaturated, scaled in brightness and defocused like a background.
"""

from __future__ import annotations

import warnings
from functools import lru_cache

import cv2
import numpy as np

#: scikit-image ``data`` images free to reuse (CC0: coffee, chelsea, brick, grass, gravel, camera;
#: public domain: astronaut, rocket, hubble_deep_field, clock).
PHOTOS = ("coffee", "chelsea", "brick", "grass", "gravel", "camera", "astronaut", "rocket",
          "hubble_deep_field", "clock")
#: Share of the views (without user images) whose background is a photograph when some are available.
PHOTO_SHARE = 0.5


@lru_cache(maxsize=1)
def photo_library() -> tuple[np.ndarray, ...]:
    """The :data:`PHOTOS` that load, as (H, W, 3) uint8 RGB (grey-scale ones stacked, so that all three
    channels are equal), once per process; empty (with one warning) when scikit-image is not installed."""
    try:
        import skimage.data as data
    except ImportError:
        warnings.warn("scikit-image is not installed: realistic backgrounds are procedural rooms only "
                      "(pip install scikit-image for photographs)", stacklevel=2)
        return ()
    out = []
    for name in PHOTOS:
        try:
            img = np.asarray(getattr(data, name)())
        except Exception:  # noqa: BLE001 - a missing or unfetchable image is skipped, never fatal
            continue
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, -1)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] < 3:
            continue
        out.append(np.ascontiguousarray(img[..., :3]))
    return tuple(out)


def photo_background(rng: np.random.Generator, size: tuple[int, int], photos: tuple[np.ndarray, ...]
                     ) -> np.ndarray:
    """A background (H, W, 3) uint8 of ``size`` (W, H) cut from one of ``photos`` (see the module
    docstring for the changes made to it)."""
    w, h = size
    img = photos[int(rng.integers(0, len(photos)))]
    ih, iw = img.shape[:2]
    scale = rng.uniform(0.35, 1.0)
    cw = max(8, int(min(iw, ih * w / h) * scale))
    ch = max(8, min(ih, int(cw * h / w)))
    x0 = int(rng.integers(0, max(iw - cw, 0) + 1))
    y0 = int(rng.integers(0, max(ih - ch, 0) + 1))
    out = cv2.resize(img[y0:y0 + ch, x0:x0 + cw], (w, h), interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:  # mirrored after resizing: the same image without copying the crop
        out = cv2.flip(out, 1)
    # one colour matrix: a tint for grey-scale images, then partial desaturation and a brightness
    grey = np.full((3, 3), 1.0 / 3.0)
    sample = out[::8, ::8].astype(np.int16)
    is_grey = not np.abs(sample - sample[..., :1]).any()
    colour = grey * (_muted_colour(rng, 0.25)[:, None] / 0.6) if is_grey else np.eye(3)
    mute = rng.uniform(0.0, 0.4)
    m = rng.uniform(0.6, 1.15) * ((1.0 - mute) * np.eye(3) + mute * grey) @ colour
    return _defocus(rng, cv2.transform(out, m.astype(np.float32)))


def _muted_colour(rng: np.random.Generator, max_saturation: float = 0.35, value: tuple[float, float] =
                  (0.25, 0.9)) -> np.ndarray:
    """An RGB colour (3,) in [0, 1] of an interior: any hue, saturation ≤ ``max_saturation``."""
    hsv = np.array([[[rng.uniform(0, 180), rng.uniform(0, max_saturation) * 255, rng.uniform(*value) * 255]]],
                   np.float32)
    return cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _defocus(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    """Out-of-focus blur of a background (σ 0–2.5 px at 640 px wide, scaled with the image)."""
    sigma = rng.uniform(0.0, 2.5) * img.shape[1] / 640
    return cv2.GaussianBlur(img, (0, 0), sigma) if sigma > 0.3 else img


def procedural_room(rng: np.random.Generator, size: tuple[int, int], detail: int = 4) -> np.ndarray:
    """A room, office or lab behind the hand, (H, W, 3) uint8 for ``size`` (W, H), drawn at 1/``detail``
    of the resolution and upsampled (it is defocused anyway)."""
    w, h = size
    sw, sh = max(16, -(-w // detail)), max(16, -(-h // detail))
    lab = rng.random() < 0.3
    wall = _muted_colour(rng, 0.08 if lab else 0.3, (0.6, 0.95) if lab else (0.35, 0.9))
    yy, xx = np.mgrid[0:sh, 0:sw].astype(np.float32)
    lamp = np.array([rng.uniform(-0.3, 1.3) * sw, rng.uniform(-0.5, 0.5) * sh], np.float32)
    fall = 1.0 / (1.0 + ((xx - lamp[0]) ** 2 + (yy - lamp[1]) ** 2) / (rng.uniform(0.3, 1.5) * sw) ** 2)
    img = wall * (rng.uniform(0.45, 0.7) + rng.uniform(0.3, 0.55) * fall)[..., None]
    horizon = int(rng.uniform(0.45, 1.0) * sh)  # a far table top or the floor below it
    if horizon < sh:
        below = _muted_colour(rng, 0.35, (0.15, 0.7))
        img[horizon:] = below * (0.75 + 0.25 * fall[horizon:, :, None])
    for _ in range(int(rng.integers(2, 9))):
        _furniture(rng, img, horizon, lab)
    if lab and rng.random() < 0.5:  # a pegboard or tiles on the wall
        period = int(rng.integers(3, 7))
        dots = ((xx.astype(int) % period == 0) & (yy.astype(int) % period == 0) & (yy < horizon))
        img[dots] *= 0.6
    img += rng.uniform(0.0, 0.04) * (rng.random((sh, sw, 1), dtype=np.float32) - 0.5)
    small = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    return _defocus(rng, cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))


def _furniture(rng: np.random.Generator, img: np.ndarray, horizon: int, lab: bool) -> None:
    """One flat shape into ``img`` (h, w, 3) float in place: a cabinet / shelf / box, a screen, a
    window, a door or a lamp shade."""
    sh, sw = img.shape[:2]
    kind = rng.choice(["cabinet", "shelf", "screen", "window", "door", "shade"],
                      p=[0.3, 0.2, 0.15, 0.12, 0.13, 0.1])
    x0 = int(rng.uniform(-0.1, 0.95) * sw)
    width = int(rng.uniform(0.08, 0.45) * sw)
    top = int(rng.uniform(0.0, 0.7) * max(horizon, 1))
    bottom = min(horizon if kind != "shade" else top + int(rng.uniform(0.05, 0.15) * sh),
                 top + int(rng.uniform(0.15, 0.9) * sh))
    x1 = min(x0 + width, sw)
    x0 = max(x0, 0)
    if x1 <= x0 or bottom <= top:
        return
    region = img[top:bottom, x0:x1]
    if kind == "screen":
        colour = np.full(3, rng.uniform(0.03, 0.15), np.float32)
        if rng.random() < 0.4:  # switched on: a dim, bluish picture
            colour = _muted_colour(rng, 0.4, (0.3, 0.7)) * np.array([0.8, 0.9, 1.0], np.float32)
    elif kind == "window":
        colour = np.array([0.85, 0.9, 1.0], np.float32) * rng.uniform(0.75, 1.0)
    else:
        colour = _muted_colour(rng, 0.1 if lab else 0.35, (0.2, 0.85))
    region[:] = colour * rng.uniform(0.85, 1.1)
    if kind in ("shelf", "window") and bottom - top > 6:  # shelf boards / window bars
        step = int(rng.integers(3, 8))
        region[::step] *= 0.55 if kind == "shelf" else 0.7
    if kind in ("cabinet", "door") and x1 - x0 > 4:  # a vertical seam or frame
        region[:, [0, -1]] *= 0.7


def realistic_background(rng: np.random.Generator, size: tuple[int, int], files: list) -> np.ndarray:
    """The realistic style's background (H, W, 3) uint8 of one view of ``size`` (W, H): a user image
    (of ``files``, 70 %), else a photograph (:data:`PHOTO_SHARE`) or a procedural room. The choice is
    drawn whether or not photographs are available, so the rest of a sample does not depend on it."""
    from .scene import image_background

    if files and rng.random() < 0.7:
        return image_background(rng, size, files)
    photos = photo_library()
    if rng.random() < PHOTO_SHARE and photos:
        return photo_background(rng, size, photos)
    return procedural_room(rng, size)
