r"""Multi-view triangulation: weighted linear DLT, RANSAC over view pairs, Levenberg–Marquardt refinement.

Symbols: V views, N points (e.g. 21 joints), ``...`` any batch shape (hands, frames), broadcast between
arguments. 2D points are (x, y) pixels; 3D points metres in the frame that ``proj`` / ``cam_from_world``
map from (the world).

Missing views: a view counts for a point when its 2D point is finite and its weight is > 0. A NaN point
or a weight of 0 (or below) is a missing view. **A point seen in fewer than two views triangulates to NaN**
(all three coordinates), never to an arbitrary value; :func:`valid_view_count` tells how many views each
point had. Gradients of NaN outputs are zero, so a masked loss stays finite.

Linear DLT (:func:`triangulate`): for each valid view the rows ``w (x P₃ − P₁)`` and ``w (y P₃ − P₂)``
(P = the 3×4 projection matrix, P_k its rows, w the weight) are stacked into A and the homogeneous point
is the unit vector minimising ‖A X‖, i.e. the eigenvector of the smallest eigenvalue of the 4×4 normal
matrix AᵀA (batched inverse iteration, :func:`smallest_eigenvector`; float64 inside, whatever the
input dtype). With unit weights this is exactly ``cv2.triangulatePoints``' solution. It works on
*undistorted* pixels; :func:`triangulate_cameras` undistorts first.

Robust and refined variants: :func:`triangulate_ransac` (all view pairs as hypotheses, inliers by a
reprojection threshold in pixels, DLT re-fit), :func:`refine_points` (Levenberg–Marquardt on the
distorted reprojection error). Large batches seen by shared cameras are processed in chunks of
:data:`CHUNK_ELEMENTS` so temporaries stay in the CPU cache; results do not depend on it.
"""

from __future__ import annotations

import itertools

import torch
from torch import Tensor

from .projection import project_jacobian, project_world, projection_matrices, undistort_points

#: Methods accepted by :func:`triangulate_cameras` / ``CameraRig.triangulate``.
METHODS = ("dlt", "ransac")


def _weights(points_2d: Tensor, weights: Tensor | None) -> Tensor:
    """Effective weights (..., V, N): 0 where the point is missing (NaN) or the weight is ≤ 0 / NaN."""
    finite = torch.isfinite(points_2d).all(-1)
    if weights is None:
        w = finite.to(points_2d.dtype)
    else:
        w = weights.to(points_2d.dtype)
        w = torch.where(finite & torch.isfinite(w) & (w > 0), w, torch.zeros_like(w))
    return w


def valid_view_count(points_2d: Tensor, weights: Tensor | None = None) -> Tensor:
    """Number of views (..., N) long in which each point is present (finite, weight > 0)."""
    return (_weights(points_2d, weights) > 0).sum(-2)


def triangulate(points_2d: Tensor, proj: Tensor, weights: Tensor | None = None) -> Tensor:
    """Linear (DLT) triangulation of undistorted pixel points, optionally confidence-weighted.

    Args:
        points_2d: (..., V, N, 2) undistorted pixels (x, y); NaN = missing.
        proj: (..., V, 3, 4) projection matrices ``K [R | t]`` mapping world points to those pixels.
        weights: (..., V, N) confidences ≥ 0 or None (all 1); 0 = missing. Each view's two DLT rows are
            multiplied by its weight (so its squared algebraic error counts ``w²``).

    Returns:
        (..., N, 3) world points; NaN for points seen in fewer than two views. Same dtype as
        ``points_2d``; differentiable w.r.t. points, weights and projection matrices.
    """
    pts = points_2d.double()
    w = _weights(pts, None if weights is None else weights.double())
    proj = proj.double()
    if _chunkable(pts, proj.dim() == 3):
        x, _ = _flat_chunks(pts, w, lambda p, q: (_dlt(p, proj, q), None))
    else:
        x = _dlt(pts, proj, w)
    return x.to(points_2d.dtype)


#: Points × views per chunk when a large batch seen by shared cameras is processed piecewise: small
#: temporaries stay in the CPU cache, several times faster than whole-array passes over millions.
CHUNK_ELEMENTS = 1 << 15


