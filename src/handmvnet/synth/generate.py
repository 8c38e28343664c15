r"""Synthetic multi-view dataset generation: one sample = one posed hand in one scene seen by V cameras.

Determinism: sample ``i`` draws everything (rig when random, pose, scene, per-view backgrounds and
sensor effects) from ``numpy.random.default_rng([seed, i])`` and nothing else, so the output does not
depend on the number of workers, on their scheduling or on resuming. Workers are separate processes
(``spawn``), each with its own EGL context and hand model.

Ground truth comes from the rendered geometry:

* ``joints_2d`` (V, 21, 2): the 3D joints projected through each camera with its distortion
  (:func:`handmvnet.geometry.projection.project_points`), the same model the images are warped with;
* ``joints_vis`` (V, 21) — :func:`joint_visibility`: a joint is visible in a view when its projection
  lies inside the image, it is in front of the camera, and within the 3×3 pixels around its projection
  the nearest rendered surface is the hand at a depth no more than the joint's tolerance in front of the
  joint (:data:`VIS_TOLERANCE`: joints lie inside the skin, up to ~2.5 cm deep at the wrist). So a joint
  hidden by an occluder or by another part of the hand (self-occlusion) is invisible, and a visible
  joint always has hand-mask pixels next to it;
* masks: hand pixels (object id 1) of the final image; depth is the camera-frame z.

Placement: with a preset or a random rig the hand floats near :data:`~handmvnet.synth.rigs.TARGET`;
with a rig file it goes where that rig's cameras look (:func:`~handmvnet.synth.rigs.rig_placement`,
or ``target`` / ``spread`` given), and the scene is built in the synthetic z-up frame and mapped into
the rig's world frame. Each sample reports how many views see the whole hand (all 21 joints in front
of the camera and inside the image).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import InputError
from ..geometry import crops
from . import classic
from . import poses as P
from . import scene as S
from .compose import compose_scene, shadow_sphere
from .renderer import HAND_ID, OCCLUDER_ID, Renderer, RenderOutput
from .rigs import (
    PRESETS,
    SPREAD,
    TARGET,
    Placement,
    SynthRig,
    default_placement,
    load_rig,
    random_rig,
    rig_placement,
)

#: The looks :class:`SynthConfig` ``style`` accepts (``--style``).
STYLES = ("classic", "realistic")
#: Per-joint visibility tolerance (metres): how far in front of a joint the hand surface may be.
VIS_TOLERANCE = np.array([0.025] + [0.02, 0.015, 0.015, 0.012] + [0.02, 0.015, 0.015, 0.012] * 4)


@dataclass
class SynthConfig:
    """Everything that determines a synthetic dataset (stored in meta.json under ``"synth"``).

    ``rig`` a preset name, ``random`` or a rig file path; ``num_views`` V for random rigs;
    ``image_size`` (W, H) or None for the rig's own; ``poses`` an ``.npz`` with ``joints`` (N, 21, 3)
    metres or None for the pose prior; ``backgrounds`` a folder of images or None; ``target`` (3,)
    rig-world metres and ``spread`` (m) the hand placement (None: derived from the rig, see the module
    docstring; a random rig takes ``spread`` only); ``sequence_frames`` N > 0 makes sample ``s·N + k``
    frame k of motion sequence s, at ``fps`` frames per second. ``style`` (:data:`STYLES`):
    ``realistic`` (the default) renders the forearm, creases and nails, measured skin albedos,
    shadow-casting lights, ambient occlusion, auto exposure / white balance, grasped objects,
    photographs and rooms behind the hand and the anatomical pose prior (:mod:`handmvnet.synth.compose`);
    ``classic``, the default of earlier versions, renders what they rendered for a seed (a hand without
    forearm, unshadowed lights, floating primitives, :mod:`handmvnet.synth.classic`), a third faster.
    """

    rig: str = "dexycb"
    rig_units: str | float | None = None
    num_views: int = 4
    image_size: tuple[int, int] | None = None
    seed: int = 0
    image_format: str = "jpg"
    poses: str | None = None
    backgrounds: str | None = None
    side: str = "right"
    occluder_probability: float = 0.5
    table_probability: float = 0.6
    #: realistic style: how often the forearm is in a sleeve (:func:`handmvnet.synth.scene.sample_sleeve`)
    sleeve_probability: float = 0.0
    #: realistic style: the share of free hands (not grasping) posed by the classic style's wider
    #: sampler (:func:`handmvnet.synth.poses.sample_angles`, :func:`~handmvnet.synth.poses.facing_rotation`)
    #: instead of the prior's gestures: more varied fingers and orientations for training sets
    wide_poses: float = 0.0
    store_vertices: bool = True
    store_masks: bool = True
    store_depth: bool = False
    #: frames per motion sequence (0 = independent samples); see :mod:`handmvnet.synth.sequence`
    sequence_frames: int = 0
    fps: float = 30.0
    style: str = "realistic"
    extra: dict[str, Any] = field(default_factory=dict)
    target: tuple[float, float, float] | None = None
    spread: float | None = None

    def fingerprint(self) -> dict[str, Any]:
        """The JSON-able settings that must match when resuming. Settings added later are left out at
        the values they had before they existed (placement keys when not given, the style when classic,
        the sequence keys for independent samples, sleeves and wide poses when off), so a folder written
        before they existed resumes with the same settings: it renders the same samples."""
        d = asdict(self)
        d["image_size"] = list(self.image_size) if self.image_size else None
        for key in ("target", "spread"):
            if d[key] is None:
                del d[key]
        if d.get("target") is not None:
            d["target"] = [float(x) for x in d["target"]]
        if self.style == "classic":
            del d["style"]
        if self.sequence_frames == 0:
            del d["sequence_frames"], d["fps"]
        if self.sleeve_probability == 0:
            del d["sleeve_probability"]
        if self.wide_poses == 0:
            del d["wide_poses"]
        return d


@dataclass
class GeneratedSample:
    """One generated sample, ready for :meth:`NativeWriter.write_sample`."""

    images: list[bytes | np.ndarray]
    joints_world: np.ndarray
    joints_2d: np.ndarray
    joints_vis: np.ndarray
    cameras: dict[str, np.ndarray] | None
    boxes: np.ndarray
    vertices_world: np.ndarray | None
    masks: list[np.ndarray] | None
    depth: list[np.ndarray] = field(default_factory=list)
    #: the objects' visible pixels per view (held, standing and floating objects), with the masks
    object_masks: list[np.ndarray] | None = None
    #: how many views see the whole hand (all joints in front of the camera and inside the image)
    hand_views: int = 0


# ---------------------------------------------------------------------------------------------- labels
def project(rig: SynthRig, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (V, N, 2) of world points (N, 3) through every camera, with distortion, and their
    camera-frame depths (V, N)."""
    import torch

    from ..geometry.projection import project_points, transform_points

    cfw = torch.from_numpy(np.asarray(rig.cam_from_world, np.float64))
    pts = torch.from_numpy(np.asarray(points_world, np.float64))[None].expand(rig.num_views, -1, -1)
    cam = transform_points(cfw, pts)  # (V, N, 3)
    uv = project_points(cam, torch.from_numpy(rig.intrinsics.astype(np.float64)),
                        torch.from_numpy(rig.dist.astype(np.float64)))
    return uv.numpy(), cam[..., 2].numpy()


