"""Timing and peak-memory helpers shared by the benchmark scripts in ``tools/``."""

from __future__ import annotations

import os
import platform
import statistics
import threading
import time
from collections.abc import Callable, Sequence

import torch


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class PeakMemory:
    """Peak memory a block adds on top of what was allocated when it started.

    CUDA: ``torch.cuda.max_memory_allocated``. CPU: the process RSS sampled every millisecond
    by a background thread (Linux ``/proc``), which catches any buffer that lives for longer
    than a sample, such as an ``N x N`` attention matrix.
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
        self._start = _rss_bytes()
        self._peak = self._start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        while not self._stop.is_set():
            self._peak = max(self._peak, _rss_bytes())
            time.sleep(0.001)

    def __exit__(self, *exc) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            self.peak_bytes = torch.cuda.max_memory_allocated(self.device) - self._start
            return
        self._stop.set()
        self._thread.join()
        self.peak_bytes = max(self._peak, _rss_bytes()) - self._start


def time_call(fn: Callable[[], object], *, repeats: int, device: torch.device | str) -> float:
    """Median wall time in seconds of ``repeats`` calls of ``fn`` (device-synchronised)."""
    device = torch.device(device)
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


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """A GitHub-markdown table."""
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def device_description(device: torch.device) -> str:
    """E.g. ``cpu (x86_64, 2 threads)`` or ``cuda (NVIDIA H100 80GB HBM3)``."""
    if device.type == "cuda":
        return f"cuda ({torch.cuda.get_device_name(device)})"
    chip = platform.processor() or platform.machine()
    return f"cpu ({chip}, {torch.get_num_threads()} threads)"


def report(
    title: str, headers: Sequence[str], rows: Sequence[Sequence[object]], output=None
) -> str:
    """Print ``title`` and a markdown table; also write them to ``output`` if given."""
    text = f"{title}, torch {torch.__version__}\n\n{markdown_table(headers, rows)}\n"
    print(text)
    if output:
        with open(output, "w") as f:
            f.write(text)
    return text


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