def _chunkable(pts: Tensor, shared: bool) -> bool:
    """Whether points (..., V, N, 2) with shared (un-batched) cameras are worth processing in chunks.

    Only on CPU, where cache-sized temporaries pay; a GPU prefers one pass.
    """
    return shared and pts.device.type == "cpu" and pts[..., 0].numel() > 2 * CHUNK_ELEMENTS


def _flat_chunks(pts: Tensor, w: Tensor, fn) -> tuple[Tensor, Tensor | None]:
    """Apply ``fn(points (V, m, 2), weights (V, m)) -> (x (m, 3), per_view (V, m) | None)`` chunk-wise.

    ``pts`` (..., V, N, 2), ``w`` (..., V, N) with shared cameras; returns x (..., N, 3) and per_view
    (..., V, N) (or None) in the original layout.
    """
    v, n, batch = pts.shape[-3], pts.shape[-2], pts.shape[:-3]
    w = w.expand(pts.shape[:-1])
    flat_pts = pts.movedim(-3, 0).reshape(v, -1, 2)  # (V, M, 2)
    flat_w = w.movedim(-2, 0).reshape(v, -1)  # (V, M)
    step = max(1, CHUNK_ELEMENTS // v)
    outs = [fn(flat_pts[:, i:i + step], flat_w[:, i:i + step]) for i in range(0, flat_pts.shape[1], step)]
    x = torch.cat([o[0] for o in outs], 0).reshape(*batch, n, 3)
    if outs[0][1] is None:
        return x, None
    per_view = torch.cat([o[1] for o in outs], 1).reshape(v, *batch, n).movedim(0, -2)
    return x, per_view


def _dlt(pts: Tensor, proj: Tensor, w: Tensor) -> Tensor:
    """:func:`triangulate` on float64 points (..., V, N, 2), proj (..., V, 3, 4), effective weights."""
    enough = (w > 0).sum(-2) >= 2  # (..., N)
    pts = torch.where(w[..., None] > 0, pts, torch.zeros_like(pts))
    normal = _normal_matrices(pts, proj, w)  # (..., N, 4, 4)
    # Scaling by the trace changes no eigenvector but makes the matrices comparable (trace 1).
    trace = normal.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None]
    normal = normal / trace.clamp_min(torch.finfo(normal.dtype).tiny)
    # Points without two views get a harmless matrix with distinct eigenvalues, so that no NaN or
    # infinity reaches the (masked) gradients.
    spare = torch.diag(normal.new_tensor([0.4, 0.3, 0.2, 0.1]))
    normal = torch.where(enough[..., None, None], normal, spare)
    x_h = smallest_eigenvector(normal)  # (..., N, 4)
    x = x_h[..., :3] / x_h[..., 3:]
    return torch.where(enough[..., None], x, torch.full_like(x, float("nan")))


def _normal_matrices(pts: Tensor, proj: Tensor, w: Tensor) -> Tensor:
    """The DLT normal matrices Σ_v AᵀA (..., N, 4, 4) without forming the rows A.

    With rows r_x = w (x P₃ − P₁), r_y = w (y P₃ − P₂):  r_x r_xᵀ + r_y r_yᵀ =
    w² [(x² + y²) P₃P₃ᵀ − x (P₃P₁ᵀ + P₁P₃ᵀ) − y (P₃P₂ᵀ + P₂P₃ᵀ) + P₁P₁ᵀ + P₂P₂ᵀ], so the sum over views
    is one matrix product of per-point coefficients (..., N, 4V) with per-view bases (..., 4V, 16).
    """
    x, y = pts.unbind(-1)  # (..., V, N)
    w2 = w * w
    coef = torch.stack([w2 * (x * x + y * y), -w2 * x, -w2 * y, w2], -1)  # (..., V, N, 4)
    p1, p2, p3 = proj[..., 0, :], proj[..., 1, :], proj[..., 2, :]  # (..., V, 4)

    def outer(a: Tensor, b: Tensor) -> Tensor:
        return a[..., :, None] * b[..., None, :]

    b31, b32 = outer(p3, p1), outer(p3, p2)
    basis = torch.stack([outer(p3, p3), b31 + b31.transpose(-1, -2), b32 + b32.transpose(-1, -2),
                         outer(p1, p1) + outer(p2, p2)], -3)  # (..., V, 4, 4, 4)
    basis = basis.flatten(-2).flatten(-3, -2)  # (..., 4V, 16)
    coef = coef.movedim(-3, -2).flatten(-2)  # (..., N, 4V)
    return (coef @ basis).unflatten(-1, (4, 4))  # (..., N, 4, 4)


