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
    """``cos`` and signed ``sin`` tables ``(T, dims)`` for :func:`apply_rope`.

    The sign of ``rotate_half`` is folded into ``sin`` so that applying the rotation is two
    multiplies and an add. Angles are computed in float64, then cast to ``dtype``.
    """
    if dims % 4:
        raise ValueError(f"2D RoPE needs a multiple of 4 dims, got {dims}")
    num_freqs = dims // 4
    inv_freq = base ** (
        -torch.arange(num_freqs, dtype=torch.float64, device=positions.device) / num_freqs
    )
    pos = positions.to(torch.float64)
    angles_y = pos[:, :1] * inv_freq
    angles_x = pos[:, 1:] * inv_freq
    angles = torch.cat([angles_y, angles_y, angles_x, angles_x], dim=-1)
    sign = torch.ones(dims, dtype=torch.float64, device=positions.device)
    sign.view(2, 2, num_freqs)[:, 0] = -1.0
    return angles.cos().to(dtype), (angles.sin() * sign).to(dtype)


def _swap_halves(x: Tensor) -> Tensor:
    """``[y1, y2, x1, x2] -> [y2, y1, x2, x1]`` on the last dim (each piece ``dims/4`` long)."""
    return x.unflatten(-1, (2, 2, x.shape[-1] // 4)).flip(-2).flatten(-3)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor, *, inverse: bool = False) -> Tensor:
    """Rotate ``x (..., T, dims)`` by tables ``(T, dims)`` from :func:`rope_tables`.

    ``inverse=True`` applies the inverse (transposed) rotation.
    """
    swapped = _swap_halves(x)
    return x * cos - swapped * sin if inverse else x * cos + swapped * sin
