"""Loader throughput: views per second of one DataLoader worker, per dataset.

Each file-backed loader reads fixtures written in its exact on-disk format at a typical
resolution (rendered procedurally, see ``mvdepth.data.fixtures``); ``synthetic`` renders its
views. Every item has ``--views`` views at ``--size`` (H W), without augmentation. One worker
process with one thread is one core.

python tools/bench_data.py                      # all loaders, markdown table
python tools/bench_data.py --datasets synthetic --items 20
"""

# ruff: noqa: E402  (the thread settings must precede numpy and torch)
from __future__ import annotations

import os

# One worker = one core: keep BLAS/OpenMP pools from spinning on other cores.
for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import argparse
import platform
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from mvdepth.data import build_dataset
from mvdepth.data import fixtures as fx
from mvdepth.utils.benchmark import markdown_table

# Stored resolutions (H, W) of the fixtures: what each dataset ships (CO3D varies per sequence).
SOURCES = {
    "co3d": "JPEG 600x800 + float16 PNG depth + 1-bit mask",
    "arkitscenes": "3dod: PNG 192x256 + uint16 depth 192x256",
    "arkitscenes-raw": "raw: PNG 480x640 + uint16 depth 192x256 (upsampled)",
    "wildrgbd": "PNG 480x640 + uint16 depth",
    "megasynth": "RGBA PNG 512x512 + float32 EXR depth",
    "synthetic": "rendered (open3d ray casting)",
}


def write_fixtures(name: str, root: Path, frames: int) -> tuple[str, dict]:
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
    raise ValueError(name)


def views_per_second(dataset, items: int, views: int) -> float:
    loader = DataLoader(
        dataset, batch_size=None, sampler=list(range(items + 1)), num_workers=1, prefetch_factor=2,
        persistent_workers=False, collate_fn=lambda item: item,
    )  # fmt: skip
    iterator = iter(loader)
    next(iterator)  # worker start-up and warm-up are not loader throughput
    start = time.perf_counter()
    for _ in range(items):
        next(iterator)
    return items * views / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--datasets", nargs="+", default=list(SOURCES), choices=list(SOURCES))
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--size", type=int, nargs=2, default=(392, 518), metavar=("H", "W"))
    parser.add_argument("--items", type=int, default=12)
    parser.add_argument("--threads", type=int, default=1, help="ray-casting threads (synthetic)")
    args = parser.parse_args()
    cpu = f"{platform.machine()}, {os.cpu_count()} cores"
    torch.set_num_threads(1)
    size = tuple(args.size)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.datasets:
            common = dict(num_views=args.views, image_size=size)
            if name == "synthetic":
                dataset = build_dataset(
                    "synthetic", **common, length=args.items + 1, raycast_threads=args.threads
                )
            else:
                root = Path(tmp) / name
                loader, options = write_fixtures(name, root, frames=args.views + 2)
                dataset = build_dataset(
                    loader, root, "all", **common, augment=False, cache_dir=Path(tmp) / "cache",
                    progress=False, **options,
                )  # fmt: skip
                # Fixture scenes repeat: cycle over them for the requested number of items.
                dataset.index = dataset.index.subset(
                    [i % len(dataset.index) for i in range(args.items + 1)]
                )
            rate = views_per_second(dataset, args.items, args.views)
            rows.append([name, SOURCES[name], f"{rate:.1f}"])
            print(f"{name}: {rate:.1f} views/s", flush=True)
    print()
    print(
        f"{args.views} views of {size[1]}x{size[0]} per item, 1 worker, "
        f"{args.threads} ray-casting thread(s); {cpu}"
    )
    print(markdown_table(["dataset", "stored as", "views/s per worker"], rows))


if __name__ == "__main__":
    main()
