"""Token rays for the ray-space encodings: directions, world-to-ray frames, angles."""

import math

import torch
from conftest import random_cameras

from mvdepth.geometry import camera_centers, depth_to_world_points, project
from mvdepth.pe.rays import patch_directions, plucker_rays, ray_angles, world_to_ray


def test_patch_directions_project_to_patch_centres():
    extrinsics, intrinsics = random_cameras(1, 2, (28, 42))
    directions = patch_directions(intrinsics, (28, 42), (2, 3), num_special_tokens=2)
    assert directions.shape == (1, 2, 2 + 6, 3)
    torch.testing.assert_close(directions.norm(dim=-1), torch.ones(1, 2, 8, dtype=torch.float64))
    assert torch.equal(
        directions[..., :2, :], torch.tensor([0.0, 0, 1]).expand(1, 2, 2, 3).double()
    )
    points = directions[..., 2:, :] * 5.0  # camera frame; project with identity extrinsics
    eye = torch.eye(4, dtype=torch.float64).expand(1, 2, 4, 4)
    pixels, _ = project(points, eye, intrinsics)
    expected = torch.tensor(
        [[6.5, 6.5], [20.5, 6.5], [34.5, 6.5], [6.5, 20.5], [20.5, 20.5], [34.5, 20.5]]
    )
    torch.testing.assert_close(pixels, expected.double().expand(1, 2, 6, 2))


def test_world_to_ray_frames():
    extrinsics, intrinsics = random_cameras(1, 3, (28, 42), seed=4)
    directions = patch_directions(intrinsics, (28, 42), (2, 3), num_special_tokens=1)
    frames = world_to_ray(extrinsics, directions)  # (1, 3, 7, 4, 4)
    rotation = frames[..., :3, :3]
    eye = torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(rotation @ rotation.transpose(-1, -2), eye.expand_as(rotation))
    torch.testing.assert_close(torch.linalg.det(rotation), torch.ones(1, 3, 7, dtype=torch.float64))
    # The camera centre is the origin of every ray frame; a point along the ray lies on +z.
    centers = camera_centers(extrinsics)[:, :, None]
    origin = (rotation @ centers.unsqueeze(-1)).squeeze(-1) + frames[..., :3, 3]
    torch.testing.assert_close(origin, torch.zeros_like(origin), atol=1e-12, rtol=0)
    world_rays = directions @ extrinsics[..., :3, :3]  # R^T d per token
    along = centers + 2.0 * world_rays
    local = (rotation @ along.unsqueeze(-1)).squeeze(-1) + frames[..., :3, 3]
    torch.testing.assert_close(local, torch.tensor([0.0, 0, 2]).double().expand_as(local))
    # The optical-axis token's frame is the camera frame itself.
    torch.testing.assert_close(frames[:, :, 0], extrinsics)


def test_ray_angles():
    d = torch.tensor([[0.0, 0, 1], [1.0, 0, 1], [0.0, -1, 1]], dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(
        ray_angles(d),
        torch.tensor([[0.0, 0.0], [math.pi / 4, 0.0], [0.0, math.pi / 4]], dtype=torch.float64),
    )


def test_patch_centres_follow_the_patch_stride():
    """Patches of 15 x 10 pixels (a 45 x 30 image on a 3 x 3 grid) have their own centres."""
    _, intrinsics = random_cameras(1, 1, (45, 30))
    directions = patch_directions(intrinsics, (45, 30), (3, 3))
    pixels, _ = project(directions * 3.0, torch.eye(4, dtype=torch.float64)[None, None], intrinsics)
    u = (torch.arange(3, dtype=torch.float64) + 0.5) * 10 - 0.5
    v = torch.tensor([7.0, 22, 37], dtype=torch.float64)
    expected = torch.stack(torch.meshgrid(v, u, indexing="ij")[::-1], -1).reshape(9, 2)
    torch.testing.assert_close(pixels[0, 0], expected)


def test_plucker_rays_are_the_pixel_rays_in_world():
    extrinsics, intrinsics = random_cameras(2, 3, (4, 5), seed=2)
    rays = plucker_rays(extrinsics, intrinsics, (4, 5))
    assert rays.shape == (2, 3, 6, 4, 5)
    directions, moments = rays[:, :, :3].movedim(2, -1), rays[:, :, 3:].movedim(2, -1)
    torch.testing.assert_close(directions.norm(dim=-1), torch.ones(2, 3, 4, 5).double())
    # Every world point a pixel sees lies on its ray: p - c is along d and p x d is the moment.
    depth = 1.0 + torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(0)).double()
    points = depth_to_world_points(depth, extrinsics, intrinsics)
    centers = camera_centers(extrinsics)[:, :, None, None]
    offsets = points - centers
    torch.testing.assert_close(offsets / offsets.norm(dim=-1, keepdim=True), directions)
    torch.testing.assert_close(torch.cross(points, directions, dim=-1), moments)
    # In the camera frame the moments vanish and the directions are K^-1 (u, v, 1), normalised.
    local = plucker_rays(extrinsics, intrinsics, (4, 5), frame="camera")
    assert local[:, :, 3:].abs().max() == 0
    pixel = torch.tensor([2.0, 3, 1], dtype=torch.float64).expand(2, 3, 3)  # (u, v, 1)
    ray = torch.linalg.solve(intrinsics, pixel)
    torch.testing.assert_close(local[:, :, :3, 3, 2], ray / ray.norm(dim=-1, keepdim=True))
