"""Transformer layers of the aggregator (VGGT's Block/Attention, with a swappable PE).

Parameter names follow VGGT (``attn.qkv``, ``attn.q_norm``, ``ls1.gamma``, ``mlp.fc1``...) so that
an official checkpoint maps onto them one to one.
"""

from __future__ import annotations

from typing import Literal

import torch
from timm.layers import LayerScale, Mlp
from torch import Tensor, nn

from mvdepth.pe import PEContext

AttentionKind = Literal["frame", "global"]


class Attention(nn.Module):
    """Multi-head self-attention whose positional encoding comes from a :class:`PEContext`.

    qk-LayerNorm (per head, over ``head_dim``) runs before the PE, as in VGGT and in the PRoPE/DPPE
    trainers.
    """

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, qk_norm: bool = True):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"dim {dim} is not divisible by num_heads {num_heads}")
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, pe: PEContext, kind: AttentionKind) -> Tensor:
        """``x (rows, N, C)``: ``(B * S, T, C)`` for frame attention, ``(B, S * T, C)`` global."""
        rows, n, channels = x.shape
        qkv = self.qkv(x).reshape(rows, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # (rows, heads, N, head_dim)
        q, k = self.q_norm(q), self.k_norm(k)
        out = pe.frame_attention(q, k, v) if kind == "frame" else pe.attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(rows, n, channels))


class Block(nn.Module):
    """Pre-norm transformer block: ``x + ls1(attn(norm1(x)))``, then ``x + ls2(mlp(norm2(x)))``."""

    def __init__(
        self,
        dim: int,
        num_heads: int,
        mlp_ratio: float = 4.0,
        init_values: float = 0.01,
        qk_norm: bool = True,
    ):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, init_values=init_values)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, hidden_features=int(dim * mlp_ratio), act_layer=nn.GELU)
        self.ls2 = LayerScale(dim, init_values=init_values)

    def forward(self, x: Tensor, pe: PEContext, kind: AttentionKind) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), pe, kind))
        return x + self.ls2(self.mlp(self.norm2(x)))


def run_block(block: Block, x: Tensor, pe: PEContext, kind: AttentionKind, checkpoint: bool):
    """Run ``block``, through ``torch.utils.checkpoint`` when ``checkpoint`` and grads are on."""
    if checkpoint and torch.is_grad_enabled():
        return torch.utils.checkpoint.checkpoint(block, x, pe, kind, use_reentrant=False)
    return block(x, pe, kind)
