"""The realistic style's camera: every image is blurred by the camera's point spread, and the sensor
noise is log-uniform in its range; the classic style's sensor effects stay as they were."""

import numpy as np

from handmvnet.synth import scene as S

GAIN = np.ones(3)


def line_image(level: int = 100) -> np.ndarray:
    """A grey 64×64 image with a one-pixel white column at x = 32."""
    img = np.full((64, 64, 3), level, np.uint8)
    img[:, 32] = 255
    return img


def spread(img: np.ndarray) -> tuple[float, float]:
    """(brightness of the line's neighbours above the ground, the line's own loss), row means, grey
    levels: row means average the noise away (σ ≤ 8 per pixel → ≤ 1 over 64 rows)."""
    cols = img.astype(np.float64).mean((0, 2))
    ground = cols[5:20].mean()
    return (cols[31] + cols[33]) / 2 - ground, 255.0 - cols[32]


def test_every_realistic_view_is_blurred_by_the_camera():
    for seed in range(40):
        side, loss = spread(S.apply_camera(np.random.default_rng(seed), line_image(), GAIN))
        # the narrowest point spread, σ 0.5 px, moves ~11 % of the line's 155 levels to each neighbour
        assert side > 8.0 and loss > 30.0, (seed, side, loss)


def test_the_classic_sensor_leaves_half_of_the_views_sharp():
    sharp = [spread(S.apply_sensor(np.random.default_rng(seed), line_image(), GAIN))[0] < 3.0
             for seed in range(40)]
    assert 10 <= sum(sharp) <= 32  # no blur in 50 % of the views: the test above can tell them apart


def test_realistic_sensor_noise_is_log_uniform_in_its_range():
    # level 136 + 64 = 200: the noise's σ is the drawn sigma; measured away from the blurred line
    sigmas = []
    for seed in range(300):
        out = S.apply_camera(np.random.default_rng(seed), np.full((96, 96, 3), 136, np.uint8), GAIN)
        sigmas.append(float(out.astype(np.float64).std()))
    sigmas = np.array(sigmas)
    lo, hi = S.NOISE_SIGMA
    assert sigmas.max() < hi * 1.1 and np.percentile(sigmas, 90) > hi / 3
    # log-uniform on [0.5, 8]: median 2 (σ ≤ 0.5 adds nothing; rounding to integers adds a little)
    assert 1.6 < np.median(sigmas) < 2.6
    assert (sigmas < 1.0).mean() > 0.15  # a quarter of the draws fall below 1: lit captures


def test_a_camera_with_fixed_optics_keeps_its_focus():
    """The frames of a sequence pass each camera's (point spread, noise) to apply_camera: its focus
    then stays put from frame to frame, where drawing it per view changes it."""
    fixed, drawn = [], []
    for seed in range(40):
        if 0.35 <= np.random.default_rng(seed).random() < 0.5:
            continue  # apply_camera's first draw chose a motion blur for this view
        fixed.append(spread(S.apply_camera(np.random.default_rng(seed), line_image(), GAIN, (1.2, 0.3))))
        drawn.append(spread(S.apply_camera(np.random.default_rng(seed), line_image(), GAIN)))
    fixed, drawn = np.array(fixed), np.array(drawn)
    assert len(fixed) >= 25
    np.testing.assert_allclose(fixed, np.broadcast_to(fixed[0], fixed.shape), atol=0.01)  # σ 0.3: no noise
    assert np.ptp(drawn[:, 1]) > 20.0  # per-view draws: σ 0.5–1.6 px


def test_sample_optics_draws_from_the_camera_ranges():
    draws = np.array([S.sample_optics(np.random.default_rng(seed)) for seed in range(400)])
    lo, hi = S.CAMERA_PSF[0], S.DEFOCUS[1]
    assert (draws[:, 0] >= lo).all() and (draws[:, 0] <= hi).all()
    assert 0.25 < (draws[:, 0] > S.CAMERA_PSF[1]).mean() < 0.45  # out of focus in about 35 %
    assert (draws[:, 1] >= S.NOISE_SIGMA[0]).all() and (draws[:, 1] <= S.NOISE_SIGMA[1]).all()
    assert 1.5 < np.median(draws[:, 1]) < 2.6
