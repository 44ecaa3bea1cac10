"""A run's checkpoints on its validation sets, into tables (``mvdepth-eval``).

The validation sets are the configured ``data.val`` entries (:mod:`mvdepth.validation`: fixed
scenes and frames from the split files), so results are deterministic. With ``split="test"``
each entry's dataset is read on its held-out ``test`` split instead (256 samples of
``synthetic``, :data:`~mvdepth.validation.TEST_ITEMS`; a real dataset's test fold), into its own
folder by default (:func:`eval_dir`: ``<run>/eval-test``). Results go to
``<out>/results.jsonl`` one row per (checkpoint, dataset, units) as they are computed: a long
list of checkpoints resumes where it stopped, and rows computed with other settings are kept
apart. ``results.md``, ``results.csv`` and ``results.json`` are rewritten from all rows.

Guarantees (the failure behaviour):

- A row is identified by the evaluated file (its resolved path and
  :func:`mvdepth.runs.file_fingerprint`), the dataset, the units and the settings (split,
  alignment, depth cap, items, config overrides): a re-evaluation replaces its own rows, never
  adds a second copy, and ``results.jsonl`` is rewritten without duplicates. One evaluation at
  a time writes an ``out`` folder (an OS lock on ``<out>/.lock``); a second refuses at once,
  naming the holder.
- Every row names its ``split`` (``val`` or ``test``; rows written before the key existed read
  as ``val``), and so do the tables (a ``split`` column, "test split" in the Markdown titles):
  a test row is never shown as a validation row, and rows of both splits coexist.
- A ``model.safetensors`` row is shown as its run's last checkpoint ("= final weights") only
  when the file holds, tensor for tensor, that checkpoint's trained weights (compared when the
  file is evaluated, recorded in its rows as ``final_check``).
- An unreadable checkpoint among several is skipped with a warning; an evaluation in which every
  file failed, a file of another model than its config builds, bad settings or overrides, and
  an evaluation in which no sample was evaluated raise a :class:`~mvdepth.errors.UserError`
  naming the file, the setting or the sets (no NaN table is written).
"""

from __future__ import annotations

import csv
import io
import json
import math
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path

import torch
from tqdm.auto import tqdm

from mvdepth.errors import UserError
from mvdepth.metrics import ALIGNMENTS, METRICS, Alignment
from mvdepth.utils.io import append_jsonl, read_jsonl, write_text_atomic
from mvdepth.utils.markdown import markdown_table
from mvdepth.validation import (
    SPLITS,
    UNITS,
    NoTestFoldError,
    build_val_sets,
    evaluate_dataset,
)


class EvalInputError(UserError, ValueError):
    """What an evaluation was given cannot be evaluated: a missing path, a bad setting, files
    that all failed to load; the message names the argument or the file."""


class NothingEvaluatedError(EvalInputError):
    """No sample of any validation set was evaluated (all empty or unreadable)."""


class EvalLockedError(UserError, RuntimeError):
    """Another live evaluation writes the same ``out`` folder."""


# --- mvdepth-eval: checkpoints -> tables -------------------------------------------------------


def _settings(
    alignment: str,
    max_depth: float | None,
    items: int | None,
    overrides: tuple[str, ...],
    split: str = "val",
) -> dict:
    settings = {"alignment": alignment, "max_depth": max_depth, "items": items}
    if overrides:  # rows without overrides keep the key set they always had
        settings["overrides"] = list(overrides)
    if split != "val":  # so do validation rows: their rows from before the split resume
        settings["split"] = split
    return settings


def eval_dir(path: str | Path, split: str = "val") -> Path:
    """The default output folder of an evaluation of ``path`` (a run directory, a checkpoint or
    a run's ``model.safetensors``) on ``split``: ``<run>/eval`` for ``val``, ``<run>/eval-test``
    for ``test`` (the two never share a lock, a ``results.jsonl`` or a table)."""
    from mvdepth.runs import RunDir

    folder = RunDir.of(path).eval
    return folder if split == "val" else folder.with_name(f"{folder.name}-{split}")