def smallest_eigenvector(sym: Tensor, iterations: int = 4, shift: float = 1e-10) -> Tensor:
    """Unit eigenvector (..., 4) of the smallest eigenvalue of symmetric PSD matrices (..., 4, 4), trace 1.

    Inverse iteration from (0, 0, 0, 1) with an elementwise Cholesky factor of ``sym + shift·I``: a few
    dozen elementwise tensor ops for the whole batch, several times faster on CPU than a batched
    ``eigh`` of 4×4 matrices. Each step shrinks the error by (λ₁ + shift) / (λ₂ + shift); matrices
    whose result is not an eigenvector to 1e-12 after ``iterations`` steps (close smallest eigenvalues,
    e.g. very noisy points) are solved again by ``torch.linalg.eigh``. Differentiable; sign arbitrary.
    """
    n = sym.shape[-1]
    a = [[sym[..., i, j] for j in range(n)] for i in range(n)]
    tiny = torch.finfo(sym.dtype).tiny
    low: list[list[Tensor]] = [[a[0][0]] * n for _ in range(n)]  # lower Cholesky factor, filled below
    for j in range(n):
        diag = a[j][j] + shift
        for k in range(j):
            diag = diag - low[j][k] * low[j][k]
        low[j][j] = diag.clamp_min(tiny).sqrt()
        for i in range(j + 1, n):
            e = a[i][j]
            for k in range(j):
                e = e - low[i][k] * low[j][k]
            low[i][j] = e / low[j][j]
    v = [torch.zeros_like(a[0][0]) for _ in range(n - 1)] + [torch.ones_like(a[0][0])]
    for _ in range(iterations):
        y: list[Tensor] = []
        for i in range(n):  # L y = v
            e = v[i]
            for k in range(i):
                e = e - low[i][k] * y[k]
            y.append(e / low[i][i])
        z: list[Tensor] = list(y)
        for i in reversed(range(n)):  # Lᵀ z = y
            e = y[i]
            for k in range(i + 1, n):
                e = e - low[k][i] * z[k]
            z[i] = e / low[i][i]
        norm = sum(zi * zi for zi in z).sqrt()
        v = [zi / norm for zi in z]
    vec = torch.stack(v, -1)  # (..., 4)
    mv = (sym @ vec[..., None])[..., 0]
    residual = (mv - (mv * vec).sum(-1, keepdim=True) * vec).norm(dim=-1)
    bad = ~(residual <= 1e-12)  # also catches NaN
    if bool(bad.any()):
        _, vecs = torch.linalg.eigh(sym[bad])
        vec = vec.index_put((bad,), vecs[..., 0])
    return vec


def _two_view_points(pts: Tensor, proj: Tensor, w: Tensor) -> Tensor:
    """Cheap hypotheses for RANSAC: inhomogeneous least squares (X₄ = 1) of the DLT system.

    Minimises [X, 1] M [X, 1]ᵀ for the normal matrix M, i.e. solves M₃₃ X = −m (3×3, Cramer's rule,
    elementwise: much cheaper than an eigen solve per pair and exact for noise-free points). NaN where
    a view is missing or the system is degenerate. pts (..., 2, N, 2), proj (..., 2, 3, 4), w (..., 2, N).
    """
    enough = (w > 0).all(-2)  # (..., N)
    pts = torch.where(w[..., None] > 0, pts, torch.zeros_like(pts))
    m = _normal_matrices(pts, proj, w)  # (..., N, 4, 4)
    m = m / m.diagonal(dim1=-2, dim2=-1).sum(-1)[..., None, None].clamp_min(torch.finfo(m.dtype).tiny)
    x = _solve_sym3(m[..., :3, :3], -m[..., :3, 3])
    ok = enough & torch.isfinite(x).all(-1)
    return torch.where(ok[..., None], x, torch.full_like(x, float("nan")))