def inside_image(uv: np.ndarray, z: np.ndarray, image_size: np.ndarray) -> np.ndarray:
    """(V, N) bool: points (V, N, 2) px with camera depth ``z`` (V, N) m > 0 that lie inside their
    view's image (``image_size`` (V, 2) [W, H]; :func:`handmvnet.geometry.crops.inside`, as the native
    reader's ``labelled_inside``)."""
    return (z > 0) & crops.inside(uv, np.asarray(image_size, np.float64)[:, None, :])


def joint_visibility(joints_2d: np.ndarray, joint_depth: np.ndarray, ids: np.ndarray, depth: np.ndarray,
                     tolerance: np.ndarray = VIS_TOLERANCE, near: float = 0.02) -> np.ndarray:
    """(J,) bool visibility of joints in one view (the rule in the module docstring).

    ``joints_2d`` (J, 2) px; ``joint_depth`` (J,) camera z metres; ``ids`` (H, W) object ids and
    ``depth`` (H, W) metres of the rendered view; ``tolerance`` (J,) metres.
    """
    h, w = ids.shape
    uv = np.asarray(joints_2d, np.float64)
    z = np.asarray(joint_depth, np.float64)
    inside = crops.inside(uv, (w, h)) & (z > near)
    # the 3×3 window around each joint's pixel (rounded half to even, as Python's round), cut at the border
    step = np.array([-1, 0, 1])
    rows = np.clip(np.round(uv[:, 1]).astype(np.int64)[:, None, None] + step[None, :, None], 0, h - 1)
    cols = np.clip(np.round(uv[:, 0]).astype(np.int64)[:, None, None] + step[None, None, :], 0, w - 1)
    limit = (z - np.broadcast_to(np.asarray(tolerance, np.float64), z.shape))[:, None, None]
    hand = (ids[rows, cols] == HAND_ID) & (depth[rows, cols] >= limit)  # (J, 3, 3)
    return inside & hand.any((1, 2))