def check_settings(
    *,
    alignment: str = "none",
    max_depth: float | None = None,
    items: int | None = None,
    units: Sequence[str] = UNITS,
    split: str = "val",
) -> None:
    """Raise :class:`EvalInputError` naming the setting unless ``items`` is ``None`` or an
    integer >= 1, ``max_depth`` ``None`` or a finite number > 0, ``units`` a non-empty subset of
    :data:`~mvdepth.validation.UNITS`, ``alignment`` one of the alignments and ``split`` one of
    :data:`~mvdepth.validation.SPLITS` (each of the others would evaluate nothing, or everything
    as NaN)."""
    if split not in SPLITS:
        raise EvalInputError(f"split must be one of {SPLITS}, got {split!r}")
    if items is not None and (isinstance(items, bool) or not isinstance(items, int) or items < 1):
        raise EvalInputError(
            f"items must be an integer >= 1 (or None for every sample), got {items!r}"
        )
    if max_depth is not None and (
        isinstance(max_depth, bool)
        or not isinstance(max_depth, (int, float))
        or not math.isfinite(max_depth)
        or max_depth <= 0
    ):
        raise EvalInputError(
            f"max_depth must be a finite number > 0 (or None for no cap), got {max_depth!r}"
        )
    if not units or any(u not in UNITS for u in units):
        raise EvalInputError(f"units must be a non-empty selection of {UNITS}, got {tuple(units)}")
    if alignment not in ALIGNMENTS:
        raise EvalInputError(f"alignment must be one of {ALIGNMENTS}, got {alignment!r}")


def evaluate_checkpoints(
    checkpoints: list[Path],
    out: str | Path | None = None,
    *,
    overrides: tuple[str, ...] = (),
    alignment: Alignment = "none",
    max_depth: float | None = None,
    items: int | None = None,
    units: tuple[str, ...] = UNITS,
    device: str | None = None,
    split: str = "val",
) -> list[dict]:
    """Evaluate each checkpoint on its run's validation sets (``split="val"``) or on the same
    datasets' ``test`` splits (``split="test"``, :func:`mvdepth.validation.build_val_sets`);
    returns the result rows of these files with these settings (one per file, dataset and
    units: ``checkpoint``, ``step``, ``split``, ``dataset``, ``units``, ``samples``, the
    metrics). ``out``: default :func:`eval_dir` of the first file and ``split``.

    The study's test endpoint of one run, say::

        rows = evaluate_checkpoints([run / "model.safetensors"], split="test")
        l1 = {r["dataset"]: r["l1"] for r in rows if r["units"] == "normalised"}

    Rows already in ``out/results.jsonl`` for the same file content
    (:func:`mvdepth.runs.file_fingerprint`) and settings (split, alignment, depth cap, items,
    config overrides) are not recomputed (resume), except rows of no evaluated sample; anything
    else is. The tables are rewritten at the end from the rows of the files as they are now.

    Raises (all :class:`~mvdepth.errors.UserError`): :class:`EvalInputError` for bad settings,
    a missing file, a ``test`` split of a dataset without one (naming it) or when every file
    failed to load (an unreadable one among others is skipped with a warning);
    ``ModelMismatchError`` for a file of another model;
    :class:`NothingEvaluatedError` when no sample was evaluated; :class:`EvalLockedError` while
    another evaluation writes ``out``; ``ConfigError`` for bad overrides.
    """
    check_settings(alignment=alignment, max_depth=max_depth, items=items, units=units, split=split)
    files = list(dict.fromkeys(Path(c).resolve() for c in checkpoints))  # one row set per file
    if not files:
        raise EvalInputError("no checkpoint or weights file to evaluate")
    for path in files:
        if not path.is_file():
            raise EvalInputError(f"{path}: no such checkpoint or weights file")
    out = eval_dir(files[0], split) if out is None else Path(out)
    with _locked(out):
        return _evaluate(
            files, out, overrides=tuple(overrides), alignment=alignment, max_depth=max_depth,
            items=items, units=tuple(units), device=device, split=split,
        )  # fmt: skip


@contextmanager
def _locked(out: Path) -> Iterator[None]:
    """Hold ``<out>/.lock`` for the block: two evaluators appending to one ``results.jsonl``
    would each write every row (the table would show it twice)."""
    from mvdepth.runs import RunLock, RunLockedError

    out.mkdir(parents=True, exist_ok=True)
    lock = RunLock(out)
    try:
        lock.acquire()
    except RunLockedError:
        holder = lock.path.read_text().strip() or "an unknown process"
        raise EvalLockedError(
            f"{out} is being written by another evaluation ({holder}, lock {lock.path}); wait "
            "for it to finish or use another --out"
        ) from None
    try:
        yield
    finally:
        lock.release()


