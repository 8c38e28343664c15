"""The realistic pose prior: within the anatomical ranges, coupled, every gesture of the taxonomy drawn,
thumb contacts where the gesture needs them, and palms turned towards the cameras more often than not."""

import numpy as np
import pytest
import torch

from handmvnet.handmodel import load_hand_model
from handmvnet.synth import poses as P
from handmvnet.synth.prior import (
    GESTURE_WEIGHTS,
    GESTURES,
    MCP_MAX,
    PIP_MAX,
    PosePrior,
    camera_facing_rotation,
)


@pytest.fixture(scope="module")
def prior():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batches of ~100 small poses: threads only add overhead
    model = load_hand_model("open")
    yield PosePrior(model, P.anatomical_axes(model.rest_joints.double().numpy(), "right"))
    torch.set_num_threads(threads)


def draws(prior, n, seed=0, gesture=None):
    rng = np.random.default_rng(seed)
    return [prior.sample(rng, np.ones(20), gesture) for _ in range(n)]


def test_angles_within_the_per_finger_ranges_and_coupled(prior):
    out = draws(prior, 300)
    angles = np.stack([a for a, _ in out])
    for f, joints in P.FINGER16.items():
        for level, k in enumerate(joints):
            lim = P.LIMITS[P.level_name(f, level)]
            for c in range(3):
                assert angles[:, k - 1, c].min() >= lim[c][0] - 1e-9
                assert angles[:, k - 1, c].max() <= lim[c][1] + 1e-9
        if f != "thumb":
            assert angles[:, joints[0] - 1, 0].max() <= MCP_MAX[f] + 1e-9
            assert angles[:, joints[1] - 1, 0].max() <= PIP_MAX[f] + 1e-9
            pip, dip = angles[:, joints[1] - 1, 0], angles[:, joints[2] - 1, 0]
            free = dip < P.LIMITS["dip"][0][1] - 1e-6  # not clipped at the DIP limit
            np.testing.assert_allclose(dip[free], 0.67 * pip[free], atol=0.2)  # DIP ≈ ⅔ PIP
    names = [g for _, g in out]
    counts = np.array([names.count(g) for g in GESTURES]) / len(names)
    assert set(names) == set(GESTURES)  # the whole taxonomy is used
    np.testing.assert_allclose(counts, GESTURE_WEIGHTS, atol=0.06)


@pytest.mark.parametrize("gesture,target", [("pinch", lambda j: j[8]), ("ok", lambda j: j[8]),
                                            ("tripod", lambda j: 0.5 * (j[8] + j[12]))])
def test_contact_gestures_bring_the_thumb_tip_to_the_target(prior, gesture, target):
    out = draws(prior, 20, seed=3, gesture=gesture)
    joints = prior._joints(np.stack([a for a, _ in out]), np.ones(20))
    dist = np.array([np.linalg.norm(j[4] - target(j)) for j in joints])
    # tip joints sit at the ends of the pads: touching pads leave them about a centimetre apart
    assert np.median(dist) < 0.012 and np.mean(dist < 0.025) >= 0.8
    free = prior._joints(np.stack([a for a, _ in draws(prior, 20, seed=3, gesture="open")]), np.ones(20))
    assert np.median([np.linalg.norm(j[4] - target(j)) for j in free]) > 0.04  # an open hand does not


def test_spread_spreads_and_fist_closes(prior):
    def tip_gap(gesture):  # index tip to little tip
        j = prior._joints(np.stack([a for a, _ in draws(prior, 10, 4, gesture)]), np.ones(20))
        return np.linalg.norm(j[:, 8] - j[:, 20], axis=1).mean()

    def tip_to_wrist(gesture):
        j = prior._joints(np.stack([a for a, _ in draws(prior, 10, 4, gesture)]), np.ones(20))
        return np.linalg.norm(j[:, [8, 12, 16, 20]] - j[:, None, 0], axis=-1).mean()

    assert tip_gap("spread") > tip_gap("open") + 0.01
    assert tip_to_wrist("fist") < tip_to_wrist("open") - 0.05


def test_camera_facing_orientation(prior):
    rng = np.random.default_rng(5)
    towards = np.array([0.3, -0.5, 0.8])
    towards /= np.linalg.norm(towards)
    rots = [camera_facing_rotation(rng, prior.axes, towards) for _ in range(400)]
    palm = np.array([r @ prior.axes["palm_normal"] for r in rots]) @ towards
    distal = np.array([r @ prior.axes["distal"] for r in rots])
    for r in rots[:20]:
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)
    assert 0.62 < np.mean(palm > 0) < 0.78  # palms towards the cameras 70 % of the time, backs 30 %
    assert np.abs(palm).min() >= np.cos(np.deg2rad(80.0)) - 1e-9  # never edge-on beyond 80°
    # concentrated near facing (half-normal σ 45°: median angle about 30°), but not within 25° mostly
    assert np.cos(np.deg2rad(35.0)) < np.median(np.abs(palm)) < np.cos(np.deg2rad(25.0))
    down = np.mean(distal[:, 2] < -0.2)
    assert 0.06 < down < 0.3  # fingers point down in some hands (reaching down), not in most
    assert np.mean(distal @ towards > 0.7) < 0.03  # and hardly ever straight at the cameras


def test_fingers_point_down_only_in_hands_reaching_down(prior):
    towards = np.array([0.3, -0.5, 0.8])
    towards /= np.linalg.norm(towards)

    def down_share(probability):
        rng = np.random.default_rng(6)
        rots = [camera_facing_rotation(rng, prior.axes, towards, down_probability=probability)
                for _ in range(300)]
        return np.mean([(r @ prior.axes["distal"])[2] < -0.2 for r in rots])

    assert down_share(0.0) < 0.03  # without reaching, the fingers keep above -0.2 of the up
    assert down_share(1.0) > down_share(0.0) + 0.2
