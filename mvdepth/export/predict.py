"""Posed multi-view depth on your own images (``mvdepth-predict``).

Images plus known cameras (COLMAP, nerfstudio or mvdepth's JSON, see
:mod:`mvdepth.export.cameras`) -> per-view depth at the original resolution, in the units of the
given cameras, its confidence, and a fused point cloud in the cameras' world frame.

The model sees the scene as it was trained: all views resized to one shape of width ``width``
(by default the run's training width, :func:`input_width`) and a height that is a multiple of
14, each view's intrinsics rescaled exactly (:func:`mvdepth.geometry.resize_intrinsics`, so an
aspect change of a few pixels is absorbed by ``fx != fy``), and the cameras normalised
(:func:`mvdepth.geometry.normalize_scene`). Its depth is scaled back to the input's units and
resized to each image's own size bilinearly (z-depth does not change under image resizing).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor
from tqdm.auto import tqdm

from mvdepth.data.index import BadSample
from mvdepth.data.readers import read_rgb
from mvdepth.data.transforms import View, resize, target_shape
from mvdepth.errors import UserError
from mvdepth.export.cameras import (
    CameraCheck,
    PosedImage,
    check_cameras,
    read_cameras,
    read_colmap_observations,
)
from mvdepth.export.pointcloud import (
    cloud_from_depth,
    export_cloud,
    filter_confidence,
    merge_clouds,
)
from mvdepth.geometry import PATCH_SIZE, normalize_scene

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
WIDTH_TOLERANCE = 2.0
"""How far (a factor either way) the input width may be from the training width before
:func:`input_width` warns: a model predicts depth well only near the scale it learnt."""


class PredictInputError(UserError, ValueError):
    """Images and cameras do not fit together."""


def output_stem(name: str) -> Path:
    """Where a view's outputs go, relative to ``--out`` and without a suffix: view ``name``'s
    depth is ``<out>/depth/<output_stem(name)>.npy`` (the one home of this mapping; the viewer
    reads predictions back through it)."""
    return Path(name).with_suffix("")


def input_width(cfg, width: int | None = None) -> tuple[int, str | None]:
    """``(width, warning)``: the model input width for a run's config ``cfg``, the training
    width ``data.image_width`` unless ``width`` is given; the warning (else ``None``) says when
    ``width`` is more than :data:`WIDTH_TOLERANCE` times off the training width. Raises
    :class:`PredictInputError` for a width that is not a positive multiple of the patch size."""
    trained = int(cfg.data.image_width)
    if width is None:
        return trained, None
    if width < PATCH_SIZE or width % PATCH_SIZE:
        raise PredictInputError(f"--width must be a positive multiple of {PATCH_SIZE}, got {width}")
    ratio = max(width / trained, trained / width)
    if ratio <= WIDTH_TOLERANCE:
        return width, None
    return width, (
        f"--width {width} is {ratio:.1f}x off the width this model was trained at ({trained}, "
        "data.image_width): its depth is likely to be off in scale and detail"
    )


def aspect_warning(cfg, views: list[PosedView]) -> str | None:
    """A warning when the views' aspect (height / width, the first view's: all are resized to
    its shape) is outside the range the run trained on (``data.aspects``), else ``None``."""
    height, width = views[0].image.shape[:2]
    low, high = (float(a) for a in cfg.data.aspects)
    if low - 1e-6 <= height / width <= high + 1e-6:
        return None
    return (
        f"the images' aspect (height / width) {height / width:.2f} is outside the range this "
        f"model was trained on ({low:g}-{high:g}, data.aspects)"
    )


@dataclass
class PosedView:
    """An image ``(H, W, 3)`` uint8 RGB with its camera (see :class:`PosedImage`)."""

    name: str
    image: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray


def load_posed_views(cameras: str | Path, images: str | Path) -> list[PosedView]:
    """Pair each chosen image with its camera from ``cameras``.

    ``images`` is a folder (every image file under it is used) or a list file (one image name
    per line as the camera file names it, relative to the list file's folder; ``#`` comments
    and blank lines skipped). The camera file may describe more images than are chosen (a few
    photos of a large COLMAP model): those are left out. Raises :class:`PredictInputError`
    naming the files for a chosen image without a camera, a listed image that is missing, or an
    image whose size is not its camera's.
    """
    images = Path(images)
    if images.is_file():
        root = images.parent
        names = [
            line.strip()
            for line in images.read_text().splitlines()
            if line.strip() and not line.strip().startswith("#")
        ]
        files = {name: root / name for name in names}
        absent = [name for name, f in files.items() if not f.is_file()]
        if absent:
            raise PredictInputError(
                f"{len(absent)} image(s) listed in {images} are not under {root}: {absent[:5]}"
            )
    elif images.is_dir():
        files = {
            f.relative_to(images).as_posix(): f
            for f in sorted(images.rglob("*"))
            if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()
        }
    else:
        raise PredictInputError(f"images {images} is neither a folder nor a list file")
    posed = {p.name: p for p in read_cameras(cameras)}
    without_camera = sorted(set(files) - set(posed))
    if without_camera:
        raise PredictInputError(
            f"{len(without_camera)} image(s) in {images} have no camera in {cameras}: "
            f"{without_camera[:5]}"
        )
    views = []
    for name in sorted(files):
        camera: PosedImage = posed[name]
        try:
            image = read_rgb(files[name])
        except BadSample as error:  # unreadable, truncated, 16-bit: named, not a traceback
            raise PredictInputError(str(error)) from None
        if image.shape[:2] != tuple(camera.size):
            raise PredictInputError(
                f"{files[name]} is {image.shape[1]}x{image.shape[0]} but its camera in {cameras} "
                f"is for {camera.size[1]}x{camera.size[0]}"
            )
        # Writable copies: the readers hand out read-only arrays.
        views.append(
            PosedView(name, image, np.array(camera.extrinsics), np.array(camera.intrinsics))
        )
    if not views:
        raise PredictInputError(f"no images found in {images}")
    return views


def check_colmap_cameras(cameras: str | Path, views: list[PosedView]) -> CameraCheck | None:
    """The chosen views' cameras against the COLMAP model's own 3D points (the fraction of
    their observations in front and the median reprojection error, :class:`CameraCheck`);
    ``None`` for other camera files or a model without ``points3D``."""
    folder = Path(cameras)
    folder = folder if folder.is_dir() else folder.parent
    observations = read_colmap_observations(folder)
    if observations is None:
        return None
    posed = [PosedImage(v.name, v.extrinsics, v.intrinsics, v.image.shape[:2]) for v in views]
    return check_cameras(posed, observations)


def cameras_facing_cloud(views: list[PosedView], points: np.ndarray) -> np.ndarray:
    """Per view, the fraction of the fused cloud's ``points (N, 3)`` in front of its camera: a
    check for cameras without 3D points of their own. Views of one scene see much of each
    other's points in front of them; a camera whose rotation is wrong sees few."""
    extrinsics = np.stack([v.extrinsics for v in views])
    depth = np.einsum("sj,nj->sn", extrinsics[:, 2, :3], points) + extrinsics[:, 2, 3:4]
    return (depth > 0).mean(axis=1)


