r"""The open hand template: a right-hand mesh generated from code, with MANO16 skinning weights.

No third-party asset is used: the surface is the zero level set of an implicit function built from
simple primitives (a rounded palm slab, a wrist stub, a thenar blob and tapered capsules along every
finger bone), joined by smooth unions, polygonised by surface nets on a regular grid, projected back
onto the implicit surface and relaxed. Generation is deterministic and takes about a second; the result
is cached in memory (:func:`open_template`).

Template frame (metres, right hand, flat rest pose)::

        +y  back of the hand (dorsal)            wrist joint at the origin
        +x  from the wrist towards the middle fingertip
        +z  towards the little finger (x × y)    so the thumb lies on the −z side

The palm faces −y. The left hand is the mirror image x → −x (see :func:`mirror`).

Skinning: each vertex gets weights ``w_k ∝ exp(−(d_k − d_min) / τ)`` from the distances ``d_k`` to the
primitives of part k (the palm and wrist stub belong to the root; each finger bone to the MANO16 joint
at its proximal end; the thenar blob to the thumb's first joint), then a few rounds of Laplacian
smoothing over the mesh, a cut of tiny weights and renormalisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..skeleton import FINGERS, MANO16_TO_MANO21, NUM_JOINTS
from .lbs import GROUP_JOINTS, vertex_groups

#: Grid step (m) of the polygonisation: about 4,000 vertices.
GRID_STEP = 0.0036


@dataclass(frozen=True)
class Template:
    """A skinned template: ``vertices`` (N, 3) m, ``faces`` (F, 3) int64 (counter-clockwise seen from
    outside), ``joints`` (21, 3) MANO21 rest joints m, ``weights`` (N, 16) MANO16 skinning weights."""

    vertices: np.ndarray
    faces: np.ndarray
    joints: np.ndarray
    weights: np.ndarray


# ----------------------------------------------------------------------------------------------------
# Skeleton of the rest pose.


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


#: Finger definitions (index, middle, ring, little): MCP position, direction, bone lengths
#: (MCP→PIP, PIP→DIP, DIP→tip), radii at MCP, PIP, DIP, tip.
_FINGER_SPECS = {
    "index": (
        (0.088, 0.002, -0.027), (1.0, 0.0, -0.10), (0.040, 0.024, 0.021), (0.0096, 0.0089, 0.0079, 0.0069)),
    "middle": (
        (0.092, 0.003, -0.0065), (1.0, 0.0, -0.01), (0.045, 0.028, 0.023), (0.0099, 0.0092, 0.0081, 0.0070)),
    "ring": (
        (0.087, 0.001, 0.0135), (1.0, 0.0, 0.08), (0.042, 0.027, 0.022), (0.0093, 0.0087, 0.0077, 0.0067)),
    "little": (
        (0.077, -0.002, 0.0315), (1.0, 0.0, 0.22), (0.033, 0.020, 0.020), (0.0083, 0.0077, 0.0069, 0.0061)),
}  # fmt: skip
#: Thumb: CMC (MANO21 joint 1), MCP (2), then the phalanges along a common direction.
_THUMB_CMC = (0.021, -0.011, -0.019)
_THUMB_MCP = (0.052, -0.019, -0.045)
_THUMB_DIR = (0.78, -0.12, -0.62)
_THUMB_LENGTHS = (0.032, 0.027)  # MCP→IP, IP→tip
_THUMB_RADII = (0.0120, 0.0108, 0.0097, 0.0084)


def rest_joints() -> np.ndarray:
    """(21, 3) MANO21 joints of the flat rest pose (metres, template frame). Tips lie on the surface."""
    j = np.zeros((NUM_JOINTS, 3))
    for name, (mcp, direction, lengths, _) in _FINGER_SPECS.items():
        f = FINGERS[("thumb", "index", "middle", "ring", "little").index(name)]
        d = _unit(direction)
        j[f[0]] = mcp
        for i in range(3):
            j[f[i + 1]] = j[f[i]] + lengths[i] * d
    d = _unit(_THUMB_DIR)
    j[1], j[2] = _THUMB_CMC, _THUMB_MCP
    j[3] = j[2] + _THUMB_LENGTHS[0] * d
    j[4] = j[3] + _THUMB_LENGTHS[1] * d
    return j


# ----------------------------------------------------------------------------------------------------
# Implicit surface.


def _capsule(p: np.ndarray, a, b, ra: float, rb: float, behind: float = 0.0) -> np.ndarray:
    """Signed distance (approximate, tapered) from points p (M, 3) to the round cone a→b.

    ``behind`` > 0 adds a penalty for points behind ``a`` (used for skinning, not for the surface).
    """
    a, b = np.asarray(a, float), np.asarray(b, float)
    ba = b - a
    t_raw = ((p - a) @ ba) / (ba @ ba)
    t = np.clip(t_raw, 0.0, 1.0)
    d = np.linalg.norm(p - a - t[:, None] * ba, axis=1) - (ra + (rb - ra) * t)
    if behind:
        d = d + behind * np.maximum(-t_raw, 0.0) * np.linalg.norm(ba)
    return d


def _polygon_sdf2(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance (negative inside) from 2D points q (M, 2) to a convex CCW polygon (P, 2)."""
    d = np.full(len(q), np.inf)
    inside = np.ones(len(q), bool)
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        e = b - a
        w = q - a
        t = np.clip((w @ e) / (e @ e), 0, 1)
        d = np.minimum(d, np.linalg.norm(w - t[:, None] * e, axis=1))
        inside &= (e[0] * w[:, 1] - e[1] * w[:, 0]) >= 0
    return np.where(inside, -d, d)


