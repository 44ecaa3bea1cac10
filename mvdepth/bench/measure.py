"""Timing and peak memory for the benchmarks (the machine: :mod:`mvdepth.utils.machine`).

Timing: medians of repeated calls after warm-up, synchronised on CUDA. Peak memory: CUDA's
allocator statistics, and on the CPU the exact allocation stream of the PyTorch profiler
(allocations and frees of every tensor, in order), so that CPU numbers compare like for like
and an ``N x N`` buffer cannot hide in the allocator's pool.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

import torch


class PeakMemory:
    """Peak tensor memory a block allocates on top of what was live when it started.

    CUDA: ``torch.cuda.max_memory_allocated``. CPU: the profiler's memory events (each op's own
    allocations and every free, in time order); this slows the block down, so time it apart.
    """

    def __init__(self, device: torch.device | str):
        self.device = torch.device(device)
        self.peak_bytes = 0

    def __enter__(self) -> PeakMemory:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._start = torch.cuda.memory_allocated(self.device)
            return self
        from torch.profiler import ProfilerActivity, profile

        self._profile = profile(activities=[ProfilerActivity.CPU], profile_memory=True)
        self._profile.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak_bytes = torch.cuda.max_memory_allocated(self.device) - self._start
            return
        self._profile.__exit__(*exc)
        events = sorted(self._profile.events(), key=lambda e: e.time_range.start)
        live = peak = 0
        for event in events:
            live += event.self_cpu_memory_usage
            peak = max(peak, live)
        self.peak_bytes = peak


def time_call(
    fn: Callable[[], object], *, repeats: int, device: torch.device | str, warmup: int = 1
) -> float:
    """Median wall time in seconds of ``repeats`` calls of ``fn`` after ``warmup`` calls
    (device-synchronised)."""
    device = torch.device(device)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def random_cameras(
    batch: int, frames: int, image_size: tuple[int, int], generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor]:
    """Random rigid world-to-camera ``(B, S, 4, 4)`` and plausible pixel intrinsics."""
    n = batch * frames
    q, _ = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator))
    q = q * torch.sign(torch.linalg.det(q))[:, None, None]
    extrinsics = torch.eye(4).repeat(n, 1, 1)
    extrinsics[:, :3, :3] = q
    extrinsics[:, :3, 3] = torch.randn(n, 3, generator=generator)
    height, width = image_size
    focal = 0.9 * width
    intrinsics = torch.tensor([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1]])
    return extrinsics.view(batch, frames, 4, 4), intrinsics.repeat(n, 1, 1).view(
        batch, frames, 3, 3
    )
