"""Where a model's depth scale comes from: its per-sample scale errors against the cameras' turn.

At the normalised scale a sample's error has two parts, the scale (one factor for the whole
sample) and the shape. :func:`scale_errors` separates them: the L1 as it is and after each
sample's prediction is rescaled to the target's median (``alignment="scene"`` of
:mod:`mvdepth.metrics`), and each sample's log scale error ``log(median prediction / median
target)`` over the valid pixels of all its views.

It then asks where the scale came from. On an orbit the views turn by an angle that grows with
the baseline, so a line in the log of that angle (:func:`mvdepth.data.statistics.rotation_fit`,
fitted on the same samples) tells most of the scale from the cameras alone: per sample its log
scale ``f`` splits the target's log median ``m`` into the part the turn tells and the residual
``r = f - m`` that the images must tell (the parallax between the views). ``f`` and ``r`` are
uncorrelated (a least-squares fit), so the model's log errors ``e`` regress on them apart:

- ``residual_kept``, the slope of ``e`` on ``r``: 1 when the model makes the line's residual
  errors (it reads the scale off the turn, or is camera-blind), 0 when it corrects them;
- ``turn_missed``, minus the slope of ``e`` on ``f``: 0 when the model follows the scale that the
  turn tells, 1 when it ignores it (a camera-blind constant makes the error ``c - m = c - f +
  r``: 1 and 1).

The line itself scores ``(1, 0)``, a model that knows every sample's scale ``(0, 0)``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from mvdepth.data.statistics import mean_relative_rotation, rotation_fit
from mvdepth.metrics import depth_metrics
from mvdepth.validation import predict_each


def _slope(y: np.ndarray, x: np.ndarray) -> float:
    """Least-squares slope of ``y`` on ``x``; NaN when ``x`` is constant (a std below 1e-6)."""
    x = x - x.mean()
    return float((y - y.mean()) @ x / (x @ x)) if x.std() >= 1e-6 else math.nan


@dataclass(frozen=True)
class ScaleErrors:
    """Per-sample scale errors of one model on one set of samples (``N`` of them).

    ``log_errors (N,)``: ``log(median prediction / median target)``; ``log_turn_scales (N,)``:
    the log scale ``f`` of the rotation line fitted on these samples; ``rotation_residuals
    (N,)``: ``f - log(median target)``; ``l1`` and ``scene_aligned_l1``: the mean over samples
    of the L1 as predicted and after the per-sample rescaling to the target's median (what is
    left: the shape).
    """

    log_errors: np.ndarray
    log_turn_scales: np.ndarray
    rotation_residuals: np.ndarray
    l1: float
    scene_aligned_l1: float

    @property
    def residual_kept(self) -> float:
        """Slope of the log errors on the line's residuals (1: not corrected, 0: corrected)."""
        return _slope(self.log_errors, self.rotation_residuals)

    @property
    def turn_missed(self) -> float:
        """Minus the slope of the log errors on the line's log scale (0: followed, 1: ignored;
        NaN where the views do not turn)."""
        return -_slope(self.log_errors, self.log_turn_scales)

    @property
    def unexplained(self) -> float:
        """Std of the log errors that neither slope accounts for (scale noise of the model's
        own)."""
        left = self.log_errors - self.log_errors.mean()
        for slope, x in ((self.residual_kept, self.rotation_residuals),
                         (-self.turn_missed, self.log_turn_scales)):  # fmt: skip
            if not math.isnan(slope):
                left = left - slope * (x - x.mean())
        return float(left.std())

    def summary(self) -> dict[str, float]:
        """The numbers of a table row."""
        return {
            "samples": len(self.log_errors),
            "l1": self.l1,
            "scene_aligned_l1": self.scene_aligned_l1,
            "log_error_mean": float(self.log_errors.mean()),
            "log_error_std": float(self.log_errors.std()),
            "rotation_residual_std": float(self.rotation_residuals.std()),
            "residual_kept": self.residual_kept,
            "turn_missed": self.turn_missed,
            "unexplained": self.unexplained,
        }


def scale_errors(
    model: torch.nn.Module,
    dataset: Dataset,
    indices: Iterable[int],
    *,
    device: torch.device | str = "cpu",
    progress: str | None = None,
) -> ScaleErrors:
    """The scale errors of ``model`` over ``dataset[i]`` for ``i in indices``, one at a time.

    ``model(images, extrinsics, intrinsics)["depth"]`` is ``(1, S, H, W)`` at the normalised
    scale for items with ``depths``, ``valid`` and ``extrinsics (S, 4, 4)`` (world-to-camera);
    an item needs at least one valid pixel with a positive target. A sample the dataset cannot
    read is left out, as in :func:`~mvdepth.validation.evaluate_dataset`. ``progress``: a
    progress-bar label.
    """
    log_errors, log_medians, angles, l1, aligned = [], [], [], [], []
    for i, item, batch, depth in predict_each(
        model, dataset, indices, device=device, progress=progress
    ):
        target, valid = batch["depths"], batch["valid"]
        mask = valid & torch.isfinite(target) & (target > 0)
        if not mask.any():
            raise ValueError(f"scale_errors: item {i} has no valid pixel with a positive depth")
        prediction = depth[mask].double().median().clamp(min=1e-12)
        truth = target[mask].double().median()
        log_errors.append(float(torch.log(prediction / truth)))
        log_medians.append(float(torch.log(truth)))
        angles.append(mean_relative_rotation(item["extrinsics"]))
        l1.append(float(depth_metrics(depth, target, valid)["l1"][0]))
        aligned.append(float(depth_metrics(depth, target, valid, alignment="scene")["l1"][0]))
    if not log_errors:
        raise ValueError("scale_errors: no readable samples given")
    log_medians = np.array(log_medians)
    _, line = rotation_fit(np.array(angles), log_medians)
    turn = np.log(np.array(line))
    return ScaleErrors(
        log_errors=np.array(log_errors),
        log_turn_scales=turn,
        rotation_residuals=turn - log_medians,
        l1=float(np.mean(l1)),
        scene_aligned_l1=float(np.mean(aligned)),
    )
