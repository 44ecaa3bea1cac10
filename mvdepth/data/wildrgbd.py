"""WildRGB-D, read as distributed.

Layout: ``<root>/<category>/scenes/<scene>/`` with ``rgb/00000.png``, ``depth/00000.png``
(uint16 millimetres, 0 = missing: the LiDAR depth has many holes), ``metadata`` (JSON without
extension; ``K`` flattened column-major, Record3D's convention) and ``cam_poses.txt`` (per line a
frame id and a row-major 4x4 camera-to-world, OpenCV axes). Units are metres.

Splits: the category's ``nvs_list.json`` / ``camera_eval_list.json`` ``val`` entries form
``val``; every other scene is ``train``. The paper trains on WildRGB-D only and does not say
whether those lists' scenes were left out: ``train_on_val_lists=True`` trains on every scene.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mvdepth.data.base import Frame, MultiViewDataset
from mvdepth.data.index import BadSample, SceneEntry, naming
from mvdepth.data.readers import read_json, read_mask, read_png16, read_rgb_of_size
from mvdepth.geometry.conventions import from_column_major_intrinsics, invert_rigid

VAL_LISTS = ("nvs_list.json", "camera_eval_list.json")
"""A category's lists whose ``val`` scenes form the ``val`` split."""


class WildRGBDDataset(MultiViewDataset):
    """WildRGB-D (see the module docstring).

    Args:
        min_frames: shorter scenes are left out.
        max_depth: depths beyond this (metres) are invalid (the official point-cloud script
            truncates at 5 m).
        object_only: keep depth only inside ``masks/`` (the object).
        train_on_val_lists: ``train`` includes the scenes of the validation lists too (all
            scenes; the paper validates on CO3D, MegaSynth and ARKitScenes, not WildRGB-D).
        **common: see :class:`MultiViewDataset`.
    """

    name = "wildrgbd"
    no_test_fold = "its lists define train and val scenes only"

    def __init__(
        self,
        root,
        split="train",
        *,
        min_frames: int = 24,
        max_depth: float | None = None,
        object_only: bool = False,
        train_on_val_lists: bool = False,
        **common: Any,
    ):
        if split == "test":
            raise ValueError("WildRGB-D has train and val splits, not test")
        self.min_frames = min_frames
        self.max_depth = max_depth
        self.object_only = object_only
        self.train_on_val_lists = train_on_val_lists
        super().__init__(root, split, **common)

    def index_options(self) -> dict:
        return {"min_frames": self.min_frames}

    def scene_keys(self) -> list[str]:
        # Folder names vary (the README writes scenes_<id>, the data scene_<id>): glob them.
        return sorted(
            f"{p.parent.parent.name}/{p.name}" for p in self.root.glob("*/scenes/*") if p.is_dir()
        )

    def index_sources(self, key: str) -> list[Path]:
        category, scene = key.split("/")
        folder = self.root / category / "scenes" / scene
        return [
            folder / "metadata",
            folder / "cam_poses.txt",
            folder / "rgb",
            *(self.root / category / name for name in VAL_LISTS),
        ]

    def index_scene(self, key: str) -> SceneEntry:
        category, scene = key.split("/")
        folder = self.root / category / "scenes" / scene
        metadata = read_json(folder / "metadata")
        try:
            intrinsics = from_column_major_intrinsics(metadata["K"])
            size = [int(metadata["h"]), int(metadata["w"])]
        except (KeyError, ValueError, TypeError) as error:
            raise BadSample(f"{folder / 'metadata'}: no usable K, w, h: {error}") from error
        try:
            rows = np.loadtxt(folder / "cam_poses.txt", ndmin=2)
        except (OSError, ValueError) as error:
            raise BadSample(f"unreadable {folder / 'cam_poses.txt'}: {error}") from error
        if rows.shape[1] != 17:
            raise BadSample(f"{folder / 'cam_poses.txt'}: expected 17 numbers per line")
        ids = rows[:, 0].astype(int)
        camera_to_world = rows[:, 1:].reshape(-1, 4, 4)
        present = [k for k, i in enumerate(ids) if (folder / "rgb" / f"{i:05d}.png").exists()]
        if len(present) < self.min_frames:
            raise BadSample(f"{folder}: {len(present)} frames, fewer than {self.min_frames}")
        val = set()
        for name in VAL_LISTS:
            path = self.root / category / name
            if path.exists():
                with naming(path):  # e.g. a list where {"train": [...], "val": [...]} belongs
                    val |= {Path(s).name for s in read_json(path).get("val", [])}
        return SceneEntry(
            f"{category}/{scene}",
            [f"{ids[k]:05d}" for k in present],
            invert_rigid(camera_to_world[present]),
            np.repeat(intrinsics[None], len(present), axis=0),
            {"size": size, "val": scene in val},
        )

    def in_split(self, entry: SceneEntry) -> bool:
        if self.split == "train" and self.train_on_val_lists:
            return True
        return entry.info["val"] == (self.split == "val")

    native_splits = True  # the official folds / validation list

    def read_frame(self, entry: SceneEntry, i: int) -> Frame:
        folder = self.root / entry.scene.split("/")[0] / "scenes" / entry.scene.split("/")[1]
        stem = entry.frames[i]
        image = read_rgb_of_size(folder / "rgb" / f"{stem}.png", entry.info["size"])
        depth = read_png16(folder / "depth" / f"{stem}.png").astype(np.float32) / 1000.0
        if self.max_depth is not None:
            depth[depth > self.max_depth] = 0.0
        if self.object_only:
            mask = read_mask(folder / "masks" / f"{stem}.png")
            if mask.shape != depth.shape:
                raise BadSample(f"{folder / 'masks' / stem}.png has another size than its depth")
            depth = np.where(mask, depth, 0.0).astype(np.float32)
        return Frame(image, depth, entry.intrinsics[i], entry.extrinsics[i])
