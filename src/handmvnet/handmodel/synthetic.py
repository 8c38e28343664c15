"""A MANO-shaped stand-in built from the open template, for tests and benchmarks without a licence.

:func:`synthetic_mano_arrays` returns a dict with MANO's exact keys, shapes and dtypes (778 vertices,
1538 faces, a sparse 16×778 joint regressor, 10 shape and 135 pose blend-shape directions, 45 PCA
hand components) whose geometry is a subsample of the open template, with the fingertip joints on
vertices 745, 317, 444, 556, 673 as in MANO. It exercises the MANO code path (loader, betas, pose
blend shapes, PCA, vertex fingertips); it is not a hand model to use for anything else.
"""

from __future__ import annotations

import numpy as np

from ..skeleton import MANO16_PARENTS, MANO16_TO_MANO21, MANO_FINGERTIP_VERTS, TIPS
from .open_template import open_template

NUM_VERTS = 778
NUM_FACES = 1538


def synthetic_mano_arrays(seed: int = 0, pose_blend_scale: float = 2e-4) -> dict:
    """MANO-shaped arrays (dense NumPy; the caller wraps them as MANO pickles do)."""
    rng = np.random.default_rng(seed)
    t = open_template("right")
    v_all = t.vertices.astype(np.float64)
    # Farthest-point subsample of the template: an even spread of 778 surface points.
    idx = [int(np.argmin(v_all[:, 0]))]
    dist = np.linalg.norm(v_all - v_all[idx[0]], axis=1)
    tips = [int(np.argmin(np.linalg.norm(v_all - t.joints[j], axis=1))) for j in TIPS]
    for tip in tips:
        idx.append(tip)
        dist = np.minimum(dist, np.linalg.norm(v_all - v_all[tip], axis=1))
    while len(idx) < NUM_VERTS:
        i = int(np.argmax(dist))
        idx.append(i)
        dist = np.minimum(dist, np.linalg.norm(v_all - v_all[i], axis=1))
    order = [i for i in idx if i not in tips]
    # Put the fingertip vertices at MANO's ids.
    sel = np.empty(NUM_VERTS, dtype=np.int64)
    free = iter(order)
    slots = dict(zip(MANO_FINGERTIP_VERTS, tips))
    for k in range(NUM_VERTS):
        sel[k] = slots[k] if k in slots else next(free)
    v = v_all[sel]
    weights = t.weights[sel].astype(np.float64)
    # Fingertip vertices ride their last joint only (as in MANO).
    for vid, j in zip(MANO_FINGERTIP_VERTS, TIPS):
        weights[vid] = 0.0
        weights[vid, MANO16_TO_MANO21.index(j - 1)] = 1.0
    faces = rng.integers(0, NUM_VERTS, size=(NUM_FACES, 3))
    # Joint regressor: mean of the 8 vertices nearest each joint (sparse, rows sum to 1).
    jreg = np.zeros((16, NUM_VERTS))
    for k, j in enumerate(MANO16_TO_MANO21):
        near = np.argsort(np.linalg.norm(v - t.joints[j], axis=1))[:8]
        jreg[k, near] = 1.0 / 8
    # Shape space: global size, finger length, palm width, then smooth random fields (metres per unit).
    c = v - v.mean(0)
    dirs = [0.01 * v, 0.01 * v * [1, 0, 0], 0.01 * v * [0, 0, 1], 0.004 * v * [0, 1, 0]]
    for _ in range(6):
        k = rng.normal(size=(3, 3)) * 20.0
        dirs.append(0.002 * np.sin(c @ k + rng.uniform(0, 6.28, 3)))
    shapedirs = np.stack(dirs, -1)  # (778, 3, 10)
    posedirs = pose_blend_scale * np.sin(c @ rng.normal(size=(3, 3 * 135)) * 15.0).reshape(NUM_VERTS, 3, 135)
    comps, _ = np.linalg.qr(rng.normal(size=(45, 45)))
    kintree = np.array([[2**32 - 1, *MANO16_PARENTS[1:]], list(range(16))], dtype=np.int64)
    return {
        "v_template": v, "f": faces.astype(np.uint32), "J_regressor": jreg, "kintree_table": kintree,
        "weights": weights, "posedirs": posedirs, "shapedirs": shapedirs,
        "hands_components": comps.T, "hands_mean": rng.normal(size=45) * 0.1,
        "hands_coeffs": rng.normal(size=(1554, 45)) * 0.5, "bs_style": "lbs", "bs_type": "lrotmin",
        "J": jreg @ v,
    }  # fmt: skip