def view_groups(views: list[PosedView], max_views: int) -> list[list[int]]:
    """Views grouped into forwards of at most ``max_views``: a greedy cover in which each group
    is its first still-unpredicted view (its reference) and that view's nearest neighbours, by
    camera-centre distance (over the median distance to the nearest other view) plus one minus
    the cosine between viewing directions. Every view is in at least one group; a view in
    several is fused over them (:func:`predict_depth`). One group when ``max_views`` covers all.
    """
    if max_views < 2 and len(views) > 1:
        raise PredictInputError(
            f"--max-views must be >= 2 to see more than one view, got {max_views}"
        )
    count = len(views)
    if count <= max_views:
        return [list(range(count))]
    extrinsics = np.stack([v.extrinsics for v in views])
    rotations = extrinsics[:, :3, :3]
    centres = -np.einsum("sji,sj->si", rotations, extrinsics[:, :3, 3])
    forward = rotations[:, 2]  # each camera's +z axis in the world
    distance = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    nearest = np.sort(distance + np.diag(np.full(count, np.inf)), axis=1)[:, 0]
    unit = max(float(np.median(nearest)), 1e-12)
    cost = distance / unit + (1.0 - forward @ forward.T)
    groups, covered = [], np.zeros(count, bool)
    for anchor in range(count):
        if covered[anchor]:
            continue
        others = [j for j in np.argsort(cost[anchor], kind="stable") if j != anchor]
        group = [anchor, *others[: max_views - 1]]
        covered[group] = True
        groups.append([int(i) for i in group])
    return groups