def _over(out: RenderOutput, background: np.ndarray) -> np.ndarray:
    """The rendered objects of ``out`` over ``background`` (H, W, 3) uint8, which is overwritten."""
    return cv2.copyTo(out.color, out.ids, np.ascontiguousarray(background, np.uint8))


def _antialias(color: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Soften the one-pixel staircase along object silhouettes (the rasteriser draws no AA)."""
    edges = cv2.morphologyEx(ids, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8))  # > 0 on edges
    if not edges.any():
        return color
    soft = cv2.GaussianBlur(color, (3, 3), 0.7)
    return cv2.copyTo(soft, edges, color.copy())


# ------------------------------------------------------------------------------------------ generator
class SampleGenerator:
    """Makes samples of one :class:`SynthConfig` (owns a renderer and a hand model; one per process)."""

    def __init__(self, config: SynthConfig, renderer: Renderer | None = None):
        import torch

        from ..handmodel import load_hand_model

        if config.style not in STYLES:
            raise InputError(f"unknown style '{config.style}' (expected one of {', '.join(STYLES)})")
        self.config = config
        self.fixed_rig = load_rig(config.rig, config.rig_units)
        if self.fixed_rig is not None and config.image_size is not None:
            self.fixed_rig = self.fixed_rig.resized(tuple(config.image_size))
        self.placement = placement_for(config, self.fixed_rig)
        self.model = load_hand_model("open", side=config.side)
        self.rest_joints = self.model.rest_joints.detach().cpu().numpy().astype(np.float64)
        self.rest_vertices = self.model.template_vertices.detach().cpu().numpy().astype(np.float64)
        self.faces = self.model.faces.detach().cpu().numpy().astype(np.int64)
        self.axes = P.anatomical_axes(self.rest_joints, config.side)
        self.poses = load_poses(config.poses) if config.poses else None
        self.backgrounds = S.list_background_images(config.backgrounds)
        self.renderer = renderer or Renderer()
        self._torch = torch
        #: the grasped object of the last pose (:meth:`_pose_hand`), or None
        self.held = None
        #: seconds spent in :meth:`Renderer.render` (rasterising, read-back, distortion warp), for benchmarks
        self.render_seconds = 0.0

    @property
    def num_views(self) -> int:
        return self.fixed_rig.num_views if self.fixed_rig is not None else self.config.num_views

    def rig_for(self, rng: np.random.Generator) -> SynthRig:
        if self.fixed_rig is not None:
            return self.fixed_rig
        return random_rig(rng, self.config.num_views, tuple(self.config.image_size or (640, 480)))

    # -- the hand ----------------------------------------------------------------------------------
    def _pose_hand(self, rng: np.random.Generator, index: int, towards: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Vertices (N, 3), joints (21, 3) in a model-like frame centred at the origin, the palm
        normal (3,) and the hand's global rotation (3, 3) in that frame. Sets :attr:`held`, the
        grasped object of the pose (hand rest frame, :mod:`handmvnet.synth.grasp`) or None."""
        torch = self._torch
        self.held = None
        if self.poses is not None:
            from ..handmodel.ik import joints_to_mesh

            given = self.poses[index % len(self.poses)]
            with torch.no_grad():
                target = torch.from_numpy(given[None]).to(self.model.rest_joints.dtype)
                out = joints_to_mesh(self.model, target)
            verts = out.vertices[0].double().numpy()
            joints = given.astype(np.float64)
            glob = out.rotations[0, 0].double().numpy()
            palm = glob @ self.axes["palm_normal"]
            # turn the whole given hand to face the cameras like the prior's hands
            turn = P.facing_rotation(rng, palm, towards)
            centre = joints.mean(0)
            return (verts - centre) @ turn.T, (joints - centre) @ turn.T, turn @ palm, turn @ glob
        if self.config.style == "classic":  # the classic draw order: angles, global rotation, bones
            angles = P.angles_to_array(P.sample_angles(rng))
            glob = P.facing_rotation(rng, self.axes["palm_normal"], towards)
            scale, bones = P.sample_bone_scale(rng)
        else:
            scale, bones = P.sample_bone_scale(rng)
            angles, glob, self.held = self._realistic_pose(rng, towards, bones * scale)
        rot = P.angles_to_rotations(angles, self.axes)
        rot[0] = glob
        with torch.no_grad():
            dt = self.model.rest_joints.dtype
            out = self.model(torch.from_numpy(rot[None]).to(dt),
                             bone_scale=torch.from_numpy(bones[None] * scale).to(dt))
        verts = out.vertices[0].double().numpy()
        joints = out.joints[0].double().numpy()
        centre = joints.mean(0)
        return verts - centre, joints - centre, glob @ self.axes["palm_normal"], glob

    def free_pose(self, rng: np.random.Generator, towards: np.ndarray, bone_scale: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """Finger angles (15, 3) and a global rotation (3, 3) of the style's pose prior, holding nothing
        (motion sequences join such poses), the palm turned towards ``towards`` (3,) mostly, for a hand
        with bone-length factors ``bone_scale`` (20,). In the realistic style a share ``wide_poses`` of
        them come from the classic style's sampler."""
        wide = self.config.wide_poses
        if self.config.style == "classic" or (wide > 0 and rng.random() < wide):
            angles = P.angles_to_array(P.sample_angles(rng))
            return angles, P.facing_rotation(rng, self.axes["palm_normal"], towards)
        from .prior import camera_facing_rotation

        angles, _ = self.prior.sample(rng, bone_scale)
        return angles, camera_facing_rotation(rng, self.axes, towards)

    def _realistic_pose(self, rng: np.random.Generator, towards: np.ndarray, bone_scale: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, Any]:
        """Finger angles (15, 3), global rotation (3, 3) and held object (or None) of the realistic
        style: a grasp of an object with probability ``occluder_probability``, else a gesture of the
        prior (:mod:`handmvnet.synth.prior`)."""
        from .prior import camera_facing_rotation

        if rng.random() < self.config.occluder_probability:  # a grasp of an object that is there
            from .grasp import sample_grasp

            angles, held = sample_grasp(rng, self.model, self.axes, bone_scale)
            if angles is not None:
                return angles, camera_facing_rotation(rng, self.axes, towards), held
        return (*self.free_pose(rng, towards, bone_scale), None)

    @property
    def prior(self) -> Any:
        """The realistic style's :class:`~handmvnet.synth.prior.PosePrior` of this hand model."""
        if self.__dict__.get("_prior") is None:
            from .prior import PosePrior

            self._prior = PosePrior(self.model, self.axes)
        return self._prior

    def _place(self, rng: np.random.Generator, rig: SynthRig, verts: np.ndarray, joints: np.ndarray,
               spread: float) -> tuple[np.ndarray, np.ndarray]:
        """Translate the hand near :data:`TARGET` (up to ``spread`` m off per axis, scene frame) so that
        at least 75 % of the cameras see all joints at least 5 % of the image size inside the border
        (the best of 6 tries, the last one at the target itself)."""
        need = int(np.ceil(0.75 * rig.num_views))
        best, best_count = None, -1
        for attempt in range(6):
            jitter = rng.uniform(-spread, spread, 3) * (1 - attempt / 5)
            t = TARGET + jitter
            uv, z = project(rig, joints + t)
            w, h = rig.image_size[:, 0:1], rig.image_size[:, 1:2]
            mx, my = 0.05 * w, 0.05 * h  # keep joints off the border
            inside = ((z > 0.05) & (uv[..., 0] >= mx) & (uv[..., 0] <= w - 1 - mx) & (uv[..., 1] >= my)
                      & (uv[..., 1] <= h - 1 - my))
            count = int(inside.all(1).sum())
            if count > best_count:
                best, best_count = t, count
            if count >= need:
                break
        return verts + best, joints + best

    # -- one sample --------------------------------------------------------------------------------
    def compose(self, index: int) -> tuple[np.random.Generator, SynthRig, list, S.Lighting, np.ndarray,
                                           np.ndarray]:
        """The scene of independent sample ``index`` before rendering: its generator (to draw the
        per-view effects from next), rig (extrinsics from the scene frame, :attr:`placement`), objects
        (the hand first), lights, joints (21, 3) and vertices (N, 3), scene-frame metres."""
        cfg = self.config
        rng = np.random.default_rng([cfg.seed, index])
        world_rig = self.rig_for(rng)
        rig = self.placement.scene_rig(world_rig)  # everything below is in the scene frame (z up)
        centres = rig.camera_centres()
        towards = (centres - TARGET).mean(0)
        if np.linalg.norm(towards) < 1e-3:
            towards = np.array([0.0, 0.0, 1.0])
        verts, joints, palm, rotation = self._pose_hand(rng, index, towards)
        verts, joints = self._place(rng, rig, verts, joints, self.placement.spread)
        if cfg.style == "classic":
            objects, lighting = classic.compose_scene(self, rng, rig, verts, joints, palm)
        else:
            objects, lighting = compose_scene(self, rng, rig, verts, joints, rotation, palm, held=self.held)
        return rng, rig, objects, lighting, joints, verts

    def make(self, index: int) -> GeneratedSample:
        """Generate sample ``index`` (a pure function of the config's seed and ``index``)."""
        if self.config.sequence_frames > 0:
            from .sequence import make_frame

            return make_frame(self, index)
        rng, rig, objects, lighting, joints, verts = self.compose(index)
        return self.render_sample(rng, rig, objects, lighting, joints, verts)

    def render_sample(self, rng: np.random.Generator, rig: SynthRig, objects: list, lighting: S.Lighting,
                      joints: np.ndarray, verts: np.ndarray, backgrounds: list[np.ndarray] | None = None,
                      camera_settings: list | None = None) -> GeneratedSample:
        """Render ``objects`` (the hand first) through every camera of ``rig`` and label the views.

        ``rig`` with its extrinsics from the scene frame, ``joints`` (21, 3) and ``verts`` (N, 3) scene
        metres (the labels are mapped into the rig's world frame by :attr:`placement`); ``backgrounds``
        V images (H, W, 3) uint8 to put behind the scene (None: drawn from ``rng`` per view);
        ``camera_settings`` V cameras' fixed settings (None: drawn per view): realistic, (white-balance
        gains (3,), auto-exposure target level, (point spread, noise σ) from
        :func:`~handmvnet.synth.scene.sample_optics`); classic, exposure × white-balance gains (3,). The
        other sensor effects and the JPEG
        quality are drawn from ``rng``. In the realistic style the first lights cast shadows.
        """
        cfg = self.config
        realistic = cfg.style == "realistic"
        uv, zj = project(rig, joints)
        uploaded = self.renderer.upload(objects)
        images, masks, object_px, depths, vis = [], [], [], [], []
        try:
            shadows = None
            if realistic:
                start = time.perf_counter()
                shadows = self.renderer.shadow_maps(uploaded, lighting, *shadow_sphere(objects))
                self.render_seconds += time.perf_counter() - start
            for v in range(rig.num_views):
                size = (int(rig.image_size[v, 0]), int(rig.image_size[v, 1]))
                start = time.perf_counter()
                out: RenderOutput = self.renderer.render(uploaded, rig.intrinsics[v], rig.dist[v],
                                                         rig.cam_from_world[v], size, lighting, shadows)
                self.render_seconds += time.perf_counter() - start
                bg = backgrounds[v] if backgrounds is not None else self.background(rng, size)
                fixed = None if camera_settings is None else camera_settings[v]
                if realistic:
                    color = _over(out, S.tint(bg, lighting))
                    wb, target, optics = fixed or (S.white_balance(rng, lighting), S.metering_target(rng),
                                                   None)
                    img = S.apply_camera(rng, _antialias(color, out.ids), wb * S.auto_exposure(color, target),
                                         optics)
                else:  # fixed None: apply_sensor draws the gain
                    color = _over(out, bg.copy())
                    img = S.apply_sensor(rng, _antialias(color, out.ids), fixed)
                images.append(self._encode(rng, img))
                masks.append(out.ids == HAND_ID)
                object_px.append(out.ids == OCCLUDER_ID)
                depths.append(out.depth)
                vis.append(joint_visibility(uv[v], zj[v], out.ids, out.depth))
        finally:
            self.renderer.release(uploaded)
        boxes = _boxes(uv)
        hand_views = int(inside_image(uv, zj, rig.image_size).all(1).sum())
        joints, verts = self.placement.to_world(joints), self.placement.to_world(verts)
        return GeneratedSample(
            images=images, joints_world=joints.astype(np.float32), joints_2d=uv.astype(np.float32),
            joints_vis=np.stack(vis).astype(np.uint8),
            # a random rig is drawn in the scene frame (its placement is the identity)
            cameras=None if self.fixed_rig is not None else rig.cameras(),
            boxes=boxes, vertices_world=verts.astype(np.float32) if cfg.store_vertices else None,
            masks=masks if cfg.store_masks else None, depth=depths if cfg.store_depth else [],
            hand_views=hand_views, object_masks=object_px if cfg.store_masks else None)

    def background(self, rng: np.random.Generator, size: tuple[int, int]) -> np.ndarray:
        """A background (H, W, 3) uint8 for one view of ``size`` (W, H): a user image or, in the classic
        style, a procedural pattern; in the realistic style a photograph or a procedural room."""
        if self.config.style == "classic":
            return S.sample_background(rng, size, self.backgrounds)
        from .backgrounds import realistic_background

        return realistic_background(rng, size, self.backgrounds)

    def _encode(self, rng: np.random.Generator, img: np.ndarray) -> bytes | np.ndarray:
        """JPEG bytes at a random quality (compression artefacts), or PNG after an occasional JPEG
        round trip."""
        q = S.jpeg_quality(rng)
        bgr = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
        if self.config.image_format == "jpg":
            return cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes()
        if rng.random() < 0.3:
            bgr = cv2.imdecode(cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, q])[1], cv2.IMREAD_COLOR)
        return cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes()