def _evaluate(
    files: list[Path],
    out: Path,
    *,
    overrides: tuple[str, ...],
    alignment: Alignment,
    max_depth: float | None,
    items: int | None,
    units: tuple[str, ...],
    device: str | None,
    split: str = "val",
) -> list[dict]:
    """:func:`evaluate_checkpoints` on resolved, existing ``files`` while holding ``out``."""
    from mvdepth.runs import CorruptCheckpointError, file_fingerprint

    results = out / "results.jsonl"
    settings = _settings(alignment, max_depth, items, overrides, split)
    fingerprints = {str(f): file_fingerprint(f) for f in files}
    stored = _read_rows(results)

    def current(row: dict) -> bool:
        """A row of one of ``files`` as it is now, with these settings."""
        fingerprint = fingerprints.get(row.get("checkpoint"))
        return row.get("settings") == settings and row.get("fingerprint") == fingerprint

    previous = [r for r in stored.values() if current(r)]
    # Rows of no evaluated sample (data unreadable, or none asked for) are never served again:
    # the data may be readable now.
    unevaluated = {r["checkpoint"] for r in previous if "dataset" in r and not r.get("samples")}
    complete = {r["checkpoint"] for r in previous if r.get("complete")} - unevaluated
    done = {
        (r["checkpoint"], r["dataset"], r["units"])
        for r in previous
        if "dataset" in r and r.get("samples")
    }
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    autocast = nullcontext
    if device.type == "cuda":
        autocast = lambda: torch.autocast("cuda", dtype=torch.bfloat16)  # noqa: E731
    todo = [f for f in files if str(f) not in complete]
    failed: dict[str, str] = {}
    for path in tqdm(todo, desc="checkpoints", unit="ckpt", disable=len(todo) < 2):
        key = str(path)
        try:
            model, cfg, step = _load(path, overrides)
        except CorruptCheckpointError as error:  # named, skipped, tried again next time
            warnings.warn(f"{error}: not evaluated", stacklevel=3)
            failed[key] = " ".join(str(error).split())
            continue
        # Compared before its rows are written: a merged table row is then always backed by
        # the comparison recorded in the rows.
        final_check = final_weights_check(path) if path.suffix == ".safetensors" else None
        model = model.to(device)
        try:
            val_sets = build_val_sets(cfg, items, split)
        except NoTestFoldError as error:
            raise EvalInputError(f"{path}: {error}; --split test cannot evaluate it") from None
        if not val_sets:
            raise EvalInputError(f"{path}: its config has no data.val sets to evaluate")
        mean_depth = _mean_depth(path)  # one read per checkpoint, not per set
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
                    "split": split,
                    "dataset": name,
                    "units": unit,
                    "samples": means[unit].count,
                    "empty_samples": means[unit].empty,
                    "excluded_samples": means[unit].excluded,
                    **means[unit].means(),
                    "settings": settings,
                    "fingerprint": fingerprints[key],
                    **({"final_check": final_check} if final_check is not None else {}),
                }  # fmt: skip
                for unit in missing
            ]
            _append(results, rows, stored)
        marker = {"checkpoint": key, "complete": True, "split": split, "settings": settings,
                  "fingerprint": fingerprints[key]}  # fmt: skip
        _append(results, [marker], stored)
    if len(failed) == len(files):
        raise EvalInputError(
            f"no file could be evaluated ({len(files)} tried): " + "; ".join(failed.values())
        )
    _compact(results, stored)
    rows = [r for r in stored.values() if current(r) and "dataset" in r and r["units"] in units]
    if not any(r.get("samples") for r in rows):
        raise NothingEvaluatedError(_nothing_evaluated(rows, split))
    write_tables(rows, out)
    return rows


def _nothing_evaluated(rows: list[dict], split: str = "val") -> str:
    """The message of :class:`NothingEvaluatedError`: each set with its ``0 of N``."""
    sets = {}
    for row in rows:
        sets.setdefault(row["dataset"], _samples(row))
    listed = ", ".join(f"{name}: {samples} samples" for name, samples in sorted(sets.items()))
    which = "validation set" if split == "val" else f"{split} set"
    return (
        f"no sample was evaluated: every {which} is empty or unreadable "
        f"({listed or 'no set'}); check the sets' data (data.val.<i>.root), their items "
        "(data.val.<i>.items, --items) and --max-depth"
    )