@dataclass
class Prediction:
    """Per view (sorted by name) at its original resolution: ``depth`` and ``confidence``
    ``(H, W)`` float32, depth in the units of the input cameras, and the input ``views``."""

    names: list[str]
    depth: list[np.ndarray]
    confidence: list[np.ndarray]
    views: list[PosedView]


@torch.no_grad()
def predict_depth(
    model: torch.nn.Module,
    views: list[PosedView],
    *,
    width: int,
    centres: str = "others",
    max_views: int | None = None,
    device="cpu",
) -> Prediction:
    """Depth for every view (see the module docstring), in forwards of at most ``max_views``
    views (:func:`view_groups`; all at once when ``None``). A view predicted in several groups
    gets the confidence-weighted mean of its depths (each already in the input's units) and
    the mean of its confidences. ``centres``: the normalisation the model was trained with
    (its run's ``data.centres``)."""
    if len(views) < 1:
        raise PredictInputError("predict_depth needs at least one view")
    groups = view_groups(views, max_views or len(views))
    first = views[0].image.shape
    size = target_shape(first[0] / first[1], width)
    sums: dict[int, list] = {}
    for group in tqdm(groups, desc="forwards", unit="group", disable=len(groups) < 2):
        depth, confidence = _predict_group(model, [views[i] for i in group], size, centres, device)
        for k, i in enumerate(group):
            weighted, weight, count = sums.get(i, (0.0, 0.0, 0))
            sums[i] = (weighted + depth[k] * confidence[k], weight + confidence[k], count + 1)
    depths, confidences = [], []
    for i, view in enumerate(views):
        weighted, weight, count = sums[i]
        shape = view.image.shape[:2]
        depths.append(_resize_map(weighted / weight, shape))
        confidences.append(_resize_map(weight / count, shape))
    return Prediction([v.name for v in views], depths, confidences, views)


def _predict_group(model, views: list[PosedView], size, centres: str, device):
    """``(depth, confidence)`` ``(S, h, w)`` of one forward, depth in the input's units."""
    resized = [
        resize(View(v.image, np.zeros(v.image.shape[:2], np.float32), v.intrinsics), size)
        for v in views
    ]
    images = torch.from_numpy(np.stack([r.image for r in resized])).permute(0, 3, 1, 2)
    images = images.float().div(255)[None].to(device)
    intrinsics = torch.from_numpy(np.stack([r.intrinsics for r in resized]))
    extrinsics = torch.from_numpy(np.stack([v.extrinsics for v in views]))
    try:
        normalized = normalize_scene(extrinsics, centres=centres)
    except ValueError as error:
        raise PredictInputError(
            "the camera centres coincide (a pure rotation or a single view): the scene scale "
            "the model predicts at is undefined without depth"
        ) from error
    out = model(
        images, normalized.extrinsics[None].float().to(device), intrinsics[None].float().to(device)
    )
    depth = out["depth"][0].float() / normalized.scale.float().to(device)
    return depth, out["depth_conf"][0].float()


