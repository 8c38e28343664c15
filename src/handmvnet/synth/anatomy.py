r"""Anatomy the template lacks, for rendering: skin creases and nails (as shading) and a forearm.

Both are built from the open template's rest skeleton in its frame (right hand; metres; palm faces −y,
fingers along +x, thumb on the −z side, wrist joint at the origin; a left hand is the mirror x → −x).

* :func:`skin_marks`: the uniforms of the skin shader (:mod:`handmvnet.synth.renderer`, ``SKIN``):
  crease *bands* — thin dark lines on the palmar side of every finger joint (two at the PIP), the
  proximal digital crease at the finger base, faint dorsal knuckle wrinkles, three palm creases and two
  wrist creases — and five *nails* on the dorsal side of the distal phalanges, with a lighter free edge.
  The shader evaluates them at each fragment's rest-pose coordinate, so they follow the skin exactly.
* :func:`forearm_rest` / :func:`pose_forearm`: a tapered elliptic tube (≈ 5.3 × 3.3 cm at the wrist
  growing to 7 × 5.4 cm, 26 cm long) that starts inside the template's wrist stub and emerges from it,
  bent at the wrist by a flexion / deviation rotation that blends in over the first 5 cm, then rotated
  and placed with the hand's global rotation and wrist position. Its far end lies beyond the image in
  most views, as in real captures.
"""

from __future__ import annotations

import numpy as np

from ..skeleton import FINGERS

#: Forearm sections: axial position (template x, metres) and elliptic half-axes (z: width, y: thickness).
#: The open first ring lies 4 mm behind the wrist joint, 53 × 33 mm (about an adult wrist's breadth and
#: depth) and at least 0.8 mm inside the template's skin all round, so the skin hides it and the arm
#: leaves the hand where the hand narrows behind the joint (a ring proud of the skin shows as a lip with
#: a dark line: docs/native_format.md, "The wrist seam"). The tube widens to about 71 × 51 mm at
#: mid-forearm and 81 × 63 mm at the elbow, adult averages.
#: (A tube 20 % thinner, narrower than the hand it holds, gave the renders a mannequin's neck at the
#: wrist; over four 64-sample sets of free hands MediaPipe found 80.8 % of the views with it, 83.9 % with
#: this arm: docs/native_format.md.)
#: Past the elbow (≈ 0.27 m) the arm goes on, straight and as wide as an upper arm, so that it leaves the
#: frame as a real arm does instead of ending in mid-air (measured with the realism meter: MediaPipe
#: found 77.7 % of the views with the arm cut at the elbow, 80.1 % with it going on to 0.5 m). At 0.5 m
#: its end was still inside 27–39 % of the preset rigs' views (a rounded stump in mid-air, where a real
#: capture shows the shoulder and body); going on to 1.05 m it is inside 16–18 % of them, with the same
#: detection rate (86.5 % against 86.8 % over four seeds).
FOREARM_SECTIONS = np.array([
    [-0.004, 0.0266, 0.0166], [-0.030, 0.0298, 0.0196], [-0.050, 0.0316, 0.0215], [-0.080, 0.0330, 0.0232],
    [-0.120, 0.0353, 0.0256], [-0.170, 0.0380, 0.0285], [-0.220, 0.0398, 0.0306], [-0.270, 0.0403, 0.0313],
    [-0.340, 0.0408, 0.0322], [-0.420, 0.0414, 0.0331], [-0.500, 0.0420, 0.0339],
    [-0.620, 0.0440, 0.0370], [-0.760, 0.0460, 0.0400], [-0.900, 0.0470, 0.0420], [-1.050, 0.0470, 0.0420],
])  # fmt: skip
FOREARM_RING = 20
#: How far behind the wrist (metres) the arm shades the hand: the ambient-occlusion spheres come from the
#: sections within it (the arm beyond is too far from the hand to darken it).
ARM_AO_REACH = 0.5
#: How much an arm laid on a table with a heading (:func:`rest_on_plane`) keeps its own horizontal
#: direction: it runs along ``heading + HEADING_PULL · own``, ``own`` the horizontal part of the arm's
#: unit direction. Below 1 the sum never vanishes, so the direction is continuous in the arm's; an arm
#: sloping 45° and turned 30° from the heading runs on 12° from it (the upper arm swings less than the
#: forearm, its shoulder staying put).
HEADING_PULL = 0.9
#: The bend at the wrist blends in between these axial positions (metres behind the wrist joint).
BEND_BLEND = (-0.02, -0.07)

