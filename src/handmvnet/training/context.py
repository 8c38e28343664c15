"""Context swap: training views shown in front of another scene (:class:`~.config.ContextSwap`).

Why: a model trained on the realistic renders learns from everything in its crops, not only the hand —
the shadow on the table, the arm, the held object, the table's edge. Those are real cues, but ones that
change from scene to scene (another studio, another table, no shadow, a sleeve), and a model that
leans on them breaks where they differ. Measured on the quick start (mvhand rig, 300 test samples,
MPJPE_rel): the realistic-render model scored 29.6 mm on its own test split but 40.6 mm once everything
around the hand's mask was painted grey (the classic-render model: 38.9 and 38.0, so it did not lean on
the scene), and 54.2 mm on the classic renders. Swapping the scene behind some training views takes the
cue away where it would mislead (see ``configs/quickstart_synth.yaml`` for what it does to the scores).

How: with probability ``prob`` per view (real views only, not padding), the crop's pixels outside the
view's hand mask (``hand_masks``: the native format's ``mask_<v>.png``, cropped with the image) become a
patch of a background from a bank of ``bank`` backgrounds of the synthetic generator
(``backgrounds``: realistic-style rooms, labs and free photographs,
:func:`handmvnet.synth.backgrounds.realistic_background`; the classic style's random patterns,
:func:`handmvnet.synth.scene.procedural_background`; or both; with the images of ``folder`` when given),
drawn once per process from the run's seed: a random square window (35–100 % of the background's
shorter side), sometimes mirrored, resized to the crop. The mask's edge is softened by one pixel. The
swap happens on the transformed sample — after the cache, so a cached split gets a new draw in every
epoch — from its own stream ``default_rng([seed, epoch, index, 1])``: view dropout and the augmentation
draw exactly as without it. The ``hand_masks`` are taken out of the sample afterwards, so batches never
carry them.

The objects stay where the dataset has their masks (``objects_<v>.png``, which ``handmvnet synth``
writes beside the hand masks; ``object_masks`` once cropped): the held object, a standing one, a floating
occluder. Without them (datasets rendered before they existed) the objects go with the scene, and where
a held object covers the hand, the background shows through the hole in the hand's mask.

``occluders`` (after the swap, from the same stream; no masks needed): per real view with that
probability, one or two shapes over a random joint (an ellipse, a stretched box or a polygon of 3–7
corners, 15–45 % of the crop), filled with a bank patch or a plain colour shaded by one, their edge
softened by a pixel. The labels stay.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np
import torch

from ..codec import normalize_crops
from ..errors import DatasetError
from .config import ContextSwap

#: Size (W, H) of the bank's backgrounds: a frame of the quick-start rig.
BANK_SIZE = (320, 240)


class ContextSwapper:
    """Applies :class:`ContextSwap` to transformed samples; ``normalization`` is the input spec's."""

    def __init__(self, cfg: ContextSwap, normalization: str, seed: int = 0):
        self.cfg, self.normalization, self.seed = cfg, normalization, int(seed)
        self._bank: list[np.ndarray] | None = None

    def bank(self) -> list[np.ndarray]:
        """The backgrounds (H, W, 3) uint8 RGB, drawn on first use (in the loader worker that uses them):
        background ``i`` from ``default_rng([seed, 2, i])``, of the kind ``cfg.backgrounds`` names (for
        ``both``: realistic at even ``i``, random at odd ``i``), with ``cfg.folder``'s images when given."""
        if self._bank is None:
            from ..synth.backgrounds import realistic_background
            from ..synth.scene import list_background_images, sample_background

            files = list_background_images(self.cfg.folder)
            kinds = {"realistic": ("realistic",), "random": ("random",), "both": ("realistic", "random")}
            kind = kinds[self.cfg.backgrounds]
            self._bank = []
            for i in range(self.cfg.bank):
                draw = realistic_background if kind[i % len(kind)] == "realistic" else sample_background
                self._bank.append(draw(np.random.default_rng([self.seed, 2, i]), BANK_SIZE, files))
        return self._bank

    def __call__(self, out: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """``out`` (a transformed sample; with ``hand_masks`` when ``prob`` > 0) with swapped and occluded
        views and no ``hand_masks``.

        The views are written into ``out["images"]`` in place:
        :class:`~handmvnet.training.datamodule.SeededSplit` hands over a sample of its own (a fresh
        transform, or its copy of the cached one). The occluders are drawn after the swap, from the same
        stream, so ``occluders: 0`` leaves the swap's draws as they were."""
        if "hand_masks" not in out and self.cfg.prob > 0:
            raise DatasetError("data.context_swap needs hand masks, and this sample has none",
                               out.get("key"))
        out = dict(out)
        masks = out.pop("hand_masks", None)
        objects = out.pop("object_masks", None)
        if self.cfg.prob > 0:
            if objects is not None:  # the objects stay with the hand: a held one covers part of it
                masks = torch.maximum(masks, objects)
            self._swap(out, masks, rng)
        if self.cfg.occluders > 0:
            self._occlude(out, rng)
        return out

    def _patch(self, rng: np.random.Generator, s: int) -> np.ndarray:
        """A random square window of a random bank background (35–100 % of its shorter side), sometimes
        mirrored, resized to (s, s, 3) uint8."""
        bank = self.bank()
        bg = bank[int(rng.integers(len(bank)))]
        h, w = bg.shape[:2]
        side = int(round(rng.uniform(0.35, 1.0) * min(h, w)))
        y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
        patch = bg[y:y + side, x:x + side]
        if rng.random() < 0.5:
            patch = patch[:, ::-1]
        interp = cv2.INTER_AREA if side > s else cv2.INTER_LINEAR
        return cv2.resize(np.ascontiguousarray(patch), (s, s), interpolation=interp)

    def _swap(self, out: dict[str, Any], masks: torch.Tensor, rng: np.random.Generator) -> None:
        real = out["view_mask"]
        swap = rng.random(len(masks)) < self.cfg.prob
        views = [i for i in range(len(masks)) if swap[i] and bool(real[i])]
        if not views:
            return
        images = out["images"]
        s = images.shape[-1]
        patches = [self._patch(rng, s) for _ in views]
        backgrounds = torch.from_numpy(normalize_crops(np.stack(patches), self.normalization))
        for k, i in enumerate(views):
            hand = cv2.GaussianBlur(masks[i].numpy().astype(np.float32) / 255.0, (3, 3), 0)
            alpha = torch.from_numpy(hand)[None].to(images.dtype)
            images[i] = alpha * images[i] + (1 - alpha) * backgrounds[k]

    def _occlude(self, out: dict[str, Any], rng: np.random.Generator) -> None:
        images, real = out["images"], out["view_mask"]
        s = images.shape[-1]
        hit = rng.random(len(images)) < self.cfg.occluders
        for i in range(len(images)):
            if not (hit[i] and bool(real[i])):
                continue
            joints = out["joints_2d_crop"][i].numpy()
            for _ in range(int(rng.integers(1, 3))):
                alpha = np.zeros((s, s), np.float32)
                cx, cy = joints[int(rng.integers(len(joints)))] + rng.normal(0, 0.05 * s, 2)
                r = rng.uniform(0.15, 0.45) * s / 2  # half the shape's size
                kind = rng.random()
                if kind < 0.4:  # an ellipse
                    cv2.ellipse(alpha, (round(cx), round(cy)), (max(1, round(r)),
                                max(1, round(r * rng.uniform(0.3, 1.0)))), float(rng.uniform(0, 180)),
                                0, 360, 1.0, -1)
                else:
                    if kind < 0.7:  # a box: four corners at right angles, stretched
                        angles = rng.uniform(0, 2 * np.pi) + np.arange(4) * np.pi / 2
                        radii, stretch = np.full(4, r), rng.uniform(0.3, 1.0)
                    else:  # a polygon of 3-7 corners
                        n = int(rng.integers(3, 8))
                        angles = np.sort(rng.uniform(0, 2 * np.pi, n))
                        radii, stretch = r * rng.uniform(0.5, 1.0, n), 1.0
                    pts = np.stack([np.cos(angles) * radii, np.sin(angles) * radii * stretch], 1)
                    a = rng.uniform(0, np.pi)
                    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
                    pts = pts @ rot.T + [cx, cy]
                    cv2.fillPoly(alpha, [np.round(pts).astype(np.int32)], 1.0)
                alpha = cv2.GaussianBlur(alpha, (3, 3), 0)
                fill = self._patch(rng, s)
                if rng.random() < 0.5:  # a plain thing: a random colour, shaded by the patch's grey
                    grey = fill.astype(np.float32).mean(-1, keepdims=True)
                    colour = rng.uniform(20, 235, 3)
                    fill = np.clip(colour * (0.6 + 0.4 * grey / max(float(grey.mean()), 1.0)), 0, 255)
                    fill = fill.astype(np.uint8)
                thing = torch.from_numpy(normalize_crops(fill[None], self.normalization))[0]
                a_t = torch.from_numpy(alpha)[None].to(images.dtype)
                images[i] = a_t * thing + (1 - a_t) * images[i]
