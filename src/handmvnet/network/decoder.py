"""Chebyshev graph-convolution joint decoder (PAPER §2): d → 256 → 64 → 3 over the 21-joint hand graph.

Graph: the 20 bones of :func:`handmvnet.skeleton.adjacency`; adjacency = row-normalised (A + I);
L = I − adjacency (no λmax rescaling); order K = 2, terms T0 = I, T1 = L, T2 = 2L² − I.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .. import skeleton


def chebyshev_basis() -> Tensor:
    """(3, 21, 21) float32: T0 = I, T1 = L, T2 = 2L² − I of the hand graph's L = I − D⁻¹(A + I)."""
    a = skeleton.adjacency(self_loops=True)
    adj = a / a.sum(1, keepdims=True)
    eye = np.eye(len(a))
    lap = eye - adj
    return torch.from_numpy(np.stack([eye, lap, 2 * lap @ lap - eye])).float()


class ChebConv(nn.Module):
    """y = Σ_k T_k x W_k + b. x (B, J, in) → (B, J, out); weight (3, in, out), bias (out,)."""

    def __init__(self, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(3, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(out_dim))
        nn.init.xavier_uniform_(self.weight)

    def forward(self, x: Tensor, basis: Tensor) -> Tensor:
        tx = torch.einsum("kij,bjc->bkic", basis.to(x.dtype), x)  # (B, 3, J, in)
        return torch.einsum("bkic,kco->bio", tx, self.weight.to(x.dtype)) + self.bias.to(x.dtype)


class GraphJointDecoder(nn.Module):
    """Chebyshev convolutions d → hidden... → 3 with LeakyReLU between. (B, J, d) → (B, J, 3) metres."""

    def __init__(
        self, in_dim: int, hidden: list[int] | tuple[int, ...] = (256, 64), negative_slope: float = 0.01
    ):
        super().__init__()
        dims = [in_dim, *hidden, 3]
        self.convs = nn.ModuleList(ChebConv(i, o) for i, o in zip(dims[:-1], dims[1:]))
        self.negative_slope = negative_slope
        self.register_buffer("basis", chebyshev_basis(), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        for i, conv in enumerate(self.convs):
            x = conv(x, self.basis)
            if i < len(self.convs) - 1:
                x = F.leaky_relu(x, self.negative_slope)
        return x
