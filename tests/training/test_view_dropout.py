"""View dropout: never below the minimum, the reference always kept, cameras / boxes / labels / heatmaps
aligned with the kept views (also with a random reference view), a masked view changes nothing of the
model's output or losses when it is also absent from the input, a dropped view is hidden from the fusion
but still supervised, dropout stops at ``until_frac`` of a mocked clock, and a resumed run with dropout
is exact."""

from __future__ import annotations

from pathlib import Path

import lightning.pytorch as pl
import numpy as np
import pytest
import torch

from _resumefix import run_whole_and_resumed
from _synthfix import make_synth
from handmvnet.codec import InputSpec, crop_image, normalize_crops
from handmvnet.training.config import DataConfig, ViewDropout
from handmvnet.training.datamodule import SeededSplit, build_split, build_transform
from handmvnet.training.views import draw_views

SPEC = InputSpec(64, 16)
PER_VIEW = ("images", "boxes", "intrinsics", "dist", "cam_from_ref", "joints_2d_crop", "joints_vis",
            "heatmaps", "view_mask")


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    # 4 views of random cameras: every view has its own intrinsics, so a view can be recognised by them
    return make_synth(tmp_path_factory.mktemp("vd") / "ds", samples=10, views=4, seed=2)


@pytest.mark.parametrize("v, min_views", [(2, 2), (3, 2), (4, 2), (4, 3), (8, 2), (8, 5)])
def test_draws_never_go_below_min_views_and_keep_the_reference(v, min_views):
    sizes, refs = set(), set()
    for seed in range(600):
        rng = np.random.default_rng(seed)
        order, keep = draw_views(v, ViewDropout(True, min_views, prob=0.7, random_reference=True), rng)
        assert sorted(order) == list(range(v)) and len(keep) == v
        assert keep[0] and sum(keep) >= min(min_views, v)
        assert order[1:] == [i for i in range(v) if i != order[0]]  # the others stay in rig order
        sizes.add(sum(keep))
        refs.add(order[0])
    assert sizes == set(range(min_views, v + 1)) if v > min_views else sizes == {v}
    assert refs == set(range(v))  # every view serves as the reference


def test_prob_zero_and_one_and_fixed_reference():
    for seed in range(200):
        order, keep = draw_views(4, ViewDropout(True, 2, prob=0.0), np.random.default_rng(seed))
        assert order == [0, 1, 2, 3] and keep == [True] * 4
        order, keep = draw_views(4, ViewDropout(True, 2, prob=1.0), np.random.default_rng(seed))
        assert order == [0, 1, 2, 3] and keep[0] and 2 <= sum(keep) <= 3  # prob 1: always a view fewer


def _match_view(k: np.ndarray, raw_k: np.ndarray) -> int:
    """The raw view whose intrinsics are ``k`` (random cameras differ in focal length and centre)."""
    d = np.abs(raw_k - k[None]).reshape(len(raw_k), -1).max(-1)
    assert np.sort(d)[0] < 1e-3 < np.sort(d)[1], d
    return int(np.argmin(d))


def _project_to_crop(joints_ref, cam_from_ref, k, dist, box, size):
    """3D labels → crop px by the geometry owners (camera projection with distortion, crop rule)."""
    from handmvnet.geometry.crops import crop_from_img
    from handmvnet.geometry.projection import project_points, transform_points

    t = [torch.as_tensor(np.asarray(a, np.float64)) for a in (joints_ref, cam_from_ref, k, dist, box)]
    uv = project_points(transform_points(t[1], t[0]), t[2], t[3])
    return crop_from_img(uv, t[4], size).numpy()


