"""The detector's own 3D hand (MediaPipe's world landmarks) as keypoint-fusion tokens: aligned to the
triangulation hint in the hand frame, and absent views changing nothing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_keypoint_tokens import J, _hand, _project, _rig, _tiny

from handmvnet.detectors import HandDetection, stack_joints_3d
from handmvnet.network.keypoint_fusion import KeypointFusionNet, feature_dim, keypoint_features


def _rot(axis, deg):
    a = np.radians(deg)
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * kx + (1 - np.cos(a)) * kx @ kx


def _scene(rng, v=4):
    K, cfr = _rig(rng, v)
    x = _hand(rng)
    uv = np.stack([_project(x, c, k) for c, k in zip(cfr, K)])[None]
    cam = np.stack([x @ c[:3, :3].T + c[:3, 3] for c in cfr])  # (V, J, 3) each camera's frame
    return K, cfr, x, uv, cam


def _features(uv, K, cfr, world, extrinsics=True):
    return keypoint_features(
        torch.from_numpy(uv), torch.ones(1, uv.shape[1], J), torch.from_numpy(K)[None], None,
        torch.from_numpy(cfr)[None] if extrinsics else None, hint="ransac" if extrinsics else "none",
        use_world=True, joints_3d=None if world is None else torch.from_numpy(world)[None])


def test_world_is_aligned_to_the_hint_whatever_its_pose_scale_and_origin(rng):
    K, cfr, x, uv, cam = _scene(rng)
    # each view's detector hand: the true shape, but turned by up to 40 degrees, 0.8-1.2 times the size
    # and centred anywhere; the similarity fit to the (exact) hint undoes all three
    world = np.stack([
        (c - c.mean(0)) @ _rot(rng.normal(size=3), 10 * (i + 1)).T * (0.8 + 0.1 * i) + rng.normal(0, 1, 3)
        for i, c in enumerate(cam)
    ])
    f = _features(uv, K, cfr, world)
    cfg = _tiny(use_world=True)
    assert f.features.shape[-1] == feature_dim(cfg) == feature_dim(_tiny()) + 4
    w = f.features[0, :, :, -4:-1].double()  # (V, J, 3) hand frame
    assert f.features[0, :, :, -1].abs().max() == 0  # no missing flag
    for v in range(4):  # each equals the hint (the true joints relative to their mean, hand frame)
        assert w[v].numpy() == pytest.approx(f.base[0].double().numpy(), abs=1e-4)
    back = w[0] @ f.rotation[0].double().T
    assert back.numpy() == pytest.approx(x - x.mean(0), abs=1e-4)
    # the global summary: the mean aligned hand and "some view has one"
    assert f.world.shape == (1, 3 * J + 1)
    assert f.world[0, :-1].reshape(J, 3).numpy() == pytest.approx(f.base[0].numpy(), abs=1e-4)
    assert float(f.world[0, -1]) == 1.0


def test_a_wrong_shape_stays_wrong_after_the_fit(rng):
    K, cfr, x, uv, cam = _scene(rng)
    world = cam.copy()
    world[1, 8] += np.array([0.0, 0.03, 0.0])  # view 1 bends the index tip by 3 cm
    w = _features(uv, K, cfr, world).features[0, :, :, -4:-1].double()
    err = (w[1] - w[0]).norm(dim=-1)
    assert float(err[8]) > 0.02 and float(err.median()) < 0.005


def test_views_without_a_world_hand_are_flagged_and_change_nothing(rng):
    K, cfr, x, uv, cam = _scene(rng)
    world = cam + rng.normal(0, 0.005, cam.shape)
    world[2] = np.nan  # view 2: a detection without a 3D hand
    f = _features(uv, K, cfr, world)
    assert f.features[0, 2, :, -4:].numpy() == pytest.approx(np.r_[0, 0, 0, 1.0][None].repeat(J, 0))
    assert f.features[0, [0, 1, 3], :, -1].abs().max() == 0
    # no 3D hand anywhere: zeros, flags, and the summary says so
    g = _features(uv, K, cfr, None)
    assert g.features[0, :, :, -1].min() == 1 and g.features[0, :, :, -4:-1].abs().max() == 0
    assert float(g.world[0, -1]) == 0.0 and g.world.abs().max() == 0
    # a view without a detection: its 3D hand is not used, in the tokens or the network
    torch.manual_seed(0)
    net = KeypointFusionNet(_tiny(use_world=True, global_hidden=16)).eval()
    torch.nn.init.normal_(net.decoder.convs[-1].weight, std=0.05)
    torch.nn.init.normal_(net.global_branch[-1].weight, std=0.05)
    pts = torch.from_numpy(uv).float() + torch.randn(1, 4, J, 2)
    conf = torch.ones(1, 4, J)
    conf[:, 3] = 0
    Kt, ct = torch.from_numpy(K)[None].float(), torch.from_numpy(cfr)[None].float()
    wt = torch.from_numpy(world)[None].float()

    def run(w):
        with torch.no_grad():
            return net(pts, conf, Kt, None, ct, w).joints[0]

    a = run(wt)
    moved = wt.clone()
    moved[:, 3] += 0.05 * torch.randn(J, 3)
    assert torch.allclose(run(moved), a, atol=1e-6)
    other = wt.clone()
    other[:, 1, 8] += 0.03  # a seen view's 3D hand does matter
    assert (run(other) - a).abs().max() > 1e-5


def test_without_extrinsics_the_world_hand_stays_in_the_cameras_axes(rng):
    K, cfr, x, uv, cam = _scene(rng)
    f = _features(uv, K, cfr, cam, extrinsics=False)
    w = f.features[0, :, :, -4:-1].double().numpy()
    for v in range(4):
        assert w[v] == pytest.approx(cam[v] - cam[v].mean(0), abs=1e-5)
    assert f.world is None


def test_stack_joints_3d_from_detections():
    pts = np.zeros((J, 2))
    world = np.arange(J * 3, dtype=float).reshape(J, 3) / 100
    with_3d = HandDetection(pts, np.ones(J), "right", 0.9, 0.9, np.zeros(4), world)
    without = HandDetection(pts, np.ones(J), "right", 0.9, 0.9, np.zeros(4))
    out = stack_joints_3d([with_3d, None, without])
    assert out.shape == (3, J, 3)
    assert out[0] == pytest.approx(world) and np.isnan(out[1:]).all()
    with pytest.raises(ValueError, match="joints_3d"):
        HandDetection(pts, np.ones(J), "right", 0.9, 0.9, np.zeros(4), np.zeros((J, 2)))
