"""A procedural MegaSynth-like dataset that needs no files.

Each index is one scene, built from ``(seed, index)`` alone: a textured room with random boxes,
spheres, cylinders and tori inside. Colours are a function of the 3D hit point (per-object base
colour, world-space stripes, Lambert shading under a fixed light), so views are consistent across
cameras. Depth is exact planar z-depth from ray casting (open3d's ``RaycastingScene``).

Camera trajectories control how rotation and translation change together:

- ``orbit``: around the scene centre, looking at it (both change);
- ``pan``: one centre, the view direction turns (rotation only);
- ``dolly`` / ``truck``: one orientation, the centre moves along / across the view (translation
  only);
- ``random``: independent random cameras looking near the centre;
- ``mixed``: one of the above per scene.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from typing import Literal

import numpy as np
import open3d as o3d
import torch
from torch.utils.data import Dataset

from mvdepth.data.transforms import resolve_item_key
from mvdepth.geometry import normalize_scene
from mvdepth.geometry.conventions import look_at

Trajectory = Literal["orbit", "pan", "dolly", "truck", "random", "mixed"]
TRAJECTORIES = ("orbit", "pan", "dolly", "truck", "random")
_LIGHT = (np.array([0.4, -0.3, 0.85]) / np.linalg.norm([0.4, -0.3, 0.85])).astype(np.float32)
_ROOM = 6.0  # half size of the room: every ray hits something


def trajectory_cameras(
    mode: str,
    num_views: int,
    rng: np.random.Generator,
    orbit_step: tuple[float, float] = (0.15, 0.45),
) -> np.ndarray:
    """``(num_views, 4, 4)`` world-to-camera matrices for a trajectory ``mode``.

    ``orbit_step``: range of the angle (radians) between consecutive orbit views.
    """
    radius = rng.uniform(3.0, 4.5)
    height = rng.uniform(-0.5, 1.5)
    azimuth = rng.uniform(0, 2 * np.pi)
    start = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
    target = rng.normal(0, 0.3, 3)
    k = np.arange(num_views)
    if mode == "orbit":
        angles = azimuth + k * rng.uniform(*orbit_step) * rng.choice([-1, 1])
        return np.stack(
            [
                look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]), target)
                for a in angles
            ]
        )
    if mode == "pan":
        base = target - start
        yaws = k * rng.uniform(0.08, 0.2) * rng.choice([-1, 1])
        cameras = []
        for yaw in yaws:
            c, s = np.cos(yaw), np.sin(yaw)
            turned = np.array([c * base[0] - s * base[1], s * base[0] + c * base[1], base[2]])
            cameras.append(look_at(start, start + turned))
        return np.stack(cameras)
    if mode in ("dolly", "truck"):
        first = look_at(start, target)
        axis = first[2, :3] if mode == "dolly" else first[0, :3]  # camera z or x in world
        step = rng.uniform(0.15, 0.35) * rng.choice([-1, 1])
        cameras = np.repeat(first[None], num_views, axis=0)
        for i in k:
            center = start + i * step * axis
            cameras[i, :3, 3] = -first[:3, :3] @ center
        return cameras
    if mode == "random":
        cameras = []
        for _ in k:
            direction = rng.normal(size=3)
            direction[2] = abs(direction[2]) * 0.5
            center = direction / np.linalg.norm(direction) * rng.uniform(2.5, 4.5)
            cameras.append(look_at(center, rng.normal(0, 0.5, 3)))
        return np.stack(cameras)
    raise ValueError(f"unknown trajectory {mode!r}; choose from {TRAJECTORIES + ('mixed',)}")


def _random_mesh(rng: np.random.Generator) -> o3d.geometry.TriangleMesh:
    kind = rng.integers(4)
    if kind == 0:
        size = rng.uniform(0.3, 1.2, 3)
        mesh = o3d.geometry.TriangleMesh.create_box(*size)
        mesh.translate(-size / 2)
    elif kind == 1:
        mesh = o3d.geometry.TriangleMesh.create_sphere(rng.uniform(0.2, 0.7), resolution=16)
    elif kind == 2:
        mesh = o3d.geometry.TriangleMesh.create_cylinder(
            rng.uniform(0.15, 0.5), rng.uniform(0.4, 1.5)
        )
    else:
        mesh = o3d.geometry.TriangleMesh.create_torus(rng.uniform(0.3, 0.6), rng.uniform(0.08, 0.2))
    q = rng.normal(size=4)
    mesh.rotate(o3d.geometry.get_rotation_matrix_from_quaternion(q / np.linalg.norm(q)))
    position = rng.uniform(-2.0, 2.0, 3)
    position[2] = rng.uniform(-0.5, 1.5)
    mesh.translate(position)
    return mesh


class SyntheticScene:
    """One random scene: geometry for ray casting plus per-object texture parameters."""

    def __init__(self, rng: np.random.Generator, num_primitives: tuple[int, int] = (6, 14)):
        self.raycaster = o3d.t.geometry.RaycastingScene()
        room = o3d.geometry.TriangleMesh.create_box(2 * _ROOM, 2 * _ROOM, 2 * _ROOM)
        room.translate(np.array([-_ROOM, -_ROOM, -2.0]))
        meshes = [room] + [_random_mesh(rng) for _ in range(rng.integers(*num_primitives))]
        for mesh in meshes:
            self.raycaster.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        n = len(meshes)
        base = rng.uniform(0.15, 0.95, (n, 3))
        self.base = base.astype(np.float32)
        self.stripe_delta = (base * rng.uniform(-0.5, 0.0, (n, 3))).astype(np.float32)
        frequency = rng.normal(0, 1, (3, 2))
        frequency *= rng.uniform(1.5, 6.0, 2) / np.linalg.norm(frequency, axis=0)
        self.frequency = frequency.astype(np.float32)  # (3, 2): two world-space waves
        self.phase = rng.uniform(0, 2 * np.pi, (n, 2)).astype(np.float32)

    def render(
        self,
        extrinsics: np.ndarray,
        intrinsics: np.ndarray,
        size: tuple[int, int],
        threads: int | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Image ``(H, W, 3)`` float32 in ``[0, 1]`` and z-depth ``(H, W)`` float32 (0 = miss).

        ``threads``: ray-casting threads; default one inside DataLoader workers (which run in
        parallel already), all cores otherwise.
        """
        height, width = size
        rotation, translation = extrinsics[:3, :3], extrinsics[:3, 3]
        # Camera-frame rays K^-1 [u, v, 1] (z = 1, so the hit distance is the z-depth) turned
        # to world: one 3x3 product per pixel, in float32 (open3d casts in float32 anyway).
        to_world = (np.linalg.inv(intrinsics).T @ rotation).astype(np.float32)
        center = (-rotation.T @ translation).astype(np.float32)
        pixels = _pixels(height, width)
        rays = np.empty((height * width, 6), np.float32)
        rays[:, :3] = center
        rays[:, 3:] = pixels @ to_world
        if threads is None:
            threads = 1 if torch.utils.data.get_worker_info() is not None else 0
        hits = self.raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=threads)
        depth = hits["t_hit"].numpy()
        geometry = hits["geometry_ids"].numpy().astype(np.intp)
        hit = np.isfinite(depth)
        missed = not hit.all()  # the room is closed: rays miss only for cameras outside it
        if missed:
            depth[~hit] = 0.0
            geometry[~hit] = 0
        # Stripes: world-space plane waves (the same point has the same colour in every view),
        # shifted per object. The wave phase at the hit point center + depth * direction is
        # linear in depth, so the 3D points themselves are never formed.
        waves = pixels @ (to_world @ self.frequency)
        waves *= depth[:, None]
        waves += center @ self.frequency + np.take(self.phase, geometry, axis=0)
        mix = np.sin(waves)
        mix = 0.5 + 0.5 * mix[:, 0] * mix[:, 1]
        # Colour: base + (stripe - base) * mix, Lambert-like shading under a fixed light.
        color = np.take(self.stripe_delta, geometry, axis=0)
        color *= mix[:, None]
        color += np.take(self.base, geometry, axis=0)
        shade = 0.45 + 0.55 * np.abs(hits["primitive_normals"].numpy() @ _LIGHT)
        if missed:
            shade *= hit
        color *= shade[:, None]
        return color.reshape(height, width, 3), depth.reshape(height, width)


