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
- ``random``: cameras spread in random directions around the first one, looking near the centre;
- ``lookat``: centres displaced from the first one in random directions, each view turned from
  the first by an angle drawn independently of the baseline, towards its own aim point near the
  scene centre (both change, but the turn does not tell the depth scale; see
  :func:`trajectory_cameras`);
- ``mixed``: one of ``orbit``, ``pan``, ``dolly``, ``truck``, ``random`` per scene
  (:data:`MIXED_TRAJECTORIES`; ``lookat`` came later and is left out, so that the seeded
  ``mixed`` items stay as they were).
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

Trajectory = Literal["orbit", "pan", "dolly", "truck", "random", "lookat", "mixed"]
TRAJECTORIES = ("orbit", "pan", "dolly", "truck", "random", "lookat")
MIXED_TRAJECTORIES = ("orbit", "pan", "dolly", "truck", "random")
"""The modes ``mixed`` draws from: the five it always had (adding one would change which mode,
and so which cameras, every seeded ``mixed`` item gets)."""
_LIGHT = (np.array([0.4, -0.3, 0.85]) / np.linalg.norm([0.4, -0.3, 0.85])).astype(np.float32)
_ROOM = 6.0  # half size of the room: every ray hits something
_PARITY_RAY = (np.array([0.31, 0.42, 0.85]) / np.linalg.norm([0.31, 0.42, 0.85])).astype(np.float32)
_CAMERA_TRIES = 20  # redraws of a trajectory whose cameras would sit inside or on an object
_INSIDE = 5.5  # dolly, truck (and lookat) centres stay this close to the scene centre
_MIN_START = 2.0  # ... and start at least this far from it
_LOOKAT_TURN = (0.05, 0.45)  # lookat: each view's turn from the first (radians), uniform
_LOOKAT_AIM = 0.4  # lookat: std (per axis) of each view's aim point around the scene target
_LOOKAT_HEIGHT = (-1.5, 4.0)  # lookat: centres between these heights (the floor is at -2) ...
_LOOKAT_DIRECTIONS = 50  # ... and inside _INSIDE horizontally: redraws of a displacement
DEFAULT_BASELINE = (0.05, 1.0)
"""Relative baseline range of the trajectories (see :func:`trajectory_cameras`): an order of
magnitude, so that the cameras carry the normalised depth scale."""


def baseline_range(value) -> tuple[float, float]:
    """Check a ``baseline`` option: ``(low, high)`` with ``0 < low <= high``."""
    low, high = (float(v) for v in value)
    if not 0 < low <= high:
        raise ValueError(f"baseline must be (low, high) with 0 < low <= high, got {value!r}")
    return low, high


def draw_baseline(rng: np.random.Generator, baseline: tuple[float, float]) -> float:
    """A relative baseline drawn log-uniformly from ``[low, high]`` (``low == high``: fixed)."""
    low, high = baseline
    return float(np.exp(rng.uniform(np.log(low), np.log(high)))) if high > low else low


