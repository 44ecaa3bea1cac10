"""Scene normalisation of the paper's depth experiment (appendix "Modified Depth Loss").

The reference camera (frame 0) becomes the identity and the scene is scaled so that the mean
distance of the camera centres to frame 0's centre is 1; depths are scaled by the same factor.
The paper says "the mean distance of all camera centers"; which centres the mean runs over is
a reading (:data:`CENTRE_READINGS`): ``others`` (the default) averages the S-1 other centres,
``all`` averages all S, frame 0's zero distance included (normalised lengths S/(S-1) times
those of ``others``). This gives the model a scale it can know from its inputs alone (unlike
VGGT's mean-depth normalisation, which needs the valid-pixel mask). When all centres coincide
(a pure rotation, or a single frame) the scale falls back to the mean distance of the valid
depth points to frame 0's centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from mvdepth.geometry.camera import camera_centers, invert_extrinsics

RULE_CAMERAS = "camera_centers"
RULE_DEPTH = "depth_points"
CENTRE_READINGS = ("others", "all")
"""Which centres the normalising mean distance runs over (see the module docstring)."""


@dataclass
class NormalizedScene:
    """Result of :func:`normalize_scene`.

    Attributes:
        extrinsics: ``(..., S, 4, 4)`` world-to-camera with frame 0 the identity, rescaled.
        depth: ``(..., S, H, W)`` depth multiplied by ``scale`` (``None`` if none was given).
        scale: ``(...)`` factor that maps input lengths to normalised lengths.
        rule: which rule set the scale, :data:`RULE_CAMERAS` or :data:`RULE_DEPTH`; a string for
            unbatched input ``(S, ...)``, a list of strings (one per batch element) otherwise.
    """

    extrinsics: Tensor
    depth: Tensor | None
    scale: Tensor
    rule: str | list[str]


def normalize_scene(
    extrinsics: Tensor,
    depth: Tensor | None = None,
    valid: Tensor | None = None,
    intrinsics: Tensor | None = None,
    *,
    centres: str = "others",
    min_distance: float = 1e-6,
) -> NormalizedScene:
    """Make frame 0 the identity and scale the mean distance of the centres to frame 0's to 1.

    Args:
        extrinsics: ``(S, 4, 4)`` or ``(B, S, 4, 4)`` world-to-camera.
        depth: optional ``(..., S, H, W)`` z-depth, scaled with the scene; also used by the
            fallback rule.
        valid: optional ``(..., S, H, W)`` bool mask of depth pixels to trust (default: depth > 0).
        intrinsics: ``(..., S, 3, 3)`` pixels; needed only for the fallback rule.
        centres: ``others`` (the S-1 other centres) or ``all`` (all S, frame 0 included).
        min_distance: centres closer than this (in input units) count as coinciding.

    Raises:
        ValueError: if all centres coincide and there is no valid depth to fall back on.
    """
    if centres not in CENTRE_READINGS:
        raise ValueError(f"centres must be one of {CENTRE_READINGS}, got {centres!r}")
    unbatched = extrinsics.ndim == 3
    if unbatched:
        extrinsics = extrinsics.unsqueeze(0)
        depth = None if depth is None else depth.unsqueeze(0)
        valid = None if valid is None else valid.unsqueeze(0)
        intrinsics = None if intrinsics is None else intrinsics.unsqueeze(0)
    if extrinsics.ndim != 4 or extrinsics.shape[-2:] != (4, 4):
        raise ValueError(
            f"extrinsics must have shape (S, 4, 4) or (B, S, 4, 4), got {tuple(extrinsics.shape)}"
        )

    # New world frame = camera 0: x_world_old = inv(E_0) x_new, so E_s' = E_s inv(E_0).
    relative = extrinsics @ invert_extrinsics(extrinsics[:, :1])
    centers = camera_centers(relative)  # frame 0's centre is now the origin
    counted = centers[:, 1:] if centres == "others" else centers
    distance = counted.norm(dim=-1).mean(dim=-1) if extrinsics.shape[1] > 1 else None

    scale = torch.empty(extrinsics.shape[0], dtype=extrinsics.dtype, device=extrinsics.device)
    rules = []
    for b in range(extrinsics.shape[0]):
        if distance is not None and distance[b] > min_distance:
            scale[b] = 1.0 / distance[b]
            rules.append(RULE_CAMERAS)
            continue
        if depth is None or intrinsics is None:
            raise ValueError(
                "camera centres coincide (pure rotation or a single frame): normalising needs "
                "depth and intrinsics for the fallback rule"
            )
        mask = (depth[b] > 0) if valid is None else (valid[b] & (depth[b] > 0))
        if not mask.any():
            raise ValueError("camera centres coincide and depth has no valid pixel to fall back on")
        scale[b] = 1.0 / _mean_point_distance(depth[b], relative[b], intrinsics[b], mask)
        rules.append(RULE_DEPTH)

    normalized = relative.clone()
    normalized[..., :3, 3] = relative[..., :3, 3] * scale[:, None, None]
    scaled_depth = None if depth is None else depth * scale.to(depth.dtype)[:, None, None, None]
    if unbatched:
        return NormalizedScene(
            normalized[0], None if scaled_depth is None else scaled_depth[0], scale[0], rules[0]
        )
    return NormalizedScene(normalized, scaled_depth, scale, rules)


def _mean_point_distance(
    depth: Tensor, extrinsics: Tensor, intrinsics: Tensor, mask: Tensor
) -> Tensor:
    """Mean distance to the world origin of the valid depth points of ``(S, H, W)`` depth.

    A world point is ``R^T (x_cam - t)``, so its norm is ``|x_cam - t|``: no rotation needed.
    Element-wise in depth's dtype (zero-skew ``K``, as everywhere in mvdepth): this runs on
    every sample whose cameras share one centre, on full-size images.
    """
    height, width = depth.shape[-2:]
    dtype = depth.dtype
    k = intrinsics.to(dtype)
    t = extrinsics[:, :3, 3].to(dtype)
    u = torch.arange(width, dtype=dtype, device=depth.device)
    v = torch.arange(height, dtype=dtype, device=depth.device)
    x = (u - k[:, 0, 2, None]) / k[:, 0, 0, None]  # (S, W) ray x per column
    y = (v - k[:, 1, 2, None]) / k[:, 1, 1, None]  # (S, H) ray y per row
    dx = depth * x[:, None, :] - t[:, 0, None, None]
    dy = depth * y[:, :, None] - t[:, 1, None, None]
    dz = depth - t[:, 2, None, None]
    distance = torch.sqrt(dx * dx + dy * dy + dz * dz)
    # Masked sum rather than boolean indexing (which compacts, and is 10x slower here).
    return torch.where(mask, distance, 0).sum(dtype=torch.float64) / mask.sum()


def denormalize_points(
    points: Tensor, reference_extrinsics: Tensor, scale: float | Tensor
) -> Tensor:
    """Points ``(..., 3)`` of a normalised scene back in the original world frame and units.

    Args:
        reference_extrinsics: ``(4, 4)`` frame 0's original world-to-camera (a dataset item's
            ``reference_extrinsics``).
        scale: what the scene was divided by (an item's ``scale``; ``1 / NormalizedScene.scale``).
    """
    reference = reference_extrinsics.to(points.dtype)
    rotation, translation = reference[:3, :3], reference[:3, 3]
    # The normalised world is frame 0's camera frame, scaled: x' = (R0 x + t0) / scale.
    return (points * scale - translation) @ rotation


def denormalize_extrinsics(
    extrinsics: Tensor, reference_extrinsics: Tensor, scale: float | Tensor
) -> Tensor:
    """Normalised world-to-camera ``(..., 4, 4)`` -> the original world frame and units
    (the inverse of :func:`normalize_scene` given frame 0's original extrinsics and the scale)."""
    unscaled = extrinsics.clone()
    unscaled[..., :3, 3] = extrinsics[..., :3, 3] * scale
    return unscaled @ reference_extrinsics.to(extrinsics.dtype)
