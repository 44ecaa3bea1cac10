"""Evaluation: depth metrics, validation of checkpoints into tables (``mvdepth-eval``), and the
paper-style PE comparison curves (``tools/plot_curves.py``)."""

from mvdepth.eval.curves import aggregate, ema, load_runs, plot_pe_curves
from mvdepth.eval.evaluate import UNITS, evaluate_checkpoints, evaluate_dataset
from mvdepth.eval.metrics import ALIGNMENTS, METRICS, MetricMeans, alignment_scale, depth_metrics

__all__ = [
    "ALIGNMENTS",
    "METRICS",
    "UNITS",
    "MetricMeans",
    "aggregate",
    "alignment_scale",
    "depth_metrics",
    "ema",
    "evaluate_checkpoints",
    "evaluate_dataset",
    "load_runs",
    "plot_pe_curves",
]
