"""``multiview_attention`` per preset against ``rope`` and plain SDPA, at one layer's size.

Every call builds its :class:`~mvdepth.pe.PEContext` (camera matrices, RoPE tables) as a
model's forward does once; "encode+decode" is the PE's own work around the attention kernel.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from mvdepth.bench.measure import PeakMemory, random_cameras, time_call
from mvdepth.pe import ENCODINGS, PEContext, resolve_encoding

# Presets with their own attention (plucker's is rope's: its rays enter the tokens instead).
ATTENTION_PRESETS = tuple(p for p in ENCODINGS if resolve_encoding(p).ray_map == "none")


def bench_attention(
    frames: Sequence[int] = (2, 8, 24),
    methods: Sequence[str] = ("sdpa", *ATTENTION_PRESETS),
    *,
    heads: int = 16,
    head_dim: int = 64,
    grid: tuple[int, int] = (37, 37),
    special: int = 5,
    device: torch.device | str = "cpu",
    dtype: str = "float32",
    repeats: int = 3,
    progress: bool = True,
) -> list[dict]:
    """One row per (frames, method): seconds, encode+decode seconds, peak MiB."""
    device = torch.device(device)
    precision = getattr(torch, dtype)
    generator = torch.Generator().manual_seed(0)
    image_size = (grid[0] * 14, grid[1] * 14)
    rows = []
    jobs = [(s, m) for s in frames for m in methods]
    for count, method in tqdm(jobs, desc="attention", unit="config", disable=not progress):
        n = count * (special + grid[0] * grid[1])
        q, k, v = (
            torch.randn(1, heads, n, head_dim, generator=generator).to(device, precision)
            for _ in range(3)
        )
        viewmats, intrinsics = (
            x.to(device) for x in random_cameras(1, count, image_size, generator)
        )

        def context(method=method, viewmats=viewmats, intrinsics=intrinsics) -> PEContext:
            return PEContext(
                method, head_dim=head_dim, grid_size=grid, viewmats=viewmats,
                intrinsics=intrinsics, image_size=image_size, num_special_tokens=special,
            )  # fmt: skip

        def run(method=method, q=q, k=k, v=v):
            if method == "sdpa":
                return F.scaled_dot_product_attention(q, k, v)
            return context().attention(q, k, v)

        def overhead(method=method, q=q, k=k, v=v):
            if method != "sdpa":
                ctx = context()
                ctx.decode(ctx.encode(q, k, v)[2])

        seconds = time_call(run, repeats=repeats, device=device)
        extra = time_call(overhead, repeats=repeats, device=device)
        with PeakMemory(device) as memory:
            run()
        rows.append({
            "method": method, "frames": count, "tokens": n, "seconds": seconds,
            "encode_decode_s": extra, "peak_mib": memory.peak_bytes / 2**20,
        })  # fmt: skip
    return rows


def attention_table(rows: list[dict]) -> tuple[list[str], list[list]]:
    base = {(r["frames"], r["method"]): r["seconds"] for r in rows}
    table = []
    for r in rows:
        rope, sdpa = base.get((r["frames"], "rope")), base.get((r["frames"], "sdpa"))
        table.append([
            r["method"], r["frames"], r["tokens"], f"{r['seconds']:.3f}",
            f"{r['seconds'] / rope:.3f}" if rope else "-",
            f"{r['seconds'] / sdpa:.3f}" if sdpa else "-",
            f"{1e3 * r['encode_decode_s']:.1f}", f"{r['peak_mib']:.0f}",
        ])  # fmt: skip
    headers = [
        "method", "S", "tokens", "time (s)", "x rope", "x sdpa", "encode+decode (ms)",
        "peak (MiB)",
    ]  # fmt: skip
    return headers, table
