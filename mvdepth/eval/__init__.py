"""Evaluation: depth metrics, validation of checkpoints into tables (``mvdepth-eval``)."""

from mvdepth.eval.evaluate import UNITS, evaluate_checkpoints, evaluate_dataset
from mvdepth.eval.metrics import ALIGNMENTS, METRICS, MetricMeans, alignment_scale, depth_metrics

__all__ = [
    "ALIGNMENTS",
    "METRICS",
    "UNITS",
    "MetricMeans",
    "alignment_scale",
    "depth_metrics",
    "evaluate_checkpoints",
    "evaluate_dataset",
]
