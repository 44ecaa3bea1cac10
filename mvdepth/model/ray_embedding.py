"""The pixel-aligned ray baseline: Plücker ray maps added to the patch tokens."""

from __future__ import annotations

import torch
from timm.layers import PatchEmbed
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from mvdepth.pe.rays import plucker_rays

RAY_FRAMES = {"plucker": "world", "camray": "camera"}


class RayEmbedding(nn.Module):
    """Per-pixel Plücker rays of each view, patchified and linearly embedded to token width.

    The linear map of each ``patch x patch x 6`` block is timm's ``PatchEmbed`` (a strided
    convolution). Weight and bias start at zero, so a model with this embedding computes exactly
    what the same model without it does until training moves them (a converted VGGT checkpoint
    starts unchanged).

    Args:
        embed_dim: token width ``C``.
        ray_map: ``plucker`` (rays in the world frame of the cameras: the normalised scene) or
            ``camray`` (each camera at the origin: camera-frame directions, zero moments).
        patch_size: pixels per patch side (DINOv2's 14).
    """

    def __init__(self, embed_dim: int, ray_map: str = "plucker", patch_size: int = 14):
        super().__init__()
        if ray_map not in RAY_FRAMES:
            raise ValueError(f"ray_map must be one of {', '.join(RAY_FRAMES)}, got {ray_map!r}")
        self.frame = RAY_FRAMES[ray_map]
        self.proj = PatchEmbed(
            img_size=None, patch_size=patch_size, in_chans=6, embed_dim=embed_dim,
            strict_img_size=False,
        )  # fmt: skip
        nn.init.zeros_(self.proj.proj.weight)
        nn.init.zeros_(self.proj.proj.bias)

    def forward(
        self, extrinsics: Tensor, intrinsics: Tensor, image_size: tuple[int, int]
    ) -> Tensor:
        """Token offsets ``(B * S, h * w, C)`` for the patch tokens, patches row-major.

        Args:
            extrinsics: ``(B, S, 4, 4)`` world-to-camera, OpenCV axes.
            intrinsics: ``(B, S, 3, 3)`` pixels of the ``image_size = (H, W)`` input images.
        """
        if torch.is_grad_enabled() and self.proj.proj.weight.requires_grad:
            # The weight gradient needs the whole ray map (6 floats per pixel); recomputing it in
            # the backward pass is cheap and keeps it out of the saved activations.
            return checkpoint(self._embed, extrinsics, intrinsics, image_size, use_reentrant=False)
        return self._embed(extrinsics, intrinsics, image_size)

    def _embed(self, extrinsics: Tensor, intrinsics: Tensor, image_size: tuple[int, int]):
        rays = plucker_rays(extrinsics, intrinsics, image_size, frame=self.frame)
        return self.proj(rays.flatten(0, 1).to(self.proj.proj.weight.dtype))