_FINGER_RADII = {1: (0.0096, 0.0089, 0.0079, 0.0069), 2: (0.0099, 0.0092, 0.0081, 0.0070),
                 3: (0.0093, 0.0087, 0.0077, 0.0067), 4: (0.0083, 0.0077, 0.0069, 0.0061),
                 0: (0.0120, 0.0108, 0.0097, 0.0084)}
#: Palm creases as polylines in the palm plane (template x, z), right hand.
_PALM_CREASES = (
    ((0.058, 0.036), (0.066, 0.010), (0.078, -0.012)),   # distal transverse
    ((0.062, -0.030), (0.052, -0.005), (0.044, 0.020)),  # proximal transverse
    ((0.060, -0.028), (0.038, -0.016), (0.012, -0.008)),  # thenar
)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def skin_marks(rest_joints: np.ndarray, palm_normal: np.ndarray, thumb_palm: np.ndarray, nbands: int,
               strength: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Crease bands (4·nbands, 4) and nails (15, 4) for the skin shader, from the right template's rest
    MANO21 joints (21, 3), its palm normal (3,) (out of the palm) and the thumb pad's normal (3,).

    Band i is 4 rows: (centre, width), (crease-plane normal, lateral half-length), (lateral axis,
    darkening), (side direction, side depth): a fragment at distance s from the plane through the centre
    is darkened by ``darkening · exp(−s²/width²)`` where its lateral offset is within the half-length and
    it lies at least ``side depth`` towards the side direction. Nail i is 3 rows: (end point, length),
    (direction, half-width), (dorsal direction, lateral offset). Unused bands have zero darkening.
    """
    j = np.asarray(rest_joints, np.float64)
    p = _unit(np.asarray(palm_normal, np.float64))
    bands: list[tuple] = []

    def band(c, n, lateral, half, side, depth, width, dark):
        n = _unit(n)
        lateral = _unit(lateral - n * (lateral @ n))
        bands.append((c, width, n, half, lateral, dark * strength, _unit(side), depth))

    nails = []
    for f, chain in enumerate(FINGERS):
        r = _FINGER_RADII[f]
        pal = _unit(np.asarray(thumb_palm, np.float64)) if f == 0 else p
        a, b, c, tip = (j[k] for k in chain)
        d_prox, d_mid, d_dist = _unit(b - a), _unit(c - b), _unit(tip - c)
        lat = lambda d, pal=pal: np.cross(d, pal)  # noqa: E731 - the flexion axis of a bone
        # palmar flexion creases
        band(c, d_dist, lat(d_dist), 1.05 * r[2], pal, 0.35 * r[2], 0.0005, 0.32)
        if f == 0:
            band(b, d_mid, lat(d_mid), 1.05 * r[1], pal, 0.35 * r[1], 0.0006, 0.3)
        else:
            for off in (-0.0013, 0.0013):
                band(b + off * d_mid, d_mid, lat(d_mid), 1.05 * r[1], pal, 0.35 * r[1], 0.0005, 0.3)
            band(a + 0.42 * (b - a), d_prox, lat(d_prox), 1.1 * r[0], pal, 0.35 * r[0], 0.0007, 0.26)
            for off in (-0.0016, 0.0, 0.0016):  # dorsal knuckle wrinkles
                band(b + off * d_mid, d_mid, lat(d_mid), 0.7 * r[1], -pal, 0.4 * r[1], 0.0004, 0.12)
        for off in (-0.0007, 0.0007):
            band(c + off * d_dist, d_dist, lat(d_dist), 0.6 * r[2], -pal, 0.4 * r[2], 0.0004, 0.08)
        # nail: the distal half of the distal phalanx on its dorsal side, ending 1.5 mm before the tip
        length = 0.5 * np.linalg.norm(tip - c) * (1.1 if f == 0 else 1.0)
        dorsal = _unit(-pal - d_dist * (-pal @ d_dist))
        nails.append((tip - 0.0015 * d_dist, length, d_dist, 0.78 * r[3], dorsal, 0.0))
    down = -np.array([0.0, 1.0, 0.0])  # palmar side of the palm plane in the template frame
    for line in _PALM_CREASES:
        for (x0, z0), (x1, z1) in zip(line[:-1], line[1:]):
            q0, q1 = np.array([x0, -0.001, z0]), np.array([x1, -0.001, z1])
            along = _unit(q1 - q0)
            band((q0 + q1) / 2, np.cross(along, down), along, 0.55 * np.linalg.norm(q1 - q0), down, 0.006,
                 0.0006, 0.22)
    for x in (-0.006, -0.014):  # wrist creases
        band(np.array([x, -0.001, 0.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0]), 0.019, down, 0.006,
             0.0006, 0.18)
    if len(bands) > nbands:
        raise ValueError(f"{len(bands)} crease bands for a shader made for {nbands}")
    out = np.zeros((4 * nbands, 4))
    for i, (c, w, n, half, lat_axis, dark, side, depth) in enumerate(bands):
        out[4 * i: 4 * i + 4] = [[*c, w], [*n, half], [*lat_axis, dark], [*side, depth]]
    nail_rows = np.zeros((15, 4))
    for i, (end, length, d, half_width, dorsal, off) in enumerate(nails):
        nail_rows[3 * i: 3 * i + 3] = [[*end, length], [*d, half_width], [*dorsal, off]]
    return out, nail_rows


def forearm_rest() -> tuple[np.ndarray, np.ndarray]:
    """The straight forearm tube in the right template frame: vertices (S·R + 1, 3) metres (the last
    one closes the far end) and outward-wound faces (F, 3)."""
    ring = FOREARM_RING
    ang = np.linspace(0, 2 * np.pi, ring, endpoint=False)
    verts = []
    for x, rz, ry in FOREARM_SECTIONS:
        verts.append(np.stack([np.full(ring, x), -0.001 + ry * np.sin(ang), rz * np.cos(ang)], 1))
    verts = np.concatenate(verts + [np.array([[FOREARM_SECTIONS[-1, 0], -0.001, 0.0]])])
    faces = tube_faces(len(FOREARM_SECTIONS), ring)
    return verts, wound_outwards(verts, faces, np.array([verts[0, 0], -0.001, 0.0]))


def tube_faces(sections: int, ring: int) -> np.ndarray:
    """Faces (F, 3) of a tube whose vertices are ``sections`` rings of ``ring`` points (ring after ring),
    closed after the last ring by a cap vertex at index ``sections · ring``; one winding for all faces
    (:func:`wound_outwards` turns them outwards)."""
    start = np.arange(sections - 1)[:, None] * ring
    k = np.arange(ring)[None, :]
    a, b = (start + k).ravel(), (start + (k + 1) % ring).ravel()
    quads = np.stack([a, b, b + ring, a, b + ring, a + ring], 1).reshape(-1, 3)
    last = (sections - 1) * ring
    cap = np.stack([last + k[0], last + (k[0] + 1) % ring, np.full(ring, sections * ring)], 1)
    return np.concatenate([quads, cap]).astype(np.int64)


def wound_outwards(verts: np.ndarray, faces: np.ndarray, axis_point: np.ndarray) -> np.ndarray:
    """``faces``, all flipped when the first one's normal points towards ``axis_point`` (3,), a point on
    the axis of the tube that face belongs to."""
    v0, v1, v2 = verts[faces[0]]
    return faces[:, ::-1].copy() if np.cross(v1 - v0, v2 - v0) @ (v0 - axis_point) < 0 else faces


def wrist_bend(flexion: float, deviation: float) -> np.ndarray:
    """(3, 3) rotation of the forearm relative to the hand (template frame): ``flexion`` radians about
    the radio-ulnar axis (z; positive brings the palm towards the forearm) then ``deviation`` about the
    palm normal axis (y)."""
    from ..geometry.rotations import rotvec_to_matrix

    return rotvec_to_matrix(np.array([0.0, deviation, 0.0])) @ rotvec_to_matrix(np.array([0.0, 0.0,
                                                                                          -flexion]))


def pose_forearm(rest: np.ndarray, bend: np.ndarray, rotation: np.ndarray, wrist: np.ndarray,
                 scale: float = 1.0,
                 side: str = "right") -> np.ndarray:
    """World vertices (M, 3) of the forearm: ``rest`` (M, 3) from :func:`forearm_rest`, bent by ``bend``
    (3, 3) (:func:`wrist_bend`, blended in along the first centimetres), scaled with the hand, rotated by
    the hand's global ``rotation`` (3, 3) and put at the ``wrist`` joint (3,) world metres.
    A left hand mirrors the tube (x → −x) and the bend."""
    from ..geometry.rotations import matrix_to_rotvec, rotvec_to_matrix

    v = np.asarray(rest, np.float64)
    t = np.clip((v[:, 0] - BEND_BLEND[0]) / (BEND_BLEND[1] - BEND_BLEND[0]), 0.0, 1.0)
    w = t * t * (3 - 2 * t)  # smoothstep: 0 at the wrist, 1 past the blend
    partial = rotvec_to_matrix(matrix_to_rotvec(np.asarray(bend, np.float64))[None] * w[:, None])  # (M, 3, 3)
    bent = np.einsum("mij,mj->mi", partial, v)
    if side == "left":
        bent = bent * np.array([-1.0, 1.0, 1.0])
    return (bent * scale) @ np.asarray(rotation, np.float64).T + np.asarray(wrist, np.float64)


def rest_on_plane(arm: np.ndarray, height: float, gap: float = 0.002,
                  heading: np.ndarray | None = None) -> np.ndarray:
    """The posed arm (M, 3) of :func:`pose_forearm`, laid on the horizontal plane ``z = height`` (world z
    up, metres) where it would go through it: from the first section that would dip below the plane on,
    the arm turns (an elbow resting on the table) and runs on horizontally, ``gap`` above the plane.
    Sections before it, and an arm that stays above the plane, are unchanged.

    Without ``heading`` it runs on in the horizontal direction it had (an arm pointing straight down is
    left as it is). With a ``heading`` (3,), the horizontal direction towards the body (world), it runs
    in that direction plus :data:`HEADING_PULL` times the arm's unit direction's horizontal part: the
    direction changes continuously with the arm's, also through an arm pointing straight down, whose
    own horizontal direction swings round (a sequence keeps one heading: :mod:`handmvnet.synth.sequence`)."""
    from ..geometry.rotations import rotvec_to_matrix

    v = np.asarray(arm, np.float64)
    rings = v[:-1].reshape(-1, FOREARM_RING, 3)
    centres = rings.mean(1)  # (S, 3) wrist → far end
    low = rings[..., 2].min(1)
    below = np.flatnonzero(low < height + gap)
    if below.size == 0 or below[0] == 0:
        return v.copy()
    k = int(below[0])  # the first section that would touch; the elbow is at the one before
    axis = centres[k] - centres[k - 1]
    horizontal = np.array([1.0, 1.0, 0.0])
    if heading is not None:
        # the direction of the straight part past the wrist bend: the local one changes abruptly where
        # the first touching section moves from inside the bend to beyond it
        a = _unit(centres[-1] - centres[-2])
        d = _unit(HEADING_PULL * a * horizontal + _unit(np.asarray(heading, np.float64) * horizontal))
    else:
        flat = axis * horizontal
        if np.linalg.norm(flat) < 1e-6 * np.linalg.norm(axis):  # straight down: no direction to run in
            return v.copy()
        a, d = axis / np.linalg.norm(axis), flat / np.linalg.norm(flat)
    turn = np.cross(a, d)
    angle = np.arctan2(np.linalg.norm(turn), a @ d)
    rot = rotvec_to_matrix(turn / max(np.linalg.norm(turn), 1e-12) * angle)
    # the elbow: where the arm's underside reaches the plane, between sections k − 1 and k
    t = (low[k - 1] - height - gap) / max(low[k - 1] - low[k], 1e-12)
    elbow = centres[k - 1] + t * axis
    run = np.linalg.norm(centres[k] - elbow) + np.concatenate(
        [[0.0], np.cumsum(np.linalg.norm(np.diff(centres[k:], axis=0), axis=1))])  # (S − k,)
    out = rings.copy()
    for i, s in enumerate(range(k, len(rings))):
        ring = (rings[s] - centres[s]) @ rot.T  # the section turned with the arm
        centre = elbow + run[i] * d
        centre[2] = max(centre[2], height + gap - ring[:, 2].min())
        out[s] = centre + ring
    cap = out[-1].mean(0) + (v[-1] - rings[-1].mean(0)) @ rot.T
    return np.concatenate([out.reshape(-1, 3), cap[None]])


def forearm_faces(faces: np.ndarray, side: str) -> np.ndarray:
    """Faces re-wound for a mirrored (left) forearm so they stay outward."""
    return faces[:, ::-1].copy() if side == "left" else faces


#: Voxel size (metres) of the baked skin-mark volume and its extent (template frame, right hand).
MARK_VOXEL = 0.0008
MARK_LO = np.array([-0.03, -0.045, -0.095])
MARK_HI = np.array([0.205, 0.035, 0.07])


def bake_marks(bands: np.ndarray, nails: np.ndarray, surface: np.ndarray, reach: float = 0.0023
               ) -> np.ndarray:
    """The skin marks as a volume (D, H, W, 4) uint8 over [MARK_LO, MARK_HI] (x = W, y = H, z = D):
    channel 0 the crease darkening, 1 the nail cover, 2 the nail's free edge, evaluated at voxels within
    ``reach`` of the template ``surface`` points (N, 3) (zero elsewhere). One trilinear fetch in the
    shader replaces evaluating every band and nail per fragment."""
    shape = np.ceil((MARK_HI - MARK_LO) / MARK_VOXEL).astype(int) + 1  # (X, Y, Z)
    r = int(np.ceil(reach / MARK_VOXEL))
    from scipy.ndimage import maximum_filter1d

    base = np.round((np.asarray(surface, np.float64) - MARK_LO) / MARK_VOXEL).astype(np.int64)
    base = base[((base >= 0) & (base < shape)).all(1)]
    occupied = np.zeros(tuple(shape), bool)
    occupied[tuple(base.T)] = True
    near = occupied.view(np.uint8)
    for axis in range(3):  # a separable cube dilation (fast, unlike a 3D structuring element)
        near = maximum_filter1d(near, 2 * r + 1, axis=axis)
    vox = np.argwhere(near > 0)
    q = MARK_LO + vox * MARK_VOXEL  # (M, 3)
    crease = np.zeros(len(q))
    for i in range(len(bands) // 4):
        (c, w), (n, half), (lat, dark), (side, depth) = ((row[:3], row[3]) for row in bands[4 * i: 4 * i + 4])
        if dark <= 0:
            continue
        near = np.flatnonzero((np.abs(q - c) < half + depth + 4 * w).all(1))  # the band's box only
        d = q[near] - c
        sd, la, si = d @ n, d @ lat, d @ side
        line = np.exp(-sd * sd / (w * w)) * _smooth(1.0, 0.7, np.abs(la) / half) * _smooth(0.0, 1.0,
                                                                                           si / depth)
        crease[near] = np.maximum(crease[near], line * dark)
    nail = np.zeros(len(q))
    edge = np.zeros(len(q))
    for i in range(5):
        (end, length), (d_axis, half_w), (dorsal, off_l) = ((row[:3],
                                                             row[3]) for row in nails[3 * i: 3 * i + 3])
        near = np.flatnonzero((np.abs(q - end) < length + half_w + 0.004).all(1))
        d = q[near] - end
        sa = d @ d_axis + 0.5 * length
        la = d @ np.cross(d_axis, dorsal) - off_l
        up = d @ dorsal
        e = sa * sa / (0.25 * length * length) + la * la / (half_w * half_w)
        m = _smooth(1.0, 0.75, e) * _smooth(-0.002, 0.001, up)
        nail[near] = np.maximum(nail[near], m)
        edge[near] = np.maximum(edge[near], m * _smooth(0.2 * length, 0.45 * length, sa))
    out = np.zeros((*shape[::-1], 4), np.uint8)  # (Z, Y, X, 4): GL's depth, height, width
    vals = np.stack([crease, nail, edge], 1)
    out[vox[:, 2], vox[:, 1], vox[:, 0], :3] = np.clip(np.round(vals * 255), 0, 255).astype(np.uint8)
    return out


def _smooth(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    """GLSL smoothstep(e0, e1, x)."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)
