"""``mvdepth-predict``: posed images -> per-view depth, confidence and a fused point cloud.

mvdepth-predict runs/demo/dppe_dual-seed0 --images photos/ --cameras sparse/0 --out pred/
mvdepth-predict model.safetensors --images photos/ --cameras transforms.json --out pred/
mvdepth-predict RUN --images ... --cameras ... --out ... pe=none   # overrides of the run's config

The model, PE and input width come from the run (its training width unless --width is given);
overrides change the run's stored config as in mvdepth-train. Writes prediction.json beside the
outputs: the weights used and their training step (for a run's model.safetensors, the step of
its newest checkpoint), the width, the cameras file and the views in order.

--images is a folder, or a list file of image names as the camera file names them (COLMAP
image names): each is looked up beside the list file first, else in the cameras' images folder
(<project>/images for a COLMAP model <project>/sparse/0; a JSON camera file's own folder).

The cloud files hold at most --max-points points (default 200,000; 0: all), a random subset
with a fixed seed after the confidence filter. With --depth-gt FOLDER (a ground-truth depth
<FOLDER>/<image name>.npy per view, float32 z-depth in the cameras' units, 0 where unknown, as
tools/export_sample.py --colmap writes), the prediction's depth error is printed per view and
overall (MAE and AbsRel on the pixels where the truth is finite and > 0, as predicted and after
one per-scene median scale alignment) and recorded in prediction.json under "depth_error".

python tools/export_sample.py --colmap sample/
mvdepth-predict RUN --images sample/images --cameras sample/sparse/0 --out pred/ \\
    --depth-gt sample/depth

Everything is written under --out (and the COLMAP model under --colmap-out): image a.png gives
depth/a.png.npy, depth/a.png.png, confidence/a.png.npy and sheets/a.png.png, whatever folder
or absolute path the name has (the extension stays, so a.png and a.jpg differ). Before the
model is loaded, the command refuses an --out it cannot create or write, two images with one
output, and any output that would overwrite an input (an image, the list file, a camera file).
Files already under --out (and earlier predictions' outputs) are never read as images.

A user error (a bad argument, an unreadable or corrupt image, cameras that do not fit, an
unwritable --out) ends in one line "mvdepth-predict: <message>" and exit status 2
(MVDEPTH_DEBUG=1 shows the traceback).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from mvdepth.export.cameras import PosedImage, write_colmap_text
from mvdepth.export.predict import (
    MAX_CLOUD_POINTS,
    PredictInputError,
    aspect_warning,
    cameras_facing_cloud,
    check_colmap_cameras,
    check_no_overwrite,
    check_writable,
    choose_images,
    depth_error_lines,
    depth_errors,
    depth_gt_files,
    input_files,
    input_width,
    predict_depth,
    prediction_files,
    prediction_record,
    read_views,
    write_prediction,
)
from mvdepth.utils.cli import one_line_errors
from mvdepth.utils.io import write_text_atomic

COLMAP_FILES = ("cameras.txt", "images.txt", "points3D.txt")
"""What --colmap-out writes (:func:`mvdepth.export.cameras.write_colmap_text`)."""


def ply_cloud(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The points and colours of a written PLY (the cloud as exported, after filtering)."""
    import trimesh

    cloud = trimesh.load(path)
    return np.asarray(cloud.vertices), np.asarray(cloud.colors)[:, :3]


def max_views_warning(cfg, max_views: int | None) -> str | None:
    """A warning when ``--max-views`` is above the most views the run trained with
    (``data.views[1]``), else ``None``."""
    trained = int(cfg.data.views[1])
    if max_views is None or max_views <= trained:
        return None
    return (
        f"--max-views {max_views} is above the most views this model was trained with "
        f"({trained}, data.views): its depth may be worse with more views per forward"
    )


