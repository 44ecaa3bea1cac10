"""Evaluation: checkpoints into tables (``mvdepth-eval``), the PE studies and the paper-style
comparison curves (``tools/plot_curves.py``); the metrics are :mod:`mvdepth.metrics`, the
validation sets :mod:`mvdepth.validation`."""

from mvdepth.eval.curves import aggregate, ema, load_runs, plot_pe_curves
from mvdepth.eval.evaluate import evaluate_checkpoints

__all__ = [
    "aggregate",
    "ema",
    "evaluate_checkpoints",
    "load_runs",
    "plot_pe_curves",
]
