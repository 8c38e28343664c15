r"""Crop, resize, heatmap targets and augmentation: raw multi-view sample → network tensors.

Symbols: V views, J = 21 joints, S crop size (pixels), h heatmap size (cells).

* **Crop box.** Square, centred on the bounding box of a view's labelled 2D joints, side = 2 × their
  larger extent (the paper's POEM convention, :func:`handmvnet.geometry.crops.square_box_from_points`),
  or the source's own boxes (``box_source="given"``). The crop is resampled with one
  ``cv2.warpAffine`` of :func:`~handmvnet.geometry.crops.crop_from_img_affine`, zero outside the image.
* **Heatmaps.** A Gaussian of σ = ``sigma_px`` crop pixels (σ_hm = σ_px·h/S cells) centred at the
  joint's exact sub-pixel heatmap coordinate (:func:`~handmvnet.geometry.crops.hm_from_crop`) — no
  truncation to integers, no 3.5 px offset (PAPER.md §7 defects 2 and 5). ``heatmap_mode="area"``
  (default) gives each cell the Gaussian's mean over the cell's area, times ``heatmap_peak``: what the
  reference code approximates by drawing at 256 and resizing to 32, peak ≈ 0.2–0.36 for σ = 2 px,
  S = 256, h = 32 with ``heatmap_peak=1``. ``"sample"`` evaluates the Gaussian at cell centres instead
  (peak = ``heatmap_peak`` when the joint sits on a centre). Joints outside the crop get visibility 0
  and an all-zero heatmap.
* **Photometric augmentation**, independently per view: colour jitter (brightness, contrast,
  saturation, hue), Gaussian blur, sharpness, posterise, one random erased square.
* **Geometric augmentation**, per view: box scale and shift (the full image and K are unchanged; only
  the box moves) and an in-plane rotation, modelled as a rotation of the camera about its optical
  axis by θ: camera points become ``Rz(θ) p``, image pixels move by the affine ``K Rz K⁻¹`` (exact for
  any K and radial distortion; views with tangential distortion are not rotated), K stays the K of
  the rotated "virtual" image and ``cam_from_ref[v]`` becomes ``Rz_v cam_from_ref[v]``. View 0 is
  rotated too, so the sample is then re-based onto view 0's new frame: ``joints_ref``,
  ``vertices_ref`` and the MANO global rotation rotate with it (a genuine 3D rotation augmentation),
  and ``cam_from_ref[0]`` stays the identity. Invariant (tested to 1e-3 px): projecting
  ``joints_ref`` through the returned ``cam_from_ref``, K and distortion, then mapping into the
  returned box, gives ``joints_2d_crop``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import torch

from ..codec import HeatmapCodec, InputSpec, crop_image, normalize_crops
from ..errors import DatasetError
from ..geometry import crops
from ..skeleton import WRIST
from .base import rebase_sample


@dataclass
class Augmentation:
    """Augmentation ranges (all off when 0). Angles in degrees; shift and scale relative to box side."""

    scale: float = 0.0          # box side × U(1 - scale, 1 + scale)
    shift: float = 0.0          # box centre + U(-shift, shift) × side, per axis
    rotation_deg: float = 0.0   # in-plane camera rotation U(-r, r)
    rotation_prob: float = 1.0
    brightness: float = 0.0     # factors U(1 - x, 1 + x)
    contrast: float = 0.0
    saturation: float = 0.0
    hue: float = 0.0            # hue shift U(-x, x), fraction of the colour circle
    blur_prob: float = 0.0
    blur_sigma: tuple[float, float] = (0.1, 2.0)
    sharpness_prob: float = 0.0
    posterize_prob: float = 0.0
    erase_prob: float = 0.0     # one square of area U(0.02, erase_max_area) × S²
    erase_max_area: float = 0.1

    @classmethod
    def default_train(cls) -> Augmentation:
        """Photometric only, like the reference code (its training recipe has no geometric part)."""
        return cls(brightness=0.3, contrast=0.3, saturation=0.3, hue=0.05, blur_prob=0.2,
                   sharpness_prob=0.2, posterize_prob=0.1, erase_prob=0.5)

    @property
    def geometric(self) -> bool:
        return bool(self.scale or self.shift or self.rotation_deg)


def apply_affine(a: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Affine (3, 3) applied to points (..., N, 2)."""
    return points @ a[:2, :2].T + a[:2, 2]


