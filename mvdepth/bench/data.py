"""Loader throughput: views per second of one DataLoader worker, per dataset.

Each file-backed loader reads fixtures written in its exact on-disk format at a typical
resolution (:mod:`mvdepth.data.fixtures`); ``synthetic`` renders its views. Items have
``views`` views at ``size``, without augmentation. The worker runs torch, OpenCV and ray
casting on one thread: one worker is one core.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import cv2
import torch
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from mvdepth.data import build_dataset
from mvdepth.data import fixtures as fx

SOURCES = {
    "co3d": "JPEG 600x800 + float16 PNG depth + 1-bit mask",
    "arkitscenes": "3dod: PNG 192x256 + uint16 depth 192x256",
    "arkitscenes-raw": "raw: PNG 480x640 + uint16 depth 192x256 (upsampled)",
    "wildrgbd": "PNG 480x640 + uint16 depth",
    "megasynth": "RGBA PNG 512x512 + float32 EXR depth",
    "synthetic": "rendered (open3d ray casting)",
}
"""What each benchmark dataset is stored as (the datasets' own resolutions)."""


def write_fixtures(name: str, root: Path, frames: int) -> tuple[str, dict]:
    """Write a two-scene fixture of ``name`` under ``root``: ``(loader name, options)``."""
    if name == "co3d":
        fx.write_co3d(root, sequences={"100_1_1": frames, "100_1_2": frames}, size=(600, 800))
        return "co3d", {"categories": ["apple"], "min_frames": 2}
    if name in ("arkitscenes", "arkitscenes-raw"):
        layout = "3dod" if name == "arkitscenes" else "raw"
        image = (192, 256) if layout == "3dod" else (480, 640)
        for i, video in enumerate(("40753679", "40753686")):
            fx.write_arkitscenes(
                root, layout, video=video, count=frames, seed=i, image_size=image,
                depth_size=(192, 256),
            )  # fmt: skip
        return "arkitscenes", {"layout": layout, "upright": False}
    if name == "wildrgbd":
        for i in range(2):
            fx.write_wildrgbd(
                root, scene_name=f"scene_{i:03d}", count=frames, size=(480, 640), seed=i
            )
        return "wildrgbd", {"min_frames": 2}
    if name == "megasynth":
        for i in range(2):
            fx.write_megasynth(
                root, f"{i:08d}-0000-4000-8000-000000000000", count=frames, size=(512, 512), seed=i
            )
        return "megasynth", {}
    raise ValueError(f"no benchmark fixture for {name!r}; choose from {sorted(SOURCES)}")


def _one_thread(_: int) -> None:
    torch.set_num_threads(1)
    cv2.setNumThreads(1)


def _as_is(item: dict) -> dict:
    return item


def views_per_second(dataset, items: int, views: int) -> float:
    """Views/s of one worker over ``items`` items, after its start-up and a warm-up item.

    The worker is spawned, not forked: a fork of a process whose OpenMP pool has run (the
    model suites before) can deadlock in the child.
    """
    loader = DataLoader(
        dataset, batch_size=None, sampler=list(range(items + 1)), num_workers=1, prefetch_factor=2,
        persistent_workers=False, collate_fn=_as_is, worker_init_fn=_one_thread,
        multiprocessing_context="spawn",
    )  # fmt: skip
    iterator = iter(loader)
    next(iterator)
    start = time.perf_counter()
    for _ in range(items):
        next(iterator)
    return items * views / (time.perf_counter() - start)


def bench_data(
    datasets: Sequence[str] = tuple(SOURCES),
    *,
    views: int = 8,
    size: tuple[int, int] = (392, 518),
    items: int = 12,
    raycast_threads: int = 1,
    progress: bool = True,
) -> list[dict]:
    """One row per dataset: views/s of one worker."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in tqdm(datasets, desc="data", unit="dataset", disable=not progress):
            common = dict(num_views=views, image_size=tuple(size))
            if name == "synthetic":
                dataset = build_dataset(
                    "synthetic", **common, length=items + 1, raycast_threads=raycast_threads
                )
            else:
                root = Path(tmp) / name
                loader, options = write_fixtures(name, root, frames=views + 2)
                dataset = build_dataset(
                    loader, root, "all", **common, augment=False, cache_dir=Path(tmp) / "cache",
                    progress=False, **options,
                )  # fmt: skip
                # Fixture scenes repeat: cycle over them for the requested number of items.
                dataset.index = dataset.index.subset(
                    [i % len(dataset.index) for i in range(items + 1)]
                )
            rate = views_per_second(dataset, items, views)
            rows.append({"dataset": name, "stored_as": SOURCES[name], "views_per_s": rate})
    return rows


def data_table(rows: list[dict]) -> tuple[list[str], list[list]]:
    headers = ["dataset", "stored as", "views/s per worker"]
    return headers, [[r["dataset"], r["stored_as"], f"{r['views_per_s']:.1f}"] for r in rows]
