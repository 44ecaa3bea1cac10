"""``mvdepth-view``: look at a prediction, a run's validation sample or a dataset sample in 3D.

mvdepth-view pred/                                # a mvdepth-predict --out folder
mvdepth-view --run runs/demo/dppe_dual-seed0      # prediction | ground truth, side by side
mvdepth-view --dataset synthetic --index 2        # a dataset sample's ground truth

Serves on 127.0.0.1 (this machine only) and prints the URL; --host 0.0.0.0 shares it on the
network. Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from mvdepth.export.viewer import MAX_POINTS_PER_VIEW, Viewer, write_sheets


def load_scenes(args: argparse.Namespace) -> list:
    from mvdepth.export import viewer

    if args.prediction is not None:
        return [viewer.prediction_scene(args.prediction)]
    if args.run is not None:
        return viewer.run_sample_scenes(args.run, args.index)
    return [
        viewer.dataset_scene(
            args.dataset, args.root, args.split, args.index, args.views, tuple(args.size)
        )
    ]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="mvdepth-view",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("prediction", nargs="?", type=Path, help="a mvdepth-predict output folder")
    parser.add_argument("--run", type=Path, help="a run directory: its validation sample --index")
    parser.add_argument("--dataset", help="a dataset name: its sample --index (ground truth)")
    parser.add_argument("--root", help="the dataset root (not for synthetic)")
    parser.add_argument("--split", default="val")
    parser.add_argument("--index", type=int, default=0, help="sample index (--run, --dataset)")
    parser.add_argument("--views", type=int, default=4, help="views of a dataset sample")
    parser.add_argument("--size", type=int, nargs=2, default=(392, 518), metavar=("H", "W"))
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default: loopback)")
    parser.add_argument("--port", type=int, default=8080, help="first port to try")
    parser.add_argument("--max-points", type=int, default=MAX_POINTS_PER_VIEW, help="per view")
    parser.add_argument(
        "--sheets", type=Path,
        help="with --run: also write a contact sheet per view (image | depth | confidence | "
        "error vs ground truth) into this folder",
    )  # fmt: skip
    args = parser.parse_args(argv)
    sources = [args.prediction is not None, args.run is not None, args.dataset is not None]
    if sum(sources) != 1:
        parser.error("give one of: a prediction folder, --run or --dataset")
    try:
        scenes = load_scenes(args)
    except (FileNotFoundError, ValueError) as error:
        raise SystemExit(f"mvdepth-view: {error}") from None
    if args.sheets is not None:
        if args.run is None:
            parser.error("--sheets needs --run (a prediction with its ground truth)")
        for path in write_sheets(scenes[0], scenes[1], args.sheets):
            print(f"contact sheet: {path}")
    viewer = Viewer(scenes, host=args.host, port=args.port, max_points=args.max_points)
    print(f"mvdepth-view: open {viewer.url} in a browser (Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        viewer.close()


if __name__ == "__main__":
    main()
