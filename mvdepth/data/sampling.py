"""Which frames of a scene form one sample.

- ``random``: VGGT's: frames drawn uniformly over the whole scene.
- ``window``: a random anchor and frames from a window around it (nearby views).
- ``overlap``: the paper's: a random first frame, then each new frame drawn among frames whose
  viewing direction is within ``max_angle`` degrees of an already chosen camera, with probability
  growing with its angular and spatial distance from the first camera (wide baselines that still
  overlap).
"""

from __future__ import annotations

from typing import Literal

import numpy as np

SamplingMode = Literal["random", "window", "overlap"]


def sample_random(num_frames: int, num_views: int, rng: np.random.Generator) -> np.ndarray:
    """``num_views`` distinct frame indices (the scene must have that many)."""
    return rng.choice(num_frames, size=num_views, replace=False)


def sample_window(
    num_frames: int, num_views: int, rng: np.random.Generator, expand_ratio: float = 4.0
) -> np.ndarray:
    """An anchor frame first, the others from ``+-(num_views * expand_ratio) / 2`` around it."""
    anchor = int(rng.integers(num_frames))
    half = max(1, int(num_views * expand_ratio / 2))
    low, high = max(0, anchor - half), min(num_frames, anchor + half + 1)
    candidates = np.delete(np.arange(low, high), anchor - low)
    if len(candidates) == 0:
        return np.full(num_views, anchor)
    others = rng.choice(candidates, size=num_views - 1, replace=len(candidates) < num_views - 1)
    return np.concatenate([[anchor], others])


def sample_overlap(
    extrinsics: np.ndarray,
    num_views: int,
    rng: np.random.Generator,
    max_angle: float = 60.0,
) -> np.ndarray:
    """The paper's overlap-aware sampling over world-to-camera ``extrinsics (N, 4, 4)``.

    Candidates are frames whose optical axis is within ``max_angle`` degrees of any chosen
    frame's; each is drawn with probability proportional to ``1 + angle / max_angle + d / d_max``
    (angle and centre distance ``d`` to the first frame). Falls back to repeats when no frame
    qualifies.
    """
    extrinsics = np.asarray(extrinsics, dtype=np.float64)
    rotations = extrinsics[:, :3, :3]
    axes = rotations[:, 2, :]  # camera +z in world coordinates: the viewing direction
    centers = -np.einsum("nji,nj->ni", rotations, extrinsics[:, :3, 3])
    cos_limit = np.cos(np.deg2rad(max_angle))
    first = int(rng.integers(len(extrinsics)))
    chosen = [first]
    angle = np.degrees(np.arccos(np.clip(axes @ axes[first], -1.0, 1.0)))
    distance = np.linalg.norm(centers - centers[first], axis=-1)
    weight = 1.0 + angle / max_angle + distance / max(distance.max(), 1e-12)
    allowed = (axes @ axes[first]) >= cos_limit
    while len(chosen) < num_views:
        mask = allowed.copy()
        mask[chosen] = False
        if not mask.any():
            chosen.append(int(rng.choice(chosen)))
            continue
        p = np.where(mask, weight, 0.0)
        pick = int(rng.choice(len(p), p=p / p.sum()))
        chosen.append(pick)
        allowed |= (axes @ axes[pick]) >= cos_limit
    return np.asarray(chosen)
