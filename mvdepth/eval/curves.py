"""Validation curves of training runs, compared across positional encodings (the paper's figure).

Each run directory (written by :mod:`mvdepth.train.trainer`) holds ``config.yaml`` (``pe.name``,
``seed``, ``name``) and ``metrics.jsonl``, whose validation rows carry ``val/<dataset>/<metric>``.
Per dataset and PE, every run's curve is EMA-smoothed (decay per ``per`` iterations, so
irregularly spaced validations are weighted by the iterations between them), the seeds are
restricted to the steps they all share, and their mean and standard deviation are plotted::

    runs = load_runs(["runs/paper_depth"])  # a parent folder expands to the runs below it
    plot_pe_curves(runs, out="figures/pe_curves")  # figures/pe_curves.png and .pdf
    print(summary_table(runs))
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from omegaconf import OmegaConf

from mvdepth.runs import RunDir
from mvdepth.utils.io import read_jsonl

METRIC_LABELS = {"l1": "L1 (normalised scale)"}
"""Y-axis wording per metric (``validation <label>``); other metrics are named as they are."""


@dataclass(eq=False)
class Run:
    """One training run: its directory, PE, seed, experiment name and validation curves.

    ``curves[dataset][metric]`` is ``(steps, values)``: float arrays, steps strictly
    increasing (a step logged twice, e.g. re-run after a resume, keeps its last value).
    """

    path: Path
    pe: str
    seed: int
    name: str
    curves: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]


class Aggregate(NamedTuple):
    """One PE's smoothed curve over seeds: mean and standard deviation (``ddof=1``; zeros for a
    single seed) at the ``steps`` all its runs share."""

    steps: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    n_seeds: int


# --- loading ----------------------------------------------------------------------------------


def _run_dirs(path: Path) -> list[Path]:
    """``path`` itself if it is a run directory, else every run directory below it."""
    run = RunDir(path)
    if run.metrics.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such run directory")
    if run.config.is_file():
        raise FileNotFoundError(f"{path}: run directory without {run.metrics.name}")
    found = sorted({p.parent for p in path.rglob(run.metrics.name)})
    if not found:
        raise FileNotFoundError(f"{path}: no {run.metrics.name} in or below it")
    for config in sorted(path.rglob(run.config.name)):
        if not any(d == config.parent or d in config.parents for d in found):
            warnings.warn(
                f"{config.parent}: config.yaml without metrics.jsonl, skipped", stacklevel=3
            )
    return found


def _read_config(run_dir: Path) -> tuple[str, int, str]:
    """``(pe.name, seed, name)`` from a run's ``config.yaml``."""
    path = RunDir(run_dir).config
    if not path.is_file():
        raise FileNotFoundError(f"{run_dir}: run directory without config.yaml")
    try:
        cfg = OmegaConf.load(path)
        values = [OmegaConf.select(cfg, key) for key in ("pe.name", "seed", "name")]
    except Exception as error:  # YAML and interpolation errors: name the file
        raise ValueError(f"{path}: unreadable config ({error})") from error
    missing = [k for k, v in zip(("pe.name", "seed", "name"), values, strict=True) if v is None]
    if missing:
        raise ValueError(f"{path}: missing {', '.join(missing)}")
    pe, seed, name = values
    return str(pe), int(seed), str(name)


def _read_curves(path: Path) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """``{dataset: {metric: (steps, values)}}`` from the ``val/<dataset>/<metric>`` entries."""
    points: dict[str, dict[str, dict[float, float]]] = {}
    for row in read_jsonl(path):
        for key, value in row.items():
            parts = key.split("/", 2)
            if len(parts) == 3 and parts[0] == "val" and "step" in row:
                curve = points.setdefault(parts[1], {}).setdefault(parts[2], {})
                curve[float(row["step"])] = float(value)  # a re-logged step keeps its last value
    return {
        dataset: {
            metric: (np.array(sorted(curve)), np.array([curve[s] for s in sorted(curve)]))
            for metric, curve in metrics.items()
        }
        for dataset, metrics in points.items()
    }


def _check_unique(runs: Sequence[Run]) -> None:
    seen: dict[tuple[str, int], Path] = {}
    for run in runs:
        other = seen.setdefault((run.pe, run.seed), run.path)
        if other != run.path:
            raise ValueError(
                f"duplicate (pe, seed) = ({run.pe!r}, {run.seed}): {other} and {run.path}"
            )


