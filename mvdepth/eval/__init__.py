"""Evaluation: checkpoints into tables (``mvdepth-eval``), the PE studies, the paper-style
comparison curves (``tools/plot_curves.py``) and a model's scale errors against the cameras'
turn (``tools/scale_errors.py``); the metrics are :mod:`mvdepth.metrics`, the validation sets
:mod:`mvdepth.validation`."""

from mvdepth.eval.curves import aggregate, ema, load_runs, plot_pe_curves
from mvdepth.eval.evaluate import evaluate_checkpoints
from mvdepth.eval.scale import scale_errors

__all__ = [
    "aggregate",
    "ema",
    "evaluate_checkpoints",
    "load_runs",
    "plot_pe_curves",
    "scale_errors",
]
