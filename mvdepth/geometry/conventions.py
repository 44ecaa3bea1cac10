"""Other projects' camera conventions, converted to mvdepth's (see :mod:`.camera`).

Every dataset loader gets its cameras through these functions, so each foreign convention is
written down once. All functions take and return numpy ``float64`` arrays; the results are
world-to-camera ``(..., 4, 4)`` extrinsics with OpenCV axes (+x right, +y down, +z forward) and
pixel intrinsics with pixel centres at integer coordinates.
"""

from __future__ import annotations

import cv2
import numpy as np

_FLIP_XY = np.diag([-1.0, -1.0, 1.0])
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


def invert_rigid(matrices: np.ndarray) -> np.ndarray:
    """Inverse of rigid ``(..., 4, 4)`` matrices (camera-to-world <-> world-to-camera)."""
    rotation = np.swapaxes(matrices[..., :3, :3], -1, -2)
    out = np.zeros_like(matrices, dtype=np.float64)
    out[..., :3, :3] = rotation
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation, matrices[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def rigid(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` from ``R (..., 3, 3)`` and ``t (..., 3)``."""
    out = np.zeros((*rotation.shape[:-2], 4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def look_at(center: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """World-to-camera ``(4, 4)`` (OpenCV axes) of a camera at ``center`` looking at ``target``
    with the world's ``up`` (default ``+z``) pointing up in the image (image ``+y`` is down)."""
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, dtype=np.float64)
    forward = target - center
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight along ``up``: any right will do
        right = np.cross(forward, np.array([1.0, 0.0, 0.0]))
        if np.linalg.norm(right) < 1e-6:
            right = np.cross(forward, np.array([0.0, 1.0, 0.0]))
    right = right / np.linalg.norm(right)
    rotation = np.stack([right, np.cross(forward, right), forward])
    return rigid(rotation, -rotation @ center)


def pinhole(fx, fy, cx, cy) -> np.ndarray:
    """``(..., 3, 3)`` pixel intrinsics from focal lengths and principal point (broadcast)."""
    fx, fy, cx, cy = np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (fx, fy, cx, cy))
    )
    out = np.zeros((*fx.shape, 3, 3))
    out[..., 0, 0], out[..., 1, 1] = fx, fy
    out[..., 0, 2], out[..., 1, 2] = cx, cy
    out[..., 2, 2] = 1.0
    return out


# --- PyTorch3D (CO3D) -----------------------------------------------------------------------


def from_pytorch3d(
    rotation: np.ndarray,
    translation: np.ndarray,
    focal_length: np.ndarray,
    principal_point: np.ndarray,
    image_size: tuple[int, int],
    intrinsics_format: str = "ndc_isotropic",
) -> tuple[np.ndarray, np.ndarray]:
    """PyTorch3D camera (CO3D ``viewpoint``) -> ``(extrinsics (4, 4), intrinsics (3, 3))``.

    PyTorch3D maps points as row vectors, ``X_cam = X_world @ R + T``, with camera axes +x left,
    +y up, +z forward; intrinsics are in NDC: ``ndc_isotropic`` (CO3D v2) scales both axes by
    ``min(H, W) / 2``, the legacy ``ndc_norm_image_bounds`` by ``W / 2`` and ``H / 2``.

    Pixel convention: PyTorch3D's screen space puts pixel ``i``'s centre at ``i + 0.5`` (NDC +1
    is the image's outer edge), so the OpenCV principal point is ``W / 2 - p_ndc * s - 0.5``.
    (DUSt3R writes ``W / 2 - p_ndc * s``, half a pixel off in the integer-centre convention.)
    """
    height, width = image_size
    if intrinsics_format == "ndc_isotropic":
        scale_x = scale_y = min(height, width) / 2.0
    elif intrinsics_format == "ndc_norm_image_bounds":
        scale_x, scale_y = width / 2.0, height / 2.0
    else:
        raise ValueError(
            f"intrinsics_format must be 'ndc_isotropic' or 'ndc_norm_image_bounds', "
            f"got {intrinsics_format!r}"
        )
    focal_length = np.asarray(focal_length, dtype=np.float64)
    principal_point = np.asarray(principal_point, dtype=np.float64)
    intrinsics = pinhole(
        focal_length[0] * scale_x,
        focal_length[1] * scale_y,
        width / 2.0 - principal_point[0] * scale_x - 0.5,
        height / 2.0 - principal_point[1] * scale_y - 0.5,
    )
    rotation = _FLIP_XY @ np.asarray(rotation, dtype=np.float64).T
    translation = _FLIP_XY @ np.asarray(translation, dtype=np.float64)
    return rigid(rotation, translation), intrinsics


# --- Blender / OpenGL (MegaSynth renderer) ---------------------------------------------------


def from_opengl_camera_to_world(camera_to_world: np.ndarray) -> np.ndarray:
    """OpenGL/Blender camera-to-world (camera +y up, looking down -z) -> OpenCV world-to-camera."""
    return _FLIP_YZ @ invert_rigid(np.asarray(camera_to_world, dtype=np.float64))


# --- ARKit (.traj, .pincam) -----------------------------------------------------------------


def axis_angle_to_matrix(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues: ``(N, 3)`` axis-angle vectors (radians) -> ``(N, 3, 3)`` rotations."""
    axis_angle = np.asarray(axis_angle, dtype=np.float64).reshape(-1, 3)
    return np.stack([cv2.Rodrigues(v)[0] for v in axis_angle])


def matrix_to_quaternion(rotation: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` rotations -> ``(N, 4)`` unit quaternions ``(w, x, y, z)``, ``w >= 0``."""
    r = np.asarray(rotation, dtype=np.float64).reshape(-1, 3, 3)
    # Shepperd's method: pick the largest of the four squared components for stability.
    diag = np.stack(
        [
            1 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2],
            1 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2],
            1 - r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2],
            1 - r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2],
        ],
        axis=1,
    )
    best = diag.argmax(axis=1)
    q = np.empty((len(r), 4))
    for k in range(4):
        rows = best == k
        if not rows.any():
            continue
        m = r[rows]
        s = np.sqrt(np.maximum(diag[rows, k], 1e-12)) * 2  # s = 4 |q_k|
        w = (m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1])
        if k == 0:
            q[rows] = np.stack([s / 4, w[0] / s, w[1] / s, w[2] / s], axis=1)
        elif k == 1:
            q[rows] = np.stack(
                [w[0] / s, s / 4, (m[:, 0, 1] + m[:, 1, 0]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s],
                axis=1,
            )
        elif k == 2:
            q[rows] = np.stack(
                [w[1] / s, (m[:, 0, 1] + m[:, 1, 0]) / s, s / 4, (m[:, 1, 2] + m[:, 2, 1]) / s],
                axis=1,
            )
        else:
            q[rows] = np.stack(
                [w[2] / s, (m[:, 0, 2] + m[:, 2, 0]) / s, (m[:, 1, 2] + m[:, 2, 1]) / s, s / 4],
                axis=1,
            )
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def quaternion_to_matrix(quaternion: np.ndarray) -> np.ndarray:
    """``(N, 4)`` quaternions ``(w, x, y, z)`` -> ``(N, 3, 3)`` rotations."""
    q = np.asarray(quaternion, dtype=np.float64).reshape(-1, 4)
    w, x, y, z = (q / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)


def interpolate_poses(
    times: np.ndarray, poses: np.ndarray, queries: np.ndarray, max_gap: float = 0.1
) -> tuple[np.ndarray, np.ndarray]:
    """Rigid poses ``(N, 4, 4)`` at sorted ``times (N,)`` evaluated at ``queries (M,)``.

    Rotation by spherical linear interpolation of quaternions, translation linearly (both
    between the two bracketing samples). Returns ``(poses (M, 4, 4), ok (M,))``; ``ok`` is False
    for queries outside ``[times[0], times[-1]]`` or in a gap longer than ``max_gap`` seconds.
    """
    times = np.asarray(times, dtype=np.float64)
    queries = np.asarray(queries, dtype=np.float64)
    upper = np.clip(np.searchsorted(times, queries), 1, len(times) - 1)
    lower = upper - 1
    span = times[upper] - times[lower]
    alpha = np.clip((queries - times[lower]) / np.where(span > 0, span, 1.0), 0.0, 1.0)
    ok = (queries >= times[0] - 1e-6) & (queries <= times[-1] + 1e-6) & (span <= max_gap)
    if len(times) == 1:
        return np.repeat(poses[:1], len(queries), axis=0), np.abs(queries - times[0]) < 1e-6
    q0 = matrix_to_quaternion(poses[lower, :3, :3])
    q1 = matrix_to_quaternion(poses[upper, :3, :3])
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)  # shortest arc
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-8
    w0 = np.where(small, 1 - alpha, np.sin((1 - alpha) * theta) / np.where(small, 1, sin_theta))
    w1 = np.where(small, alpha, np.sin(alpha * theta) / np.where(small, 1, sin_theta))
    rotation = quaternion_to_matrix(w0[:, None] * q0 + w1[:, None] * q1)
    translation = (1 - alpha)[:, None] * poses[lower, :3, 3] + alpha[:, None] * poses[upper, :3, 3]
    return rigid(rotation, translation), ok


def from_arkit_traj(lines: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """ARKitScenes ``*.traj`` lines ``ts rx ry rz tx ty tz`` -> ``(times (N,), extrinsics)``.

    The axis-angle rotation and translation are world-to-camera already (ARKitScenes'
    ``TrajStringToMatrix`` inverts them to get camera poses); camera axes are OpenCV's.
    """
    rows = np.array([[float(v) for v in line.split()] for line in lines if line.strip()])
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise ValueError("a .traj file needs 7 numbers per line: ts rx ry rz tx ty tz")
    order = np.argsort(rows[:, 0], kind="stable")
    rows = rows[order]
    return rows[:, 0], rigid(axis_angle_to_matrix(rows[:, 1:4]), rows[:, 4:7])


def sky_quarter_turns(extrinsics: np.ndarray, world_up: np.ndarray | None = None) -> int:
    """Clockwise quarter turns that make a capture upright, from its cameras.

    ARKitScenes stores every frame in sensor (landscape) orientation. The image direction
    pointing most to the sky (world ``+z`` by default) over the whole capture decides: up -> 0,
    left -> 1 (turn clockwise), down -> 2, right -> 3 (counter-clockwise). Computed from the
    poses because ``metadata.csv``'s ``sky_direction`` is known to be wrong for some captures.
    """
    world_up = np.array([0.0, 0.0, 1.0]) if world_up is None else np.asarray(world_up)
    rotations = np.asarray(extrinsics)[..., :3, :3]
    # Rows of R are the camera axes in world coordinates.
    up = -(rotations[:, 1, :] @ world_up).mean()  # image up = camera -y
    right = (rotations[:, 0, :] @ world_up).mean()
    return int(np.argmax([up, -right, -up, right]))


def rotate_camera_quarter(
    extrinsics: np.ndarray, intrinsics: np.ndarray, image_size: tuple[int, int], turns: int
) -> tuple[np.ndarray, np.ndarray]:
    """Cameras of an image rotated clockwise by ``turns`` quarter turns (exact, no mirroring).

    One clockwise turn of an ``H x W`` image maps pixel ``(u, v)`` to ``(H - 1 - v, u)``: the
    camera turns about its optical axis (new x = old -y, new y = old x), focal lengths swap and
    the principal point moves with its pixel. Returns ``(extrinsics, intrinsics)``.
    """
    extrinsics = np.asarray(extrinsics, dtype=np.float64).copy()
    intrinsics = np.asarray(intrinsics, dtype=np.float64).copy()
    height, width = image_size
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    for _ in range(turns % 4):
        fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
        intrinsics = pinhole(fy, fx, height - 1 - cy, cx)
        extrinsics[:3, :] = quarter @ extrinsics[:3, :]
        height, width = width, height
    return extrinsics, intrinsics


# --- Record3D (WildRGB-D) ---------------------------------------------------------------------


def from_column_major_intrinsics(values) -> np.ndarray:
    """Nine numbers of a column-major ``K`` (Record3D ``metadata``) -> ``(3, 3)``."""
    values = np.asarray(values, dtype=np.float64)
    if values.size != 9:
        raise ValueError(f"K needs 9 numbers, got {values.size}")
    return values.reshape(3, 3).T
