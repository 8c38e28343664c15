r"""Keypoint fusion: the paper's multi-view fusion and graph decoder on tokens built from *detected* 2D
joints.

HandMvNet (:mod:`.model`) builds one token per view and joint from image features sampled at the
predicted 2D joint. This variant builds the same tokens from what a 2D hand detector (MediaPipe, ...)
returns, so it needs no image at all and trains on generated geometry alone
(:mod:`handmvnet.keypoints`). Everything after the tokens is the paper's: :class:`~.fusion.MultiViewFusion`
(view 0's tokens as queries) and :class:`~.decoder.GraphJointDecoder`; the output is the root-relative
3D hand in view 0's camera frame.

Symbols: B batch, V views, J = 21 joints (MANO21), F raw token features, D token width.

Token features of view v, joint j (:func:`keypoint_features`; a joint is *present* when its 2D point is
finite and its confidence > 0, a view when any of its joints is). With extrinsics, 3D features are
expressed in the *hand frame*: centred on an anchor a and turned by the palm frame
(:func:`handmvnet.handmodel.ik.palm_frame`) of the triangulation hint, so that the network sees every
hand in the same orientation (identity axes of view 0 where the palm was not triangulated).

=========================  ====  =======================================================================
feature                    size  meaning
=========================  ====  =======================================================================
PE_joint (``joint_pe``)      2   the 2D joint in its view's box: (p − box centre) / (box side / 2), box =
                                 :func:`~handmvnet.geometry.crops.square_box_from_points` of the view's
                                 present joints, side ``box_scale`` × their extent (the crop convention)
confidence                   1   the detector's confidence, 0 when missing
missing                      1   1 when the joint is missing (its other per-joint features are then 0)
ray (``use_camera``)         3   unit ray of the joint in the view's camera frame, from the *undistorted*
                                 normalised coordinates: (x, y, 1) / ‖(x, y, 1)‖
PE_crop (``use_camera``)    10   :func:`~.encodings.crop_encoding` of that box with the view's K
d (extrinsics)               3   the ray in the hand frame
moment (extrinsics)          3   (c − a) × d, c the camera centre: with d the Plücker coordinates of the
                                 joint's viewing line
pose (extrinsics)            9   the view's pose: c − a (3, metres) and the first two columns of the
                                 rotation hand ← camera (6)
q (hint)                     3   the point of the viewing line closest to a, minus a
hint (hint)                  3   the joint triangulated from all views (``hint``: ``ransac`` or ``dlt``,
                                 :func:`~handmvnet.geometry.triangulation.triangulate_cameras`), minus a
hint missing (hint)          1   1 where the joint could not be triangulated (its hint is then 0)
residual (hint)              2   the hint reprojected into this view minus the detection, over the view's
                                 joint extent (clipped to ±1): how much this view disagrees
framed (hint)                1   1 when the hand frame is the hint's palm frame
context (``hand_context``)  84   the whole hint (63) and its missing flags (21), in every token
world (``use_world``)        4   the detector's own metric 3D joint of this view (MediaPipe's world
                                 landmarks, ``joints_3d``), centred on its mean; with extrinsics turned
                                 into the hand frame and aligned (rotation and scale) to the hint, without
                                 them in the view's camera axes; then a missing flag (1 and zeros where
                                 the view has none)
=========================  ====  =======================================================================

A detector's 3D hand is a second opinion on the hand's shape that triangulation throws away: one view's
world landmarks miss the true shape by about as much as the triangulated hand does (PA-MPJPE 19 against
18 mm on MediaPipe's detections of renders), with errors of their own. With ``use_world`` the global
branch also sees the mean aligned world hand of the views that have one.

The anchor a is the mean triangulated joint, or, where no joint was triangulated (a single view), the
point on the first seen view's mean ray at the depth where a hand of :data:`HAND_EXTENT_M` spans the
detected joints.

Then: an MLP F → D → D per token, the 1-D sinusoidal encoding (PE_sin) over t = rank·J + j, where view 0
has rank 0 and the other present views are numbered 1, 2, ... in order (so a missing view changes no
other view's encoding), and one learned *null view* of J tokens appended as the last view. The null
view is always present: it gives the cross-attention layer a key when only view 0 has a detection, and
it is what a missing view 0's queries see besides the other views. Missing views are masked out of
every key set, so their inputs change nothing; a missing view 0 still provides the queries (its tokens
then carry only the missing flags and the pose), so with extrinsics the hand is predicted in view 0's
frame from the other views. Without extrinsics view 0 must have a detection (there is no other way to
know its orientation); :func:`handmvnet.keypoints.fuse_keypoints` reports such samples as not covered.

The decoder's output (B, J, 3) is in the hand frame; with ``residual`` it is a correction added to the
hint (the decoder's last layer starts at zero, so an untrained model is the triangulation itself), then
turned into view 0's frame and made root-relative.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ..config import from_dict
from ..errors import ConfigError, InputError
from ..geometry.crops import square_box_from_points
from ..geometry.projection import invert_rigid, undistort_points
from ..skeleton import NUM_JOINTS
from .config import KIND, KeypointFusionConfig, model_config_from
from .decoder import GraphJointDecoder
from .encodings import crop_encoding, sinusoidal_encoding
from .fusion import MultiViewFusion


def feature_dim(config: KeypointFusionConfig) -> int:
    """F: the number of raw token features of ``config`` (the table of the module docstring)."""
    hint = (10 + 4 * NUM_JOINTS * config.hand_context) * (config.use_extrinsics and config.hint != "none")
    world = 4 * config.use_world
    return 2 * config.fusion.joint_pe + 2 + 13 * config.use_camera + 15 * config.use_extrinsics + hint + world


def present_joints(joints_2d: Tensor, confidence: Tensor) -> Tensor:
    """(..., V, J) bool: the joint was detected (finite 2D point, confidence > 0)."""
    return torch.isfinite(joints_2d).all(-1) & torch.isfinite(confidence) & (confidence > 0)


def keypoint_features(
    joints_2d: Tensor,
    confidence: Tensor,
    intrinsics: Tensor | None = None,
    dist: Tensor | None = None,
    cam_from_ref: Tensor | None = None,
    joint_pe: bool = True,
    box_scale: float = 2.0,
    hint: str = "none",
    hint_threshold_px: float = 15.0,
    hand_context: bool = False,
    hint_fallback: bool = False,
    use_world: bool = False,
    joints_3d: Tensor | None = None,
) -> KeypointInputs:
    """Raw token features (B, V, J, F), the view mask (B, V) and the hint (:class:`KeypointInputs`).

    Args:
        joints_2d: (B, V, J, 2) detected joints, distorted full-image pixels (x, y); NaN = missing.
        confidence: (B, V, J) in [0, 1]; 0 = missing.
        intrinsics: (B, V, 3, 3) full-image K, or None (no ray, no PE_crop features).
        dist: (B, V, 5) OpenCV (k1, k2, p1, p2, k3) or None (no distortion).
        cam_from_ref: (B, V, 4, 4) metres, maps view 0's camera frame into view v's ([:, 0] = I), or
            None (no extrinsic features). Needs ``intrinsics``.
        joint_pe: include PE_joint; box_scale: the box side over the joints' extent.
        hint: ``none``, ``dlt`` or ``ransac``: the triangulation hint (needs ``cam_from_ref``);
        hint_threshold_px: its RANSAC inlier threshold; hint_fallback: DLT where RANSAC drops a joint.
        use_world: add the world features; joints_3d: (B, V, J, 3) the detector's metric 3D hands in each
            camera's axes (NaN for a view without one), or None (no view has one).

    The feature order is the table of the module docstring, top to bottom.
    """
    if cam_from_ref is not None and intrinsics is None:
        raise InputError("extrinsic features need the intrinsics too")
    present = present_joints(joints_2d, confidence)  # (B, V, J)
    view_mask = present.any(-1)
    world = has_world = None
    if use_world:
        world, has_world = _world_of(joints_3d, view_mask)
    pts = torch.where(
        present[..., None], joints_2d.double(), torch.zeros_like(joints_2d, dtype=torch.float64)
    )
    keep = present[..., None].double()
    box = square_box_from_points(pts, scale=box_scale, valid=present)  # (B, V, 4)
    box = torch.where(view_mask[..., None], box, torch.tensor([0.0, 0.0, 1.0, 1.0], dtype=box.dtype))
    parts = []
    if joint_pe:
        centre, half = (
            (box[..., None, :2] + box[..., None, 2:]) / 2,
            (box[..., None, 2:3] - box[..., None, :1]) / 2,
        )
        parts.append((pts - centre) / half * keep)
    conf = torch.where(present, confidence.double(), torch.zeros_like(pts[..., 0]))
    parts += [conf[..., None], (~present)[..., None].double()]
    if intrinsics is not None:
        K = intrinsics.double()
        d = None if dist is None else dist.double()
        norm = undistort_points(pts, K, d, output="normalized")  # (B, V, J, 2)
        ray = torch.cat([norm, torch.ones_like(norm[..., :1])], -1)
        ray = ray / ray.norm(dim=-1, keepdim=True)
        pe_crop = crop_encoding(box, K) * view_mask[..., None].double()  # (B, V, 10)
        parts += [ray * keep, pe_crop[..., None, :].expand(*pts.shape[:-1], 10)]
        if cam_from_ref is not None:
            c = cam_from_ref.double()
            more, base, rotation, points = _extrinsic_features(pts, confidence, present, keep, K, d, c, norm,
                                                               ray, hint, hint_threshold_px, hand_context,
                                                               hint_fallback)
            parts += more
            glob = None
            if world is not None:
                more, glob = _world_tokens(world, has_world, (c, rotation, base, hint != "none"))
                parts += more
            return KeypointInputs(torch.cat(parts, -1).float(), view_mask, base.float(), rotation.float(),
                                  glob, points if hint != "none" else None)
    if world is not None:
        parts += _world_tokens(world, has_world)[0]
    eye = torch.eye(3).expand(joints_2d.shape[0], 3, 3)
    return KeypointInputs(
        torch.cat(parts, -1).float(), view_mask, torch.zeros(joints_2d.shape[0], NUM_JOINTS, 3), eye
    )


def _world_of(joints_3d: Tensor | None, view_mask: Tensor) -> tuple[Tensor, Tensor]:
    """(B, V, J, 3) float64 world joints with 0 where absent, and (B, V) bool: the view has them."""
    b, v = view_mask.shape
    if joints_3d is None:
        return torch.zeros(b, v, NUM_JOINTS, 3, dtype=torch.float64), torch.zeros(b, v, dtype=torch.bool)
    if tuple(joints_3d.shape) != (b, v, NUM_JOINTS, 3):
        raise InputError(f"joints_3d must be ({b}, {v}, {NUM_JOINTS}, 3), got {tuple(joints_3d.shape)}")
    w = joints_3d.double()
    has = torch.isfinite(w).all(-1).all(-1) & view_mask
    return torch.where(has[..., None, None], w, torch.zeros_like(w)), has


def _world_tokens(world: Tensor, has: Tensor, frame: tuple | None = None
                  ) -> tuple[list[Tensor], Tensor | None]:
    """The world token features and the global summary (None without extrinsics). ``frame``:
    (cam_from_ref, ref_from_hand, hint, use_hint) with extrinsics (fitted onto the hint in the hand frame,
    :func:`_aligned_world`), None without (centred in each camera's axes)."""
    if frame is None:
        centred = (world - world.mean(-2, keepdim=True)) * has.double()[..., None, None]
        return _world_parts(centred, has), None
    aligned = _aligned_world(world, has, *frame)
    return _world_parts(aligned, has), _world_summary(aligned, has)


def _world_parts(world: Tensor, has: Tensor) -> list[Tensor]:
    """The world token features (B, V, J, 4): the joint (zeros where absent) and the missing flag."""
    flag = (~has).double()[..., None, None].expand(*world.shape[:-1], 1)
    return [world * has.double()[..., None, None], flag]


#: Bounds of the scale that aligns a detector's 3D hand to the hint (a wilder one is clamped).
WORLD_SCALE_RANGE = (0.5, 2.0)


def _aligned_world(world: Tensor, has: Tensor, cam_from_ref: Tensor, ref_from_hand: Tensor, hint: Tensor,
                   use_hint: bool) -> Tensor:
    """Each view's 3D hand (B, V, J, 3) in the hand frame, centred, and where the hint has at least three
    joints turned and scaled onto the hint (a similarity fit over its triangulated joints; ``hint`` is
    relative to the anchor with zeros where missing, so a joint counts when it is nonzero)."""
    b, v, nj, _ = world.shape
    rot = cam_from_ref[..., :3, :3]  # (B, V, 3, 3): a camera-frame row vector u is u @ rot in view 0's
    w = (world @ rot).reshape(b, v * nj, 3) @ ref_from_hand  # rows in the hand frame
    w = w.reshape(b, v, nj, 3)
    w = w - w.mean(-2, keepdim=True)
    ok = (hint.abs().sum(-1) > 0) if use_hint else torch.zeros(b, nj, dtype=torch.bool)
    n = ok.sum(-1)  # (B,)
    okf = ok.double()[:, None, :, None]  # (B, 1, J, 1)
    tc = (hint * okf[:, 0]).sum(1) / n.clamp_min(1)[:, None]  # (B, 3)
    t0 = (hint - tc[:, None]) * okf[:, 0]
    wc = (w * okf).sum(-2) / n.clamp_min(1)[:, None, None]  # (B, V, 3)
    w0 = (w - wc[..., None, :]) * okf
    cov = t0[:, None].transpose(-1, -2) @ w0  # (B, V, 3, 3) = Σ_j t_j w_jᵀ
    u, sv, vh = torch.linalg.svd(cov)
    sign = torch.sign(torch.det(u @ vh))
    sign = torch.where(sign == 0, torch.ones_like(sign), sign)
    diag = torch.stack([torch.ones_like(sign), torch.ones_like(sign), sign], -1)
    r = u @ torch.diag_embed(diag) @ vh  # t ≈ s · r · w
    scale = (sv * diag).sum(-1) / (w0**2).sum((-1, -2)).clamp_min(1e-12)
    scale = scale.clamp(*WORLD_SCALE_RANGE)
    fitted = scale[..., None, None] * (w - wc[..., None, :]) @ r.transpose(-1, -2) + tc[:, None, None]
    fit = (has & (n >= 3)[:, None])[..., None, None]
    return torch.where(fit, fitted, w) * has.double()[..., None, None]


def _world_summary(aligned: Tensor, has: Tensor) -> Tensor:
    """(B, 3·J + 1): the mean aligned world hand of the views that have one, and whether any has."""
    n = has.sum(-1)
    mean = (aligned * has.double()[..., None, None]).sum(1) / n.clamp_min(1)[:, None, None]
    return torch.cat([mean.reshape(mean.shape[0], -1), (n > 0).double()[:, None]], -1)


@dataclass
class KeypointInputs:
    """The network's input: ``features`` (B, V, J, F) float32, ``view_mask`` (B, V) bool, ``base``
    (B, J, 3) metres, the triangulation hint relative to its anchor in the hand frame (zero where a joint
    has no hint, everywhere without one), which a ``residual`` model corrects, and ``rotation``
    (B, 3, 3) ref_from_hand, which turns the network's output into view 0's frame (identity without a
    hand frame); ``world`` (B, 3·J + 1) or None: the mean aligned world hand for the global branch
    (``use_world`` with extrinsics, :func:`_world_summary`); ``points`` (B, J, 3) or None: the hint's
    triangulated joints in view 0's frame (NaN where none; None without a hint), for placing the hand."""

    features: Tensor
    view_mask: Tensor
    base: Tensor
    rotation: Tensor
    world: Tensor | None = None
    points: Tensor | None = None

    def to(self, device: torch.device | str) -> KeypointInputs:
        return KeypointInputs(
            self.features.to(device),
            self.view_mask.to(device),
            self.base.to(device),
            self.rotation.to(device),
            None if self.world is None else self.world.to(device),
            None if self.points is None else self.points.to(device),
        )


#: The hand's typical extent (metres) that places the anchor of a single view at a plausible depth.
HAND_EXTENT_M = 0.12


def hint_points(
    pts: Tensor,
    confidence: Tensor,
    present: Tensor,
    K: Tensor,
    dist: Tensor | None,
    cam_from_ref: Tensor,
    method: str,
    threshold_px: float,
    fallback: bool,
) -> Tensor:
    """(B, J, 3) the triangulation hint in view 0's frame (NaN where a joint has none), float64."""
    from ..geometry.triangulation import triangulate_cameras

    if method == "none":
        return torch.full((pts.shape[0], NUM_JOINTS, 3), float("nan"), dtype=torch.float64)
    w = torch.where(present, confidence.double(), torch.zeros_like(confidence, dtype=torch.float64))
    x = triangulate_cameras(pts, K, dist, cam_from_ref, weights=w, method=method, threshold=threshold_px)
    if fallback and method == "ransac":  # no two views agree: all of them, as DLT
        lost = ~torch.isfinite(x).all(-1)
        if bool(lost.any()):
            x_dlt = triangulate_cameras(pts, K, dist, cam_from_ref, weights=w, method="dlt")
            x = torch.where(lost[..., None], x_dlt, x)
    return x


def _extrinsic_features(
    pts: Tensor,
    confidence: Tensor,
    present: Tensor,
    keep: Tensor,
    K: Tensor,
    dist: Tensor | None,
    cam_from_ref: Tensor,
    norm: Tensor,
    ray: Tensor,
    method: str,
    threshold_px: float,
    context: bool = False,
    fallback: bool = False,
) -> tuple[list[Tensor], Tensor, Tensor, Tensor]:
    """The features that need the cameras' poses, in the hand frame (module docstring), the hint
    relative to the anchor (B, J, 3), ref_from_hand (B, 3, 3) and the hint's points in view 0's frame
    (B, J, 3, NaN where none); float64.

    pts (B, V, J, 2) px with 0 where missing; norm (B, V, J, 2) undistorted normalised coordinates;
    ray (B, V, J, 3) unit camera-frame rays.
    """
    from ..geometry.projection import project_points, transform_points
    from ..handmodel.ik import palm_frame

    b, v, nj = present.shape
    ref_from_cam = invert_rigid(cam_from_ref)  # (B, V, 4, 4)
    rot, centre = ref_from_cam[..., :3, :3], ref_from_cam[..., :3, 3]
    ray_ref = ray @ rot.transpose(-1, -2)  # (B, V, J, 3)
    lo = torch.where(present[..., None], pts, torch.full_like(pts, float("inf"))).amin(-2)
    hi = torch.where(present[..., None], pts, torch.full_like(pts, float("-inf"))).amax(-2)
    extent = torch.nan_to_num((hi - lo).amax(-1), nan=1.0, posinf=1.0, neginf=1.0).clamp_min(1.0)  # (B, V)
    x = points = hint_points(pts, confidence, present, K, dist, cam_from_ref, method, threshold_px, fallback)
    ok = torch.isfinite(x).all(-1)  # (B, J)
    x = torch.where(ok[..., None], x, torch.zeros_like(x))
    # anchor a: the mean triangulated joint, or else a point on the first seen view's mean ray at the
    # depth where a hand of HAND_EXTENT_M spans the detected joints' extent
    n_ok = ok.sum(-1, keepdim=True)
    mean_tri = (x * ok[..., None]).sum(1) / n_ok.clamp_min(1)
    first = present.any(-1).double().argmax(1)
    pick = (torch.arange(v)[None] == first[:, None]).double()  # (B, V)
    depth = K[..., 0, 0] * HAND_EXTENT_M / extent
    mean_norm = (norm * keep).sum(-2) / keep.sum(-2).clamp_min(1)  # (B, V, 2)
    guess_cam = torch.cat([mean_norm, torch.ones_like(mean_norm[..., :1])], -1) * depth[..., None]
    guess = (transform_points(ref_from_cam, guess_cam[..., None, :])[..., 0, :] * pick[..., None]).sum(1)
    anchor = torch.where(n_ok > 0, mean_tri, guess)  # (B, 3)
    # hand frame: the palm frame of the hint where the wrist and the knuckles were triangulated
    palm = [0, 5, 9, 13, 17]
    framed = ok[:, palm].all(-1)  # (B,)
    eye = torch.eye(3, dtype=x.dtype).expand(b, 3, 3)
    ref_from_hand = torch.where(framed[:, None, None], palm_frame(x, eye), eye)

    def hand(vec: Tensor) -> Tensor:  # row vectors (B, ..., 3) of view 0's frame → the hand frame
        shape = vec.shape
        return (vec.reshape(b, -1, 3) @ ref_from_hand).reshape(shape)

    d = hand(ray_ref) * keep
    c = hand(centre - anchor[:, None])  # (B, V, 3) camera centres
    moment = torch.cross(c[..., None, :].expand_as(d), d, dim=-1) * keep
    r = ref_from_hand.transpose(-1, -2)[:, None] @ rot  # (B, V, 3, 3) hand_from_cam
    pose = torch.cat([c, r[..., :, 0], r[..., :, 1]], -1)  # (B, V, 9)
    parts = [d, moment, pose[..., None, :].expand(b, v, nj, 9)]
    if method == "none":
        return parts, torch.zeros(b, nj, 3, dtype=x.dtype), ref_from_hand, points
    # q: the point of each viewing line closest to the anchor (relative to it)
    q = (c[..., None, :] + ((-c[..., None, :]) * d).sum(-1, keepdim=True) * d) * keep
    hint_rel = hand((x - anchor[:, None]) * ok[..., None])  # (B, J, 3)
    reproj = project_points(transform_points(cam_from_ref, x[:, None]), K, dist)  # (B, V, J, 2)
    res = torch.where(
        (present & ok[:, None])[..., None], (reproj - pts) / extent[..., None, None], torch.zeros_like(pts)
    ).clamp(-1, 1)
    missing = (~ok).double()[:, None, :, None].expand(b, v, nj, 1)
    flag = framed.double()[:, None, None, None].expand(b, v, nj, 1)
    parts += [q, hint_rel[:, None].expand(b, v, nj, 3), missing, res, flag]
    if context:  # the whole hinted hand in every token
        whole = torch.cat([hint_rel.reshape(b, nj * 3), (~ok).double()], -1)  # (B, 4·J)
        parts.append(whole[:, None, None].expand(b, v, nj, 4 * nj))
    return parts, hint_rel, ref_from_hand, points


def inputs_for(
    config: KeypointFusionConfig,
    joints_2d: Tensor,
    confidence: Tensor,
    intrinsics: Tensor | None,
    dist: Tensor | None,
    cam_from_ref: Tensor | None,
    joints_3d: Tensor | None = None,
) -> KeypointInputs:
    """:func:`keypoint_features` with the settings of ``config``; the camera arguments and the detector's
    3D hands it does not use are ignored."""
    c = config
    return keypoint_features(
        joints_2d,
        confidence,
        intrinsics if c.use_camera else None,
        dist if c.use_camera else None,
        cam_from_ref if c.use_extrinsics else None,
        c.fusion.joint_pe,
        c.box_scale,
        c.hint if c.use_extrinsics else "none",
        c.hint_threshold_px,
        c.hand_context,
        c.hint_fallback,
        c.use_world,
        joints_3d if c.use_world else None,
    )


@dataclass
class KeypointFusionOutput:
    """What :class:`KeypointFusionNet` returns: joints (B, J, 3) metres, root-relative (wrist at 0),
    view 0's camera frame; view_mask (B, V) bool, the views that had a detection; points (B, J, 3) or
    None: the triangulation hint's joints (view 0's frame, NaN where none; None without a hint)."""

    joints: Tensor
    view_mask: Tensor
    points: Tensor | None = None


class KeypointFusionNet(nn.Module):
    """Detected 2D joints of V views → tokens → MultiViewFusion → GraphJointDecoder (module docstring)."""

    def __init__(self, config: KeypointFusionConfig):
        super().__init__()
        self.config = c = config
        d = c.width
        self.feature_dim = feature_dim(c)
        self.embed = nn.Sequential(
            nn.Linear(self.feature_dim, c.embed_hidden), nn.GELU(), nn.Linear(c.embed_hidden, d)
        )
        self.null_view = nn.Parameter(torch.randn(NUM_JOINTS, d) * 0.02)
        f = c.fusion
        self.fusion = MultiViewFusion(d, f.layers, f.heads, f.head_dim, f.ff_dim, f.dropout, NUM_JOINTS)
        self.decoder = GraphJointDecoder(d, c.decoder.hidden, c.decoder.negative_slope)
        if c.residual:  # start as the hint itself: the decoder learns the correction
            nn.init.zeros_(self.decoder.convs[-1].weight)
        self.global_branch = None
        if c.global_hidden:
            h = c.global_hidden
            extra = (3 * NUM_JOINTS + 1) * c.use_world
            self.global_branch = nn.Sequential(
                nn.Linear(3 * NUM_JOINTS + extra, h),
                nn.GELU(),
                nn.Linear(h, h),
                nn.GELU(),
                nn.Linear(h, 3 * NUM_JOINTS),
            )
            nn.init.zeros_(self.global_branch[-1].weight)
            nn.init.zeros_(self.global_branch[-1].bias)

    def _check(
        self,
        joints_2d: Tensor,
        confidence: Tensor,
        intrinsics: Tensor | None,
        dist: Tensor | None,
        cam_from_ref: Tensor | None,
    ) -> None:
        if joints_2d.ndim != 4 or joints_2d.shape[2:] != (NUM_JOINTS, 2):
            raise InputError(f"joints_2d must be (B, V, {NUM_JOINTS}, 2), got {tuple(joints_2d.shape)}")
        b, v = joints_2d.shape[:2]
        if not 1 <= v <= self.config.num_views:
            raise InputError(f"this model takes 1..{self.config.num_views} views, got {v}")
        if tuple(confidence.shape) != (b, v, NUM_JOINTS):
            raise InputError(f"confidence must be ({b}, {v}, {NUM_JOINTS}), got {tuple(confidence.shape)}")
        if self.config.use_camera and intrinsics is None:
            raise InputError("this model (use_camera: true) needs intrinsics")
        if self.config.use_extrinsics and cam_from_ref is None:
            raise InputError("this model (use_extrinsics: true) needs the cameras' poses (cam_from_ref)")
        for name, t, shape in (
            ("intrinsics", intrinsics, (b, v, 3, 3)),
            ("dist", dist, (b, v, 5)),
            ("cam_from_ref", cam_from_ref, (b, v, 4, 4)),
        ):
            if t is not None and tuple(t.shape) != shape:
                raise InputError(f"{name} must be {shape}, got {tuple(t.shape)}")

    def inputs(
        self,
        joints_2d: Tensor,
        confidence: Tensor,
        intrinsics: Tensor | None = None,
        dist: Tensor | None = None,
        cam_from_ref: Tensor | None = None,
        joints_3d: Tensor | None = None,
    ) -> KeypointInputs:
        """:func:`inputs_for` this model's config, after checking the shapes."""
        self._check(joints_2d, confidence, intrinsics, dist, cam_from_ref)
        return inputs_for(self.config, joints_2d, confidence, intrinsics, dist, cam_from_ref, joints_3d)

    def fuse(self, inputs: KeypointInputs) -> KeypointFusionOutput:
        """Tokens → fusion → decoder on prepared :class:`KeypointInputs` (what :meth:`forward` does after
        :meth:`inputs`; training computes the inputs in its data workers)."""
        c = self.config
        dev = self.null_view.device
        inputs = inputs.to(dev)
        if inputs.features.shape[-1] != self.feature_dim:
            raise InputError(
                f"inputs have {inputs.features.shape[-1]} features, this model takes {self.feature_dim}"
            )
        tokens = self.embed(inputs.features)  # (B, V, J, D)
        mask = inputs.view_mask
        b, v, nj, d = tokens.shape
        if c.fusion.sin_pe:
            rank = torch.cat(
                [torch.zeros(b, 1, dtype=torch.long, device=dev), mask[:, 1:].long().cumsum(1)], 1
            )  # view 0 → 0, others 1, 2, ... if present
            pos = rank[..., None] * nj + torch.arange(nj, device=dev)  # (B, V, J)
            tokens = tokens + sinusoidal_encoding(pos, d).to(tokens.dtype)
        tokens = torch.cat([tokens, self.null_view.expand(b, 1, nj, d)], 1)  # (B, V+1, J, D)
        keys = torch.cat([mask, torch.ones(b, 1, dtype=torch.bool, device=dev)], 1)
        fused = self.fusion(tokens.reshape(b, (v + 1) * nj, d), keys)  # (B, J, D)
        joints = self.decoder(fused).float()  # (B, J, 3) hand frame
        if c.residual:
            joints = joints + inputs.base
        if self.global_branch is not None:  # the hint in decimetres in, metres out
            flat = inputs.base.reshape(b, 3 * nj).to(tokens.dtype) * 10.0
            if c.use_world:
                world = inputs.world
                if world is None:
                    world = torch.zeros(b, 3 * nj + 1, device=dev)
                w = world.to(tokens.dtype)
                flat = torch.cat([flat, w[:, :-1] * 10.0, w[:, -1:]], -1)
            joints = joints + self.global_branch(flat).reshape(b, nj, 3).float() * 0.1
        joints = joints @ inputs.rotation.transpose(-1, -2)  # view 0's frame
        joints = joints - joints[:, :1]
        joints = torch.where(mask.any(1)[:, None, None], joints, torch.full_like(joints, float("nan")))
        return KeypointFusionOutput(joints=joints, view_mask=mask, points=inputs.points)

    def forward(
        self,
        joints_2d: Tensor,
        confidence: Tensor,
        intrinsics: Tensor | None = None,
        dist: Tensor | None = None,
        cam_from_ref: Tensor | None = None,
        joints_3d: Tensor | None = None,
    ) -> KeypointFusionOutput:
        """Fuse per-view detections (shapes as :func:`keypoint_features`; intrinsics / dist are used
        with ``use_camera``, cam_from_ref with ``use_extrinsics``, joints_3d with ``use_world``, and
        ignored otherwise). A sample with no detection at all gets NaN joints."""
        return self.fuse(self.inputs(joints_2d, confidence, intrinsics, dist, cam_from_ref, joints_3d))

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def keypoint_config_from(spec: str | Path | KeypointFusionConfig | dict[str, Any]) -> KeypointFusionConfig:
    """A :class:`KeypointFusionConfig` from a preset name (``configs/models/<name>.yaml``), a YAML path,
    a plain dict or a config (:func:`~.config.model_config_from`, which knows both kinds)."""
    if isinstance(spec, KeypointFusionConfig):
        return spec
    if isinstance(spec, dict):
        return from_dict(KeypointFusionConfig, spec)
    cfg = model_config_from(spec)
    if not isinstance(cfg, KeypointFusionConfig):
        raise ConfigError(f"'{spec}' is a HandMvNet model config, not a keypoint-fusion one (kind: {KIND})")
    return cfg


def build_keypoint_fusion(spec: str | Path | KeypointFusionConfig | dict[str, Any]) -> KeypointFusionNet:
    """A :class:`KeypointFusionNet` (random weights) from a preset name, YAML path, dict or config."""
    return KeypointFusionNet(keypoint_config_from(spec))


def is_keypoint_config(data: Any) -> bool:
    """True when ``data`` (a plain dict or a config) describes this variant."""
    if isinstance(data, KeypointFusionConfig):
        return True
    return isinstance(data, dict) and data.get("kind") == KIND
