"""CO3D v2, read as distributed (no conversion step).

Layout: ``<root>/<category>/frame_annotations.jgz`` (gzip JSON list of frame annotations with
PyTorch3D cameras in NDC), ``<category>/set_lists/set_lists_<subset>.json`` and per sequence
``images/frameXXXXXX.jpg``, ``depths/frameXXXXXX.jpg.geometric.png`` (float16 bits in a 16-bit
PNG), ``depth_masks/frameXXXXXX.png`` (1-bit).

As VGGT's loader: the 41 "seen" categories by default, sequences of at least 24 frames, depth
zeroed outside the depth mask and above its 98th percentile. Depth is in the sequence's SfM
units (not metric), like the camera translations.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from mvdepth.data.base import Frame, MultiViewDataset
from mvdepth.data.index import BadSample, SceneEntry, SkippedScene, naming
from mvdepth.data.readers import read_json, read_mask, read_png16, read_rgb_of_size
from mvdepth.geometry.conventions import from_pytorch3d

SEEN_CATEGORIES = (
    "apple", "backpack", "banana", "baseballbat", "baseballglove", "bench", "bicycle", "bottle",
    "bowl", "broccoli", "cake", "car", "carrot", "cellphone", "chair", "cup", "donut", "hairdryer",
    "handbag", "hydrant", "keyboard", "laptop", "microwave", "motorcycle", "mouse", "orange",
    "parkingmeter", "pizza", "plant", "stopsign", "teddybear", "toaster", "toilet", "toybus",
    "toyplane", "toytrain", "toytruck", "tv", "umbrella", "vase", "wineglass",
)  # fmt: skip
"""VGGT's training categories (``training/data/datasets/co3d.py``)."""


def decode_depth(path: str | Path, scale_adjustment: float = 1.0) -> np.ndarray:
    """CO3D depth PNG -> ``(H, W)`` float32: the 16 bits are a float16; non-finite -> 0."""
    depth = read_png16(path).view(np.float16).astype(np.float32) * scale_adjustment
    depth[~np.isfinite(depth)] = 0.0
    return np.maximum(depth, 0.0)


def clip_top_percentile(depth: np.ndarray, percentile: float) -> np.ndarray:
    """Zero depths above the ``percentile`` of the whole map (holes included, as VGGT does)."""
    threshold = np.percentile(depth, percentile)
    if threshold > 0:
        depth = np.where(depth > threshold, 0.0, depth).astype(np.float32)
    return depth


UNNAMED_FRAMES = "<frames without sequence_name>"
"""The skipped-scene name under which a category's frame annotations that name no sequence (and
whose image path names none either) are counted in the index."""


def _sequence_name(annotation: dict) -> str | None:
    """An annotation's ``sequence_name`` when it is a non-empty string (else ``None``)."""
    name = annotation.get("sequence_name")
    return name if isinstance(name, str) and name else None


def _group_by_sequence(
    category: str, frames: list
) -> tuple[dict[str, list[dict]], dict[str, str], list[int]]:
    """A category's frame annotations by sequence; the sequences that lose a frame, with the
    reason; and the positions of the frames that name no sequence at all.

    A frame without a ``sequence_name`` is dropped alone (before, one dropped the whole
    category). When its image path (``<category>/<sequence>/images/...``) names its sequence,
    that sequence lacks a frame and is left out, as a sequence with any malformed frame is."""
    groups: dict[str, list[dict]] = {}
    bad: dict[str, str] = {}
    unnamed: list[int] = []
    for i, frame in enumerate(frames):
        name = _sequence_name(frame) if isinstance(frame, dict) else None
        if name is not None:
            groups.setdefault(name, []).append(frame)
            continue
        image = frame.get("image") if isinstance(frame, dict) else None
        path = image.get("path") if isinstance(image, dict) else None
        parts = Path(path).parts if isinstance(path, str) else ()
        if len(parts) >= 3 and parts[0] == category:
            bad.setdefault(parts[1], f"frame annotation #{i} has no sequence_name")
        else:
            unnamed.append(i)
    return groups, bad, unnamed


