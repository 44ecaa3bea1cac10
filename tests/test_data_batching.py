"""Mixture, dynamic batching, determinism, resumption and rank sharding."""

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from mvdepth.data import DynamicBatchSampler, MixtureDataset, collate_views
from mvdepth.data.synthetic import SyntheticDataset


class Sized(torch.utils.data.Dataset):
    def __init__(self, n, name):
        self.n, self.name = n, name

    def __len__(self):
        return self.n

    def __getitem__(self, key):
        return {"key": key}


def mixture(weights=(3.0, 1.0)):
    return MixtureDataset([Sized(50, "a"), Sized(7, "b")], weights)


def test_batches_follow_vggt_rules():
    sampler = DynamicBatchSampler(mixture(), 400, max_images=48, seed=1, world_size=1, rank=0)
    batches = list(sampler)
    assert len(batches) == 400
    views = [b[0][2] for b in batches]
    assert min(views) == 2 and max(views) == 24
    for batch in batches:
        v, aspect = batch[0][2], batch[0][3]
        assert len(batch) == 48 // v and all(k[2] == v and k[3] == aspect for k in batch)
        assert 0.33 <= aspect <= 1.0 and round(aspect, 2) == aspect
        for which, index, *_ in batch:
            assert 0 <= index < (50, 7)[which]
    picks = np.array([k[0] for b in batches for k in b])
    assert abs(picks.mean() - 0.25) < 0.03  # weights 3 : 1
    assert not any(
        k[0] == 1 for b in DynamicBatchSampler(mixture((1, 0)), 20, world_size=1, rank=0) for k in b
    )


def test_stream_is_deterministic_and_resumable():
    a = DynamicBatchSampler(mixture(), 30, seed=7, world_size=1, rank=0)
    first = list(a)
    again = DynamicBatchSampler(mixture(), 30, seed=7, world_size=1, rank=0)
    assert list(again) == first
    assert list(DynamicBatchSampler(mixture(), 30, seed=8, world_size=1, rank=0)) != first
    assert list(a) != first  # the next epoch is a new stream
    # Stop after 11 batches of epoch 0, save, resume in a fresh sampler: same remaining batches.
    b = DynamicBatchSampler(mixture(), 30, seed=7, world_size=1, rank=0)
    iterator = iter(b)
    seen = [next(iterator) for _ in range(11)]
    state = b.state_dict()
    resumed = DynamicBatchSampler(mixture(), 30, seed=7, world_size=1, rank=0)
    resumed.load_state_dict(state)
    assert seen + list(resumed) == first
    # With a prefetching loader, the trainer's count of consumed batches is what counts.
    c = DynamicBatchSampler(mixture(), 30, seed=7, world_size=1, rank=0)
    c.load_state_dict(b.state_dict(consumed=5))
    assert list(c) == first[5:]
    with pytest.raises(ValueError, match="seed"):
        DynamicBatchSampler(mixture(), 30, seed=1, world_size=1, rank=0).load_state_dict(state)


def test_ranks_split_the_global_stream():
    whole = list(DynamicBatchSampler(mixture(), 12, seed=3, world_size=1, rank=0))
    shards = [
        list(DynamicBatchSampler(mixture(), 12, seed=3, world_size=3, rank=r)) for r in range(3)
    ]
    assert all(len(s) == 4 for s in shards)
    interleaved = [shards[n % 3][n // 3] for n in range(12)]
    assert interleaved == whole
    with pytest.raises(ValueError, match="rank"):
        DynamicBatchSampler(mixture(), 12, world_size=2, rank=2)


def test_loader_end_to_end_with_synthetic():
    data = MixtureDataset([SyntheticDataset(2, (28, 56), seed=0, length=10)])
    sampler = DynamicBatchSampler(data, 2, max_images=6, views=(2, 3), seed=0, world_size=1, rank=0)
    loader = DataLoader(data, batch_sampler=sampler, collate_fn=collate_views, num_workers=0)
    for batch in loader:
        b, s = batch["images"].shape[:2]
        assert b == 6 // s and batch["images"].shape[-1] == 56
        assert batch["images"].shape[-2] % 14 == 0 and batch["scale"].shape == (b,)
        assert batch["dataset"] == ["synthetic"] * b and batch["skipped"] == []
