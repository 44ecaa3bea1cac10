"""Structural checks the test suite can afford: which tensors a computation creates.

:class:`ShapeRecorder` sees every tensor every ATen op returns (forward and backward, inside
fused kernels' decompositions too), so an ``N x N`` attention matrix cannot go unnoticed
however it is made; :func:`square_shapes` picks those out.
"""

from __future__ import annotations

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves


class ShapeRecorder(TorchDispatchMode):
    """Context manager: ``shapes`` lists the shape of every tensor an op produced in it."""

    def __init__(self):
        super().__init__()
        self.shapes: list[tuple[int, ...]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        self.shapes.extend(tuple(t.shape) for t in tree_leaves(out) if isinstance(t, torch.Tensor))
        return out


def square_shapes(shapes: list[tuple[int, ...]], n: int) -> list[tuple[int, ...]]:
    """The shapes with ``n`` in two or more dims: an ``n x n`` (attention) matrix."""
    return [s for s in shapes if sum(d == n for d in s) >= 2]
