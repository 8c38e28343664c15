"""Typed configuration of the HandMvNet network (one :class:`ModelConfig` per preset YAML).

Only :func:`model_config_from` turns raw data (a preset name, a YAML path, a dict) into a
:class:`ModelConfig`; the modules take explicit arguments built from it in :mod:`.model`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from ..codec import InputConfig
from ..config import from_dict, load_yaml
from ..errors import ConfigError


@dataclass
class BackboneConfig:
    """Image encoder.

    ``kind``: ``resnet`` (a timm ResNet truncated after ``last_layer``; with ``stride1_last`` the last
    kept layer runs at stride 1 without dilation, as in the paper), ``hrnet`` (a timm HRNet, all four
    branches) or ``timm`` (any timm ``features_only`` model, levels ``out_indices``).
    ``pretrained``: false, true (timm's own weights; needs the network) or a local weights file
    (``.pth`` / ``.pt`` / ``.safetensors``) holding the full timm model's state dict.
    """

    name: str = "resnet50"
    kind: Literal["resnet", "hrnet", "timm"] = "resnet"
    pretrained: bool | str = False
    last_layer: int = 3
    stride1_last: bool = True
    out_indices: list[int] | None = None


@dataclass
class HeadConfig:
    """2D joint head and soft-argmax.

    ``kind``: ``conv1x1`` (1×1 conv C→``hidden``, BN, ReLU, 1×1 conv →21; the paper's ResNet head) or
    ``conv3x3_s2`` (one 3×3 conv of stride 2; the HRNet head). ``level``: the backbone level it reads.
    ``softargmax_beta``: softmax temperature factor (logits × beta), optionally ``learnable_beta``.
    ``reference_x1000``: the reference code's ×1000 logits (a hard argmax; its defect 1) — only for
    reproducing the reference forward pass.
    """

    kind: Literal["conv1x1", "conv3x3_s2"] = "conv1x1"
    level: int = -1
    hidden: int = 512
    softargmax_beta: float = 1.0
    learnable_beta: bool = False
    reference_x1000: bool = False


@dataclass
class SamplerConfig:
    """Point feature sampler: per backbone level, 1×1 conv C→c, BN, ReLU, then bilinear sampling.

    ``levels``: the backbone levels sampled (null: all). ``channels``: output channels per level
    (null: ``ratio`` × the level's channels). ``detach_points``: sample at the 2D joints without
    letting the 3D losses move them (the gradient reaches the features, not the sampling positions or
    the joint PE); off in the paper's network, where the 3D losses also pull on the 2D head.
    ``reference_level_grid``: normalise the head's cell coordinates by each level's own size instead
    of rescaling them to that level (the reference code's defect 3: on levels of another size than
    the head's map the points land in the wrong place or off the map) — only for reproducing the
    reference forward pass (the ``paper_reference*`` presets); see :mod:`.sampler`.
    """

    levels: list[int] | None = None
    channels: list[int] | None = None
    ratio: float = 0.5
    detach_points: bool = False
    reference_level_grid: bool = False


@dataclass
class FusionConfig:
    """Multi-view attention fusion: ``layers`` (odd) = (L−1)/2 self, 1 cross, (L−1)/2 self."""

    layers: int = 5
    heads: int = 8
    head_dim: int = 128
    ff_dim: int = 128
    dropout: float = 0.1
    sin_pe: bool = True
    joint_pe: bool = True


@dataclass
class DecoderConfig:
    """Chebyshev graph-convolution joint decoder (order K = 2), widths ``hidden`` then 3."""

    hidden: list[int] = field(default_factory=lambda: [256, 64])
    negative_slope: float = 0.01


@dataclass
class RootConfig:
    """Absolute root. ``branch``: the learned root branch (attention over the V wrist tokens).
    ``triangulate``: with calibrated cameras, the predictor (:mod:`handmvnet.predictor`) places the hand
    on its predicted 2D joints triangulated across views (with distortion) instead of using the root
    branch."""

    branch: bool = False
    layers: int = 3
    hidden: int = 64
    triangulate: bool = True


@dataclass
class ModelConfig:
    """The whole network. ``use_camera``: the with-camera mode (crop PE from boxes + intrinsics).
    ``num_views``: the trained view count (any V ≤ it at inference). ``input_size``: crop side S.
    ``input``: how crops are cut and normalised (:class:`~handmvnet.codec.InputConfig`), the contract
    that training, eval and infer all read from the checkpoint."""

    name: str = "handmvnet"
    num_views: int = 8
    input_size: int = 256
    use_camera: bool = True
    reference_view: int = 0
    backbone: BackboneConfig = field(default_factory=BackboneConfig)
    head: HeadConfig = field(default_factory=HeadConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    fusion: FusionConfig = field(default_factory=FusionConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    root: RootConfig = field(default_factory=RootConfig)
    input: InputConfig = field(default_factory=InputConfig)

    def __post_init__(self) -> None:
        if self.fusion.layers < 1 or self.fusion.layers % 2 != 1:
            raise ConfigError(f"fusion.layers must be odd and positive, got {self.fusion.layers}")
        if self.num_views < 2:
            raise ConfigError(f"num_views must be at least 2, got {self.num_views}")
        if not 0 <= self.reference_view < self.num_views:
            raise ConfigError(f"reference_view must be in 0..{self.num_views - 1}, got {self.reference_view}")
        if self.head.softargmax_beta <= 0:
            raise ConfigError(f"head.softargmax_beta must be positive, got {self.head.softargmax_beta}")


#: ``kind`` of a keypoint-fusion config (:mod:`.keypoint_fusion`) in presets and checkpoints
KIND = "keypoint_fusion"


@dataclass
class KeypointFusionConfig:
    """The keypoint-fusion network (one per preset ``configs/models/keypoint_*.yaml``).

    ``kind`` tells this config from a :class:`ModelConfig` in presets and checkpoints.
    ``use_camera``: intrinsics are known (rays, PE_crop); ``use_extrinsics``: the views' poses relative
    to view 0 are known too (needs ``use_camera``). ``num_views``: the most views it takes (any 1..V at
    inference; training draws 2..V). ``width`` D: token width; ``embed_hidden``: the token MLP's hidden
    width. ``box_scale``: side of the per-view box over the joints' extent. ``fusion.joint_pe``: PE_joint
    (the 2D joint in its box), ``fusion.sin_pe``: PE_sin. ``hint``: the triangulation hint (``ransac``,
    ``dlt`` or ``none``; extrinsics only), ``hint_threshold_px`` its RANSAC inlier threshold,
    ``hint_fallback``: a joint RANSAC drops (no two views agree within the threshold) gets the DLT of
    all its views instead, as ``handmvnet baseline``'s MediaPipe-RANSAC does (false in checkpoints made
    before it existed);
    ``residual``: the decoder predicts the hint's correction; ``global_hidden`` > 0: a second
    correction of the whole hinted hand at once, an MLP 63 → H → H → 63 on the hint (the *global
    branch*, zero at the start like the decoder); ``hand_context``: the whole hint in every
    token. ``use_world``: tokens (and the global branch) also get the detector's own metric 3D hand of
    each view (MediaPipe's world landmarks, :mod:`.keypoint_fusion`). ``side``: the hand side it was
    trained for (the generator draws right hands).
    """

    kind: Literal["keypoint_fusion"] = KIND
    name: str = "keypoint_fusion"
    num_views: int = 8
    use_camera: bool = True
    use_extrinsics: bool = True
    width: int = 64
    embed_hidden: int = 64
    box_scale: float = 2.0
    hint: Literal["none", "dlt", "ransac"] = "ransac"
    hint_threshold_px: float = 15.0
    hint_fallback: bool = False
    residual: bool = True
    hand_context: bool = False
    global_hidden: int = 0
    use_world: bool = False
    side: Literal["right"] = "right"
    fusion: FusionConfig = field(
        default_factory=lambda: FusionConfig(layers=3, heads=4, head_dim=16, ff_dim=128, dropout=0.0)
    )
    decoder: DecoderConfig = field(default_factory=lambda: DecoderConfig(hidden=[128, 64]))

    def __post_init__(self) -> None:
        if self.use_extrinsics and not self.use_camera:
            raise ConfigError("use_extrinsics needs use_camera (rays need the intrinsics)")
        if self.fusion.layers < 1 or self.fusion.layers % 2 != 1:
            raise ConfigError(f"fusion.layers must be odd and positive, got {self.fusion.layers}")
        if self.num_views < 1:
            raise ConfigError(f"num_views must be at least 1, got {self.num_views}")
        if self.width < 1 or self.embed_hidden < 1:
            raise ConfigError("width and embed_hidden must be positive")
        if self.global_hidden < 0 or (self.global_hidden and not (self.residual and self.use_extrinsics)):
            raise ConfigError(
                "global_hidden needs residual: true and use_extrinsics: true (it corrects the hint)"
            )
        if not self.box_scale > 0:
            raise ConfigError(f"box_scale must be positive, got {self.box_scale}")


def preset_dir() -> Path:
    """The folder of the shipped model presets (``configs/models``)."""
    return Path(str(resources.files("handmvnet") / "configs" / "models"))


def list_presets() -> list[str]:
    """Names of the shipped model presets."""
    return sorted(p.stem for p in preset_dir().glob("*.yaml"))


def model_config_from(spec: str | Path | ModelConfig | dict[str, Any]) -> ModelConfig:
    """A :class:`ModelConfig` from a preset name, a YAML path, a plain dict or a ModelConfig (a
    ``kind: keypoint_fusion`` mapping gives a :class:`KeypointFusionConfig`)."""
    if isinstance(spec, ModelConfig):
        return spec
    if isinstance(spec, dict):
        return _typed(spec)
    path = Path(spec)
    if path.suffix in (".yaml", ".yml") or path.exists():
        data = load_yaml(path)
        return _typed(data.get("model", data), source=path)
    preset = preset_dir() / f"{spec}.yaml"
    if not preset.exists():
        raise ConfigError(f"unknown model preset '{spec}' (known: {', '.join(list_presets())})")
    return _typed(load_yaml(preset), source=preset)


def _typed(data: dict[str, Any], source: Path | None = None) -> ModelConfig:
    if isinstance(data, dict) and data.get("kind") == KIND:
        return from_dict(KeypointFusionConfig, data, source=source)  # type: ignore[return-value]
    return from_dict(ModelConfig, data, source=source)
