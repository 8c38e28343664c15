"""View dropout: random view subsets of the training samples (:class:`~.config.ViewDropout`).

Dropped views are **masked**, not removed: the transformed sample keeps all V views, and
``fusion_mask[v]`` is False for the dropped ones (the training step passes it to the network as its
``view_mask``). Their 2D labels stay valid, so by default (``supervise_dropped``) ``view_mask``, which
weights the losses, keeps them: a dropped view still trains the backbone and the 2D head and receives
the reprojection of the fused 3D, which costs nothing since its crop goes through the backbone anyway
(measured on the quick start: see ``configs/quickstart_synth.yaml``). Why masking rather than dropping:

* indices never move, so a view's image, box, camera, 2D labels and heatmaps cannot come apart;
* the network already treats a masked view as absent (no token of it is ever a key of the fusion or of
  the root branch, and the present views' positional ranks are those of the subset alone), and every
  loss weights views by ``view_mask`` (:mod:`handmvnet.training.losses`);
* every sample of a batch keeps V views, so batches collate without padding; dropped views would be
  padded with zero crops, which would go through the backbone and into its BatchNorm statistics —
  masked views put real crops there, from the same distribution as evaluation's.

The cost: the backbone still computes the masked views (dropout is for robustness, not speed).

A random reference view is a reordering instead (the network's queries come from view 0 of every
sample of a batch): the views are put in the order ``[ref, the others in rig order]`` by
:func:`handmvnet.data.base.select_views`, which also re-bases ``cam_from_ref``, ``joints_ref``,
``vertices_ref`` and the MANO global rotation onto the reference camera.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..data.base import select_views
from ..data.schema import num_views
from .config import ViewDropout


def draw_views(v: int, cfg: ViewDropout, rng: np.random.Generator) -> tuple[list[int], list[bool]]:
    """The view order (reference first) and the kept views of one V-view sample.

    Returns ``order`` (a permutation of ``range(v)``; the identity unless ``cfg.random_reference``) and
    ``keep`` (V bools in the new order; ``keep[0]`` is the reference and always True). With probability
    ``cfg.prob`` (and when ``v > cfg.min_views``) ``keep`` holds ``k`` True values, ``k`` uniform in
    ``cfg.min_views .. v - 1``; else all V.
    """
    ref = int(rng.integers(v)) if cfg.random_reference else 0
    order = [ref, *(i for i in range(v) if i != ref)]
    k = v
    if v > cfg.min_views and rng.random() < cfg.prob:
        k = int(rng.integers(cfg.min_views, v))
    kept_others = rng.choice(np.arange(1, v), size=k - 1, replace=False) if k < v else np.arange(1, v)
    keep = [True] + [bool(i in kept_others) for i in range(1, v)]
    return order, keep


class ViewDropoutTransform:
    """``transform`` of a raw sample with :func:`draw_views` applied: reordered (random reference), with
    ``fusion_mask`` False on the dropped views (the views the fusion may see) and, unless
    ``cfg.supervise_dropped``, ``view_mask`` too (the views the losses use). Called as
    ``(sample, rng=...)`` by :class:`~handmvnet.training.datamodule.SeededSplit`."""

    def __init__(self, transform: Any, cfg: ViewDropout):
        self.transform, self.cfg = transform, cfg

    def __call__(self, sample: dict[str, Any], rng: np.random.Generator | None = None) -> dict[str, Any]:
        if rng is None:
            rng = np.random.default_rng(int(torch.randint(0, 2**62, (1,)).item()))
        # a stream of its own (spawning leaves ``rng`` untouched), so the augmentation of a sample is the
        # same with and without view dropout
        order, keep = draw_views(num_views(sample), self.cfg, rng.spawn(1)[0])
        if order != sorted(order):
            sample = select_views(sample, order)
        return self._mask(self.transform(sample, rng=rng), keep)

    def mask_transformed(self, out: dict[str, Any], v: int, rng: np.random.Generator) -> dict[str, Any]:
        """The masks of ``__call__`` applied to an already transformed sample of ``v`` raw views (a
        cached one), with the same draws from the same ``rng``: only without ``random_reference``, whose
        reordering re-bases the raw sample's labels before the transform."""
        if self.cfg.random_reference:
            raise ValueError("a random reference view reorders the raw sample: it cannot be applied to a "
                             "transformed one")
        _, keep = draw_views(v, self.cfg, rng.spawn(1)[0])
        return self._mask(dict(out), keep)

    def _mask(self, out: dict[str, Any], keep: list[bool]) -> dict[str, Any]:
        mask = out["view_mask"].clone()
        mask[: len(keep)] &= torch.tensor(keep)  # views padded after them stay False
        out["fusion_mask"] = mask
        if not self.cfg.supervise_dropped:
            out["view_mask"] = mask.clone()
        return out
