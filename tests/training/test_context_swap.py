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
        crops = masked(raw[i])
        masks, objects = crops["hand_masks"].numpy(), crops["object_masks"].numpy()
        for v in range(len(masks)):
            inner, _ = _inner_outer(masks[v])
            _, outer = _inner_outer(np.maximum(masks[v], objects[v]))  # neither hand nor object
            if inner.sum() < 20 or outer.sum() < 200:
                continue
            d = (b["images"][v] - a["images"][v]).abs().amax(0).numpy()
            assert d[inner].max() < 1e-4  # the hand's own pixels are untouched (float rounding of the blend)
            assert (d[outer] > 0.05).mean() > 0.8  # the scene behind it is another one
            checked += 1
        for k in ("heatmaps", "joints_2d_crop", "joints_rel", "boxes"):
            torch.testing.assert_close(b[k], a[k], rtol=0, atol=0)  # the labels do not move
    assert checked >= 8


def test_the_objects_stay_with_the_hand(synth):
    assert sorted(p.name for p in next((synth / "samples").iterdir()).glob("objects_*.png")) == \
        [f"objects_{v}.png" for v in range(4)]  # handmvnet synth writes them beside the hand masks
    plain, swapped = _split(synth, 0.0), _split(synth, 1.0)
    masked = build_transform(DataConfig(root=synth, augment=False), True, SPEC)
    raw = build_split(DataConfig(root=synth), "train", masks=True)
    checked = 0
    for i in range(len(raw)):
        crops = masked(raw[i])
        assert crops["object_masks"].shape == crops["hand_masks"].shape
        a, b = plain[(i, 0)], swapped[(i, 0)]
        assert "object_masks" not in b
        for v in range(len(crops["object_masks"])):
            inner, _ = _inner_outer(crops["object_masks"][v].numpy())
            if inner.sum() < 10:
                continue
            d = (b["images"][v] - a["images"][v]).abs().amax(0).numpy()
            assert d[inner].max() < 1e-4  # the object's pixels are kept like the hand's
            checked += 1
    assert checked >= 2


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
    # and a training config on it is refused when it is read, before any model is built
    config = Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml"
    with pytest.raises(ConfigError) as err:
        load_train_config(config, [f"data.root={bare}", "data.context_swap.prob=0.5"])
    msg = str(err.value)
    assert "needs the hand masks" in msg and str(bare / "samples") in msg and "\n" not in msg
    assert load_train_config(config, [f"data.root={bare}", "data.context_swap.occluders=0.5"])  # none needed
    # an unfinished sample folder (synth's ".tmp-" ones, which sort first) does not stand for the set
    (synth / "samples" / ".tmp-000099").mkdir()
    try:
        assert load_train_config(config, [f"data.root={synth}", "data.context_swap.prob=0.5"])
    finally:
        (synth / "samples" / ".tmp-000099").rmdir()


def _colourfulness(img: np.ndarray) -> float:
    """Mean spread between the channels of an (H, W, 3) uint8 image: 0 for grey."""
    f = img.astype(np.float32)
    return float((f.max(-1) - f.min(-1)).mean())


def test_occluders_cover_part_of_the_hand_without_masks_and_leave_the_labels(synth, tmp_path):
    bare = tmp_path / "bare"
    shutil.copytree(synth, bare)
    for m in bare.glob("samples/*/mask_*.png"):
        m.unlink()  # occluders need no masks
    cfg = DataConfig(root=bare, augment=False, context_swap=ContextSwap(0.0, bank=6, occluders=1.0))
    raw = build_split(cfg, "train")
    plain = SeededSplit(raw, build_transform(cfg, True, SPEC), 3)
    occluded = SeededSplit(raw, build_transform(cfg, True, SPEC), 3,
                           context=ContextSwapper(cfg.context_swap, SPEC.normalization, 3))
    shares, on_joints = [], 0
    for i in range(len(raw)):
        a, b = plain[(i, 0)], occluded[(i, 0)]
        for k in ("heatmaps", "joints_2d_crop", "joints_rel", "boxes", "joints_vis"):
            torch.testing.assert_close(b[k], a[k], rtol=0, atol=0)
        changed = (b["images"] - a["images"]).abs().amax(1) > 0.05  # (V, S, S)
        for v in range(len(changed)):
            shares.append(float(changed[v].float().mean()))
            j = a["joints_2d_crop"][v].round().long().clamp(0, SPEC.crop_size - 1)
            on_joints += int(changed[v][j[:, 1], j[:, 0]].any())
    shares = np.array(shares)
    assert (shares > 0.005).all() and np.median(shares) < 0.35, shares  # every view, in part
    assert on_joints >= 0.8 * len(shares)  # over the hand, not beside it
    off = ContextSwapper(ContextSwap(0.0, bank=6, occluders=0.0), SPEC.normalization, 3)
    assert torch.equal(off(plain[(0, 0)], np.random.default_rng(0))["images"], plain[(0, 0)]["images"])


