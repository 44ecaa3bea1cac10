"""Index the datasets of a training config once (resumable: run it again after an
interruption) and report the skipped scenes.

python tools/build_index.py experiment=paper_depth                 # every dataset it reads
python tools/build_index.py experiment=paper_depth --only co3d     # one of them
python tools/build_index.py data=paper data.train.0.root=/data/co3d --only co3d

The arguments are mvdepth-train's overrides (one Hydra composition, mvdepth.config.compose): the
datasets, roots and options are the config's ``data.train`` and ``data.val`` entries. The index
goes to ``--cache-dir`` (default ``$MVDEPTH_CACHE`` or ``~/.cache/mvdepth``), where training finds
it; the dataset roots are only read.
"""

from __future__ import annotations

import argparse
import logging

from mvdepth.config import compose
from mvdepth.data import build_dataset, configured_datasets
from mvdepth.data.index import index_path
from mvdepth.utils.cli import one_line_errors


@one_line_errors("build_index")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument(
        "overrides", nargs="*", help="config overrides, e.g. experiment=paper_depth"
    )
    parser.add_argument("--only", nargs="+", metavar="DATASET", help="index only these datasets")
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--show-skipped", type=int, default=20, help="skipped scenes to list")
    args = parser.parse_intermixed_args(argv)
    logging.basicConfig(level=logging.ERROR)  # the summary below lists the skipped scenes
    try:
        datasets = configured_datasets(compose(args.overrides), args.only)
    except ValueError as error:
        raise SystemExit(f"build_index: {error}") from None
    if not datasets:
        raise SystemExit(
            "build_index: the config reads no dataset files (try experiment=paper_depth)"
        )
    failed = []
    for name, root, options in datasets:
        try:
            dataset = build_dataset(
                name, root, "all", num_views=2, image_size=(518, 518), cache_dir=args.cache_dir,
                **options,
            )  # fmt: skip
        except (FileNotFoundError, ValueError) as error:
            print(f"{name}: not indexed: {error}")
            failed.append(name)
            continue
        index = dataset.full_index
        path = index_path(dataset.name, dataset.root, dataset.index_options(), args.cache_dir)
        frames = int(index.offsets[-1])
        print(f"{dataset.name}: {len(index):,} scenes, {frames:,} frames -> {path}")
        if index.skipped:
            print(f"skipped {len(index.skipped):,} scenes:")
            for scene, reason in list(index.skipped.items())[: args.show_skipped]:
                print(f"  {scene}: {reason}")
    if failed:
        raise SystemExit(f"build_index: {len(failed)} dataset(s) not indexed: {failed}")


if __name__ == "__main__":
    main()