def _solve_sym3(m: Tensor, r: Tensor) -> Tensor:
    """Solve symmetric 3×3 systems m (..., 3, 3) x = r (..., 3) by Cramer's rule (elementwise ops).

    Much faster than batched LAPACK for millions of tiny systems; inf / NaN where m is singular.
    """
    a, b, c, d, e, f = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2], m[..., 1, 1], m[..., 1, 2], m[..., 2, 2]
    r0, r1, r2 = r.unbind(-1)
    ca, cb, cc = d * f - e * e, c * e - b * f, b * e - c * d  # cofactors
    cd, ce, cf = a * f - c * c, b * c - a * e, a * d - b * b
    det = a * ca + b * cb + c * cc
    return torch.stack([ca * r0 + cb * r1 + cc * r2, cb * r0 + cd * r1 + ce * r2,
                        cc * r0 + ce * r1 + cf * r2], -1) / det[..., None]


def _project_hypotheses(proj: Tensor, hyp: Tensor) -> tuple[Tensor, Tensor]:
    """Pixels (..., P, V, N, 2) and depths (..., P, V, N) of hypotheses (..., P, N, 3) in all V views.

    One einsum (a single matrix product when the cameras are shared) instead of P·V tiny products.
    """
    h = torch.einsum("...pnj,...vkj->...pvnk", hyp, proj[..., :3])
    h = h + proj[..., None, :, None, :, 3]  # (..., P, V, N, 3)
    return h[..., :2] / h[..., 2:], h[..., 2]


def triangulate_ransac(points_2d: Tensor, proj: Tensor, weights: Tensor | None = None,
                       threshold: float = 10.0) -> tuple[Tensor, Tensor]:
    """Robust triangulation: best view pair by reprojection inliers, then a weighted DLT on its inliers.

    Every pair of views is tried (V(V−1)/2 hypotheses, all points at once; deterministic). A hypothesis'
    inliers are the valid views whose reprojection error is below ``threshold`` pixels with the point in
    front of the camera; the best hypothesis has the lowest truncated squared error (MSAC score:
    Σ_valid views min(err², threshold²)), which favours more inliers and then smaller errors. The
    result is :func:`triangulate` over the inlier views with the given weights.

    Args:
        points_2d: (..., V, N, 2) undistorted pixels, NaN = missing.
        proj: (..., V, 3, 4) projection matrices.
        weights: (..., V, N) or None, as in :func:`triangulate`.
        threshold: inlier reprojection threshold in pixels.

    Returns:
        points (..., N, 3) (NaN where fewer than two valid views) and inliers (..., V, N) bool.
    """
    pts = points_2d.double()
    proj = proj.double()
    w = _weights(pts, None if weights is None else weights.double())
    if _chunkable(pts, proj.dim() == 3):
        x, inliers = _flat_chunks(pts, w, lambda p, q: _ransac(p, proj, q, threshold))
    else:
        x, inliers = _ransac(pts, proj, w, threshold)
    return x.to(points_2d.dtype), inliers.bool()


