"""Plot validation curves per PE (mean ± std over seeds, EMA-smoothed) and print the last values.

One panel per validation dataset, one line per pe.name over its faint raw points; writes
<out>.png and <out>.pdf and prints a Markdown table of the last smoothed value per PE and
dataset (the bias-corrected EMA at the last point, so with --ema 0 the last raw value).

python tools/plot_curves.py runs/paper_depth
python tools/plot_curves.py runs/paper_depth/rope-seed* runs/paper_depth/dppe_dual-seed* \\
    --metric absrel --datasets megasynth co3d --out figures/absrel --ema 0
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvdepth.eval.curves import load_runs, plot_pe_curves, relative_ema_per, summary_table
from mvdepth.utils.cli import one_line_errors


@one_line_errors("plot_curves")
def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run directories or folders of them")
    parser.add_argument("--out", type=Path, default=Path("figures/pe_curves"),
                        help="output path without suffix (.png and .pdf are written)")  # fmt: skip
    parser.add_argument("--metric", default="l1", help="val/<dataset>/<metric> (default: l1)")
    parser.add_argument("--ema", type=float, default=0.95,
                        help="EMA decay per --ema-per iterations; 0: no smoothing")  # fmt: skip
    parser.add_argument(
        "--ema-per", default="auto",
        help="iterations per decay step; auto (default): the paper's 1k scaled to the runs' "
        "length over its 240k, so short runs are not averaged over most of their length",
    )  # fmt: skip
    parser.add_argument("--datasets", nargs="+", help="panels in this order (default: all, sorted)")
    args = parser.parse_args()
    try:
        runs = load_runs(args.runs)
        per = relative_ema_per(runs) if args.ema_per == "auto" else float(args.ema_per)
        table = summary_table(runs, args.metric, args.ema, per, args.datasets)
        paths = plot_pe_curves(runs, args.out, args.metric, args.ema, per, args.datasets)
    except (FileNotFoundError, ValueError) as error:
        raise SystemExit(f"error: {error}") from None
    print(f"{len(runs)} runs, metric {args.metric}, EMA {args.ema} per {per:g} iterations")
    print(table)
    print("wrote " + ", ".join(str(p) for p in paths))


if __name__ == "__main__":
    main()
