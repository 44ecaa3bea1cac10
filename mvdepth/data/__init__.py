"""Datasets, the shared per-view pipeline and multi-view frame sampling.

``build_dataset(name, root, split, *, num_views, image_size, seed=0, **options)`` returns a torch
``Dataset`` whose items are dicts with ``images (S, 3, H, W)`` in ``[0, 1]``, ``depths (S, H, W)``
(0 = invalid), ``valid (S, H, W)``, ``intrinsics (S, 3, 3)`` (pixels), ``extrinsics (S, 4, 4)``
(world-to-camera, normalised: frame 0 identity, mean distance of the other centres 1), ``scale``
(the factor applied to the dataset's lengths), ``scene`` and ``frames`` (the dataset's own ids).
"""

from __future__ import annotations

from pathlib import Path

from torch.utils.data import Dataset

from mvdepth.data.synthetic import SyntheticDataset

DATASETS = ("synthetic",)
"""Names :func:`build_dataset` knows today; the native loaders join as they land."""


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
    """Build a dataset by name (see the module docstring for the item format)."""
    if name == "synthetic":
        # No files: ``root`` is unused; the split only changes the seed so train and val differ.
        split_seed = {"train": 0, "val": 1, "test": 2}.get(split)
        if split_seed is None:
            raise ValueError(f"synthetic split must be train, val or test, got {split!r}")
        return SyntheticDataset(num_views, image_size, seed=seed * 3 + split_seed, **options)
    raise ValueError(f"unknown dataset {name!r}; available: {', '.join(DATASETS)}")
