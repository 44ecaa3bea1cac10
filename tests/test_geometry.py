import math

import pytest
import torch
from conftest import random_cameras, random_rotations

from mvdepth.geometry import (
    RULE_CAMERAS,
    RULE_DEPTH,
    camera_centers,
    crop_intrinsics,
    denormalize_extrinsics,
    denormalize_points,
    depth_to_world_points,
    invert_extrinsics,
    invert_intrinsics,
    make_extrinsics,
    normalize_scene,
    normalized_intrinsics,
    project,
    resize_intrinsics,
    unproject_depth,
    validate_cameras,
)


def rot_z(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def test_invert_extrinsics_round_trip():
    extrinsics, _ = random_cameras(2, 4, (20, 30))
    eye = torch.eye(4, dtype=torch.float64).expand(2, 4, 4, 4)
    torch.testing.assert_close(extrinsics @ invert_extrinsics(extrinsics), eye)
    torch.testing.assert_close(invert_extrinsics(extrinsics), torch.linalg.inv(extrinsics))


def test_camera_center_known_value():
    # Camera at world (1, 2, 3) looking down +z with no rotation: t = -R c = (-1, -2, -3).
    extrinsics = make_extrinsics(torch.eye(3, dtype=torch.float64), torch.tensor([-1.0, -2, -3]))
    torch.testing.assert_close(camera_centers(extrinsics), torch.tensor([1.0, 2, 3]).double())
    # Rotated camera: centre maps to the camera origin.
    rotation = rot_z(0.7)
    center = torch.tensor([0.5, -1.0, 2.0], dtype=torch.float64)
    extrinsics = make_extrinsics(rotation, -rotation @ center)
    torch.testing.assert_close(camera_centers(extrinsics), center)


def test_normalized_intrinsics_known_value():
    k = torch.tensor([[100.0, 0, 64], [0, 80.0, 30], [0, 0, 1]], dtype=torch.float64)
    kn = normalized_intrinsics(k, (60, 128))
    expected = torch.tensor([[100 / 128, 0, 0.0], [0, 80 / 60, 0.0], [0, 0, 1]]).double()
    torch.testing.assert_close(kn, expected)
    torch.testing.assert_close(invert_intrinsics(kn), torch.linalg.inv(kn))


def test_project_unproject_round_trip():
    extrinsics, intrinsics = random_cameras(1, 2, (12, 16), seed=3)
    g = torch.Generator().manual_seed(0)
    depth = 1.0 + torch.rand(1, 2, 12, 16, generator=g, dtype=torch.float64)
    world = depth_to_world_points(depth, extrinsics, intrinsics)  # (1, 2, 12, 16, 3)
    uv, z = project(world.flatten(2, 3), extrinsics, intrinsics)
    v, u = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    expected_uv = torch.stack([u, v], -1).reshape(-1, 2).double().expand(1, 2, -1, -1)
    torch.testing.assert_close(uv, expected_uv)
    torch.testing.assert_close(z, depth.flatten(2))


def test_unproject_known_value():
    k = torch.tensor([[10.0, 0, 2], [0, 20.0, 1], [0, 0, 1]], dtype=torch.float64)
    depth = torch.full((3, 5), 2.0, dtype=torch.float64)
    points = unproject_depth(depth, k)
    # Pixel (x=4, y=0): ((4 - 2) / 10 * 2, (0 - 1) / 20 * 2, 2).
    torch.testing.assert_close(points[0, 4], torch.tensor([0.4, -0.1, 2.0]).double())


def test_crop_and_resize_intrinsics_follow_pixels():
    k = torch.tensor([[50.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    point = torch.tensor([[0.3, -0.2, 2.0]], dtype=torch.float64)
    eye = make_extrinsics(torch.eye(3, dtype=torch.float64), torch.zeros(3).double())
    uv, _ = project(point, eye, k)
    uv_crop, _ = project(point, eye, crop_intrinsics(k, left=5, top=7))
    torch.testing.assert_close(uv_crop, uv - torch.tensor([5.0, 7.0]).double())
    # Halving a 64 x 48 image: pixel centres map as u' = (u + 0.5) * s - 0.5.
    k_small = resize_intrinsics(k, old_size=(48, 64), new_size=(24, 32))
    uv_small, _ = project(point, eye, k_small)
    torch.testing.assert_close(uv_small, (uv + 0.5) * 0.5 - 0.5)
    # The centre of a W x H image (cx = (W - 1) / 2) stays the centre.
    torch.testing.assert_close(k_small[0, 2], torch.tensor(15.5).double())


def test_validate_cameras_accepts_valid_and_names_bad_argument():
    extrinsics, intrinsics = random_cameras(2, 3, (20, 30))
    validate_cameras(extrinsics, intrinsics)
    bad = extrinsics.clone()
    bad[0, 1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="extrinsics contains non-finite"):
        validate_cameras(bad, intrinsics)
    bad = extrinsics.clone()
    bad[0, 1, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="not orthonormal"):
        validate_cameras(bad, intrinsics)
    bad = extrinsics.clone()
    bad[1, 0, :3, 0] *= -1  # reflection
    with pytest.raises(ValueError, match="det <= 0"):
        validate_cameras(bad, intrinsics)
    bad = extrinsics.clone()
    bad[1, 2, 3, 0] = 0.5
    with pytest.raises(ValueError, match="bottom row"):
        validate_cameras(bad, intrinsics)
    bad_k = intrinsics.clone()
    bad_k[0, 0, 1, 1] = 0.0
    with pytest.raises(ValueError, match="intrinsics: focal"):
        validate_cameras(extrinsics, bad_k)
    bad_k = intrinsics.clone()
    bad_k[0, 0, 0, 1] = 3.0
    with pytest.raises(ValueError, match="skew"):
        validate_cameras(extrinsics, bad_k)
    with pytest.raises(ValueError, match="intrinsics must have shape"):
        validate_cameras(extrinsics, intrinsics[:, :2])
    with pytest.raises(ValueError, match=r"extrinsics must be a tensor of shape \(\.\.\., 4, 4\)"):
        validate_cameras(extrinsics[..., :3, :])


def test_normalize_scene_known_values():
    # Frame 0 at the world origin rotated; frames 1 and 2 at distances 2 and 4 from it.
    r0 = rot_z(0.3)
    centers = torch.tensor([[1.0, 1, 1], [3.0, 1, 1], [1.0, 5, 1]], dtype=torch.float64)
    rotations = torch.stack([r0, rot_z(-0.2), rot_z(1.0)])
    translations = -(rotations @ centers.unsqueeze(-1)).squeeze(-1)
    extrinsics = make_extrinsics(rotations, translations)
    depth = torch.full((3, 4, 5), 6.0, dtype=torch.float64)
    result = normalize_scene(extrinsics, depth)
    assert result.rule == RULE_CAMERAS
    torch.testing.assert_close(result.scale, torch.tensor(1 / 3).double())
    torch.testing.assert_close(result.extrinsics[0], torch.eye(4, dtype=torch.float64))
    new_centers = camera_centers(result.extrinsics)
    torch.testing.assert_close(new_centers[1:].norm(dim=-1).mean(), torch.tensor(1.0).double())
    torch.testing.assert_close(result.depth, depth / 3)
    # Relative rotations are kept.
    torch.testing.assert_close(result.extrinsics[1, :3, :3], rotations[1] @ r0.T)
    # The other reading of "mean distance of all camera centres": all 3, frame 0's 0 included,
    # (0 + 2 + 4) / 3 = 2.
    every = normalize_scene(extrinsics, depth, centres="all")
    torch.testing.assert_close(every.scale, torch.tensor(1 / 2).double())
    torch.testing.assert_close(
        camera_centers(every.extrinsics).norm(dim=-1).mean(), torch.tensor(1.0).double()
    )
    with pytest.raises(ValueError, match="centres"):
        normalize_scene(extrinsics, depth, centres="mean")


def test_normalize_scene_is_invariant_to_world_similarity():
    extrinsics, intrinsics = random_cameras(2, 4, (10, 12), seed=5)
    g = torch.Generator().manual_seed(2)
    rotation = random_rotations(1, g)[0]
    world = make_extrinsics(rotation, torch.tensor([0.3, -2.0, 1.0]).double())
    scale = 2.5
    moved = extrinsics @ world  # same cameras in another world frame
    moved[..., :3, 3] *= scale  # and another unit
    a = normalize_scene(extrinsics)
    b = normalize_scene(moved)
    torch.testing.assert_close(a.extrinsics, b.extrinsics)
    torch.testing.assert_close(b.scale, a.scale / scale)
    assert a.rule == [RULE_CAMERAS, RULE_CAMERAS]


def test_normalize_scene_pure_rotation_falls_back_to_depth():
    k = torch.tensor([[10.0, 0, 1.5], [0, 10.0, 1.5], [0, 0, 1]], dtype=torch.float64)
    rotations = torch.stack([rot_z(0.0), rot_z(0.5)])
    center = torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
    extrinsics = make_extrinsics(rotations, -(rotations @ center))
    depth = torch.full((2, 4, 4), 3.0, dtype=torch.float64)
    valid = torch.zeros(2, 4, 4, dtype=torch.bool)
    valid[0, 1, 2] = True  # pixel u=2, v=1: ray (0.05, -0.05, 1) at z = 3
    valid[1, 0, 0] = True  # pixel u=0, v=0: ray (-0.15, -0.15, 1) at z = 3
    result = normalize_scene(extrinsics, depth, valid, k.expand(2, 3, 3))
    assert result.rule == RULE_DEPTH
    mean = 3 * (math.sqrt(0.05**2 * 2 + 1) + math.sqrt(0.15**2 * 2 + 1)) / 2
    torch.testing.assert_close(result.scale, torch.tensor(1 / mean).double())
    torch.testing.assert_close(result.depth, depth / mean)
    with pytest.raises(ValueError, match="fallback"):
        normalize_scene(extrinsics)
    with pytest.raises(ValueError, match="no valid pixel"):
        normalize_scene(extrinsics, depth, torch.zeros_like(valid), k.expand(2, 3, 3))


def test_denormalize_undoes_normalize_scene():
    """Points and cameras of a normalised scene map back to the original world exactly."""
    extrinsics, intrinsics = (c[0] for c in random_cameras(1, 4, (6, 8), seed=3))
    generator = torch.Generator().manual_seed(3)
    depth = torch.rand(4, 6, 8, generator=generator, dtype=torch.float64) + 1
    normalized = normalize_scene(extrinsics, depth)
    scale = 1 / normalized.scale
    restored = denormalize_extrinsics(normalized.extrinsics, extrinsics[0], scale)
    torch.testing.assert_close(restored, extrinsics)
    points = depth_to_world_points(normalized.depth, normalized.extrinsics, intrinsics)
    world = denormalize_points(points, extrinsics[0], scale)
    torch.testing.assert_close(world, depth_to_world_points(depth, extrinsics, intrinsics))
