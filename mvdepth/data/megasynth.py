"""MegaSynth, read as published (the unzipped ``split_N`` archives).

Layout: scene folders ``<uuid>/<proj>/`` (``proj`` is ``hanwen`` in the published data,
``megasynth`` in the public renderer), found anywhere under the root (``split_0/<uuid>/...`` and
``data/split_N/<uuid>/...`` both occur), each with ``opencv_cameras.json`` (per frame ``w2c``
world-to-camera OpenCV, ``fx fy cx cy``, ``file_path``), ``renderings/XXXXXXXX_rgba.png`` (RGB
composited on white, alpha kept) and ``renderings/XXXXXXXX_depth.exr`` (planar z-depth in 3
identical float32 channels; ``1e10`` where a ray hits nothing). Units are the renderer's
scene-normalised ones (the scene fits ``[-1, 1]``), not metres.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from mvdepth.data.base import Frame, MultiViewDataset
from mvdepth.data.index import BadSample, SceneEntry
from mvdepth.data.readers import read_exr_channel, read_json, read_rgb_of_size
from mvdepth.geometry.conventions import pinhole

logger = logging.getLogger(__name__)

SKY_DEPTH = 1e6
"""Depths at or above this are the renderer's no-hit sentinel (1e10), not surfaces."""


def decode_depth(path: str | Path) -> np.ndarray:
    """EXR z-depth -> ``(H, W)`` float32, 0 where nothing was hit or the value is not finite."""
    depth = read_exr_channel(path)
    invalid = ~np.isfinite(depth) | (depth <= 0) | (depth >= SKY_DEPTH)
    return np.where(invalid, 0.0, depth).astype(np.float32)


class MegaSynthDataset(MultiViewDataset):
    """MegaSynth (see the module docstring).

    Args:
        opaque_only: depth only where alpha is 255 (drops anti-aliased edges).
        principal_point_offset: added to the JSON's ``cx, cy`` (default -0.5: the renderer
            stores the image centre in pixel-edge coordinates; 0 takes the file as is).
        **common: see :class:`MultiViewDataset`; without a split file ``train`` is every
            scene except the project's held-out ``val`` split (the paper's 2,000 scenes).
    """

    name = "megasynth"
    index_chunk_size = 256

    def index_options(self) -> dict:
        return {"principal_point_offset": self.principal_point_offset}

    def __init__(
        self,
        root,
        split="train",
        *,
        opaque_only: bool = False,
        principal_point_offset: float = -0.5,
        **common: Any,
    ):
        self.opaque_only = opaque_only
        self.principal_point_offset = principal_point_offset
        super().__init__(root, split, **common)

    def scene_keys(self) -> list[str]:
        """Every scene folder once: ``opencv_cameras.json`` 1-4 levels under the root (the
        archives differ), each real folder under one key however many paths reach it through
        symlinks (a link back up the tree would otherwise index its scenes twice)."""
        root = os.path.realpath(self.root)
        found: dict[str, str] = {}  # real folder -> its key
        hits = 0
        for depth in range(1, 5):
            for path in sorted(self.root.glob("/".join(["*"] * depth) + "/opencv_cameras.json")):
                hits += 1
                key = str(path.parent.relative_to(self.root))
                real = os.path.realpath(path.parent)
                # The path without links wins; else the first (shallowest) one found.
                if real not in found or real == os.path.join(root, key):
                    found[real] = key
        if hits > len(found):
            logger.warning(
                "%s: %d scene folders under %s are reached again through symlinks; each is "
                "indexed once",
                self.name, hits - len(found), self.root,
            )  # fmt: skip
        return sorted(found.values())

    def index_sources(self, key: str) -> list[Path]:
        return [self.root / key / "opencv_cameras.json"]

    def index_scene(self, key: str) -> SceneEntry:
        folder = self.root / key
        content = read_json(folder / "opencv_cameras.json")
        try:
            frames = content["frames"]
            extrinsics = np.array([f["w2c"] for f in frames], dtype=np.float64)
            fx, fy, cx, cy = (np.array([f[k] for f in frames]) for k in ("fx", "fy", "cx", "cy"))
            # The renderer writes the image centre as (W/2, H/2), a pixel-edge coordinate;
            # with pixel centres at integers Blender's optical axis is at (W-1)/2.
            intrinsics = pinhole(
                fx, fy, cx + self.principal_point_offset, cy + self.principal_point_offset
            )
            names = [Path(f["file_path"]).name for f in frames]
            sizes = {(int(f["h"]), int(f["w"])) for f in frames}
        except (KeyError, TypeError, ValueError) as error:
            raise BadSample(f"{folder / 'opencv_cameras.json'}: {error!r}") from error
        if extrinsics.shape[1:] != (4, 4) or not names:
            raise BadSample(f"{folder / 'opencv_cameras.json'}: w2c must be 4x4 per frame")
        if not all(n.endswith("_rgba.png") for n in names):
            raise BadSample(f"{folder}: file_path entries are not *_rgba.png renders")
        # The scene id is the uuid folder (its parent when the project folder is the leaf).
        parts = Path(key).parts
        scene = parts[-2] if len(parts) >= 2 else parts[-1]
        return SceneEntry(
            scene,
            [n.removesuffix("_rgba.png") for n in names],
            extrinsics,
            intrinsics,
            {"folder": key, "size": list(sizes.pop()) if len(sizes) == 1 else None},
        )

    def read_frame(self, entry: SceneEntry, i: int) -> Frame:
        renderings = self.root / entry.info["folder"] / "renderings"
        stem = entry.frames[i]
        depth = decode_depth(renderings / f"{stem}_depth.exr")
        image = read_rgb_of_size(renderings / f"{stem}_rgba.png", entry.info["size"])
        if self.opaque_only:
            import cv2

            rgba = cv2.imread(str(renderings / f"{stem}_rgba.png"), cv2.IMREAD_UNCHANGED)
            if rgba is None or rgba.ndim != 3 or rgba.shape[2] != 4:
                raise BadSample(f"{renderings / stem}_rgba.png has no alpha channel")
            if rgba.shape[:2] != depth.shape:
                raise BadSample(f"{renderings / stem}_depth.exr has another size than its image")
            depth = np.where(rgba[..., 3] == 255, depth, 0.0).astype(np.float32)
        return Frame(image, depth, entry.intrinsics[i], entry.extrinsics[i])