def _load(path: Path, overrides: tuple[str, ...]):
    """:func:`mvdepth.runs.load_model`: an unreadable file stays a ``CorruptCheckpointError``
    (skippable), a file of another model is a ``ModelMismatchError`` (the evaluation fails), a
    weights file without a config (no ``config.yaml`` beside it, none embedded) an
    :class:`EvalInputError`."""
    from mvdepth import runs

    try:
        return runs.load_model(path, overrides)
    except FileNotFoundError as error:
        if error.errno is not None:  # a file the OS did not find: its own message names it
            raise
        # The loader's own message, e.g. a weights file without a config.
        raise EvalInputError(" ".join(str(error).split())) from error


def _mean_depth(path: Path) -> float | None:
    """:func:`mvdepth.runs.training_mean_depth`, ``None`` (no baseline row) when the checkpoint
    it reads is unreadable: the model itself was loaded, so it is still evaluated."""
    from mvdepth.runs import training_mean_depth

    try:
        return training_mean_depth(path)
    except (UserError, OSError, RuntimeError, EOFError) as error:
        warnings.warn(f"{path}: no training mean depth ({error}); no baseline row", stacklevel=3)
        return None


def final_weights_check(weights: str | Path) -> dict | None:
    """Whether a run's ``model.safetensors`` holds the trained weights of the run's newest
    checkpoint, by content: every tensor of the checkpoint's ``model`` (the trainable weights)
    must equal the safetensors' tensor of that name in dtype, shape and values, and the
    checkpoint's stored step must be the step of its name. Only those tensors are read from the
    safetensors; the first difference ends the comparison.

    Returns ``None`` for a file outside a run folder or a run without checkpoints, else what
    was compared: ``checkpoint`` (resolved path), its ``fingerprint`` and ``step``, the number
    of ``tensors`` compared, ``equal`` and, when not, what ``differs``."""
    from safetensors import safe_open

    from mvdepth.runs import RunDir, checkpoint_step, file_fingerprint, read_checkpoint

    weights = Path(weights).resolve()
    run = RunDir.of(weights)
    saved = run.list_checkpoints()
    if weights != run.model.resolve() or not saved:
        return None
    newest = saved[-1]
    record = {
        "checkpoint": str(newest.resolve()), "fingerprint": file_fingerprint(newest),
        "step": checkpoint_step(newest), "tensors": 0, "equal": False, "differs": None,
    }  # fmt: skip
    try:
        state = read_checkpoint(newest, mmap=True)  # the optimiser state is never read
    except UserError as error:  # unreadable or refused: nothing shows it equal
        record["differs"] = f"the checkpoint is unreadable ({' '.join(str(error).split())})"
        return record
    if int(state["step"]) != record["step"]:
        record["differs"] = f"the checkpoint holds step {state['step']}"
        return record
    with safe_open(str(weights), framework="pt") as f:
        names = set(f.keys())
        for name, tensor in state["model"].items():
            record["tensors"] += 1
            if name not in names:
                record["differs"] = f"{name} (not in the safetensors)"
                break
            other = f.get_tensor(name)
            if other.dtype != tensor.dtype or other.shape != tensor.shape:
                record["differs"] = f"{name} (dtype or shape)"
                break
            if not torch.equal(other, tensor):
                record["differs"] = f"{name} (values)"
                break
    record["equal"] = record["differs"] is None
    return record


# --- results.jsonl: one row per identity -------------------------------------------------------


def _identity(row: dict) -> str:
    """What a row is of: the file (path and fingerprint), the settings, and the dataset and
    units (or the "complete" marker); rows of other tools are their own identity."""
    if "checkpoint" not in row:
        return json.dumps(row, sort_keys=True)
    what = [row.get("dataset"), row.get("units")] if "dataset" in row else ["complete"]
    return json.dumps(
        [row["checkpoint"], row.get("fingerprint"), row.get("settings"), *what], sort_keys=True
    )


def _read_rows(path: Path) -> dict[str, dict]:
    """The rows of ``path`` by :func:`_identity`, in file order, the last of each identity
    kept (a re-evaluation replaces its rows); paths resolved (relative ones of older rows
    against the working directory), rows from before the ``split`` key given ``"val"`` (the
    only split then), lines that are not JSON objects dropped."""
    rows: dict[str, dict] = {}
    for row in read_jsonl(path):
        if not isinstance(row, dict):
            continue
        if isinstance(row.get("checkpoint"), str):
            row["checkpoint"] = str(Path(row["checkpoint"]).resolve())
            row.setdefault("split", "val")
        rows.pop(identity := _identity(row), None)  # the newest copy goes last
        rows[identity] = row
    return rows


