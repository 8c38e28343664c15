"""Inference preparation: BatchNorm folded into the preceding convolutions, channels-last memory,
device and dtype, and optionally the convolutional parts compiled with TorchInductor (with weight
freezing, so convolutions are pre-packed and fused with their ReLU / residual add). The prepared model
computes the same function as the eval-mode original (up to rounding) but can no longer be trained
or saved as a handmvnet checkpoint (its BN layers are gone).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def _pairs(parent: nn.Module) -> list[tuple[str, str]]:
    """(conv, bn) child names of ``parent`` where the BN directly follows the conv in its forward:
    ``conv``/``bn``, ``convN``/``bnN``, ``conv1``/``bn`` (the 2D head), and consecutive Sequential items."""
    names = dict(parent.named_children())
    out = []
    if isinstance(parent, nn.Sequential):
        keys = list(names)
        out += [(a, b) for a, b in zip(keys[:-1], keys[1:])]
    for n in names:
        if n.startswith("conv"):
            suffix = n[4:]
            for bn in (f"bn{suffix}", "bn" if suffix in ("", "1") and f"bn{suffix}" not in names else None):
                if bn in names:
                    out.append((n, bn))
                    break
    return out


def fuse_batchnorm(model: nn.Module) -> int:
    """Fold every plain ``BatchNorm2d`` that directly follows a ``Conv2d`` into it (eval mode only).

    Returns the number of folded pairs. BN subclasses (timm's BatchNormAct2d, which also applies an
    activation) are left alone.
    """
    if model.training:
        raise RuntimeError("fuse_batchnorm needs an eval-mode model")
    count = 0
    for parent in list(model.modules()):
        for conv_name, bn_name in _pairs(parent):
            conv, bn = getattr(parent, conv_name), getattr(parent, bn_name)
            if type(conv) is nn.Conv2d and type(bn) is nn.BatchNorm2d and bn.track_running_stats:
                setattr(parent, conv_name, fuse_conv_bn_eval(conv, bn))
                setattr(parent, bn_name, nn.Identity())
                count += 1
    return count


class CompiledModule(nn.Module):
    """``torch.compile`` of ``module`` (inference only), compiled on first call with weight freezing.

    Keeps the wrapped module's ``channels`` / ``reductions`` / ``levels`` / ``out_channels``
    attributes, so it can stand in for a backbone or sampler. Each new input shape compiles once more.
    """

    def __init__(self, module: nn.Module):
        super().__init__()
        self.inner = module
        for attr in ("channels", "reductions", "levels", "out_channels"):
            if hasattr(module, attr):
                setattr(self, attr, getattr(module, attr))
        self._compiled = torch.compile(module, dynamic=False)

    def forward(self, *args, **kwargs):
        import torch._inductor.config as inductor_config

        with inductor_config.patch(freezing=True):
            return self._compiled(*args, **kwargs)


def prepare_for_inference(
    model: nn.Module,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    channels_last: bool = True,
    fuse: bool = True,
    compile: bool = False,
) -> nn.Module:
    """Eval mode, BN folded (``fuse``), moved to ``device`` / ``dtype``, channels-last 4-D weights.

    With ``compile`` the backbone, 2D head and point sampler are compiled (TorchInductor with
    freezing: convolutions fused with their ReLU / residual add); the first forward pass then takes
    tens of seconds.
    """
    model = model.eval()
    if fuse:
        fuse_batchnorm(model)
    model = model.to(device=device, dtype=dtype)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    if compile:
        for name in ("backbone", "head", "sampler"):
            setattr(model, name, CompiledModule(getattr(model, name)))
    return model
