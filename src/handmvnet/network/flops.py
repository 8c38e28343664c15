"""FLOP counting with :class:`torch.utils.flop_counter.FlopCounterMode`.

A multiply-add counts as 2 FLOP (FlopCounterMode's convention for convolutions, matrix products and
scaled-dot-product attention); element-wise ops, norms, softmax and grid sampling are not counted.
"""

from __future__ import annotations

import torch
from torch import nn


def example_inputs(model: nn.Module, views: int, batch: int = 1, dtype: torch.dtype = torch.float32,
                   device: str | torch.device = "cpu", seed: int = 0) -> dict[str, torch.Tensor]:
    """Plausible random inputs for ``model``: crops, boxes inside a 640×480 image, intrinsics, extrinsics."""
    g = torch.Generator().manual_seed(seed)
    s = model.config.input_size
    images = torch.randn(batch, views, 3, s, s, generator=g)
    x0 = 100 + 200 * torch.rand(batch, views, 1, generator=g)
    y0 = 50 + 150 * torch.rand(batch, views, 1, generator=g)
    side = 120 + 80 * torch.rand(batch, views, 1, generator=g)
    boxes = torch.cat([x0, y0, x0 + side, y0 + side], -1)
    k = torch.tensor([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]]).expand(batch, views, 3, 3).clone()
    out = {"images": images.to(device, dtype), "boxes": boxes.to(device)}
    if model.config.use_camera:
        out["intrinsics"] = k.to(device)
    return out


def count_flops(model: nn.Module, inputs: dict[str, torch.Tensor]) -> dict[str, int]:
    """FLOP of one forward pass of ``model(**inputs)`` (whole batch): {"total": n, "<module>": n, ...}.

    Per-top-level-module totals are included (backbone, head, sampler, fusion, decoder, ...).
    """
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False, depth=2)
    with torch.inference_mode(), counter:
        model(**inputs)
    out = {"total": int(counter.get_total_flops())}
    for name, ops in counter.get_flop_counts().items():
        parts = name.split(".")
        if len(parts) == 2:
            out[parts[1]] = int(sum(ops.values()))
    return out
