"""Point clouds from depth maps: unprojection, confidence filtering, voxel down-sampling, and
export as PLY, as a GLB scene with camera frusta, and as a preview picture (no GPU, no display).

Everything here works in one world frame, given by the cameras passed in (world-to-camera
OpenCV extrinsics, pixel intrinsics): pass the original cameras and depth in their units to get
the cloud back in the input's world frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor

from mvdepth.errors import UserError
from mvdepth.geometry import camera_centers, denormalize_points, depth_to_world_points
from mvdepth.geometry.conventions import look_at
from mvdepth.utils.io import write_bytes_atomic


class EmptyCloudError(UserError, ValueError):
    """No point survived the masks and the confidence filter."""


@dataclass
class PointCloud:
    """``points (N, 3)`` float32 world coordinates, ``colors (N, 3)`` uint8 RGB, and the
    confidence ``(N,)`` float32 of each point when it came from a prediction."""

    points: np.ndarray
    colors: np.ndarray
    confidence: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    def subset(self, keep: np.ndarray) -> PointCloud:
        confidence = None if self.confidence is None else self.confidence[keep]
        return PointCloud(self.points[keep], self.colors[keep], confidence)


def cloud_from_depth(
    depth: Tensor,
    extrinsics: Tensor,
    intrinsics: Tensor,
    images: Tensor,
    *,
    valid: Tensor | None = None,
    confidence: Tensor | None = None,
) -> PointCloud:
    """Unproject every valid pixel of every view into one coloured cloud.

    Args:
        depth: ``(S, H, W)`` z-depth in the units of the cameras.
        extrinsics: ``(S, 4, 4)`` world-to-camera (OpenCV axes).
        intrinsics: ``(S, 3, 3)`` pixels of ``depth``.
        images: ``(S, 3, H, W)`` float in ``[0, 1]``, the colours.
        valid: optional ``(S, H, W)`` bool; default: finite positive depth.
        confidence: optional ``(S, H, W)`` per-pixel confidence (higher is better).
    """
    if depth.ndim != 3 or images.shape != (depth.shape[0], 3, *depth.shape[1:]):
        raise ValueError(
            f"depth must be (S, H, W) and images (S, 3, H, W) of the same size; got "
            f"{tuple(depth.shape)} and {tuple(images.shape)}"
        )
    depth = depth.double()
    mask = torch.isfinite(depth) & (depth > 0)
    if valid is not None:
        mask &= valid.bool()
    points = depth_to_world_points(depth, extrinsics.double(), intrinsics.double())[mask]
    colors = (images.permute(0, 2, 3, 1)[mask].clamp(0, 1) * 255).round().to(torch.uint8)
    return PointCloud(
        points.float().numpy(),
        colors.numpy(),
        None if confidence is None else confidence[mask].float().numpy(),
    )


def merge_clouds(clouds: list[PointCloud]) -> PointCloud:
    """One cloud from several (confidence kept only if all have it)."""
    confidence = None
    if all(c.confidence is not None for c in clouds):
        confidence = np.concatenate([c.confidence for c in clouds])
    return PointCloud(
        np.concatenate([c.points for c in clouds]),
        np.concatenate([c.colors for c in clouds]),
        confidence,
    )


def filter_confidence(cloud: PointCloud, percentile: float) -> PointCloud:
    """Keep the points whose confidence is at or above ``percentile`` (0-100) of all of them,
    e.g. 50 keeps the more confident half.

    Raises:
        EmptyCloudError: when no point is left.
    """
    if cloud.confidence is None:
        raise ValueError("filtering by confidence needs the points' confidence")
    if not 0 <= percentile <= 100:
        raise ValueError(f"the confidence percentile must be in [0, 100], got {percentile}")
    if len(cloud):
        cloud = cloud.subset(cloud.confidence >= np.percentile(cloud.confidence, percentile))
    if not len(cloud):
        raise EmptyCloudError("the point cloud is empty: no point passes the confidence filter")
    return cloud


def thin_cloud(cloud: PointCloud, most: int | None, seed: int = 0) -> PointCloud:
    """At most ``most`` points of ``cloud``: a random subset drawn with ``seed`` (the same
    points every time), in the cloud's order; the whole cloud when it fits or ``most`` is
    ``None`` or 0."""
    if most is not None and most < 0:
        raise ValueError(f"the most points must be >= 0, got {most}")
    if not most or len(cloud) <= most:
        return cloud
    keep = np.sort(np.random.default_rng(seed).choice(len(cloud), most, replace=False))
    return cloud.subset(keep)


def sample_cloud(item: dict) -> PointCloud:
    """The ground-truth cloud of a dataset item, in the dataset's own world frame and units
    (the normalisation undone with ``reference_extrinsics`` and ``scale``), to check loaders."""
    cloud = cloud_from_depth(
        item["depths"], item["extrinsics"], item["intrinsics"], item["images"], valid=item["valid"]
    )
    world = denormalize_points(
        torch.from_numpy(cloud.points).double(), item["reference_extrinsics"], item["scale"]
    )
    return PointCloud(world.float().numpy(), cloud.colors)


def voxel_downsample(cloud: PointCloud, voxel_size: float) -> PointCloud:
    """One point per occupied voxel of side ``voxel_size`` (open3d; colours averaged)."""
    import open3d as o3d

    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud.points.astype(np.float64)))
    pcd.colors = o3d.utility.Vector3dVector(cloud.colors.astype(np.float64) / 255)
    down = pcd.voxel_down_sample(voxel_size)
    colors = (np.asarray(down.colors) * 255).round().astype(np.uint8)
    return PointCloud(np.asarray(down.points, dtype=np.float32), colors)


# --- files ----------------------------------------------------------------------------------


def write_ply(cloud: PointCloud, path: str | Path) -> Path:
    """Binary PLY with per-vertex RGB(A) colours."""
    import trimesh

    data = trimesh.PointCloud(cloud.points, colors=cloud.colors).export(file_type="ply")
    return write_bytes_atomic(Path(path), data)


def frustum_segments(
    extrinsics: Tensor, intrinsics: Tensor, image_sizes: list[tuple[int, int]], size: float
) -> np.ndarray:
    """``(S, 8, 2, 3)`` line segments of each camera's frustum: apex to the 4 image corners and
    the image rectangle, drawn at depth ``size``; ``image_sizes``: ``(H, W)`` per camera."""
    corners = torch.tensor(
        [
            [[-0.5, -0.5, 1], [w - 0.5, -0.5, 1], [w - 0.5, h - 0.5, 1], [-0.5, h - 0.5, 1]]
            for h, w in image_sizes
        ],
        dtype=torch.float64,
    )
    s = extrinsics.shape[0]
    k_inv = torch.linalg.inv(intrinsics.double())
    camera = torch.einsum("sij,snj->sni", k_inv, corners) * float(size)
    rotation, translation = extrinsics[:, :3, :3].double(), extrinsics[:, :3, 3].double()
    world = torch.einsum("sji,snj->sni", rotation, camera - translation[:, None])
    apex = camera_centers(extrinsics.double())[:, None].expand(s, 4, 3)
    ring = torch.roll(world, -1, dims=1)
    segments = torch.cat(
        [torch.stack([apex, world], dim=2), torch.stack([world, ring], dim=2)], dim=1
    )
    return segments.numpy()


OPENCV_TO_GLTF = np.diag([1.0, -1.0, -1.0])
"""glTF is Y-up with the viewer looking down -Z; the cameras' world uses OpenCV's axes (y down,
z forward). A GLB stores ``(x, -y, -z)`` of each world point so that glTF viewers show the
scene upright; the PLY keeps the cameras' world frame as it is."""


