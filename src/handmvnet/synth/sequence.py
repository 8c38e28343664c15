r"""Motion sequences: hands that move smoothly (with occasional fast motion) in front of a static rig.

A sequence is a continuous trajectory in time of every pose parameter — the 15 finger joints'
(flexion, abduction, twist) angles, the global rotation and the hand's centre — drawn from key poses
of the pose prior and joined by monotone piecewise-cubic (PCHIP) interpolation (:class:`Trajectory`).
Key poses are spaced 0.4–1.2 s apart, or 0.15–0.3 s for a fast movement (20 % of the gaps). The
interpolation passes through every key pose (a fast gap stays fast), its velocity is continuous and its
acceleration bounded, and it never overshoots: between two key poses every parameter stays between their
values, so every interpolated angle stays inside the joint limits the key poses obey. The global rotation
is splined as a quaternion (signs kept continuous, normalised after evaluation), with each key turned
at most :attr:`MotionSettings.slow_turn` (``fast_turn`` in a fast gap) from the previous one.

In the realistic style the forearm follows the hand's turns only half the way, the wrist flexing and
deviating to take the rest (:func:`~handmvnet.synth.scene.following_bend`).

Everything else in a sequence is static: the rig (a random rig is drawn once per sequence), the
lights, the skin, the support surface, each camera's background, exposure and white balance, and the
heading the forearm runs on in where it lies on the table (:func:`~handmvnet.synth.scene.arm_heading`;
an arm's own horizontal direction swings round as it passes pointing straight down, and laid along
it the arm would jump from side to side). Only the sensor noise, blur and JPEG quality change from
frame to frame. Both styles move the same way; the
scene is the style's (:mod:`handmvnet.synth.classic` or :mod:`handmvnet.synth.compose`), without
objects that would have to move with the hand.

Determinism: sequence s draws its trajectory and scene from ``default_rng([seed, SEQ, s])`` and frame k
its sensor effects from ``default_rng([seed, SEQ, s, k])``; a frame is a pure function of (seed, s, k),
so frames render in any order, on any number of workers, and resume like independent samples. The
trajectory is a function of time in seconds: a sequence rendered at another ``fps`` shows the same
motion sampled more or less densely.

In the native format, frame k of sequence s is sample ``s·N + k`` (N frames per sequence) and
``sequences.json`` at the dataset root lists each sequence's sample ids in frame order with the frame
rate (:func:`write_sequences` / :func:`read_sequences`, documented in docs/native_format.md); splits
keep every sequence whole.

Python API::

    from handmvnet.synth.generate import render_sequences
    from handmvnet.synth.sequence import read_sequences
    render_sequences("data/moving", sequences=4, frames=120, fps=30, rig="dexycb", seed=0, workers=2)
    seqs = read_sequences("data/moving")    # {"fps": 30.0, "sequences": {"seq_0000": ["000000", ...]}}
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from . import poses as P

#: The stream tag that separates sequence draws from independent-sample draws of the same seed.
SEQ = 7_340_033
SEQUENCES_FILE = "sequences.json"


@dataclass(frozen=True)
class MotionSettings:
    """How sequences move: key-pose gaps (seconds), how often a gap is fast, how far the hand may turn
    (radians) and travel (metres) between key poses in a slow and in a fast gap, and how much a key
    pose moves towards a fresh draw of the prior (``blend`` range; 1 = a fully new pose)."""

    slow_gap: tuple[float, float] = (0.4, 1.2)
    fast_gap: tuple[float, float] = (0.15, 0.3)
    fast_probability: float = 0.2
    slow_turn: float = 0.7
    fast_turn: float = 1.2
    slow_travel: float = 0.05
    fast_travel: float = 0.15
    blend: tuple[float, float] = (0.35, 1.0)


def _slerp_limited(r_from: np.ndarray, r_to: np.ndarray, max_angle: float) -> np.ndarray:
    """``r_to`` if it is within ``max_angle`` of ``r_from``, else the rotation that far along the geodesic."""
    from ..geometry.rotations import matrix_to_rotvec, rotvec_to_matrix

    delta = matrix_to_rotvec(r_to @ r_from.T)
    angle = float(np.linalg.norm(delta))
    if angle <= max_angle:
        return r_to
    return rotvec_to_matrix(delta * (max_angle / angle)) @ r_from


class Trajectory:
    """A smooth hand trajectory: key poses at ``times`` (K,) seconds joined by PCHIP interpolation.

    ``angles`` (K, 15, 3) radians, ``rotations`` (K, 3, 3) global rotations (model frame → world),
    ``centres`` (K, 3) world metres (the mean of the 21 joints), ``bone_scale`` (20,) fixed for the
    sequence. :meth:`at` evaluates the spline at any time in ``[start, end]``.
    """

    def __init__(self, times: np.ndarray, angles: np.ndarray, rotations: np.ndarray, centres: np.ndarray,
                 bone_scale: np.ndarray):
        import torch
        from scipy.interpolate import PchipInterpolator

        from ..geometry.rotations import matrix_to_quaternion

        times = np.asarray(times, np.float64)
        k = len(times)
        if k < 4:
            raise ValueError("a trajectory needs at least 4 key poses")
        quats = matrix_to_quaternion(torch.from_numpy(np.asarray(rotations, np.float64))).numpy()
        for i in range(1, k):  # q and -q are one rotation: keep neighbours on the same side
            if quats[i] @ quats[i - 1] < 0:
                quats[i] = -quats[i]
        control = np.concatenate([np.asarray(angles, np.float64).reshape(k, 45), quats,
                                  np.asarray(centres, np.float64)], 1)  # (K, 52)
        self.spline = PchipInterpolator(times, control, axis=0)
        self.times = times
        self.bone_scale = np.asarray(bone_scale, np.float64)
        # start inside, so that the first frame is not always a key pose at rest
        self.start, self.end = float(times[1]), float(times[-2])

    def at(self, t: float | np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Angles (..., 15, 3), global rotations (..., 3, 3) and centres (..., 3) at times ``t`` seconds."""
        import torch

        from ..geometry.rotations import quaternion_to_matrix

        t = np.asarray(t, np.float64)
        if np.any(t < self.times[0] - 1e-9) or np.any(t > self.times[-1] + 1e-9):
            raise ValueError(f"time outside the trajectory [{self.times[0]:.3f}, {self.times[-1]:.3f}] s")
        x = self.spline(np.clip(t, self.times[0], self.times[-1]))
        angles = x[..., :45].reshape(*t.shape, 15, 3)
        rot = quaternion_to_matrix(torch.from_numpy(np.ascontiguousarray(x[..., 45:49]))).numpy()
        return angles, rot, x[..., 49:52]


