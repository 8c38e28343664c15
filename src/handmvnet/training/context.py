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
patch of a background from a bank of ``bank`` realistic-style backgrounds
(:func:`handmvnet.synth.backgrounds.realistic_background`: procedural rooms, labs and free photographs),
drawn once per process from the run's seed: a random square window (35–100 % of the background's
shorter side), sometimes mirrored, resized to the crop. The mask's edge is softened by one pixel. The
swap happens on the transformed sample — after the cache, so a cached split gets a new draw in every
epoch — from its own stream ``default_rng([seed, epoch, index, 1])``: view dropout and the augmentation
draw exactly as without it. The ``hand_masks`` are taken out of the sample afterwards, so batches never
carry them.

Where the held object covers the hand, the mask has a hole and the background shows through: the
object goes with the scene, like the arm, the shadows and the table.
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
        """The backgrounds (H, W, 3) uint8 RGB, drawn on first use (in the loader worker that uses them)."""
        if self._bank is None:
            from ..synth.backgrounds import realistic_background

            self._bank = [realistic_background(np.random.default_rng([self.seed, 2, i]), BANK_SIZE, [])
                          for i in range(self.cfg.bank)]
        return self._bank

    def __call__(self, out: dict[str, Any], rng: np.random.Generator) -> dict[str, Any]:
        """``out`` (a transformed sample with ``hand_masks``) with swapped views and no ``hand_masks``.

        The swapped views are written into ``out["images"]`` in place:
        :class:`~handmvnet.training.datamodule.SeededSplit` hands over a sample of its own (a fresh
        transform, or its copy of the cached one)."""
        if "hand_masks" not in out:
            raise DatasetError("data.context_swap needs hand masks, and this sample has none",
                               out.get("key"))
        out = dict(out)
        masks = out.pop("hand_masks")
        if self.cfg.prob <= 0:
            return out
        real = out["view_mask"]
        swap = rng.random(len(masks)) < self.cfg.prob
        views = [i for i in range(len(masks)) if swap[i] and bool(real[i])]
        if not views:
            return out
        images = out["images"]
        s = images.shape[-1]
        bank = self.bank()
        patches = []
        for _ in views:
            bg = bank[int(rng.integers(len(bank)))]
            h, w = bg.shape[:2]
            side = int(round(rng.uniform(0.35, 1.0) * min(h, w)))
            y, x = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
            patch = bg[y:y + side, x:x + side]
            if rng.random() < 0.5:
                patch = patch[:, ::-1]
            interp = cv2.INTER_AREA if side > s else cv2.INTER_LINEAR
            patches.append(cv2.resize(np.ascontiguousarray(patch), (s, s), interpolation=interp))
        backgrounds = torch.from_numpy(normalize_crops(np.stack(patches), self.normalization))
        for k, i in enumerate(views):
            hand = cv2.GaussianBlur(masks[i].numpy().astype(np.float32) / 255.0, (3, 3), 0)
            alpha = torch.from_numpy(hand)[None].to(images.dtype)
            images[i] = alpha * images[i] + (1 - alpha) * backgrounds[k]
        return out