def _resize_map(values: Tensor, shape: tuple[int, int]) -> np.ndarray:
    """Bilinear, pixel centres aligned as in :func:`mvdepth.geometry.resize_intrinsics`."""
    resized = F.interpolate(values[None, None], size=shape, mode="bilinear", align_corners=False)
    return resized[0, 0].cpu().numpy().astype(np.float32)


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB: inverse depth between its 2nd and 98th percentile, turbo."""
    valid = np.isfinite(depth) & (depth > 0)
    inverse = np.zeros_like(depth)
    inverse[valid] = 1.0 / depth[valid]
    if valid.any():
        low, high = np.percentile(inverse[valid], [2, 98])
        inverse = np.clip((inverse - low) / max(high - low, 1e-12), 0, 1)
    colored = cv2.applyColorMap((inverse * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    colored[~valid] = 0
    return colored[..., ::-1]


def contact_sheet(
    path: str | Path,
    image: np.ndarray,
    depth: np.ndarray,
    confidence: np.ndarray | None = None,
    target: np.ndarray | None = None,
    units: str = "camera units",
    title: str = "",
) -> Path:
    """One view at a glance, a PNG: the image | the depth with a colour bar in ``units`` |
    the confidence | and, with a ``target`` depth, the absolute error where the target is
    valid (same colour scale as the depth's units). Arrays are ``(H, W)`` (image ``(H, W, 3)``
    uint8); non-finite or non-positive depth is blank."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    valid = np.isfinite(depth) & (depth > 0)
    panels = [("image", image, None, None)]
    shown = np.where(valid, depth, np.nan)
    low, high = np.nanpercentile(shown, [2, 98]) if valid.any() else (0.0, 1.0)
    panels.append((f"depth ({units})", shown, "turbo_r", (low, high)))
    if confidence is not None:
        panels.append(("confidence", confidence, "viridis", None))
    if target is not None:
        known = np.isfinite(target) & (target > 0) & valid
        error = np.where(known, np.abs(depth - target), np.nan)
        top = float(np.nanpercentile(error, 98)) if known.any() else 1.0
        panels.append((f"|depth - truth| ({units})", error, "magma", (0.0, top)))
    height, width = depth.shape
    fig = Figure(figsize=(3.2 * len(panels), 3.2 * height / width + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    for ax, (name, values, cmap, limits) in zip(fig.subplots(1, len(panels)), panels, strict=True):
        if cmap is None:
            ax.imshow(values)
        else:
            shown_image = ax.imshow(
                values, cmap=cmap, vmin=limits and limits[0], vmax=limits and limits[1]
            )
            fig.colorbar(shown_image, ax=ax, fraction=0.046, pad=0.02)
        ax.set_title(name, fontsize=9)
        ax.set_axis_off()
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


def write_prediction(
    prediction: Prediction,
    out: str | Path,
    *,
    confidence_percentile: float | None = 30.0,
    voxel_size: float | None = None,
    sheets: bool = True,
) -> dict[str, Path]:
    """``out/depth/<name>.npy`` (float32, input units) and ``.png`` (colourised),
    ``out/confidence/<name>.npy``, ``out/sheets/<name>.png`` (:func:`contact_sheet`, unless
    ``sheets`` is false), and ``out/cloud.{ply,glb}`` + ``out/cloud_preview.png`` (points below
    the ``confidence_percentile`` of their confidences dropped)."""
    out = Path(out)
    for name, depth, confidence in tqdm(
        list(zip(prediction.names, prediction.depth, prediction.confidence, strict=True)),
        desc="writing",
        unit="view",
        disable=len(prediction.names) < 8,
    ):
        stem = output_stem(name)
        for folder, array in (("depth", depth), ("confidence", confidence)):
            path = out / folder / f"{stem}.npy"
            path.parent.mkdir(parents=True, exist_ok=True)
            np.save(path, array)
        cv2.imwrite(str(out / "depth" / f"{stem}.png"), colorize_depth(depth)[..., ::-1])
        if sheets:
            view = prediction.views[prediction.names.index(name)]
            contact_sheet(out / "sheets" / f"{stem}.png", view.image, depth, confidence, title=name)
    views = prediction.views
    clouds = []
    # Views may differ in size: unproject each at its own resolution, then merge.
    for view, depth, confidence in zip(views, prediction.depth, prediction.confidence, strict=True):
        image = torch.from_numpy(view.image).permute(2, 0, 1).float().div(255)
        clouds.append(
            cloud_from_depth(
                torch.from_numpy(depth)[None],
                torch.from_numpy(view.extrinsics)[None],
                torch.from_numpy(view.intrinsics)[None],
                image[None],
                confidence=torch.from_numpy(confidence)[None],
            )  # fmt: skip
        )
    cloud = merge_clouds(clouds)
    if confidence_percentile is not None:
        cloud = filter_confidence(cloud, confidence_percentile)
    return export_cloud(
        cloud, out, extrinsics=torch.from_numpy(np.stack([v.extrinsics for v in views])),
        intrinsics=torch.from_numpy(np.stack([v.intrinsics for v in views])),
        image_sizes=[v.image.shape[:2] for v in views], voxel_size=voxel_size,
    )  # fmt: skip


def prediction_record(
    prediction: Prediction,
    *,
    weights: Path,
    step: int | None,
    cfg,
    width: int,
    cameras: Path,
    images: Path,
    max_views: int | None = None,
) -> dict:
    """What ``prediction.json`` says of a prediction: the weights file (and its step), the
    model and PE, the input width and shape, the cameras file and images (folder or list), the
    views in the order the model saw them and the most views per forward."""
    first = prediction.views[0].image.shape
    return {
        "weights": str(Path(weights).resolve()), "step": step, "run": str(cfg.name),
        "pe": str(cfg.pe.name), "width": width,
        "input_size": list(target_shape(first[0] / first[1], width)),
        "cameras": str(Path(cameras).resolve()), "images": str(Path(images).resolve()),
        "views": list(prediction.names), "max_views": max_views,
    }  # fmt: skip