def placement_for(config: SynthConfig, rig: SynthRig | None) -> Placement:
    """The placement of ``config``'s hands: derived from a rig file's cameras (or ``target`` /
    ``spread`` as given); the fixed synthetic one for presets and random rigs (``spread`` may change it)."""
    target = None if config.target is None else np.asarray(config.target, np.float64)
    if rig is None:  # random rigs are drawn around TARGET, per sample
        if target is not None:
            raise InputError("--target needs a fixed rig (a preset or a rig file), not 'random'")
        place = default_placement()
        return place if config.spread is None else Placement(place.world_from_scene, config.spread, TARGET)
    if config.rig in PRESETS:
        place = default_placement()
        if target is None and config.spread is None:
            return place
        return rig_placement(rig, TARGET if target is None else target,
                             SPREAD if config.spread is None else config.spread, up=np.array([0.0, 0.0, 1.0]))
    return rig_placement(rig, target, config.spread)


def _boxes(joints_2d: np.ndarray) -> np.ndarray:
    """Square crop boxes (V, 4) around each view's projected joints (:func:`square_box_from_points`)."""
    import torch

    from ..geometry.crops import square_box_from_points

    return square_box_from_points(torch.from_numpy(joints_2d.astype(np.float64))).numpy().astype(np.float32)


