"""How much of a dataset's normalised depth the cameras carry: the depth-scale spread.

After the scene normalisation (frame 0 the identity, mean distance of the other camera centres
1) a sample's depths are its scene depths divided by the normalisation factor, the mean
distance of the other centres. If that factor is a fixed multiple of the scene's depth, the
normalised depth is nearly a function of one image and a camera-blind model loses nothing; if
it varies, only the cameras tell the scale. :func:`depth_scale_statistics` measures this spread
as the standard deviation of ``log(factor / mean scene depth)`` (``= -log`` of the sample's
mean normalised depth) over samples, with the L1 of the best camera-blind constant predictors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset


def mean_layout(dataset: Dataset, indices: Sequence[int], progress: bool = False) -> torch.Tensor:
    """``(S, H, W)``: the per-pixel median over the items ``indices`` of depth / the item's
    median depth (over its valid pixels), 1 where no item has a valid pixel.

    The average layout of a setting's scenes at scale 1 (the floor nearer at the bottom, the
    far wall at the top): what a model can learn about the shape without looking at the images.
    Items need ``depths (S, H, W)`` and ``valid (S, H, W)`` of one shape."""
    from tqdm.auto import tqdm

    ratios = []
    for index in tqdm(indices, desc="layout", disable=not progress):
        item = dataset[index]
        depths, valid = item["depths"].float(), item["valid"] & (item["depths"] > 0)
        if valid.any():
            ratios.append(torch.where(valid, depths / depths[valid].median(), torch.nan))
    if not ratios:
        raise ValueError("mean_layout: no item has a valid depth pixel")
    return torch.stack(ratios).nanmedian(dim=0).values.nan_to_num(1.0)


def depth_scale_statistics(
    dataset: Dataset,
    indices: Sequence[int],
    progress: bool = False,
    layout: torch.Tensor | None = None,
) -> dict:
    """Depth-scale statistics of the items ``indices`` of ``dataset``.

    Items need ``depths (S, H, W)`` (normalised) and ``valid (S, H, W)``. Returns:

    - ``samples``: the number of items read;
    - ``log_spread``: std over samples of ``log(factor / mean scene depth)``;
    - ``log_range``: its 5th to 95th percentile width (a ratio ``exp(log_range)`` between the
      depth scales of the largest and smallest baselines);
    - ``mean_depth``: the mean normalised depth over all valid pixels (the trainer's
      ``mean_depth`` predictor);
    - ``mean_depth_l1``: the L1 of predicting ``mean_depth`` everywhere (a sample pools its
      valid pixels, samples are averaged, as in :mod:`mvdepth.metrics`);
    - ``median_depth_l1``: the same for the median of the per-sample medians, a constant closer
      to the L1-optimal one;
    - ``scale_oracle_l1``: the L1 of predicting each sample's own median depth everywhere: what
      knowing the scale exactly, and nothing of the scene's shape, is worth;
    - ``rotation_r2``: the fraction of the variance of ``log(median depth)`` over samples that a
      least-squares line in ``log(mean rotation angle)`` explains, the angle (radians) of each
      view's rotation relative to the first one's (from ``extrinsics (S, 4, 4)``,
      world-to-camera). After the normalisation the translations all have length 1 on average,
      so the relative rotations are what the cameras alone say about the scale: on an orbit
      the angle grows with the baseline, under a dolly or truck it is 0 (R^2 = 0) and the scale
      can only come from the images' parallax; under ``lookat`` the views turn by angles drawn
      independently of the baseline (R^2 about 0, though they do turn);
    - ``rotation_fit_l1``: the L1 of predicting each sample's depth as that line's scale
      (one constant per sample, from the cameras alone);
    - with a ``layout (S, H, W)`` (:func:`mean_layout`, best taken from other samples):
      ``layout_oracle_l1`` and ``layout_rotation_l1``, the L1 of predicting that layout times
      the sample's own median depth, and times the rotation line's scale. The second needs
      nothing of the images: a camera-blind layout and the cameras' turn.
    """
    from tqdm.auto import tqdm

    logs, depths, angles, layouts = [], [], [], []
    for index in tqdm(indices, desc="samples", disable=not progress):
        item = dataset[index]
        mask = item["valid"] & (item["depths"] > 0)
        values = item["depths"][mask].double()
        if values.numel() == 0:
            continue
        logs.append(-math.log(float(values.mean())))
        depths.append(values)
        angles.append(mean_relative_rotation(item["extrinsics"]))
        if layout is not None:
            layouts.append(layout[mask].double())
    if not depths:
        raise ValueError("depth_scale_statistics: no item has a valid depth pixel")
    logs = np.array(logs)
    mean = float(torch.cat(depths).mean())
    medians = [float(d.median()) for d in depths]
    median = float(np.median(medians))

    def l1(predictions) -> float:
        """The samples' mean L1 of one prediction per sample (a constant or its valid pixels)."""
        pairs = zip(depths, predictions, strict=True)
        return float(np.mean([float((d - p).abs().mean()) for d, p in pairs]))

    rotation_r2, rotation_scales = rotation_fit(np.array(angles), np.log(medians))
    low, high = np.percentile(logs, [5, 95])
    extra = {}
    if layout is not None:
        for key, scales in (("layout_oracle_l1", medians), ("layout_rotation_l1", rotation_scales)):
            extra[key] = l1([p * s for p, s in zip(layouts, scales, strict=True)])
    return {
        "samples": len(depths),
        "log_spread": float(logs.std(ddof=1)) if len(logs) > 1 else 0.0,
        "log_range": float(high - low),
        "mean_depth": mean,
        "mean_depth_l1": l1([mean] * len(depths)),
        "median_depth_l1": l1([median] * len(depths)),
        "scale_oracle_l1": l1(medians),
        "rotation_r2": rotation_r2,
        "rotation_fit_l1": l1(rotation_scales),
        **extra,
    }


def mean_relative_rotation(extrinsics: torch.Tensor) -> float:
    """Mean angle in radians of views 1..S-1's rotations relative to view 0's.

    ``extrinsics (S, 4, 4)`` world-to-camera; 0 for a single view.
    """
    if len(extrinsics) < 2:
        return 0.0
    rotations = extrinsics[:, :3, :3].double()
    relative = rotations[1:] @ rotations[0].T
    cosine = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    return float(torch.arccos(cosine).mean())


def rotation_fit(angles: np.ndarray, log_medians: np.ndarray) -> tuple[float, list[float]]:
    """R^2 and per-sample scales of the least-squares line ``log(median) ~ log(angle)``.

    ``angles (N,)``: each sample's :func:`mean_relative_rotation` (radians); ``log_medians
    (N,)``: the log of its median normalised depth. The scales are the line's ``exp`` at each
    sample: the depth scale that the cameras' turn alone tells, fitted on these samples."""
    # 1e-3 rad keeps log finite for views that do not turn (dolly, truck: every angle ~ 0).
    features = np.stack([np.ones_like(angles), np.log(angles + 1e-3)], axis=1)
    coefficients, *_ = np.linalg.lstsq(features, log_medians, rcond=None)
    fitted = features @ coefficients
    variance = float(np.sum((log_medians - log_medians.mean()) ** 2))
    residual = float(np.sum((log_medians - fitted) ** 2))
    r2 = 1.0 - residual / variance if variance > 0 else 0.0
    return max(r2, 0.0), [float(v) for v in np.exp(fitted)]
