"""Image encoders through timm, each declaring its feature levels' channels and strides.

A backbone maps images (N, 3, S, S) ImageNet-normalised to a list of feature maps
(N, C_i, S/r_i, S/r_i); ``channels[i]`` = C_i and ``reductions[i]`` = r_i, as timm's ``features_only``
contract. Weights are never downloaded silently: ``pretrained=True`` uses timm's mechanism and stops
with :class:`~handmvnet.errors.OfflineError` when the network is off; a path loads a local file.
"""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import Tensor, nn

from ..errors import ConfigError, InputError, OfflineError
from .config import BackboneConfig


def _offline() -> bool:
    return any(
        os.environ.get(k, "").lower() in ("1", "true", "yes") for k in ("HF_HUB_OFFLINE", "TIMM_OFFLINE")
    )


def load_weights_file(path: str | Path) -> dict[str, Tensor]:
    """A state dict from a local ``.safetensors`` / ``.pth`` / ``.pt`` file (no arbitrary unpickling)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("pretrained weights file not found", path)
    if path.suffix == ".safetensors":
        try:
            from safetensors.torch import load_file
        except ImportError:
            raise InputError("reading .safetensors needs the 'safetensors' package", path) from None
        return load_file(str(path))
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - any failure is a bad file for the user
        raise InputError(
            f"cannot read weights ({type(e).__name__}: {str(e).splitlines()[0][:120]})", path
        ) from None
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and isinstance(sd.get(key), dict):
            sd = sd[key]
    if not isinstance(sd, dict) or not all(isinstance(v, Tensor) for v in sd.values()):
        raise InputError("weights file does not hold a state dict of tensors", path)
    return sd


def _create_timm(name: str, pretrained: bool | str, **kwargs) -> nn.Module:
    import timm

    if pretrained is True:
        if _offline():
            raise OfflineError(
                f"pretrained weights for '{name}' need the network, but HF_HUB_OFFLINE is set; "
                "give a local file as 'backbone.pretrained: /path/weights.safetensors' or 'pretrained: false'"
            )
        try:
            return timm.create_model(name, pretrained=True, **kwargs)
        except (OSError, RuntimeError, ValueError) as e:
            raise OfflineError(
                f"cannot fetch pretrained weights for '{name}' "
                f"({type(e).__name__}: {str(e).splitlines()[0][:150]}); "
                "give a local file as 'backbone.pretrained: /path/weights.safetensors'"
            ) from None
    try:
        return timm.create_model(name, pretrained=False, **kwargs)
    except RuntimeError as e:
        raise ConfigError(f"backbone.name: {e}") from None


def _load_into(module: nn.Module, path: str | Path) -> None:
    """Load a full-model state dict into a (possibly truncated) timm model; every kept key must match."""
    sd = load_weights_file(path)
    own = module.state_dict()
    missing = [k for k in own if k not in sd]
    if missing:
        raise InputError(f"weights lack {len(missing)} backbone tensors (first: '{missing[0]}')", path)
    bad = [k for k in own if sd[k].shape != own[k].shape]
    if bad:
        raise InputError(
            f"weights tensor '{bad[0]}' has shape {tuple(sd[bad[0]].shape)}, "
            f"expected {tuple(own[bad[0]].shape)}",
            path,
        )
    module.load_state_dict({k: sd[k] for k in own}, strict=True)


class ResNetTrunk(nn.Module):
    """A timm ResNet cut after ``layer{last_layer}``; with ``stride1_last`` that layer has stride 1 and
    no dilation (the paper's 1024×32×32 map for ResNet50 at 256 input). ImageNet weights fit unchanged:
    only strides change, not shapes. Returns one level: [(N, C, S/r, S/r)].
    """

    def __init__(
        self, name: str, last_layer: int = 3, stride1_last: bool = True, pretrained: bool | str = False
    ):
        super().__init__()
        if not 1 <= last_layer <= 4:
            raise ConfigError(f"backbone.last_layer must be 1..4, got {last_layer}")
        net = _create_timm(name, pretrained if pretrained is True else False)
        if not all(hasattr(net, a) for a in ("conv1", "bn1", "layer1")):
            raise ConfigError(f"backbone '{name}' is not a timm ResNet (kind: resnet)")
        if isinstance(pretrained, str):
            _load_into(net, pretrained)
        for i in range(last_layer + 1, 5):
            delattr(net, f"layer{i}")
        for a in ("global_pool", "fc"):
            if hasattr(net, a):
                delattr(net, a)
        reduction = 4 * 2 ** (last_layer - 1)
        if stride1_last and last_layer > 1:
            block = getattr(net, f"layer{last_layer}")[0]
            for m in block.modules():
                if isinstance(m, nn.Conv2d) and m.stride != (1, 1):
                    m.stride = (1, 1)
                elif isinstance(m, nn.AvgPool2d) and m.stride not in (1, (1, 1)):
                    m.stride, m.kernel_size = 1, 1
            reduction //= 2
        self.net = net
        self.last_layer = last_layer
        self.channels = [int(net.feature_info[last_layer]["num_chs"])]
        self.reductions = [reduction]

    def forward(self, x: Tensor) -> list[Tensor]:
        n = self.net
        x = n.maxpool(n.act1(n.bn1(n.conv1(x))))
        for i in range(1, self.last_layer + 1):
            x = getattr(n, f"layer{i}")(x)
        return [x]


class TimmFeatures(nn.Module):
    """A timm ``features_only`` model (HRNet: its four branches, ``feature_location=''``)."""

    def __init__(self, name: str, kind: str, out_indices: list[int] | None, pretrained: bool | str = False):
        super().__init__()
        kwargs: dict = {"features_only": True}
        if kind == "hrnet":
            kwargs["feature_location"] = ""
            out_indices = out_indices or [1, 2, 3, 4]
        if out_indices is not None:
            kwargs["out_indices"] = tuple(out_indices)
        self.net = _create_timm(name, pretrained if pretrained is True else False, **kwargs)
        if isinstance(pretrained, str):
            _load_into(self.net, pretrained)
        self.channels = list(self.net.feature_info.channels())
        self.reductions = list(self.net.feature_info.reduction())

    def forward(self, x: Tensor) -> list[Tensor]:
        return list(self.net(x))


def build_backbone(cfg: BackboneConfig) -> nn.Module:
    """The backbone of ``cfg``; it has ``channels`` and ``reductions`` lists, one entry per level."""
    if cfg.kind == "resnet":
        return ResNetTrunk(cfg.name, cfg.last_layer, cfg.stride1_last, cfg.pretrained)
    return TimmFeatures(cfg.name, cfg.kind, cfg.out_indices, cfg.pretrained)
