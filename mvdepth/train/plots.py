"""Training curves from a run's ``metrics.jsonl`` (written next to it as ``curves.png``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mvdepth.utils.io import read_jsonl


def loss_axis(ax, losses: np.ndarray) -> None:
    """A y axis with at least three labelled ticks for any range of losses: linear within one
    decade, else logarithmic with ticks at 1, 2 and 5 of each decade."""
    import matplotlib.ticker as ticker

    positive = np.asarray(losses)[np.asarray(losses) > 0]
    if not len(positive) or positive.max() / positive.min() < 10:
        ax.yaxis.set_major_locator(ticker.MaxNLocator(nbins=6))
        return
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_formatter(ticker.NullFormatter())


def plot_curves(metrics: str | Path, out: str | Path) -> Path:
    """Training loss (raw and smoothed) and, per validation set, the normalised-scale L1 with
    the predict-the-mean-depth baseline; saved as a PNG at ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_jsonl(metrics)
    train = [(r["step"], r["train/loss"]) for r in rows if "train/loss" in r]
    val_keys = sorted({k for r in rows for k in r if k.startswith("val/") and k.endswith("/l1")})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    if train:
        steps, losses = np.array(train).T
        axes[0].plot(steps, losses, color="0.75", linewidth=0.8, label="loss")
        width = max(1, len(losses) // 20)
        if len(losses) > width:
            smooth = np.convolve(losses, np.ones(width) / width, mode="valid")
            axes[0].plot(steps[width - 1 :], smooth, color="C0", label=f"mean of {width} logs")
        loss_axis(axes[0], losses)
    axes[0].set(title="training loss (L1 + gradient)", xlabel="step")
    axes[0].legend()
    for i, key in enumerate(val_keys):
        name = key[len("val/") : -len("/l1")]
        points = [(r["step"], r[key]) for r in rows if key in r]
        base = [(r["step"], r[f"val/{name}/mean_depth_l1"]) for r in rows if key in r]
        axes[1].plot(*np.array(points).T, "o-", color=f"C{i}", label=f"{name}: model")
        axes[1].plot(*np.array(base).T, "--", color=f"C{i}", label=f"{name}: training mean depth")
    axes[1].set(title="validation L1 (normalised scale)", xlabel="step")
    if val_keys:
        axes[1].legend()
    out = Path(out)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