#: Palm core outline in (x, z), counter-clockwise seen from (x, z) axes, and its rounding.
_PALM_POLY = np.array([(0.004, -0.019), (0.084, -0.024), (0.090, -0.006), (0.085, 0.013), (0.074, 0.029),
                       (0.004, 0.021)])
_PALM_ROUND = 0.0085
_PALM_HALF = 0.0032  # half-thickness of the flat core (palm ≈ 2 (h + r) ≈ 23 mm thick)


def _palm(p: np.ndarray) -> np.ndarray:
    d2 = _polygon_sdf2(p[:, [0, 2]], _PALM_POLY)
    # Thicker at the thenar/hypothenar base, thinner at the knuckles.
    half = _PALM_HALF + 0.0025 * np.clip(1.0 - p[:, 0] / 0.09, 0.0, 1.0)
    dy = np.abs(p[:, 1] + 0.001) - half
    w = np.stack([d2, dy], 1)
    return np.minimum(w.max(1), 0.0) + np.linalg.norm(np.maximum(w, 0.0), axis=1) - _PALM_ROUND


def _wrist(p: np.ndarray) -> np.ndarray:
    """A flattened stub of forearm behind the wrist (elliptic section ≈ 50 × 36 mm), cut flat with
    rounded edges at x = −0.045."""
    q = (p - np.array([-0.016, -0.001, 0.0])) * np.array([1.0, 1.0 / 0.66, 1.0])
    radial = np.linalg.norm(q[:, 1:], axis=1) - (0.0205 + 0.03 * np.clip(q[:, 0], -0.03, 0.03))
    w = np.stack([radial, np.abs(q[:, 0]) - 0.026], 1)
    return 0.85 * (np.minimum(w.max(1), 0.0) + np.linalg.norm(np.maximum(w, 0.0), axis=1) - 0.004)


def _primitives() -> list[tuple[int, object]]:
    """(MANO16 part, sdf(p, behind)) for every primitive; part 0 is the root."""
    j = rest_joints()
    prims: list[tuple[int, object]] = [
        (0, lambda p, behind=0.0: _palm(p)),
        (0, lambda p, behind=0.0: _wrist(p)),
    ]
    for f, chain in enumerate(FINGERS):
        if f == 0:
            radii = _THUMB_RADII
        else:
            radii = list(_FINGER_SPECS.values())[f - 1][3]
        for level in range(3):
            a, b = j[chain[level]], j[chain[level + 1]]
            ra, rb = radii[level], radii[level + 1]
            if level == 2:  # the tip joint lies on the surface: end the capsule one radius short
                b = b - rb * _unit(b - a)
            part = MANO16_TO_MANO21.index(chain[level])
            prims.append((part, lambda p, behind=0.0, a=a, b=b, ra=ra, rb=rb:
                          _capsule(p, a, b, ra, rb, behind)))
    # Thenar eminence, carried by the thumb's first joint.
    t0 = np.array([0.014, -0.009, -0.008])
    t1 = j[2] - 0.004 * _unit(j[2] - t0)
    prims.append((13, lambda p, behind=0.0: _capsule(p, t0, t1, 0.0140, 0.0110)))
    # First web space between the thumb and the index finger.
    w0 = j[2] + 0.004 * _unit(j[3] - j[2])
    w1 = w0 + 0.8 * (j[5] - w0) + np.array([0.0, -0.003, 0.0])
    prims.append((13, lambda p, behind=0.0: _capsule(p, w0, w1, 0.0065, 0.0045)))
    return prims


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (blend radius k)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1 - h) + a * h - k * h * (1 - h)