def sample_trajectory(gen: Any, rng: np.random.Generator, rig: Any, duration: float,
                      settings: MotionSettings = MotionSettings()) -> Trajectory:
    """Key poses from the pose prior covering ``duration`` seconds (plus one gap at each end), placed in
    view of ``rig`` by the generator's placement rule, as a :class:`Trajectory`.

    ``gen`` a :class:`~handmvnet.synth.generate.SampleGenerator` (its hand model, anatomical axes and
    placement).
    """
    from .rigs import TARGET

    centres_cam = rig.camera_centres()
    towards = (centres_cam - TARGET).mean(0)
    if np.linalg.norm(towards) < 1e-3:
        towards = np.array([0.0, 0.0, 1.0])
    scale, bones = P.sample_bone_scale(rng)
    bone_scale = bones * scale
    times, angles, rots, centres = [], [], [], []
    t = 0.0
    while len(times) < 4 or times[-2] < times[1] + duration:
        fresh, glob = gen.free_pose(rng, towards, bone_scale)
        fast = bool(times) and rng.random() < settings.fast_probability
        if times:
            gap = rng.uniform(*(settings.fast_gap if fast else settings.slow_gap))
            t += gap
            lam = rng.uniform(*settings.blend)
            fresh = angles[-1] + lam * (fresh - angles[-1])  # convex: stays within the limits
            glob = _slerp_limited(rots[-1], glob, settings.fast_turn if fast else settings.slow_turn)
        verts, joints = pose_hand(gen, fresh, glob, bone_scale)
        centre = joints.mean(0)
        _, placed = gen._place(rng, rig, verts - centre, joints - centre, gen.placement.spread)
        c = placed.mean(0)
        if centres:
            step = c - centres[-1]
            n = float(np.linalg.norm(step))
            reach = settings.fast_travel if fast else settings.slow_travel
            if n > reach:
                c = centres[-1] + step * (reach / n)
        times.append(t)
        angles.append(fresh)
        rots.append(glob)
        centres.append(c)
    return Trajectory(np.array(times), np.stack(angles), np.stack(rots), np.stack(centres), bone_scale)