def _ransac(pts: Tensor, proj: Tensor, w: Tensor, threshold: float) -> tuple[Tensor, Tensor]:
    """:func:`triangulate_ransac` on float64 points, projections and effective weights."""
    num_views = pts.shape[-3]
    batch = torch.broadcast_shapes(pts.shape[:-3], proj.shape[:-3])
    pts = pts.expand(*batch, *pts.shape[-3:])
    proj = proj.expand(*batch, *proj.shape[-3:])
    w = w.expand(*batch, *w.shape[-2:])
    if num_views < 2:
        return _dlt(pts, proj, w), w > 0
    pairs = torch.tensor(list(itertools.combinations(range(num_views), 2)), device=pts.device)  # (P, 2)
    nd = len(batch)
    pair_pts = pts[(slice(None),) * nd + (pairs,)]  # (..., P, 2, N, 2)
    pair_proj = proj[(slice(None),) * nd + (pairs,)]  # (..., P, 2, 3, 4)
    pair_w = w[(slice(None),) * nd + (pairs,)]  # (..., P, 2, N)
    hyp = _two_view_points(pair_pts, pair_proj, pair_w)  # (..., P, N, 3)
    pix, depth = _project_hypotheses(proj, hyp)  # (..., P, V, N, 2), (..., P, V, N)
    err = (pix - pts[..., None, :, :, :]).norm(dim=-1)  # (..., P, V, N)
    valid = w[..., None, :, :] > 0
    ok = valid & (depth > 0) & torch.isfinite(err)
    inlier = ok & (err < threshold)
    cost = torch.where(ok, err.square().clamp_max(threshold**2), torch.full_like(err, threshold**2))
    score = cost.sum(-2)  # (..., P, N)
    score = torch.where(torch.isfinite(hyp).all(-1), score, torch.full_like(score, float("inf")))
    best = score.argmin(-2)  # (..., N)
    idx = best[..., None, None, :].expand(*best.shape[:-1], 1, num_views, best.shape[-1])
    best_inliers = inlier.gather(-3, idx).squeeze(-3)  # (..., V, N)
    return _dlt(pts, proj, w * best_inliers), best_inliers


def reprojection_error(points_world: Tensor, points_2d: Tensor, K: Tensor, dist: Tensor | None,
                       cam_from_world: Tensor) -> Tensor:
    """Pixel distance (..., V, N) between observed points_2d (..., V, N, 2) and projected world points.

    ``points_world`` (..., N, 3) metres; K (..., V, 3, 3), dist (..., V, 5) or None, cam_from_world
    (..., V, 4, 4). NaN where the observation or the 3D point is missing.
    """
    proj = project_world(points_world[..., None, :, :], K, dist, cam_from_world)  # (..., V, N, 2)
    return (proj - points_2d).norm(dim=-1)


def refine_points(points_world: Tensor, points_2d: Tensor, K: Tensor, dist: Tensor | None,
                  cam_from_world: Tensor, weights: Tensor | None = None, iterations: int = 5) -> Tensor:
    """Levenberg–Marquardt refinement of 3D points on the (distorted) reprojection error.

    Minimises Σ_views w² ‖project(X) − x‖² per point, with the full distortion model and an analytic
    Jacobian; all points in one batch, ``iterations`` damped Gauss–Newton steps, each accepted per point
    only if it lowers the cost (the damping then shrinks, otherwise it grows).

    Args:
        points_world: (..., N, 3) initial points (e.g. from :func:`triangulate`); NaN rows stay NaN.
        points_2d: (..., V, N, 2) observed (distorted) pixels, NaN = missing.
        K, dist, cam_from_world: (..., V, 3, 3), (..., V, 5) or None, (..., V, 4, 4).
        weights: (..., V, N) or None, as in :func:`triangulate`.

    Returns:
        (..., N, 3) refined points, dtype of ``points_world``.
    """
    out_dtype = points_world.dtype
    pts = points_2d.double()
    K, cam_from_world = K.double(), cam_from_world.double()
    dist = None if dist is None else dist.double()
    w = _weights(pts, None if weights is None else weights.double())
    obs = torch.where(w[..., None] > 0, pts, torch.zeros_like(pts))
    start = points_world.double()
    usable = torch.isfinite(start).all(-1) & ((w > 0).sum(-2) >= 2)  # (..., N)
    x = torch.where(usable[..., None], start, torch.zeros_like(start))
    eye = torch.eye(3, dtype=x.dtype, device=x.device)

    def residual_cost(x: Tensor) -> Tensor:
        pix = project_world(x[..., None, :, :], K, dist, cam_from_world)  # (..., V, N, 2)
        r = (pix - obs) * w[..., None]
        r = torch.where(w[..., None] > 0, r, torch.zeros_like(r))
        return r.square().sum((-1, -3))  # (..., N)

    lam = torch.full(x.shape[:-1], 1e-3, dtype=x.dtype, device=x.device)
    cost = residual_cost(x)
    for _ in range(iterations):
        pix, jac = project_jacobian(x[..., None, :, :], K, dist, cam_from_world)  # (..., V, N, 2[, 3])
        r = (pix - obs) * w[..., None]
        jw = jac * w[..., None, None]
        live = (w[..., None] > 0) & torch.isfinite(r)
        r = torch.where(live, r, torch.zeros_like(r))
        jw = torch.where(live[..., None], jw, torch.zeros_like(jw))
        hess = torch.einsum("...vnci,...vncj->...nij", jw, jw)  # (..., N, 3, 3) JᵀJ over views
        grad = torch.einsum("...vnci,...vnc->...ni", jw, r)  # (..., N, 3) Jᵀr
        damped = hess + lam[..., None, None] * (hess * eye + 1e-12 * eye)
        step = _solve_sym3(damped, -grad)  # (..., N, 3)
        step = torch.where(usable[..., None] & torch.isfinite(step), step, torch.zeros_like(step))
        cand = x + step
        new_cost = residual_cost(cand)
        better = torch.isfinite(new_cost) & (new_cost < cost)
        x = torch.where(better[..., None], cand, x)
        cost = torch.where(better, new_cost, cost)
        lam = torch.where(better, lam * 0.1, lam * 10).clamp(1e-9, 1e9)
    x = torch.where(usable[..., None], x, torch.full_like(x, float("nan")))
    return x.to(out_dtype)


