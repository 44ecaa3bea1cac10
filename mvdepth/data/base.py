"""What all file-backed datasets share: index, splits, frame sampling, the per-view pipeline,
camera normalisation and bad-sample handling. A dataset module only says how its files are laid
out and decoded (:meth:`MultiViewDataset.scene_keys`, :meth:`~MultiViewDataset.index_scene`,
:meth:`~MultiViewDataset.read_frame`).

Items are addressed by a plain scene position ``i`` (deterministic: the same frames every time,
for evaluation) or by the tuple ``(i, num_views, aspect, nonce)`` that
:class:`mvdepth.data.batching.DynamicBatchSampler` yields (frames drawn from ``nonce``).
"""

from __future__ import annotations

import json
import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from mvdepth.data.index import (
    BadSample,
    SceneEntry,
    SceneIndex,
    SkippedScene,
    index_path,
    source_fingerprint,
)
from mvdepth.data.sampling import sample_overlap, sample_random, sample_window
from mvdepth.data.transforms import ColorJitter, View, crop_and_resize, resolve_item_key
from mvdepth.errors import ConfigError, UserError
from mvdepth.geometry import normalize_scene
from mvdepth.geometry.camera import ROTATION_TOLERANCE

logger = logging.getLogger(__name__)

SPLITS_DIR = Path(__file__).resolve().parents[2] / "datasets"
"""The project's ``datasets/`` folder with the fixed validation splits (see its README)."""

SAMPLING_MODES = ("random", "window", "overlap")


class DataQualityError(UserError, RuntimeError):
    """Too many samples of one dataset were unusable: the data or its layout is wrong."""


@dataclass
class Frame:
    """One decoded frame at its stored resolution.

    ``image (H, W, 3)`` uint8 RGB, ``depth (H, W)`` float32 in dataset units (0 = invalid),
    ``intrinsics (3, 3)`` pixels, ``extrinsics (4, 4)`` world-to-camera OpenCV.
    """

    image: np.ndarray
    depth: np.ndarray
    intrinsics: np.ndarray
    extrinsics: np.ndarray


def read_split_file(path: str | Path) -> dict:
    """A split file: ``{"dataset", "split", "scenes": [{"scene": id, "frames": [ids] | null}]}``."""
    path = Path(path)
    try:
        content = json.loads(path.read_text())
        scenes = content["scenes"]
        assert all("scene" in s for s in scenes)
    except (OSError, ValueError, KeyError, TypeError, AssertionError) as error:
        raise ConfigError(f"split_file {path} is not a readable split file: {error}") from error
    return content


