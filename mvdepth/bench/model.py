"""The model per PE preset: aggregator inference and a full training step vs the frame count.

Inference: ``MVDepthModel.aggregate`` (the trunk VGGT times as its aggregator) in eval mode
under ``no_grad``. Training step: forward, the depth loss, backward and an AdamW step on the
trainable parameters, in train mode, as :class:`mvdepth.train.trainer.Trainer` runs it. On a GPU
both run under bf16 autocast (the head stays float32) and cameras are not re-validated in the
forward (the trainer checks them on the CPU).
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Sequence

import torch
from tqdm.auto import tqdm

from mvdepth.bench.measure import PeakMemory, random_cameras, time_call
from mvdepth.config import compose
from mvdepth.model import build_model
from mvdepth.train.loss import DepthLoss


def tokens_per_frame(model, image_size: tuple[int, int]) -> int:
    return model.aggregator.patch_start_idx + (image_size[0] // 14) * (image_size[1] // 14)


def bench_model(
    model_name: str = "tiny",
    pes: Sequence[str] = ("rope", "gta", "prope", "dppe_tadd", "dppe_dual"),
    frames: Sequence[int] = (1, 2, 4, 8, 16, 24, 32, 64),
    image_size: tuple[int, int] = (224, 224),
    *,
    device: torch.device | str = "cpu",
    dtype: str = "float32",
    checkpointing: bool = False,
    repeats: int = 3,
    memory: bool = True,
    compile: bool = False,
    train: bool = True,
    progress: bool = True,
) -> list[dict]:
    """One row per (frames, pe): seconds, tokens/s and peak MiB of inference and (with
    ``train``) of a training step."""
    jobs = [(s, pe) for s in frames for pe in pes]
    return [
        bench_config(
            model_name,
            pe,
            count,
            image_size,
            device=torch.device(device),
            dtype=dtype,
            checkpointing=checkpointing,
            repeats=repeats,
            memory=memory,
            compile=compile,
            train=train,
        )  # fmt: skip
        for count, pe in tqdm(jobs, desc="model", unit="config", disable=not progress)
    ]


def bench_config(
    model_name: str,
    pe: str,
    frames: int,
    image_size: tuple[int, int],
    *,
    device: torch.device,
    dtype: str,
    checkpointing: bool,
    repeats: int,
    memory: bool,
    compile: bool,
    train: bool = True,
) -> dict:
    """One row of :func:`bench_model`."""
    overrides = [f"model.aggregator.gradient_checkpointing={checkpointing}"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a random backbone costs what a trained one does
        model = build_model(compose([f"model={model_name}", f"pe={pe}", *overrides])).to(device)
    model.check_cameras = False
    if compile:
        model.aggregator.compile_blocks()
    generator = torch.Generator().manual_seed(frames)
    images = torch.rand(1, frames, 3, *image_size, generator=generator).to(device)
    extrinsics, intrinsics = (
        x.to(device) for x in random_cameras(1, frames, image_size, generator)
    )
    target = torch.rand(1, frames, *image_size, generator=generator).to(device) + 1
    valid = torch.ones_like(target, dtype=torch.bool)
    loss_fn = DepthLoss()
    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=1e-6)
    amp = getattr(torch, dtype)

    def autocast():
        if amp == torch.float32:
            return contextlib.nullcontext()
        return torch.autocast(device.type, dtype=amp)

    def inference():
        model.eval()
        with torch.no_grad(), autocast():
            return model.aggregate(images, extrinsics, intrinsics)

    def train_step():
        model.train()
        optimizer.zero_grad(set_to_none=True)
        with autocast():
            out = model(images, extrinsics, intrinsics)
        loss_fn(out["depth"], target, valid, out["depth_conf"])["loss"].backward()
        optimizer.step()

    tokens = frames * tokens_per_frame(model, image_size)
    row = {"pe": pe, "frames": frames, "tokens": tokens}
    for name, fn in (("inference", inference), ("train", train_step))[: 2 if train else 1]:
        seconds = time_call(fn, repeats=repeats, device=device)
        row[f"{name}_s"] = seconds
        row[f"{name}_tokens_per_s"] = tokens / seconds
        if memory:
            with PeakMemory(device) as peak:
                fn()
            row[f"{name}_peak_mib"] = peak.peak_bytes / 2**20
    return row


def relative_to(rows: list[dict], key: str, baseline: str = "rope") -> dict[tuple, float]:
    """``{(pe, frames): row[key] / baseline row[key]}`` at the same frame count."""
    base = {r["frames"]: r[key] for r in rows if r["pe"] == baseline}
    return {
        (r["pe"], r["frames"]): r[key] / base[r["frames"]]
        for r in rows
        if r["frames"] in base and base[r["frames"]]
    }


def model_table(rows: list[dict]) -> tuple[list[str], list[list]]:
    """Markdown headers and rows (ratios to ``rope`` at the same frame count)."""
    headers = [
        "pe", "S", "tokens", "inference (s)", "x rope", "tokens/s", "peak (MiB)", "x rope",
        "train step (s)", "x rope", "tokens/s", "peak (MiB)", "x rope",
    ]  # fmt: skip
    ratios = {
        key: relative_to(rows, key)
        for key in ("inference_s", "train_s", "inference_peak_mib", "train_peak_mib")
        if all(key in r for r in rows)
    }

    def ratio(key, row):
        value = ratios.get(key, {}).get((row["pe"], row["frames"]))
        return "-" if value is None else f"{value:.3f}"

    def mib(key, row):
        return f"{row[key]:.0f}" if key in row else "-"

    def seconds(key, row, digits=3):
        return f"{row[key]:.{digits}f}" if key in row else "-"

    table = []
    for r in rows:
        table.append([
            r["pe"], r["frames"], r["tokens"],
            seconds("inference_s", r), ratio("inference_s", r),
            seconds("inference_tokens_per_s", r, 0), mib("inference_peak_mib", r),
            ratio("inference_peak_mib", r),
            seconds("train_s", r), ratio("train_s", r), seconds("train_tokens_per_s", r, 0),
            mib("train_peak_mib", r), ratio("train_peak_mib", r),
        ])  # fmt: skip
    return headers, table