def load_runs(paths: Sequence[str | Path]) -> list[Run]:
    """The runs at ``paths``: run directories, or folders whose run directories (any directory
    with a ``metrics.jsonl``) lie below them. Raises naming the path for a run directory without
    ``metrics.jsonl`` or ``config.yaml`` and for two runs with the same ``(pe, seed)``."""
    run_dirs: list[Path] = []
    for path in paths:
        for run_dir in _run_dirs(Path(path)):
            if run_dir.resolve() not in {d.resolve() for d in run_dirs}:
                run_dirs.append(run_dir)
    runs = []
    for run_dir in run_dirs:
        pe, seed, name = _read_config(run_dir)
        runs.append(Run(run_dir, pe, seed, name, _read_curves(RunDir(run_dir).metrics)))
    _check_unique(runs)
    return runs


# --- smoothing and aggregation ----------------------------------------------------------------


def ema(steps: np.ndarray, values: np.ndarray, decay: float, per: float = 1000) -> np.ndarray:
    """Bias-corrected exponential moving average with ``decay`` per ``per`` iterations, for
    irregular steps: ``m_i = d_i m_{i-1} + (1 - d_i) v_i`` and ``w_i = d_i w_{i-1} + (1 - d_i)``
    from ``m = w = 0``, returning ``m_i / w_i``, with ``d_i = decay ** ((s_i - s_{i-1}) / per)``
    (``d_0 = d_1``). The first point is the first value and no point is a prior: an early
    untrained value weighs as much as any other of its age. ``decay=0`` returns the values."""
    steps, values = np.asarray(steps, dtype=float), np.asarray(values, dtype=float)
    if steps.ndim != 1 or steps.shape != values.shape:
        raise ValueError(f"steps {steps.shape} and values {values.shape}: need equal 1-D shapes")
    if not 0 <= decay < 1:
        raise ValueError(f"decay must be in [0, 1), got {decay}")
    if per <= 0:
        raise ValueError(f"per must be positive, got {per}")
    if np.any(np.diff(steps) <= 0):
        raise ValueError("steps must be strictly increasing")
    if decay == 0 or len(values) < 2:
        return values.copy()
    weights = decay ** (np.diff(steps) / per)
    weights = np.concatenate([weights[:1], weights])
    out = np.empty_like(values)
    mean = norm = 0.0
    for i, (d, value) in enumerate(zip(weights, values, strict=True)):
        mean = d * mean + (1 - d) * value
        norm = d * norm + (1 - d)
        out[i] = mean / norm
    return out


PAPER_RUN = 240_000
"""Iterations of the paper's depth runs, whose curves use 0.95 per 1k iterations."""


def relative_ema_per(runs: Sequence[Run], paper_per: float = 1000) -> float:
    """The paper's smoothing at the runs' own length: ``paper_per`` iterations scaled by the
    last step over :data:`PAPER_RUN` (a 3k-step run smooths over 12.5-step units, a 240k one
    over 1k), so a short run is not averaged over most of its length."""
    last = max(
        (float(steps[-1]) for run in runs for m in run.curves.values() for steps, _ in m.values()
         if len(steps)),
        default=PAPER_RUN,
    )  # fmt: skip
    return paper_per * max(last, 1.0) / PAPER_RUN


def _describe(run: Run, steps: np.ndarray) -> str:
    if steps.size == 0:
        return f"{run.path} (no points)"
    return f"{run.path} ({steps.size} steps, {steps[0]:g}-{steps[-1]:g})"