class MultiViewDataset(Dataset):
    """Base of the file-backed datasets (see :func:`mvdepth.data.build_dataset` for items).

    Args:
        root: the dataset root as distributed.
        split: ``train``, ``val`` or ``test`` (what each means is dataset-specific), or ``all``
            (every indexed scene: no split file, nothing held out).
        num_views: frames per item for integer indices.
        image_size: ``(H, W)`` of returned images for integer indices; with a tuple index the
            height follows the requested aspect and the width stays ``W``.
        seed: base seed of frame sampling and augmentation.
        sampling: ``random`` (VGGT), ``window`` (nearby frames) or ``overlap`` (the paper's).
        split_file: a split file with fixed scenes (and frames); by default
            ``<splits_dir>/<name>/<split>.json`` when it exists. For ``train``, the scenes of
            ``<splits_dir>/<name>/val.json`` and ``test.json`` are held out.
        splits_dir: folder of the split files (default: the project's ``datasets/``).
        augment: colour jitter and crop-scale augmentation (default: on for ``train``).
        color_jitter: the jitter to apply (default :class:`ColorJitter`'s VGGT settings; its
            ``p_shared`` is the probability that all frames share one draw).
        crop_scale: VGGT's crop-scale draw ``min(1, U(a, b))`` per view.
        min_valid_fraction: a view with fewer valid depth pixels makes the sample unusable.
        max_skip_fraction: above this fraction of unusable samples (after 20 attempts) loading
            stops with :class:`DataQualityError`.
        max_retries: replacement attempts per item.
        substitute: replace an unusable sample by another scene's (default: for ``train``
            only). Otherwise (validation, a fixed split) an unusable sample raises
            :class:`BadSample` naming its file, so that an evaluation can leave it out and count
            it instead of scoring another sample twice.
        cache_dir: where the scene index is cached (default :func:`default_cache_dir`).
        index: a ready :class:`SceneIndex` (skips the cache).
        progress: progress bar when the index is built.
        centres: the normalisation's reading of "mean distance of all camera centres"
            (:data:`mvdepth.geometry.CENTRE_READINGS`; ``data.centres`` in the configs).
    """

    name: ClassVar[str] = ""
    index_chunk_size: ClassVar[int] = 64
    """Keys per resumable chunk of the index build."""
    no_test_fold: ClassVar[str | None] = None
    """Why the dataset has no ``test`` split (``None``: it has one, from its split files)."""

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        *,
        num_views: int,
        image_size: tuple[int, int],
        seed: int = 0,
        sampling: str = "random",
        split_file: str | Path | None = None,
        splits_dir: str | Path = SPLITS_DIR,
        augment: bool | None = None,
        color_jitter: ColorJitter | None = None,
        crop_scale: tuple[float, float] = (0.8, 1.2),
        min_valid_fraction: float = 0.01,
        max_skip_fraction: float = 0.05,
        max_retries: int = 10,
        substitute: bool | None = None,
        cache_dir: str | Path | None = None,
        index: SceneIndex | None = None,
        progress: bool = True,
        centres: str = "others",
    ):
        if root is None or not Path(root).is_dir():
            raise FileNotFoundError(f"{self.name} root {root!r} is not a directory")
        if split not in ("train", "val", "test", "all"):
            raise ConfigError(f"split must be train, val, test or all, got {split!r}")
        if sampling not in SAMPLING_MODES:
            raise ConfigError(f"sampling must be one of {SAMPLING_MODES}, got {sampling!r}")
        if num_views < 1:
            raise ConfigError(f"num_views must be >= 1, got {num_views}")
        self.root = Path(root)
        self.split = split
        self.num_views = num_views
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.seed = seed
        self.sampling = sampling
        self.centres = centres
        self.augment = split == "train" if augment is None else augment
        self.crop_scale = crop_scale
        self.jitter = ColorJitter() if color_jitter is None else color_jitter
        self.min_valid_fraction = min_valid_fraction
        self.max_skip_fraction = max_skip_fraction
        self.max_retries = max_retries
        self.substitute = split == "train" if substitute is None else substitute
        self.splits_dir = Path(splits_dir)
        self.stats: Counter = Counter()
        self.recent_failures: list[str] = []

        if index is None:
            index = self._cached_index(cache_dir, progress)
        self.full_index = index
        self.fixed_frames: list[list[str] | None] | None = None
        self.index = self._select_split(index, split_file)
        if len(self.index) == 0:
            raise ConfigError(f"{self.name} {split} split at {self.root} has no usable scene")

    def _cached_index(self, cache_dir, progress: bool) -> SceneIndex:
        """The cached index when every key's sources are as it was built from; else one that
        re-reads the keys that are new or changed (and drops those that are gone)."""
        path = index_path(self.name, self.root, self.index_options(), cache_dir)
        sources = {
            key: source_fingerprint(self.root, self.index_sources(key)) for key in self.scene_keys()
        }
        previous = None
        if path.exists():
            try:
                previous = SceneIndex.load(path)
            except ValueError as error:
                logger.warning("%s: rebuilding the index: %s", self.name, error)
            else:
                if previous.sources == sources:
                    return previous
                changed = [k for k in sources if previous.sources.get(k) != sources[k]]
                gone = [k for k in previous.sources if k not in sources]
                logger.warning(
                    "%s: %d of %d index keys are new or changed since %s was built (e.g. %s) "
                    "and %d are gone: re-indexing them",
                    self.name, len(changed), len(sources), path, changed[:3], len(gone),
                )  # fmt: skip
        else:
            logger.info("%s: no index at %s, building it once", self.name, path)
        return SceneIndex.build(
            self.name, sources, self.index_scene, path, previous=previous,
            chunk_size=self.index_chunk_size, progress=progress,
        )  # fmt: skip

    # --- what a dataset module provides -----------------------------------------------------

    def index_options(self) -> dict:
        """Options that change what gets indexed (part of the index cache key)."""
        return {}

    def scene_keys(self) -> list[str]:
        """Cheap listing of what :meth:`index_scene` takes (sorted, deterministic)."""
        raise NotImplementedError

    def index_sources(self, key: str) -> list[Path]:
        """The files :meth:`index_scene` reads for ``key`` and the folders whose listing it
        reads: the index is rebuilt for ``key`` when their sizes or mtimes change."""
        raise NotImplementedError

    def index_scene(self, key: str) -> SceneEntry | list[SceneEntry | SkippedScene]:
        """Describe a scene (cameras in native resolution); raise :class:`BadSample` naming the
        file to skip it (or return :class:`SkippedScene` for scenes of a multi-scene key)."""
        raise NotImplementedError

    def in_split(self, entry: SceneEntry) -> bool:
        """Whether an indexed scene belongs to ``self.split`` without a split file (only asked
        when :attr:`native_splits`)."""
        return True

    @property
    def native_splits(self) -> bool:
        """Whether the data itself says which scenes are train and val (ARKitScenes' folds,
        WildRGB-D's lists, CO3D's set lists): without it, a ``val`` split needs its split file."""
        return False

    def read_frame(self, entry: SceneEntry, i: int) -> Frame:
        """Decode frame ``i`` of a scene; raise :class:`BadSample` naming the file on failure."""
        raise NotImplementedError

    # --- splits -----------------------------------------------------------------------------

    def _select_split(self, index: SceneIndex, split_file: str | Path | None) -> SceneIndex:
        if self.split == "all":
            return index
        default = self.splits_dir / self.name / f"{self.split}.json"
        if split_file is None and default.exists():
            split_file = default
        if split_file is not None:
            content = read_split_file(split_file)
            positions, frames, missing = [], [], []
            for item in content["scenes"]:
                if item["scene"] not in index._position:
                    missing.append(item["scene"])
                    continue
                positions.append(index.position(item["scene"]))
                frames.append(item.get("frames"))
            if missing:
                logger.warning(
                    "%s: %d of %d scenes of %s are not under %s (e.g. %s)",
                    self.name, len(missing), len(content["scenes"]), split_file, self.root,
                    missing[0],
                )  # fmt: skip
            selected = index.subset(positions)
            self.fixed_frames = frames
            return selected
        if self.split != "train" and not self.native_splits:
            # Never a silent fallback: without the file "val" would be the first scenes of the
            # sorted index, i.e. training scenes.
            raise FileNotFoundError(
                f"{self.name}: no {self.split} split file {default} and the data defines no "
                f"{self.split} scenes; write it with `python tools/make_splits.py --dataset "
                f"{self.name} --root {self.root} --split {self.split}` (the paper's 2,000 random "
                "scenes, seeded) or "
                "pass split_file="
            )
        held_out: set[str] = set()
        for fold in ("val", "test"):  # a test fold is never trained on either
            fold_file = self.splits_dir / self.name / f"{fold}.json"
            if self.split == "train" and fold_file.exists():
                held_out |= {s["scene"] for s in read_split_file(fold_file)["scenes"]}
        keep = [
            i
            for i in range(len(index))
            if index.scenes[i] not in held_out and self.in_split(index[i])
        ]
        return index.subset(keep)

    # --- items ------------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, key) -> dict:
        position, num_views, size, rng = resolve_item_key(
            key, self.seed, self.num_views, self.image_size, len(self)
        )
        failures = []
        for _ in range(self.max_retries + 1):
            self.stats["attempts"] += 1
            try:
                item = self.load_item(position, num_views, size, rng)
            except BadSample as error:
                reason = str(error)
            except (OSError, ValueError, cv2.error) as error:  # unreadable file, bad number
                reason = f"{self.index.scenes[position]}: {type(error).__name__}: {error}"
            else:
                item["skipped"] = failures
                return item
            self._record_failure(failures, reason)
            if not self.substitute:
                raise BadSample(f"{self.name} sample {position} is unusable: {reason}")
            position = int(rng.integers(len(self)))
        raise DataQualityError(
            f"{self.name}: {self.max_retries + 1} samples in a row unusable; last: {failures[-3:]}"
        )

    def _record_failure(self, failures: list[str], reason: str) -> None:
        self.stats["skipped"] += 1
        failures.append(reason)
        self.recent_failures = (self.recent_failures + [reason])[-10:]
        logger.warning("%s: skipping a sample: %s", self.name, reason)
        attempts, skipped = self.stats["attempts"], self.stats["skipped"]
        if attempts >= 20 and skipped / attempts > self.max_skip_fraction:
            raise DataQualityError(
                f"{self.name} at {self.root}: {skipped} of {attempts} samples unusable "
                f"(max_skip_fraction {self.max_skip_fraction}); recent: {self.recent_failures}"
            )

    def choose_frames(self, position: int, num_views: int, rng: np.random.Generator) -> np.ndarray:
        """Frame rows (within the scene) for one item: ``num_views`` distinct frames. A scene
        with fewer frames is an unusable sample for this item (:class:`BadSample`: in training
        another scene is drawn and the skip counted), never one with repeated frames."""
        entry_frames = self.index.num_frames(position)
        scene = self.index.scenes[position]
        if self.fixed_frames is not None and self.fixed_frames[position] is not None:
            wanted = self.fixed_frames[position]
            if len(wanted) < num_views:
                raise BadSample(
                    f"{scene}: the split file fixes {len(wanted)} frames, {num_views} views asked"
                )
            lookup = {f: i for i, f in enumerate(self.index[position].frames)}
            return np.array([lookup[f] for f in wanted[:num_views]])
        if entry_frames < num_views:
            raise BadSample(
                f"{scene}: {entry_frames} frames, {num_views} views asked (frames are never "
                "repeated)"
            )
        if self.sampling == "window":
            return sample_window(entry_frames, num_views, rng)
        if self.sampling == "overlap":
            rows = slice(self.index.offsets[position], self.index.offsets[position + 1])
            return sample_overlap(self.index.extrinsics[rows], num_views, rng)
        return sample_random(entry_frames, num_views, rng)

    def load_item(
        self, position: int, num_views: int, size: tuple[int, int], rng: np.random.Generator
    ) -> dict:
        entry = self.index[position]
        chosen = self.choose_frames(position, num_views, rng)
        views, extrinsics = [], []
        for i in chosen:
            frame = self.read_frame(entry, int(i))
            where = f"{entry.scene}/{entry.frames[i]}"
            check_frame(frame, where)
            scale = min(1.0, rng.uniform(*self.crop_scale)) if self.augment else 1.0
            view = crop_and_resize(View(frame.image, frame.depth, frame.intrinsics), size, scale)
            valid = view.depth > 0
            if valid.mean() < self.min_valid_fraction:
                raise BadSample(
                    f"{where}: only {valid.mean():.1%} valid depth pixels "
                    f"(min_valid_fraction {self.min_valid_fraction})"
                )
            views.append(view)
            extrinsics.append(frame.extrinsics)
        images = torch.from_numpy(np.stack([v.image for v in views])).permute(0, 3, 1, 2)
        images = images.float().div_(255)
        if self.augment:
            images = self.jitter(images, rng)
        depth = torch.from_numpy(np.stack([v.depth for v in views]))
        valid = depth > 0
        intrinsics = torch.from_numpy(np.stack([v.intrinsics for v in views]))
        extrinsics = torch.from_numpy(np.stack(extrinsics))
        normalized = normalize_scene(extrinsics, depth, valid, intrinsics, centres=self.centres)
        return {
            "images": images.contiguous(),
            "depths": normalized.depth.float(),
            "valid": valid,
            "intrinsics": intrinsics.float(),
            "extrinsics": normalized.extrinsics.float(),
            "scale": float(1.0 / normalized.scale),  # what the scene was divided by
            "reference_extrinsics": extrinsics[0].double(),  # frame 0 in the dataset's world
            "scene": entry.scene,
            "frames": [entry.frames[i] for i in chosen],
        }


def check_frame(frame: Frame, where: str) -> None:
    """Raise :class:`BadSample` for a frame no loader should pass on."""
    if frame.image is None or frame.image.ndim != 3 or frame.image.shape[2] != 3:
        raise BadSample(f"{where}: image is not an H x W x 3 array")
    if frame.depth.shape != frame.image.shape[:2]:
        raise BadSample(
            f"{where}: depth is {frame.depth.shape[0]}x{frame.depth.shape[1]}, "
            f"image is {frame.image.shape[0]}x{frame.image.shape[1]}"
        )
    if not (np.isfinite(frame.extrinsics).all() and np.isfinite(frame.intrinsics).all()):
        raise BadSample(f"{where}: non-finite camera")
    rotation = frame.extrinsics[:3, :3]
    if np.abs(rotation @ rotation.T - np.eye(3)).max() > ROTATION_TOLERANCE * 10:
        raise BadSample(f"{where}: extrinsics rotation is not orthonormal")
    if frame.intrinsics[0, 0] <= 0 or frame.intrinsics[1, 1] <= 0:
        raise BadSample(f"{where}: non-positive focal length")
    if not np.isfinite(frame.depth).all():
        raise BadSample(f"{where}: non-finite depth left by the loader")