def rotation_z(theta: float) -> np.ndarray:
    """(4, 4) rotation by ``theta`` radians about the camera's optical (z) axis."""
    c, s = np.cos(theta), np.sin(theta)
    r = np.eye(4)
    r[:2, :2] = [[c, -s], [s, c]]
    return r


# ------------------------------------------------------------------------------------ photometric
_GRAY = np.array([0.299, 0.587, 0.114])


def colour_matrix(brightness: float, contrast: float, saturation: float, hue: float, mean_gray: float
                  ) -> np.ndarray:
    """(3, 4) affine colour map ``x' = M x + t`` on RGB values: brightness factor, contrast factor about
    the (brightened) mean gray, saturation factor about each pixel's gray, hue rotation about the gray
    axis by ``hue`` × 360°; composed in that order into one map."""
    g = _GRAY[None, :]
    sat = saturation * np.eye(3) + (1 - saturation) * np.ones((3, 1)) @ g
    theta = 2 * np.pi * hue
    axis = np.ones(3) / np.sqrt(3)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    rot = np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k
    m = rot @ sat * (contrast * brightness)
    t = rot @ sat @ np.full(3, (1 - contrast) * brightness * mean_gray)
    return np.concatenate([m, t[:, None]], 1)


def photometric(img: np.ndarray, aug: Augmentation, rng: np.random.Generator) -> np.ndarray:
    """Photometric augmentation of one uint8 (S, S, 3) RGB crop (a new array)."""
    out = img
    if aug.brightness or aug.contrast or aug.saturation or aug.hue:
        def factor(x: float) -> float:
            return float(rng.uniform(1 - x, 1 + x)) if x else 1.0

        mean_gray = float(np.dot(cv2.mean(img)[:3], _GRAY))
        m = colour_matrix(factor(aug.brightness), factor(aug.contrast), factor(aug.saturation),
                          float(rng.uniform(-aug.hue, aug.hue)) if aug.hue else 0.0, mean_gray)
        out = cv2.transform(img, m)  # saturating uint8, one pass
    if aug.blur_prob and rng.random() < aug.blur_prob:
        out = cv2.GaussianBlur(out, (0, 0), rng.uniform(*aug.blur_sigma))
    if aug.sharpness_prob and rng.random() < aug.sharpness_prob:
        amount = rng.uniform(0.0, 1.0)
        out = cv2.addWeighted(out, 1 + amount, cv2.GaussianBlur(out, (0, 0), 1.0), -amount, 0)
    if out is img:
        out = img.copy()
    if aug.posterize_prob and rng.random() < aug.posterize_prob:
        bits = int(rng.integers(4, 8))
        out &= np.uint8((0xFF << (8 - bits)) & 0xFF)
    if aug.erase_prob and rng.random() < aug.erase_prob:
        s = out.shape[0]
        side = max(1, int(s * np.sqrt(rng.uniform(0.02, aug.erase_max_area))))
        x0, y0 = rng.integers(0, s - side + 1, size=2)
        out[y0:y0 + side, x0:x0 + side] = rng.integers(0, 256, size=3, dtype=np.uint8)
    return out