def implicit(p: np.ndarray) -> np.ndarray:
    """(M,) signed field of points p (M, 3): negative inside the hand, ≈ distance in metres near it."""
    prims = _primitives()
    palm = _smin(prims[0][1](p), prims[1][1](p), 0.012)
    palm = _smin(palm, prims[-2][1](p), 0.010)  # thenar
    palm = _smin(palm, prims[-1][1](p), 0.012)  # thumb web
    out = palm
    for f in range(5):
        caps = prims[2 + 3 * f: 5 + 3 * f]
        finger = caps[0][1](p)
        for _, fn in caps[1:]:
            finger = _smin(finger, fn(p), 0.002)
        out = _smin(out, finger, 0.009 if f == 0 else 0.006)
    return out


# ----------------------------------------------------------------------------------------------------
# Surface nets.


def resolve_ambiguous_faces(field: np.ndarray, max_rounds: int = 20) -> np.ndarray:
    """A copy of ``field`` where every grid face with a checkerboard sign pattern is made unambiguous.

    Surface nets would put four quads on one dual edge there (a non-manifold edge). Each outside
    corner of such a face is moved just inside, joining the two inside corners; this repeats until no
    ambiguous face is left (it changes the surface by less than a grid step, at creases only).
    """
    field = field.copy()
    for _ in range(max_rounds):
        inside = field < 0
        fix = np.zeros_like(inside)
        for a1, a2 in ((0, 1), (0, 2), (1, 2)):
            def corner(o1: int, o2: int, a1=a1, a2=a2, shape=inside.shape) -> tuple:
                sl = [slice(None)] * 3
                sl[a1] = slice(o1, shape[a1] - 1 + o1)
                sl[a2] = slice(o2, shape[a2] - 1 + o2)
                return tuple(sl)
            c00, c10, c01, c11 = (inside[corner(*o)] for o in ((0, 0), (1, 0), (0, 1), (1, 1)))
            amb = (c00 == c11) & (c10 == c01) & (c00 != c10)
            if amb.any():
                for o, c in zip(((0, 0), (1, 0), (0, 1), (1, 1)), (c00, c10, c01, c11)):
                    fix[corner(*o)] |= amb & ~c
        if not fix.any():
            return field
        field[fix] = -1e-7
    raise RuntimeError("could not resolve ambiguous faces")


