"""Where trained models get the depth scale: their scale errors against the cameras' turn.

    python tools/scale_errors.py runs/study_small/prope-seed0 runs/study_small/rope-seed0

For each run (a run directory, a checkpoint or a model.safetensors) on each of its validation
sets: the L1 as predicted and after rescaling each sample to its target's median (the shape
alone), the mean and std of the per-sample log scale error, the std of the residuals of the
cameras' rotation line on the same samples, how much of those residuals the model's errors keep
(1: it reads the scale off the turn, 0: it corrects them), how much of the scale the turn tells
it misses (0: none, 1: camera-blind) and the std of its scale errors that neither explains. See
:mod:`mvdepth.eval.scale`. A Markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvdepth.eval.scale import scale_errors
from mvdepth.runs import load_model
from mvdepth.utils.cli import one_line_errors
from mvdepth.utils.markdown import markdown_table
from mvdepth.validation import build_val_sets


@one_line_errors("scale_errors")
def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run directories or weights files")
    parser.add_argument("--items", type=int, help="at most this many samples per validation set")
    args = parser.parse_args()
    rows = []
    for run in args.runs:
        model, cfg, step = load_model(run)
        for label, (dataset, count) in build_val_sets(cfg, args.items).items():
            s = scale_errors(model, dataset, range(count), progress=f"{run.name} {label}").summary()
            rows.append([
                str(run), "final" if step is None else step, label, s["samples"], f"{s['l1']:.4f}",
                f"{s['scene_aligned_l1']:.4f}", f"{s['log_error_mean']:+.3f}",
                f"{s['log_error_std']:.3f}", f"{s['rotation_residual_std']:.3f}",
                f"{s['residual_kept']:.2f}", f"{s['turn_missed']:.2f}", f"{s['unexplained']:.3f}",
            ])  # fmt: skip
    headers = [
        "run", "step", "val set", "samples", "L1", "scene-aligned L1", "mean log error",
        "std log error", "std rotation residual", "residual kept", "turn missed",
        "unexplained std",
    ]  # fmt: skip
    print(markdown_table(headers, rows))


if __name__ == "__main__":
    main()
