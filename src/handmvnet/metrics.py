r"""Evaluation metrics of 3D hand pose and mesh: MPJPE, PA-MPJPE, PCK / AUC, and the datasets' protocols.

Symbols: B samples (hands), K points per hand (J = 21 joints or N vertices), T thresholds.
Inputs are metres, MANO21 joint order (the wrist, joint 0, is the root); reported errors are
millimetres (``_mm``). Prediction and ground truth must be in the same frame.

Errors, per point, in mm (:func:`point_errors_mm`):

- ``abs``: :math:`\|p_k - g_k\|`, as given.
- ``rel``: root-relative, the wrist joint of the *same* hand subtracted from both prediction and ground
  truth. Vertices are made relative to the wrist **joint** too (PAPER.md §5), so the vertex metrics need
  the joints.
- ``pa``: after a per-hand similarity Procrustes fit of the prediction onto the ground truth (scale,
  rotation, translation; Umeyama's determinant correction, so a mirror image is never "fixed" by a
  reflection). Vertices are fitted on the vertices themselves, as the FreiHAND / HO3D evaluation code
  does.

MPJPE / MPVPE is the mean of a kind of error over all points and hands (equal to the mean of the
per-hand means, :func:`per_sample_metrics`).

PCK and AUC (:func:`pck_curve`, :func:`auc`): thresholds are ``np.linspace(0, max_mm, steps)`` — so
"0 to 20 mm in 20 steps" means 20 thresholds *including both ends* (spacing 20/19 mm), exactly as the
FreiHAND / HO3D / DexYCB evaluation code (``EvalUtil.get_measures(val_min, val_max, steps)``) and the
POEM / HandMvNet code build them. PCK(t) counts a point as correct when its error is ``<= t``; it is
computed per keypoint over the hands, then averaged over keypoints. AUC is the trapezoid area under the
PCK curve divided by the threshold range, in [0, 1].

Protocols (:data:`PROTOCOLS`): ``dexycb`` and ``mvhand`` 0–20 mm in 20 steps, ``ho3d`` 0–50 mm in 20
steps, ``official`` (the official DexYCB / HO3D / FreiHAND toolkits) 0–50 mm in 100 steps.

The paper's Table 1 (:func:`paper_row`) reports MPJPE_rel, PA-MPJPE, AUC_J, MPVPE_rel, PA-MPVPE, AUC_V;
its AUCs are those of the root-relative errors (``auc_rel`` / ``auc_v_rel``): with AUC ≈ 1 − mean
clipped error / range, the published AUCs agree with the published MPJPE_rel, not with PA-MPJPE.

NumPy (float64) does the evaluation (:func:`evaluate`); :func:`mpjpe`, :func:`pa_mpjpe`,
:func:`procrustes_align` and :func:`point_errors` also take torch tensors and keep autograd, for use
during training (they return tensors in the input's units).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .errors import InputError

ROOT = 0  # the wrist, MANO21 joint 0

#: name -> (max threshold in mm, number of thresholds); thresholds start at 0 mm.
PROTOCOLS: dict[str, tuple[float, int]] = {
    "dexycb": (20.0, 20),
    "mvhand": (20.0, 20),
    "ho3d": (50.0, 20),
    "official": (50.0, 100),
}
DEFAULT_PROTOCOL = "dexycb"

KINDS = ("abs", "rel", "pa")


@dataclass(frozen=True)
class Thresholds:
    """A PCK threshold range: ``np.linspace(min_mm, max_mm, steps)`` millimetres."""

    min_mm: float
    max_mm: float
    steps: int
    protocol: str | None = None

    @property
    def values_mm(self) -> np.ndarray:
        """(T,) float64 thresholds in mm."""
        return np.linspace(self.min_mm, self.max_mm, self.steps)


def resolve_thresholds(protocol: str | None = None, auc_max_mm: float | None = None,
                       auc_steps: int | None = None, auc_min_mm: float = 0.0) -> Thresholds:
    """Thresholds of a named ``protocol``, or of an explicit range (a missing part is taken from dexycb).

    Giving a protocol together with ``auc_max_mm`` / ``auc_steps`` is an error, as is a range that is
    empty or not finite, or fewer than 2 steps. With nothing given, the ``dexycb`` protocol is used.
    """
    custom = auc_max_mm is not None or auc_steps is not None
    if protocol is not None and custom:
        raise InputError("give either a protocol or --auc-max-mm/--auc-steps, not both")
    if not custom:
        name = DEFAULT_PROTOCOL if protocol is None else protocol
        if name not in PROTOCOLS:
            raise InputError(f"unknown protocol '{name}' (known: {', '.join(PROTOCOLS)})")
        max_mm, steps = PROTOCOLS[name]
        return Thresholds(0.0, max_mm, steps, name)
    d_max, d_steps = PROTOCOLS[DEFAULT_PROTOCOL]
    max_mm = float(d_max if auc_max_mm is None else auc_max_mm)
    steps = d_steps if auc_steps is None else auc_steps
    if isinstance(steps, bool) or int(steps) != steps:
        raise InputError(f"AUC steps must be an integer, got {steps!r}")
    steps = int(steps)
    if not (math.isfinite(max_mm) and math.isfinite(auc_min_mm)) or max_mm <= auc_min_mm:
        raise InputError(f"AUC range must be finite with max > min, got {auc_min_mm} to {max_mm} mm")
    if steps < 2:
        raise InputError(f"AUC needs at least 2 steps, got {steps}")
    return Thresholds(float(auc_min_mm), max_mm, steps, None)


# --------------------------------------------------------------------------------------------------
# Point errors and Procrustes (NumPy or torch)


def _is_torch(x: Any) -> bool:
    return type(x).__module__.startswith("torch")


def point_errors(pred: Any, gt: Any) -> Any:
    """(..., K) Euclidean distances between pred and gt (..., K, 3); NumPy or torch, input units."""
    if _is_torch(pred) or _is_torch(gt):
        import torch

        return torch.linalg.vector_norm(pred - gt, dim=-1)
    d = np.asarray(pred) - np.asarray(gt)
    return np.sqrt(np.einsum("...i,...i->...", d, d))  # einsum: several times faster than norm here


def procrustes_align(pred: Any, gt: Any) -> Any:
    """``pred`` (B, K, 3) moved onto ``gt`` (B, K, 3) by its best similarity transform, per hand.

    Solves min over s > 0, R in SO(3), t of sum_k |s R p_k + t - g_k|^2 in closed form (Umeyama 1991):
    with centred points, the SVD ``U S V^T`` of the 3×3 cross-covariance ``sum_k g_k p_k^T`` gives
    ``R = U D V^T`` and ``s = tr(S D) / sum_k |p_k|^2``, ``D = diag(1, 1, sign det(U V^T))``. The sign
    correction keeps R a rotation, so a mirrored prediction stays wrong. A prediction whose points
    all coincide gets s = 0 (all points land on the gt centroid). NumPy (float64 result) or torch
    (differentiable; the SVD gradient is undefined where singular values repeat).
    """
    if _is_torch(pred) or _is_torch(gt):
        return _procrustes_torch(pred, gt)
    p = np.asarray(pred, dtype=np.float64)
    g = np.asarray(gt, dtype=np.float64)
    mu_p = np.einsum("...ki->...i", p)[..., None, :] / p.shape[-2]
    mu_g = np.einsum("...ki->...i", g)[..., None, :] / g.shape[-2]
    pc, gc = p - mu_p, g - mu_g
    cov = np.swapaxes(gc, -1, -2) @ pc  # (B, 3, 3)
    u, s, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u @ vt))
    sign = np.where(sign == 0, 1.0, sign)
    d = np.ones_like(s)
    d[..., 2] = sign
    rot = (u * d[..., None, :]) @ vt  # (B, 3, 3)
    var_p = np.einsum("...ki,...ki->...", pc, pc)
    scale = np.where(var_p > 0, np.sum(s * d, axis=-1) / np.where(var_p > 0, var_p, 1.0), 0.0)
    return (pc @ np.swapaxes(rot * scale[..., None, None], -1, -2)) + mu_g


def _procrustes_torch(pred: Any, gt: Any) -> Any:
    import torch

    mu_p = pred.mean(dim=-2, keepdim=True)
    mu_g = gt.mean(dim=-2, keepdim=True)
    pc, gc = pred - mu_p, gt - mu_g
    cov = gc.transpose(-1, -2) @ pc  # (B, 3, 3)
    u, s, vt = torch.linalg.svd(cov)
    sign = torch.sign(torch.linalg.det(u @ vt)).detach()
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    d = torch.cat([torch.ones_like(s[..., :2]), sign[..., None]], dim=-1)
    rot = (u * d[..., None, :]) @ vt
    var_p = (pc**2).sum(dim=(-2, -1))
    safe = torch.where(var_p > 0, var_p, torch.ones_like(var_p))
    scale = torch.where(var_p > 0, (s * d).sum(dim=-1) / safe, torch.zeros_like(var_p))
    return scale[..., None, None] * (pc @ rot.transpose(-1, -2)) + mu_g


def mpjpe(pred: Any, gt: Any, root: int | None = None) -> Any:
    """Mean point error of pred and gt (B, K, 3), in the input's units; NumPy or torch (scalar).

    ``root`` (a point index, e.g. 0 for the wrist) makes both root-relative first.
    """
    if root is not None:
        pred = pred - pred[..., root : root + 1, :]
        gt = gt - gt[..., root : root + 1, :]
    return point_errors(pred, gt).mean()


def pa_mpjpe(pred: Any, gt: Any) -> Any:
    """Mean point error after per-hand similarity Procrustes (:func:`procrustes_align`); input units."""
    return point_errors(procrustes_align(pred, gt), gt).mean()


# --------------------------------------------------------------------------------------------------
# Evaluation (NumPy)


def _as_array(x: Any) -> np.ndarray:
    if _is_torch(x):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _check_pair(pred: Any, gt: Any, what: str, num_points: int | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
    pred, gt = _as_array(pred), _as_array(gt)
    for name, a in ((f"pred {what}", pred), (f"gt {what}", gt)):
        if a.dtype.kind not in "fiu":
            raise InputError(f"{name} must be numeric, got dtype {a.dtype}")
        if a.ndim != 3 or a.shape[-1] != 3 or (num_points is not None and a.shape[1] != num_points):
            k = "K" if num_points is None else str(num_points)
            raise InputError(f"{name} must have shape (B, {k}, 3), got {tuple(a.shape)}")
        if not np.isfinite(a).all():
            raise InputError(f"{name} has non-finite values")
    if pred.shape != gt.shape:
        raise InputError(f"pred {what} {tuple(pred.shape)} and gt {what} {tuple(gt.shape)} differ in shape")
    if pred.shape[0] == 0:
        raise InputError(f"no samples in {what}")
    return pred.astype(np.float64), gt.astype(np.float64)


def point_errors_mm(pred_joints: Any, gt_joints: Any, pred_verts: Any = None, gt_verts: Any = None,
                    root: int = ROOT) -> dict[str, np.ndarray]:
    """Per-point errors in mm: ``joints_abs``, ``joints_rel``, ``joints_pa`` (B, J) and, with vertices,
    ``verts_abs``, ``verts_rel``, ``verts_pa`` (B, N).

    Joints (B, J, 3) and vertices (B, N, 3) in metres, same frame; ``root`` is the wrist joint, which
    is subtracted from both joints and vertices of the same hand for the ``rel`` errors.
    """
    pj, gj = _check_pair(pred_joints, gt_joints, "joints")
    if not 0 <= root < pj.shape[1]:
        raise InputError(f"root joint {root} out of range for {pj.shape[1]} joints")
    if (pred_verts is None) != (gt_verts is None):
        raise InputError("vertices given for only one of pred and gt")
    pr, gr = pj[:, root : root + 1], gj[:, root : root + 1]  # (B, 1, 3)
    out = {
        "joints_abs": point_errors(pj, gj),
        "joints_rel": point_errors(pj - pr, gj - gr),
        "joints_pa": point_errors(procrustes_align(pj, gj), gj),
    }
    if pred_verts is not None:
        pv, gv = _check_pair(pred_verts, gt_verts, "vertices")
        if pv.shape[0] != pj.shape[0]:
            raise InputError(f"{pv.shape[0]} hands of vertices but {pj.shape[0]} of joints")
        out["verts_abs"] = point_errors(pv, gv)
        out["verts_rel"] = point_errors(pv - pr, gv - gr)
        out["verts_pa"] = point_errors(procrustes_align(pv, gv), gv)
    return {k: v * 1000.0 for k, v in out.items()}


def per_sample_metrics(pred_joints: Any, gt_joints: Any, pred_verts: Any = None, gt_verts: Any = None,
                       root: int = ROOT) -> dict[str, np.ndarray]:
    """(B,) per-hand means in mm: ``mpjpe_mm, mpjpe_rel_mm, pa_mpjpe_mm`` (+ ``mpvpe_mm, mpvpe_rel_mm,
    pa_mpvpe_mm`` with vertices). Arguments as :func:`point_errors_mm`."""
    errs = point_errors_mm(pred_joints, gt_joints, pred_verts, gt_verts, root)
    return {_MEAN_KEYS[k]: e.mean(axis=1) for k, e in errs.items()}


def pck_curve(errors_mm: np.ndarray, thresholds_mm: np.ndarray) -> np.ndarray:
    """(T,) PCK: for each threshold t, the fraction of hands with error <= t, per keypoint, averaged over
    keypoints. ``errors_mm`` (B, K), ``thresholds_mm`` (T,) ascending."""
    e = np.asarray(errors_mm, dtype=np.float64)
    t = np.asarray(thresholds_mm, dtype=np.float64)
    b, k = e.shape
    # bin[i] = number of thresholds below e[i]; e <= t[j] exactly when j >= bin
    bins = np.searchsorted(t, e, side="left")  # (B, K) in 0..T
    flat = (np.arange(k) * (t.size + 1) + bins).ravel()
    counts = np.bincount(flat, minlength=k * (t.size + 1)).reshape(k, t.size + 1)
    per_kp = np.cumsum(counts[:, : t.size], axis=1) / b  # (K, T)
    return per_kp.mean(axis=0)


def auc(pck: np.ndarray, thresholds_mm: np.ndarray) -> float:
    """Trapezoid area under ``pck`` (T,) over ``thresholds_mm`` (T,), divided by the range; in [0, 1]."""
    y = np.asarray(pck, dtype=np.float64)
    x = np.asarray(thresholds_mm, dtype=np.float64)
    area = float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(x)))
    return area / float(x[-1] - x[0])


_MEAN_KEYS = {
    "joints_abs": "mpjpe_mm", "joints_rel": "mpjpe_rel_mm", "joints_pa": "pa_mpjpe_mm",
    "verts_abs": "mpvpe_mm", "verts_rel": "mpvpe_rel_mm", "verts_pa": "pa_mpvpe_mm",
}  # fmt: skip
_AUC_KEYS = {
    "joints_abs": "abs", "joints_rel": "rel", "joints_pa": "pa",
    "verts_abs": "v_abs", "verts_rel": "v_rel", "verts_pa": "v_pa",
}  # fmt: skip


def evaluate(pred_joints: Any, gt_joints: Any, pred_verts: Any = None, gt_verts: Any = None, *,
             protocol: str | None = None, auc_max_mm: float | None = None, auc_steps: int | None = None,
             root: int = ROOT) -> dict[str, Any]:
    """Aggregate metrics of B hands: joints (B, J, 3), optional vertices (B, N, 3), metres, same frame.

    Thresholds come from ``protocol`` (a :data:`PROTOCOLS` name, default ``dexycb``) or from
    ``auc_max_mm`` / ``auc_steps`` (not both; see :func:`resolve_thresholds`). Returns plain Python
    values: ``num_samples``, ``protocol`` (None for a custom range), ``auc_min_mm``, ``auc_max_mm``,
    ``auc_steps``, ``thresholds_mm`` (list); ``mpjpe_mm, mpjpe_rel_mm, pa_mpjpe_mm``; ``auc_abs,
    auc_rel, auc_pa`` and the curves ``pck_abs, pck_rel, pck_pa`` (lists, one value per threshold);
    with vertices also ``mpvpe_mm, mpvpe_rel_mm, pa_mpvpe_mm, auc_v_abs, auc_v_rel, auc_v_pa`` and
    ``pck_v_*``. Bad input raises :class:`~handmvnet.errors.InputError`.
    """
    th = resolve_thresholds(protocol, auc_max_mm, auc_steps)
    errs = point_errors_mm(pred_joints, gt_joints, pred_verts, gt_verts, root)
    t = th.values_mm
    out: dict[str, Any] = {
        "num_samples": int(errs["joints_abs"].shape[0]),
        "protocol": th.protocol,
        "auc_min_mm": th.min_mm,
        "auc_max_mm": th.max_mm,
        "auc_steps": th.steps,
        "thresholds_mm": t.tolist(),
    }
    for key, e in errs.items():
        curve = pck_curve(e, t)
        out[_MEAN_KEYS[key]] = float(e.mean())
        out[f"auc_{_AUC_KEYS[key]}"] = auc(curve, t)
        out[f"pck_{_AUC_KEYS[key]}"] = curve.tolist()
    return out


# --------------------------------------------------------------------------------------------------
# Tables

_TABLE_ROWS = (  # label, joint key, vertex key, is an AUC
    ("mean error (mm)", "mpjpe_mm", "mpvpe_mm", False),
    ("root-relative (mm)", "mpjpe_rel_mm", "mpvpe_rel_mm", False),
    ("Procrustes-aligned (mm)", "pa_mpjpe_mm", "pa_mpvpe_mm", False),
    ("AUC", "auc_abs", "auc_v_abs", True),
    ("AUC root-relative", "auc_rel", "auc_v_rel", True),
    ("AUC Procrustes-aligned", "auc_pa", "auc_v_pa", True),
)

#: Columns of the paper's Table 1, with the result key each one reads.
PAPER_COLUMNS: tuple[tuple[str, str], ...] = (
    ("MPJPE_rel", "mpjpe_rel_mm"), ("PA_J", "pa_mpjpe_mm"), ("AUC_J", "auc_rel"),
    ("MPVPE_rel", "mpvpe_rel_mm"), ("PA_V", "pa_mpvpe_mm"), ("AUC_V", "auc_v_rel"),
)  # fmt: skip


def _fmt(value: Any, digits: int) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _range_text(results: Mapping[str, Any]) -> str:
    name = results.get("protocol")
    rng = f"{results['auc_min_mm']:g}–{results['auc_max_mm']:g} mm, {results['auc_steps']} thresholds"
    return f"{name}: {rng}" if name else rng


def format_table(results: Mapping[str, Any]) -> str:
    """A Markdown table of :func:`evaluate`'s results: one row per metric, joint and vertex columns."""
    has_v = "mpvpe_mm" in results
    head = "| metric | joints |" + (" vertices |" if has_v else "")
    rule = "|---|---:|" + ("---:|" if has_v else "")
    lines = [f"{results['num_samples']} hands; AUC over {_range_text(results)}", "", head, rule]
    for label, jk, vk, is_auc in _TABLE_ROWS:
        row = f"| {label} | {_fmt(results.get(jk), 3 if is_auc else 2)} |"
        if has_v:
            row += f" {_fmt(results.get(vk), 3 if is_auc else 2)} |"
        lines.append(row)
    return "\n".join(lines)


def paper_header(*labels: str) -> str:
    """The Markdown header (two lines) of a Table 1 style table, with leading ``labels`` columns."""
    names = [*labels, *(c for c, _ in PAPER_COLUMNS)]
    return "| " + " | ".join(names) + " |\n|" + "---|" * len(names)


def paper_row(results: Mapping[str, Any], *labels: str) -> str:
    """A Markdown row in the paper's Table 1 layout: ``labels`` (e.g. dataset, method), then MPJPE_rel,
    PA_J, AUC_J, MPVPE_rel, PA_V, AUC_V (mm, AUCs of root-relative errors), two decimals as in the
    paper; "–" where there are no vertices."""
    cells = [*labels, *(_fmt(results.get(k), 2) for _, k in PAPER_COLUMNS)]
    return "| " + " | ".join(cells) + " |"
