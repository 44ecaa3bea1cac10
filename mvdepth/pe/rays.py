"""Rays for the ray-space encodings: the ray through each patch centre with its local
world-to-ray frame and angles (UCPE), and per-pixel Plücker ray maps.

Conventions: OpenCV cameras (world-to-camera extrinsics, pixel intrinsics, pixel centres at
integers). A frame of ``H x W`` pixels is cut into an ``h x w`` patch grid with strides
``H / h`` and ``W / w``; the patch at grid (row r, col c) has its centre at pixel
``((c + 1/2) W/w - 1/2, (r + 1/2) H/h - 1/2)``, i.e. ``(14 c + 6.5, 14 r + 6.5)`` for 14-pixel
patches; special tokens (camera, registers) take the optical axis.
The ray frame follows UCPE's ``world_to_ray_mats``: z along the ray (in world), x = the camera's
y axis x z, y = z x x, origin at the camera centre; so the optical-axis frame is the camera's
(frames and angles match UCPE's code on golden data). UCPE itself unprojects a field-of-view
(UCM) camera on the patch grid, with patch indices as coordinates and the principal point at
``w / 2``; with general pinhole intrinsics the exact ray of a token is the one through its patch
centre in pixels, which is what is used here.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from mvdepth.geometry.camera import camera_centers, invert_intrinsics, pixel_grid


def patch_directions(
    intrinsics: Tensor,
    image_size: tuple[int, int],
    grid_size: tuple[int, int],
    num_special_tokens: int = 0,
) -> Tensor:
    """Unit camera-frame directions ``(..., T, 3)`` of every token of a frame.

    Args:
        intrinsics: ``(..., 3, 3)`` pixels of an image of size ``image_size = (H, W)``.
        grid_size: patch grid ``(h, w)``; ``T = num_special_tokens + h * w``.
    """
    (height, width), (h, w) = image_size, grid_size
    dtype, device = intrinsics.dtype, intrinsics.device
    rows = (torch.arange(h, dtype=dtype, device=device) + 0.5) * (height / h) - 0.5
    cols = (torch.arange(w, dtype=dtype, device=device) + 0.5) * (width / w) - 0.5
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


def plucker_rays(
    extrinsics: Tensor, intrinsics: Tensor, image_size: tuple[int, int], *, frame: str = "world"
) -> Tensor:
    """Per-pixel Plücker rays ``(..., 6, H, W)``: unit direction ``d`` then moment ``c x d``.

    Args:
        extrinsics: ``(..., 4, 4)`` world-to-camera, OpenCV axes.
        intrinsics: ``(..., 3, 3)`` pixels of an image of size ``image_size = (H, W)``.
        frame: ``world``: rays in the world frame of ``extrinsics`` (the camera centre ``c`` is
            the origin of every ray); ``camera``: each camera at the origin (``d`` in its own
            frame, ``c = 0`` so the moments are zero).

    The moment ``m = p x d`` is the same for every point ``p`` on the ray; ``|m|`` is the ray's
    distance to the world origin. Channels first, for a patch embedding.
    """
    if frame not in ("world", "camera"):
        raise ValueError(f"frame must be 'world' or 'camera', got {frame!r}")
    height, width = image_size
    grid = pixel_grid(height, width, dtype=intrinsics.dtype, device=intrinsics.device)
    to_ray = invert_intrinsics(intrinsics)  # pixel -> unnormalised direction (camera frame)
    if frame == "world":  # R^T K^-1: the pixel rays in the world frame
        to_ray = extrinsics[..., :3, :3].transpose(-1, -2) @ to_ray
        moment = _cross_matrix(camera_centers(extrinsics)) @ to_ray  # c x (R^T K^-1 p)
    else:
        moment = torch.zeros_like(to_ray)
    # Direction and moment are linear in the pixel: one (H W, 3) @ (3, 6) product per view,
    # then both divided by the direction's norm.
    rays = grid.view(-1, 3) @ torch.cat([to_ray, moment], dim=-2).transpose(-1, -2)
    rays = rays / rays[..., :3].norm(dim=-1, keepdim=True)
    # (..., 6, H, W) as a channels-last view, which the patch convolution takes as it is.
    return rays.unflatten(-2, (height, width)).movedim(-1, -3)


def _cross_matrix(vectors: Tensor) -> Tensor:
    """``[v]_x (..., 3, 3)`` with ``[v]_x @ u = v x u``."""
    x, y, z = vectors.unbind(-1)
    zero = torch.zeros_like(x)
    rows = [torch.stack(r, -1) for r in ((zero, -z, y), (z, zero, -x), (-y, x, zero))]
    return torch.stack(rows, -2)
