"""Point feature sampler: per backbone level a 1×1 conv, BN, ReLU on the whole map, then bilinear
sampling (``align_corners=True``, zero padding) at the predicted joint locations.

Joint locations arrive as cell coordinates of the head's heatmap (h cells over the crop). Each level
covers the same crop at its own resolution, so the coordinates are rescaled to that level's cells with
:func:`~handmvnet.geometry.crops.rescale_hm` (fixing the reference code's defect 3) before
:func:`~handmvnet.geometry.crops.hm_to_grid`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry.crops import hm_to_grid, rescale_hm


def sample_points(features: Tensor, points_hm: Tensor, hm_size: int) -> Tensor:
    """Bilinear features (N, J, C) of ``features`` (N, C, h', w') at ``points_hm`` (N, J, 2).

    ``points_hm`` are cell coordinates on a square map of ``hm_size`` cells covering the same crop as
    ``features``; outside the map the features are zero.
    """
    hh, ww = features.shape[-2:]
    pts = points_hm
    if (hh, ww) != (hm_size, hm_size):
        pts = torch.stack([rescale_hm(pts[..., 0], hm_size, ww), rescale_hm(pts[..., 1], hm_size, hh)], -1)
    grid = hm_to_grid(pts, (ww, hh)).to(features.dtype)[:, :, None, :]  # (N, J, 1, 2)
    out = F.grid_sample(features, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[..., 0].transpose(1, 2)  # (N, J, C)


class LevelSampler(nn.Module):
    """1×1 conv C→c, BN, ReLU, then :func:`sample_points`. (N, C, h', w'), (N, J, 2) → (N, J, c)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1)
        self.bn = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, features: Tensor, points_hm: Tensor, hm_size: int) -> Tensor:
        return sample_points(self.relu(self.bn(self.conv(features))), points_hm, hm_size)


class PointSampler(nn.Module):
    """One :class:`LevelSampler` per chosen level; their features are concatenated (N, J, Σc)."""

    def __init__(self, in_channels: list[int], out_channels: list[int], levels: list[int]):
        super().__init__()
        self.levels = list(levels)
        self.branches = nn.ModuleList(LevelSampler(c, o) for c, o in zip(in_channels, out_channels))
        self.out_channels = sum(out_channels)

    def forward(self, feats: list[Tensor], points_hm: Tensor, hm_size: int) -> Tensor:
        """feats: every backbone level; points_hm (N, J, 2) cells of the ``hm_size`` head map."""
        return torch.cat([b(feats[i], points_hm, hm_size) for b, i in zip(self.branches, self.levels)], -1)
