"""Token rays for ray-space encodings (UCPE): the ray through each patch centre, its local
world-to-ray frame, and its angles.

Conventions: OpenCV cameras (world-to-camera extrinsics, pixel intrinsics, pixel centres at
integers); the patch at grid (row r, col c) of size 14 has its centre at pixel
``(14 c + 6.5, 14 r + 6.5)``; special tokens (camera, registers) take the optical axis.
The ray frame follows UCPE's ``world_to_ray_mats``: z along the ray (in world), x = the camera's
y axis x z, y = z x x, origin at the camera centre.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from mvdepth.geometry.camera import camera_centers, invert_intrinsics

PATCH = 14


def patch_directions(
    intrinsics: Tensor, grid_size: tuple[int, int], num_special_tokens: int = 0
) -> Tensor:
    """Unit camera-frame directions ``(..., T, 3)`` of every token of a frame.

    Args:
        intrinsics: ``(..., 3, 3)`` pixels.
        grid_size: patch grid ``(h, w)``; ``T = num_special_tokens + h * w``.
    """
    h, w = grid_size
    dtype, device = intrinsics.dtype, intrinsics.device
    rows = torch.arange(h, dtype=dtype, device=device) * PATCH + (PATCH - 1) / 2
    cols = torch.arange(w, dtype=dtype, device=device) * PATCH + (PATCH - 1) / 2
    v, u = torch.meshgrid(rows, cols, indexing="ij")
    pixels = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(h * w, 3)
    rays = pixels @ invert_intrinsics(intrinsics).transpose(-1, -2)  # (..., h * w, 3)
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=dtype, device=device)
    special = axis.expand(*rays.shape[:-2], num_special_tokens, 3)
    return F.normalize(torch.cat([special, rays], dim=-2), dim=-1)


def world_to_ray(extrinsics: Tensor, directions: Tensor) -> Tensor:
    """Rigid world-to-ray frames ``(..., T, 4, 4)`` from world-to-camera ``(..., 4, 4)`` and
    camera-frame unit ``directions (..., T, 3)``."""
    rotation = extrinsics[..., :3, :3]  # world-to-camera: rows are the camera axes in world
    z = directions @ rotation  # R^T d: the rays in world
    camera_y = rotation[..., 1, :].unsqueeze(-2).expand_as(z)
    x = F.normalize(torch.cross(camera_y, z, dim=-1), dim=-1)
    y = torch.cross(z, x, dim=-1)
    to_ray = torch.stack([x, y, z], dim=-2)  # rows: the ray frame's axes in world
    center = camera_centers(extrinsics).unsqueeze(-2)  # (..., 1, 3)
    out = torch.zeros(*to_ray.shape[:-2], 4, 4, dtype=to_ray.dtype, device=to_ray.device)
    out[..., :3, :3] = to_ray
    out[..., :3, 3] = -(to_ray @ center.unsqueeze(-1)).squeeze(-1)
    out[..., 3, 3] = 1.0
    return out


def ray_angles(directions: Tensor) -> Tensor:
    """``(..., 2)`` azimuth ``atan2(x, z)`` and elevation ``-asin(y)`` (radians; y is down)
    of camera-frame unit directions, as UCPE drives its RoPE."""
    x, y, z = directions.unbind(-1)
    return torch.stack([torch.atan2(x, z), -torch.asin(y.clamp(-1.0, 1.0))], dim=-1)