@functools.lru_cache(maxsize=8)
def _pixels(height: int, width: int) -> np.ndarray:
    """``(H * W, 3)`` homogeneous pixel centres ``(u, v, 1)`` (integers, row-major)."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    grid = np.stack([u.ravel(), v.ravel(), np.ones(height * width, np.float32)], axis=1)
    grid.setflags(write=False)
    return grid


class SyntheticDataset(Dataset):
    """Procedural multi-view scenes; item ``i`` is the same for a given ``seed`` and options.

    Items follow :func:`mvdepth.data.build_dataset`'s format: ``images (S, 3, H, W)``,
    ``depths``, ``valid``, ``intrinsics``, ``extrinsics`` (normalised: frame 0 identity, mean
    distance of the other centres 1), ``scale``, ``scene``, ``frames``.

    Args:
        num_views: views per sample.
        image_size: ``(H, W)``.
        seed: base seed.
        trajectory: a mode of :data:`TRAJECTORIES`, ``mixed`` (one of them per scene) or a list
            of modes to mix.
        length: number of items, or ``None`` for an endless stream (``2**62`` distinct scenes).
        num_primitives: ``[low, high)`` objects per scene.
        fov_degrees: range of the horizontal field of view.
        raycast_threads: see :meth:`SyntheticScene.render`.
        orbit_step: range of the angle (radians) between consecutive ``orbit`` views; a
            narrow range makes the normalised depth range narrow too (the demo's easy setting).
    """

    name = "synthetic"

    def __init__(
        self,
        num_views: int,
        image_size: tuple[int, int],
        seed: int = 0,
        trajectory: Trajectory | Sequence[str] = "mixed",
        length: int | None = 100_000,
        num_primitives: tuple[int, int] = (6, 14),
        fov_degrees: tuple[float, float] = (45.0, 75.0),
        raycast_threads: int | None = None,
        orbit_step: tuple[float, float] = (0.15, 0.45),
    ):
        modes = TRAJECTORIES if trajectory == "mixed" else trajectory
        modes = (modes,) if isinstance(modes, str) else tuple(modes)
        if not modes or any(m not in TRAJECTORIES for m in modes):
            raise ValueError(
                f"trajectory must be one of {TRAJECTORIES + ('mixed',)} or a list of them, "
                f"got {trajectory!r}"
            )
        if num_views < 1:
            raise ValueError(f"num_views must be >= 1, got {num_views}")
        self.num_views = num_views
        self.image_size = tuple(image_size)
        self.seed = seed
        self.trajectory = trajectory
        self.modes = modes
        self.length = 2**62 if length is None else length
        self.num_primitives = tuple(num_primitives)
        self.fov_degrees = tuple(fov_degrees)
        self.raycast_threads = raycast_threads
        self.orbit_step = tuple(orbit_step)

    def __len__(self) -> int:
        return self.length

    def _draw_scene(self, key):
        index, num_views, size, rng = resolve_item_key(
            key, self.seed, self.num_views, self.image_size, self.length
        )
        mode = self.modes[rng.integers(len(self.modes))] if len(self.modes) > 1 else self.modes[0]
        return index, num_views, size, rng, mode, SyntheticScene(rng, self.num_primitives)

    def scene(self, key) -> SyntheticScene:
        """The geometry behind item ``key``, in the world frame its cameras were drawn in (to
        check exported clouds against the true surfaces: ``scene.raycaster``)."""
        return self._draw_scene(key)[-1]

    def __getitem__(self, key) -> dict:
        """``key``: an index, or ``(index, num_views, aspect, nonce)`` from the batch sampler."""
        index, num_views, size, rng, mode, scene = self._draw_scene(key)
        height, width = size
        focal = 0.5 * width / np.tan(np.deg2rad(rng.uniform(*self.fov_degrees)) / 2)
        intrinsics = np.array(
            [[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]]
        )
        extrinsics = trajectory_cameras(mode, num_views, rng, self.orbit_step)
        images = np.empty((num_views, 3, *size), np.float32)  # written channel-first once
        depths = np.empty((num_views, *size), np.float32)
        for i, e in enumerate(extrinsics):
            image, depths[i] = scene.render(e, intrinsics, size, self.raycast_threads)
            images[i] = image.transpose(2, 0, 1)
        depth = torch.from_numpy(depths)
        normalized = normalize_scene(
            torch.from_numpy(extrinsics),
            depth,
            intrinsics=torch.from_numpy(intrinsics).expand(num_views, 3, 3),
        )
        return {
            "images": torch.from_numpy(images),
            "depths": normalized.depth.float(),
            "valid": depth > 0,
            "intrinsics": torch.from_numpy(intrinsics).float().expand(num_views, 3, 3).clone(),
            "extrinsics": normalized.extrinsics.float(),
            "scale": float(1.0 / normalized.scale),  # what the scene was divided by
            "reference_extrinsics": torch.from_numpy(extrinsics[0]),  # frame 0 in world
            "scene": f"synthetic-{self.seed}-{index}-{mode}",
            "frames": [f"{i:03d}" for i in range(num_views)],
            "skipped": [],
        }
