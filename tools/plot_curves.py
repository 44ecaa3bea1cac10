"""Plot validation curves per PE (mean ± std over seeds, EMA-smoothed) and print the last values.

One panel per validation dataset, one line per pe.name; writes <out>.png and <out>.pdf and
prints a Markdown table of the last smoothed value per PE and dataset.

python tools/plot_curves.py runs/paper_depth
python tools/plot_curves.py runs/paper_depth/rope-seed* runs/paper_depth/dppe_dual-seed* \\
    --metric absrel --datasets megasynth co3d --out figures/absrel --ema 0
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvdepth.eval.curves import load_runs, plot_pe_curves, summary_table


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
    parser.add_argument("--ema-per", type=float, default=1000, help="iterations per decay step")
    parser.add_argument("--datasets", nargs="+", help="panels in this order (default: all, sorted)")
    args = parser.parse_args()
    try:
        runs = load_runs(args.runs)
        table = summary_table(runs, args.metric, args.ema, args.ema_per, args.datasets)
        paths = plot_pe_curves(runs, args.out, args.metric, args.ema, args.ema_per, args.datasets)
    except (FileNotFoundError, ValueError) as error:
        raise SystemExit(f"error: {error}") from None
    print(f"{len(runs)} runs, metric {args.metric}, EMA {args.ema} per {args.ema_per:g} iterations")
    print(table)
    print("wrote " + ", ".join(str(p) for p in paths))


if __name__ == "__main__":
    main()