class CO3DDataset(MultiViewDataset):
    """CO3D v2 (see the module docstring).

    Args:
        categories: categories to read (default :data:`SEEN_CATEGORIES`; ``"all"`` = every
            category folder under the root).
        min_frames: shorter sequences are left out (VGGT: 24).
        set_list: a subset name such as ``fewview_train``: keep the sequences that its
            ``set_lists_<subset>.json`` lists under the split (``train``/``val``/``test``).
            Default: all sequences, split by the project's split files (the paper's protocol).
        min_quality: keep sequences whose ``viewpoint_quality_score`` exceeds this (DUSt3R: 0.5).
        depth_percentile: top-depth clip (VGGT: 98; ``None`` = off).
        use_depth_masks: zero depth outside ``depth_masks`` (VGGT: on).
        **common: see :class:`MultiViewDataset`.
    """

    name = "co3d"
    index_chunk_size = 1  # one key = one category's annotation file

    def __init__(
        self,
        root,
        split="train",
        *,
        categories: str | Sequence[str] = SEEN_CATEGORIES,
        min_frames: int = 24,
        set_list: str | None = None,
        min_quality: float | None = None,
        depth_percentile: float | None = 98.0,
        use_depth_masks: bool = True,
        **common: Any,
    ):
        root_path = Path(root) if root is not None else None
        if categories == "all" and root_path is not None and root_path.is_dir():
            categories = sorted(
                p.name for p in root_path.iterdir() if (p / "frame_annotations.jgz").exists()
            )
        self.categories = tuple(categories)
        self.min_frames = min_frames
        self.set_list = set_list
        self.min_quality = min_quality
        self.depth_percentile = depth_percentile
        self.use_depth_masks = use_depth_masks
        super().__init__(root, split, **common)

    def index_options(self) -> dict:
        return {
            # 2: a frame without sequence_name no longer drops its whole category; a new cache
            # key, so that indices built before re-read the categories they dropped.
            "revision": 2,
            "categories": list(self.categories),
            "min_frames": self.min_frames,
            "set_list": self.set_list,
            "min_quality": self.min_quality,
        }

    def scene_keys(self) -> list[str]:
        return sorted(self.categories)

    def index_sources(self, category: str) -> list[Path]:
        folder = self.root / category
        return [
            folder / "frame_annotations.jgz",
            *([folder / "set_lists" / f"set_lists_{self.set_list}.json"] if self.set_list else []),
            *([folder / "sequence_annotations.jgz"] if self.min_quality is not None else []),
        ]

    def index_scene(self, category: str) -> list[SceneEntry | SkippedScene]:
        folder = self.root / category
        annotations = folder / "frame_annotations.jgz"
        if not annotations.exists():
            raise BadSample(f"{annotations} not found")
        with naming(annotations):
            frames = read_json(annotations)
            if not isinstance(frames, list):
                raise BadSample(f"{annotations}: not a list of frame annotations")
        by_sequence, bad, unnamed = _group_by_sequence(category, frames)
        lists: dict[str, set[str]] = {}
        if self.set_list is not None:
            path = folder / "set_lists" / f"set_lists_{self.set_list}.json"
            with naming(path):
                for split, rows in read_json(path).items():
                    lists[split] = {row[0] for row in rows}
        quality = {}
        if self.min_quality is not None:
            path = folder / "sequence_annotations.jgz"
            with naming(path):
                for seq in read_json(path):
                    # An entry that names no sequence scores none (not the whole category).
                    if isinstance(seq, dict) and _sequence_name(seq) is not None:
                        score = float(seq.get("viewpoint_quality_score") or 0)
                        quality[seq["sequence_name"]] = score
        entries: list[SceneEntry | SkippedScene] = []
        if unnamed:
            # A frame without a sequence_name is left out on its own; its sequence, when its
            # image path names it, goes with it (as for any malformed frame) below.
            numbers = ", ".join(f"#{i}" for i in unnamed[:5]) + (
                ", ..." if len(unnamed) > 5 else ""
            )
            entries.append(
                SkippedScene(
                    f"{category}/{UNNAMED_FRAMES}",
                    f"{annotations}: {len(unnamed)} frame annotations without a sequence_name "
                    f"left out ({numbers} in the file)",
                )
            )
        for sequence, reason in sorted(bad.items()):
            entries.append(SkippedScene(f"{category}/{sequence}", f"{annotations}: {reason}"))
        for sequence, frames in sorted(by_sequence.items()):
            if sequence in bad:
                continue
            if len(frames) < self.min_frames:
                continue
            if self.min_quality is not None and quality.get(sequence, 0.0) <= self.min_quality:
                continue
            scene = f"{category}/{sequence}"
            try:
                entries.append(self._sequence_entry(scene, frames, lists))
            except BadSample as error:  # one malformed frame: only its sequence is left out
                entries.append(SkippedScene(scene, f"{annotations}: {error}"))
        return entries

    @staticmethod
    def _sequence_entry(scene: str, frames: list[dict], lists: dict[str, set[str]]) -> SceneEntry:
        """One sequence's entry from its frame annotations (:class:`BadSample` naming the
        malformed frame)."""
        with naming(f"sequence {scene!r}"):
            frames = sorted(frames, key=lambda f: int(f["frame_number"]))
        cameras = []
        for frame in frames:
            with naming(f"sequence {scene!r} frame {frame['frame_number']}"):
                cameras.append(CO3DDataset._camera(frame))
        with naming(f"sequence {scene!r}"):
            height, width = (int(v) for v in frames[0]["image"]["size"])
            scales = [float(f["depth"].get("scale_adjustment", 1.0)) for f in frames]
            names = [Path(f["image"]["path"]) for f in frames]
        return SceneEntry(
            scene,
            [name.stem for name in names],
            np.stack([c[0] for c in cameras]),
            np.stack([c[1] for c in cameras]),
            {
                "image_suffix": names[0].suffix,
                "size": [height, width],
                "set_lists": sorted(k for k, v in lists.items() if scene.split("/", 1)[1] in v),
                # Stored only when some frame needs it (CO3D v2 ships 1.0 everywhere).
                **({"depth_scales": scales} if any(s != 1.0 for s in scales) else {}),
            },
        )

    @staticmethod
    def _camera(frame: dict) -> tuple[np.ndarray, np.ndarray]:
        viewpoint = frame["viewpoint"]
        return from_pytorch3d(
            np.asarray(viewpoint["R"]),
            np.asarray(viewpoint["T"]),
            viewpoint["focal_length"],
            viewpoint["principal_point"],
            tuple(frame["image"]["size"]),
            viewpoint.get("intrinsics_format", "ndc_norm_image_bounds"),
        )

    def in_split(self, entry: SceneEntry) -> bool:
        return self.set_list is None or self.split in entry.info["set_lists"]

    @property
    def native_splits(self) -> bool:
        return self.set_list is not None  # CO3D's own set lists, when one is chosen

    def frame_paths(self, entry: SceneEntry, i: int) -> tuple[Path, Path, Path]:
        """Image, depth and depth-mask paths of frame ``i`` (CO3D's fixed naming)."""
        folder, stem = self.root / entry.scene, entry.frames[i]
        return (
            folder / "images" / f"{stem}{entry.info['image_suffix']}",
            folder / "depths" / f"{stem}{entry.info['image_suffix']}.geometric.png",
            folder / "depth_masks" / f"{stem}.png",
        )

    def read_frame(self, entry: SceneEntry, i: int) -> Frame:
        image_path, depth_path, mask_path = self.frame_paths(entry, i)
        image = read_rgb_of_size(image_path, entry.info["size"])
        depth = decode_depth(depth_path, entry.info.get("depth_scales", [1.0] * (i + 1))[i])
        if self.use_depth_masks:
            mask = read_mask(mask_path)
            if mask.shape != depth.shape:
                raise BadSample(f"{mask_path} has another size than {depth_path}")
            depth = np.where(mask, depth, 0.0).astype(np.float32)
        if self.depth_percentile is not None:
            depth = clip_top_percentile(depth, self.depth_percentile)
        return Frame(image, depth, entry.intrinsics[i], entry.extrinsics[i])