def _append(path: Path, rows: list[dict], stored: dict[str, dict]) -> None:
    """Append ``rows`` to ``path`` (kept if the process dies next) and to ``stored``."""
    try:
        append_jsonl(path, rows)
    except OSError as error:
        if error.filename is None and error.errno is not None:  # a full disk: name the file
            raise OSError(error.errno, error.strerror or str(error), str(path)) from error
        raise
    for row in rows:
        stored.pop(identity := _identity(row), None)
        stored[identity] = row


def _compact(path: Path, stored: dict[str, dict]) -> None:
    """Rewrite ``path`` with one row per identity (atomically) where it has more: duplicates
    left by an older version, torn lines, replaced rows."""
    text = "".join(json.dumps(row) + "\n" for row in stored.values())
    if not path.is_file() or path.read_text() != text:
        write_text_atomic(path, text)


COLUMNS = (
    "checkpoint", "step", "pe", "split", "dataset", "units", "samples", "empty_samples",
    "excluded_samples",
) + METRICS  # fmt: skip


def _format(value) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return "" if value is None else str(value)


BASELINE = "predicting the training mean depth"
"""The row of the constant predictor any model must beat (normalised tables, L1 only)."""


def markdown_tables(rows: list[dict]) -> str:
    """One Markdown table per (split, dataset, units), validation first: a row per checkpoint,
    a column per metric, and
    at the normalised scale a last row for :data:`BASELINE` (the last checkpoint's, whose
    training statistics are the run's). A ``model.safetensors`` whose rows record that it holds
    the trained weights of a checkpoint in the table (``final_check``,
    :func:`final_weights_check`: compared by content, same fingerprint and step) is shown as
    that checkpoint's row, "(= final weights)"; otherwise both rows are shown."""
    parts = []
    groups = {(_split(r) != "val", _split(r), r["dataset"], r["units"]) for r in rows}
    for _, split, dataset, unit in sorted(groups):
        group = sorted(
            (
                r
                for r in rows
                if _split(r) == split and r["dataset"] == dataset and r["units"] == unit
            ),
            key=lambda r: (r["step"] is None, r["step"] or 0, r["checkpoint"]),
        )
        group, finals = _merge_final_weights(group)
        scale = "normalised scale" if unit == "normalised" else "dataset units"
        if split != "val":  # validation titles are as they always were
            scale += f", {split} split"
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


def _split(row: dict) -> str:
    """A row's split: ``val`` for rows from before the key."""
    return row.get("split", "val")


def _samples(row: dict) -> str:
    """``evaluated of total``: samples without valid pixels or unreadable are not evaluated."""
    total = row["samples"] + row.get("empty_samples", 0) + row.get("excluded_samples", 0)
    return f"{row['samples']} of {total}"


def _merge_final_weights(group: list[dict]) -> tuple[list[dict], set[str]]:
    """Drop each ``model.safetensors`` row whose ``final_check`` found it equal to a
    checkpoint whose row (same fingerprint and step) is in ``group``; returns the rows kept
    and the checkpoints that stand for the final weights. Rows without a comparison (from
    before it was recorded) are never merged."""
    checkpoints = {r["checkpoint"]: r for r in group}
    kept, finals = [], set()
    for row in group:
        check = row.get("final_check")
        twin = checkpoints.get(check["checkpoint"]) if check and check.get("equal") else None
        if (
            twin is not None
            and twin.get("fingerprint") == check.get("fingerprint")
            and twin.get("step") == check.get("step")
        ):
            finals.add(twin["checkpoint"])
            continue
        kept.append(row)
    return kept, finals


def _label(row: dict, finals: set[str]) -> str:
    name = Path(row["checkpoint"]).name
    return f"{name} (= final weights)" if row["checkpoint"] in finals else name


def write_tables(rows: list[dict], out: Path) -> None:
    """``results.md``, ``results.csv`` and ``results.json`` in ``out`` (each written atomically)."""
    rows = sorted(
        ({"split": _split(r), **r} for r in rows),
        key=lambda r: (
            r["split"] != "val", r["split"], r["dataset"], r["units"], r["step"] or 0,
            r["checkpoint"],
        ),
    )  # fmt: skip
    write_text_atomic(out / "results.md", markdown_tables(rows))
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COLUMNS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    write_text_atomic(out / "results.csv", buffer.getvalue())
    write_text_atomic(out / "results.json", json.dumps(rows, indent=1) + "\n")
