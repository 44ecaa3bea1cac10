"""``mvdepth-predict``: posed images -> per-view depth, confidence and a fused point cloud.

mvdepth-predict runs/demo/dppe_dual-seed0 --images photos/ --cameras sparse/0 --out pred/
mvdepth-predict model.safetensors --images photos/ --cameras transforms.json --out pred/
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from mvdepth.export.cameras import CameraFormatError
from mvdepth.export.pointcloud import EmptyCloudError
from mvdepth.export.predict import (
    PredictInputError,
    load_posed_views,
    predict_depth,
    write_prediction,
)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mvdepth-predict", description=__doc__.split("\n")[0])
    parser.add_argument("model", type=Path, help="run directory, checkpoint or model.safetensors")
    parser.add_argument("overrides", nargs="*", help="config changes, e.g. model.backbone.weights=")
    parser.add_argument("--images", type=Path, required=True, help="folder of the images")
    parser.add_argument(
        "--cameras", type=Path, required=True,
        help="COLMAP sparse model folder, nerfstudio transforms.json or mvdepth camera JSON",
    )  # fmt: skip
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--width", type=int, default=518, help="model input width (VGGT: 518)")
    parser.add_argument(
        "--confidence-percentile", type=float, default=30.0,
        help="drop cloud points below this percentile of confidence (0 keeps all)",
    )  # fmt: skip
    parser.add_argument("--voxel-size", type=float, help="voxel down-sampling, in camera units")
    parser.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda if available)")
    args = parser.parse_intermixed_args(argv)

    from mvdepth.runs import load_model

    try:
        views = load_posed_views(args.cameras, args.images)
    except (CameraFormatError, PredictInputError) as error:
        raise SystemExit(f"mvdepth-predict: {error}") from None
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    model, _, _ = load_model(args.model, args.overrides)
    model = model.to(device)
    print(f"{len(views)} views from {args.images} with cameras {args.cameras}")
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.type == "cuda"):
        prediction = predict_depth(model, views, width=args.width, device=device)
    try:
        paths = write_prediction(
            prediction, args.out, confidence_percentile=args.confidence_percentile,
            voxel_size=args.voxel_size,
        )  # fmt: skip
    except EmptyCloudError as error:
        raise SystemExit(f"mvdepth-predict: {error}") from None
    print(f"depth maps: {args.out}/depth/ (.npy float32 in camera units, .png), confidence:")
    print(f"{args.out}/confidence/; point cloud: " + ", ".join(str(p) for p in paths.values()))


if __name__ == "__main__":
    main()
