"""``mvdepth-view``: look at a prediction, a run's validation sample or a dataset sample in 3D.

mvdepth-view pred/                                # a mvdepth-predict --out folder
mvdepth-view --run runs/demo/dppe_dual-seed0      # prediction | ground truth, side by side
mvdepth-view --dataset synthetic --index 2        # a dataset sample's ground truth

Serves on 127.0.0.1 (this machine only) and prints the URL; --host 0.0.0.0 shares it on the
network (open it by this machine's name or IP address). Only the viewer's own page may connect:
a request naming another host (DNS rebinding) or a WebSocket from another site's page is
refused. A port forward must keep the port (ssh -L 8080:localhost:8080). Ctrl-C stops it.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from mvdepth.export.viewer import MAX_POINTS_PER_VIEW, Scene, Viewer, write_sheets
from mvdepth.utils.cli import bounded_int, one_line_errors


def load_scenes(args: argparse.Namespace) -> list[Scene]:
    """The scenes the arguments name: a prediction folder's, a run's sample (prediction and
    ground truth) or a dataset sample's ground truth."""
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


def build_parser() -> argparse.ArgumentParser:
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
    parser.add_argument(
        "--index", type=bounded_int(0), default=0, help="sample index (--run, --dataset)"
    )
    parser.add_argument("--views", type=bounded_int(1), default=4, help="views of a dataset sample")
    parser.add_argument(
        "--size", type=bounded_int(1), nargs=2, default=(392, 518), metavar=("H", "W")
    )
    parser.add_argument(
        "--host", default="127.0.0.1",
        help="bind address (default: loopback, this machine only; 0.0.0.0: the network)",
    )  # fmt: skip
    parser.add_argument(
        "--port", type=bounded_int(1, 65535), default=8080,
        help="first port to try (1-65535; the next free one if taken)",
    )  # fmt: skip
    parser.add_argument(
        "--max-points", type=bounded_int(1), default=MAX_POINTS_PER_VIEW, help="per view"
    )
    parser.add_argument(
        "--sheets", type=Path,
        help="with --run: also write a contact sheet per view (image | depth | confidence | "
        "error vs ground truth) into this folder",
    )  # fmt: skip
    return parser


@one_line_errors("mvdepth-view")
def main(argv: list[str] | None = None) -> None:
    """Run ``mvdepth-view``: serve the scenes until Ctrl-C. A user error (a missing folder, a bad
    file, a host or port it cannot serve on) ends in one line ``mvdepth-view: <message>`` and
    exit status 2; a bad argument in argparse's usage error (status 2 too). Ctrl-C while
    serving stops it with status 0."""
    parser = build_parser()
    args = parser.parse_args(argv)
    sources = [args.prediction is not None, args.run is not None, args.dataset is not None]
    if sum(sources) != 1:
        parser.error("give one of: a prediction folder, --run or --dataset")
    if args.sheets is not None and args.run is None:
        parser.error("--sheets needs --run (a prediction with its ground truth)")
    scenes = load_scenes(args)
    if args.sheets is not None:
        for path in write_sheets(scenes[0], scenes[1], args.sheets):
            print(f"contact sheet: {path}")
    viewer = Viewer(scenes, host=args.host, port=args.port, max_points=args.max_points)
    try:
        print(f"mvdepth-view: open {viewer.url} in a browser (Ctrl-C stops)", flush=True)
        if viewer.network_url is not None:
            print(f"mvdepth-view: on the network: {viewer.network_url}", flush=True)
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:  # Ctrl-C is how the viewer is meant to stop: status 0
        pass
    finally:
        viewer.close()


if __name__ == "__main__":
    main()