def test_kept_views_stay_aligned_with_a_random_reference(synth):
    cfg = DataConfig(root=synth, augment=False,
                     view_dropout=ViewDropout(True, min_views=2, prob=0.8, random_reference=True))
    raw_ds = build_split(cfg, "train")
    split = SeededSplit(raw_ds, build_transform(cfg, True, SPEC), seed=7)
    refs, sizes = set(), set()
    for index in range(len(raw_ds)):
        raw = raw_ds.get_raw(index)
        for epoch in range(3):
            s = split[(index, epoch)]
            assert bool(s["view_mask"].all())  # supervise_dropped: every view keeps its labels
            mask = s["fusion_mask"].numpy()
            assert mask[0] and mask.sum() >= 2 and s["images"].shape[0] == 4  # masked, not removed
            src = [_match_view(s["intrinsics"][i].numpy(), np.asarray(raw["intrinsics"])) for i in range(4)]
            assert sorted(src) == [0, 1, 2, 3]
            refs.add(src[0])
            sizes.add(int(mask.sum()))
            # the 3D labels are in the chosen reference camera's frame
            ref_from_raw = np.asarray(raw["cam_from_ref"], np.float64)[src[0]]
            expect = raw["joints_ref"] @ ref_from_raw[:3, :3].T + ref_from_raw[:3, 3]
            np.testing.assert_allclose(s["joints_ref"].numpy(), expect, atol=1e-5)
            np.testing.assert_allclose(s["cam_from_ref"][0].numpy(), np.eye(4), atol=1e-6)
            np.testing.assert_allclose(s["dist"].numpy(), np.asarray(raw["dist"])[src], atol=0)
            for i in range(4):
                box = s["boxes"][i].numpy().astype(np.float64)
                # camera, box and 2D labels: the 3D labels project onto the 2D labels of that view
                uv = _project_to_crop(s["joints_ref"], s["cam_from_ref"][i], s["intrinsics"][i], s["dist"][i],
                                      box, 64)
                np.testing.assert_allclose(uv, s["joints_2d_crop"][i].numpy(), atol=2e-3)
                # the image is raw view src[i]'s crop of that box
                crop = normalize_crops(crop_image(raw["images"][src[i]], box, 64)[None])[0]
                np.testing.assert_allclose(s["images"][i].numpy(), crop, atol=1e-5)
                # the heatmap peaks at the 2D label (heatmap cell k's centre is crop px (k + 0.5)·4 - 0.5)
                vis = s["joints_vis"][i].numpy() > 0
                hm = s["heatmaps"][i].numpy().reshape(21, -1)
                cell = np.stack([hm.argmax(-1) % 16, hm.argmax(-1) // 16], -1)
                centre = (cell + 0.5) * 4 - 0.5
                assert np.abs(centre - s["joints_2d_crop"][i].numpy())[vis].max() <= 2.0 + 1e-4
    assert refs == {0, 1, 2, 3} and sizes == {2, 3, 4}


def test_dropout_leaves_the_augmentation_of_the_kept_views_unchanged(synth):
    on = DataConfig(root=synth, augment=True, view_dropout=ViewDropout(True, 2, prob=1.0))
    off = DataConfig(root=synth, augment=True)
    raw = build_split(on, "train")
    a = SeededSplit(raw, build_transform(on, True, SPEC), seed=3)[(2, 1)]
    b = SeededSplit(raw, build_transform(off, True, SPEC), seed=3)[(2, 1)]
    assert 2 <= int(a["fusion_mask"].sum()) <= 3 and bool(b["view_mask"].all()) and "fusion_mask" not in b
    torch.testing.assert_close(a["images"], b["images"], rtol=0, atol=0)  # the same draws, bit for bit


# ------------------------------------------------------------------------------------------------
# a masked view is an absent view


def _one(batch: dict, b: int, views: list[int] | None = None) -> dict:
    """Sample ``b`` of a collated batch as a batch of one, restricted to ``views``."""
    out = {k: (v[b:b + 1] if torch.is_tensor(v) else v) for k, v in batch.items()}
    if views is not None:
        for k in PER_VIEW:
            out[k] = out[k][:, views]
    return out


def test_a_masked_view_changes_nothing_when_absent_from_the_input(synth):
    from handmvnet.data.transforms import collate_multiview
    from handmvnet.training.config import LossConfig, TrainConfig
    from handmvnet.training.losses import compute_losses
    from handmvnet.training.module import HandMvNetModule
    from handmvnet.training.run import resolve_model_config

    mc = resolve_model_config("cpu_tiny", {"root": {"branch": True}})
    torch.manual_seed(0)
    module = HandMvNetModule(mc, TrainConfig(loss=LossConfig(reprojection=True))).eval()
    # supervise_dropped off: view_mask is the dropout's mask, views that are really missing
    cfg = DataConfig(root=synth, augment=False,
                     view_dropout=ViewDropout(True, 2, prob=1.0, supervise_dropped=False))
    split = SeededSplit(build_split(cfg, "train"), build_transform(cfg, True, module.model.input_spec), 1)
    batch = collate_multiview([split[(i, 0)] for i in range(5)])
    assert not bool(batch["view_mask"].all())
    assert torch.equal(batch["fusion_mask"], batch["view_mask"])
    noisy = dict(batch, images=batch["images"].clone())
    noisy["images"][~batch["view_mask"]] = torch.randn_like(noisy["images"][~batch["view_mask"]]) * 3
    with torch.no_grad():
        masked, masked_noisy = module(batch), module(noisy)
        for b in range(5):
            keep = torch.nonzero(batch["view_mask"][b])[:, 0].tolist()
            sub_batch = _one(batch, b, keep)
            sub = module(sub_batch)
            torch.testing.assert_close(masked.joints[b:b + 1], sub.joints, rtol=0, atol=1e-5)
            torch.testing.assert_close(masked.root[b:b + 1], sub.root, rtol=0, atol=1e-5)
            torch.testing.assert_close(masked.joints_2d[b:b + 1, keep], sub.joints_2d, rtol=0, atol=1e-4)
            # nor in the losses: every term is a mean over the kept views alone
            one = module(_one(batch, b))
            la = compute_losses(one, _one(batch, b), module.loss_cfg)
            lb = compute_losses(sub, sub_batch, module.loss_cfg)
            for k in la:
                torch.testing.assert_close(la[k], lb[k], rtol=1e-5, atol=1e-5, msg=k)
        # whatever the masked views show (here noise), the 3D output stays
        torch.testing.assert_close(masked.joints, masked_noisy.joints, rtol=0, atol=1e-5)
        full = module(dict(batch, view_mask=torch.ones_like(batch["view_mask"])))
    assert (full.joints - masked.joints).abs().max() > 1e-4  # the mask does something


# ------------------------------------------------------------------------------------------------
# exact resume with view dropout (2 workers, a random reference)


def test_resume_mid_epoch_with_view_dropout_is_exact(synth, tmp_path):
    a, b, stopped = run_whole_and_resumed(synth, tmp_path, extra=(
        "data.num_workers=2", "data.val_split=null", "data.view_dropout.enabled=true",
        "data.view_dropout.prob=0.75", "data.view_dropout.random_reference=true"))
    # same machine, threads and deterministic kernels: equal to float32 rounding (another subset or
    # reference for one sample moves the weights by far more than 1e-6)
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-6, msg=k)
    w = next(k for k in a if k.startswith("decoder."))
    assert (stopped["state_dict"]["model." + w] - a[w]).abs().max() > 1e-6  # the comparison can fail


# ------------------------------------------------------------------------------------------------
# a dropped view is hidden from the fusion, not from the losses; dropout stops at until_frac


def _dropped_image_grad(synth: Path, supervise: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """(fusion_mask, |d loss / d image| per view) of one training batch with every sample losing a view."""
    from handmvnet.data.transforms import collate_multiview
    from handmvnet.training.config import LossConfig, TrainConfig
    from handmvnet.training.losses import compute_losses
    from handmvnet.training.module import HandMvNetModule
    from handmvnet.training.run import resolve_model_config

    vd = ViewDropout(True, 2, prob=1.0, supervise_dropped=supervise)
    torch.manual_seed(0)
    train_cfg = TrainConfig(data=DataConfig(view_dropout=vd), loss=LossConfig(reprojection=True))
    module = HandMvNetModule(resolve_model_config("cpu_tiny", {}), train_cfg)
    module.eval()  # BatchNorm on running statistics: in training mode its batch statistics join the views
    cfg = DataConfig(root=synth, augment=False, view_dropout=vd)
    split = SeededSplit(build_split(cfg, "train"), build_transform(cfg, True, module.model.input_spec), 1)
    batch = collate_multiview([split[(i, 0)] for i in range(4)])
    batch["images"].requires_grad_(True)
    fusion = module._fusion_mask(batch, "train")
    assert fusion is not None and torch.equal(fusion, batch["fusion_mask"]) and not bool(fusion.all())
    assert module._fusion_mask(batch, "val") is None  # validation sees every view
    out = module(batch, fusion)
    compute_losses(out, batch, module.loss_cfg)["loss"].backward()
    grad = batch["images"].grad.abs().flatten(2).sum(-1)  # (B, V)
    # the fusion saw only the kept views: the 3D equals the network's on those views alone
    with torch.no_grad():
        for b in range(4):
            keep = torch.nonzero(fusion[b])[:, 0].tolist()
            plain = {k: (v.detach() if torch.is_tensor(v) else v) for k, v in batch.items()}
            sub = module(_one(plain, b, keep))
            torch.testing.assert_close(out.joints[b:b + 1].detach(), sub.joints, rtol=0, atol=1e-5)
    return fusion, grad


def test_a_dropped_view_is_hidden_from_the_fusion_but_supervised(synth):
    fusion, grad = _dropped_image_grad(synth, supervise=True)
    assert bool((grad[~fusion] > 0).all())  # its 2D losses train the backbone
    assert bool((grad[fusion] > 0).all())
    fusion, grad = _dropped_image_grad(synth, supervise=False)
    assert float(grad[~fusion].max()) == 0.0  # off: a dropped view takes no part at all
    assert bool((grad[fusion] > 0).all())


class _TickAndRecordMasks(pl.Callback):
    """One mocked second per training batch; records the view mask each training forward gets."""

    def __init__(self):
        self.now, self.masks, self.label_masks = 0.0, [], []

    def __call__(self) -> float:
        return self.now

    def on_fit_start(self, trainer, pl_module):
        def hook(model, args, kwargs):
            if model.training:
                self.masks.append(kwargs["view_mask"].clone())
        pl_module.model.register_forward_pre_hook(hook, with_kwargs=True)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.now += 1.0
        self.label_masks.append(batch["view_mask"].clone())


def test_view_dropout_stops_at_until_frac_of_a_mocked_clock(synth, tmp_path):
    from _synthfix import TINY
    from handmvnet.training.run import fit, prepare_run

    config = Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml"
    over = [*TINY, f"data.root={synth}", "data.limit_train_samples=4", "trainer.max_epochs=1000",
            "trainer.max_time=00:00:00:20", "schedule.milestones_frac=[0.75]", "data.val_split=null",
            "data.batch_size=2", "data.view_dropout.enabled=true", "data.view_dropout.prob=1.0",
            "data.view_dropout.until_frac=0.5"]
    spec = prepare_run(config, over, out=tmp_path)
    spec.run_dir = tmp_path / "run"
    rec = _TickAndRecordMasks()
    fit(spec, extra_callbacks=[rec], clock=rec)
    assert len(rec.masks) == 20
    for n, mask in enumerate(rec.masks, 1):  # training step n runs at n mocked seconds of 20
        assert bool(mask.all()) == (n / 20 >= 0.5), (n, mask)
    assert all(bool(m.all()) for m in rec.label_masks)  # the losses saw every view throughout
    log = (spec.run_dir / "train.log").read_text()
    assert "view dropout: off from step 9 (50% of the budget spent)" in log


@pytest.mark.parametrize("over, words", [
    (["data.view_dropout.min_views=1"], "'data.view_dropout.min_views' must be at least 2"),
    (["data.view_dropout.prob=1.5"], "'data.view_dropout.prob' must be in [0, 1]"),
    (["data.view_dropout.until_frac=0"], "'data.view_dropout.until_frac' must be in (0, 1]"),
    (["data.view_dropout.until_frac=0.5", "trainer.max_time=null"], "set 'trainer.max_time' or"),
])  # fmt: skip
def test_bad_view_dropout_settings_are_refused(synth, over, words):
    from handmvnet.errors import ConfigError
    from handmvnet.training.config import load_train_config

    config = Path(__file__).resolve().parents[2] / "src" / "handmvnet" / "configs" / "test_tiny.yaml"
    with pytest.raises(ConfigError) as e:
        load_train_config(config, [f"data.root={synth}", "data.view_dropout.enabled=true", *over])
    assert words in str(e.value) and "\n" not in str(e.value)
