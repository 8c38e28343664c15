"""Training the keypoint fusion on generated data, its checkpoints, and fusing detections with it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from _kpfix import perfect_detector
from handmvnet.keypoints.generator import GeneratorConfig, KeypointBatchGenerator
from handmvnet.network.config import DecoderConfig, FusionConfig
from handmvnet.network.keypoint_fusion import KeypointFusionConfig, KeypointFusionNet

PERFECT = perfect_detector()


def _cfg(**kw):
    base = dict(
        width=32,
        embed_hidden=32,
        num_views=4,
        fusion=FusionConfig(layers=3, heads=2, head_dim=16, ff_dim=64, dropout=0.0),
        decoder=DecoderConfig(hidden=[64]),
    )
    base.update(kw)
    return KeypointFusionConfig(**base)


def _mpjpe_mm(net, batch):
    with torch.no_grad():
        out = net(
            batch["joints_2d"], batch["confidence"], batch["intrinsics"], batch["dist"], batch["cam_from_ref"]
        )
    ok = batch["valid"]
    return float((out.joints[ok] - batch["joints_rel"][ok]).norm(dim=-1).mean() * 1000)


def _train(net, gen, steps, lr=3e-3, batch=32, views=4):
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.0)
    for _ in range(steps):
        b = gen.batch(batch, views)
        out = net(b["joints_2d"], b["confidence"], b["intrinsics"], b["dist"], b["cam_from_ref"])
        ok = b["valid"]
        loss = (out.joints[ok] - b["joints_rel"][ok]).abs().mean() * 1000
        opt.zero_grad()
        loss.backward()
        opt.step()


@pytest.fixture
def one_thread():
    """Small kernels: one thread is several times faster than two on a busy CPU."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_noise_free_projections_are_reproduced(one_thread):
    """Trained 50 steps on noise-free projections of 4 cameras, the shipped architecture (triangulation
    hint + learned correction in the hand frame) reproduces held-out 3D joints to MPJPE_rel < 0.5 mm
    (measured 0.04 mm: the hint is exact there, and training must not spoil it)."""
    torch.manual_seed(0)
    cfg = GeneratorConfig(error_model=None, pose_pool=64, rig_pool=8, refresh=0, zoom=[0.8, 1.0])
    gen = KeypointBatchGenerator(cfg, seed=0, error_model=PERFECT)
    test = KeypointBatchGenerator(cfg, seed=99, error_model=PERFECT).batch(64, 4)
    net = KeypointFusionNet(_cfg())
    _train(net, gen, 50, batch=16)
    assert _mpjpe_mm(net.eval(), test) < 0.5


def test_training_on_generated_detections_lowers_the_error(one_thread):
    """A model without the hint, from random weights: 150 steps on noisy generated detections bring the
    held-out MPJPE_rel below half its value at initialisation and below the error of putting every
    joint at the wrist (measured: 277 → 91 mm, wrist-only 105 mm)."""
    torch.manual_seed(0)
    cfg = GeneratorConfig(error_model="mediapipe_errors", pose_pool=128, rig_pool=8, refresh=0)
    gen = KeypointBatchGenerator(cfg, seed=0)
    test = KeypointBatchGenerator(cfg, seed=99).batch(128, 4)
    at_wrist = float(test["joints_rel"][test["valid"]].norm(dim=-1).mean() * 1000)
    net = KeypointFusionNet(_cfg(hint="none", residual=False, hand_context=False))
    before = _mpjpe_mm(net.eval(), test)
    _train(net.train(), gen, 150, batch=16)
    after = _mpjpe_mm(net.eval(), test)
    assert after < 0.5 * before and after < 0.95 * at_wrist, (before, after, at_wrist)


