"""ARKitScenes, read as distributed: the ``3dod`` layout (the paper's 4,498 training scenes) or
the ``raw`` one.

- ``3dod``: ``<root>/<Training|Validation>/<video_id>/<video_id>_frames/`` with
  ``lowres_wide/``, ``lowres_depth/``, ``lowres_wide_intrinsics/`` and ``lowres_wide.traj``.
- ``raw``: ``<root>/<Training|Validation>/<video_id>/`` with ``<image_asset>/`` (default
  ``vga_wide``, 640x480), ``<image_asset>_intrinsics/``, ``lowres_depth/`` and
  ``lowres_wide.traj``.

Files are named ``<video_id>_<timestamp>.png``. Depth is uint16 millimetres (0 = invalid) at
256x192 and is brought to the image resolution with nearest-neighbour; poses (world-to-camera,
axis-angle) are interpolated to the image timestamps; intrinsics files are matched within
1 ms. Captures are stored in sensor orientation: with ``upright`` every frame is turned by
the quarter turns that put the sky up (from the poses, see
:func:`mvdepth.geometry.conventions.sky_quarter_turns`), cameras turned exactly with it.
Units are metres.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mvdepth.data.base import Frame, MultiViewDataset
from mvdepth.data.index import BadSample, SceneEntry, naming
from mvdepth.data.readers import read_png16, read_rgb_of_size
from mvdepth.errors import ConfigError
from mvdepth.geometry.conventions import (
    from_arkit_traj,
    interpolate_poses,
    pinhole,
    rotate_camera_quarter,
    sky_quarter_turns,
)

FOLDS = {"train": "Training", "val": "Validation"}
_ROTATIONS = {1: cv2.ROTATE_90_CLOCKWISE, 2: cv2.ROTATE_180, 3: cv2.ROTATE_90_COUNTERCLOCKWISE}


def parse_timestamp(path: Path) -> float:
    """``41069021_305.244.png`` -> 305.244 (:class:`BadSample` naming a file of another name)."""
    try:
        return float(path.stem.rsplit("_", 1)[1])
    except (IndexError, ValueError):
        raise BadSample(f"{path}: not a <video>_<timestamp> file name") from None


def read_pincam(path: Path) -> tuple[tuple[int, int], np.ndarray]:
    """``.pincam``: ``width height fx fy cx cy`` -> ``((H, W), K (3, 3))``."""
    try:
        width, height, fx, fy, cx, cy = (float(v) for v in path.read_text().split())
    except (OSError, ValueError) as error:
        raise BadSample(f"unreadable intrinsics {path}: {error}") from error
    return (int(height), int(width)), pinhole(fx, fy, cx, cy)


def rotate_frame(frame: Frame, turns: int) -> Frame:
    """Turn image, depth and cameras clockwise by ``turns`` quarter turns."""
    if turns % 4 == 0:
        return frame
    extrinsics, intrinsics = rotate_camera_quarter(
        frame.extrinsics, frame.intrinsics, frame.depth.shape, turns
    )
    code = _ROTATIONS[turns % 4]
    return Frame(
        np.ascontiguousarray(cv2.rotate(frame.image, code)),
        np.ascontiguousarray(cv2.rotate(frame.depth, code)),
        intrinsics,
        extrinsics,
    )


class ARKitScenesDataset(MultiViewDataset):
    """ARKitScenes (see the module docstring).

    Args:
        layout: ``3dod``, ``raw`` or ``auto`` (detected from the first capture).
        image_asset: the raw layout's RGB asset (``vga_wide``, ``lowres_wide`` or ``wide``).
        upright: turn portrait captures upright.
        max_pose_gap: image timestamps farther than this (s) from the nearest pose on either
            side are dropped.
        stride: keep every ``stride``-th image (60 FPS lowres streams are very redundant).
        **common: see :class:`MultiViewDataset`; the split is the official fold (``train`` ->
            ``Training``, ``val`` -> ``Validation``; there is no test fold).
    """

    name = "arkitscenes"
    no_test_fold = "its official folds are Training and Validation only"

    def __init__(
        self,
        root,
        split="train",
        *,
        layout: str = "auto",
        image_asset: str = "vga_wide",
        upright: bool = True,
        max_pose_gap: float = 0.1,
        stride: int = 1,
        **common: Any,
    ):
        if split not in (*FOLDS, "all"):
            raise ConfigError(
                f"ARKitScenes has folds train (Training) and val (Validation), not {split!r}"
            )
        if layout not in ("auto", "3dod", "raw"):
            raise ConfigError(f"layout must be auto, 3dod or raw, got {layout!r}")
        if stride < 1:
            raise ConfigError(f"stride must be >= 1, got {stride}")
        self.layout = layout if layout != "auto" else self._detect_layout(Path(root))
        self.image_asset = "lowres_wide" if self.layout == "3dod" else image_asset
        self.upright = upright
        self.max_pose_gap = max_pose_gap
        self.stride = stride
        super().__init__(root, split, **common)

    @staticmethod
    def _detect_layout(root: Path) -> str:
        for fold in FOLDS.values():
            folder = root / fold
            if not folder.is_dir():
                continue
            for capture in sorted(folder.iterdir()):
                if (capture / f"{capture.name}_frames").is_dir():
                    return "3dod"
                if (capture / "lowres_depth").is_dir():
                    return "raw"
        return "3dod"

    def index_options(self) -> dict:
        return {
            "layout": self.layout,
            "image_asset": self.image_asset,
            "max_pose_gap": self.max_pose_gap,
            "stride": self.stride,
        }

    def scene_keys(self) -> list[str]:
        keys = []
        for fold in FOLDS.values():
            folder = self.root / fold
            if folder.is_dir():
                keys += [f"{fold}/{p.name}" for p in sorted(folder.iterdir()) if p.is_dir()]
        return keys

    def capture_dir(self, fold: str, video: str) -> Path:
        folder = self.root / fold / video
        return folder / f"{video}_frames" if self.layout == "3dod" else folder

    def index_sources(self, key: str) -> list[Path]:
        fold, video = key.split("/")
        folder = self.capture_dir(fold, video)
        # Per-frame files are keyed by their folders' listings (stat-ing each of thousands of
        # .pincam files per capture at every start would be slow).
        return [
            folder / "lowres_wide.traj",
            folder / self.image_asset,
            folder / "lowres_depth",
            folder / f"{self.image_asset}_intrinsics",
        ]

    def index_scene(self, key: str) -> SceneEntry:
        fold, video = key.split("/")
        folder = self.capture_dir(fold, video)
        traj = folder / "lowres_wide.traj"
        if not traj.exists():
            raise BadSample(f"{traj} not found")
        with naming(traj):
            times, poses = from_arkit_traj(traj.read_text().splitlines())
        images = sorted((folder / self.image_asset).glob(f"{video}_*.png"), key=parse_timestamp)
        if not images:
            raise BadSample(f"no images in {folder / self.image_asset}")
        depth_times = {
            round(parse_timestamp(p), 3): p.name for p in (folder / "lowres_depth").glob("*.png")
        }
        intrinsics_dir = folder / f"{self.image_asset}_intrinsics"
        intrinsics_files = {
            round(parse_timestamp(p), 3): p for p in intrinsics_dir.glob("*.pincam")
        }
        stamps, frames, depth_names, intrinsics, sizes = [], [], [], [], set()
        for image in images[:: self.stride]:
            ts = round(parse_timestamp(image), 3)
            depth_name = _near(depth_times, ts, 0.001 if self.layout == "3dod" else 1 / 120)
            pincam = _near(intrinsics_files, ts, 0.0011)
            if depth_name is None or pincam is None:
                continue  # "no guarantee that all assets exist per timestamp"
            size, matrix = read_pincam(pincam)
            stamps.append(ts)
            frames.append(image.stem)
            depth_names.append(depth_name)
            intrinsics.append(matrix)
            sizes.add(size)
        if not frames:
            raise BadSample(f"{folder}: no image has both a depth map and intrinsics")
        extrinsics, ok = interpolate_poses(times, poses, np.array(stamps), self.max_pose_gap)
        if not ok.any():
            raise BadSample(f"{traj}: no pose brackets the image timestamps")
        keep = np.flatnonzero(ok)
        if len(sizes) != 1:
            raise BadSample(f"{folder}: images of several sizes {sorted(sizes)}")
        return SceneEntry(
            video,
            [frames[k] for k in keep],
            extrinsics[keep],
            np.stack(intrinsics)[keep],
            {
                "fold": fold,
                # Only where a depth map's timestamp differs from its image's (rare): the
                # index stays small for captures with thousands of frames.
                "depth_files": {
                    str(n): depth_names[k]
                    for n, k in enumerate(keep)
                    if depth_names[k] != f"{frames[k]}.png"
                },
                "size": list(sizes.pop()),
                "turns": sky_quarter_turns(extrinsics[keep]) if self.upright else 0,
            },
        )

    def in_split(self, entry: SceneEntry) -> bool:
        return self.split == "all" or entry.info["fold"] == FOLDS[self.split]

    native_splits = True  # the official folds / validation list

    def read_frame(self, entry: SceneEntry, i: int) -> Frame:
        folder = self.capture_dir(entry.info["fold"], entry.scene)
        image = read_rgb_of_size(
            folder / self.image_asset / f"{entry.frames[i]}.png", entry.info["size"]
        )
        depth_name = entry.info["depth_files"].get(str(i), f"{entry.frames[i]}.png")
        depth_path = folder / "lowres_depth" / depth_name
        depth = read_png16(depth_path).astype(np.float32) / 1000.0
        height, width = image.shape[:2]
        if depth.shape != (height, width):
            if abs(depth.shape[1] / depth.shape[0] - width / height) > 0.01:
                raise BadSample(
                    f"{depth_path} is {depth.shape[0]}x{depth.shape[1]}, its image {height}x{width}"
                )
            depth = cv2.resize(depth, (width, height), interpolation=cv2.INTER_NEAREST_EXACT)
        frame = Frame(image, depth, entry.intrinsics[i], entry.extrinsics[i])
        return rotate_frame(frame, entry.info["turns"])


def _near(table: dict[float, object], ts: float, tolerance: float):
    """Entry of ``table`` whose timestamp is within ``tolerance`` of ``ts`` (exact first)."""
    if ts in table:
        return table[ts]
    steps = int(round(tolerance / 0.001))
    for k in range(1, steps + 1):
        for candidate in (round(ts - 0.001 * k, 3), round(ts + 0.001 * k, 3)):
            if candidate in table:
                return table[candidate]
    return None