def aggregate(
    runs: Sequence[Run],
    dataset: str,
    metric: str = "l1",
    decay: float = 0.95,
    per: float = 1000,
) -> dict[str, Aggregate]:
    """Per PE (sorted by name): the seeds' EMA-smoothed curves of ``val/<dataset>/<metric>``
    combined on the steps they all share. PEs without this curve in any run are left out.

    Warns if the runs of a PE have different steps (the common ones are used); raises if they
    share none, or if no run has the curve at all."""
    key = f"val/{dataset}/{metric}"
    empty = (np.zeros(0), np.zeros(0))
    by_pe: dict[str, list[Run]] = {}
    for run in sorted(runs, key=lambda r: (r.pe, r.seed)):
        by_pe.setdefault(run.pe, []).append(run)
    result = {}
    for pe, group in by_pe.items():
        curves = [run.curves.get(dataset, {}).get(metric, empty) for run in group]
        if all(steps.size == 0 for steps, _ in curves):
            continue
        common = functools.reduce(np.intersect1d, [steps for steps, _ in curves])
        described = "; ".join(_describe(r, s) for r, (s, _) in zip(group, curves, strict=True))
        if common.size == 0:
            raise ValueError(f"runs of PE {pe!r} share no steps of {key}: {described}")
        if any(steps.size != common.size for steps, _ in curves):
            warnings.warn(
                f"runs of PE {pe!r} have different steps of {key}; using the {common.size} "
                f"steps they share: {described}",
                stacklevel=2,
            )
        smoothed = np.stack(
            [ema(steps, values, decay, per)[np.isin(steps, common)] for steps, values in curves]
        )
        std = smoothed.std(axis=0, ddof=1) if len(group) > 1 else np.zeros(common.size)
        result[pe] = Aggregate(common, smoothed.mean(axis=0), std, len(group))
    if not result:
        raise ValueError(
            f"no validation rows for {key} in any of: {', '.join(str(r.path) for r in runs)}"
        )
    return result


def validation_datasets(
    runs: Sequence[Run], metric: str = "l1", datasets: Sequence[str] | None = None
) -> list[str]:
    """The datasets to show: ``datasets`` in its order (checked), else every dataset with
    ``metric`` in some run, sorted. Raises naming a run that has no ``metric`` at all."""
    if not runs:
        raise ValueError("no runs")
    for run in runs:
        if not any(metric in metrics for metrics in run.curves.values()):
            present = sorted({m for metrics in run.curves.values() for m in metrics})
            raise ValueError(
                f"{run.path}: no validation rows for metric {metric!r} (val/<dataset>/{metric}); "
                f"its validation metrics: {', '.join(present) or 'none'}"
            )
    available = sorted(
        {d for run in runs for d, metrics in run.curves.items() if metric in metrics}
    )
    if datasets is None:
        return available
    unknown = [d for d in datasets if d not in available]
    if unknown:
        raise ValueError(
            f"no {metric!r} validation rows for {', '.join(unknown)}; "
            f"available: {', '.join(available)}"
        )
    return list(datasets)


def summary_table(
    runs: Sequence[Run],
    metric: str = "l1",
    decay: float = 0.95,
    per: float = 1000,
    datasets: Sequence[str] | None = None,
) -> str:
    """A Markdown table: per PE and dataset, the last smoothed value, mean ± std over seeds
    (the mean alone for one seed), with the number of seeds and the step."""
    names = validation_datasets(runs, metric, datasets)
    results = {d: aggregate(runs, d, metric, decay, per) for d in names}
    lines = [
        f"| PE | {' | '.join(names)} |",
        "|" + " --- |" * (len(names) + 1),
    ]
    for pe in sorted({run.pe for run in runs}):
        cells = []
        for name in names:
            agg = results[name].get(pe)
            if agg is None:
                cells.append("–")
                continue
            # One seed has no spread: a "± 0.0000" would read as a measured one.
            spread = f" ± {agg.std[-1]:.4f}" if agg.n_seeds > 1 else ""
            cells.append(f"{agg.mean[-1]:.4f}{spread} (n={agg.n_seeds}, step {agg.steps[-1]:g})")
        lines.append(f"| {pe} | {' | '.join(cells)} |")
    return "\n".join(lines)


# --- the figure -------------------------------------------------------------------------------


def _output_paths(out: str | Path) -> list[Path]:
    """``out.png`` and ``out.pdf`` (a ``.png``/``.pdf`` suffix on ``out`` is dropped)."""
    base = Path(out)
    if base.suffix.lower() in (".png", ".pdf"):
        base = base.with_suffix("")
    return [base.with_name(base.name + suffix) for suffix in (".png", ".pdf")]


