"""VGGT's 2D rotary position embedding, as tables built once and applied elementwise.

On a range of ``f`` head dims the first ``f/2`` rotate by the patch row ``y`` and the last ``f/2``
by the column ``x``. Inside each axis half of size ``a`` the pairing is rotate-half
(``k`` with ``k + a/2``), ``angle_k = pos * base^(-k / (a/2))`` and
``x' = x cos + rotate_half(x) sin`` with ``rotate_half([x1, x2]) = [-x2, x1]``
(``vggt/layers/rope.py``). Special tokens sit at ``(0, 0)`` (no rotation); the patch at
``(row r, col c)`` sits at ``(r + 1, c + 1)``.
"""

from __future__ import annotations

import torch
from torch import Tensor

ROPE_BASE = 100.0


def grid_positions(grid_size: tuple[int, int], num_special_tokens: int = 0, device=None) -> Tensor:
    """Integer ``(y, x)`` positions ``(T, 2)`` of one frame's tokens, specials first.

    ``T = num_special_tokens + h * w``; patches are row-major (row outer, column inner).
    """
    height, width = grid_size
    y, x = torch.meshgrid(
        torch.arange(1, height + 1, device=device),
        torch.arange(1, width + 1, device=device),
        indexing="ij",
    )
    patches = torch.stack([y.reshape(-1), x.reshape(-1)], dim=-1)
    special = torch.zeros(num_special_tokens, 2, dtype=patches.dtype, device=device)
    return torch.cat([special, patches], dim=0)


def rope_tables(
    positions: Tensor, dims: int, *, base: float = ROPE_BASE, dtype=torch.float32
) -> tuple[Tensor, Tensor]:
    """``cos`` ``(..., T, dims)`` and ``sin`` ``(..., T, 2, dims/4)`` tables for :func:`apply_rope`.

    ``positions (..., T, 2)`` are ``(y, x)`` (integer grid indices, or any real values such as ray
    angles). ``cos`` is laid out like the features (``[y, y, x, x]`` quarters); ``sin`` holds one
    copy per axis (``[y, x]``). Angles are computed in float64, then cast to ``dtype``.
    """
    if dims % 4:
        raise ValueError(f"2D RoPE needs a multiple of 4 dims, got {dims}")
    num_freqs = dims // 4
    inv_freq = base ** (
        -torch.arange(num_freqs, dtype=torch.float64, device=positions.device) / num_freqs
    )
    angles = positions.to(torch.float64).unsqueeze(-1) * inv_freq  # (..., T, 2 axes, num_freqs)
    cos = angles.cos().unsqueeze(-2).expand(*angles.shape[:-1], 2, num_freqs)
    return cos.reshape(*angles.shape[:-2], dims).to(dtype).contiguous(), angles.sin().to(dtype)


def add_rotated_(out: Tensor, x: Tensor, sin: Tensor, *, inverse: bool = False) -> Tensor:
    """In place: ``out += rotate_half(x) * sin`` per axis (``out`` already holds ``x * cos``).

    Per axis quarter pair ``(x1, x2)`` this completes ``x1' = x1 cos - x2 sin`` and
    ``x2' = x2 cos + x1 sin``; ``inverse=True`` flips the sign of ``sin``. ``out`` may be a
    strided view; only in-place ops on it are used, so autograd works through it.
    """
    halves = x.unflatten(-1, (2, 2, x.shape[-1] // 4))  # (..., T, axis, half, freq)
    out_halves = out.unflatten(-1, halves.shape[-3:])
    sign = 1.0 if inverse else -1.0
    out_halves[..., 0, :].addcmul_(halves[..., 1, :], sin, value=sign)
    out_halves[..., 1, :].addcmul_(halves[..., 0, :], sin, value=-sign)
    return out


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor, *, inverse: bool = False) -> Tensor:
    """Rotate ``x (..., T, dims)`` by the tables of :func:`rope_tables` (``x cos + rot(x) sin``).

    ``inverse=True`` applies the inverse (transposed) rotation.
    """
    return add_rotated_(x * cos, x, sin, inverse=inverse)