# -------------------------------------------------------------------------------------- transform
class MultiViewTransform:
    """Raw sample (:mod:`handmvnet.data.schema`) → the transformed sample of torch tensors.

    The crop contract (crop size, heatmap size, box rule and scale, normalisation) is an
    :class:`~handmvnet.codec.InputSpec`: give ``spec`` (a built model's ``input_spec``, what training,
    eval and the pictures do) or the loose arguments below, from which one is made.

    Args:
        size: crop side S in pixels (256).
        heatmap_size: h cells (32).
        sigma_px: Gaussian σ in crop pixels (2).
        heatmap_peak, heatmap_mode: see :class:`~handmvnet.codec.HeatmapCodec` and the module docstring.
        box_source: "joints" (the spec's box rule) or "given" (the sample's boxes).
        augment: an :class:`Augmentation` or None (evaluation).
        pad_views: pad to this many views (``view_mask`` False for padding) so batches have one V.
        normalize: ImageNet normalisation of the crops (else float in [0, 1]).
        spec: the input contract; overrides ``size``, ``heatmap_size``, ``box_scale`` and ``normalize``.
    """

    def __init__(self, size: int = 256, heatmap_size: int = 32, sigma_px: float = 2.0,
                 heatmap_peak: float = 1.0, heatmap_mode: str = "area", box_source: str = "joints",
                 box_scale: float = 2.0, augment: Augmentation | None = None, pad_views: int | None = None,
                 normalize: bool = True, spec: InputSpec | None = None):
        if box_source not in ("joints", "given"):
            raise ValueError(f"box_source must be 'joints' or 'given', got {box_source!r}")
        self.spec = spec or InputSpec(int(size), int(heatmap_size), float(box_scale),
                                      normalization="imagenet" if normalize else "none")
        self.codec = HeatmapCodec(self.spec.crop_size, self.spec.heatmap_size, float(sigma_px),
                                  float(heatmap_peak), heatmap_mode)
        self.box_source = box_source
        self.augment, self.pad_views = augment, pad_views

    @property
    def size(self) -> int:
        return self.spec.crop_size

    @property
    def heatmap_size(self) -> int:
        return self.spec.heatmap_size

    def __call__(self, sample: dict[str, Any], rng: np.random.Generator | None = None) -> dict[str, Any]:
        if rng is None:
            # torch's generator is seeded per DataLoader worker, so workers draw different augmentations.
            rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        aug = self.augment
        v = len(sample["images"])
        s = self.size
        k_all = np.asarray(sample["intrinsics"], np.float64)
        dist = np.asarray(sample["dist"], np.float64)
        j2d = np.asarray(sample["joints_2d"], np.float64)
        vis = np.asarray(sample["joints_vis"], np.float64) > 0

        # In-plane rotations: pixels move by K Rz K^-1; the camera by Rz.
        rot = np.repeat(np.eye(4)[None], v, 0)
        img_aff = np.repeat(np.eye(3)[None], v, 0)
        if aug is not None and aug.rotation_deg:
            for i in range(v):
                if np.any(dist[i, 2:4]) or rng.random() >= aug.rotation_prob:
                    continue
                rot[i] = rotation_z(np.deg2rad(rng.uniform(-aug.rotation_deg, aug.rotation_deg)))
                img_aff[i] = k_all[i] @ rot[i][:3, :3] @ np.linalg.inv(k_all[i])
        j2d_virt = np.stack([apply_affine(img_aff[i], j2d[i]) for i in range(v)])

        if self.box_source == "given":
            if "boxes" not in sample:
                raise DatasetError("box_source='given' but the sample has no boxes", sample.get("key"))
            given = np.asarray(sample["boxes"], np.float64)
            centre = np.stack([apply_affine(img_aff[i], ((given[i, :2] + given[i, 2:]) / 2)[None])[0]
                               for i in range(v)])
            half = (given[:, 2:] - given[:, :2]).max(-1, keepdims=True) / 2
            boxes = np.concatenate([centre - half, centre + half], -1)
        else:
            boxes = self.spec.boxes(j2d_virt, vis)
        if aug is not None and (aug.scale or aug.shift):
            centre = (boxes[:, :2] + boxes[:, 2:]) / 2
            side = boxes[:, 2:3] - boxes[:, 0:1]
            side = side * rng.uniform(1 - aug.scale, 1 + aug.scale, size=(v, 1))
            centre = centre + rng.uniform(-aug.shift, aug.shift, size=(v, 2)) * side
            boxes = np.concatenate([centre - side / 2, centre + side / 2], -1)

        crops_u8 = []
        for i in range(v):
            crop = crop_image(sample["images"][i], boxes[i], s, pre=img_aff[i])
            if aug is not None:
                crop = photometric(crop, aug, rng)
            crops_u8.append(crop)
        cropped_masks = {}
        for key, out_key, what in (("masks", "hand_masks", "hand mask"),
                                   ("object_masks", "object_masks", "object mask")):
            masks = sample.get(key)
            if masks is None:
                continue
            for i, m in enumerate(masks):
                if np.shape(m)[:2] != np.shape(sample["images"][i])[:2]:
                    raise DatasetError(f"{what} {i} is {np.shape(m)[1]}x{np.shape(m)[0]} px, its image "
                                       f"{np.shape(sample['images'][i])[1]}x{np.shape(sample['images'][i])[0]}",
                                       sample.get("key"))
            cropped_masks[out_key] = np.stack(
                [crop_image(np.asarray(masks[i], np.uint8), boxes[i], s, pre=img_aff[i]) for i in range(v)])
        j2d_crop = crops.crop_from_img(torch.as_tensor(j2d_virt), torch.as_tensor(boxes), s).numpy()
        inside = crops.inside(j2d_crop, s)
        vis_out = vis & inside

        geo = dict(sample)
        geo["cam_from_ref"] = (rot @ np.asarray(sample["cam_from_ref"], np.float64)).astype(np.float32)
        if not np.allclose(rot[0], np.eye(4)):
            geo = rebase_sample(geo, 0)  # view 0's rotated camera is the new reference frame

        heatmaps = self.codec.encode(j2d_crop, vis_out)

        imgs = normalize_crops(np.stack(crops_u8), self.spec.normalization)
        joints_ref = np.asarray(geo["joints_ref"], np.float32)
        out: dict[str, Any] = {
            "images": torch.from_numpy(imgs),
            "boxes": torch.from_numpy(boxes.astype(np.float32)),
            "intrinsics": torch.from_numpy(k_all.astype(np.float32)),
            "dist": torch.from_numpy(dist.astype(np.float32)),
            "cam_from_ref": torch.from_numpy(np.asarray(geo["cam_from_ref"], np.float32)),
            "joints_2d_crop": torch.from_numpy(j2d_crop.astype(np.float32)),
            "joints_vis": torch.from_numpy(vis_out.astype(np.float32)),
            "heatmaps": torch.from_numpy(heatmaps),
            "joints_ref": torch.from_numpy(joints_ref),
            "joints_rel": torch.from_numpy(joints_ref - joints_ref[WRIST]),
            "root_ref": torch.from_numpy(joints_ref[WRIST].copy()),
            "view_mask": torch.ones(v, dtype=torch.bool),
            "key": str(sample.get("key", "")),
        }
        for key in ("vertices_ref", "mano_pose", "mano_betas"):
            if key in geo:
                out[key] = torch.from_numpy(np.asarray(geo[key], np.float32))
        for key, m in cropped_masks.items():
            out[key] = torch.from_numpy(m)
        if self.pad_views is not None:
            out = pad_views(out, self.pad_views)
        return out


