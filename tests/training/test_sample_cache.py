"""``data.cache``: a cached training split gives the same samples as an uncached one in every epoch (view
dropout's masks drawn anew per epoch, with the same draws), reads each raw sample once, and is refused
where the transform draws (augmentation, a random reference view)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import Dataset

from _synthfix import make_synth
from handmvnet.codec import InputSpec
from handmvnet.training.config import DataConfig, ViewDropout
from handmvnet.training.datamodule import SeededSplit, build_split, build_transform

SPEC = InputSpec(64, 16)


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    return make_synth(tmp_path_factory.mktemp("cache") / "ds", samples=8, views=4, seed=5)


class _Counting(Dataset):
    def __init__(self, ds):
        self.ds, self.reads = ds, []

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        self.reads.append(i)
        return self.ds[i]


@pytest.mark.parametrize("dropout", [False, True])
def test_a_cached_split_gives_the_uncached_samples_and_reads_each_once(synth, dropout):
    cfg = DataConfig(root=synth, augment=False, view_dropout=ViewDropout(dropout, 2, prob=0.7))
    raw = _Counting(build_split(cfg, "train"))
    plain = SeededSplit(build_split(cfg, "train"), build_transform(cfg, True, SPEC), seed=3)
    cached = SeededSplit(raw, build_transform(cfg, True, SPEC), seed=3, cache=True)
    n = len(raw)
    masks = set()
    for epoch in range(4):
        for i in range(n):
            a, b = plain[(i, epoch)], cached[(i, epoch)]
            assert a.keys() == b.keys()
            for k, v in a.items():
                if torch.is_tensor(v):
                    torch.testing.assert_close(b[k], v, rtol=0, atol=0, msg=k)
                else:
                    assert np.array_equal(np.asarray(b[k]), np.asarray(v)), k
            if dropout:
                masks.add(tuple(b["fusion_mask"].tolist()))
    assert sorted(raw.reads) == list(range(n))  # each raw sample decoded and cropped once
    assert len(masks) > 1 if dropout else not masks  # the masks are drawn anew, not cached


def test_a_cached_sample_is_not_changed_by_its_users(synth):
    cfg = DataConfig(root=synth, augment=False, view_dropout=ViewDropout(True, 2, prob=1.0))
    cached = SeededSplit(build_split(cfg, "train"), build_transform(cfg, True, SPEC), cache=True)
    first = cached[(0, 0)]
    first["fusion_mask"][:] = False  # a user changing its batch
    first["view_mask"][:] = False
    again = cached[(0, 0)]
    assert bool(again["view_mask"].all()) and bool(again["fusion_mask"][0])


@pytest.mark.parametrize("over, words", [
    ([], "set 'data.augment: false'"),
    (["data.augment=false", "data.view_dropout.enabled=true", "data.view_dropout.random_reference=true"],
     "no 'data.view_dropout.random_reference'"),
])  # fmt: skip
def test_cache_with_a_drawing_transform_is_refused(synth, over, words):
    from handmvnet.errors import ConfigError
    from handmvnet.training.config import load_train_config

    config = Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml"
    with pytest.raises(ConfigError) as e:
        load_train_config(config, [f"data.root={synth}", "data.cache=true", "data.augment=true", *over])
    assert words in str(e.value) and "\n" not in str(e.value)
    cfg = DataConfig(root=synth, augment=True)
    with pytest.raises(ValueError, match="no augmentation"):
        SeededSplit(build_split(cfg, "train"), build_transform(cfg, True, SPEC), cache=True)