def test_train_command_checkpoints_load_and_fuse(tmp_path, one_thread):
    from handmvnet.cli import main
    from handmvnet.keypoints.fuse import fuse_keypoints, load_keypoint_fusion
    from handmvnet.network.checkpoint import load_model, save_checkpoint

    cfg = str(__import__("handmvnet").__path__[0]) + "/configs/keypoint_fusion.yaml"
    rc = main(
        [
            "train",
            "--config",
            cfg,
            "--out",
            str(tmp_path / "runs"),
            "--set",
            "trainer.max_time=null",
            "trainer.max_steps=6",
            "steps_per_epoch=3",
            "val_batches=1",
            "val_batch_size=8",
            "val_views=[2]",
            "batch_size=8",
            "num_workers=0",
            "generator.pose_pool=32",
            "generator.rig_pool=4",
            "logging.progress_bar=false",
            "logging.csv=false",
            "model_overrides.width=16",
            "model_overrides.embed_hidden=16",
        ]
    )
    assert rc == 0
    run = next((tmp_path / "runs").iterdir())
    assert (run / "config.yaml").read_text().startswith("task: keypoint_fusion")
    # the shipped schedule is on fractions of the budget (here max_steps 6): stages at 40 % and 60 %
    log = (run / "train.log").read_text()
    for stage, step in (("stage 2/3", 3), ("stage 3/3", 4)):  # the first steps with step / 6 >= 0.4, 0.6
        assert f"lr schedule: {stage} at step {step} " in log, (stage, log)
    for name in ("last.ckpt", "last.pt", "best.ckpt"):
        model = load_model(run / "checkpoints" / name)
        assert isinstance(model, KeypointFusionNet) and model.config.width == 16
    model = load_keypoint_fusion(run / "checkpoints" / "last.pt")
    # round trip through save_checkpoint: the same outputs
    save_checkpoint(tmp_path / "copy.pt", model)
    again = load_model(tmp_path / "copy.pt")
    gen = KeypointBatchGenerator(GeneratorConfig(pose_pool=16, rig_pool=2), seed=3)
    b = gen.batch(4, 3)
    args = (b["joints_2d"], b["confidence"], b["intrinsics"], b["dist"], b["cam_from_ref"])
    with torch.no_grad():
        assert torch.allclose(model(*args).joints, again(*args).joints, atol=1e-6, equal_nan=True)
    # resume continues the run in the same folder
    rc = main(["train", "--resume", str(run), "--set", "trainer.max_steps=8", "num_workers=0"])
    assert (
        rc == 0 and not (tmp_path / "runs" / "x").exists() and len(list((tmp_path / "runs").iterdir())) == 1
    )

    # fuse_keypoints: world-frame cameras, one frame without a batch dimension
    world_from_ref = np.eye(4)
    world_from_ref[:3, 3] = [0.1, -0.2, 0.3]
    cfw = b["cam_from_ref"][0].double().numpy() @ np.linalg.inv(world_from_ref)
    f = fuse_keypoints(
        model,
        b["joints_2d"][0].numpy(),
        b["confidence"][0].numpy(),
        b["intrinsics"][0].numpy(),
        b["dist"][0].numpy(),
        cfw,
    )
    assert f.joints_rel.shape == (1, 21, 3) and f.joints.shape == (1, 21, 3)
    with torch.no_grad():
        direct = model(*(a[:1] for a in args)).joints
    assert torch.allclose(f.joints_rel, direct, atol=1e-5, equal_nan=True)


