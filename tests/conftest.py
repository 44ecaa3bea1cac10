"""Shared helpers: random valid cameras and tokens (seeded, float64 by default)."""

from __future__ import annotations

import pytest
import torch

from mvdepth.geometry import depth_to_world_points, make_extrinsics, project


def random_rotations(n: int, generator: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    """``(n, 3, 3)`` proper rotations from QR of Gaussian matrices."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    q = q * torch.sign(torch.linalg.det(q))[:, None, None]
    return q.to(dtype)


def random_cameras(
    batch: int,
    frames: int,
    image_size: tuple[int, int],
    *,
    seed: int = 0,
    dtype=torch.float64,
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-to-camera ``(B, S, 4, 4)`` and pixel intrinsics ``(B, S, 3, 3)`` (fx != fy)."""
    g = torch.Generator().manual_seed(seed)
    height, width = image_size
    rotation = random_rotations(batch * frames, g)
    translation = torch.randn(batch * frames, 3, generator=g, dtype=torch.float64)
    extrinsics = make_extrinsics(rotation, translation).view(batch, frames, 4, 4)
    u = torch.rand(batch, frames, 4, generator=g, dtype=torch.float64)
    intrinsics = torch.zeros(batch, frames, 3, 3, dtype=torch.float64)
    intrinsics[..., 0, 0] = width * (0.8 + 0.6 * u[..., 0])
    intrinsics[..., 1, 1] = height * (0.8 + 0.6 * u[..., 1])
    intrinsics[..., 0, 2] = width * (0.4 + 0.2 * u[..., 2])
    intrinsics[..., 1, 2] = height * (0.4 + 0.2 * u[..., 3])
    intrinsics[..., 2, 2] = 1.0
    return extrinsics.to(dtype), intrinsics.to(dtype)


def random_qkv(shape, *, seed: int = 1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return tuple(torch.randn(*shape, generator=g, dtype=torch.float64).to(dtype) for _ in range(3))


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    """One finished tiny run for the session (:func:`helpers.train_finished_run`): copy it
    (:func:`helpers.copy_run`) before changing it."""
    from helpers import train_finished_run

    return train_finished_run(tmp_path_factory.mktemp("finished-run"))


@pytest.fixture
def generator() -> torch.Generator:
    return torch.Generator().manual_seed(1234)


def reprojection(item, source: int, target: int, tolerance: float = 0.02) -> tuple[float, float]:
    """Project view ``source``'s depth into ``target``; compare with ``target``'s own depth.

    Returns the fractions of projected pixels that agree (same surface, relative ``tolerance``)
    and that ``target`` sees *through* (its depth is farther: impossible for consistent views,
    up to pixel rounding at edges). Pixels where ``target`` is nearer are occlusions.
    """
    depth, extrinsics, intrinsics = (
        item[key][source].double() for key in ("depths", "extrinsics", "intrinsics")
    )
    points = depth_to_world_points(depth, extrinsics, intrinsics)
    points = points[item["valid"][source]]
    uv, z = project(
        points, item["extrinsics"][target].double(), item["intrinsics"][target].double()
    )
    height, width = item["depths"].shape[-2:]
    u, v = uv[:, 0].round().long(), uv[:, 1].round().long()
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height) & (z > 0)
    seen = item["depths"][target].double()[v[inside], u[inside]]
    z = z[inside]
    agree = (seen - z).abs() < tolerance * z
    through = seen > z * (1 + tolerance)
    return float(agree.double().mean()), float(through.double().mean())
