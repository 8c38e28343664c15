r"""The realistic style's pose prior: gestures of a taxonomy, per-finger ranges, anatomical couplings,
and hands turned the way they face cameras in real captures.

Finger angles follow :mod:`handmvnet.synth.poses` (MANO16 joints, (flexion, abduction, twist) about the
anatomical axes, radians, positive flexion curls towards the palm). A pose is drawn in four steps:

1. **A gesture** of :data:`GESTURES` (weights :data:`GESTURE_WEIGHTS`): relaxed (the rest cascade, index
   least and little finger most flexed), open, spread, fist, point, peace, thumbs-up, claw, an empty
   power grasp, and the contact gestures pinch, tripod, OK and lateral (key) pinch. Each sets every
   finger's MCP and PIP curl as a fraction of that finger's range (:data:`MCP_MAX`, :data:`PIP_MAX`:
   ulnar fingers flex further) plus jitter, a spread, and a thumb posture.
2. **Couplings**: DIP = ⅔ PIP (the tendon coupling of the distal joints, ± 0.05 rad); the ring finger
   moves with its neighbours (its curl is pulled halfway to the mean of middle and little, which share
   its flexor) and the little finger a fifth of the way to the ring; spreading fades as the fingers
   curl (collateral ligaments tighten in flexion); abduction ranges per finger (:data:`ABDUCTION`).
3. **Thumb contact** for pinch, tripod, OK and lateral: among candidate thumb postures (CMC, MCP, IP,
   drawn within :data:`~handmvnet.synth.poses.LIMITS`) the one whose tip lands closest to the target
   (the index tip; the index/middle tip midpoint; the radial side of the index middle phalanx) is kept,
   by batched forward kinematics of the hand's own skeleton.
4. **Orientation** (:func:`camera_facing_rotation`): the palm turns towards the cameras in 70 % of the
   hands and the back of the hand in 30 %, within an angle drawn half-normally (σ = 45°, at most 80°)
   of the direction to the cameras, and the fingers point not straight at the cameras (a foreshortened
   hand). In 65 % of the hands they also point sideways or up rather than down; the other 35 % may point
   down, as a hand reaching down to grasp something on a table or lifting it from above does.

Every angle is clipped to :data:`~handmvnet.synth.poses.LIMITS` (and the per-finger maxima). No data set
is used: the ranges are those of hand anatomy texts, the weights a guess at what desk captures show.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import poses as P

#: The gestures of the prior and how often each is drawn.
GESTURES = ("relaxed", "open", "spread", "fist", "point", "peace", "thumbs_up", "claw", "power",
            "pinch", "tripod", "ok", "lateral")
GESTURE_WEIGHTS = (0.2, 0.1, 0.06, 0.07, 0.07, 0.04, 0.03, 0.05, 0.08, 0.12, 0.06, 0.05, 0.07)
#: How often a hand's fingers may point down (a hand reaching down to grasp; step 4).
DOWN_PROBABILITY = 0.35
#: Per finger (index, middle, ring, little): the largest MCP and PIP flexion (radians).
MCP_MAX = {"index": 1.45, "middle": 1.55, "ring": 1.6, "little": 1.65}
PIP_MAX = {"index": 1.75, "middle": 1.85, "ring": 1.85, "little": 1.8}
#: Per finger: abduction at full spread (radians, towards its side of the hand; the middle finger
#: moves least).
ABDUCTION = {"index": 0.3, "middle": 0.1, "ring": 0.18, "little": 0.35}
#: Direction of each finger's spreading abduction (positive abduction turns a finger towards the little
#: finger's side, about the palm normal).
_SIDE = {"index": -1.0, "middle": -0.3, "ring": 1.0, "little": 1.0}
LONG_FINGERS = ("index", "middle", "ring", "little")

# Gesture table: per long finger (MCP curl, PIP curl) in [0, 1] of its range (negative MCP = a little
# hyperextension), the spread range, and the thumb (CMC flexion, CMC abduction, MCP, IP) in radians or
# "contact" (solved, step 3). Jitter is added when drawn.
_CURLED, _OPEN = (0.85, 0.9), (0.0, 0.04)
_TABLE: dict[str, dict[str, Any]] = {
    "relaxed": {"fingers": {"index": (0.25, 0.3), "middle": (0.3, 0.36), "ring": (0.36, 0.42),
                            "little": (0.42, 0.48)}, "spread": (0.1, 0.4), "thumb": (0.2, 0.25, 0.2, 0.2)},
    "open": {"fingers": dict.fromkeys(LONG_FINGERS, (-0.05, 0.02)), "spread": (0.0, 0.35),
             "thumb": (0.0, 0.45, 0.05, 0.05)},
    "spread": {"fingers": dict.fromkeys(LONG_FINGERS, (-0.08, 0.0)), "spread": (0.75, 1.0),
               "thumb": (-0.1, 0.7, 0.0, 0.0)},
    "fist": {"fingers": dict.fromkeys(LONG_FINGERS, _CURLED), "spread": (0.0, 0.1),
             "thumb": (0.7, 0.3, 0.6, 0.6)},
    "point": {"fingers": {"index": _OPEN, "middle": _CURLED, "ring": _CURLED, "little": _CURLED},
              "spread": (0.0, 0.3), "thumb": (0.6, 0.35, 0.5, 0.4)},
    "peace": {"fingers": {"index": _OPEN, "middle": _OPEN, "ring": _CURLED, "little": _CURLED},
              "spread": (0.7, 1.0), "thumb": (0.65, 0.35, 0.5, 0.5)},
    "thumbs_up": {"fingers": dict.fromkeys(LONG_FINGERS, _CURLED), "spread": (0.0, 0.1),
                  "thumb": (-0.1, 0.3, 0.0, 0.0)},
    "claw": {"fingers": dict.fromkeys(LONG_FINGERS, (0.1, 0.8)), "spread": (0.3, 0.8),
             "thumb": (0.3, 0.5, 0.4, 0.8)},
    "power": {"fingers": dict.fromkeys(LONG_FINGERS, (0.5, 0.55)), "spread": (0.0, 0.3),
              "thumb": (0.5, 0.6, 0.3, 0.3)},
    "pinch": {"fingers": {"index": (0.45, 0.5), "middle": (0.4, 0.5), "ring": (0.45, 0.55),
                          "little": (0.5, 0.6)}, "spread": (0.0, 0.3), "thumb": "contact"},
    "tripod": {"fingers": {"index": (0.45, 0.5), "middle": (0.45, 0.5), "ring": (0.7, 0.75),
                           "little": (0.75, 0.8)}, "spread": (0.0, 0.2), "thumb": "contact"},
    "ok": {"fingers": {"index": (0.5, 0.55), "middle": (0.1, 0.1), "ring": (0.12, 0.12),
                       "little": (0.15, 0.15)}, "spread": (0.3, 0.7), "thumb": "contact"},
    "lateral": {"fingers": dict.fromkeys(LONG_FINGERS, (0.65, 0.8)), "spread": (0.0, 0.1),
                "thumb": "contact"},
}
#: Thumb candidates tried for a contact gesture (one batch of forward kinematics).
THUMB_CANDIDATES = 96


class PosePrior:
    """Draws finger angles (15, 3) for one hand model (its rest skeleton and anatomical axes).

    ``model`` a hand model (:func:`handmvnet.handmodel.load_hand_model`), ``axes`` its
    :func:`~handmvnet.synth.poses.anatomical_axes`.
    """

    def __init__(self, model: Any, axes: dict[str, np.ndarray]):
        self.model, self.axes = model, axes

    def sample(self, rng: np.random.Generator, bone_scale: np.ndarray, gesture: str | None = None
               ) -> tuple[np.ndarray, str]:
        """Finger angles (15, 3) and the gesture's name, for a hand with bone-length factors
        ``bone_scale`` (20,) (the thumb contact is solved on that skeleton)."""
        name = gesture or str(rng.choice(GESTURES, p=GESTURE_WEIGHTS))
        spec = _TABLE[name]
        curls = {f: np.asarray(spec["fingers"][f], np.float64) + rng.normal(0.0, 0.08, 2)
                 for f in LONG_FINGERS}
        # the ring finger shares its flexor with its neighbours; the little finger follows the ring
        curls["ring"] = 0.5 * curls["ring"] + 0.25 * (curls["middle"] + curls["little"])
        curls["little"] = 0.8 * curls["little"] + 0.2 * curls["ring"]
        spread = rng.uniform(*spec["spread"])
        out = np.zeros((15, 3))
        for f in LONG_FINGERS:
            mcp_c, pip_c = curls[f]
            mcp = np.clip(mcp_c, -0.15, 1.0) * MCP_MAX[f]
            pip = np.clip(pip_c, 0.0, 1.0) * PIP_MAX[f] + 0.03
            dip = 0.67 * pip + rng.normal(0.0, 0.05)
            abd = _SIDE[f] * ABDUCTION[f] * spread * (1.0 - 0.8 * np.clip(mcp_c, 0.0, 1.0))
            abd += rng.normal(0.0, 0.03)
            for level, (flex, ab) in enumerate(((mcp, abd), (pip, 0.0), (dip, 0.0))):
                out[P.FINGER16[f][level] - 1] = (flex, ab, rng.normal(0.0, 0.03))
        if spec["thumb"] == "contact":
            self._thumb_contact(rng, out, name, bone_scale)
        else:
            cmc_f, cmc_a, mcp, ip = np.asarray(spec["thumb"]) + rng.normal(0.0, 0.08, 4)
            k = P.FINGER16["thumb"]
            out[k[0] - 1] = (cmc_f, cmc_a, rng.normal(0.0, 0.05))
            out[k[1] - 1] = (mcp, rng.normal(0.0, 0.03), 0.0)
            out[k[2] - 1] = (ip, 0.0, 0.0)
        return clip_to_limits(out), name

    def _thumb_contact(self, rng: np.random.Generator, angles: np.ndarray, gesture: str,
                       bone_scale: np.ndarray) -> None:
        """Set the thumb of ``angles`` (15, 3) in place to the candidate whose tip lands nearest the
        gesture's target."""
        k = P.FINGER16["thumb"]
        n = THUMB_CANDIDATES
        cand = np.repeat(clip_to_limits(angles)[None], n, 0)
        lim = {level: P.LIMITS[f"thumb_{name}"] for level, name in enumerate(("mcp", "pip", "dip"))}
        cand[:, k[0] - 1, 0] = rng.uniform(0.1, lim[0][0][1], n)
        cand[:, k[0] - 1, 1] = rng.uniform(0.0, lim[0][1][1], n)
        cand[:, k[0] - 1, 2] = rng.uniform(*lim[0][2], n)
        cand[:, k[1] - 1, 0] = rng.uniform(0.0, lim[1][0][1], n)
        cand[:, k[2] - 1, 0] = rng.uniform(0.0, 1.1, n)
        rows = [k[0] - 1, k[1] - 1, k[2] - 1]
        best = cand[self._closest(cand, gesture, bone_scale)]
        fine = np.repeat(best[None], n // 2, 0)  # a second, finer batch around the best
        fine[:, rows] += rng.normal(0.0, 0.08, (n // 2, 3, 3)) * np.array([1.0, 1.0, 0.5])
        fine = clip_to_limits(np.concatenate([best[None], fine]))
        angles[rows] = fine[self._closest(fine, gesture, bone_scale), rows]

    def _closest(self, cand: np.ndarray, gesture: str, bone_scale: np.ndarray) -> int:
        """Index of the candidate (B, 15, 3) whose thumb tip lands nearest the gesture's target."""
        joints = self._joints(cand, bone_scale)  # (B, 21, 3)
        if gesture == "tripod":
            target = 0.5 * (joints[:, 8] + joints[:, 12])
        elif gesture == "lateral":
            target = joints[:, 6] + 0.4 * (joints[:, 7] - joints[:, 6])
        else:
            target = joints[:, 8]
        return int(np.argmin(np.linalg.norm(joints[:, 4] - target, axis=1)))

    def _joints(self, angles: np.ndarray, bone_scale: np.ndarray) -> np.ndarray:
        """MANO21 joints (B, 21, 3) (rest frame, float64) of finger angles (B, 15, 3)."""
        import torch

        from ..handmodel.lbs import forward_kinematics

        dt = self.model.rest_joints.dtype
        rest = self.model.rest_from_bone_scale(torch.from_numpy(np.asarray(bone_scale)[None]).to(dt),
                                               self.model.rest_joints[None])
        rot = torch.from_numpy(P.angles_to_rotations(angles, self.axes)).to(dt)
        with torch.no_grad():
            _, joints = forward_kinematics(rot, rest.expand(len(angles), -1, -1))
        return joints.double().numpy()


def clip_to_limits(angles: np.ndarray) -> np.ndarray:
    """Finger angles (..., 15, 3) clipped to :data:`~handmvnet.synth.poses.LIMITS` and, for the long
    fingers' MCP and PIP flexion, to :data:`MCP_MAX` / :data:`PIP_MAX`."""
    out = np.array(angles, np.float64)
    for f, joints in P.FINGER16.items():
        for level, k in enumerate(joints):
            lim = P.LIMITS[P.level_name(f, level)]
            for c in range(3):
                hi = lim[c][1]
                if c == 0 and f != "thumb" and level < 2:
                    hi = min(hi, (MCP_MAX if level == 0 else PIP_MAX)[f])
                out[..., k - 1, c] = np.clip(out[..., k - 1, c], lim[c][0], hi)
    return out


def camera_facing_rotation(rng: np.random.Generator, axes: dict[str, np.ndarray], towards: np.ndarray,
                           up: np.ndarray | None = None, back_probability: float = 0.3,
                           sigma: float = np.deg2rad(45.0), max_angle: float = np.deg2rad(80.0),
                           tries: int = 8, down_probability: float = DOWN_PROBABILITY) -> np.ndarray:
    """A global rotation (3, 3) of the hand (see the module docstring, step 4).

    ``axes`` the model's anatomical axes (``palm_normal``, ``distal``), ``towards`` (3,) the mean
    direction from the hand to the cameras, ``up`` (3,) the scene's up (default +z). The palm (or, with
    ``back_probability``, the back) turns to within a half-normal angle (``sigma``, at most
    ``max_angle``) of ``towards``; of ``tries`` spins about it, the first whose fingers point neither
    down (distal · up ≥ −0.2; a hand reaching down, with ``down_probability``, may) nor at the cameras
    (distal · towards ≤ 0.7) is kept (else the last).
    """
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, np.float64)
    t = np.asarray(towards, np.float64)
    t = t / np.linalg.norm(t)
    side = -1.0 if rng.random() < back_probability else 1.0
    angle = min(abs(rng.normal(0.0, sigma)), max_angle)
    perp = np.cross(t, rng.normal(size=3))
    perp /= np.linalg.norm(perp)
    want = side * (np.cos(angle) * t + np.sin(angle) * perp)
    align = P.rotation_between(axes["palm_normal"], want)
    lowest = -1.0 if rng.random() < down_probability else -0.2
    distal0 = np.asarray(axes["distal"], np.float64)
    rot = align
    for _ in range(tries):
        rot = P.rodrigues(want, rng.uniform(-np.pi, np.pi)) @ align
        distal = rot @ distal0
        if distal @ up >= lowest and distal @ t <= 0.7:
            break
    return rot
