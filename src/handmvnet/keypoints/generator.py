r"""Training batches of detected keypoints generated on the fly: no images, no rendering.

One sample: a hand of the pose prior (:mod:`.prior`), a random rig of V cameras around it
(:func:`handmvnet.synth.rigs.random_rig`, views in random order, focal lengths zoomed out by a random
factor so that hands also appear small), the hand turned towards the cameras and placed near the rig's
target like :mod:`handmvnet.synth.generate` places it, the true joints projected with the cameras'
distortion and turned into detections by a :class:`~.error_model.DetectorErrorModel`
(:func:`~.error_model.simulate_detections`).

Drawing a prior pose and a random rig costs about a millisecond each in Python, more than the network
step per sample, so both come from pools that are refreshed a little every batch (``refresh``): after
a few hundred batches no pose or rig of the first batch is left, and every pose meets a new rig, a new
orientation, a new placement and new detector errors each time it is drawn.

A batch (:meth:`KeypointBatchGenerator.batch`) has one view count V for all its samples (drawn
uniformly in ``min_views..max_views``) and these float32 tensors (view 0 = the reference view):

=================  ==============  ===================================================================
key                shape           meaning
=================  ==============  ===================================================================
``joints_2d``      (B, V, J, 2)    detections, distorted full-image px; NaN = missing
``confidence``     (B, V, J)       detector confidence; 0 = missing
``intrinsics``     (B, V, 3, 3)    K;  ``dist`` (B, V, 5) OpenCV distortion
``cam_from_ref``   (B, V, 4, 4)    maps view 0's camera frame into view v's; [:, 0] = I
``image_size``     (B, V, 2)       [W, H] px
``joints_ref``     (B, J, 3)       true joints, metres, view 0's camera frame
``joints_rel``     (B, J, 3)       ``joints_ref − joints_ref[:, wrist]``
``valid``          (B,) bool       the sample has a detection (in view 0 with ``reference: detected``)
``found``          (B, V) bool     the detector found the hand in that view
``joints_3d``      (B, V, J, 3)    the detector's own 3D hand in each camera's axes (cache samples
                                   whose cache has them); NaN for generated samples
=================  ==============  ===================================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from ..errors import ConfigError
from ..geometry.projection import invert_rigid, transform_points
from ..skeleton import NUM_JOINTS
from ..synth.rigs import TARGET, random_rig
from .cache import cache_batch, load_caches
from .error_model import DetectorErrorModel, load_error_model, simulate_detections
from .prior import PosePrior


@dataclass
class GeneratorConfig:
    """How training samples are drawn (module docstring).

    ``error_model``: a shipped name (``mediapipe_errors``), a YAML path or an inline mapping of
    :class:`~.error_model.DetectorErrorModel` fields. ``reference``: ``first`` (view 0 as drawn, possibly
    missed by the detector: models with extrinsics predict in its frame anyway) or ``detected`` (the
    first view with a detection becomes view 0: models without extrinsics need view 0 seen).
    ``zoom``: range of the factor on each camera's focal length. ``jitter``: placement around the rig's
    target (metres, per axis). ``pose_pool`` / ``rig_pool`` (rigs per view count) and ``refresh``
    (new poses and rigs per batch). ``extra_joint_dropout``: joints dropped on top of the error
    model's (training augmentation for inputs with missing joints). ``detections``: detection caches
    (:mod:`.cache`: a real detector's detections of rendered samples with their labels) whose samples
    make ``detections_fraction`` of every batch (the rest is generated).
    """

    side: Literal["right", "left"] = "right"
    error_model: str | dict[str, Any] | None = "mediapipe_errors"
    min_views: int = 2
    max_views: int = 8
    image_sizes: list[list[int]] = field(default_factory=lambda: [[640, 480]])
    zoom: list[float] = field(default_factory=lambda: [0.5, 1.0])
    distortion: bool = True
    jitter: float = 0.04
    reference: Literal["first", "detected"] = "first"
    pose_pool: int = 4096
    rig_pool: int = 128
    refresh: int = 8
    extra_joint_dropout: float = 0.0
    detections: list[str] = field(default_factory=list)
    detections_fraction: float = 0.5

    def __post_init__(self) -> None:
        if not 1 <= self.min_views <= self.max_views:
            raise ConfigError(f"need 1 <= min_views <= max_views, got {self.min_views}, {self.max_views}")
        if len(self.zoom) != 2 or not 0 < self.zoom[0] <= self.zoom[1]:
            raise ConfigError(f"zoom must be [low, high] with 0 < low <= high, got {self.zoom}")
        if not self.image_sizes or any(len(s) != 2 or min(s) < 8 for s in self.image_sizes):
            raise ConfigError("image_sizes must be a list of [W, H] pairs of at least 8 px")
        if self.pose_pool < 1 or self.rig_pool < 1 or self.refresh < 0:
            raise ConfigError("pose_pool and rig_pool must be positive, refresh non-negative")
        if not 0 <= self.detections_fraction <= 1:
            raise ConfigError(f"detections_fraction must be in [0, 1], got {self.detections_fraction}")


@dataclass
class _Rig:
    K: np.ndarray
    dist: np.ndarray
    cam_from_world: np.ndarray
    image_size: np.ndarray


class KeypointBatchGenerator:
    """Batches of generated detections (module docstring), a pure function of ``seed`` and the order
    of calls.

    Args:
        config: :class:`GeneratorConfig`.
        seed: seeds the pools and every draw (an int or a list of ints, as ``numpy.random.default_rng``).
        error_model: overrides ``config.error_model`` (e.g. a noise-free model for tests).
    """

    def __init__(
        self,
        config: GeneratorConfig,
        seed: int | list[int] = 0,
        error_model: DetectorErrorModel | None = None,
    ):
        self.config = config
        self.rng = np.random.default_rng(seed)
        self.errors = error_model if error_model is not None else load_error_model(config.error_model)
        self.prior = PosePrior(config.side)
        self.poses = self.prior.articulated(self.rng, config.pose_pool)  # (P, J, 3)
        self.rigs: dict[int, list[_Rig]] = {}
        self.caches = load_caches(list(config.detections))

    # -- pools -------------------------------------------------------------------------------------
    def _new_rig(self, v: int) -> _Rig:
        c = self.config
        w, h = c.image_sizes[int(self.rng.integers(len(c.image_sizes)))]
        r = random_rig(self.rng, v, (int(w), int(h)), distortion=c.distortion)
        return _Rig(r.intrinsics, r.dist, r.cam_from_world, r.image_size.astype(np.float64))

    def _rig_pool(self, v: int) -> list[_Rig]:
        if v not in self.rigs:
            self.rigs[v] = [self._new_rig(v) for _ in range(self.config.rig_pool)]
        return self.rigs[v]

    def _refresh(self, v: int) -> None:
        c = self.config
        if c.refresh == 0:
            return
        pool = self._rig_pool(v)
        for i in self.rng.integers(0, len(pool), min(c.refresh, len(pool))):
            pool[int(i)] = self._new_rig(v)
        k = min(c.refresh, len(self.poses))
        self.poses[torch.from_numpy(self.rng.integers(0, len(self.poses), k))] = self.prior.articulated(
            self.rng, k
        )

    # -- batches -----------------------------------------------------------------------------------
    def _generate(self, batch_size: int, v: int) -> tuple[Tensor, ...]:
        """Generated detections of ``batch_size`` hands in rigs of v views: pts, conf, found, K, dist,
        cam_from_world, image_size, joints_world (float64 / bool tensors)."""
        c, rng = self.config, self.rng
        pool = self._rig_pool(v)
        rigs = [pool[int(i)] for i in rng.integers(0, len(pool), batch_size)]
        order = np.argsort(rng.random((batch_size, v)), axis=1)  # views in random order
        K = np.stack([r.K[o] for r, o in zip(rigs, order)])
        zoom = rng.uniform(c.zoom[0], c.zoom[1], (batch_size, v))
        K[:, :, 0, :2] *= zoom[..., None]
        K[:, :, 1, 1] *= zoom
        dist = np.stack([r.dist[o] for r, o in zip(rigs, order)])
        cfw = torch.from_numpy(np.stack([r.cam_from_world[o] for r, o in zip(rigs, order)]))
        size = torch.from_numpy(np.stack([r.image_size[o] for r, o in zip(rigs, order)]))
        K, dist = torch.from_numpy(K), torch.from_numpy(dist)

        joints = self.poses[torch.from_numpy(rng.integers(0, len(self.poses), batch_size))]
        centres = invert_rigid(cfw)[..., :3, 3]  # (B, V, 3)
        target = torch.from_numpy(TARGET)
        towards = centres.mean(1) - target
        towards = torch.where(
            towards.norm(dim=-1, keepdim=True) < 1e-3, torch.tensor([0.0, 0.0, 1.0]), towards
        )
        place = target + torch.from_numpy(rng.uniform(-c.jitter, c.jitter, (batch_size, 1, 3)))
        joints_world = self.prior.orient(rng, joints, towards) + place  # (B, J, 3)

        det = simulate_detections(self.errors, rng, joints_world, K, dist, cfw, size)
        return det.joints_2d, det.confidence, det.found, K, dist, cfw, size, joints_world

    def batch(self, batch_size: int, num_views: int | None = None) -> dict[str, Tensor]:
        """One batch (module docstring); ``num_views`` None draws V in min_views..max_views. With
        detection caches, the first ``detections_fraction`` of its samples come from them."""
        c, rng = self.config, self.rng
        v = int(rng.integers(c.min_views, c.max_views + 1)) if num_views is None else int(num_views)
        n_real = int(round(c.detections_fraction * batch_size)) if self.caches else 0
        parts = []
        if n_real:  # a cache sample's "world" is its view 0's frame
            r = cache_batch(self.caches, rng, n_real, v)
            keys = ("joints_2d", "confidence", "found", "intrinsics", "dist", "cam_from_ref", "image_size")
            parts.append([r[k] if k == "found" else r[k].double() for k in keys]
                         + [r["joints_ref"].double(), r["joints_3d"].double()])
        if batch_size > n_real:  # generated detections have no detector 3D hands
            gen = list(self._generate(batch_size - n_real, v))
            parts.append(gen + [torch.full((batch_size - n_real, v, NUM_JOINTS, 3), float("nan"),
                                           dtype=torch.float64)])
        pts, conf, found, K, dist, cfw, size, joints_world, world = (
            torch.cat([p[i] for p in parts]) for i in range(9)
        )
        if c.extra_joint_dropout > 0:
            drop = torch.from_numpy(rng.random(conf.shape) < c.extra_joint_dropout)
            pts = torch.where(drop[..., None], torch.full_like(pts, float("nan")), pts)
            conf = torch.where(drop, torch.zeros_like(conf), conf)
        if c.reference == "detected":
            first = torch.where(
                found.any(1), found.double().argmax(1), torch.zeros(batch_size, dtype=torch.long)
            )
            roll = (torch.arange(v)[None] + first[:, None]) % v  # the first detected view becomes view 0
            pts, conf, found = _take(pts, roll), _take(conf, roll), _take(found, roll)
            world = _take(world, roll)
            K, dist, cfw, size = _take(K, roll), _take(dist, roll), _take(cfw, roll), _take(size, roll)
            valid = found[:, 0]
        else:
            valid = found.any(1)
        cam_from_ref = cfw @ invert_rigid(cfw[:, :1])
        joints_ref = transform_points(cfw[:, 0], joints_world)
        self._refresh(v)
        return {
            "joints_2d": pts.float(),
            "confidence": conf.float(),
            "intrinsics": K.float(),
            "dist": dist.float(),
            "cam_from_ref": cam_from_ref.float(),
            "image_size": size.float(),
            "joints_ref": joints_ref.float(),
            "joints_rel": (joints_ref - joints_ref[:, :1]).float(),
            "valid": valid,
            "found": found,
            "joints_3d": world.float(),
        }


def _take(x: Tensor, idx: Tensor) -> Tensor:
    """x (B, V, ...) with its views reordered per sample by idx (B, V)."""
    shape = idx.shape + (1,) * (x.dim() - 2)
    return torch.gather(x, 1, idx.view(shape).expand(*idx.shape, *x.shape[2:]))