def pad_views(sample: dict[str, Any], num: int) -> dict[str, Any]:
    """Pad a transformed sample's per-view tensors to ``num`` views (``view_mask`` False for padding).

    Padding views have zero images, heatmaps, joints and visibility, identity extrinsics, view 0's K
    and the box [0, 0, S, S]. A sample with more than ``num`` views is an error.
    """
    v = sample["images"].shape[0]
    if v > num:
        raise DatasetError(f"sample has {v} views, more than pad_views={num}", sample.get("key"))
    if v == num:
        return sample
    n = num - v
    out = dict(sample)
    s = sample["images"].shape[-1]

    def cat(key: str, fill: torch.Tensor) -> None:
        out[key] = torch.cat([sample[key], fill.to(sample[key].dtype).expand(n, *fill.shape[1:])], 0)

    cat("images", torch.zeros(1, *sample["images"].shape[1:]))
    cat("boxes", torch.tensor([[0.0, 0.0, s, s]]))
    cat("intrinsics", sample["intrinsics"][:1])
    cat("dist", torch.zeros(1, 5))
    cat("cam_from_ref", torch.eye(4)[None])
    cat("joints_2d_crop", torch.zeros(1, *sample["joints_2d_crop"].shape[1:]))
    cat("joints_vis", torch.zeros(1, *sample["joints_vis"].shape[1:]))
    cat("heatmaps", torch.zeros(1, *sample["heatmaps"].shape[1:]))
    cat("view_mask", torch.zeros(1, dtype=torch.bool))
    if "fusion_mask" in sample:
        cat("fusion_mask", torch.zeros(1, dtype=torch.bool))
    for key in ("hand_masks", "object_masks"):
        if key in sample:
            cat(key, torch.zeros(1, *sample[key].shape[1:], dtype=torch.uint8))
    return out


def collate_multiview(batch: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """``default_collate`` after padding every sample to the batch's largest V (``view_mask`` marks
    real views). Samples that already share V (e.g. ``pad_views`` set) collate unchanged."""
    vmax = max(b["images"].shape[0] for b in batch)
    padded = [pad_views(b, vmax) for b in batch]
    return torch.utils.data.default_collate(padded)
