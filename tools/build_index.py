"""Index a dataset once (resumable; run it again after an interruption), report skipped scenes.

python tools/build_index.py --dataset co3d --root /data/co3d
python tools/build_index.py --dataset arkitscenes --root /data/arkitscenes/3dod --option layout=3dod
python tools/build_index.py --dataset co3d --root /data/co3d --option categories=all

Options are the dataset class's keyword arguments (values parsed as JSON when they can be).
The index goes to ``--cache-dir`` (default ``$MVDEPTH_CACHE`` or ``~/.cache/mvdepth``), where
``build_dataset`` finds it; the dataset root is only read.
"""

from __future__ import annotations

import argparse
import json
import logging

from mvdepth.data import LOADERS, build_dataset
from mvdepth.data.index import index_path


def parse_options(pairs: list[str]) -> dict:
    options = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--option needs key=value, got {pair!r}")
        try:
            options[key] = json.loads(value)
        except json.JSONDecodeError:
            options[key] = value
    return options


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--dataset", required=True, choices=sorted(LOADERS))
    parser.add_argument("--root", required=True)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--option", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--show-skipped", type=int, default=20, help="skipped scenes to list")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)  # the summary below lists the skipped scenes
    dataset = build_dataset(
        args.dataset, args.root, "all", num_views=2, image_size=(518, 518),
        cache_dir=args.cache_dir, **parse_options(args.option),
    )  # fmt: skip
    index = dataset.full_index
    path = index_path(dataset.name, dataset.root, dataset.index_options(), args.cache_dir)
    frames = int(index.offsets[-1])
    print(f"{dataset.name}: {len(index):,} scenes, {frames:,} frames -> {path}")
    if index.skipped:
        print(f"skipped {len(index.skipped):,} scenes:")
        for scene, reason in list(index.skipped.items())[: args.show_skipped]:
            print(f"  {scene}: {reason}")


if __name__ == "__main__":
    main()
