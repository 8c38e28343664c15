r"""Backgrounds of the realistic style: photographs, and procedural rooms, tables and labs.

Real captures show a hand in front of an ordinary, mostly unsaturated and often out-of-focus scene, so
behind the rendered hand (where the support surface does not cover the view) goes one of:

* a user image (``--backgrounds DIR``, 70 % of the views when given; :func:`scene.image_background`);
* a **photograph** from scikit-image's ``data`` module, loaded lazily once per process: only the images
  that are free to reuse (:data:`PHOTOS`: CC0 or public domain, as their ``skimage.data`` docstrings
  state; the Middlebury motorcycle pair and the others are left out). Without scikit-image (or when one
  image fails to load) the rest are used, and with none at all every view gets a procedural scene —
  :func:`photo_library` says which, :data:`PHOTO_SHARE` of the views use a photo otherwise. A photo of
  a surface (:data:`SURFACE_PHOTOS`: a brick wall, grass, gravel) fills the view, as a wall or floor
  close behind the hand would. The others show a thing or a person from close by (a cup, a cat, a
  face): filling the view they would be a cat's eye or a face larger than the hand, far from anything
  a camera sees behind a hand at arm's length, so they hang in a procedural room as a framed picture,
  poster or screen, a quarter to three fifths of the view wide;
* a **procedural room** (:func:`procedural_room`): a wall lit by a lamp falloff, a far table or floor
  edge, furniture, shelves, screens, windows and doors as flat shapes, a pegboard or tiles for a lab,
  in the muted colours of real interiors (saturation ≤ 0.35), defocused.

Photographs are cut (random crop, 35–100 % of the image; 60–100 % for a picture), sometimes mirrored,
turned grey-scale ones into colour with a tint, partially desaturated, scaled in brightness and
defocused like a background.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

#: scikit-image ``data`` images free to reuse (CC0: coffee, chelsea, brick, grass, gravel, camera;
#: public domain: astronaut, rocket, hubble_deep_field, clock).
PHOTOS = ("coffee", "chelsea", "brick", "grass", "gravel", "camera", "astronaut", "rocket",
          "hubble_deep_field", "clock")
#: The :data:`PHOTOS` of a surface, shown filling the view; the others hang in a room as a picture.
SURFACE_PHOTOS = ("brick", "grass", "gravel")
#: Share of the views (without user images) whose background is a photograph when some are available.
PHOTO_SHARE = 0.5


@dataclass(frozen=True)
class Photo:
    """One loaded photograph: its :data:`PHOTOS` name, the image (H, W, 3) uint8 RGB, and whether it
    shows a surface (:data:`SURFACE_PHOTOS`)."""

    name: str
    image: np.ndarray
    surface: bool


@lru_cache(maxsize=1)
def photo_library() -> tuple[Photo, ...]:
    """The :data:`PHOTOS` that load (grey-scale ones stacked, so that all three channels are equal), once
    per process; empty (with one warning) when scikit-image is not installed."""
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
        out.append(Photo(name, np.ascontiguousarray(img[..., :3]), name in SURFACE_PHOTOS))
    return tuple(out)


def photo_background(rng: np.random.Generator, size: tuple[int, int], photos: tuple[Photo, ...]
                     ) -> np.ndarray:
    """A background (H, W, 3) uint8 of ``size`` (W, H) with one of ``photos``: a surface filling the
    view, anything else as a picture in a procedural room (see the module docstring)."""
    w, h = size
    photo = photos[int(rng.integers(0, len(photos)))]
    if not photo.surface:
        return procedural_room(rng, size, picture=photo.image)
    return _defocus(rng, _treated_crop(rng, photo.image, w / h, (0.35, 1.0), (w, h)))


def _treated_crop(rng: np.random.Generator, img: np.ndarray, aspect: float, share: tuple[float, float],
                  size: tuple[int, int] | None = None) -> np.ndarray:
    """A crop of ``img`` of width / height ``aspect`` (a ``share`` range of the largest such crop),
    resized to ``size`` (W, H) when given, sometimes mirrored, and with a photograph's colour changes: a
    tint for a grey-scale image, then partial desaturation and a brightness."""
    ih, iw = img.shape[:2]
    scale = rng.uniform(*share)
    cw = max(8, int(min(iw, ih * aspect) * scale))
    ch = max(8, min(ih, int(cw / aspect)))
    x0 = int(rng.integers(0, max(iw - cw, 0) + 1))
    y0 = int(rng.integers(0, max(ih - ch, 0) + 1))
    out = img[y0:y0 + ch, x0:x0 + cw]
    if size is not None:
        out = cv2.resize(out, size, interpolation=cv2.INTER_AREA)
    if rng.random() < 0.5:  # mirrored after resizing: the same image without copying the crop
        out = cv2.flip(out, 1)
    grey = np.full((3, 3), 1.0 / 3.0)
    sample = out[::8, ::8].astype(np.int16)
    is_grey = not np.abs(sample - sample[..., :1]).any()
    colour = grey * (_muted_colour(rng, 0.25)[:, None] / 0.6) if is_grey else np.eye(3)
    mute = rng.uniform(0.0, 0.4)
    m = rng.uniform(0.6, 1.15) * ((1.0 - mute) * np.eye(3) + mute * grey) @ colour
    return cv2.transform(np.ascontiguousarray(out), m.astype(np.float32))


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


def procedural_room(rng: np.random.Generator, size: tuple[int, int], detail: int = 4,
                    picture: np.ndarray | None = None) -> np.ndarray:
    """A room, office or lab behind the hand, (H, W, 3) uint8 for ``size`` (W, H), drawn at 1/``detail``
    of the resolution and upsampled (it is defocused anyway); with a ``picture`` (h, w, 3) uint8 RGB
    framed on its wall (:func:`_hang`)."""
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
    room = cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)
    if picture is not None:
        _hang(rng, room, picture, horizon / sh)
    return _defocus(rng, room)


def _hang(rng: np.random.Generator, room: np.ndarray, picture: np.ndarray, horizon: float) -> None:
    """Frame a crop of ``picture`` on the wall of ``room`` (H, W, 3) uint8 in place: a quarter to three
    fifths of the view wide, above the far table or floor edge at ``horizon`` (a fraction of the height)
    where it fits, possibly running over the view's edge, dimmer than the lamp-lit wall, in a dark,
    light or wooden frame."""
    h, w = room.shape[:2]
    ph, pw = picture.shape[:2]
    aspect = float(np.clip(pw / ph * rng.uniform(0.8, 1.25), 0.6, 1.8))
    width = int(rng.uniform(0.25, 0.6) * w)
    height = min(int(width / aspect), int(0.8 * h))
    if width < 8 or height < 8:
        return
    crop = _treated_crop(rng, picture, width / height, (0.6, 1.0), (width, height))
    crop = cv2.convertScaleAbs(crop, alpha=rng.uniform(0.7, 1.0))
    border = max(1, int(rng.uniform(0.008, 0.025) * w))
    frame = (np.array([rng.uniform(0.05, 0.2)] * 3) if rng.random() < 0.5 else
             _muted_colour(rng, 0.3, (0.3, 0.9)))
    x0 = int(rng.uniform(-0.15 * width, w - 0.85 * width))
    y0 = int(rng.uniform(0.02 * h, max(horizon * h - height, 0.02 * h + 1)))
    framed = cv2.copyMakeBorder(crop, border, border, border, border, cv2.BORDER_CONSTANT,
                                value=[int(c) for c in np.clip(frame, 0, 1) * 255 + 0.5])
    x0, y0 = x0 - border, y0 - border  # its top-left corner, which may lie outside the view
    cx0, cy0 = max(x0, 0), max(y0, 0)
    cx1, cy1 = min(x0 + framed.shape[1], w), min(y0 + framed.shape[0], h)
    if cx1 > cx0 and cy1 > cy0:
        room[cy0:cy1, cx0:cx1] = framed[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]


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
