"""Camera conventions of mvdepth, in one place.

Conventions used everywhere in the project:

- ``extrinsics`` are **world-to-camera** rigid transforms, shape ``(..., 4, 4)`` with bottom row
  ``[0, 0, 0, 1]``: ``x_cam = R @ x_world + t``. Camera axes are OpenCV's: +x right, +y down,
  +z forward (into the scene).
- ``intrinsics`` are pinhole matrices in **pixels**, shape ``(..., 3, 3)``:
  ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``, zero skew.
- Pixel ``(x, y)`` (column, row) has its centre at the image coordinate ``(u, v) = (x, y)``
  (OpenCV). An image of width ``W`` therefore spans ``u`` in ``[-0.5, W - 0.5]``.
- ``depth`` is planar z-depth in the camera frame (not distance along the ray).
- ``image_size`` and ``grid_size`` are always ``(height, width)``; the model's patch grid is
  ``image_size // PATCH_SIZE``, so every image side it sees is a multiple of :data:`PATCH_SIZE`.
"""

from __future__ import annotations

import torch
from torch import Tensor

PATCH_SIZE = 14
"""Pixels per patch side: DINOv2's, so the image sizes the data code makes fit the model."""

ROTATION_TOLERANCE = 1e-4
"""Largest allowed entry of ``|R R^T - I|`` for a matrix to count as a rotation."""


