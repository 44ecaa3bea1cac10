"""The depth objective: L1 at the camera-normalised scale plus VGGT's multi-scale gradient loss.

The paper trains depth "with a direct L1 loss plus VGGT's four-scale gradient loss" (no camera
or track loss). VGGT's own depth loss (``training/loss.py``) weights both by the predicted
confidence, ``gamma * err * c - alpha * log c``, and adds the plain L1 on top; that variant is
``confidence=True``. Targets and predictions are both at the normalised scale of
:func:`mvdepth.geometry.normalize_scene`; predictions are not rescaled.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

HARD_MAX = 100.0
"""Per-pixel errors are clamped here (VGGT's ``check_and_fix_inf_nan``): one wild pixel early in
training cannot dominate a batch."""


def gradient_loss(
    prediction: Tensor,
    target: Tensor,
    mask: Tensor,
    confidence: Tensor | None = None,
    gamma: float = 1.0,
    alpha: float = 0.2,
) -> Tensor:
    """VGGT's gradient-matching loss at one scale.

    ``diff = mask * (prediction - target)``; absolute differences of horizontally and vertically
    neighbouring ``diff`` values count where both neighbours are valid; the sum over the image is
    divided by the number of valid pixels. With ``confidence`` each term is
    ``gamma * grad * c - alpha * log c`` (``c`` of the pair's first pixel, as VGGT).

    Args:
        prediction: ``(N, H, W)`` predicted depth.
        target: ``(N, H, W)`` true depth.
        mask: ``(N, H, W)`` bool.
        confidence: optional ``(N, H, W)``, > 0.
    """
    valid = mask.to(prediction.dtype)
    count = valid.sum()
    if count == 0:
        return prediction.sum() * 0.0
    diff = valid * (prediction - target)
    grad_x = (diff[:, :, 1:] - diff[:, :, :-1]).abs() * (valid[:, :, 1:] * valid[:, :, :-1])
    grad_y = (diff[:, 1:, :] - diff[:, :-1, :]).abs() * (valid[:, 1:, :] * valid[:, :-1, :])
    grad_x, grad_y = grad_x.clamp(max=HARD_MAX), grad_y.clamp(max=HARD_MAX)
    if confidence is not None:
        log_x, log_y = torch.log(confidence[:, :, :-1]), torch.log(confidence[:, :-1, :])
        grad_x = gamma * grad_x * confidence[:, :, :-1] - alpha * log_x
        grad_y = gamma * grad_y * confidence[:, :-1, :] - alpha * log_y
    return (grad_x.sum() + grad_y.sum()) / count


def multi_scale_gradient_loss(
    prediction: Tensor, target: Tensor, mask: Tensor, scales: int = 4, **kwargs
) -> Tensor:
    """Mean of :func:`gradient_loss` over strides ``1, 2, 4, ...`` (plain subsampling, VGGT)."""
    confidence = kwargs.pop("confidence", None)
    total = prediction.new_zeros(())
    for scale in range(scales):
        step = 2**scale
        sub = (slice(None), slice(None, None, step), slice(None, None, step))
        conf = None if confidence is None else confidence[sub]
        total = total + gradient_loss(prediction[sub], target[sub], mask[sub], conf, **kwargs)
    return total / scales


@dataclass
class DepthLoss:
    """``l1_weight * L1 + gradient_weight * gradient`` on valid pixels (see the module docstring).

    Args:
        l1_weight: weight of the L1 term.
        gradient_weight: weight of the gradient term.
        scales: gradient-loss scales (VGGT: 4).
        confidence: VGGT's confidence-weighted variant (``gamma``, ``alpha``); the plain L1 is
            then added as VGGT does.
        gradient_confidence: weight the gradient loss by confidence too (VGGT's ``"grad_conf"``;
            its default ``"grad"`` does not).
    """

    l1_weight: float = 1.0
    gradient_weight: float = 1.0
    scales: int = 4
    confidence: bool = False
    gamma: float = 1.0
    alpha: float = 0.2
    gradient_confidence: bool = False

    def __call__(
        self, depth: Tensor, target: Tensor, valid: Tensor, confidence: Tensor | None = None
    ) -> dict[str, Tensor]:
        """``depth``, ``target``, ``valid``, ``confidence``: ``(B, S, H, W)``.

        Returns ``{"loss", "l1", "gradient"}`` (and ``"confidence"`` for the variant), each a
        scalar. Pixels where the target or the prediction is not finite are not valid, so a
        non-finite value can only reach the total if every pixel is one (the trainer's guard).
        """
        depth, target = depth.float(), target.float()
        valid = valid & torch.isfinite(target) & torch.isfinite(depth).detach()
        if self.confidence:
            if confidence is None:
                raise ValueError("the confidence-weighted loss needs the confidence map")
            valid = valid & torch.isfinite(confidence).detach()
        # Invalid pixels get harmless values so that no NaN reaches the graph through them.
        safe_depth = torch.where(valid, depth, torch.zeros_like(depth))
        safe_target = torch.where(valid, target, torch.zeros_like(target))
        count = valid.sum().clamp(min=1)
        error = (safe_depth - safe_target).abs().clamp(max=HARD_MAX)
        l1 = (error * valid).sum() / count
        gradient_conf = None
        if self.confidence:
            safe_conf = torch.where(valid, confidence.float(), torch.ones_like(depth))
            gradient_conf = safe_conf.flatten(0, 1) if self.gradient_confidence else None
        # Per view: (B, S, H, W) -> (B * S, H, W).
        gradient = multi_scale_gradient_loss(
            safe_depth.flatten(0, 1), safe_target.flatten(0, 1), valid.flatten(0, 1),
            self.scales, confidence=gradient_conf, gamma=self.gamma, alpha=self.alpha,
        )  # fmt: skip
        terms = {"l1": l1, "gradient": gradient}
        if self.confidence:
            weighted = self.gamma * error * safe_conf - self.alpha * torch.log(safe_conf)
            terms["confidence"] = (weighted * valid).sum() / count
            total = terms["confidence"] + self.l1_weight * l1 + self.gradient_weight * gradient
        else:
            total = self.l1_weight * l1 + self.gradient_weight * gradient
        return {"loss": total, **terms}
