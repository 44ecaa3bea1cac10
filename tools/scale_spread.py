"""How much of the synthetic setting's normalised depth only the cameras can tell.

    python tools/scale_spread.py                      # orbit, fixed vs varied baseline
    python tools/scale_spread.py --trajectories orbit pan dolly truck random --samples 200
    python tools/scale_spread.py --trajectories lookat --baselines 0.05:1.0   # S2's precondition

For each trajectory and baseline range, over ``--samples`` validation samples of the study's
views and size: the std of log(normalisation factor / mean scene depth) and the L1 of the
camera-blind constant predictors, of an oracle that knows each sample's scale but not its shape,
and how much of the scale the cameras' relative rotations alone explain (R^2 and the L1 of a
per-sample constant fitted on them), and the L1 of the setting's mean layout (a per-pixel median
of depth / median depth over ``--layout-samples`` training samples, seed 0) times each sample's
own scale and times the rotation line's: what a model gets from the cameras and a layout that
ignores the images. See :mod:`mvdepth.data.statistics`. A Markdown table.

``--baselines`` takes one or more ranges, each ``low:high`` (``0.05:1.0`` is one range, the
study's) or a single value (a fixed baseline); given, it replaces the default pair.
"""

from __future__ import annotations

import argparse

from mvdepth.data.statistics import depth_scale_statistics, mean_layout
from mvdepth.data.synthetic import SyntheticDataset
from mvdepth.utils.cli import one_line_errors
from mvdepth.utils.markdown import markdown_table


def _range(text: str) -> tuple[float, float]:
    low, _, high = text.partition(":")
    return float(low), float(high or low)


@one_line_errors("scale_spread")
def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--trajectories", nargs="+", default=["orbit"])
    parser.add_argument(
        "--baselines", nargs="+", type=_range, default=[(0.3, 0.3), (0.05, 1.0)],
        help="relative baseline ranges, each low:high (a single value: fixed)",
    )  # fmt: skip
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--size", type=int, nargs=2, default=(112, 112), metavar=("H", "W"))
    parser.add_argument("--seed", type=int, default=1, help="dataset seed (1: the val split's)")
    parser.add_argument("--layout-samples", type=int, default=300,
                        help="training samples (seed 0) for the mean layout; 0: none")  # fmt: skip
    args = parser.parse_args()
    rows = []
    for trajectory in args.trajectories:
        for baseline in args.baselines:
            common = dict(trajectory=trajectory, baseline=baseline, fov_degrees=(50, 70))
            size = tuple(args.size)
            dataset = SyntheticDataset(
                args.views, size, seed=args.seed, length=args.samples, **common
            )
            layout = None
            if args.layout_samples:
                training = SyntheticDataset(
                    args.views, size, seed=0, length=args.layout_samples, **common
                )
                layout = mean_layout(training, range(args.layout_samples), progress=True)
            stats = depth_scale_statistics(dataset, range(args.samples), True, layout)
            both = ("layout_oracle_l1", "layout_rotation_l1")
            layouts = [f"{stats[k]:.3f}" if k in stats else "-" for k in both]
            rows.append([
                trajectory, f"{baseline[0]:g}-{baseline[1]:g}", stats["samples"],
                f"{stats['log_spread']:.3f}", f"{stats['log_range']:.2f}",
                f"{stats['mean_depth']:.3f}", f"{stats['mean_depth_l1']:.3f}",
                f"{stats['median_depth_l1']:.3f}", f"{stats['scale_oracle_l1']:.3f}",
                f"{stats['rotation_r2']:.2f}", f"{stats['rotation_fit_l1']:.3f}", *layouts,
            ])  # fmt: skip
    headers = [
        "trajectory", "baseline", "samples", "std log(factor/depth)", "5-95% width",
        "mean depth", "mean-depth L1", "median-depth L1", "scale-oracle L1", "rotation R^2",
        "rotation-fit L1", "layout x oracle L1", "layout x rotation L1",
    ]  # fmt: skip
    print(markdown_table(headers, rows))


if __name__ == "__main__":
    main()
