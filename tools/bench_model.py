"""Benchmark the depth model: forward and forward+backward time and peak memory per PE preset.

    python tools/bench_model.py --model tiny --image-size 518 518
    python tools/bench_model.py --model small --image-size 224 224
    python tools/bench_model.py --model vggt_1b --device cuda --dtype bfloat16 --checkpointing

Forward runs under ``torch.no_grad`` in eval mode; forward+backward in train mode on the mean
depth (the backbone is frozen either way). With ``--dtype bfloat16`` the trunk runs under
autocast and the head in float32, as in training.
"""

from __future__ import annotations

import argparse
import contextlib
import warnings

import torch
from tqdm import tqdm

from mvdepth.config import load_config
from mvdepth.model import build_model
from mvdepth.pe import ENCODINGS
from mvdepth.utils.benchmark import (
    PeakMemory,
    device_description,
    random_cameras,
    report,
    time_call,
)


def bench_one(args, pe: str, frames: int, device: torch.device, generator) -> list:
    overrides = [f"model.aggregator.gradient_checkpointing={args.checkpointing}"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # random backbone: weights do not change the cost
        model = build_model(load_config(args.model, pe, overrides)).to(device)
    size = tuple(args.image_size)
    images = torch.rand(1, frames, 3, *size, generator=generator).to(device)
    extrinsics, intrinsics = (x.to(device) for x in random_cameras(1, frames, size, generator))

    def autocast():
        if args.dtype == "float32":
            return contextlib.nullcontext()
        return torch.autocast(device.type, dtype=getattr(torch, args.dtype))

    def forward():
        model.eval()
        with torch.no_grad(), autocast():
            return model(images, extrinsics, intrinsics)

    def train_step():
        model.train()
        model.zero_grad(set_to_none=True)
        with autocast():
            loss = model(images, extrinsics, intrinsics)["depth"].mean()
        loss.backward()

    row = [pe, frames]
    for fn in (forward, train_step):
        fn()  # warm-up
        seconds = time_call(fn, repeats=args.repeats, device=device)
        with PeakMemory(device) as memory:
            fn()
        row += [seconds, memory.peak_bytes / 2**20]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--model", default="tiny", help="configs/model/<name>.yaml or a path")
    parser.add_argument("--pes", nargs="+", default=[p for p in ENCODINGS if p != "none"])
    parser.add_argument("--frames", type=int, nargs="+", default=[1, 2, 4, 8, 16, 24])
    parser.add_argument("--image-size", type=int, nargs=2, default=[518, 518], metavar=("H", "W"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--checkpointing", action="store_true", help="gradient checkpointing")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--output", help="also write the markdown table to this file")
    args = parser.parse_args()

    device = torch.device(args.device)
    generator = torch.Generator().manual_seed(0)
    jobs = [(frames, pe) for frames in args.frames for pe in args.pes]
    rows = [
        bench_one(args, pe, frames, device, generator)
        for frames, pe in tqdm(jobs, desc="bench_model", unit="config")
    ]
    rope = {r[1]: r for r in rows if r[0] == "rope"}
    table = []
    for pe, frames, fwd, fwd_mib, step, step_mib in rows:
        base = rope.get(frames)
        table.append(
            [
                pe,
                frames,
                f"{fwd:.3f}",
                f"{fwd / base[2]:.3f}" if base else "-",
                f"{fwd_mib:.0f}",
                f"{step:.3f}",
                f"{step / base[4]:.3f}" if base else "-",
                f"{step_mib:.0f}",
            ]
        )
    headers = [
        "pe", "S", "fwd (s)", "fwd x rope", "fwd peak (MiB)", "fwd+bwd (s)", "fwd+bwd x rope",
        "fwd+bwd peak (MiB)",
    ]  # fmt: skip
    title = (
        f"model {args.model}, images {args.image_size[0]}x{args.image_size[1]}, batch 1, "
        f"{args.dtype}, checkpointing {'on' if args.checkpointing else 'off'}, "
        f"{device_description(device)}, median of {args.repeats}"
    )
    report(title, headers, table, args.output)


if __name__ == "__main__":
    main()
