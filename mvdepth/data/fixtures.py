"""Tiny datasets in each dataset's exact on-disk format, rendered from procedural scenes.

For the tests, the data benchmark and for anyone who wants to see what a loader expects. The
writers convert mvdepth's cameras to each native convention with their own (inverse) formulas,
independent of :mod:`mvdepth.geometry.conventions`, so a loader test that recovers the truth
checks both directions. Each writer returns the ground truth of what it wrote.
"""

from __future__ import annotations

import csv
import gzip
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mvdepth.data.synthetic import SyntheticScene
from mvdepth.geometry.conventions import look_at


@dataclass
class FixtureScene:
    """What a writer stored: ``extrinsics (N, 4, 4)`` world-to-camera OpenCV, ``intrinsics
    (N, 3, 3)`` and ``depth (N, H, W)`` (0 = invalid) at the stored image resolution and
    orientation, in the dataset's units."""

    scene: str
    frames: list[str]
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    depth: np.ndarray


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def orbit_cameras(num: int, rng: np.random.Generator, step: float = 0.12) -> np.ndarray:
    """World-to-camera cameras orbiting the world z axis, looking near the origin."""
    radius, height = rng.uniform(3.0, 4.0), rng.uniform(0.0, 1.0)
    start = look_at(np.array([radius, 0.0, height]), np.array([0.0, 0.0, 0.3]))
    cameras = np.repeat(start[None], num, axis=0)
    for k in range(num):
        cameras[k, :3, :3] = start[:3, :3] @ _rotation_z(k * step)
    return cameras


