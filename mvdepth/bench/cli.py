"""``mvdepth-benchmark``: the model per PE preset, multi-view attention, the data loaders,
prediction per view.

    mvdepth-benchmark                                      # all suites, CPU defaults
    mvdepth-benchmark --suites model --frames 1 2 4 8 16 24 32 64
    mvdepth-benchmark --suites model --device cuda          # vggt_1b, 518 x 518, bf16
    mvdepth-benchmark --suites predict --model small --predict-views 24 --max-views 8 24

(``python tools/benchmark.py ...`` is the same command.)

Writes ``<out>/<suite>.json`` (rows plus machine, versions and command) and ``<out>/<suite>.md``
(the same as a table) for each suite, and prints the tables. Times are medians of
``--repeats`` calls after one warm-up, synchronised on CUDA; peak memory is CUDA's allocator
peak or, on the CPU, the exact tensor-allocation peak from the profiler (measured in a separate
call). On CUDA the model suite defaults to ``vggt_1b`` at 518 x 518 in bf16 with gradient
checkpointing in the training step; on the CPU to ``tiny`` at 224 x 224 in float32. The
predict suite times ``mvdepth-predict``'s depth step (the whole model, grouped forwards and
fusion) per input view, with the same model and size defaults.
"""

# ruff: noqa: E402  (quiet the profiler's C++ logging before torch loads)
from __future__ import annotations

import os

os.environ.setdefault("KINETO_LOG_LEVEL", "5")

import argparse
import json
import shlex
import sys
from pathlib import Path

import torch

from mvdepth.bench.attention import ATTENTION_PRESETS, attention_table, bench_attention
from mvdepth.bench.data import SOURCES, bench_data, data_table
from mvdepth.bench.model import bench_model, model_table
from mvdepth.bench.predict import bench_predict, predict_table
from mvdepth.pe import ENCODINGS
from mvdepth.utils.cli import one_line_errors
from mvdepth.utils.io import write_text_atomic
from mvdepth.utils.machine import machine_info
from mvdepth.utils.markdown import markdown_table

SUITES = ("model", "attention", "data", "predict")
CAMERA_PRESETS = [p for p in ENCODINGS if p != "none"]


@one_line_errors("mvdepth-benchmark")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="mvdepth-benchmark",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--suites", nargs="+", choices=SUITES, default=list(SUITES))
    parser.add_argument("--out", type=Path, default=Path("bench"), help="output folder")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--repeats", type=int, default=3)
    model = parser.add_argument_group("model suite")
    model.add_argument(
        "--model", help="mvdepth/configs/model/<name> (default: tiny, vggt_1b on CUDA)"
    )
    model.add_argument("--pes", nargs="+", default=CAMERA_PRESETS)
    model.add_argument("--frames", type=int, nargs="+", default=[1, 2, 4, 8, 16, 24, 32, 64])
    model.add_argument("--image-size", type=int, nargs=2, metavar=("H", "W"))
    model.add_argument("--dtype", choices=["float32", "bfloat16", "float16"])
    model.add_argument("--checkpointing", action=argparse.BooleanOptionalAction)
    model.add_argument("--compile", action="store_true", help="torch.compile the blocks")
    model.add_argument("--no-memory", action="store_true", help="skip the peak-memory calls")
    model.add_argument("--inference-only", action="store_true", help="skip the training step")
    attention = parser.add_argument_group("attention suite")
    attention.add_argument("--attention-frames", type=int, nargs="+", default=[2, 8, 24])
    attention.add_argument("--heads", type=int, default=16)
    attention.add_argument("--head-dim", type=int, default=64)
    attention.add_argument("--grid", type=int, nargs=2, default=[37, 37], metavar=("H", "W"))
    data = parser.add_argument_group("data suite")
    data.add_argument("--datasets", nargs="+", choices=list(SOURCES), default=list(SOURCES))
    data.add_argument("--views", type=int, default=8)
    data.add_argument("--view-size", type=int, nargs=2, default=[392, 518], metavar=("H", "W"))
    data.add_argument("--items", type=int, default=12)
    predict = parser.add_argument_group("predict suite (also --model, --image-size)")
    predict.add_argument("--predict-pe", default="dppe_dual", choices=list(ENCODINGS))
    predict.add_argument("--predict-views", type=int, nargs="+", default=[8, 24])
    predict.add_argument("--max-views", type=int, nargs="+", default=[8, 24])
    args = parser.parse_args(argv)
    if min(args.max_views) < 2:
        parser.error(f"--max-views must be >= 2, got {args.max_views}")

    device = torch.device(args.device)
    cuda = device.type == "cuda"
    command = (
        shlex.join([Path(sys.executable).name, *sys.argv])
        if argv is None
        else shlex.join(["mvdepth-benchmark", *argv])
    )
    machine = machine_info(device)
    model_name = args.model or ("vggt_1b" if cuda else "tiny")
    image_size = args.image_size or ([518, 518] if cuda else [224, 224])
    for suite in args.suites:
        if suite == "model":
            settings = {
                "model": model_name,
                "image_size": image_size,
                "dtype": args.dtype or ("bfloat16" if cuda else "float32"),
                "checkpointing": args.checkpointing if args.checkpointing is not None else cuda,
                "compile": args.compile,
            }
            rows = bench_model(
                settings["model"], args.pes, args.frames, tuple(settings["image_size"]),
                device=device, dtype=settings["dtype"], checkpointing=settings["checkpointing"],
                repeats=args.repeats, memory=not args.no_memory, compile=args.compile,
                train=not args.inference_only,
            )  # fmt: skip
            headers, table = model_table(rows)
        elif suite == "attention":
            settings = {"heads": args.heads, "head_dim": args.head_dim, "grid": args.grid}
            rows = bench_attention(
                args.attention_frames, ["sdpa", *ATTENTION_PRESETS], heads=args.heads,
                head_dim=args.head_dim, grid=tuple(args.grid), device=device,
                dtype=args.dtype or ("bfloat16" if cuda else "float32"), repeats=args.repeats,
            )  # fmt: skip
            headers, table = attention_table(rows)
        elif suite == "predict":
            settings = {"model": model_name, "pe": args.predict_pe, "image_size": image_size}
            rows = bench_predict(
                model_name, args.predict_pe, args.predict_views, args.max_views,
                tuple(image_size), device=device, repeats=args.repeats,
                memory=not args.no_memory,
            )  # fmt: skip
            if not rows:
                parser.error("--max-views: none is <= a count of --predict-views")
            headers, table = predict_table(rows)
        else:
            settings = {"views": args.views, "size": args.view_size, "items": args.items}
            rows = bench_data(
                args.datasets, views=args.views, size=tuple(args.view_size), items=args.items
            )
            headers, table = data_table(rows)
        report = {
            "suite": suite, "command": command, "machine": machine, "settings": settings,
            "rows": rows,
        }  # fmt: skip
        details = ", ".join(f"{k} {v}" for k, v in settings.items())
        text = (
            f"## {suite}\n\n`{command}`\n\n{machine['device']}, {machine['cpu']}, torch "
            f"{machine['torch']}, python {machine['python']}; {details}; median of "
            f"{args.repeats}\n\n{markdown_table(headers, table)}\n"
        )
        write_text_atomic(args.out / f"{suite}.json", json.dumps(report, indent=1) + "\n")
        write_text_atomic(args.out / f"{suite}.md", text)
        print(text, flush=True)


if __name__ == "__main__":
    main()