def surface_nets(field: np.ndarray, origin: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Polygonise the zero level set of a sampled field (X, Y, Z) (negative inside) by surface nets.

    One vertex per grid cell the surface crosses (the mean of its edge crossings) and one quad per
    crossed grid edge, split into two triangles, wound counter-clockwise seen from outside. The field
    must be positive on the grid's border (a closed surface gives a closed mesh).
    Returns vertices (V, 3) and faces (F, 3) int64.
    """
    inside = field < 0
    shape = np.array(field.shape)
    cell_shape = tuple(shape - 1)
    acc = np.zeros((*cell_shape, 3))
    cnt = np.zeros(cell_shape)
    quads = []
    for axis in range(3):
        sl0 = [slice(None)] * 3
        sl1 = [slice(None)] * 3
        sl0[axis], sl1[axis] = slice(0, -1), slice(1, None)
        f0, f1 = field[tuple(sl0)], field[tuple(sl1)]
        crossed = inside[tuple(sl0)] != inside[tuple(sl1)]
        idx = np.argwhere(crossed)  # grid point at the edge's lower end
        t = f0[crossed] / (f0[crossed] - f1[crossed])
        pos = idx.astype(float)
        pos[:, axis] += t
        # The four cells sharing this edge: offsets -1/0 along the two other axes.
        o1, o2 = [a for a in range(3) if a != axis]
        if (axis, o1, o2) == (1, 0, 2):  # keep (o1, o2, axis) a right-handed cycle
            o1, o2 = 2, 0
        offsets = [(0, 0), (1, 0), (1, 1), (0, 1)]  # in (o1, o2) as -1 + offset
        cells = []
        for a1, a2 in offsets:
            c = idx.copy()
            c[:, o1] += a1 - 1
            c[:, o2] += a2 - 1
            cells.append(c)
            np.add.at(acc, tuple(c.T), pos)
            np.add.at(cnt, tuple(c.T), 1)
        cells = np.stack(cells, 1)  # (E, 4, 3)
        flip = ~inside[tuple(idx.T)]  # outside at the lower end: normal points to −axis
        quads.append((cells, flip))
    cell_ids = -np.ones(cell_shape, dtype=np.int64)
    used = cnt > 0
    cell_ids[used] = np.arange(used.sum())
    verts = acc[used] / cnt[used][:, None]
    verts = origin + verts * step
    faces = []
    for cells, flip in quads:
        q = cell_ids[tuple(cells.reshape(-1, 3).T)].reshape(-1, 4)
        q[flip] = q[flip][:, ::-1]
        faces.append(np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]))
    return verts, np.concatenate(faces).astype(np.int64)


def _neighbours(faces: np.ndarray, n: int):
    import scipy.sparse as sp

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    a = ((a + a.T) > 0).astype(np.float64)
    deg = np.asarray(a.sum(1)).ravel()
    return sp.diags(1.0 / np.maximum(deg, 1)) @ a


def _project(v: np.ndarray, iterations: int = 4, h: float = 1e-4) -> np.ndarray:
    """Move points onto the zero level set by Newton steps along the field's numerical gradient."""
    eye = np.eye(3) * h
    for _ in range(iterations):
        f = implicit(v)
        g = np.stack([(implicit(v + eye[i]) - implicit(v - eye[i])) / (2 * h) for i in range(3)], 1)
        v = v - (f / np.maximum((g * g).sum(1), 1e-12))[:, None] * g
    return v


def _generate_mesh(step: float = GRID_STEP) -> tuple[np.ndarray, np.ndarray]:
    lo = np.array([-0.062, -0.045, -0.095])
    hi = np.array([0.205, 0.035, 0.070])
    axes = [np.arange(lo[i], hi[i] + step, step) for i in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1)
    field = implicit(grid.reshape(-1, 3)).reshape(grid.shape[:3])
    verts, faces = surface_nets(resolve_ambiguous_faces(field), lo, step)
    # Relax (Laplacian with re-projection) for even triangles on the smooth surface.
    L = _neighbours(faces, len(verts))
    verts = _project(verts, 3)
    for _ in range(3):
        verts = 0.5 * verts + 0.5 * (L @ verts)
        verts = _project(verts, 2)
    return verts, faces


#: Region of each MANO16 joint: 0 palm (root), 1 index, 2 middle, 3 little, 4 ring, 5 thumb.
REGION16: tuple[int, ...] = (0,) + tuple(1 + (k - 1) // 3 for k in range(1, 16))
#: Joints a vertex of each region may be bound to: palm vertices blend with the first joint of
#: every finger (knuckles), finger vertices with their own chain and the root only.
REGION_JOINTS: tuple[tuple[int, ...], ...] = GROUP_JOINTS


def _skin_weights(verts: np.ndarray, faces: np.ndarray, tau: float = 0.0025, rounds: int = 6,
                  cut: float = 1e-3) -> np.ndarray:
    prims = _primitives()
    d = np.full((len(verts), 16), np.inf)
    for part, fn in prims:
        d[:, part] = np.minimum(d[:, part], fn(verts, behind=1.5))
    # Hard regions first (nearest primitive), so that touching fingers do not share weights.
    region = np.asarray(REGION16)[d.argmin(1)]
    allowed = np.zeros((len(verts), 16), bool)
    for r, joints in enumerate(REGION_JOINTS):
        allowed[np.ix_(region == r, joints)] = True
    w = np.where(allowed, np.exp(-(d - d.min(1, keepdims=True)) / tau), 0.0)
    w /= w.sum(1, keepdims=True)
    L = _neighbours(faces, len(verts))
    for _ in range(rounds):
        w = np.where(allowed, 0.5 * w + 0.5 * (L @ w), 0.0)
        w /= w.sum(1, keepdims=True)
    w[w < cut] = 0.0
    return w / w.sum(1, keepdims=True)


@lru_cache(maxsize=1)
def _right_template() -> Template:
    verts, faces = _generate_mesh()
    weights = _skin_weights(verts, faces)
    # Store the vertices sorted by skinning group (palm, then each finger) so that skinning runs one
    # small GEMM per group (handmvnet.handmodel.lbs.blend_grouped).
    order = np.argsort(vertex_groups(weights), kind="stable")
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    verts, weights, faces = verts[order], weights[order], inverse[faces]
    return Template(verts.astype(np.float32), faces, rest_joints().astype(np.float32),
                    weights.astype(np.float32))


def mirror(t: Template) -> Template:
    """The mirror image x → −x of a template (right ↔ left), with faces re-wound to stay outward."""
    flip = np.array([-1.0, 1.0, 1.0], dtype=t.vertices.dtype)
    return Template(t.vertices * flip, t.faces[:, ::-1].copy(), t.joints * flip, t.weights)


def open_template(side: str = "right") -> Template:
    """The open template of ``side`` ('right' or 'left'), generated once per process and cached."""
    t = _right_template()
    if side == "right":
        return t
    if side == "left":
        return mirror(t)
    raise ValueError(f"side must be 'right' or 'left', got {side!r}")