def write_glb(
    cloud: PointCloud,
    path: str | Path,
    extrinsics: Tensor | None = None,
    intrinsics: Tensor | None = None,
    image_sizes: list[tuple[int, int]] | None = None,
    frustum_size: float | None = None,
) -> Path:
    """A GLB scene: the cloud and, with cameras, one frustum per camera (trimesh), in glTF's
    Y-up axes (:data:`OPENCV_TO_GLTF`).

    ``image_sizes``: ``(H, W)`` per camera; ``frustum_size``: the frusta's depth in world units
    (default: 5 % of the cloud's extent).
    """
    import trimesh

    scene = trimesh.Scene()
    points = cloud.points @ OPENCV_TO_GLTF.T.astype(cloud.points.dtype)
    scene.add_geometry(trimesh.PointCloud(points, colors=cloud.colors), geom_name="cloud")
    if extrinsics is not None:
        if intrinsics is None or image_sizes is None:
            raise ValueError("frusta need intrinsics and image_sizes with the extrinsics")
        if frustum_size is None:
            low, high = np.percentile(cloud.points, [2, 98], axis=0)
            frustum_size = 0.05 * float(np.linalg.norm(high - low)) or 0.1
        segments = frustum_segments(extrinsics, intrinsics, image_sizes, frustum_size)
        for i, lines in enumerate(segments):
            entities = [trimesh.path.entities.Line([2 * k, 2 * k + 1]) for k in range(len(lines))]
            vertices = lines.reshape(-1, 3) @ OPENCV_TO_GLTF.T
            path3d = trimesh.path.Path3D(entities=entities, vertices=vertices)
            path3d.colors = np.tile(_camera_color(i, len(segments)), (len(entities), 1))
            scene.add_geometry(path3d, geom_name=f"camera_{i:03d}")
    return write_bytes_atomic(Path(path), scene.export(file_type="glb"))


