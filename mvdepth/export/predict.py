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

Outputs (:func:`write_prediction`) all lie under ``out``; a view's files are named by
:func:`output_stem` (``a.png`` -> ``depth/a.png.npy``, ``depth/a.png.png``,
``confidence/a.png.npy``, ``sheets/a.png.png``). Before anything is computed the outputs are
checked (:func:`check_writable`, :func:`output_stems`, :func:`check_no_overwrite`): ``out``
must be creatable and writable, no two views may share one output, and no output may be an
input (an image, the list file, a camera file). Every file is written atomically, so a link in
``out`` is replaced, never written through.

Memory is bounded for large images: the depth and confidence ``.npy`` and the colourised
depth stay at the image's full resolution, but the contact sheets are drawn from a copy of at
most :data:`SHEET_SIDE` pixels a side and the cloud is unprojected from a regular subsample of
at most :data:`CLOUD_POINTS_PER_VIEW` pixels per view. What stays is the images and their
full-size maps (what :class:`Prediction` holds: 7 bytes a pixel a view).
"""

from __future__ import annotations

import math
import re
import tempfile
from collections.abc import Callable, Iterable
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
from mvdepth.data.transforms import target_shape
from mvdepth.errors import UserError
from mvdepth.export.cameras import (
    CameraCheck,
    PosedImage,
    check_cameras,
    read_cameras,
    read_colmap_observations,
)
from mvdepth.export.pointcloud import (
    PointCloud,
    cloud_from_depth,
    export_cloud,
    filter_confidence,
    merge_clouds,
    thin_cloud,
)
from mvdepth.geometry import PATCH_SIZE, normalize_scene, resize_intrinsics
from mvdepth.utils.io import atomic_path, write_bytes_atomic

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
WIDTH_TOLERANCE = 2.0
"""How far (a factor either way) the input width may be from the training width before
:func:`input_width` warns: a model predicts depth well only near the scale it learnt."""

VIEW_FOLDERS = ("depth", "confidence", "sheets")
"""The folders of ``out`` that hold one file per view (named by :func:`output_stem`)."""
CLOUD_FILES = ("cloud.ply", "cloud.glb", "cloud_preview.png")
RECORD_FILE = "prediction.json"
"""What ``mvdepth-predict`` used (written last); a folder holding one is a prediction's output,
never read as input images (:func:`list_images`)."""

CLOUD_POINTS_PER_VIEW = 1_000_000
"""The most points a view adds to the fused cloud: a larger view is unprojected from a regular
grid of every ``k``-th pixel in both directions (the smallest ``k`` that fits). A 518x392 view
keeps all its pixels, 1920x1080 every 2nd, 8000x6000 every 7th (980k points)."""
MAX_CLOUD_POINTS = 200_000
"""The most points :func:`write_prediction` writes to the cloud files by default (a random
subset with a fixed seed, after the confidence filter; ``mvdepth-predict --max-points``)."""
SHEET_SIDE = 1024
"""Contact sheets are drawn from a copy of at most this many pixels a side (a sheet panel is
~320 pixels wide): matplotlib takes gigabytes for a full-size 8000x6000 panel."""
_COLOR_SAMPLE = 1_000_000  # pixels the colourised depth's percentiles are taken from


class PredictInputError(UserError, ValueError):
    """Images and cameras do not fit together, or the outputs cannot be written safely."""


def output_stem(name: str) -> Path:
    """Where a view's outputs go, relative to ``--out`` and without a suffix: view ``name``'s
    depth is ``<out>/depth/<output_stem(name)>.npy`` (the one home of this mapping; the viewer
    reads predictions back through it).

    Always a relative path inside ``out``: anchors and drives are stripped and ``.``/``..``
    components dropped, the rest of the structure kept (``/home/me/x/a.png`` -> ``home/me/x/
    a.png``, ``../../a.png`` -> ``a.png``, ``C:\\x\\a.png`` -> ``x/a.png``; both ``/`` and
    ``\\`` separate). The extension stays in the stem, so ``a.png`` and ``a.jpg`` differ:
    ``a.png`` writes ``depth/a.png.npy``. Distinct names may still meet (``a.png`` and
    ``./a.png``): :func:`output_stems` refuses those. Raises :class:`PredictInputError` for a
    name with no file name left (``..``) or with a NUL byte.
    """
    if "\x00" in name:
        raise PredictInputError(f"image name {name!r} contains a NUL byte")
    parts = [part for part in re.split(r"[\\/]+", name) if part not in ("", ".", "..")]
    if parts and re.fullmatch(r"[A-Za-z]:", parts[0]):  # a Windows drive: C:\ or C:/
        parts = parts[1:]
    if not parts:
        raise PredictInputError(f"image name {name!r} has no file name to write outputs under")
    return Path(*parts)


def output_stems(names: Iterable[str]) -> dict[str, Path]:
    """:func:`output_stem` of each view name; raises :class:`PredictInputError` naming both
    names when two views would write the same outputs (one would silently replace the other),
    or when a file name is too long for the file system."""
    stems: dict[str, Path] = {}
    owner: dict[Path, str] = {}
    for name in names:
        stem = output_stem(name)
        if stem in owner:
            raise PredictInputError(
                f"images {owner[stem]!r} and {name!r} would write the same outputs "
                f"(depth/{stem}.npy): rename one, or list only one of them"
            )
        if len(stem.name.encode()) + len(".npy") > 255:
            raise PredictInputError(f"image name {name!r} is too long for an output file name")
        owner[stem], stems[name] = name, stem
    return stems


def prediction_files(names: Iterable[str], out: str | Path, *, sheets: bool = True) -> list[Path]:
    """Every file :func:`write_prediction` and ``mvdepth-predict`` write under ``out`` for the
    views ``names`` (duplicates refused by :func:`output_stems`)."""
    out = Path(out)
    files = [out / name for name in (*CLOUD_FILES, RECORD_FILE)]
    for stem in output_stems(names).values():
        files += [out / "depth" / f"{stem}.npy", out / "depth" / f"{stem}.png"]
        files.append(out / "confidence" / f"{stem}.npy")
        if sheets:
            files.append(out / "sheets" / f"{stem}.png")
    return files


def _identities(path: Path) -> list[tuple]:
    """What makes two paths one file: the resolved path (links, ``..``) and, for an existing
    file, its device and inode (a hard link)."""
    keys: list[tuple] = [("path", str(path.resolve()))]
    try:
        info = path.stat()
    except OSError:
        return keys
    return [*keys, ("inode", info.st_dev, info.st_ino)]


def check_no_overwrite(
    outputs: Iterable[str | Path], inputs: Iterable[str | Path], what: str = "--out"
) -> None:
    """Raises :class:`PredictInputError` naming both (and the option ``what`` to change) when
    an output file would be an input file: the same resolved path (links, ``..``), or the same
    file through a hard link."""
    known: dict[tuple, Path] = {}
    for path in inputs:
        for key in _identities(Path(path)):
            known.setdefault(key, Path(path))
    for path in outputs:
        for key in _identities(Path(path)):
            if key in known:
                raise PredictInputError(
                    f"output {path} would overwrite the input {known[key]}: choose another {what}"
                )


def check_writable(folder: str | Path, what: str = "--out") -> None:
    """Raises :class:`PredictInputError` naming ``what`` when the output folder ``folder``
    cannot be created or written: it or a folder above it is a file, or no file can be made in
    it (or in its nearest existing parent, or in its existing :data:`VIEW_FOLDERS`). Creates
    nothing: the probe file is removed at once."""
    folder = Path(folder)
    existing = folder.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        where = "exists and is not a folder" if existing == folder.absolute() else (
            f"cannot be created: {existing} is a file"
        )  # fmt: skip
        raise PredictInputError(f"{what} {folder} {where}")
    probes = [existing, *(folder / sub for sub in VIEW_FOLDERS if (folder / sub).is_dir())]
    for probe in probes:
        try:
            with tempfile.TemporaryFile(dir=probe, prefix=".mvdepth-write-check-"):
                pass
        except OSError as error:
            raise PredictInputError(
                f"{what} {folder}: cannot write in {probe} ({error.strerror})"
            ) from None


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
    """An image ``(H, W, 3)`` uint8 RGB with its camera (see :class:`PosedImage`) and the file
    it was read from (``None`` when it was not read from a file)."""

    name: str
    image: np.ndarray
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    path: Path | None = None


def camera_images_folder(cameras: str | Path) -> Path:
    """Where the camera file's image names are relative to: for a COLMAP model
    ``<project>/sparse/0`` (or ``<project>/sparse``) the project's ``<project>/images``, for
    another COLMAP folder ``<folder>/../images``, and for a JSON camera file (nerfstudio
    ``transforms.json``, mvdepth's) its own folder."""
    cameras = Path(cameras)
    if not cameras.is_dir():
        return cameras.parent
    if cameras.name == "sparse":
        return cameras.parent / "images"
    if cameras.parent.name == "sparse":
        return cameras.parent.parent / "images"
    return cameras.parent / "images"


def list_images(
    images: str | Path, *, out: str | Path | None = None, cameras: str | Path | None = None
) -> dict[str, Path]:
    """The chosen image files by name (as the camera file names them), sorted.

    ``images`` is a folder (every image file under it, named by its path relative to the
    folder) or a list file (one image name per line as the camera file names it, or an
    absolute path; ``#`` comments and blank lines skipped). A listed name is looked up
    relative to the list file's folder first, else (with ``cameras``) relative to the camera
    file's images folder (:func:`camera_images_folder`: ``<project>/images`` for a COLMAP
    model ``<project>/sparse/0``), so a list file can be kept anywhere. In a folder,
    prediction outputs are never inputs: with ``out`` (the folder the outputs will go to)
    inside ``images`` every file under ``out`` is left out, and with ``images`` inside ``out``
    (or equal) the outputs :func:`write_prediction` writes there; so are those of any earlier
    prediction in it (a folder holding a :data:`RECORD_FILE`, ``images`` too). Raises
    :class:`PredictInputError` naming both places for a listed image found in neither.
    """
    images = Path(images)
    if images.is_file():
        roots = [images.parent]
        if cameras is not None:
            fallback = camera_images_folder(cameras)
            if fallback.resolve() != images.parent.resolve():
                roots.append(fallback)
        names = [
            line.strip()
            for line in images.read_text().splitlines()
            if line.strip() and not line.strip().startswith("#")
        ]
        files, absent = {}, []
        for name in names:
            found = next((root / name for root in roots if (root / name).is_file()), None)
            if found is None:
                absent.append(name)
            else:
                files[name] = found
        if absent:
            where = " nor under ".join(str(root) for root in roots)
            raise PredictInputError(
                f"{len(absent)} image(s) listed in {images} are not under {where}: {absent[:5]}"
            )
        return dict(sorted(files.items()))
    if not images.is_dir():
        raise PredictInputError(f"--images {images} is neither a folder nor a list file")
    found = sorted(f for f in images.rglob("*") if f.is_file())
    base = images.resolve()
    skipped_trees: list[Path] = []  # everything under these is left out
    output_roots = [base / f.parent.relative_to(images) for f in found if f.name == RECORD_FILE]
    if out is not None:
        resolved_out = Path(out).resolve()
        if resolved_out != base and resolved_out.is_relative_to(base):
            skipped_trees.append(resolved_out)
        elif base.is_relative_to(resolved_out):
            output_roots.append(resolved_out)
    skipped_trees += [root / folder for root in output_roots for folder in VIEW_FOLDERS]
    skipped_files = {root / CLOUD_FILES[2] for root in output_roots}
    files = {}
    for f in found:
        if f.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        where = base / f.relative_to(images)  # lexical: cheap, and as the user sees the tree
        if where in skipped_files or any(where.is_relative_to(tree) for tree in skipped_trees):
            continue
        files[f.relative_to(images).as_posix()] = f
    return files


def choose_images(
    cameras: str | Path, images: str | Path, *, out: str | Path | None = None
) -> list[tuple[str, Path, PosedImage]]:
    """``(name, file, camera)`` of each chosen image (:func:`list_images`), sorted by name,
    without decoding any. The camera file may describe more images than are chosen (a few
    photos of a large COLMAP model): those are left out. Raises :class:`PredictInputError`
    naming the files for a chosen image without a camera, or for no image at all."""
    files = list_images(images, out=out, cameras=cameras)
    posed = {p.name: p for p in read_cameras(cameras)}
    without_camera = sorted(set(files) - set(posed))
    if without_camera:
        raise PredictInputError(
            f"{len(without_camera)} image(s) in {images} have no camera in {cameras}: "
            f"{without_camera[:5]}"
        )
    if not files:
        raise PredictInputError(f"no images found in {images}")
    return [(name, path, posed[name]) for name, path in files.items()]


def read_views(chosen: list[tuple[str, Path, PosedImage]], cameras: str | Path) -> list[PosedView]:
    """Decode the images of :func:`choose_images`; raises :class:`PredictInputError` naming
    the file for an unreadable, truncated, corrupt, oversized or 16-bit image, or one whose
    size is not its camera's (in ``cameras``)."""
    views = []
    for name, path, camera in chosen:
        try:
            image = read_rgb(path)
        except BadSample as error:  # named, not a traceback
            raise PredictInputError(str(error)) from None
        if image.shape[:2] != tuple(camera.size):
            raise PredictInputError(
                f"{path} is {image.shape[1]}x{image.shape[0]} but its camera in {cameras} "
                f"is for {camera.size[1]}x{camera.size[0]}"
            )
        # Writable copies of the camera: callers may edit a view's pose.
        views.append(
            PosedView(name, image, np.array(camera.extrinsics), np.array(camera.intrinsics), path)
        )
    return views


def load_posed_views(
    cameras: str | Path, images: str | Path, *, out: str | Path | None = None
) -> list[PosedView]:
    """Pair each chosen image with its camera from ``cameras`` and decode it: the files of
    :func:`list_images` (``out``: the output folder, whose files are not inputs), checked by
    :func:`choose_images` and read by :func:`read_views` (which name what is wrong)."""
    return read_views(choose_images(cameras, images, out=out), cameras)


def input_files(cameras: str | Path, images: str | Path, views: Iterable[Path]) -> list[Path]:
    """Every file a prediction reads: the image files ``views``, the list file when
    ``images`` is one, and the camera file (every file of a COLMAP model folder)."""
    cameras, images = Path(cameras), Path(images)
    files = list(views)
    if images.is_file():
        files.append(images)
    if cameras.is_dir():
        files += [f for f in sorted(cameras.iterdir()) if f.is_file()]
    else:
        files.append(cameras)
    return files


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


def _resized_input(view: PosedView, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """``(image (h, w, 3) uint8, intrinsics (3, 3))`` of a view at the model's ``size``, as
    :func:`mvdepth.data.transforms.resize` makes them in training (area when shrinking, cubic
    when growing, exact K), without its full-size dummy depth map."""
    height, width = view.image.shape[:2]
    shrinking = size[0] * size[1] < height * width
    image = cv2.resize(
        view.image, size[::-1], interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_CUBIC
    )
    intrinsics = resize_intrinsics(torch.from_numpy(view.intrinsics), (height, width), size)
    return image, intrinsics.numpy()


def _predict_group(model, views: list[PosedView], size, centres: str, device):
    """``(depth, confidence)`` ``(S, h, w)`` of one forward, depth in the input's units."""
    resized = [_resized_input(v, size) for v in views]
    images = torch.from_numpy(np.stack([image for image, _ in resized])).permute(0, 3, 1, 2)
    images = images.float().div(255)[None].to(device)
    intrinsics = torch.from_numpy(np.stack([k for _, k in resized]))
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
    return resized[0, 0].float().cpu().numpy()  # no further copy: 192 MB at 8000x6000


def _stride(shape: tuple[int, int], most: int) -> int:
    """The smallest ``k`` for which every ``k``-th pixel in both directions of an image of
    ``shape`` is at most ``most`` pixels."""
    height, width = shape
    k = max(1, math.ceil(math.sqrt(height * width / most)))
    while math.ceil(height / k) * math.ceil(width / k) > most:
        k += 1
    return k


def colorize_depth(depth: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB of ``depth (H, W)``: inverse depth between its 2nd and 98th
    percentile (of a regular subsample of at most 1M pixels for a large map), turbo; invalid
    (non-finite or non-positive) depth is black. Works in place: ~10 bytes per pixel."""
    valid = np.isfinite(depth) & (depth > 0)
    inverse = np.zeros(depth.shape, np.float32)
    np.divide(1.0, depth, out=inverse, where=valid)
    if valid.any():
        k = _stride(depth.shape, _COLOR_SAMPLE)
        sample = inverse[::k, ::k][valid[::k, ::k]]
        low, high = np.percentile(sample if sample.size else inverse[valid], [2, 98])
        inverse -= low
        inverse *= 255 / max(high - low, 1e-12)
        np.clip(inverse, 0, 255, out=inverse)
    colored = cv2.applyColorMap(inverse.astype(np.uint8), cv2.COLORMAP_TURBO)
    del inverse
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
    max_side: int = SHEET_SIDE,
) -> Path:
    """One view at a glance, a PNG: the image | the depth with a colour bar in ``units`` |
    the confidence | and, with a ``target`` depth, the absolute error where the target is
    valid (same colour scale as the depth's units). Arrays are ``(H, W)`` (image ``(H, W, 3)``
    uint8); non-finite or non-positive depth is blank. Maps larger than ``max_side`` pixels a
    side are drawn from every ``k``-th pixel (the image area-averaged to that size): the sheet
    is a few hundred pixels wide either way."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    k = math.ceil(max(depth.shape) / max_side)
    if k > 1:
        depth = depth[::k, ::k]
        confidence = None if confidence is None else confidence[::k, ::k]
        target = None if target is None else target[::k, ::k]
        image = cv2.resize(image, depth.shape[::-1], interpolation=cv2.INTER_AREA)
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
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        fig.savefig(f, dpi=100, format="png")
    return path


def write_prediction(
    prediction: Prediction,
    out: str | Path,
    *,
    confidence_percentile: float | None = 30.0,
    voxel_size: float | None = None,
    sheets: bool = True,
    max_points_per_view: int | None = CLOUD_POINTS_PER_VIEW,
    max_points: int | None = MAX_CLOUD_POINTS,
    log: Callable[[str], None] | None = None,
) -> dict[str, Path]:
    """``out/depth/<stem>.npy`` (float32, input units, full resolution) and ``.png``
    (colourised, :func:`colorize_depth`), ``out/confidence/<stem>.npy``,
    ``out/sheets/<stem>.png`` (:func:`contact_sheet`, unless ``sheets`` is false), with
    ``<stem>`` the view's :func:`output_stem`, and ``out/cloud.{ply,glb}`` +
    ``out/cloud_preview.png`` (each view unprojected from at most ``max_points_per_view``
    pixels, a regular grid; ``None``: all; then points below the ``confidence_percentile`` of
    their confidences dropped, then at most ``max_points`` kept, a random subset with a fixed
    seed, :func:`mvdepth.export.pointcloud.thin_cloud`; ``None`` or 0: all). ``log`` (e.g.
    ``print``) is told how many points the cloud files hold of how many. Returns the cloud's
    files.

    Refuses (:class:`PredictInputError`, before writing anything) two views with one output
    (:func:`output_stems`) and an output that is a view's own image file
    (:func:`check_no_overwrite`). Every file is written atomically.
    """
    out = Path(out)
    stems = output_stems(prediction.names)
    check_no_overwrite(
        prediction_files(prediction.names, out, sheets=sheets),
        [v.path for v in prediction.views if v.path is not None],
    )
    views = prediction.views
    clouds = []
    for name, view, depth, confidence in tqdm(
        list(zip(prediction.names, views, prediction.depth, prediction.confidence, strict=True)),
        desc="writing",
        unit="view",
        disable=len(views) < 8,
    ):
        stem = stems[name]
        for folder, array in (("depth", depth), ("confidence", confidence)):
            with atomic_path(out / folder / f"{stem}.npy") as tmp, open(tmp, "wb") as f:
                np.save(f, array)
        _write_png(out / "depth" / f"{stem}.png", colorize_depth(depth)[..., ::-1])
        if sheets:
            sheet = out / "sheets" / f"{stem}.png"
            contact_sheet(sheet, view.image, depth, confidence, title=name)
        # Views may differ in size: unproject each at its own resolution, then merge.
        clouds.append(_view_cloud(view, depth, confidence, max_points_per_view))
    cloud = merge_clouds(clouds)
    if confidence_percentile is not None:
        cloud = filter_confidence(cloud, confidence_percentile)
    total = len(cloud)
    cloud = thin_cloud(cloud, max_points)
    if log is not None:
        cap = f" (--max-points {max_points:,}, a random subset)" if len(cloud) < total else ""
        voxel = f", before voxel down-sampling by {voxel_size:g}" if voxel_size else ""
        log(f"cloud: wrote {len(cloud):,} of {total:,} points{cap}{voxel}")
    return export_cloud(
        cloud, out, extrinsics=torch.from_numpy(np.stack([v.extrinsics for v in views])),
        intrinsics=torch.from_numpy(np.stack([v.intrinsics for v in views])),
        image_sizes=[v.image.shape[:2] for v in views], voxel_size=voxel_size,
    )  # fmt: skip


def _write_png(path: Path, bgr: np.ndarray) -> Path:
    """``bgr (H, W, 3)`` uint8 as a PNG at ``path``, atomically."""
    ok, data = cv2.imencode(".png", bgr)
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    return write_bytes_atomic(path, data.tobytes())


def _view_cloud(
    view: PosedView, depth: np.ndarray, confidence: np.ndarray, most: int | None
) -> PointCloud:
    """The cloud of one view from every ``k``-th pixel in both directions (``k``: the smallest
    that keeps at most ``most`` pixels, :func:`_stride`); the intrinsics are those of that
    grid (pixel ``(i, j)`` of it is pixel ``(k i, k j)`` of the view)."""
    k = 1 if most is None else _stride(depth.shape, most)
    intrinsics = view.intrinsics.copy()
    intrinsics[:2] /= k
    image = torch.from_numpy(np.ascontiguousarray(view.image[::k, ::k]))
    return cloud_from_depth(
        torch.from_numpy(np.ascontiguousarray(depth[::k, ::k]))[None],
        torch.from_numpy(view.extrinsics)[None],
        torch.from_numpy(intrinsics)[None],
        image.permute(2, 0, 1).float().div(255)[None],
        confidence=torch.from_numpy(np.ascontiguousarray(confidence[::k, ::k]))[None],
    )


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
    depth_error: dict | None = None,
    confidence_percentile: float | None = None,
) -> dict:
    """What ``prediction.json`` says of a prediction: the weights file (and its step), the
    model and PE, the input width and shape, the cameras file and images (folder or list), the
    views in the order the model saw them, the most views per forward, the confidence
    percentile the cloud was filtered at (where the viewer's slider starts) and, when ground
    truth was given, the ``depth_error`` (:func:`depth_errors`)."""
    first = prediction.views[0].image.shape
    return {
        "weights": str(Path(weights).resolve()), "step": step, "run": str(cfg.name),
        "pe": str(cfg.pe.name), "width": width,
        "input_size": list(target_shape(first[0] / first[1], width)),
        "cameras": str(Path(cameras).resolve()), "images": str(Path(images).resolve()),
        "views": list(prediction.names), "max_views": max_views,
        "confidence_percentile": confidence_percentile,
        **({} if depth_error is None else {"depth_error": depth_error}),
    }  # fmt: skip


def depth_gt_files(
    folder: str | Path, chosen: list[tuple[str, Path, PosedImage]]
) -> dict[str, Path]:
    """The ground-truth depth file ``<folder>/<image name>.npy`` of each chosen view (as
    ``tools/export_sample.py --colmap`` writes them: float32 z-depth in the cameras' units, 0
    where unknown), checked without reading the maps: raises :class:`PredictInputError` naming
    the file for one that is missing, not a 2-D numeric array, or not its image's size."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PredictInputError(f"--depth-gt {folder} is not a folder")
    files = {}
    for name, _, camera in chosen:
        path = folder / f"{output_stem(name)}.npy"
        if not path.is_file():
            raise PredictInputError(f"--depth-gt: no ground truth {path} for image {name}")
        try:
            array = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError) as error:
            raise PredictInputError(f"--depth-gt: {path} is not a .npy array ({error})") from None
        height, width = camera.size
        if array.ndim != 2 or array.dtype.kind not in "fiu":
            raise PredictInputError(
                f"--depth-gt: {path} is a {array.dtype} array of shape {array.shape}, expected "
                f"a {height}x{width} depth map (height, width)"
            )
        if tuple(array.shape) != (height, width):
            raise PredictInputError(
                f"--depth-gt: {path} is {array.shape[1]}x{array.shape[0]} but image {name} is "
                f"{width}x{height}"
            )
        files[name] = path
    return files


def depth_errors(prediction: Prediction, gt_files: dict[str, Path]) -> dict:
    """The prediction's depth against ground truth (:func:`depth_gt_files`) on the valid
    pixels (ground truth finite and > 0), in the cameras' units: per view and over all of
    them (every valid pixel of every view weighs the same), the mean absolute error ``mae``
    and ``abs_rel`` (mean of ``|pred - gt| / gt``), as predicted and after one per-scene
    median scale alignment (``scale``: the median of gt over the median of the prediction over
    all valid pixels; ``mae_aligned``, ``abs_rel_aligned``). A view without valid pixels has
    ``None`` errors."""
    pairs = []
    for name, depth in zip(prediction.names, prediction.depth, strict=True):
        gt = np.load(gt_files[name]).astype(np.float64)
        valid = np.isfinite(gt) & (gt > 0)
        pairs.append((name, depth[valid].astype(np.float64), gt[valid]))
    predicted = np.concatenate([p for _, p, _ in pairs])
    truth = np.concatenate([g for _, _, g in pairs])
    scale = None
    if truth.size and np.median(predicted) > 0:
        scale = float(np.median(truth) / np.median(predicted))

    def errors(pred: np.ndarray, gt: np.ndarray) -> dict:
        if not gt.size:
            return {"pixels": 0, "mae": None, "abs_rel": None}
        out = {"pixels": int(gt.size)}
        for suffix, factor in (("", 1.0), ("_aligned", scale)):
            if factor is None:
                out[f"mae{suffix}"] = out[f"abs_rel{suffix}"] = None
                continue
            error = np.abs(pred * factor - gt)
            out[f"mae{suffix}"] = float(error.mean())
            out[f"abs_rel{suffix}"] = float((error / gt).mean())
        return out

    return {
        "scale": scale,
        "views": {name: errors(pred, gt) for name, pred, gt in pairs},
        "overall": errors(predicted, truth),
    }


def depth_error_lines(result: dict) -> list[str]:
    """:func:`depth_errors` as lines to print: one per view, then the overall one."""

    def line(label: str, e: dict) -> str:
        if e["mae"] is None:
            return f"{label}: no valid ground-truth pixels"
        text = f"{label}: MAE {e['mae']:.4g}, AbsRel {e['abs_rel']:.4f}"
        if e.get("mae_aligned") is not None:
            text += (
                f"; median-aligned MAE {e['mae_aligned']:.4g}, AbsRel {e['abs_rel_aligned']:.4f}"
            )
        return f"{text} ({e['pixels']:,} px)"

    scale = result["scale"]
    lines = [line(f"  {name}", e) for name, e in result["views"].items()]
    aligned = "" if scale is None else f", median scale alignment x{scale:.4g}"
    lines.append(
        line(f"depth error vs ground truth (camera units{aligned}), all views", result["overall"])
    )
    return lines
