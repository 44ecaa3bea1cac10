"""Per-view image pipeline shared by all datasets: crop around the principal point, resize, jitter.

Geometry-preserving only: crops and resizes update the intrinsics exactly (pixel centres at
integer coordinates, see :mod:`mvdepth.geometry.camera`); depth is resampled with exact
nearest-neighbour so no value is invented; colour augmentation never touches geometry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor

from mvdepth.geometry import crop_intrinsics, resize_intrinsics
from mvdepth.geometry.camera import PATCH_SIZE

VGGT_WIDTH = 518
ASPECT_RANGE = (0.33, 1.0)


def target_shape(aspect: float, width: int = VGGT_WIDTH) -> tuple[int, int]:
    """VGGT's output shape ``(H, W)``: width ``width``, height ``width * aspect`` floored to 14."""
    if not 0 < aspect <= 4:
        raise ValueError(f"aspect (height / width) must be in (0, 4], got {aspect}")
    height = max(PATCH_SIZE, math.floor(width * aspect / PATCH_SIZE) * PATCH_SIZE)
    return height, width


def resolve_item_key(
    key, seed: int, num_views: int, image_size: tuple[int, int], length: int
) -> tuple[int, int, tuple[int, int], np.random.Generator]:
    """What a dataset item key asks for: ``(index, num_views, (H, W), rng)``.

    ``key`` is an index (the dataset's own ``num_views`` and ``image_size``; the generator
    depends on the index only, so the item is the same every time) or the batch sampler's
    ``(index, num_views, aspect, nonce)`` (height from the aspect at the same width, the
    generator from the nonce as well).
    """
    if isinstance(key, tuple):
        index, num_views, aspect, nonce = key
        size = target_shape(aspect, image_size[1])
        rng = np.random.default_rng([seed, index, nonce])
    else:
        index, size = key, image_size
        rng = np.random.default_rng([seed, index])
    if not 0 <= index < length:
        raise IndexError(f"index {index} out of range for {length} items")
    return index, num_views, size, rng


@dataclass
class View:
    """One view in numpy: ``image (H, W, 3)`` uint8 RGB, ``depth (H, W)`` float32 (0 = invalid),
    ``intrinsics (3, 3)`` float64 pixels."""

    image: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray


def crop_around_principal_point(view: View, aspect: float, scale: float = 1.0) -> View:
    """Largest window of height/width ``aspect`` centred on the principal point, times ``scale``.

    ``scale`` in ``(0, 1]`` shrinks the window (VGGT's crop-scale augmentation). The window is
    whole pixels; the principal point lands within half a pixel of its centre.
    """
    height, width = view.depth.shape
    cx, cy = view.intrinsics[0, 2], view.intrinsics[1, 2]
    # Distance from the principal point to the image borders (pixel edges at -0.5 and W - 0.5).
    half_w = min(cx + 0.5, width - 0.5 - cx)
    half_h = min(cy + 0.5, height - 0.5 - cy)
    if half_w < 1 or half_h < 1:
        raise ValueError(
            f"principal point ({cx:.1f}, {cy:.1f}) lies outside the {width}x{height} image"
        )
    half_w, half_h = min(half_w, half_h / aspect), min(half_h, half_w * aspect)
    crop_w = max(1, int(2 * half_w * scale))
    crop_h = max(1, int(2 * half_h * scale))
    left = int(round(cx + 0.5 - crop_w / 2))
    top = int(round(cy + 0.5 - crop_h / 2))
    left, top = min(max(left, 0), width - crop_w), min(max(top, 0), height - crop_h)
    intrinsics = crop_intrinsics(torch.from_numpy(view.intrinsics), left, top).numpy()
    return View(
        view.image[top : top + crop_h, left : left + crop_w],
        view.depth[top : top + crop_h, left : left + crop_w],
        intrinsics,
    )


def resize(view: View, size: tuple[int, int]) -> View:
    """Resize to ``size = (H, W)``: area/Lanczos-quality colour, exact nearest depth, exact K."""
    height, width = view.depth.shape
    new_h, new_w = size
    shrinking = new_h * new_w < height * width
    image = cv2.resize(
        view.image, (new_w, new_h), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_CUBIC
    )
    depth = cv2.resize(view.depth, (new_w, new_h), interpolation=cv2.INTER_NEAREST_EXACT)
    intrinsics = resize_intrinsics(torch.from_numpy(view.intrinsics), (height, width), size)
    return View(image, depth, intrinsics.numpy())


def crop_and_resize(view: View, size: tuple[int, int], scale: float = 1.0) -> View:
    """Crop around the principal point to the aspect of ``size`` (times ``scale``), then resize."""
    return resize(crop_around_principal_point(view, size[0] / size[1], scale), size)


@dataclass
class ColorJitter:
    """VGGT's colour augmentation with explicit randomness (deterministic by generator).

    With probability ``p`` a jitter of brightness/contrast/saturation (factors in ``1 +- 0.5``)
    and hue (shift in ``+-0.1``) in random order, then greyscale with probability ``p_gray``.
    With probability ``p_shared`` all frames of a sample share one draw (camera-consistent
    colour), otherwise each frame draws its own.
    """

    brightness: float = 0.5
    contrast: float = 0.5
    saturation: float = 0.5
    hue: float = 0.1
    p: float = 0.9
    p_gray: float = 0.05
    p_shared: float = 0.7

    def _draw(self, rng: np.random.Generator) -> dict:
        return {
            "apply": rng.random() < self.p,
            "order": rng.permutation(4),
            "factors": [
                rng.uniform(1 - self.brightness, 1 + self.brightness),
                rng.uniform(1 - self.contrast, 1 + self.contrast),
                rng.uniform(1 - self.saturation, 1 + self.saturation),
                rng.uniform(-self.hue, self.hue),
            ],
            "gray": rng.random() < self.p_gray,
        }

    def __call__(self, images: Tensor, rng: np.random.Generator) -> Tensor:
        """``images (S, 3, H, W)`` float in ``[0, 1]`` -> jittered copy."""
        from torchvision.transforms.v2 import functional as TF

        shared = self._draw(rng) if rng.random() < self.p_shared else None
        out = []
        for image in images:
            draw = shared or self._draw(rng)
            if draw["apply"]:
                for op in draw["order"]:
                    f = float(draw["factors"][op])
                    if op == 0:
                        image = TF.adjust_brightness(image, f)
                    elif op == 1:
                        image = TF.adjust_contrast(image, f)
                    elif op == 2:
                        image = TF.adjust_saturation(image, f)
                    else:
                        image = TF.adjust_hue(image, f)
            if draw["gray"]:
                image = TF.rgb_to_grayscale(image, num_output_channels=3)
            out.append(image.clamp(0, 1))
        return torch.stack(out)