def rotation_translation(extrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Split ``(..., 4, 4)`` world-to-camera matrices into ``R (..., 3, 3)`` and ``t (..., 3)``."""
    return extrinsics[..., :3, :3], extrinsics[..., :3, 3]


def make_extrinsics(rotation: Tensor, translation: Tensor) -> Tensor:
    """Assemble ``(..., 4, 4)`` rigid matrices from ``R (..., 3, 3)`` and ``t (..., 3)``."""
    out = torch.zeros(*rotation.shape[:-2], 4, 4, dtype=rotation.dtype, device=rotation.device)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def invert_extrinsics(extrinsics: Tensor) -> Tensor:
    """Analytic inverse of rigid ``(..., 4, 4)`` matrices: ``[R | t]^-1 = [R^T | -R^T t]``.

    Turns world-to-camera into camera-to-world and back. Assumes ``R`` is a rotation (see
    :func:`validate_cameras`).
    """
    rotation, translation = rotation_translation(extrinsics)
    rotation_inv = rotation.transpose(-1, -2)
    return make_extrinsics(rotation_inv, -(rotation_inv @ translation.unsqueeze(-1)).squeeze(-1))


def camera_centers(extrinsics: Tensor) -> Tensor:
    """Camera centres in world coordinates, ``(..., 3)``, from world-to-camera ``(..., 4, 4)``."""
    rotation, translation = rotation_translation(extrinsics)
    return -(rotation.transpose(-1, -2) @ translation.unsqueeze(-1)).squeeze(-1)


def lift(matrix3: Tensor) -> Tensor:
    """``blockdiag(M, 1)``: embed ``(..., 3, 3)`` matrices into ``(..., 4, 4)``."""
    out = torch.zeros(*matrix3.shape[:-2], 4, 4, dtype=matrix3.dtype, device=matrix3.device)
    out[..., :3, :3] = matrix3
    out[..., 3, 3] = 1.0
    return out


def invert_intrinsics(intrinsics: Tensor) -> Tensor:
    """Analytic inverse of zero-skew pinhole matrices ``(..., 3, 3)`` (pixel or normalised)."""
    fx, fy = intrinsics[..., 0, 0], intrinsics[..., 1, 1]
    cx, cy = intrinsics[..., 0, 2], intrinsics[..., 1, 2]
    out = torch.zeros_like(intrinsics)
    out[..., 0, 0] = 1.0 / fx
    out[..., 1, 1] = 1.0 / fy
    out[..., 0, 2] = -cx / fx
    out[..., 1, 2] = -cy / fy
    out[..., 2, 2] = 1.0
    return out


def normalized_intrinsics(intrinsics: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Intrinsics normalised by the image size and centred, as PRoPE/DPPE use them.

    ``Kn = [[fx/W, 0, cx/W - 0.5], [0, fy/H, cy/H - 0.5], [0, 0, 1]]`` for ``image_size = (H, W)``:
    ``Kn`` maps camera rays to image coordinates in about ``[-0.5, 0.5]``, image centre at 0,
    so it is unchanged when the image and ``K`` are rescaled together.
    """
    height, width = image_size
    out = torch.zeros_like(intrinsics)
    out[..., 0, 0] = intrinsics[..., 0, 0] / width
    out[..., 1, 1] = intrinsics[..., 1, 1] / height
    out[..., 0, 2] = intrinsics[..., 0, 2] / width - 0.5
    out[..., 1, 2] = intrinsics[..., 1, 2] / height - 0.5
    out[..., 2, 2] = 1.0
    return out


def project(points_world: Tensor, extrinsics: Tensor, intrinsics: Tensor) -> tuple[Tensor, Tensor]:
    """Project world points into pixels.

    Args:
        points_world: ``(..., N, 3)`` points in world coordinates.
        extrinsics: ``(..., 4, 4)`` world-to-camera.
        intrinsics: ``(..., 3, 3)`` pixels.

    Returns:
        ``uv (..., N, 2)`` pixel coordinates (OpenCV centres) and ``depth (..., N)`` (camera z).
    """
    rotation, translation = rotation_translation(extrinsics)
    points_cam = points_world @ rotation.transpose(-1, -2) + translation.unsqueeze(-2)
    depth = points_cam[..., 2]
    pixels = points_cam @ intrinsics.transpose(-1, -2)
    return pixels[..., :2] / pixels[..., 2:3], depth


def pixel_grid(height: int, width: int, *, dtype=torch.float32, device=None) -> Tensor:
    """Homogeneous pixel centres ``(H, W, 3)`` holding ``(u, v, 1)`` with ``u`` = column."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=-1)


def unproject_depth(depth: Tensor, intrinsics: Tensor) -> Tensor:
    """Camera-frame points ``(..., H, W, 3)`` from z-depth ``(..., H, W)`` and ``K (..., 3, 3)``."""
    height, width = depth.shape[-2:]
    grid = pixel_grid(height, width, dtype=depth.dtype, device=depth.device)
    rays = grid @ invert_intrinsics(intrinsics).transpose(-1, -2).unsqueeze(-3)
    return rays * depth.unsqueeze(-1)


def depth_to_world_points(depth: Tensor, extrinsics: Tensor, intrinsics: Tensor) -> Tensor:
    """World points ``(..., H, W, 3)`` from z-depth ``(..., H, W)``, world-to-camera and pixel K."""
    points_cam = unproject_depth(depth, intrinsics)
    cam_to_world = invert_extrinsics(extrinsics)
    rotation, translation = rotation_translation(cam_to_world)
    return points_cam @ rotation.transpose(-1, -2).unsqueeze(-3) + translation[..., None, None, :]


def crop_intrinsics(intrinsics: Tensor, left: float, top: float) -> Tensor:
    """Intrinsics after cropping an image so that pixel ``(left, top)`` becomes ``(0, 0)``."""
    out = intrinsics.clone()
    out[..., 0, 2] = out[..., 0, 2] - left
    out[..., 1, 2] = out[..., 1, 2] - top
    return out


def resize_intrinsics(
    intrinsics: Tensor, old_size: tuple[int, int], new_size: tuple[int, int]
) -> Tensor:
    """Intrinsics after resizing an image from ``old_size`` to ``new_size`` (both ``(H, W)``).

    Pixel centres map as ``u' = (u + 0.5) * s - 0.5`` (the image corners stay the corners, as in
    ``cv2.resize``), so ``f' = s f`` and ``c' = (c + 0.5) s - 0.5`` per axis.
    """
    scale_y = new_size[0] / old_size[0]
    scale_x = new_size[1] / old_size[1]
    out = intrinsics.clone()
    out[..., 0, 0] = intrinsics[..., 0, 0] * scale_x
    out[..., 1, 1] = intrinsics[..., 1, 1] * scale_y
    out[..., 0, 2] = (intrinsics[..., 0, 2] + 0.5) * scale_x - 0.5
    out[..., 1, 2] = (intrinsics[..., 1, 2] + 0.5) * scale_y - 0.5
    return out


def validate_cameras(
    extrinsics: Tensor,
    intrinsics: Tensor | None = None,
    *,
    extrinsics_name: str = "extrinsics",
    intrinsics_name: str = "intrinsics",
    rotation_tolerance: float = ROTATION_TOLERANCE,
) -> None:
    """Raise ``ValueError`` naming the argument unless the cameras follow the conventions above.

    Checks: shapes ``(..., 4, 4)`` / ``(..., 3, 3)`` with matching leading dims, finite values,
    rigid extrinsics (bottom row ``[0, 0, 0, 1]``, ``R`` orthonormal with ``det R = +1``), and
    zero-skew intrinsics with positive focal lengths and bottom row ``[0, 0, 1]``.
    """
    if not isinstance(extrinsics, Tensor) or extrinsics.ndim < 2 or extrinsics.shape[-2:] != (4, 4):
        raise ValueError(
            f"{extrinsics_name} must be a tensor of shape (..., 4, 4), got "
            f"{tuple(extrinsics.shape) if isinstance(extrinsics, Tensor) else type(extrinsics)}"
        )
    if not torch.isfinite(extrinsics).all():
        raise ValueError(f"{extrinsics_name} contains non-finite values")
    e = extrinsics.detach().double()
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=e.dtype, device=e.device)
    if (e[..., 3, :] - bottom).abs().max() > 1e-6:
        raise ValueError(f"{extrinsics_name} must be affine: every bottom row must be [0, 0, 0, 1]")
    rotation = e[..., :3, :3]
    eye = torch.eye(3, dtype=e.dtype, device=e.device)
    error = (rotation @ rotation.transpose(-1, -2) - eye).abs().amax()
    if error > rotation_tolerance:
        raise ValueError(
            f"{extrinsics_name}: rotation part is not orthonormal (max |R R^T - I| = "
            f"{float(error):.2e} > {rotation_tolerance:.0e})"
        )
    if (torch.linalg.det(rotation) <= 0).any():
        raise ValueError(f"{extrinsics_name}: rotation part has det <= 0 (a reflection)")

    if intrinsics is None:
        return
    if not isinstance(intrinsics, Tensor) or intrinsics.shape != extrinsics.shape[:-2] + (3, 3):
        raise ValueError(
            f"{intrinsics_name} must have shape {tuple(extrinsics.shape[:-2]) + (3, 3)} to match "
            f"{extrinsics_name}, got "
            f"{tuple(intrinsics.shape) if isinstance(intrinsics, Tensor) else type(intrinsics)}"
        )
    if not torch.isfinite(intrinsics).all():
        raise ValueError(f"{intrinsics_name} contains non-finite values")
    k = intrinsics.detach().double()
    if (k[..., 0, 0] <= 0).any() or (k[..., 1, 1] <= 0).any():
        raise ValueError(f"{intrinsics_name}: focal lengths fx, fy must be positive")
    scale = k[..., 0, 0].abs().amax()
    if (k[..., 0, 1].abs() > 1e-6 * scale).any():
        raise ValueError(f"{intrinsics_name}: skew K[0, 1] must be 0")
    bottom3 = torch.tensor([0.0, 0.0, 1.0], dtype=k.dtype, device=k.device)
    if k[..., 1, 0].abs().amax() > 0 or (k[..., 2, :] - bottom3).abs().amax() > 1e-6:
        raise ValueError(f"{intrinsics_name}: must be upper triangular with bottom row [0, 0, 1]")