def _camera_color(index: int, count: int) -> np.ndarray:
    hue = int(180 * index / max(count, 1))
    bgr = cv2.cvtColor(np.uint8([[[hue, 220, 255]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return np.array([bgr[2], bgr[1], bgr[0], 255], dtype=np.uint8)


# --- preview --------------------------------------------------------------------------------


def splat(
    cloud: PointCloud,
    extrinsics: np.ndarray,
    size: tuple[int, int] = (360, 480),
    background: int = 255,
    radius: int = 1,
    fit: bool = False,
    include: np.ndarray | None = None,
):
    """Render the cloud from a virtual camera fitted to it: ``(H, W, 3)`` uint8 RGB (and with
    ``fit`` the projection used, ``(center, focal)``, to draw more into the picture).

    A z-buffered point splat in numpy: points are drawn far to near as squares of side
    ``2 * radius - 1`` pixels, so the nearest wins. The focal length fits 96 % of the points
    and every point of ``include (N, 3)`` in front of the camera (e.g. the frusta).
    """
    height, width = size
    camera = cloud.points.astype(np.float64) @ extrinsics[:3, :3].T + extrinsics[:3, 3]
    front = camera[:, 2] > 1e-6
    camera, colors = camera[front], cloud.colors[front]
    image = np.full((height, width, 3), background, np.uint8)
    if not len(camera):
        return (image, (np.zeros(2), 1.0)) if fit else image
    xy = camera[:, :2] / camera[:, 2:]
    low, high = np.percentile(xy, [2, 98], axis=0)
    if include is not None:
        extra = include.astype(np.float64) @ extrinsics[:3, :3].T + extrinsics[:3, 3]
        extra = extra[extra[:, 2] > 1e-6]
        if len(extra):
            extra_xy = extra[:, :2] / extra[:, 2:]
            low, high = np.minimum(low, extra_xy.min(0)), np.maximum(high, extra_xy.max(0))
    center = (low + high) / 2
    focal = 0.92 * min(width / max(high[0] - low[0], 1e-9), height / max(high[1] - low[1], 1e-9))
    u = np.round((xy[:, 0] - center[0]) * focal + width / 2).astype(np.int64)
    v = np.round((xy[:, 1] - center[1]) * focal + height / 2).astype(np.int64)
    order = np.argsort(-camera[:, 2], kind="stable")
    u, v, colors = u[order], v[order], colors[order]
    for du in range(-radius + 1, radius):
        for dv in range(-radius + 1, radius):
            uu, vv = u + du, v + dv
            inside = (uu >= 0) & (uu < width) & (vv >= 0) & (vv < height)
            # Fancy assignment keeps the last write per pixel: the nearest point.
            image[vv[inside], uu[inside]] = colors[inside]
    return (image, (center, focal)) if fit else image


def preview_views(
    cloud: PointCloud, extrinsics: Tensor | None = None
) -> list[tuple[str, np.ndarray]]:
    """Two virtual cameras fitted to the cloud: behind and above the input cameras (or the
    cloud's principal axes without cameras) and from the top."""
    points = cloud.points.astype(np.float64)
    target = np.median(points, axis=0)
    extent = float(
        np.linalg.norm(np.percentile(points, 98, axis=0) - np.percentile(points, 2, axis=0))
    )
    if extrinsics is not None:
        rotations = extrinsics[:, :3, :3].double().numpy()
        forward = rotations[:, 2].mean(axis=0)
        down = rotations[:, 1].mean(axis=0)
        eye_base = camera_centers(extrinsics.double()).numpy().mean(axis=0)
    else:
        _, _, axes = np.linalg.svd(points - target, full_matrices=False)
        forward, down = axes[2], -axes[1]
        eye_base = target - forward * extent
    forward /= np.linalg.norm(forward)
    down -= forward * (down @ forward)
    down /= np.linalg.norm(down)
    behind = eye_base - forward * 0.5 * extent - down * 0.35 * extent
    top = target - down * 1.5 * extent
    return [
        ("view from the cameras", look_at(behind, target, -down)),
        ("top view", look_at(top, target, forward)),  # the cameras at the bottom
    ]


def _draw_frusta(panel: np.ndarray, view: np.ndarray, fit: tuple, segments: np.ndarray) -> None:
    """Draw frustum ``segments (S, 8, 2, 3)`` into ``panel`` with the projection ``fit`` that
    :func:`splat` used for ``view``."""
    center, focal = fit
    height, width = panel.shape[:2]
    for i, lines in enumerate(segments):
        camera = lines.reshape(-1, 3) @ view[:3, :3].T + view[:3, 3]
        if (camera[:, 2] <= 1e-6).any():
            continue  # behind the virtual camera: not drawn rather than drawn wrong
        uv = (camera[:, :2] / camera[:, 2:] - center) * focal + (width / 2, height / 2)
        color = tuple(int(c) for c in _camera_color(i, len(segments))[:3])
        for a, b in uv.reshape(-1, 2, 2).round().astype(int):
            cv2.line(panel, tuple(a), tuple(b), color, 1, cv2.LINE_AA)


def render_preview(
    cloud: PointCloud,
    path: str | Path,
    extrinsics: Tensor | None = None,
    size: tuple[int, int] = (360, 480),
    intrinsics: Tensor | None = None,
    image_sizes: list[tuple[int, int]] | None = None,
) -> Path:
    """A PNG of the cloud from two virtual cameras side by side (see :func:`preview_views`),
    each under a title band, with the cameras' frusta when their intrinsics and image sizes
    are given."""
    segments = None
    if extrinsics is not None and intrinsics is not None and image_sizes is not None:
        low, high = np.percentile(cloud.points, [2, 98], axis=0)
        depth = 0.05 * float(np.linalg.norm(high - low)) or 0.1
        segments = frustum_segments(extrinsics, intrinsics, image_sizes, depth)
    panels = []
    for title, view in preview_views(cloud, extrinsics):
        include = None if segments is None else segments.reshape(-1, 3)
        radius = 2 if len(cloud) < 200_000 else 1
        panel, fit = splat(cloud, view, size, radius=radius, fit=True, include=include)
        if segments is not None:
            _draw_frusta(panel, view, fit, segments)
        band = np.full((30, size[1], 3), 245, np.uint8)
        cv2.putText(
            band, title, (10, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (40, 40, 40), 1, cv2.LINE_AA
        )
        panels.append(np.concatenate([band, panel], axis=0))
    separator = np.full((panels[0].shape[0], 4, 3), 200, np.uint8)
    image = np.concatenate([panels[0], separator, panels[1]], axis=1)
    ok, data = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError(f"could not encode the preview for {path}")
    return write_bytes_atomic(Path(path), data.tobytes())


def export_cloud(
    cloud: PointCloud,
    out: str | Path,
    *,
    extrinsics: Tensor | None = None,
    intrinsics: Tensor | None = None,
    image_sizes: list[tuple[int, int]] | None = None,
    voxel_size: float | None = None,
    stem: str = "cloud",
) -> dict[str, Path]:
    """``<out>/<stem>.ply``, ``<stem>.glb`` (with frusta when cameras are given) and
    ``<stem>_preview.png``; optionally voxel down-sampled first.

    Raises:
        EmptyCloudError: for a cloud without points.
    """
    if not len(cloud):
        raise EmptyCloudError(f"nothing to export to {out}: the point cloud is empty")
    out = Path(out)
    if voxel_size:
        cloud = voxel_downsample(cloud, voxel_size)
    return {
        "ply": write_ply(cloud, out / f"{stem}.ply"),
        "glb": write_glb(cloud, out / f"{stem}.glb", extrinsics, intrinsics, image_sizes),
        "preview": render_preview(
            cloud,
            out / f"{stem}_preview.png",
            extrinsics,
            intrinsics=intrinsics,
            image_sizes=image_sizes,
        ),  # fmt: skip
    }
