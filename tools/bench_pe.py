"""Benchmark mvdepth.pe.multiview_attention: time and peak memory per preset vs rope vs SDPA.

    python tools/bench_pe.py                          # float32 CPU, S in {2, 8, 24}
    python tools/bench_pe.py --device cuda --dtype bfloat16
    python tools/bench_pe.py --frames 8 --output BENCHMARKS-pe.md

Every call builds its PEContext (camera matrices, RoPE tables) as a model's forward would once;
"encode+decode" is the PE's own work around the attention kernel.
"""

from __future__ import annotations

import argparse

import torch
import torch.nn.functional as F
from tqdm import tqdm

from mvdepth.pe import ENCODINGS, PEContext
from mvdepth.utils.benchmark import (
    PeakMemory,
    device_description,
    random_cameras,
    report,
    time_call,
)


def bench_one(method: str, frames: int, args, device, dtype, generator) -> list:
    """``[method, S, tokens, seconds, encode+decode seconds, peak MiB]`` for one configuration."""
    grid = tuple(args.grid)
    image_size = (grid[0] * 14, grid[1] * 14)
    n = frames * (args.special + grid[0] * grid[1])
    q, k, v = (
        torch.randn(1, args.heads, n, args.head_dim, generator=generator).to(device, dtype)
        for _ in range(3)
    )
    viewmats, intrinsics = (x.to(device) for x in random_cameras(1, frames, image_size, generator))

    def context() -> PEContext:
        return PEContext(
            method,
            head_dim=args.head_dim,
            grid_size=grid,
            viewmats=viewmats,
            intrinsics=intrinsics,
            image_size=image_size,
            num_special_tokens=args.special,
        )

    def run():
        if method == "sdpa":
            return F.scaled_dot_product_attention(q, k, v)
        return context().attention(q, k, v)

    def overhead():
        if method != "sdpa":
            ctx = context()
            ctx.decode(ctx.encode(q, k, v)[2])

    run()  # warm-up (kernel selection, allocator)
    seconds = time_call(run, repeats=args.repeats, device=device)
    extra = time_call(overhead, repeats=args.repeats, device=device)
    with PeakMemory(device) as memory:
        run()
    return [method, frames, n, seconds, extra, memory.peak_bytes / 2**20]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--frames", type=int, nargs="+", default=[2, 8, 24])
    parser.add_argument("--heads", type=int, default=16)
    parser.add_argument("--head-dim", type=int, default=64)
    parser.add_argument("--grid", type=int, nargs=2, default=[37, 37], metavar=("H", "W"))
    parser.add_argument("--special", type=int, default=5, help="special tokens per frame")
    parser.add_argument("--methods", nargs="+", default=["sdpa", *ENCODINGS])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16", "float16"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--output", help="also write the markdown table to this file")
    args = parser.parse_args()

    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    generator = torch.Generator().manual_seed(0)
    jobs = [(s, m) for s in args.frames for m in args.methods]
    rows = [
        bench_one(method, frames, args, device, dtype, generator)
        for frames, method in tqdm(jobs, desc="bench_pe", unit="config")
    ]

    baseline = {(r[1], r[0]): r[3] for r in rows}
    table = []
    for method, frames, n, seconds, extra, mib in rows:
        rope = baseline.get((frames, "rope"))
        sdpa = baseline.get((frames, "sdpa"))
        table.append(
            [
                method,
                frames,
                n,
                f"{seconds:.3f}",
                f"{seconds / rope:.3f}" if rope else "-",
                f"{seconds / sdpa:.3f}" if sdpa else "-",
                f"{1e3 * extra:.1f}",
                f"{mib:.0f}",
            ]
        )
    headers = [
        "method", "S", "tokens", "time (s)", "x rope", "x sdpa", "encode+decode (ms)",
        "peak extra (MiB)",
    ]  # fmt: skip
    title = (
        f"multiview_attention, {args.heads} heads, D={args.head_dim}, "
        f"T={args.special}+{args.grid[0]}x{args.grid[1]}, {args.dtype} on "
        f"{device_description(device)}, median of {args.repeats}"
    )
    report(title, headers, table, args.output)


if __name__ == "__main__":
    main()
