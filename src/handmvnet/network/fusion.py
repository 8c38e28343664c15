"""Multi-view attention fusion of the joint tokens (PAPER §2).

Tokens are view-major, t = v·J + j, view 0 being the reference view. With L (odd) layers:
(L−1)/2 self-attention layers over all V·J tokens, one cross-attention layer whose queries are the
reference view's J tokens and whose keys/values are the other views' tokens, then (L−1)/2
self-attention layers over the J remaining tokens. Missing views are masked out of every key set.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class AttentionBlock(nn.Module):
    """Post-norm attention block: x = LN1(Attn(q, kv) + q); x = LN2(FFN(x) + x).

    Attention: ``heads`` × ``head_dim``, q/k/v linear without bias, output Linear(inner→d) + dropout.
    FFN: LN → Linear(d→ff) → GELU → Dropout → Linear(ff→d) → Dropout.
    """

    def __init__(
        self, dim: int, heads: int = 8, head_dim: int = 128, ff_dim: int = 128, dropout: float = 0.1
    ):
        super().__init__()
        inner = heads * head_dim
        self.heads = heads
        self.to_q = nn.Linear(dim, inner, bias=False)
        self.to_k = nn.Linear(dim, inner, bias=False)
        self.to_v = nn.Linear(dim, inner, bias=False)
        self.to_out = nn.Linear(inner, dim)
        self.attn_drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.ff_norm = nn.LayerNorm(dim)
        self.ff_fc1 = nn.Linear(dim, ff_dim)
        self.ff_act = nn.GELU()
        self.ff_drop1 = nn.Dropout(dropout)
        self.ff_fc2 = nn.Linear(ff_dim, dim)
        self.ff_drop2 = nn.Dropout(dropout)

    def attention(self, q_in: Tensor, kv_in: Tensor, key_mask: Tensor | None = None) -> Tensor:
        """Multi-head attention (B, Q, d) of queries q_in (B, Q, d) over kv_in (B, K, d).

        key_mask (B, K) bool, True = the key takes part (None: all do).
        """
        b, nq, _ = q_in.shape
        nk = kv_in.shape[1]
        q = self.to_q(q_in).view(b, nq, self.heads, -1).transpose(1, 2)  # (B, H, Q, Dh)
        k = self.to_k(kv_in).view(b, nk, self.heads, -1).transpose(1, 2)
        v = self.to_v(kv_in).view(b, nk, self.heads, -1).transpose(1, 2)
        mask = None if key_mask is None else key_mask[:, None, None, :]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        out = out.transpose(1, 2).reshape(b, nq, -1)  # (B, Q, H·Dh)
        return self.attn_drop(self.to_out(out))

    def ffn(self, x: Tensor) -> Tensor:
        return self.ff_drop2(self.ff_fc2(self.ff_drop1(self.ff_act(self.ff_fc1(self.ff_norm(x))))))

    def forward(self, q_in: Tensor, kv_in: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        """q_in (B, Q, d), kv_in (B, K, d) (None: self-attention) → (B, Q, d)."""
        x = self.norm1(self.attention(q_in, q_in if kv_in is None else kv_in, key_mask) + q_in)
        return self.norm2(self.ffn(x) + x)


class MultiViewFusion(nn.Module):
    """(L−1)/2 self layers over all tokens, 1 cross layer (reference-view queries), (L−1)/2 self layers."""

    def __init__(
        self,
        dim: int,
        layers: int = 5,
        heads: int = 8,
        head_dim: int = 128,
        ff_dim: int = 128,
        dropout: float = 0.1,
        num_joints: int = 21,
    ):
        super().__init__()
        if layers < 1 or layers % 2 != 1:
            raise ValueError(f"fusion layers must be odd, got {layers}")
        self.num_joints = num_joints
        self.layers = nn.ModuleList(
            AttentionBlock(dim, heads, head_dim, ff_dim, dropout) for _ in range(layers)
        )

    def forward(self, tokens: Tensor, view_mask: Tensor | None = None) -> Tensor:
        """tokens (B, V·J, d) view-major with the reference view first → fused (B, J, d).

        view_mask (B, V) bool, True = the view is present (None: all are; view 0 must be present).
        """
        b, n, _ = tokens.shape
        nj = self.num_joints
        n_pre = (len(self.layers) - 1) // 2
        key_mask = None
        if view_mask is not None and not bool(view_mask.all()):
            key_mask = view_mask.repeat_interleave(nj, dim=1)  # (B, V·J)
        x = tokens
        for layer in self.layers[:n_pre]:
            x = layer(x, None, key_mask)
        x = self.layers[n_pre](x[:, :nj], x[:, nj:], None if key_mask is None else key_mask[:, nj:])
        for layer in self.layers[n_pre + 1 :]:
            x = layer(x)
        return x  # (B, J, d)
