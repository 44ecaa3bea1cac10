"""Export a dataset sample's ground truth as a point cloud (PLY, GLB with frusta, preview PNG),
in the dataset's own world frame and units, to check a loader by eye; or, with --colmap, as a
posed project for mvdepth-predict.

python tools/export_sample.py --dataset synthetic --out samples/synthetic
python tools/export_sample.py --dataset co3d --root /data/co3d --split val --index 3 --out s/
python tools/export_sample.py --colmap sample/     # the synthetic scene as a user's project

--colmap OUT writes what a user's COLMAP project looks like: OUT/images/<name>.png,
OUT/sparse/0/{cameras,images,points3D}.txt (a COLMAP text model: PINHOLE cameras, the poses in
the dataset's world frame and units, and real 3D points of the scene sampled from the true
depth, without tracks) and the ground truth OUT/depth/<name>.npy (float32 z-depth in the
cameras' units, 0 where no surface), the folder mvdepth-predict --depth-gt reads. The scene
comes from the test split unless --split says otherwise: training validates on the val split,
so the sample is a scene no run was tuned on.

mvdepth-predict RUN --images sample/images --cameras sample/sparse/0 --out pred/ \\
    --depth-gt sample/depth
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from mvdepth.data import DATASETS, build_dataset
from mvdepth.data.synthetic import TRAJECTORIES
from mvdepth.export.cameras import PosedImage, write_colmap_text
from mvdepth.export.pointcloud import export_cloud, sample_cloud
from mvdepth.geometry import denormalize_extrinsics
from mvdepth.utils.cli import one_line_errors
from mvdepth.utils.io import atomic_path, write_bytes_atomic

COLMAP_POINTS = 5_000
"""How many of the scene's surface points (sampled from the true depth, a fixed seed) the
--colmap model's points3D.txt holds."""


def image_name(index: int) -> str:
    """The file name of the ``index``-th view in a --colmap project."""
    return f"view_{index:03d}.png"


def write_colmap_project(item: dict, extrinsics, out: Path, points: int = COLMAP_POINTS) -> dict:
    """A dataset ``item`` (world-to-camera ``extrinsics (S, 4, 4)`` in its own world frame) as
    a COLMAP project under ``out`` (see the module docstring). Returns the paths written:
    ``images`` (a list), ``sparse`` (the model folder) and ``depth`` (a list)."""
    cloud = sample_cloud(item)
    rng = np.random.default_rng(0)
    keep = np.sort(rng.choice(len(cloud), min(points, len(cloud)), replace=False))
    posed, images, depths = [], [], []
    for i in range(len(extrinsics)):
        name = image_name(i)
        rgb = (item["images"][i].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        ok, data = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
        if not ok:
            raise RuntimeError(f"could not encode {name}")
        images.append(write_bytes_atomic(out / "images" / name, data.tobytes()))
        depth = item["depths"][i].double().numpy() * item["scale"]
        depth = np.where(item["valid"][i].numpy(), depth, 0.0).astype(np.float32)
        with atomic_path(out / "depth" / f"{name}.npy") as tmp, open(tmp, "wb") as f:
            np.save(f, depth)
        depths.append(out / "depth" / f"{name}.npy")
        posed.append(
            PosedImage(
                name,
                extrinsics[i].numpy(),
                item["intrinsics"][i].double().numpy(),
                tuple(depth.shape),
            )
        )
    sparse = out / "sparse" / "0"
    write_colmap_text(sparse, posed, cloud.points[keep], cloud.colors[keep])
    return {"images": images, "sparse": sparse, "depth": depths}


@one_line_errors("export_sample")
def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n")[0],
        epilog=__doc__,
        formatter_class=argparse.RawTextHelpFormatter,
    )
    parser.add_argument("--dataset", choices=DATASETS, default="synthetic")
    parser.add_argument("--root", help="dataset root (not for synthetic)")
    parser.add_argument(
        "--split", choices=("train", "val", "test", "all"),
        help="default: test with --colmap (a scene no training run validates on), else val",
    )  # fmt: skip
    parser.add_argument(
        "--trajectory", choices=(*TRAJECTORIES, "mixed"),
        help="synthetic only: the camera path (default: mixed, one mode drawn per scene)",
    )  # fmt: skip
    parser.add_argument("--index", type=int, default=0)
    parser.add_argument("--views", type=int, default=4)
    parser.add_argument("--size", type=int, nargs=2, default=(392, 518), metavar=("H", "W"))
    parser.add_argument("--voxel-size", type=float, help="voxel down-sampling, dataset units")
    parser.add_argument("--out", type=Path, help="folder of the ground-truth cloud files")
    parser.add_argument(
        "--colmap", type=Path, metavar="OUT",
        help="write the sample as a COLMAP project: OUT/images, OUT/sparse/0, OUT/depth",
    )  # fmt: skip
    args = parser.parse_args()
    if args.out is None and args.colmap is None:
        parser.error("give --out, --colmap or both")
    if args.trajectory is not None and args.dataset != "synthetic":
        parser.error(f"--trajectory is for --dataset synthetic, not {args.dataset}")
    options = {} if args.trajectory is None else {"trajectory": args.trajectory}
    split = args.split or ("test" if args.colmap is not None else "val")
    dataset = build_dataset(
        args.dataset, args.root, split, num_views=args.views, image_size=tuple(args.size),
        **options,
    )  # fmt: skip
    item = dataset[args.index]
    extrinsics = denormalize_extrinsics(
        item["extrinsics"].double(), item["reference_extrinsics"], item["scale"]
    )
    if args.out is not None:
        paths = export_cloud(
            sample_cloud(item), args.out, extrinsics=extrinsics, intrinsics=item["intrinsics"],
            image_sizes=[tuple(args.size)] * args.views, voxel_size=args.voxel_size,
            stem=f"{args.dataset}-{args.index}",
        )  # fmt: skip
        print(f"{item['scene']} frames {item['frames']}:", ", ".join(map(str, paths.values())))
    if args.colmap is not None:
        written = write_colmap_project(item, extrinsics, args.colmap)
        print(
            f"{item['scene']}: {len(written['images'])} images in {args.colmap}/images, "
            f"COLMAP model {written['sparse']}, true depth in {args.colmap}/depth"
        )


if __name__ == "__main__":
    main()