def pose_hand(gen: Any, angles: np.ndarray, rotation: np.ndarray, bone_scale: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (..., N, 3) and joints (..., 21, 3) (model frame, float64) of the generator's hand model
    posed by finger ``angles`` (..., 15, 3), global ``rotation`` (..., 3, 3) and ``bone_scale`` (20,)."""
    import torch

    angles = np.asarray(angles, np.float64)
    batch = angles.shape[:-2]
    rot = P.angles_to_rotations(angles.reshape(-1, 15, 3), gen.axes)  # (B, 16, 3, 3)
    rot[:, 0] = np.asarray(rotation, np.float64).reshape(-1, 3, 3)
    dt = gen.model.rest_joints.dtype
    scale = np.broadcast_to(np.asarray(bone_scale, np.float64), (len(rot), 20))
    with torch.no_grad():
        out = gen.model(torch.from_numpy(rot).to(dt), bone_scale=torch.from_numpy(scale.copy()).to(dt))
    verts, joints = out.vertices.double().numpy(), out.joints.double().numpy()
    return verts.reshape(*batch, -1, 3), joints.reshape(*batch, 21, 3)


def frame_joints(gen: Any, sequence: int, times: np.ndarray) -> np.ndarray:
    """World joints (T, 21, 3) of sequence ``sequence`` at ``times`` (T,) seconds after its first frame
    (no rendering): what the frames' ``joints_world`` hold, for checks and trackers' ground truth."""
    seq = _sequence(gen, sequence)
    times = np.asarray(times, np.float64)
    chunks = np.array_split(times, -(-len(times) // 64))  # batched posing, bounded memory
    out = [_hand_at(gen, seq, seq["trajectory"].start + chunk)[1] for chunk in chunks]
    return gen.placement.to_world(np.concatenate(out))


def _hand_at(gen: Any, seq: dict[str, Any], t: float | np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices (..., N, 3), joints (..., 21, 3) scene metres and palm normals (..., 3) at time(s) ``t``."""
    traj: Trajectory = seq["trajectory"]
    angles, rot, centre = traj.at(t)
    verts, joints = pose_hand(gen, angles, rot, traj.bone_scale)
    shift = centre - joints.mean(-2)
    return verts + shift[..., None, :], joints + shift[..., None, :], rot @ gen.axes["palm_normal"]


def _sequence(gen: Any, s: int) -> dict[str, Any]:
    """The static part of sequence ``s`` (rig, trajectory, scene), cached on the generator."""
    cache = gen.__dict__.setdefault("_sequence_cache", {})
    if s in cache:
        return cache[s]
    from . import classic
    from . import scene as S
    from .compose import sample_skin

    cfg = gen.config
    realistic = cfg.style == "realistic"
    rng = np.random.default_rng([cfg.seed, SEQ, s])
    rig = gen.placement.scene_rig(gen.rig_for(rng))  # the scene frame (z up), as for independent samples
    duration = (cfg.sequence_frames - 1) / cfg.fps
    traj = sample_trajectory(gen, rng, rig, duration)
    lighting = S.sample_lighting(rng) if realistic else classic.sample_lighting(rng)
    skin = sample_skin(gen, rng) if realistic else classic.sample_skin(rng)
    angles0, rot0, centre0 = traj.at(traj.start)
    bend = heading = None
    if realistic:
        bend = S.choose_forearm_bend(rng, rot0, _hand_at(gen, {"trajectory": traj}, traj.start)[1][0],
                                     rig.camera_centres(), cfg.side)
        # one direction for the arm on the table through the sequence: the arm's own swings round when
        # it points down into the table, and the laid arm would jump from side to side
        rots = traj.at(np.linspace(traj.start, traj.start + duration, 33))[1]
        heading = S.arm_heading(np.stack([S.forearm_axis(r, S.following_bend(r, rot0, bend, cfg.side),
                                                         cfg.side) for r in rots]),
                                centre0 - rig.camera_centres().mean(0))
    sleeve = S.sample_sleeve(rng, cfg.sleeve_probability) if realistic else None
    # the support surface sits under the lowest point the hand reaches during the sequence
    lowest = float(_hand_at(gen, {"trajectory": traj}, np.linspace(traj.start, traj.start + duration, 9)
                            )[0][..., 2].min())
    table = None
    if rng.random() < cfg.table_probability:
        height = lowest - rng.uniform(0.003, 0.08)
        if (rig.camera_centres()[:, 2] > height + 0.05).all():
            table = (S.table_plane(rng, height, centre=centre0) if realistic
                     else classic.table_plane(rng, height))
    backgrounds = [gen.background(rng, (int(w), int(h))) for w, h in rig.image_size]
    if realistic:  # (white balance, metering target, focus and noise level) per camera
        cameras = [(S.white_balance(rng, lighting), S.metering_target(rng), S.sample_optics(rng))
                   for _ in range(rig.num_views)]
    else:  # exposure × white balance per camera, as apply_sensor draws them
        cameras = [rng.uniform(0.75, 1.25) * rng.uniform(0.92, 1.08, 3) for _ in range(rig.num_views)]
    if len(cache) >= 2:  # frames arrive roughly in order: keep the current and the previous sequence
        cache.pop(next(iter(cache)))
    cache[s] = {"rig": rig, "trajectory": traj, "lighting": lighting, "skin": skin, "table": table,
                "rotation0": rot0, "bend": bend, "arm_heading": heading, "sleeve": sleeve,
                "backgrounds": backgrounds, "cameras": cameras}
    return cache[s]


def frame_scene(gen: Any, index: int
                ) -> tuple[dict[str, Any], np.ndarray, np.ndarray, list[Any], np.random.Generator]:
    """What sample ``index`` = frame k of sequence s (``index = s·N + k``) shows, before rendering:
    the sequence's static part (:func:`_sequence`), the frame's joints (21, 3) and vertices (N, 3)
    scene metres, its scene objects (the hand first, then its forearm) and its random stream (left
    for the sensor effects)."""
    from . import classic
    from .compose import compose_scene

    cfg = gen.config
    s, k = divmod(int(index), cfg.sequence_frames)
    seq = _sequence(gen, s)
    t = seq["trajectory"].start + k / cfg.fps
    verts, joints, palm = _hand_at(gen, seq, t)
    rotation = seq["trajectory"].at(t)[1]
    rng = np.random.default_rng([cfg.seed, SEQ, s, k])
    if cfg.style == "realistic":
        from . import scene as S

        bend = S.following_bend(rotation, seq["rotation0"], seq["bend"], cfg.side)
        objects, _ = compose_scene(gen, rng, seq["rig"], verts, joints, rotation, palm,
                                   lighting=seq["lighting"], skin=seq["skin"], bend=bend,
                                   table=seq["table"] or False, occluders=False, sleeve=seq["sleeve"],
                                   arm_heading=seq["arm_heading"])
    else:
        objects, _ = classic.compose_scene(gen, rng, seq["rig"], verts, joints, palm,
                                           lighting=seq["lighting"], skin=seq["skin"],
                                           table=seq["table"] or False, occluders=False)
    return seq, joints, verts, objects, rng


def make_frame(gen: Any, index: int) -> Any:
    """Sample ``index`` = frame k of sequence s (``index = s·N + k``) as a GeneratedSample."""
    seq, joints, verts, objects, rng = frame_scene(gen, index)
    return gen.render_sample(rng, seq["rig"], objects, seq["lighting"], joints, verts,
                             backgrounds=seq["backgrounds"], camera_settings=seq["cameras"])


# --------------------------------------------------------------------------------------- on disk
def sequence_name(s: int) -> str:
    return f"seq_{s:04d}"


def sequence_layout(samples: int, frames: int) -> dict[str, list[int]]:
    """{sequence name: sample indices in frame order} for ``samples`` frames in sequences of ``frames``
    (the last one shorter when ``frames`` does not divide ``samples``)."""
    out: dict[str, list[int]] = {}
    for s in range(-(-samples // frames)):
        out[sequence_name(s)] = list(range(s * frames, min((s + 1) * frames, samples)))
    return out


def write_sequences(root: str | Path, layout: dict[str, list[int]], fps: float) -> Path:
    """Write ``root/sequences.json``: ``{"fps": F, "sequences": {name: [sample ids in frame order]}}``."""
    from ..data.native import sample_id

    path = Path(root) / SEQUENCES_FILE
    body = {"fps": float(fps), "sequences": {n: [sample_id(i) for i in ids] for n, ids in layout.items()}}
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(body, indent=1))
    os.replace(tmp, path)
    return path


def read_sequences(root: str | Path) -> dict[str, Any] | None:
    """``root/sequences.json`` checked (``fps`` > 0, each sequence a list of sample ids), or None for a
    dataset without sequences. Frame k of a sequence was captured at k / fps seconds."""
    from ..data.native import sample_id
    from ..errors import DatasetError

    path = Path(root) / SEQUENCES_FILE
    if not path.is_file():
        return None
    try:
        body = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"cannot read the sequences file ({e})", path) from None
    fps = body.get("fps") if isinstance(body, dict) else None
    seqs = body.get("sequences") if isinstance(body, dict) else None
    if not isinstance(fps, (int, float)) or fps <= 0 or not isinstance(seqs, dict):
        raise DatasetError("a sequences file needs 'fps' > 0 and a 'sequences' object", path)
    for name, ids in seqs.items():
        if not isinstance(ids, list) or not all(isinstance(i, (str, int)) for i in ids):
            raise DatasetError(f"sequence '{name}' must be a list of sample ids", path)
    return {"fps": float(fps), "sequences": {n: [sample_id(i) for i in ids] for n, ids in seqs.items()}}


def split_sequences(layout: dict[str, list[int]], fractions: tuple[float, float, float], seed: int
                    ) -> dict[str, list[int]]:
    """Train/val/test sample indices with every sequence whole in one split (a seeded shuffle of the
    sequences, :func:`handmvnet.data.native.split_ids`)."""
    from ..data.native import split_ids

    names = list(layout)
    by_seq = split_ids(range(len(names)), fractions, seed=seed)
    return {part: [i for sid in ids for i in layout[names[int(sid)]]] for part, ids in by_seq.items()}