def test_the_bank_holds_the_backgrounds_asked_for():
    realistic = ContextSwapper(ContextSwap(1.0, bank=6), SPEC.normalization, 5).bank()
    random = ContextSwapper(ContextSwap(1.0, bank=6, backgrounds="random"), SPEC.normalization, 5).bank()
    both = ContextSwapper(ContextSwap(1.0, bank=6, backgrounds="both"), SPEC.normalization, 5).bank()
    assert all(b.shape == (240, 320, 3) and b.dtype == np.uint8 for b in realistic + random + both)
    # the random patterns are the saturated kind, the realistic rooms and photographs muted
    colourful = [np.median([_colourfulness(b) for b in bank]) for bank in (random, realistic)]
    assert colourful[0] > 1.5 * colourful[1], colourful
    for i, b in enumerate(both):  # every other one of each kind, from the same draws
        assert np.array_equal(b, (realistic if i % 2 == 0 else random)[i])


def test_the_bank_uses_a_folder_of_the_users_images(tmp_path):
    folder = tmp_path / "empty_rig" / "cam0"
    folder.mkdir(parents=True)
    frame = np.zeros((120, 160, 3), np.uint8)
    frame[..., 0], frame[..., 2] = 255, 255  # magenta in BGR as in RGB: no colour of the generator's
    for i in range(3):
        cv2.imwrite(str(folder / f"frame{i}.png"), frame)
    for kind in ("realistic", "random"):
        bank = ContextSwapper(ContextSwap(1.0, bank=24, backgrounds=kind, folder=tmp_path),
                              SPEC.normalization, 1).bank()
        magenta = [bool(np.abs(b.astype(int) - [255, 0, 255]).max() <= 2) for b in bank]
        assert 9 <= sum(magenta) < 24, (kind, sum(magenta))  # 70 % of 24 (3 sd about ±7), not all


@pytest.mark.parametrize("over, words", [
    (["data.context_swap.prob=1.5"], "'data.context_swap.prob' must be in [0, 1]"),
    (["data.context_swap.prob=0.5", "data.context_swap.bank=0"],
     "'data.context_swap.bank' must be at least 1"),
    (["data.context_swap.prob=0.5", "data.format=dexycb"], "needs the hand masks of the native format"),
    (["data.context_swap.occluders=-0.1"], "'data.context_swap.occluders' must be in [0, 1]"),
])  # fmt: skip
def test_bad_context_swap_settings_are_refused(synth, over, words):
    config = Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml"
    with pytest.raises(ConfigError) as err:
        load_train_config(config, [f"data.root={synth}", *over])
    assert words in str(err.value) and "\n" not in str(err.value)


def test_a_missing_or_empty_background_folder_is_refused_naming_it(synth, tmp_path):
    config = Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml"
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no images here")
    for folder, words in ((tmp_path / "nowhere", "background folder not found"),
                          (tmp_path / "empty", "no .jpg/.png images")):
        with pytest.raises(ConfigError) as err:
            load_train_config(config, [f"data.root={synth}", "data.context_swap.prob=0.5",
                                       f"data.context_swap.folder={folder}"])
        msg = str(err.value)
        assert "'data.context_swap.folder'" in msg and str(folder) in msg and words in msg and "\n" not in msg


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