def mean_depth_floor(runs: Sequence[Run], dataset: str) -> float | None:
    """The L1 any model must beat on ``dataset``: predicting the training mean depth everywhere
    (the trainer logs it as ``val/<dataset>/mean_depth_l1`` beside each validation L1), at each
    run's last validation, averaged over runs; ``None`` when no run logged it."""
    last = [
        values[-1]
        for run in runs
        for _, values in [run.curves.get(dataset, {}).get("mean_depth_l1", ((), ()))]
        if len(values)
    ]
    return float(np.mean(last)) if last else None


def pe_colours(pes: Sequence[str]) -> dict[str, str]:
    """A colour per PE (hex): matplotlib's tab10 for up to 10, tab20 for up to 20 (an ablation
    grid's 16 encodings stay distinct), repeating beyond."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    palette = colormaps["tab10" if len(pes) <= 10 else "tab20"]
    return {pe: to_hex(palette(i % palette.N)) for i, pe in enumerate(pes)}


def plot_pe_curves(
    runs: Sequence[Run | str | Path],
    out: str | Path = "figures/pe_curves",
    metric: str = "l1",
    ema: float = 0.95,
    ema_per: float = 1000,
    datasets: Sequence[str] | None = None,
) -> list[Path]:
    """One panel per validation dataset, one line per PE (mean over seeds of the EMA-smoothed
    curves over the faint raw means, ±1 std shaded when there are several seeds) and, for the
    L1, a dashed line at the L1 of predicting the training mean depth (the axis then ends at
    1.6 times it, so one diverging seed does not squash the others); ``runs`` are
    :class:`Run` objects or paths for :func:`load_runs`. Writes and returns ``out.png``
    (150 dpi) and ``out.pdf``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.ticker import EngFormatter

    loaded = [r for r in runs if isinstance(r, Run)]
    loaded += load_runs([r for r in runs if not isinstance(r, Run)])
    _check_unique(loaded)
    names = validation_datasets(loaded, metric, datasets)
    colours = pe_colours(sorted({r.pe for r in loaded}))
    # Tall enough for the legend (one line per PE and the mean depth) beside the panels.
    height = max(3.6, 0.22 * (len(colours) + 2) + 0.4)
    fig = Figure(figsize=(4.2 * len(names) + 1.6, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(names), squeeze=False)[0]
    baseline_drawn = False
    for ax, name in zip(axes, names, strict=True):
        raw = aggregate(loaded, name, metric, 0.0, ema_per) if ema else {}
        for pe, agg in aggregate(loaded, name, metric, ema, ema_per).items():
            if pe in raw:  # the measured points beneath the smoothed line
                ax.plot(raw[pe].steps, raw[pe].mean, color=colours[pe], linewidth=0.6,
                        alpha=0.35, marker="o", markersize=2)  # fmt: skip
            ax.plot(agg.steps, agg.mean, color=colours[pe], linewidth=1.6)
            if agg.n_seeds > 1:
                low, high = agg.mean - agg.std, agg.mean + agg.std
                ax.fill_between(agg.steps, low, high, color=colours[pe], alpha=0.2, linewidth=0)
        floor = mean_depth_floor(loaded, name) if metric == "l1" else None
        if floor is not None:
            ax.axhline(floor, color="0.4", linestyle="--", linewidth=1.0)
            baseline_drawn = True
            # A diverging seed would squash every curve: the axis ends at 1.6x the floor (a
            # curve beyond it runs off the top, visibly).
            ax.set_ylim(0, 1.6 * floor)
        ax.set(title=name, xlabel="iteration")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))
        ax.grid(alpha=0.3)
    axes[0].set_ylabel(f"validation {METRIC_LABELS.get(metric, metric)}")
    handles = [Line2D([], [], color=c, linewidth=1.6) for c in colours.values()]
    labels = list(colours)
    if baseline_drawn:
        handles.append(Line2D([], [], color="0.4", linestyle="--", linewidth=1.0))
        labels.append("mean depth")
    fig.legend(handles, labels, loc="outside right upper", title="PE")
    paths = _output_paths(out)
    paths[0].parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(paths[0], dpi=150)
    fig.savefig(paths[1])
    return paths


__all__ = [
    "METRIC_LABELS",
    "Aggregate",
    "pe_colours",
    "Run",
    "aggregate",
    "ema",
    "load_runs",
    "plot_pe_curves",
    "relative_ema_per",
    "summary_table",
    "validation_datasets",
]