def load_poses(path: str | Path) -> np.ndarray:
    """Joints (N, 21, 3) metres from an ``.npz`` with key ``joints``."""
    from ..io import check_points, load_npz

    data = load_npz(path, required=["joints"])
    return check_points(data["joints"], "joints", path, (None, 21, 3))


# ------------------------------------------------------------------------------------------ dataset
_WORKER: dict[str, Any] = {}


def _worker_init(config: SynthConfig, root: str, threads: int) -> None:
    os.environ["LP_NUM_THREADS"] = str(threads)
    import torch

    from ..data.native import NativeWriter

    torch.set_num_threads(1)
    gen = SampleGenerator(config)
    _WORKER["gen"] = gen
    _WORKER["writer"] = NativeWriter.open(root)


def _worker_make(index: int) -> tuple[int, int]:
    sample = _WORKER["gen"].make(index)
    write_sample(_WORKER["writer"], index, sample)
    return index, sample.hand_views


def write_sample(writer: Any, index: int, s: GeneratedSample) -> None:
    writer.write_sample(index, s.images, s.joints_world, s.joints_2d, s.joints_vis, cameras=s.cameras,
                        boxes=s.boxes, vertices_world=s.vertices_world, masks=s.masks,
                        depths=s.depth if s.depth else None, object_masks=s.object_masks)


