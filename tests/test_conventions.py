"""Foreign camera conventions -> mvdepth's, each checked against the source convention's own
projection rule."""

import numpy as np
import pytest
import torch

from mvdepth.geometry import conventions as cv
from mvdepth.geometry import project


def random_rotation(rng):
    q = rng.normal(size=4)
    return cv.quaternion_to_matrix(q)[0]


def our_projection(extrinsics, intrinsics, point):
    uv, z = project(
        torch.from_numpy(point)[None], torch.from_numpy(extrinsics), torch.from_numpy(intrinsics)
    )
    return uv[0].numpy(), float(z[0])


@pytest.mark.parametrize("size", [(48, 64), (64, 48)])
@pytest.mark.parametrize("intrinsics_format", ["ndc_isotropic", "ndc_norm_image_bounds"])
def test_pytorch3d_camera_projects_like_pytorch3d(size, intrinsics_format):
    rng = np.random.default_rng(0)
    height, width = size
    rotation, translation = random_rotation(rng), rng.normal(size=3) + [0, 0, 6]
    focal, principal = rng.uniform(1, 2, 2), rng.uniform(-0.2, 0.2, 2)
    extrinsics, intrinsics = cv.from_pytorch3d(
        rotation, translation, focal, principal, size, intrinsics_format
    )
    if intrinsics_format == "ndc_isotropic":
        sx = sy = min(size) / 2
    else:
        sx, sy = width / 2, height / 2
    for _ in range(5):
        x_world = rng.normal(size=3)
        x_cam = x_world @ rotation + translation  # PyTorch3D: row vectors, +x left, +y up
        ndc = focal * x_cam[:2] / x_cam[2] + principal
        # NDC +1 is the left/top image edge; pixel i's centre is at screen i + 0.5.
        expected = np.array([width / 2 - ndc[0] * sx, height / 2 - ndc[1] * sy]) - 0.5
        uv, z = our_projection(extrinsics, intrinsics, x_world)
        np.testing.assert_allclose(uv, expected, atol=1e-9)
        assert abs(z - x_cam[2]) < 1e-9
    with pytest.raises(ValueError, match="intrinsics_format"):
        cv.from_pytorch3d(rotation, translation, focal, principal, size, "screen")


def test_opengl_camera_looks_down_minus_z():
    camera_to_world = np.eye(4)
    camera_to_world[:3, 3] = [1.0, 2.0, 3.0]
    extrinsics = cv.from_opengl_camera_to_world(camera_to_world)
    # In OpenGL the camera looks along -z with +y up: that point is straight ahead, and a
    # point above it (world +y) is higher in the image (smaller v).
    k = cv.pinhole(100, 100, 50, 50)
    uv, z = our_projection(extrinsics, k, np.array([1.0, 2.0, -1.0]))
    np.testing.assert_allclose(uv, [50, 50])
    assert z == pytest.approx(4.0)
    uv_up, _ = our_projection(extrinsics, k, np.array([1.0, 2.5, -1.0]))
    uv_right, _ = our_projection(extrinsics, k, np.array([1.5, 2.0, -1.0]))
    assert uv_up[1] < 50 and uv_right[0] > 50


def test_quaternions_and_axis_angle():
    rng = np.random.default_rng(1)
    rotations = np.stack([random_rotation(rng) for _ in range(50)])
    rotations[0] = np.diag([1.0, -1.0, -1.0])  # 180 degrees: the w = 0 branch
    rotations[1] = np.diag([-1.0, 1.0, -1.0])
    q = cv.matrix_to_quaternion(rotations)
    np.testing.assert_allclose(cv.quaternion_to_matrix(q), rotations, atol=1e-12)
    vectors = rng.normal(size=(10, 3))
    matrices = cv.axis_angle_to_matrix(vectors)
    for v, m in zip(vectors, matrices, strict=True):
        np.testing.assert_allclose(m @ v, v, atol=1e-12)  # the axis is fixed
        assert np.trace(m) == pytest.approx(1 + 2 * np.cos(np.linalg.norm(v)))


def test_pose_interpolation_is_exact_on_constant_rate_motion():
    rng = np.random.default_rng(2)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    start, velocity = random_rotation(rng), rng.normal(size=3)

    def pose(t):
        return cv.rigid(start @ cv.axis_angle_to_matrix(axis * 0.7 * t)[0], velocity * t)

    times = np.array([0.0, 0.1, 0.2, 0.35])
    samples = np.stack([pose(t) for t in times])
    queries = np.array([0.03, 0.1, 0.27, 0.34, 0.5])
    poses, ok = cv.interpolate_poses(times, samples, queries, max_gap=0.2)
    assert ok.tolist() == [True, True, True, True, False]
    for query, result in zip(queries[:4], poses[:4], strict=True):
        np.testing.assert_allclose(result, pose(query), atol=1e-10)
    _, ok = cv.interpolate_poses(times, samples, queries, max_gap=0.12)
    assert ok.tolist() == [True, True, False, False, False]  # 0.2 -> 0.35 is a gap


