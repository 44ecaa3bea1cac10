"""Write the fixed evaluation splits under datasets/<name>/<split>.json.

CO3D and MegaSynth: 2,000 random scenes (fixed seed) with fixed frame ids, so every evaluation
sees identical inputs; the loaders then hold these scenes out of ``train``. ``--split test``
draws the held-out test fold the same way, from the scenes that ``val.json`` does not name
(and a later ``val`` draw avoids ``test.json``'s), so the folds are disjoint. ARKitScenes: the
official Validation fold, from the data (with fixed frames) or from the official CSV alone; it
has no test fold.

python tools/make_splits.py --dataset co3d --root /data/co3d
python tools/make_splits.py --dataset co3d --root /data/co3d --split test --seed 1
python tools/make_splits.py --dataset megasynth --root /data/megasynth
python tools/make_splits.py --dataset arkitscenes --root /data/arkitscenes/3dod
python tools/make_splits.py --dataset arkitscenes --csv 3dod_train_val_splits.csv
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from mvdepth.data import LOADERS, build_dataset
from mvdepth.data.base import SPLITS_DIR, read_split_file
from mvdepth.data.splits import arkitscenes_official_split, sample_split, write_split
from mvdepth.utils.cli import one_line_errors


@one_line_errors("make_splits")
def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--dataset", required=True, choices=["co3d", "megasynth", "arkitscenes"])
    parser.add_argument("--root", help="the dataset root (indexed on first use)")
    parser.add_argument("--csv", help="ARKitScenes only: the official *_train_val_splits.csv")
    parser.add_argument("--split", default="val", choices=["val", "test"], help="the fold")
    parser.add_argument("--num-scenes", type=int, default=2000)
    parser.add_argument("--num-views", type=int, default=24, help="frames fixed per scene")
    parser.add_argument("--sampling", default="random", choices=["random", "window", "overlap"])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument(
        "--out", type=Path, default=SPLITS_DIR, help="folder of <dataset>/<split>.json"
    )
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    if args.split == "test" and LOADERS[args.dataset].no_test_fold:
        raise SystemExit(
            f"--split test: {args.dataset} has no test fold ({LOADERS[args.dataset].no_test_fold})"
        )
    if args.dataset == "arkitscenes" and args.csv:
        content = arkitscenes_official_split(args.csv)
    elif args.root is None:
        raise SystemExit("--root is required (or --csv for arkitscenes)")
    else:
        # ARKitScenes: every capture of the official Validation fold; others: a random draw.
        split, count = ("val", None) if args.dataset == "arkitscenes" else ("all", args.num_scenes)
        dataset = build_dataset(
            args.dataset, args.root, split, num_views=args.num_views, image_size=(518, 518),
            sampling=args.sampling, cache_dir=args.cache_dir, split_file=None,
            splits_dir=args.out / "none",  # never read the split being written
        )  # fmt: skip
        other = args.out / args.dataset / ("test.json" if args.split == "val" else "val.json")
        if other.exists():
            exclude = [s["scene"] for s in read_split_file(other)["scenes"]]
        else:
            exclude = []
            print(f"note: no {other}; a later draw of that fold will avoid this one's scenes")
        content = sample_split(
            dataset, count, args.num_views, args.seed, split=args.split, exclude=exclude
        )
    path = args.out / args.dataset / f"{args.split}.json"
    write_split(content, path)
    print(f"{len(content['scenes']):,} scenes -> {path}")


if __name__ == "__main__":
    main()
