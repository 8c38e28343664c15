"""Triangulation: exactness, agreement with independent solvers, missing views, RANSAC, refinement."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from _geomfix import cv_project, hand_points, random_rig
from scipy.optimize import least_squares

from handmvnet.geometry import CameraRig
from handmvnet.geometry.triangulation import (
    refine_points,
    reprojection_error,
    triangulate,
    triangulate_cameras,
    triangulate_ransac,
    valid_view_count,
)


def cv_undistort(uv: np.ndarray, cam) -> np.ndarray:
    """Undistorted pixels (N, 2) of distorted pixels (N, 2) by OpenCV (many iterations)."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    return cv2.undistortPointsIter(uv.reshape(-1, 1, 2), cam.K, np.array(cam.dist), None, cam.K, crit)[:, 0]


def numpy_dlt(uv: np.ndarray, proj: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Reference DLT, one point at a time: uv (V, N, 2) undistorted px, proj (V, 3, 4) → (N, 3)."""
    v_count, n = uv.shape[:2]
    w = np.ones((v_count, n)) if w is None else w
    out = np.full((n, 3), np.nan)
    for i in range(n):
        rows = []
        for v in range(v_count):
            if not np.isfinite(uv[v, i]).all() or w[v, i] <= 0:
                continue
            x, y = uv[v, i]
            rows += [w[v, i] * (x * proj[v, 2] - proj[v, 0]), w[v, i] * (y * proj[v, 2] - proj[v, 1])]
        if len(rows) >= 4:
            vec = np.linalg.svd(np.array(rows))[2][-1]
            out[i] = vec[:3] / vec[3]
    return out


def observe(rig: CameraRig, pts: np.ndarray, rng, noise: float = 0.0) -> torch.Tensor:
    uv = np.stack([cv_project(pts, c) for c in rig])  # (V, N, 2) by OpenCV
    return torch.from_numpy(uv + rng.normal(0, noise, uv.shape) if noise else uv)


@pytest.mark.parametrize("views", range(2, 9))
def test_project_then_triangulate_is_identity(views):
    rng = np.random.default_rng(views)
    rig = random_rig(rng, views)
    pts = torch.from_numpy(hand_points(rng, 21))
    for method in ("dlt", "ransac"):
        out = rig.triangulate(rig.project(pts), method=method)
        assert out.shape == (21, 3) and out.dtype == torch.float64
        assert (out - pts).abs().max() < 1e-6, method


def test_two_view_dlt_matches_cv2_triangulate_points(rng):
    rig = random_rig(rng, 2)
    pts = hand_points(rng, 30)
    uv = observe(rig, pts, rng, noise=1.0)
    und = np.stack([cv_undistort(uv[v].numpy(), c) for v, c in enumerate(rig)])
    proj = rig.projection_matrices().numpy()
    h = cv2.triangulatePoints(proj[0], proj[1], und[0].T.copy(), und[1].T.copy())
    ref = (h[:3] / h[3]).T
    out = rig.triangulate(uv).numpy()
    assert np.abs(out - pts).max() > 1e-4  # the noise matters ...
    assert np.abs(out - ref).max() < 1e-6  # ... and both solve the same problem


@pytest.mark.parametrize("views", [3, 5, 8])
def test_noisy_weighted_dlt_matches_numpy_svd(views):
    rng = np.random.default_rng(10 + views)
    rig = random_rig(rng, views)
    pts = hand_points(rng, 21)
    uv = observe(rig, pts, rng, noise=1.5)
    w = rng.uniform(0.1, 1.0, (views, 21))
    und = np.stack([cv_undistort(uv[v].numpy(), c) for v, c in enumerate(rig)])
    proj = rig.projection_matrices().numpy()
    for weights in (None, w):
        ref = numpy_dlt(und, proj, weights)
        out = rig.triangulate(uv, None if weights is None else torch.from_numpy(weights))
        assert np.abs(out.numpy() - ref).max() < 1e-6
    # Weighting matters: the weighted and unweighted solutions differ.
    assert np.abs(numpy_dlt(und, proj, w) - numpy_dlt(und, proj)).max() > 1e-5


def test_weights_scale_invariant_and_pull_toward_confident_view(rng):
    rig = random_rig(rng, 3, distortion=False)
    pts = torch.from_numpy(hand_points(rng, 10))
    uv = rig.project(pts)
    uv[0] += 8.0  # view 0 is off by 8 px
    w = torch.ones(3, 10, dtype=torch.float64)
    base = rig.triangulate(uv, w)
    assert torch.allclose(rig.triangulate(uv, 7.0 * w), base, atol=1e-12)
    w_low = w.clone()
    w_low[0] = 0.05
    err_base = (base - pts).norm(dim=-1)
    err_low = (rig.triangulate(uv, w_low) - pts).norm(dim=-1)
    assert (err_low < err_base).all()


def test_missing_views_nan_and_zero_weight_equal_the_subset(rng):
    rig = random_rig(rng, 5)
    pts = hand_points(rng, 21)
    uv = observe(rig, pts, rng, noise=1.0)
    nan_uv = uv.clone()
    nan_uv[1] = float("nan")
    nan_uv[3, :5, 0] = float("nan")  # a single NaN coordinate also makes the view missing
    w = torch.ones(5, 21, dtype=torch.float64)
    w[1] = 0
    w[3, :5] = 0
    out_nan = rig.triangulate(nan_uv)
    out_w = rig.triangulate(uv, w)
    assert torch.allclose(out_nan, out_w, atol=1e-12)
    sub = rig.subset([0, 2, 3, 4])
    assert torch.allclose(out_nan[5:], sub.triangulate(uv[[0, 2, 3, 4], 5:]), atol=1e-10)
    assert torch.allclose(out_nan[:5], rig.subset([0, 2, 4]).triangulate(uv[[0, 2, 4], :5]), atol=1e-10)


def test_fewer_than_two_views_gives_nan_and_finite_gradients(rng):
    rig = random_rig(rng, 3)
    pts = torch.from_numpy(hand_points(rng, 6))
    uv = rig.project(pts).clone()
    uv[1:, 0] = float("nan")  # point 0: one view
    uv[:, 1] = float("nan")  # point 1: none
    w = torch.ones(3, 6, dtype=torch.float64)
    w[0, 2] = w[1, 2] = 0  # point 2: one view left by weights
    uv.requires_grad_()
    out = rig.triangulate(uv, w)
    assert torch.isnan(out[:3]).all() and torch.isfinite(out[3:]).all()
    assert valid_view_count(uv.detach(), w).tolist() == [1, 0, 1, 3, 3, 3]
    assert torch.allclose(out[3:], pts[3:], atol=1e-6)
    out[3:].sum().backward()
    assert torch.isfinite(uv.grad).all()
    assert (uv.grad[:, :3] == 0).all()
    for method in ("ransac",):
        assert torch.isnan(rig.triangulate(uv.detach(), w, method=method, refine=True)[:3]).all()


def test_batched_triangulate_equals_per_item(rng):
    rig = random_rig(rng, 4, distortion=False)
    proj = rig.projection_matrices()
    pts = torch.from_numpy(hand_points(rng, 21, 6))  # (6, 21, 3)
    uv = rig.project(pts).movedim(0, 1)  # (6, 4, 21, 2)
    uv = uv + torch.from_numpy(rng.normal(0, 1.0, uv.shape))
    w = torch.from_numpy(rng.uniform(0.2, 1, uv.shape[:-1]))
    out = triangulate(uv, proj, w)  # proj (V, 3, 4) broadcast over the batch
    assert out.shape == (6, 21, 3)
    for b in range(6):
        assert torch.allclose(out[b], triangulate(uv[b], proj, w[b]), atol=1e-12)
    # rig.triangulate takes (V, B, N, 2) the same way
    assert torch.allclose(rig.triangulate(uv.movedim(1, 0), w.movedim(1, 0)), out, atol=1e-9)


def test_float32_in_float32_out(rng):
    rig = random_rig(rng, 4)
    pts = torch.from_numpy(hand_points(rng, 21))
    uv = rig.project(pts).float()
    out = rig.triangulate(uv)
    assert out.dtype == torch.float32
    assert (out.double() - pts).abs().max() < 1e-4
    proj = rig.projection_matrices(torch.float32)
    assert triangulate(rig.project(pts, ).float()[:, :3], proj, None).dtype == torch.float32


def test_ransac_rejects_an_outlier_view(rng):
    rig = random_rig(rng, 5)
    pts = hand_points(rng, 21)
    uv = observe(rig, pts, rng, noise=0.5)
    uv[2] += torch.tensor([60.0, -45.0], dtype=torch.float64)  # view 2 is wrong for every joint
    uv[4, 7] += 120.0  # and view 4 for joint 7 only
    dlt = rig.triangulate(uv)
    rob = rig.triangulate(uv, method="ransac", threshold=8.0)
    assert (dlt - torch.from_numpy(pts)).norm(dim=-1).max() > 0.005
    assert (rob - torch.from_numpy(pts)).norm(dim=-1).max() < 0.002
    good = torch.ones(5, 21, dtype=torch.bool)
    good[2] = False
    good[4, 7] = False
    und = torch.stack([torch.from_numpy(cv_undistort(uv[v].numpy(), c)) for v, c in enumerate(rig)])
    x, inliers = triangulate_ransac(und, rig.projection_matrices(), threshold=8.0)
    assert torch.equal(inliers, good)
    # the result is the DLT on exactly the inlier views
    assert torch.allclose(x, triangulate(und, rig.projection_matrices(), good.double()), atol=1e-12)


def test_ransac_batched_equals_per_item(rng):
    rig = random_rig(rng, 4, distortion=False)
    proj = rig.projection_matrices()
    pts = torch.from_numpy(hand_points(rng, 5, 3))
    uv = rig.project(pts).movedim(0, 1).clone()  # (3, 4, 5, 2)
    uv[0, 1] += 50
    uv[2, 3, 2] = float("nan")
    x, inl = triangulate_ransac(uv, proj, threshold=5.0)
    for b in range(3):
        xb, ib = triangulate_ransac(uv[b], proj, threshold=5.0)
        assert torch.allclose(x[b], xb, atol=1e-12) and torch.equal(inl[b], ib)
    assert not inl[0, 1].any() and not inl[2, 3, 2]


def test_refinement_lowers_reprojection_error_to_the_least_squares_optimum(rng):
    rig = random_rig(rng, 4)
    pts = hand_points(rng, 12)
    uv = observe(rig, pts, rng, noise=2.0)
    w = torch.from_numpy(rng.uniform(0.3, 1.0, (4, 12)))
    K, dist, c = rig.intrinsics(), rig.distortion(), rig.cam_from_world()
    x0 = rig.triangulate(uv, w)
    x1 = rig.triangulate(uv, w, refine=True)

    def cost(x):
        return ((reprojection_error(x, uv, K, dist, c) * w) ** 2).sum(0)

    assert (cost(x1) <= cost(x0) + 1e-12).all() and cost(x1).sum() < 0.99 * cost(x0).sum()
    for i in range(12):  # scipy's least squares on OpenCV's projection as the independent optimum
        def resid(x, i=i):
            return np.concatenate([(cv_project(x[None], cam)[0] - uv[v, i].numpy()) * w[v, i].item()
                                   for v, cam in enumerate(rig)])
        ref = least_squares(resid, x0[i].numpy(), xtol=1e-15, ftol=1e-15, gtol=1e-15).x
        assert np.abs(x1[i].numpy() - ref).max() < 1e-7
    # refine_points directly, NaN rows pass through
    start = x0.clone()
    start[0] = float("nan")
    out = refine_points(start, uv, K, dist, c, w)
    assert torch.isnan(out[0]).all() and torch.allclose(out[1:], x1[1:], atol=1e-9)


def test_gradcheck_triangulation(rng):
    rig = random_rig(rng, 3, distortion=False)
    proj = rig.projection_matrices()
    pts = torch.from_numpy(hand_points(rng, 2))
    uv = (rig.project(pts) + torch.from_numpy(rng.normal(0, 1.0, (3, 2, 2)))).requires_grad_()
    w = torch.from_numpy(rng.uniform(0.3, 1.0, (3, 2))).requires_grad_()
    p = proj.clone().requires_grad_()
    assert torch.autograd.gradcheck(triangulate, (uv, p, w))


def test_gradcheck_triangulation_with_distortion(rng):
    rig = random_rig(rng, 3)
    K, dist, c = rig.intrinsics(), rig.distortion(), rig.cam_from_world()
    pts = torch.from_numpy(hand_points(rng, 2))
    uv = (rig.project(pts) + torch.from_numpy(rng.normal(0, 1.0, (3, 2, 2)))).requires_grad_()
    d = dist.clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda u, d: triangulate_cameras(u, K, d, c), (uv, d))


def test_bad_arguments(rng):
    rig = random_rig(rng, 3)
    with pytest.raises(ValueError, match="V=3"):
        rig.triangulate(torch.zeros(2, 5, 2))
    with pytest.raises(ValueError, match="weights"):
        rig.triangulate(torch.zeros(3, 5, 2), torch.ones(3, 4))
    with pytest.raises(ValueError, match="method"):
        rig.triangulate(torch.zeros(3, 5, 2), method="magic")


def test_chunked_processing_equals_one_pass(rng, monkeypatch):
    import handmvnet.geometry.triangulation as tri

    rig = random_rig(rng, 3)
    K, dist, c = rig.intrinsics(), rig.distortion(), rig.cam_from_world()
    proj = rig.projection_matrices()
    pts = torch.from_numpy(hand_points(rng, 7, 5))  # (5, 7, 3)
    uv = rig.project(pts).movedim(0, 1).clone()  # (5, 3, 7, 2)
    uv = uv + torch.from_numpy(rng.normal(0, 1.0, uv.shape))
    uv[1, 2, 3] = float("nan")
    uv[4, 0] += 70.0
    w = torch.from_numpy(rng.uniform(0.2, 1.0, uv.shape[:-1]))
    one = (triangulate(uv, proj, w), triangulate_ransac(uv, proj, w, 8.0),
           triangulate_cameras(uv, K, dist, c, w, method="ransac", refine=True))
    monkeypatch.setattr(tri, "CHUNK_ELEMENTS", 4)  # chunks of one point per view, many chunks
    assert tri._chunkable(uv, True)
    uv.requires_grad_()
    chunked = (triangulate(uv, proj, w), triangulate_ransac(uv, proj, w, 8.0),
               triangulate_cameras(uv, K, dist, c, w, method="ransac", refine=True))
    assert torch.allclose(chunked[0], one[0], atol=1e-12)
    assert torch.allclose(chunked[1][0], one[1][0], atol=1e-12) and torch.equal(chunked[1][1], one[1][1])
    assert torch.allclose(chunked[2], one[2], atol=1e-10)
    assert chunked[1][1].shape == (5, 3, 7) and chunked[1][1].dtype == torch.bool
    chunked[0].sum().backward()
    assert torch.isfinite(uv.grad).all() and (uv.grad[1, 2, 3] == 0).all() and uv.grad.abs().sum() > 0


def test_smallest_eigenvector_matches_numpy_including_the_fallback(rng):
    from handmvnet.geometry.triangulation import smallest_eigenvector

    null = rng.normal(size=(200, 4))
    rows = rng.normal(size=(200, 16, 4))
    rows -= (rows @ null[..., None]) * null[:, None] / (null * null).sum(-1)[:, None, None]
    rows += rng.uniform(1e-6, 0.3, (200, 1, 1)) * rng.normal(size=rows.shape)  # easy to hard cases
    m = np.swapaxes(rows, -1, -2) @ rows
    m /= np.trace(m, axis1=-2, axis2=-1)[:, None, None]
    m[:3] = np.diag([0.25, 0.25, 0.25, 0.25])[None] + np.diag([0, 0, 1e-9, 0])  # nearly equal eigenvalues
    ref = np.linalg.eigh(m)[1][..., 0]
    out = smallest_eigenvector(torch.from_numpy(m)).numpy()
    resid = np.linalg.norm(np.einsum("bij,bj->bi", m, out) - np.linalg.eigvalsh(m)[:, :1] * out, axis=-1)
    assert resid.max() < 1e-12
    easy = np.abs(np.linalg.eigvalsh(m)[:, 1] - np.linalg.eigvalsh(m)[:, 0]) > 1e-6
    assert np.abs(np.abs((out * ref).sum(-1)) - 1)[easy].max() < 1e-10