def test_traj_lines_are_world_to_camera():
    rotation = cv.axis_angle_to_matrix([[0.1, -0.2, 0.3]])[0]
    lines = ["12.5 0.1 -0.2 0.3 1.0 2.0 3.0", "", "11.0 0 0 0 0 0 0"]
    times, extrinsics = cv.from_arkit_traj(lines)
    assert times.tolist() == [11.0, 12.5]  # sorted
    np.testing.assert_allclose(extrinsics[1][:3, :3], rotation)
    np.testing.assert_allclose(extrinsics[1][:3, 3], [1, 2, 3])
    with pytest.raises(ValueError, match="7 numbers"):
        cv.from_arkit_traj(["1 2 3"])


@pytest.mark.parametrize("turns", [1, 2, 3])
def test_quarter_turns_move_pixels_like_cv2(turns):
    import cv2

    rng = np.random.default_rng(turns)
    size = (6, 9)
    extrinsics = cv.rigid(random_rotation(rng), [0, 0, 5.0])
    k = cv.pinhole(7.0, 8.0, 3.7, 2.2)
    # Mark the pixel a world point projects to, turn the image with cv2, find the mark again.
    point = (
        -extrinsics[:3, :3].T @ extrinsics[:3, 3] + extrinsics[2, :3] * 4 + extrinsics[0, :3] * 0.9
    )
    uv, _ = our_projection(extrinsics, k, point)
    image = np.zeros(size, np.uint8)
    image[int(round(uv[1])), int(round(uv[0]))] = 255
    code = {1: cv2.ROTATE_90_CLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_COUNTERCLOCKWISE}[turns]
    turned = cv2.rotate(image, code)
    new_extrinsics, new_k = cv.rotate_camera_quarter(extrinsics, k, size, turns)
    new_uv, _ = our_projection(new_extrinsics, new_k, point)
    row, col = np.argwhere(turned == 255)[0]
    np.testing.assert_allclose(new_uv, [col, row], atol=0.5)
    # Exact: the fractional offset turns with the pixel.
    frac = uv - np.round(uv)
    expected_frac = {1: [-frac[1], frac[0]], 2: [-frac[0], -frac[1]], 3: [frac[1], -frac[0]]}[turns]
    np.testing.assert_allclose(new_uv - [col, row], expected_frac, atol=1e-9)


def test_sky_direction_from_poses():
    base = cv.rigid(np.array([[0, 1.0, 0], [0, 0, -1.0], [1.0, 0, 0]]), np.zeros(3))  # upright
    assert cv.sky_quarter_turns(base[None]) == 0
    for turns in (1, 2, 3):
        # A device turned the other way round needs these clockwise turns to be upright.
        stored, _ = cv.rotate_camera_quarter(base, cv.pinhole(1, 1, 0, 0), (4, 4), 4 - turns)
        assert cv.sky_quarter_turns(stored[None]) == turns
        upright, _ = cv.rotate_camera_quarter(stored, cv.pinhole(1, 1, 0, 0), (4, 4), turns)
        np.testing.assert_allclose(upright, base, atol=1e-12)


def test_column_major_intrinsics():
    k = cv.pinhole(500.0, 510.0, 320.0, 240.0)
    np.testing.assert_array_equal(cv.from_column_major_intrinsics(k.T.ravel()), k)
    with pytest.raises(ValueError, match="9 numbers"):
        cv.from_column_major_intrinsics([1, 2, 3])


@pytest.mark.parametrize("up", [None, np.array([0.0, -1.0, 0.0])])
def test_look_at_centres_the_target_and_keeps_up_up(up):
    center, target = np.array([3.0, -1.0, 0.5]), np.array([0.2, 0.4, -0.3])
    extrinsics = cv.look_at(center, target, up)
    world_up = np.array([0.0, 0.0, 1.0]) if up is None else up
    camera = extrinsics[:3, :3] @ target + extrinsics[:3, 3]
    assert np.allclose(camera[:2], 0) and camera[2] == pytest.approx(
        np.linalg.norm(target - center)
    )
    assert np.allclose(extrinsics[:3, :3] @ extrinsics[:3, :3].T, np.eye(3))
    assert np.linalg.det(extrinsics[:3, :3]) == pytest.approx(1.0)
    assert (extrinsics[:3, :3] @ world_up)[1] < 0  # image +y is down
    looking_up = cv.look_at(np.zeros(3), np.array([0.0, 0.0, 2.0]))  # along up: still rigid
    assert np.allclose(looking_up[:3, :3] @ looking_up[:3, :3].T, np.eye(3))