def generate_dataset(config: SynthConfig, out: str | Path, samples: int, workers: int = 1,
                     split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), progress: bool = True
                     ) -> dict[str, Any]:
    """Write (or complete) a native dataset of ``samples`` synthetic samples under ``out``.

    Complete samples already there are kept (resume); unfinished ``.tmp-`` ones are removed and
    redone. The folder must have been made with the same :class:`SynthConfig` (else InputError).
    Returns {"generated": n, "skipped": n, "root": path, "views": V, "hand_views": [per generated
    sample, the number of views that see the whole hand]}.
    """
    from ..data.native import NativeWriter, list_samples, split_ids

    if samples < 1:
        raise InputError(f"--samples must be positive, got {samples}")
    if config.style not in STYLES:
        raise InputError(f"unknown style '{config.style}' (expected one of {', '.join(STYLES)})")
    if config.sequence_frames < 0 or config.sequence_frames == 1 or not config.fps > 0:
        raise InputError(f"a sequence needs at least 2 frames and fps > 0, got --sequence "
                         f"{config.sequence_frames} --fps {config.fps}")
    root = Path(out)
    if root.exists() and not root.is_dir():
        raise InputError("exists and is not a folder: --out names the dataset folder (new, or one to resume)",
                         root)
    meta_path = root / "meta.json"
    if meta_path.is_file():
        try:
            old = json.loads(meta_path.read_text()).get("synth")
        except (OSError, json.JSONDecodeError):
            old = None
        if old != config.fingerprint():
            if isinstance(old, dict) and old == replace(config, style="classic").fingerprint():
                raise InputError("this folder holds a dataset rendered in the classic style (the default "
                                 "of earlier versions); add --style classic to resume it", meta_path)
            raise InputError("this folder holds a dataset made with other synth settings; use a new --out "
                             "(or the same arguments to resume)", meta_path)
    gen = SampleGenerator(config) if workers <= 1 else None
    fixed = gen.fixed_rig if gen else _peek_rig(config)
    v = fixed.num_views if fixed is not None else config.num_views
    placement_for(config, fixed)  # bad placement settings fail here, not inside a worker
    if fixed is not None and (root / "rig.json").is_file() and list_samples(root):
        from ..data.native import read_rig

        old = read_rig(root)
        keys = ("intrinsics", "dist", "cam_from_world", "image_size")
        same = old is not None and all(old[k].shape == getattr(fixed, k).shape
                                       and np.allclose(old[k], getattr(fixed, k), atol=1e-6) for k in keys)
        if not same:
            raise InputError("the samples here were rendered with another rig (the rig file changed?); "
                             "use a new --out", root / "rig.json")
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"cannot create the dataset folder ({e.strerror})", root) from None
    writer = NativeWriter(root, fixed.to_camera_rig() if fixed is not None else None, v,
                          hand_side=config.side, image_format=config.image_format,
                          extra_meta={"synth": config.fingerprint()})
    done = set(list_samples(root))
    from ..data.native import sample_id

    todo = [i for i in range(samples) if sample_id(i) not in done]
    bar = _progress(len(todo), progress)
    hand_views: list[int] = []
    if todo and gen is not None:
        for i in todo:
            sample = gen.make(i)
            write_sample(writer, i, sample)
            hand_views.append(sample.hand_views)
            bar.update(1)
    elif todo:
        ctx = mp.get_context("spawn")
        threads = max(1, (os.cpu_count() or 1) // workers)
        with ctx.Pool(workers, initializer=_worker_init, initargs=(config, str(root), threads)) as pool:
            for _, n in pool.imap_unordered(_worker_make, todo, chunksize=1):
                hand_views.append(n)
                bar.update(1)
    bar.close()
    if config.sequence_frames > 0:  # frame order on disk; splits keep sequences whole
        from .sequence import sequence_layout, split_sequences, write_sequences

        layout = sequence_layout(samples, config.sequence_frames)
        write_sequences(root, layout, config.fps)
        writer.write_splits(split_sequences(layout, split_fractions, config.seed))
    else:
        writer.write_splits(split_ids(range(samples), split_fractions, seed=config.seed))
    return {"generated": len(todo), "skipped": samples - len(todo), "root": str(root), "views": v,
            "hand_views": hand_views}


def _peek_rig(config: SynthConfig) -> SynthRig | None:
    rig = load_rig(config.rig, config.rig_units)
    if rig is not None and config.image_size is not None:
        rig = rig.resized(tuple(config.image_size))
    return rig


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc="synth", unit="sample")


def render_sequences(out: str | Path, sequences: int, frames: int, fps: float = 30.0, workers: int = 1,
                     split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1), progress: bool = False,
                     **config: Any) -> dict[str, Any]:
    """Render ``sequences`` motion sequences of ``frames`` frames at ``fps`` into the native dataset
    folder ``out`` (resumable, like ``handmvnet synth --sequence N``).

    ``config`` are :class:`SynthConfig` fields (``rig``, ``seed``,
    ``image_size``, ``backgrounds``, ...). Returns :func:`generate_dataset`'s
    summary.
    """
    if sequences < 1 or frames < 2:
        raise InputError(f"need at least 1 sequence of at least 2 frames, got {sequences} x {frames}")
    cfg = SynthConfig(**config, sequence_frames=int(frames), fps=float(fps))
    return generate_dataset(cfg, out, sequences * frames, workers=workers, split_fractions=split_fractions,
                            progress=progress)