@one_line_errors("mvdepth-predict")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="mvdepth-predict",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("model", type=Path, help="run directory, checkpoint or model.safetensors")
    parser.add_argument("overrides", nargs="*", help="config changes, e.g. pe=none")
    parser.add_argument(
        "--images", type=Path, required=True,
        help="folder of the images, or a list file of image names as the camera file names them "
        "(a subset of the cameras'), looked up beside the list file, else in the cameras' "
        "images folder (<project>/images for a COLMAP model <project>/sparse/0); files under "
        "--out are never inputs",
    )  # fmt: skip
    parser.add_argument(
        "--cameras", type=Path, required=True,
        help="COLMAP sparse model folder, nerfstudio transforms.json or mvdepth camera JSON",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, required=True,
        help="output folder: every output is written under it, named by image "
        "(a.png -> depth/a.png.npy); checked to be writable before the model is loaded",
    )  # fmt: skip
    parser.add_argument("--width", type=int, help="model input width (default: the training width)")
    parser.add_argument(
        "--confidence-percentile", type=float, default=30.0,
        help="drop cloud points below this percentile of confidence (0 keeps all)",
    )  # fmt: skip
    parser.add_argument("--voxel-size", type=float, help="voxel down-sampling, in camera units")
    parser.add_argument(
        "--max-views", type=int,
        help="views per forward (default: the most the run trained with, data.views; more warns); "
        "more views are predicted in groups of nearby cameras and fused",
    )  # fmt: skip
    parser.add_argument(
        "--max-points", type=int, default=MAX_CLOUD_POINTS,
        help=f"most points in the cloud files (default {MAX_CLOUD_POINTS:,}; 0: no cap): a "
        "random subset with a fixed seed, after the confidence filter",
    )  # fmt: skip
    parser.add_argument(
        "--depth-gt", type=Path, metavar="FOLDER",
        help="ground-truth depth <FOLDER>/<image name>.npy per view (float32, cameras' units, "
        "0 where unknown): print and record the depth error (MAE, AbsRel; also median-aligned)",
    )  # fmt: skip
    parser.add_argument(
        "--colmap-out", type=Path,
        help="also write the fused cloud and the cameras as a COLMAP text model in this folder",
    )  # fmt: skip
    parser.add_argument(
        "--skip-camera-check", action="store_true",
        help="predict even when the cameras disagree with the COLMAP model's 3D points",
    )  # fmt: skip
    parser.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda if available)")
    args = parser.parse_intermixed_args(argv)
    # Every argument and every output is checked before the model is loaded or anything is
    # computed: a mistake costs seconds, not a forward.
    if not 0 <= args.confidence_percentile < 100:
        raise PredictInputError(
            f"--confidence-percentile must be in [0, 100), got {args.confidence_percentile}"
        )
    if args.voxel_size is not None and not args.voxel_size > 0:
        raise PredictInputError(f"--voxel-size must be > 0, got {args.voxel_size}")
    if args.max_views is not None and args.max_views < 2:
        raise PredictInputError(f"--max-views must be >= 2, got {args.max_views}")
    if args.max_points < 0:
        raise PredictInputError(f"--max-points must be >= 0 (0: no cap), got {args.max_points}")
    check_writable(args.out, "--out")
    if args.colmap_out is not None:
        check_writable(args.colmap_out, "--colmap-out")
    chosen = choose_images(args.cameras, args.images, out=args.out)
    inputs = input_files(args.cameras, args.images, [path for _, path, _ in chosen])
    if args.depth_gt is not None:
        gt_files = depth_gt_files(args.depth_gt, chosen)
        inputs += list(gt_files.values())
    check_no_overwrite(prediction_files([name for name, _, _ in chosen], args.out), inputs)
    if args.colmap_out is not None:
        check_no_overwrite([args.colmap_out / f for f in COLMAP_FILES], inputs, "--colmap-out")

    from mvdepth.runs import load_model, model_file, weights_step

    # Its errors name the file (UserErrors, FileNotFoundError): one line by one_line_errors.
    weights = model_file(args.model)
    model, cfg, step = load_model(weights, args.overrides)
    if step is None:
        step = weights_step(weights)
    width, warning = input_width(cfg, args.width)
    views = read_views(chosen, args.cameras)
    for message in (warning, aspect_warning(cfg, views), max_views_warning(cfg, args.max_views)):
        if message:
            print(f"mvdepth-predict: warning: {message}", file=sys.stderr)
    check = check_colmap_cameras(args.cameras, views)
    if check is not None:
        if not check.ok and not args.skip_camera_check:
            raise PredictInputError(
                f"{args.cameras}: {check.problem()}. Fix the model, or --skip-camera-check to "
                "predict anyway"
            )
        print(
            f"cameras vs {check.count:,} COLMAP observations: {check.in_front:.0%} in front, "
            f"median reprojection error {check.reprojection_px:.2f} px"
        )
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model = model.to(device)
    max_views = args.max_views or int(cfg.data.views[1])
    print(
        f"{len(views)} views from {args.images} with cameras {args.cameras}, width {width}, "
        f"at most {max_views} per forward"
    )
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
        prediction = predict_depth(
            model, views, width=width, centres=cfg.data.centres, max_views=max_views,
            device=device,
        )  # fmt: skip
    paths = write_prediction(
        prediction, args.out, confidence_percentile=args.confidence_percentile,
        voxel_size=args.voxel_size, max_points=args.max_points, log=print,
    )  # fmt: skip
    errors = None
    if args.depth_gt is not None:
        errors = depth_errors(prediction, gt_files)
        print("\n".join(depth_error_lines(errors)))
        errors = {"ground_truth": str(args.depth_gt.resolve()), **errors}
    cloud_points, cloud_colors = ply_cloud(paths["ply"])
    if args.colmap_out is not None:
        posed = [PosedImage(v.name, v.extrinsics, v.intrinsics, v.image.shape[:2]) for v in views]
        write_colmap_text(args.colmap_out, posed, cloud_points, cloud_colors)
        print(f"COLMAP model of the cloud: {args.colmap_out}/{{cameras,images,points3D}}.txt")
    facing = cameras_facing_cloud(views, cloud_points)
    if check is None and len(views) > 1 and facing.min() < 0.5:
        worst = views[int(facing.argmin())].name
        print(
            f"mvdepth-predict: warning: camera {worst} sees only {facing.min():.0%} of the fused "
            "cloud in front of it (the others: "
            f"{np.median(facing):.0%}): its pose may be wrong (a flipped rotation or an "
            "inverted pose)",
            file=sys.stderr,
        )
    record = prediction_record(
        prediction, weights=weights, step=step, cfg=cfg, width=width, cameras=args.cameras,
        images=args.images, max_views=max_views, depth_error=errors,
        confidence_percentile=args.confidence_percentile,
    )  # fmt: skip
    write_text_atomic(args.out / "prediction.json", json.dumps(record, indent=2) + "\n")
    print(f"depth maps: {args.out}/depth/ (.npy float32 in camera units, .png), confidence:")
    print(f"{args.out}/confidence/; point cloud: " + ", ".join(str(p) for p in paths.values()))
    print(f"what was predicted with: {args.out}/prediction.json")


if __name__ == "__main__":
    main()
