"""Evaluate a model on validation sets, and a run's checkpoints into tables (``mvdepth-eval``).

The validation sets are the configured ``data.val`` entries (fixed scenes and frames from the
split files, see :mod:`mvdepth.data.splits`), so results are deterministic. Results go to
``<out>/results.jsonl`` one row per (checkpoint, dataset, units) as they are computed: a long
list of checkpoints resumes where it stopped, and rows computed with other settings are kept
apart. ``results.md``, ``results.csv`` and ``results.json`` are rewritten from all rows.
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path

import torch
from omegaconf import DictConfig
from tqdm.auto import tqdm

from mvdepth.config import options_of
from mvdepth.data import build_dataset, collate_views
from mvdepth.eval.metrics import METRICS, Alignment, MetricMeans, depth_metrics
from mvdepth.utils.io import append_jsonl, read_jsonl, write_text_atomic
from mvdepth.utils.markdown import markdown_table

UNITS = ("normalised", "dataset")
"""``normalised``: the camera-normalised scale the model predicts at (the paper's figure);
``dataset``: the dataset's own units (metres for ARKitScenes and WildRGB-D), by undoing the
normalisation with each sample's ``scale``."""


def build_val_sets(cfg: DictConfig, items: int | None = None) -> dict[str, tuple]:
    """``{label: (dataset, number of samples)}`` from ``cfg.data.val``; ``items`` caps each.

    Each set is built with its entry's ``seed`` (default 0), never the run's: every run of a
    study is validated on the same samples."""
    out = {}
    for entry in cfg.data.get("val") or []:
        options = options_of(entry)
        size = tuple(entry.get("image_size") or (cfg.data.image_width, cfg.data.image_width))
        # The same validation samples for every run: not the training seed (which would
        # change the procedural scenes and sampled frames, and the 3-seed comparison with them).
        dataset = build_dataset(
            entry.name, entry.get("root"), "val", num_views=int(entry.num_views),
            image_size=size, seed=int(entry.get("seed", 0)), **options,
        )  # fmt: skip
        count = len(dataset)
        for limit in (entry.get("items"), items):
            count = count if limit is None else min(int(limit), count)
        out[entry.get("label", entry.name)] = (dataset, count)
    return out


@torch.no_grad()
def evaluate_dataset(
    model: torch.nn.Module,
    dataset,
    indices: Iterable[int],
    *,
    device: torch.device | str = "cpu",
    autocast: Callable[[], AbstractContextManager] = nullcontext,
    alignment: Alignment = "none",
    max_depth: float | None = None,
    units: tuple[str, ...] = ("normalised",),
    mean_depth: float | None = None,
    progress: str | None = None,
) -> dict[str, MetricMeans]:
    """Metrics of ``model`` over ``dataset[i]`` for ``i in indices``, one sample at a time.

    Returns ``{units: MetricMeans}``; with ``mean_depth`` the normalised means also hold
    ``mean_depth_l1``, the L1 of predicting that depth everywhere (a floor any model must beat).
    ``max_depth`` is in the units of each table. ``progress``: a progress-bar label.
    """
    for unit in units:
        if unit not in UNITS:
            raise ValueError(f"units must be among {UNITS}, got {unit!r}")
    extra = ("mean_depth_l1",) if mean_depth is not None else ()
    means = {unit: MetricMeans(METRICS + (extra if unit == "normalised" else ())) for unit in units}
    indices = list(indices)
    was_training = model.training
    model.eval()
    for i in tqdm(indices, desc=progress, disable=progress is None, unit="sample"):
        batch = collate_views([dataset[i]])
        images, valid = batch["images"].to(device), batch["valid"].to(device)
        target = batch["depths"].to(device)
        with autocast():
            out = model(images, batch["extrinsics"].to(device), batch["intrinsics"].to(device))
        depth = out["depth"].float()
        for unit in units:
            scale = batch["scale"] if unit == "dataset" else None
            metrics = depth_metrics(
                depth, target, valid, scale=scale, alignment=alignment, max_depth=max_depth
            )
            if unit == "normalised" and mean_depth is not None:
                constant = torch.full_like(target, mean_depth)
                metrics["mean_depth_l1"] = depth_metrics(
                    constant, target, valid, max_depth=max_depth
                )["l1"]
            means[unit].add(metrics)
    model.train(was_training)
    return means


# --- mvdepth-eval: checkpoints -> tables -------------------------------------------------------


def _settings(alignment: str, max_depth: float | None, items: int | None) -> dict:
    return {"alignment": alignment, "max_depth": max_depth, "items": items}


def evaluate_checkpoints(
    checkpoints: list[Path],
    out: str | Path,
    *,
    overrides: tuple[str, ...] = (),
    alignment: Alignment = "none",
    max_depth: float | None = None,
    items: int | None = None,
    units: tuple[str, ...] = UNITS,
    device: str | None = None,
) -> list[dict]:
    """Evaluate each checkpoint on its run's validation sets; returns all result rows.

    Rows already in ``out/results.jsonl`` for the same checkpoint and settings are not
    recomputed (resume); the tables are rewritten at the end.
    """
    from mvdepth.runs import load_model

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    settings = _settings(alignment, max_depth, items)
    previous = [r for r in read_jsonl(results) if r.get("settings") == settings]
    complete = {r["checkpoint"] for r in previous if r.get("complete")}
    done = {(r["checkpoint"], r["dataset"], r["units"]) for r in previous if "dataset" in r}
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    autocast = nullcontext
    if device.type == "cuda":
        autocast = lambda: torch.autocast("cuda", dtype=torch.bfloat16)  # noqa: E731
    todo = [c for c in checkpoints if str(c) not in complete]
    for checkpoint in tqdm(todo, desc="checkpoints", unit="ckpt", disable=len(todo) < 2):
        key = str(checkpoint)
        model, cfg, step = load_model(checkpoint, overrides)
        model = model.to(device)
        val_sets = build_val_sets(cfg, items)
        if not val_sets:
            raise ValueError(f"{checkpoint}: its config has no data.val sets to evaluate")
        for name, (dataset, count) in val_sets.items():
            missing = tuple(u for u in units if (key, name, u) not in done)
            if not missing:
                continue
            means = evaluate_dataset(
                model, dataset, range(count), device=device, autocast=autocast,
                alignment=alignment, max_depth=max_depth, units=missing, progress=name,
            )  # fmt: skip
            rows = [
                {
                    "checkpoint": key,
                    "step": step,
                    "pe": cfg.pe.name,
                    "dataset": name,
                    "units": unit,
                    "samples": means[unit].count,
                    "empty_samples": means[unit].empty,
                    **means[unit].means(),
                    "settings": settings,
                }  # fmt: skip
                for unit in missing
            ]
            append_jsonl(results, rows)
        append_jsonl(results, [{"checkpoint": key, "complete": True, "settings": settings}])
    rows = [
        r
        for r in read_jsonl(results)
        if r.get("settings") == settings and "dataset" in r and r["units"] in units
    ]
    write_tables(rows, out)
    return rows


COLUMNS = ("checkpoint", "step", "pe", "dataset", "units", "samples") + METRICS


def _format(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return "" if value is None else str(value)


def markdown_tables(rows: list[dict]) -> str:
    """One Markdown table per (dataset, units): a row per checkpoint, a column per metric."""
    parts = []
    for dataset, unit in sorted({(r["dataset"], r["units"]) for r in rows}):
        group = sorted(
            (r for r in rows if r["dataset"] == dataset and r["units"] == unit),
            key=lambda r: (r["step"] is None, r["step"] or 0, r["checkpoint"]),
        )
        scale = "normalised scale" if unit == "normalised" else "dataset units"
        cells = [
            [_format(c) for c in (Path(r["checkpoint"]).name, r["step"], r["samples"])]
            + [_format(r[m]) for m in METRICS]
            for r in group
        ]
        header = ("checkpoint", "step", "samples") + METRICS
        parts += [f"### {dataset} ({scale})\n", markdown_table(header, cells), ""]
    return "\n".join(parts)


def write_tables(rows: list[dict], out: Path) -> None:
    """``results.md``, ``results.csv`` and ``results.json`` in ``out`` (each written atomically)."""
    rows = sorted(rows, key=lambda r: (r["dataset"], r["units"], r["step"] or 0, r["checkpoint"]))
    write_text_atomic(out / "results.md", markdown_tables(rows))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(out / "results.csv", buffer.getvalue())
    write_text_atomic(out / "results.json", json.dumps(rows, indent=1) + "\n")
