"""``data.context_swap``: training views shown in front of another scene. The hand's pixels stay, the rest
changes; the draws are a function of (seed, epoch, index), the same with and without the cache, and leave
view dropout's draws alone; the hand masks are cropped exactly as the images; bad set-ups are refused."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from _synthfix import make_synth
from handmvnet.codec import InputSpec, denormalize_crop
from handmvnet.data.transforms import Augmentation, MultiViewTransform
from handmvnet.errors import ConfigError, DatasetError
from handmvnet.training.config import ContextSwap, DataConfig, ViewDropout, load_train_config
from handmvnet.training.context import ContextSwapper
from handmvnet.training.datamodule import SeededSplit, build_split, build_transform

SPEC = InputSpec(64, 16)


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    return make_synth(tmp_path_factory.mktemp("context") / "ds", samples=8, views=4, seed=7)


def _split(synth: Path, prob: float, cache: bool = False, dropout: bool = False, seed: int = 3):
    cfg = DataConfig(root=synth, augment=False, context_swap=ContextSwap(prob, bank=6),
                     view_dropout=ViewDropout(dropout, 2, prob=0.7))
    context = ContextSwapper(cfg.context_swap, SPEC.normalization, seed) if prob > 0 else None
    raw = build_split(cfg, "train", masks=prob > 0)
    return SeededSplit(raw, build_transform(cfg, True, SPEC), seed, cache=cache, context=context)


def _inner_outer(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels surely of the hand (all of their 3x3 neighbours fully hand) and surely not (none of them)."""
    k = np.ones((3, 3), np.uint8)
    return cv2.erode(mask, k) == 255, cv2.dilate(mask, k) == 0


def test_the_hand_stays_and_the_scene_changes(synth):
    plain, swapped = _split(synth, 0.0), _split(synth, 1.0)
    masked = build_transform(DataConfig(root=synth, augment=False), True, SPEC)
    raw = build_split(DataConfig(root=synth), "train", masks=True)
    checked = 0
    for i in range(len(raw)):
        a, b = plain[(i, 0)], swapped[(i, 0)]
        assert "hand_masks" not in b and a.keys() == b.keys()
        masks = masked(raw[i])["hand_masks"].numpy()
        for v in range(len(masks)):
            inner, outer = _inner_outer(masks[v])
            if inner.sum() < 20 or outer.sum() < 200:
                continue
            d = (b["images"][v] - a["images"][v]).abs().amax(0).numpy()
            assert d[inner].max() < 1e-4  # the hand's own pixels are untouched (float rounding of the blend)
            assert (d[outer] > 0.05).mean() > 0.8  # the scene behind it is another one
            checked += 1
        for k in ("heatmaps", "joints_2d_crop", "joints_rel", "boxes"):
            torch.testing.assert_close(b[k], a[k], rtol=0, atol=0)  # the labels do not move
    assert checked >= 8


def test_draws_depend_on_seed_epoch_and_index_only_and_the_cache_changes_nothing(synth):
    a, b = _split(synth, 0.5, dropout=True), _split(synth, 0.5, cache=True, dropout=True)
    no_swap = _split(synth, 0.0, dropout=True)
    changed_between_epochs = False
    for epoch in range(3):
        for i in range(len(a)):
            x, y = a[(i, epoch)], b[(i, epoch)]
            torch.testing.assert_close(y["images"], x["images"], rtol=0, atol=0)
            # view dropout draws what it draws without the swap
            assert torch.equal(x["fusion_mask"], no_swap[(i, epoch)]["fusion_mask"])
            if epoch and not torch.equal(x["images"], a[(i, epoch - 1)]["images"]):
                changed_between_epochs = True
    assert changed_between_epochs  # a cached split is swapped anew in every epoch
    other_seed = _split(synth, 0.5, seed=4)
    assert any(not torch.equal(other_seed[(i, 0)]["images"], a[(i, 0)]["images"]) for i in range(len(a)))


def test_the_share_of_swapped_views_follows_prob(synth):
    split = _split(synth, 0.3, cache=True)
    plain = _split(synth, 0.0, cache=True)
    swapped = total = 0
    for epoch in range(12):
        for i in range(len(split)):
            x, y = split[(i, epoch)]["images"], plain[(i, epoch)]["images"]
            swapped += int(((x - y).abs().flatten(1).amax(1) > 0).sum())
            total += len(x)
    assert 0.2 < swapped / total < 0.4, swapped / total  # 384 views: 3 sd of a binomial is about ±0.07


def test_hand_masks_are_cropped_with_the_image_under_geometric_augmentation(synth):
    raw = build_split(DataConfig(root=synth), "train", masks=True)[0]
    raw = dict(raw)
    raw["images"] = [np.repeat(m[..., None], 3, -1) for m in raw["masks"]]  # the image *is* the mask
    aug = Augmentation(scale=0.2, shift=0.1, rotation_deg=30.0)
    out = MultiViewTransform(spec=SPEC, augment=aug)(raw, rng=np.random.default_rng(11))
    for v in range(len(raw["masks"])):
        img = denormalize_crop(out["images"][v], SPEC.normalization)[..., 0].astype(int)
        assert np.abs(img - out["hand_masks"][v].numpy().astype(int)).max() <= 1  # rounding only
        assert out["hand_masks"][v].numpy().max() > 200  # the hand is in the crop


def test_a_dataset_without_masks_is_refused_with_its_sample(synth, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(synth, bare)
    for m in bare.glob("samples/*/mask_*.png"):
        m.unlink()
    split = _split(bare, 1.0)
    with pytest.raises(DatasetError, match="no hand masks") as err:
        split[(0, 0)]
    assert "samples" in str(err.value)


@pytest.mark.parametrize("over, words", [
    (["data.context_swap.prob=1.5"], "'data.context_swap.prob' must be in [0, 1]"),
    (["data.context_swap.prob=0.5", "data.context_swap.bank=0"],
     "'data.context_swap.bank' must be at least 1"),
    (["data.context_swap.prob=0.5", "data.format=dexycb"], "needs the hand masks of the native format"),
])  # fmt: skip
def test_bad_context_swap_settings_are_refused(synth, over, words):
    config = Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml"
    with pytest.raises(ConfigError) as err:
        load_train_config(config, [f"data.root={synth}", *over])
    assert words in str(err.value) and "\n" not in str(err.value)


def test_training_with_the_swap_resumes_exactly_and_differs_from_training_without(synth, tmp_path):
    from _resumefix import resume_spec, run_whole_and_resumed
    from handmvnet.training.run import fit

    a, b, _ = run_whole_and_resumed(synth, tmp_path, extra=("data.context_swap.prob=1.0",))
    # bit-exact on purpose, as in test_train_run: one process, the same shapes, threads and kernels
    for k in a:
        assert torch.equal(a[k], b[k]), k
    fit(resume_spec(synth, tmp_path / "plain"))
    last = tmp_path / "plain" / "run" / "checkpoints" / "last.pt"
    plain = torch.load(last, weights_only=True)["state_dict"]
    w = next(k for k in a if k.startswith("backbone."))
    assert not torch.equal(plain[w], a[w])  # the swapped crops reached the network