def test_fuse_places_the_hand_at_the_triangulated_wrist():
    from handmvnet.keypoints.fuse import fuse_keypoints

    torch.manual_seed(0)
    net = KeypointFusionNet(_cfg()).eval()
    gen = KeypointBatchGenerator(
        GeneratorConfig(error_model=None, pose_pool=16, rig_pool=4), seed=0, error_model=PERFECT
    )
    b = gen.batch(6, 4)
    conf = b["confidence"].clone()
    conf[5] = 0  # nothing detected: not covered
    conf[4, 1:] = 0  # one view only: a relative hand, no absolute one
    f = fuse_keypoints(net, b["joints_2d"], conf, b["intrinsics"], b["dist"], b["cam_from_ref"])
    assert f.covered.tolist() == [True, True, True, True, True, False]
    assert torch.isnan(f.joints_rel[5]).all() and torch.isfinite(f.joints_rel[:5]).all()
    wrist = b["joints_ref"][:4, 0]
    assert torch.allclose(f.root[:4], wrist, atol=1e-4)
    assert torch.allclose(f.joints[:4] - f.root[:4, None], f.joints_rel[:4], atol=1e-5)
    assert torch.isnan(f.root[4]).all() and torch.isnan(f.joints[5]).all()
    # the hint is exact on noise-free input and the untrained correction is zero: the joints themselves
    assert torch.allclose(f.joints[:4], b["joints_ref"][:4], atol=1e-3)
    # the model hands back its hint's triangulated joints, which placed the hand (none for one view)
    with torch.no_grad():
        points = net(b["joints_2d"], conf, b["intrinsics"], b["dist"], b["cam_from_ref"]).points
    assert torch.allclose(points[:4].float(), b["joints_ref"][:4], atol=1e-3)
    assert torch.isnan(points[4:]).all()


def test_root_from_joints_is_not_led_by_one_joint():
    """The hand placed on all its triangulated joints: a wrist 3 cm off, or one joint 10 cm off, moves
    it by a few millimetres; triangulated joints with noise of 2 mm leave it within 2 mm."""
    from handmvnet.predictor import root_from_joints

    gen = KeypointBatchGenerator(GeneratorConfig(error_model=None, pose_pool=16, rig_pool=4), seed=1,
                                 error_model=PERFECT)
    b = gen.batch(8, 2)
    gt = b["joints_ref"].double()  # (B, J, 3) absolute, view 0's frame
    rel = gt - gt[:, :1]
    g = torch.Generator().manual_seed(0)
    tri = gt + 0.002 * torch.randn(gt.shape, generator=g, dtype=torch.float64)
    assert (root_from_joints(rel, tri) - gt[:, 0]).norm(dim=-1).max() < 0.002
    tri[:4, 0] += torch.tensor([0.03, 0.0, 0.0], dtype=torch.float64)  # wrist 3 cm off
    tri[4:, 8] += torch.tensor([0.0, 0.1, 0.0], dtype=torch.float64)  # a fingertip 10 cm off
    tri[2, 5:9] = float("nan")  # joints without a point
    err = (root_from_joints(rel, tri) - gt[:, 0]).norm(dim=-1)
    assert err.max() < 0.003, err
    tri[7] = float("nan")
    assert torch.isnan(root_from_joints(rel, tri)[7]).all()
    assert torch.isfinite(root_from_joints(rel, tri)[:7]).all()


def test_fuse_input_errors():
    from handmvnet.errors import InputError
    from handmvnet.keypoints.fuse import fuse_keypoints

    net = KeypointFusionNet(_cfg())
    pts, conf = np.zeros((2, 21, 2)), np.ones((2, 21))
    with pytest.raises(InputError, match="intrinsics"):
        fuse_keypoints(net, pts, conf)
    with pytest.raises(InputError, match="extrinsics"):
        fuse_keypoints(net, pts, conf, np.tile(np.eye(3), (2, 1, 1)))
    with pytest.raises(InputError, match="confidence"):
        fuse_keypoints(
            net, pts, np.ones((3, 21)), np.tile(np.eye(3), (2, 1, 1)), None, np.tile(np.eye(4), (2, 1, 1))
        )
    wo = KeypointFusionNet(_cfg(use_camera=False, use_extrinsics=False, hint="none", residual=False))
    out = fuse_keypoints(wo, np.full((2, 21, 2), np.nan), np.zeros((2, 21)))
    assert out.covered.tolist() == [False] and out.root is None