def triangulate_cameras(points_2d: Tensor, K: Tensor, dist: Tensor | None, cam_from_world: Tensor,
                        weights: Tensor | None = None, method: str = "dlt", refine: bool = False,
                        threshold: float = 10.0, refine_iterations: int = 5) -> Tensor:
    """Triangulate distorted pixel points seen by calibrated cameras (what ``CameraRig.triangulate`` does).

    The points are undistorted (:func:`~handmvnet.geometry.projection.undistort_points`, pixels), then
    triangulated by ``method`` — ``"dlt"`` (:func:`triangulate`) or ``"ransac"``
    (:func:`triangulate_ransac`; outlier views get weight 0 afterwards) — and optionally refined on the
    distorted reprojection error (:func:`refine_points`).

    Args:
        points_2d: (..., V, N, 2) image pixels, NaN = missing.
        K: (..., V, 3, 3); dist: (..., V, 5) OpenCV coefficients or None; cam_from_world (..., V, 4, 4).
        weights: (..., V, N) confidences or None; 0 = missing.
        threshold: RANSAC inlier threshold in pixels.

    Returns:
        (..., N, 3) world points (metres), NaN where fewer than two (inlier) views; dtype of points_2d.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")
    pts = points_2d.double()
    K64, c64 = K.double(), cam_from_world.double()
    d64 = None if dist is None else dist.double()
    w = _weights(pts, None if weights is None else weights.double())
    shared = K64.dim() == 3 and c64.dim() == 3 and (d64 is None or d64.dim() == 2)

    def solve(p: Tensor, q: Tensor) -> tuple[Tensor, None]:
        return _cameras(p, K64, d64, c64, q, method, refine, threshold, refine_iterations), None

    if _chunkable(pts, shared):
        x, _ = _flat_chunks(pts, w, solve)
    else:
        x, _ = solve(pts, w)
    return x.to(points_2d.dtype)


def _cameras(pts: Tensor, K: Tensor, dist: Tensor | None, cam_from_world: Tensor, w: Tensor, method: str,
             refine: bool, threshold: float, refine_iterations: int) -> Tensor:
    """:func:`triangulate_cameras` on float64 inputs and effective weights."""
    # Missing points get a finite stand-in (their weight is 0): NaN through the undistortion would
    # make the gradients of every input NaN.
    pts = torch.where(w[..., None] > 0, pts, torch.zeros_like(pts))
    und = undistort_points(pts, K, dist)
    proj = projection_matrices(K, cam_from_world)
    if method == "dlt":
        x = _dlt(und, proj, w)
    else:
        x, inliers = _ransac(und, proj, w, threshold)
        w = w * inliers
    if refine:
        x = refine_points(x, pts, K, dist, cam_from_world, w, refine_iterations)
    return x
