"""Prediction per view: ``mvdepth-predict``'s depth step (:func:`predict_depth`) on posed views.

Each row is one call of :func:`mvdepth.export.predict.predict_depth` on ``views`` random images
with random cameras, in forwards of at most ``max_views`` (the whole model: DINOv2, aggregator
and DPT head, plus the resizing and fusion around them), under bf16 autocast on a GPU as the
command runs it. Time is reported per view of the input; peak memory is that of the largest
forward (it grows with ``max_views``, not with ``views``).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from mvdepth.bench.measure import PeakMemory, random_cameras, time_call
from mvdepth.config import compose
from mvdepth.export.predict import PosedView, predict_depth, view_groups
from mvdepth.model import build_model


def random_views(count: int, image_size: tuple[int, int], seed: int = 0) -> list[PosedView]:
    """``count`` random RGB images ``(H, W, 3)`` uint8 with random world-to-camera cameras."""
    generator = torch.Generator().manual_seed(seed)
    extrinsics, intrinsics = random_cameras(1, count, image_size, generator)
    rng = np.random.default_rng(seed)
    return [
        PosedView(
            f"view{i:03d}.png",
            rng.integers(0, 256, (*image_size, 3), dtype=np.uint8),
            extrinsics[0, i].double().numpy(),
            intrinsics[0, i].double().numpy(),
        )
        for i in range(count)
    ]


def bench_predict(
    model_name: str = "tiny",
    pe: str = "dppe_dual",
    views: Sequence[int] = (8, 24),
    max_views: Sequence[int] = (8, 24),
    image_size: tuple[int, int] = (224, 224),
    *,
    device: torch.device | str = "cpu",
    repeats: int = 3,
    memory: bool = True,
    progress: bool = True,
) -> list[dict]:
    """One row per (views, max_views) with ``max_views <= views``: seconds per view, groups
    and the peak MiB of the call. The width of the model's input is ``image_size[1]``."""
    device = torch.device(device)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a random backbone costs what a trained one does
        model = build_model(compose([f"model={model_name}", f"pe={pe}"])).to(device).eval()
    autocast = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if device.type == "cuda"
        else contextlib.nullcontext()
    )
    jobs = [(n, m) for n in views for m in max_views if m <= n]
    rows = []
    for count, group in tqdm(jobs, desc="predict", unit="config", disable=not progress):
        posed = random_views(count, image_size, seed=count)

        def call(posed=posed, group=group):
            with autocast:
                return predict_depth(
                    model, posed, width=image_size[1], max_views=group, device=device
                )

        seconds = time_call(call, repeats=repeats, device=device)
        row = {
            "model": model_name, "pe": pe, "views": count, "max_views": group,
            "groups": len(view_groups(posed, group)), "seconds": seconds,
            "seconds_per_view": seconds / count,
        }  # fmt: skip
        if memory:
            with PeakMemory(device) as peak:
                call()
            row["peak_mib"] = peak.peak_bytes / 2**20
        rows.append(row)
    return rows


def predict_table(rows: list[dict]) -> tuple[list[str], list[list]]:
    """Markdown headers and rows."""
    headers = ["model", "pe", "views", "max views", "forwards", "s", "s / view", "peak (MiB)"]
    table = [
        [
            r["model"],
            r["pe"],
            r["views"],
            r["max_views"],
            r["groups"],
            f"{r['seconds']:.2f}",
            f"{r['seconds_per_view']:.3f}",
            f"{r['peak_mib']:.0f}" if "peak_mib" in r else "-",
        ]  # fmt: skip
        for r in rows
    ]
    return headers, table
