"""Depth metrics: L1 at the normalised scale (the paper's figure), AbsRel, RMSE and the delta
thresholds, at the normalised scale or in dataset units, with optional scale alignment.

A sample (one multi-view item) is the unit: its metrics pool the valid pixels of all its views,
and a dataset's value is the mean over its samples. Depth and targets are z-depth; a pixel counts
when ``valid`` holds, the target is finite and positive and (with ``max_depth``) at most
``max_depth`` in the units the metrics are computed in.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import Tensor

METRICS = ("l1", "absrel", "rmse", "delta1", "delta2", "delta3")
"""Lower is better for the first three, higher for the deltas (fraction of pixels with
``max(d / t, t / d) < 1.25 ** k``)."""

Alignment = Literal["none", "median", "scene"]
ALIGNMENTS = ("none", "median", "scene")


def _median(values: Tensor, mask: Tensor) -> Tensor:
    """Median of ``values`` over ``mask`` along the last dim of flattened ``(N, P)`` inputs."""
    masked = torch.where(mask, values, torch.full_like(values, float("nan")))
    return masked.nanmedian(dim=-1).values


def alignment_scale(depth: Tensor, target: Tensor, valid: Tensor, alignment: Alignment) -> Tensor:
    """Factors ``(B, S)`` that multiply ``depth`` (``(B, S, H, W)``) before the metrics.

    ``none``: 1 (the cameras are known, so the normalised scale is observable: the default);
    ``median``: per view, ``median(target) / median(depth)`` over its valid pixels;
    ``scene``: one such factor per sample over the valid pixels of all its views.
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    b, s = depth.shape[:2]
    if alignment == "none":
        return depth.new_ones(b, s)
    if alignment == "median":
        flat = (depth.reshape(b * s, -1), target.reshape(b * s, -1), valid.reshape(b * s, -1))
        ratio = _median(flat[1], flat[2]) / _median(flat[0], flat[2])
        return ratio.reshape(b, s)
    flat = (depth.reshape(b, -1), target.reshape(b, -1), valid.reshape(b, -1))
    return (_median(flat[1], flat[2]) / _median(flat[0], flat[2]))[:, None].expand(b, s)


def depth_metrics(
    depth: Tensor,
    target: Tensor,
    valid: Tensor,
    *,
    scale: Tensor | None = None,
    alignment: Alignment = "none",
    max_depth: float | None = None,
) -> dict[str, Tensor]:
    """Per-sample metrics of a batch.

    Args:
        depth: ``(B, S, H, W)`` predicted z-depth at the normalised scale (the model's output).
        target: ``(B, S, H, W)`` ground-truth z-depth at the normalised scale.
        valid: ``(B, S, H, W)`` bool.
        scale: optional ``(B,)`` factors to dataset units (the items' ``scale``: what the scene
            was divided by); both depths are multiplied by it, so the metrics come in dataset
            units (metres for ARKitScenes and WildRGB-D).
        alignment: see :func:`alignment_scale`.
        max_depth: ignore pixels whose target is beyond this, in the units above.

    Returns:
        ``{metric: (B,) float64}`` for :data:`METRICS`, plus ``"pixels"`` (valid pixel counts);
        a sample without any valid pixel gets NaN metrics and 0 pixels.
    """
    if depth.shape != target.shape or valid.shape != target.shape or depth.ndim != 4:
        raise ValueError(
            "depth, target and valid must all be (B, S, H, W); got "
            f"{tuple(depth.shape)}, {tuple(target.shape)}, {tuple(valid.shape)}"
        )
    depth, target = depth.double(), target.double()
    if scale is not None:
        factor = torch.as_tensor(scale, dtype=torch.float64, device=depth.device)
        factor = factor.reshape(-1, 1, 1, 1)
        depth, target = depth * factor, target * factor
    mask = valid & torch.isfinite(target) & (target > 0) & torch.isfinite(depth)
    if max_depth is not None:
        mask &= target <= max_depth
    depth = depth * alignment_scale(depth, target, mask, alignment)[..., None, None]
    depth = depth.clamp(min=1e-12)  # the ratios need a positive prediction
    safe_target = torch.where(mask, target, torch.ones_like(target))
    weights = mask.double()
    pixels = weights.flatten(1).sum(dim=1)

    def mean(values: Tensor) -> Tensor:
        total = (torch.where(mask, values, torch.zeros_like(values))).flatten(1).sum(dim=1)
        return torch.where(pixels > 0, total / pixels.clamp(min=1), torch.nan)

    error = depth - safe_target
    ratio = torch.maximum(depth / safe_target, safe_target / depth)
    return {
        "l1": mean(error.abs()),
        "absrel": mean(error.abs() / safe_target),
        "rmse": mean(error.square()).sqrt(),
        "delta1": mean((ratio < 1.25).double()),
        "delta2": mean((ratio < 1.25**2).double()),
        "delta3": mean((ratio < 1.25**3).double()),
        "pixels": pixels,
    }


class MetricMeans:
    """Running means of per-sample metrics over samples (NaN samples are counted apart, and so
    are samples that could not be read: ``excluded``).

    ``add`` takes the dict of :func:`depth_metrics` (any keys); ``state`` / ``from_state``
    turn the sums into one tensor, so that processes can all-reduce them.
    """

    def __init__(self, keys: tuple[str, ...] = METRICS):
        self.keys = tuple(keys)
        self.sums = torch.zeros(len(self.keys), dtype=torch.float64)
        self.count = 0
        self.empty = 0
        self.excluded = 0

    @property
    def total(self) -> int:
        """Samples asked for: evaluated (``count``), without valid pixels, and unreadable."""
        return self.count + self.empty + self.excluded

    def add(self, metrics: dict[str, Tensor]) -> None:
        values = torch.stack([metrics[k].detach().double().cpu() for k in self.keys], dim=-1)
        usable = torch.isfinite(values).all(dim=-1)
        self.sums += values[usable].sum(dim=0)
        self.count += int(usable.sum())
        self.empty += int((~usable).sum())

    def state(self) -> Tensor:
        """``(len(keys) + 3,)``: the sums and the evaluated, empty and excluded counts."""
        counts = torch.tensor([self.count, self.empty, self.excluded], dtype=torch.float64)
        return torch.cat([self.sums, counts])

    def load_state(self, state: Tensor) -> None:
        state = state.double().cpu()
        self.sums = state[: len(self.keys)].clone()
        self.count, self.empty, self.excluded = (int(v) for v in state[-3:])

    def means(self) -> dict[str, float]:
        if self.count == 0:
            return {k: float("nan") for k in self.keys}
        return {k: float(v) / self.count for k, v in zip(self.keys, self.sums, strict=True)}
