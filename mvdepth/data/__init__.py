"""Datasets, the shared per-view pipeline, frame sampling and dynamic batching.

``build_dataset(name, root, split, *, num_views, image_size, seed=0, **options)`` returns a torch
``Dataset`` whose items are dicts with ``images (S, 3, H, W)`` in ``[0, 1]``, ``depths (S, H, W)``
(0 = invalid), ``valid (S, H, W)``, ``intrinsics (S, 3, 3)`` (pixels of the returned images),
``extrinsics (S, 4, 4)`` (world-to-camera OpenCV, normalised: frame 0 identity, mean distance
of the other centres 1), ``scale`` (the factor the scene's lengths were divided by),
``reference_extrinsics (4, 4)`` float64 (frame 0's world-to-camera in the dataset's own world
frame and units: with ``scale`` it undoes the normalisation, see
:func:`mvdepth.geometry.denormalize_points`), ``scene``
and ``frames`` (the dataset's own ids) and ``skipped`` (reasons of unusable samples this item
replaced).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from torch.utils.data import Dataset

from mvdepth.data.arkitscenes import ARKitScenesDataset
from mvdepth.data.base import DataQualityError, MultiViewDataset
from mvdepth.data.batching import DynamicBatchSampler, MixtureDataset, collate_views
from mvdepth.data.co3d import CO3DDataset
from mvdepth.data.index import BadSample, SceneIndex
from mvdepth.data.megasynth import MegaSynthDataset
from mvdepth.data.synthetic import SyntheticDataset
from mvdepth.data.wildrgbd import WildRGBDDataset
from mvdepth.errors import ConfigError

LOADERS: dict[str, type[MultiViewDataset]] = {
    "co3d": CO3DDataset,
    "arkitscenes": ARKitScenesDataset,
    "wildrgbd": WildRGBDDataset,
    "megasynth": MegaSynthDataset,
}
DATASETS = (*LOADERS, "synthetic")


def build_dataset(
    name: str,
    root: str | Path | None = None,
    split: str = "train",
    *,
    num_views: int,
    image_size: tuple[int, int],
    seed: int = 0,
    **options,
) -> Dataset:
    """Build a dataset by name (see the module docstring for the item format).

    ``options`` go to the dataset class (e.g. ``sampling``, ``cache_dir``, ``split_file``,
    ``categories`` for CO3D, ``layout`` for ARKitScenes; see each class).
    """
    if name == "synthetic":
        # No files: ``root`` is unused; the split only changes the seed so train and val differ.
        split_seed = {"train": 0, "val": 1, "test": 2}.get(split)
        if split_seed is None:
            raise ConfigError(f"synthetic split must be train, val or test, got {split!r}")
        return SyntheticDataset(num_views, image_size, seed=seed * 3 + split_seed, **options)
    if name not in LOADERS:
        raise ConfigError(f"unknown dataset {name!r}; available: {', '.join(DATASETS)}")
    return LOADERS[name](
        root, split, num_views=num_views, image_size=image_size, seed=seed, **options
    )


def configured_datasets(cfg, names: Sequence[str] | None = None) -> list[tuple[str, str, dict]]:
    """The datasets with files that a training config reads: ``(name, root, options)`` of each
    distinct ``cfg.data.train`` and ``cfg.data.val`` entry (the procedural ``synthetic`` has no
    files), in config order; ``names`` keeps only those datasets (each must be there)."""
    from mvdepth.config import data_entries, options_of

    found: dict[str, tuple[str, str, dict]] = {}
    for entry in [*data_entries(cfg, "train"), *data_entries(cfg, "val")]:
        if entry.name == "synthetic":
            continue
        options = options_of(entry)
        key = repr((entry.name, str(entry.root), sorted(options.items())))
        found.setdefault(key, (str(entry.name), str(entry.root), options))
    datasets = list(found.values())
    if names is not None:
        missing = sorted(set(names) - {name for name, _, _ in datasets})
        if missing:
            present = sorted({name for name, _, _ in datasets}) or "none"
            raise ConfigError(f"datasets {missing} are not in the config's data (it has {present})")
        datasets = [d for d in datasets if d[0] in names]
    return datasets


__all__ = [
    "DATASETS",
    "LOADERS",
    "BadSample",
    "DataQualityError",
    "DynamicBatchSampler",
    "MixtureDataset",
    "SceneIndex",
    "build_dataset",
    "collate_views",
    "configured_datasets",
]