def render(
    scene: SyntheticScene, extrinsics: np.ndarray, intrinsics: np.ndarray, size: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """uint8 RGB ``(H, W, 3)`` and float32 depth of one view."""
    image, depth = scene.render(extrinsics, intrinsics, size)
    return (image * 255).round().astype(np.uint8), depth


def _intrinsics(size: tuple[int, int], fov: float = 60.0, offset=(0.0, 0.0)) -> np.ndarray:
    height, width = size
    focal = 0.5 * width / np.tan(np.deg2rad(fov) / 2)
    return np.array(
        [
            [focal, 0, (width - 1) / 2 + offset[0]],
            [0, focal * 1.01, (height - 1) / 2 + offset[1]],
            [0, 0, 1],
        ]
    )


def _write_png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if array.ndim == 3 and array.shape[2] in (3, 4):
        order = [2, 1, 0, 3][: array.shape[2]]
        array = array[..., order]  # cv2 writes BGR(A)
    if not cv2.imwrite(str(path), array):
        raise OSError(f"could not write {path}")


# --- CO3D v2 -----------------------------------------------------------------------------------


def write_co3d(
    root: str | Path,
    category: str = "apple",
    sequences: dict[str, int] | None = None,
    size: tuple[int, int] = (48, 64),
    seed: int = 0,
) -> list[FixtureScene]:
    """CO3D v2 layout: JPEG images, float16-in-PNG depth, 1-bit depth masks, ``.jgz``
    annotations with PyTorch3D ``ndc_isotropic`` cameras, a ``fewview_train`` set list."""
    root = Path(root)
    sequences = sequences or {"110_13051_23361": 4}
    height, width = size
    flip = np.diag([-1.0, -1.0, 1.0])
    half = min(height, width) / 2
    annotations, truths, set_list = [], [], {"train": [], "val": [], "test": []}
    for s, (sequence, count) in enumerate(sorted(sequences.items())):
        rng = np.random.default_rng([seed, s])
        scene = SyntheticScene(rng)
        cameras = orbit_cameras(count, rng)
        intrinsics = _intrinsics(size, offset=(1.5, -1.0))
        folder = root / category / sequence
        depths, frames = [], []
        for k, extrinsics in enumerate(cameras):
            image, depth = render(scene, extrinsics, intrinsics, size)
            depth = depth.astype(np.float16).astype(np.float32)
            mask = np.ones(size, bool)
            mask[: height // 6, : width // 4] = False  # an unreliable corner
            stored = np.where(mask, depth, 0.0).astype(np.float16)
            stored[height // 2, 0] = np.inf  # MVS leaves the odd inf; the loader zeroes it
            stem = f"frame{k + 1:06d}"  # 1-based file names, 0-based frame_number
            frames.append(stem)
            (folder / "images").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(
                str(folder / "images" / f"{stem}.jpg"),
                image[..., ::-1],
                [cv2.IMWRITE_JPEG_QUALITY, 95],
            )
            _write_png(folder / "depths" / f"{stem}.jpg.geometric.png", stored.view(np.uint16))
            _write_png(folder / "depth_masks" / f"{stem}.png", (mask * 255).astype(np.uint8))
            _write_png(folder / "masks" / f"{stem}.png", np.full(size, 200, np.uint8))
            depths.append(np.where(mask, depth, 0.0))
            rotation, translation = extrinsics[:3, :3], extrinsics[:3, 3]
            fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
            annotations.append(
                {
                    "sequence_name": sequence,
                    "frame_number": k,
                    "frame_timestamp": k / 30,
                    "image": {
                        "path": f"{category}/{sequence}/images/{stem}.jpg",
                        "size": [height, width],
                    },
                    "depth": {
                        "path": f"{category}/{sequence}/depths/{stem}.jpg.geometric.png",
                        "scale_adjustment": 1.0,
                        "mask_path": f"{category}/{sequence}/depth_masks/{stem}.png",
                    },
                    "mask": {"path": f"{category}/{sequence}/masks/{stem}.png", "mass": 1.0},
                    "viewpoint": {
                        # Row-vector PyTorch3D camera: X_cam = X @ R + T, +x left, +y up.
                        "R": (flip @ rotation).T.tolist(),
                        "T": (flip @ translation).tolist(),
                        "focal_length": [fx / half, fy / half],
                        # PyTorch3D pixel centres sit at i + 0.5 in screen space.
                        "principal_point": [
                            (width / 2 - (cx + 0.5)) / half,
                            (height / 2 - (cy + 0.5)) / half,
                        ],
                        "intrinsics_format": "ndc_isotropic",
                    },
                    "meta": {"frame_type": "train_known"},
                }
            )
            set_list["train" if s % 2 == 0 else "test"].append(
                [sequence, k, annotations[-1]["image"]["path"]]
            )
        truths.append(
            FixtureScene(
                f"{category}/{sequence}",
                frames,
                cameras,
                np.repeat(intrinsics[None], count, 0),
                np.stack(depths),
            )
        )
    # Annotations are not sorted by frame in the real files either.
    annotations = annotations[::-1]
    with gzip.open(root / category / "frame_annotations.jgz", "wt") as f:
        json.dump(annotations, f)
    with gzip.open(root / category / "sequence_annotations.jgz", "wt") as f:
        json.dump(
            [
                {"sequence_name": q, "category": category, "viewpoint_quality_score": 0.9 - 0.5 * i}
                for i, q in enumerate(sorted(sequences))
            ],
            f,
        )
    (root / category / "set_lists").mkdir(exist_ok=True)
    (root / category / "set_lists" / "set_lists_fewview_train.json").write_text(
        json.dumps(set_list)
    )
    (root / "category_to_subset_name_list.json").write_text(
        json.dumps({category: ["fewview_train"]})
    )
    return truths


# --- ARKitScenes -------------------------------------------------------------------------------


def _axis_angle(rotation: np.ndarray) -> np.ndarray:
    angle = np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))
    if angle < 1e-9:
        return np.zeros(3)
    axis = np.array(
        [
            rotation[2, 1] - rotation[1, 2],
            rotation[0, 2] - rotation[2, 0],
            rotation[1, 0] - rotation[0, 1],
        ]
    )
    return axis / (2 * np.sin(angle)) * angle


def write_arkitscenes(
    root: str | Path,
    layout: str = "3dod",
    fold: str = "Training",
    video: str = "40753679",
    count: int = 4,
    portrait: bool = False,
    seed: int = 0,
    image_size: tuple[int, int] | None = None,
    depth_size: tuple[int, int] | None = None,
) -> FixtureScene:
    """ARKitScenes ``3dod`` or ``raw`` layout: PNG images, uint16 mm depth (at a lower
    resolution than the images for ``raw``), ``.pincam`` intrinsics (one off by 1 ms),
    ``.traj`` world-to-camera poses sampled between the image timestamps. ``portrait`` turns
    the device a quarter turn about its optical axis (the sky is at the image's left)."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    scene = SyntheticScene(rng)
    image_size = image_size or ((48, 64) if layout == "3dod" else (96, 128))
    depth_size = depth_size or (image_size if layout == "3dod" else (24, 32))
    base = root / fold / video
    folder = base / f"{video}_frames" if layout == "3dod" else base
    image_dir = "lowres_wide" if layout == "3dod" else "vga_wide"
    intrinsics = _intrinsics(image_size)
    depth_intrinsics = intrinsics.copy()
    scale = depth_size[1] / image_size[1]
    depth_intrinsics[:2, :2] *= scale
    depth_intrinsics[:2, 2] = (intrinsics[:2, 2] + 0.5) * scale - 0.5
    # Orbit about world z at a constant rate plus a linear drift of t (per 0.1 s image step):
    # slerp and lerp between the 20 Hz pose samples are then exact.
    step, drift = 0.1, np.array([0.05, -0.02, 0.03])
    start = orbit_cameras(1, rng)[0]
    if portrait:  # stored camera x = upright y, y = -upright x: the sky is at the image's left
        start[:3, :] = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]) @ start[:3, :]

    def pose(steps: float) -> np.ndarray:
        out = start.copy()
        out[:3, :3] = start[:3, :3] @ _rotation_z(step * steps)
        out[:3, 3] = start[:3, 3] + drift * steps
        return out

    t0 = 305.244
    lines, frames, cameras, depths = [], [], [], []
    for j in range(-1, 2 * count + 1):  # pose samples half-way between image timestamps
        steps = j / 2 + 0.25
        p = pose(steps)
        values = [t0 + 0.1 * steps, *_axis_angle(p[:3, :3]), *p[:3, 3]]
        lines.append(" ".join(f"{v:.9f}" for v in values))
    for k in range(count):
        ts = round(t0 + 0.1 * k, 3)
        stem = f"{video}_{ts:.3f}"
        frames.append(stem)
        extrinsics = pose(k)
        image, _ = render(scene, extrinsics, intrinsics, image_size)
        _, depth = render(scene, extrinsics, depth_intrinsics, depth_size)
        depth_mm = np.round(depth * 1000).astype(np.uint16)
        depth_mm[:3, :3] = 0  # missing returns
        _write_png(folder / image_dir / f"{stem}.png", image)
        _write_png(folder / "lowres_depth" / f"{stem}.png", depth_mm)
        _write_png(folder / "confidence" / f"{stem}.png", np.full(depth_size, 2, np.uint8))
        pincam_ts = ts + 0.001 if k == 1 else ts  # the real data is off by a millisecond at times
        pincam = folder / f"{image_dir}_intrinsics" / f"{video}_{pincam_ts:.3f}.pincam"
        pincam.parent.mkdir(parents=True, exist_ok=True)
        fx, fy, cx, cy = intrinsics[0, 0], intrinsics[1, 1], intrinsics[0, 2], intrinsics[1, 2]
        pincam.write_text(f"{image_size[1]} {image_size[0]} {fx} {fy} {cx} {cy}\n")
        cameras.append(extrinsics)
        stored = cv2.resize(
            depth_mm.astype(np.float32) / 1000,
            image_size[::-1],
            interpolation=cv2.INTER_NEAREST_EXACT,
        )
        depths.append(stored)
    (folder / "lowres_wide.traj").write_text("\n".join(lines) + "\n")
    with open(root / "metadata.csv", "a", newline="") as f:
        csv.writer(f).writerow([video, "NA", fold, "Left" if portrait else "Up"])
    return FixtureScene(
        video, frames, np.stack(cameras), np.repeat(intrinsics[None], count, 0), np.stack(depths)
    )


# --- WildRGB-D ---------------------------------------------------------------------------------


def write_wildrgbd(
    root: str | Path,
    category: str = "cup",
    scene_name: str = "scene_000",
    count: int = 4,
    size: tuple[int, int] = (48, 64),
    val: bool = False,
    seed: int = 0,
) -> FixtureScene:
    """WildRGB-D layout: PNG RGB, uint16 mm depth with holes, ``metadata`` JSON (column-major
    K), ``cam_poses.txt`` (id + row-major camera-to-world), the category's split lists."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    scene = SyntheticScene(rng)
    cameras = orbit_cameras(count, rng)
    intrinsics = _intrinsics(size, offset=(0.5, 1.0))
    folder = root / category / "scenes" / scene_name
    depths, rows = [], []
    for k, extrinsics in enumerate(cameras):
        image, depth = render(scene, extrinsics, intrinsics, size)
        depth_mm = np.round(depth * 1000).astype(np.uint16)
        depth_mm[rng.random(size) < 0.2] = 0  # LiDAR holes
        _write_png(folder / "rgb" / f"{k:05d}.png", image)
        _write_png(folder / "depth" / f"{k:05d}.png", depth_mm)
        _write_png(folder / "masks" / f"{k:05d}.png", np.full(size, 255, np.uint8))
        rotation, translation = extrinsics[:3, :3], extrinsics[:3, 3]
        camera_to_world = np.eye(4)
        camera_to_world[:3, :3], camera_to_world[:3, 3] = rotation.T, -rotation.T @ translation
        rows.append(" ".join([str(k), *(f"{v:.10f}" for v in camera_to_world.ravel())]))
        depths.append(depth_mm.astype(np.float32) / 1000)
    (folder / "metadata").write_text(
        json.dumps({"w": size[1], "h": size[0], "K": intrinsics.T.ravel().tolist(), "fps": 30})
    )
    (folder / "cam_poses.txt").write_text("\n".join(rows) + "\n")
    for name in ("nvs_list.json", "camera_eval_list.json"):
        path = root / category / name
        lists = json.loads(path.read_text()) if path.exists() else {"train": [], "val": []}
        lists["val" if val else "train"].append(f"scenes/{scene_name}")
        path.write_text(json.dumps(lists))
    return FixtureScene(
        f"{category}/{scene_name}",
        [f"{k:05d}" for k in range(count)],
        cameras,
        np.repeat(intrinsics[None], count, 0),
        np.stack(depths),
    )


# --- MegaSynth ---------------------------------------------------------------------------------


def write_megasynth(
    root: str | Path,
    scene_id: str = "0a1b2c3d-0000-4000-8000-000000000000",
    prefix: str = "split_0",
    count: int = 4,
    size: tuple[int, int] = (64, 64),
    seed: int = 0,
) -> FixtureScene:
    """MegaSynth layout: ``opencv_cameras.json``, RGBA renders composited on white, 3-channel
    float32 EXR z-depth with the ``1e10`` no-hit sentinel (a "window" region)."""
    import OpenEXR

    root = Path(root)
    rng = np.random.default_rng(seed)
    scene = SyntheticScene(rng)
    cameras = orbit_cameras(count, rng, step=0.2)
    folder = root / prefix / scene_id / "hanwen"
    (folder / "renderings").mkdir(parents=True, exist_ok=True)
    frames, entries, depths = [], [], []
    height, width = size
    for k, extrinsics in enumerate(cameras):
        focal = rng.uniform(0.7, 1.2) * width
        # Blender's optical axis is the image centre, (W - 1) / 2 with integer pixel centres;
        # the renderer's JSON writes W / 2 (pixel-edge coordinates).
        intrinsics = np.array(
            [[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]]
        )
        image, depth = render(scene, extrinsics, intrinsics, size)
        window = np.zeros(size, bool)
        window[: height // 5, width // 3 : 2 * width // 3] = True  # sky through a window
        depth = np.where(window, 1e10, depth).astype(np.float32)
        rgba = np.concatenate(
            [np.where(window[..., None], 255, image), np.full((*size, 1), 255, np.uint8)], -1
        )
        rgba[-1, -1, 3] = 128  # an anti-aliased edge pixel
        stem = f"{k:08d}"
        frames.append(stem)
        _write_png(folder / "renderings" / f"{stem}_rgba.png", rgba.astype(np.uint8))
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
        with OpenEXR.File(header, {"R": depth, "G": depth, "B": depth}) as exr:
            exr.write(str(folder / "renderings" / f"{stem}_depth.exr"))
        entries.append(
            {
                "w": width, "h": height, "fx": focal, "fy": focal,
                "cx": width / 2, "cy": height / 2, "w2c": extrinsics.tolist(),
                "file_path": f"renderings/{stem}_rgba.png",
                "blender_camera_location": (-extrinsics[:3, :3].T @ extrinsics[:3, 3]).tolist(),
            }
        )  # fmt: skip
        depths.append(np.where(window, 0.0, depth))
    (folder / "opencv_cameras.json").write_text(json.dumps({"frames": entries}))
    intrinsics = np.array(
        [[[e["fx"], 0, e["cx"] - 0.5], [0, e["fy"], e["cy"] - 0.5], [0, 0, 1]] for e in entries]
    )
    return FixtureScene(scene_id, frames, cameras, intrinsics, np.stack(depths))
