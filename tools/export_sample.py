"""Export a dataset sample's ground truth as a point cloud (PLY, GLB with frusta, preview PNG),
in the dataset's own world frame and units, to check a loader by eye.

python tools/export_sample.py --dataset synthetic --out samples/synthetic
python tools/export_sample.py --dataset co3d --root /data/co3d --split val --index 3 --out s/
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvdepth.data import DATASETS, build_dataset
from mvdepth.export.pointcloud import export_cloud, sample_cloud
from mvdepth.geometry import denormalize_extrinsics
from mvdepth.utils.cli import one_line_errors


@one_line_errors("export_sample")
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", choices=DATASETS, required=True)
    parser.add_argument("--root", help="dataset root (not for synthetic)")
    parser.add_argument("--split", default="val", choices=("train", "val", "test", "all"))
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--size", type=int, nargs=2, default=(392, 518), metavar=("H", "W"))
    parser.add_argument("--voxel-size", type=float, help="voxel down-sampling, dataset units")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    dataset = build_dataset(
        args.dataset, args.root, args.split, num_views=args.views, image_size=tuple(args.size)
    )
    item = dataset[args.index]
    extrinsics = denormalize_extrinsics(
        item["extrinsics"].double(), item["reference_extrinsics"], item["scale"]
    )
    paths = export_cloud(
        sample_cloud(item), args.out, extrinsics=extrinsics, intrinsics=item["intrinsics"],
        image_sizes=[tuple(args.size)] * args.views, voxel_size=args.voxel_size,
        stem=f"{args.dataset}-{args.index}",
    )  # fmt: skip
    print(f"{item['scene']} frames {item['frames']}:", ", ".join(str(p) for p in paths.values()))


if __name__ == "__main__":
    main()
