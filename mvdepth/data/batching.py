"""VGGT's dynamic batching over a weighted mixture of datasets.

Each batch draws a number of views in ``[min_views, max_views]`` and an aspect ratio
(height / width, rounded to 2 decimals) and holds ``floor(max_images / views)`` samples, so a
batch always has about ``max_images`` images. Each sample picks a dataset by weight and a scene
uniformly (VGGT's ``inside_random``), plus a nonce from which the dataset draws its frames.

The stream is a pure function of ``(seed, epoch)``: rank ``r`` of ``W`` takes batches ``r, r+W,
...`` of it, and :meth:`DynamicBatchSampler.state_dict` / ``load_state_dict`` resume it exactly
(a resumed run sees the batches it would have seen).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler


class MixtureDataset(Dataset):
    """Several datasets behind one index space: keys ``(dataset, scene, views, aspect, nonce)``."""

    def __init__(self, datasets: Sequence[Dataset], weights: Sequence[float] | None = None):
        if not datasets:
            raise ValueError("datasets must not be empty")
        weights = [1.0] * len(datasets) if weights is None else list(weights)
        if len(weights) != len(datasets) or min(weights) < 0 or sum(weights) <= 0:
            raise ValueError(f"weights must be one non-negative number per dataset, got {weights}")
        self.datasets = list(datasets)
        self.weights = np.asarray(weights, dtype=np.float64) / sum(weights)

    def __len__(self) -> int:
        return sum(len(d) for d in self.datasets)

    def __getitem__(self, key: tuple[int, int, int, float, int]) -> dict:
        which, *rest = key
        item = self.datasets[which][tuple(rest)]
        item["dataset"] = getattr(self.datasets[which], "name", str(which))
        return item

    @property
    def sizes(self) -> list[int]:
        return [len(d) for d in self.datasets]


class DynamicBatchSampler(Sampler[list[tuple]]):
    """Batches of keys for :class:`MixtureDataset` (see the module docstring).

    Args:
        mixture: the datasets and their weights.
        batches_per_epoch: batches in one epoch of the global stream (all ranks together).
        max_images: images per batch (VGGT: 48 per GPU).
        views: ``(min, max)`` views per sample, inclusive (VGGT: 2-24).
        aspects: ``(min, max)`` height/width (VGGT: 0.33-1.0).
        seed: stream seed.
        rank: this process's index in the stream (default from ``torch.distributed`` when it
            is initialised, else 0).
        world_size: the number of processes sharing the stream (default from
            ``torch.distributed`` when it is initialised, else 1).
    """

    def __init__(
        self,
        mixture: MixtureDataset,
        batches_per_epoch: int,
        *,
        max_images: int = 48,
        views: tuple[int, int] = (2, 24),
        aspects: tuple[float, float] = (0.33, 1.0),
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
    ):
        if not 1 <= views[0] <= views[1]:
            raise ValueError(f"views must be (min, max) with 1 <= min <= max, got {views}")
        if views[1] > max_images:
            raise ValueError(f"max_images ({max_images}) must be at least the max views {views[1]}")
        if world_size is None:
            distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
            world_size = torch.distributed.get_world_size() if distributed else 1
            rank = torch.distributed.get_rank() if distributed else 0
        if not 0 <= (rank or 0) < world_size:
            raise ValueError(f"rank must be in [0, {world_size}), got {rank}")
        self.mixture = mixture
        self.batches_per_epoch = batches_per_epoch
        self.max_images = max_images
        self.views = views
        self.aspects = aspects
        self.seed = seed
        self.rank = rank or 0
        self.world_size = world_size
        self.epoch = 0
        self.position = 0  # batches of this rank already yielded in the current epoch

    def __len__(self) -> int:
        return self.batches_per_epoch // self.world_size

    def set_epoch(self, epoch: int) -> None:
        """Start ``epoch`` from its beginning (call once per epoch, as with DistributedSampler)."""
        if epoch != self.epoch:
            self.epoch, self.position = epoch, 0

    def global_batch(self, epoch: int, number: int) -> list[tuple]:
        """Batch ``number`` of the global stream of ``epoch`` (independent of rank and order)."""
        rng = np.random.default_rng([self.seed, epoch, number])
        views = int(rng.integers(self.views[0], self.views[1] + 1))
        aspect = round(float(rng.uniform(*self.aspects)), 2)
        size = max(1, self.max_images // views)
        sizes = self.mixture.sizes
        which = rng.choice(len(sizes), size=size, p=self.mixture.weights)
        return [
            (int(d), int(rng.integers(sizes[d])), views, aspect, int(rng.integers(2**62)))
            for d in which
        ]

    def __iter__(self) -> Iterator[list[tuple]]:
        while self.position < len(self):
            number = self.position * self.world_size + self.rank
            self.position += 1
            yield self.global_batch(self.epoch, number)
        self.epoch, self.position = self.epoch + 1, 0

    def state_dict(self, consumed: int | None = None) -> dict:
        """Where the stream stands. With a DataLoader that prefetches, pass the number of
        batches the training loop has consumed this epoch."""
        return {
            "seed": self.seed,
            "epoch": self.epoch,
            "position": self.position if consumed is None else consumed,
        }

    def load_state_dict(self, state: dict) -> None:
        if state["seed"] != self.seed:
            raise ValueError(f"state was saved with seed {state['seed']}, sampler has {self.seed}")
        self.epoch, self.position = int(state["epoch"]), int(state["position"])


def collate_views(batch: list[dict]) -> dict:
    """Stack a batch of same-shape items; strings and lists become lists."""
    out = {}
    for key in batch[0]:
        values = [item[key] for item in batch]
        if isinstance(values[0], torch.Tensor):
            out[key] = torch.stack(values)
        elif isinstance(values[0], float):
            out[key] = torch.tensor(values, dtype=torch.float64)
        elif key == "skipped":
            out[key] = [reason for item in values for reason in item]
        else:
            out[key] = values
    return out
