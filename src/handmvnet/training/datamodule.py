"""The Lightning data module, with a deterministic, resumable, rank-aware sampler.

A run stopped in the middle of an epoch and resumed from ``last.ckpt`` must see exactly the batches
the uninterrupted run would have seen, with any number of loader workers and with augmentation:

* **Order.** The training sampler draws epoch ``e``'s order from ``seed + e`` alone, shards it over the
  DDP ranks itself (``use_distributed_sampler=False``), and its loader implements ``state_dict`` /
  ``load_state_dict`` — Lightning stores that state in the checkpoint and restores it, and the sampler
  then skips the batches already trained on.
* **Augmentation** (and view dropout). The sampler yields ``(index, epoch)`` and :class:`SeededSplit`
  transforms sample ``index`` of epoch ``e`` with ``numpy.random.default_rng([seed, e, index])``: a
  pure function of the sample and the epoch, not of a worker's random state (which a resumed run
  cannot reproduce, since its workers start afresh and see the batches in another order), so nothing
  about augmentation needs storing in the checkpoint.

The position is counted by the module (``note_train_batch`` at the start of every training batch), not
by the iterator, because Lightning's fetcher pre-fetches one batch ahead of the one being trained.
Datasets handed in ready-made (``HandDataModule(datasets=...)``) keep their own transform; only their
order is reproduced.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler, Subset

from ..codec import InputSpec
from ..data.registry import adapter_options, build_dataset
from ..data.schema import num_views
from ..data.transforms import MultiViewTransform, collate_multiview
from .config import DataConfig
from .context import ContextSwapper
from .views import ViewDropoutTransform


class ResumableSampler(Sampler[int]):
    """Per-epoch permutation from ``seed + epoch``, sharded over ``world`` ranks, resumable mid-epoch.

    Each rank gets ``ceil(n / world)`` indices (the permutation is padded by wrapping, as
    ``DistributedSampler`` does). ``skip`` indices at the start of the current epoch are left out.
    """

    def __init__(self, size: int, seed: int = 0, shuffle: bool = True, rank: int = 0, world: int = 1):
        self.size, self.seed, self.shuffle, self.rank, self.world = size, seed, shuffle, rank, world
        self.epoch = 0
        self.skip = 0
        self.per_rank = math.ceil(size / world) if size else 0

    def set_epoch(self, epoch: int) -> None:
        """Called by Lightning at each epoch start; a new epoch starts from its first index."""
        if epoch != self.epoch:
            self.epoch, self.skip = epoch, 0

    def indices(self) -> list[int]:
        """This rank's indices for the current epoch, before skipping."""
        if self.shuffle:
            order = np.random.default_rng(self.seed + self.epoch).permutation(self.size).tolist()
        else:
            order = list(range(self.size))
        total = self.per_rank * self.world
        order = (order * (total // max(len(order), 1) + 1))[:total]
        return order[self.rank::self.world]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        """``(index, epoch)`` pairs (see :class:`SeededSplit`)."""
        idx = self.indices()[self.skip:]
        self.skip = 0
        return iter([(i, self.epoch) for i in idx])

    def __len__(self) -> int:
        return self.per_rank


class ResumableDataLoader(DataLoader):
    """A DataLoader over a :class:`ResumableSampler` whose position Lightning saves and restores."""

    def __init__(self, dataset: Dataset, sampler: ResumableSampler, batch_size: int, **kwargs: Any):
        super().__init__(dataset, batch_size=batch_size, sampler=sampler, **kwargs)
        self.batches_started = 0
        self._epoch_of_count = sampler.epoch

    def note_batch(self) -> None:
        """Count one training batch started in the sampler's current epoch."""
        if self._epoch_of_count != self.sampler.epoch:
            self._epoch_of_count, self.batches_started = self.sampler.epoch, 0
        self.batches_started += 1

    def state_dict(self) -> dict[str, int]:
        return {"epoch": int(self.sampler.epoch), "batches": int(self.batches_started)}

    def load_state_dict(self, state: dict[str, int]) -> None:
        self.sampler.epoch = int(state["epoch"])
        self._epoch_of_count = self.sampler.epoch
        self.batches_started = int(state["batches"])
        done = self.batches_started * int(self.batch_size or 1)
        self.sampler.skip = done if done < len(self.sampler) else 0


class SeededSplit(Dataset):
    """A split whose sample ``index`` of epoch ``epoch`` is ``transform(raw, rng)`` with
    ``rng = default_rng([seed, epoch, index])``; indexed by the ``(index, epoch)`` pairs of
    :class:`ResumableSampler` (a plain int means epoch 0). ``transform`` None returns ``dataset[index]``.

    ``cache``: keep each transformed sample in memory from its first use on (in the loader worker that
    made it), for a transform that draws nothing (no augmentation; see ``DataConfig.cache``). A
    :class:`ViewDropoutTransform`'s masks are then drawn anew for every epoch on the cached sample, with
    the same draws as without the cache.

    ``context``: a :class:`~handmvnet.training.context.ContextSwapper` applied to every transformed
    sample (cached or not) with its own stream ``default_rng([seed, epoch, index, 1])``.
    """

    def __init__(self, dataset: Dataset, transform: Any = None, seed: int = 0, cache: bool = False,
                 context: Any = None):
        self.dataset, self.transform, self.seed, self.context = dataset, transform, int(seed), context
        self._cache: dict[int, tuple[int, Any]] | None = {} if cache and transform is not None else None
        # with a cache: the transform that is cached, and the view dropout drawn on top of it per epoch
        self._dropout = transform if isinstance(transform, ViewDropoutTransform) else None
        self._base = self._dropout.transform if self._dropout is not None else transform
        random_reference = self._dropout is not None and self._dropout.cfg.random_reference
        if self._cache is not None and (getattr(self._base, "augment", None) is not None or random_reference):
            raise ValueError("a cached split needs a transform that draws nothing: no augmentation and "
                             "no random reference view")

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: int | tuple[int, int]) -> Any:
        index, epoch = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (int(key), 0)
        rng = np.random.default_rng([self.seed, epoch, index])
        if self._cache is not None:
            out = self._cached(index, rng)
        else:
            out = self.dataset[index]
            if self.transform is None:
                return out
            out = self.transform(out, rng=rng)
        if self.context is not None:
            out = self.context(out, np.random.default_rng([self.seed, epoch, index, 1]))
        return out

    def _cached(self, index: int, rng: np.random.Generator) -> Any:
        hit = self._cache.get(index)
        if hit is None:  # the base transform draws nothing (checked above): any generator will do
            sample = self.dataset[index]
            hit = self._cache[index] = (num_views(sample), self._base(sample, rng=np.random.default_rng(0)))
        v, kept = hit
        out = {k: _copy(x) for k, x in kept.items()}  # what a user does to its sample stays out of the cache
        return self._dropout.mask_transformed(out, v, rng) if self._dropout is not None else out


def _copy(x: Any) -> Any:
    if torch.is_tensor(x):
        return x.clone()
    return x.copy() if isinstance(x, np.ndarray) else x


def _limit(ds: Dataset, n: int | None) -> Dataset:
    return Subset(ds, list(range(min(n, len(ds))))) if n is not None and n < len(ds) else ds


def build_transform(cfg: DataConfig, train: bool, spec: InputSpec
                    ) -> MultiViewTransform | ViewDropoutTransform:
    """The sample transform (crops by the model's input ``spec``, heatmaps, tensors;
    ``cfg.augmentation`` when training and ``cfg.augment``; random view subsets when training and
    ``cfg.view_dropout.enabled``), from the typed sections as they are."""
    aug = cfg.augmentation if train and cfg.augment else None
    transform = MultiViewTransform(spec=spec, augment=aug, **dataclasses.asdict(cfg.transform))
    if train and cfg.view_dropout.enabled:
        return ViewDropoutTransform(transform, cfg.view_dropout)
    return transform


def build_split(cfg: DataConfig, split: str, transform: Any = None, masks: bool = False) -> Dataset:
    """One split of the configured dataset (raw samples when ``transform`` is None); ``masks``: with the
    hand masks (native format)."""
    kwargs = adapter_options(cfg.format, cfg.options)
    if masks:
        kwargs["masks"] = True
    if cfg.views is not None:
        kwargs["views"] = list(cfg.views)
    return build_dataset(cfg.format, cfg.root, split, transform=transform, **kwargs)


class HandDataModule(pl.LightningDataModule):
    """Train / val loaders of one dataset. ``datasets`` may be given directly (tests, notebooks)."""

    def __init__(self, cfg: DataConfig, spec: InputSpec, seed: int = 0,
                 datasets: dict[str, Dataset] | None = None):
        super().__init__()
        self.cfg, self.seed, self.spec = cfg, seed, spec
        self.datasets: dict[str, Dataset] = dict(datasets or {})
        self._train_loader: ResumableDataLoader | None = None

    def setup(self, stage: str | None = None) -> None:
        if "train" not in self.datasets:
            swap = self.cfg.context_swap.prob > 0
            raw = _limit(build_split(self.cfg, self.cfg.train_split, masks=swap),
                         self.cfg.limit_train_samples)
            transform = build_transform(self.cfg, True, self.spec)
            cs = self.cfg.context_swap
            context = (ContextSwapper(cs, self.spec.normalization, self.seed)
                       if swap or cs.occluders > 0 else None)
            self.datasets["train"] = SeededSplit(raw, transform, self.seed, cache=self.cfg.cache,
                                                 context=context)
        elif not isinstance(self.datasets["train"], SeededSplit):
            self.datasets["train"] = SeededSplit(self.datasets["train"])
        if "val" not in self.datasets and self.cfg.val_split:
            transform = build_transform(self.cfg, False, self.spec)
            ds = build_split(self.cfg, self.cfg.val_split, transform)
            self.datasets["val"] = _limit(ds, self.cfg.limit_val_samples)

    def _rank_world(self) -> tuple[int, int]:
        trainer = self.trainer
        if trainer is None:
            return 0, 1
        return int(trainer.global_rank), int(trainer.world_size)

    def train_dataloader(self) -> ResumableDataLoader:
        rank, world = self._rank_world()
        ds = self.datasets["train"]
        sampler = ResumableSampler(len(ds), seed=self.seed, shuffle=True, rank=rank, world=world)
        self._train_loader = ResumableDataLoader(
            ds, sampler, batch_size=self.cfg.batch_size, num_workers=self.cfg.num_workers, drop_last=False,
            persistent_workers=self.cfg.num_workers > 0, collate_fn=collate_multiview,
            generator=torch.Generator().manual_seed(self.seed),  # iterators must not draw from the global RNG
        )
        return self._train_loader

    def val_dataloader(self) -> DataLoader | list:
        ds = self.datasets.get("val")
        if ds is None or len(ds) == 0:
            return []
        rank, world = self._rank_world()
        sampler = ResumableSampler(len(ds), shuffle=False, rank=rank, world=world)
        return DataLoader(SeededSplit(ds), batch_size=self.cfg.val_batch_size or self.cfg.batch_size,
                          sampler=sampler, num_workers=self.cfg.num_workers, collate_fn=collate_multiview,
                          generator=torch.Generator().manual_seed(self.seed))

    def note_train_batch(self) -> None:
        """Called by the module at each training batch start (see the module docstring)."""
        if self._train_loader is not None:
            self._train_loader.note_batch()