def trajectory_cameras(
    mode: str,
    num_views: int,
    rng: np.random.Generator,
    baseline: tuple[float, float] = DEFAULT_BASELINE,
) -> np.ndarray:
    """``(num_views, 4, 4)`` world-to-camera matrices (OpenCV axes) for a trajectory ``mode``.

    ``baseline``: the range of the relative baseline ``b``, drawn log-uniformly once per sample:
    the distance between consecutive camera centres (``orbit``, ``dolly``, ``truck``) or from
    the first centre to each other one (``random``: in random directions, at the first one's
    distance from the target; ``lookat``: in random directions), divided by the first
    camera's distance to the point it looks at.
    After the scene normalisation (mean distance of the other centres to frame 0 = 1) the
    depths scale like ``1 / b``, so a range of an order of magnitude makes the normalised depth
    something the images alone cannot tell, and the cameras can. ``pan`` (one centre) ignores
    it. ``dolly`` and ``truck`` keep every centre inside the room: a
    start too far out for the whole path moves in, and a path longer than the room allows
    gets smaller steps.

    ``lookat`` separates the views' turn from the baseline. On an orbit (and ``random``) every
    view looks at the scene centre, so the relative rotation grows with ``b`` and the depth
    scale can be read from the rotations alone (R^2 0.88 of log scale on log angle,
    ``tools/scale_spread.py``); aiming each view at its own random point does not fix that
    (aim points within the scene's middle still leave R^2 0.2-0.7: the convergence on the
    scene dominates). Here the first camera stands as in ``orbit`` and looks at the target;
    each other centre is the first one displaced by exactly ``b * d`` (``d``: the first
    camera's distance to its target) in a random direction, redrawn until it lies inside the
    room (horizontally within ``_INSIDE`` of the centre, at a height in ``_LOOKAT_HEIGHT``;
    else towards the target). Each view then turns from the first by an angle ``theta``
    drawn uniformly from ``_LOOKAT_TURN`` independently of ``b``, in the direction of its own
    aim point (the target plus ``N(0, _LOOKAT_AIM)`` per axis): of the directions at
    ``theta`` from the first view's axis it takes the one nearest to its aim point, so it
    looks at the point of that ray nearest its aim, and the scene's middle stays in view.
    The rotation angle is set by ``theta`` and the aim points, not by ``b`` (R^2 0.00 over
    1,000 samples), and the views overlap (0.72 of frame 0's pixels land inside view 1, orbit
    0.82), so the scale is still in cameras plus images. The normalisation factor is exactly
    ``b * d`` here (about twice an orbit's, whose views are ``b * d`` apart in turn), so the
    normalised depths are about twice as large. The whole cameras still carry a little of the
    scale: the optical axes lean towards aim points near the scene (a line in log angle and the
    log depth of the axes' nearest approach explains R^2 0.2 of the log scale, orbit 0.88).
    """
    b = draw_baseline(rng, baseline)
    radius = rng.uniform(3.0, 4.5)
    height = rng.uniform(-0.5, 1.5)
    azimuth = rng.uniform(0, 2 * np.pi)
    target = rng.normal(0, 0.3, 3)
    k = np.arange(num_views)
    if mode == "orbit":
        start = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
        # Chord between consecutive views = b * distance to the target.
        chord = min(b * np.linalg.norm(start - target) / radius, 2.0)
        angles = azimuth + k * 2 * np.arcsin(chord / 2) * rng.choice([-1, 1])
        return np.stack(
            [
                look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]), target)
                for a in angles
            ]
        )
    if mode == "pan":
        start = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
        base = target - start
        yaws = k * rng.uniform(0.08, 0.2) * rng.choice([-1, 1])
        cameras = []
        for yaw in yaws:
            c, s = np.cos(yaw), np.sin(yaw)
            turned = np.array([c * base[0] - s * base[1], s * base[0] + c * base[1], base[2]])
            cameras.append(look_at(start, start + turned))
        return np.stack(cameras)
    if mode in ("dolly", "truck"):
        # The path spans (S - 1) * b * d; dolly backs away from the target, truck slides
        # sideways (either way), so the farthest centre is about d * (1 + (S - 1) * b) out.
        span = (num_views - 1) * b
        radius = float(np.clip(_INSIDE / (1 + span), _MIN_START, radius))
        b = min(b, (_INSIDE / radius - 1) / max(num_views - 1, 1))
        start = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
        first = look_at(start, target)
        distance = np.linalg.norm(start - target)
        if mode == "dolly":
            axis = -first[2, :3]  # backwards along the optical axis
        else:
            axis = first[0, :3] * rng.choice([-1, 1])  # along the camera's x
        cameras = np.repeat(first[None], num_views, axis=0)
        for i in k:
            cameras[i, :3, 3] = -first[:3, :3] @ (start + i * b * distance * axis)
        return cameras
    if mode == "random":
        direction = rng.normal(size=3)
        direction[2] = abs(direction[2]) * 0.5
        start = direction / np.linalg.norm(direction) * rng.uniform(2.5, 4.5)
        distance = np.linalg.norm(start - target)
        view = (start - target) / distance
        # The other centres on the sphere of that distance around the target, each b * d from
        # the first (turned by 2 asin(b / 2) about a random axis), so they stay as far out as
        # the first one.
        angle = 2 * np.arcsin(min(b, 2.0) / 2)
        cameras = [look_at(start, target)]
        for _ in k[1:]:
            axis = np.cross(view, rng.normal(size=3))
            axis /= np.linalg.norm(axis)
            turned = view * np.cos(angle) + np.cross(axis, view) * np.sin(angle)
            # Each view looks near the target, off by an amount that grows with the spread.
            aim = target + rng.normal(0, 0.25 * b * distance, 3)
            cameras.append(look_at(target + distance * turned, aim))
        return np.stack(cameras)
    if mode == "lookat":
        start = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
        first = look_at(start, target)
        distance = np.linalg.norm(start - target)
        axis = first[2, :3]  # the first view's optical axis (OpenCV: camera z)
        cameras = [first]
        for _ in k[1:]:
            for _ in range(_LOOKAT_DIRECTIONS):
                direction = rng.normal(size=3)
                center = start + b * distance * direction / np.linalg.norm(direction)
                if (
                    np.abs(center[:2]).max() < _INSIDE
                    and _LOOKAT_HEIGHT[0] < center[2] < _LOOKAT_HEIGHT[1]
                ):
                    break
            else:  # towards the target: inside the room for b <= 1
                center = start + b * (target - start)
            aim = target + rng.normal(0, _LOOKAT_AIM, 3)
            theta = rng.uniform(*_LOOKAT_TURN)
            # The aim's direction, less its part along the first axis: where to turn.
            towards = aim - center
            towards -= (towards @ axis) * axis
            if np.linalg.norm(towards) < 1e-9:  # aim straight ahead: any way will do
                towards = np.cross(axis, rng.normal(size=3))
            towards /= np.linalg.norm(towards)
            forward = np.cos(theta) * axis + np.sin(theta) * towards
            cameras.append(look_at(center, center + forward))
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

    def is_free(self, points: np.ndarray, clearance: float = 0.25) -> np.ndarray:
        """``(N,)`` bool: ``points (N, 3)`` lie inside the room, outside every object, and at
        least ``clearance`` from any surface (a camera there sees the scene, not an inside)."""
        points = np.asarray(points, np.float32).reshape(-1, 3)
        far = self.raycaster.compute_distance(o3d.core.Tensor(points)).numpy() >= clearance
        # Ray parity: the closed room adds one crossing, every closed object around the point
        # two, so an odd count means free space. Any fixed direction will do.
        rays = np.concatenate([points, np.broadcast_to(_PARITY_RAY, points.shape)], axis=1)
        crossings = self.raycaster.count_intersections(o3d.core.Tensor(rays)).numpy()
        return far & (crossings % 2 == 1)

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
        trajectory: a mode of :data:`TRAJECTORIES` (``lookat``: the views' turn is drawn
            independently of the baseline, so the relative rotations alone do not tell the
            normalised depth scale, unlike ``orbit``; see :func:`trajectory_cameras`),
            ``mixed`` (one of :data:`MIXED_TRAJECTORIES` per scene, not ``lookat``) or a list
            of modes to mix.
        length: number of items, or ``None`` for an endless stream (``2**62`` distinct scenes).
        num_primitives: ``[low, high)`` objects per scene.
        fov_degrees: range of the horizontal field of view.
        raycast_threads: see :meth:`SyntheticScene.render`.
        baseline: ``(low, high)`` range of the relative camera baseline, drawn log-uniformly
            per sample (see :func:`trajectory_cameras`). The default spans an order of
            magnitude, so the normalised depth scale is in the cameras, not in any one image;
            a fixed baseline (``low == high``) makes it nearly a function of one image, a
            setting in which a camera-blind model loses nothing (the studies' negative control).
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
        baseline: tuple[float, float] = DEFAULT_BASELINE,
        centres: str = "others",
    ):
        modes = MIXED_TRAJECTORIES if trajectory == "mixed" else trajectory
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
        self.baseline = baseline_range(baseline)
        self.centres = centres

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
        for _ in range(_CAMERA_TRIES):  # deterministic: the redraws continue the item's stream
            extrinsics = trajectory_cameras(mode, num_views, rng, self.baseline)
            centers = -np.einsum("sji,sj->si", extrinsics[:, :3, :3], extrinsics[:, :3, 3])
            if scene.is_free(centers).all():
                break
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
            centres=self.centres,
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
