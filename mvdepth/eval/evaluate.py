"""A run's checkpoints on its validation sets, into tables (``mvdepth-eval``).

The validation sets are the configured ``data.val`` entries (:mod:`mvdepth.validation`: fixed
scenes and frames from the split files), so results are deterministic. Results go to
``<out>/results.jsonl`` one row per (checkpoint, dataset, units) as they are computed: a long
list of checkpoints resumes where it stopped, and rows computed with other settings are kept
apart. ``results.md``, ``results.csv`` and ``results.json`` are rewritten from all rows.
"""

from __future__ import annotations

import csv
import io
import json
import math
import warnings
from contextlib import nullcontext
from pathlib import Path

import torch
from tqdm.auto import tqdm

from mvdepth.metrics import METRICS, Alignment
from mvdepth.utils.io import append_jsonl, read_jsonl, write_text_atomic
from mvdepth.utils.markdown import markdown_table
from mvdepth.validation import UNITS, build_val_sets, evaluate_dataset

# --- mvdepth-eval: checkpoints -> tables -------------------------------------------------------


def _settings(
    alignment: str, max_depth: float | None, items: int | None, overrides: tuple[str, ...]
) -> dict:
    settings = {"alignment": alignment, "max_depth": max_depth, "items": items}
    if overrides:  # rows without overrides keep the key set they always had
        settings["overrides"] = list(overrides)
    return settings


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

    Rows already in ``out/results.jsonl`` for the same checkpoint file content
    (:func:`mvdepth.runs.file_fingerprint`) and settings (alignment, depth cap, items, config
    overrides) are not recomputed (resume); anything else is. The tables are rewritten at the
    end from the rows of the files as they are now.
    """
    from mvdepth.runs import (
        CorruptCheckpointError,
        file_fingerprint,
        load_model,
        training_mean_depth,
    )

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "results.jsonl"
    settings = _settings(alignment, max_depth, items, overrides)
    fingerprints = {str(c): file_fingerprint(c) for c in checkpoints}
    # A row counts only for the same settings and the same file content: replaced weights and
    # changed overrides are evaluated afresh.
    previous = [
        r
        for r in read_jsonl(results)
        if r.get("settings") == settings
        and r.get("fingerprint") == fingerprints.get(r.get("checkpoint"))
    ]
    complete = {r["checkpoint"] for r in previous if r.get("complete")}
    done = {(r["checkpoint"], r["dataset"], r["units"]) for r in previous if "dataset" in r}
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    autocast = nullcontext
    if device.type == "cuda":
        autocast = lambda: torch.autocast("cuda", dtype=torch.bfloat16)  # noqa: E731
    todo = [c for c in checkpoints if str(c) not in complete]
    for checkpoint in tqdm(todo, desc="checkpoints", unit="ckpt", disable=len(todo) < 2):
        key = str(checkpoint)
        try:
            model, cfg, step = load_model(checkpoint, overrides)
        except CorruptCheckpointError as error:  # named, skipped, tried again next time
            warnings.warn(f"{error}: not evaluated", stacklevel=2)
            continue
        model = model.to(device)
        val_sets = build_val_sets(cfg, items)
        if not val_sets:
            raise ValueError(f"{checkpoint}: its config has no data.val sets to evaluate")
        mean_depth = training_mean_depth(checkpoint)  # one read per checkpoint, not per set
        for name, (dataset, count) in val_sets.items():
            missing = tuple(u for u in units if (key, name, u) not in done)
            if not missing:
                continue
            means = evaluate_dataset(
                model, dataset, range(count), device=device, autocast=autocast,
                alignment=alignment, max_depth=max_depth, units=missing, progress=name,
                mean_depth=mean_depth,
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
                    "excluded_samples": means[unit].excluded,
                    **means[unit].means(),
                    "settings": settings,
                    "fingerprint": fingerprints[key],
                }  # fmt: skip
                for unit in missing
            ]
            append_jsonl(results, rows)
        append_jsonl(results, [{
            "checkpoint": key, "complete": True, "settings": settings,
            "fingerprint": fingerprints[key],
        }])  # fmt: skip
    rows = [
        r
        for r in read_jsonl(results)
        if r.get("settings") == settings and "dataset" in r and r["units"] in units
        and r.get("fingerprint") == fingerprints.get(r["checkpoint"])
    ]  # fmt: skip
    write_tables(rows, out)
    return rows


COLUMNS = (
    "checkpoint", "step", "pe", "dataset", "units", "samples", "empty_samples", "excluded_samples",
) + METRICS  # fmt: skip


def _format(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return "" if value is None else str(value)


BASELINE = "predicting the training mean depth"
"""The row of the constant predictor any model must beat (normalised tables, L1 only)."""


def markdown_tables(rows: list[dict]) -> str:
    """One Markdown table per (dataset, units): a row per checkpoint, a column per metric, and
    at the normalised scale a last row for :data:`BASELINE` (the last checkpoint's, whose
    training statistics are the run's). A run's ``model.safetensors`` holds its last
    checkpoint's weights: where that checkpoint is in the table, its row says "= final
    weights" and the duplicate row is left out."""
    parts = []
    for dataset, unit in sorted({(r["dataset"], r["units"]) for r in rows}):
        group = sorted(
            (r for r in rows if r["dataset"] == dataset and r["units"] == unit),
            key=lambda r: (r["step"] is None, r["step"] or 0, r["checkpoint"]),
        )
        group, finals = _merge_final_weights(group)
        scale = "normalised scale" if unit == "normalised" else "dataset units"
        cells = [
            [_format(c) for c in (_label(r, finals), r["step"], _samples(r))]
            + [_format(r[m]) for m in METRICS]
            for r in group
        ]
        baseline = [r for r in group if "mean_depth_l1" in r]
        if unit == "normalised" and baseline:
            last = baseline[-1]
            cells.append(
                [BASELINE, _format(last["step"]), _samples(last)]
                + [_format(last["mean_depth_l1"]) if m == "l1" else "–" for m in METRICS]
            )
        header = ("checkpoint", "step", "samples") + METRICS
        parts += [f"### {dataset} ({scale})\n", markdown_table(header, cells), ""]
    return "\n".join(parts)


def _samples(row: dict) -> str:
    """``evaluated of total``: samples without valid pixels or unreadable are not evaluated."""
    total = row["samples"] + row.get("empty_samples", 0) + row.get("excluded_samples", 0)
    return f"{row['samples']} of {total}"


def _merge_final_weights(group: list[dict]) -> tuple[list[dict], set[str]]:
    """Drop each ``model.safetensors`` row whose run's last checkpoint is in ``group``;
    returns the rows kept and the checkpoints that stand for the final weights."""
    from mvdepth.runs import RunDir

    checkpoints = {r["checkpoint"]: r for r in group}
    kept, finals = [], set()
    for row in group:
        run = RunDir.of(row["checkpoint"])
        if Path(row["checkpoint"]) == run.model:
            saved = run.list_checkpoints()
            if saved and str(saved[-1]) in checkpoints:
                finals.add(str(saved[-1]))
                continue
        kept.append(row)
    return kept, finals


def _label(row: dict, finals: set[str]) -> str:
    name = Path(row["checkpoint"]).name
    return f"{name} (= final weights)" if row["checkpoint"] in finals else name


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
