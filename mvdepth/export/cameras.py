"""Read the cameras of a user's posed images, for prediction, into mvdepth's conventions.

Every reader returns a list of :class:`PosedImage`, sorted by name, in the conventions of
:mod:`mvdepth.geometry.camera`:

- ``extrinsics``: ``(4, 4)`` float64 **world-to-camera**, ``x_cam = R @ x_world + t``, OpenCV
  camera axes (+x right, +y down, +z forward), in the source's world frame and units;
- ``intrinsics``: ``(3, 3)`` float64 pixel matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
  for the image at ``size``, with the centre of pixel ``(x, y)`` at ``(u, v) = (x, y)``
  (integer-centred, like OpenCV);
- ``size``: ``(height, width)`` the camera was calibrated for.

Three sources are understood (:func:`read_cameras` picks one from the path):

1. A COLMAP sparse model folder (:func:`read_colmap`), e.g. ``sparse/0`` or the ``sparse``
   folder written by ``colmap image_undistorter``.
2. A nerfstudio ``transforms.json`` (:func:`read_nerfstudio`).
3. mvdepth's own camera JSON (:func:`read_cameras_json`)::

       {
         "images": [
           {
             "name": "img0.png",
             "extrinsics": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]],
             "intrinsics": [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]],
             "width": 640,
             "height": 480
           }
         ]
       }

   ``name`` is the image's file name (a relative path such as ``"sub/x.png"`` is fine; names
   must be unique). ``extrinsics`` is world-to-camera with OpenCV axes, as nested lists of
   4 rows (the last one ``[0, 0, 0, 1]``) or of the first 3 rows; its rotation part must be
   orthonormal with determinant +1 (to within 1e-4). ``intrinsics`` is the pixel matrix ``K``
   above (upper triangular, zero skew, positive focal lengths, bottom row ``[0, 0, 1]``),
   integer-centred like OpenCV: the centre of an ``W x H`` image is ``((W - 1) / 2,
   (H - 1) / 2)``. ``width`` and ``height`` are positive integers, in pixels of the image the
   intrinsics describe. All numbers must be finite; other keys are ignored.

Only undistorted pinhole cameras are accepted. Every malformed or unsupported input raises
:class:`CameraFormatError`, naming the file and the image or camera at fault.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from mvdepth.errors import UserError
from mvdepth.geometry.camera import ROTATION_TOLERANCE
from mvdepth.geometry.conventions import (
    from_opengl_camera_to_world,
    matrix_to_quaternion,
    pinhole,
    quaternion_to_matrix,
    rigid,
)
from mvdepth.utils.io import write_text_atomic

__all__ = [
    "CameraCheck",
    "CameraFormatError",
    "Observations",
    "PosedImage",
    "check_cameras",
    "read_cameras",
    "read_cameras_json",
    "read_colmap",
    "read_colmap_observations",
    "read_nerfstudio",
    "write_colmap_text",
]

# COLMAP and nerfstudio both put the centre of the top-left pixel at (0.5, 0.5), mvdepth at
# (0, 0): their principal points are this much larger than ours.
#  - COLMAP, src/colmap/sensor/models.h: "The camera models follow the convention that the upper
#    left image corner has the coordinate (0, 0), the lower right corner (width, height), i.e.
#    that the upper left pixel center has coordinate (0.5, 0.5)"; doc/cameras.rst says the same.
#  - nerfstudio, nerfstudio/cameras/cameras.py: rays go through ``get_image_coords(pixel_offset
#    =0.5)``, i.e. pixel index + 0.5, with direction ``((x - cx) / fx, (y - cy) / fy)``; and
#    ``ns-process-data`` (process_data/colmap_utils.py) copies COLMAP's cx, cy unchanged.
_HALF_PIXEL = 0.5


class CameraFormatError(UserError, ValueError):
    """A camera file is malformed or describes cameras mvdepth cannot use.

    The message names the file and, where it applies, the image or camera at fault.
    """


@dataclass(frozen=True, eq=False)
class PosedImage:
    """One image's camera, in mvdepth's conventions (see the module docstring).

    Attributes:
        name: The image's file name as the source gives it, e.g. ``"frame_0001.jpg"`` or
            ``"sub/dir/x.png"`` (COLMAP: relative to its image folder; nerfstudio: the frame's
            ``file_path``, relative to the json's folder).
        extrinsics: ``(4, 4)`` float64 world-to-camera, OpenCV axes (+x right, +y down,
            +z forward), in the source's world frame and units.
        intrinsics: ``(3, 3)`` float64 pixel matrix for the image at ``size``, zero skew, pixel
            ``(x, y)`` centred at ``(u, v) = (x, y)``.
        size: ``(height, width)`` in pixels that the camera was calibrated for.

    Two ``PosedImage`` are equal when all four fields are exactly equal. The arrays are
    read-only copies.
    """

    name: str
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    size: tuple[int, int]

    def __post_init__(self) -> None:
        extrinsics = np.array(self.extrinsics, dtype=np.float64)
        intrinsics = np.array(self.intrinsics, dtype=np.float64)
        if extrinsics.shape != (4, 4) or intrinsics.shape != (3, 3):
            raise ValueError(
                f"PosedImage {self.name!r}: extrinsics must be (4, 4) and intrinsics (3, 3), got "
                f"{extrinsics.shape} and {intrinsics.shape}"
            )
        extrinsics.flags.writeable = False
        intrinsics.flags.writeable = False
        # The dataclass is frozen: object.__setattr__ is the way to normalise fields.
        object.__setattr__(self, "extrinsics", extrinsics)
        object.__setattr__(self, "intrinsics", intrinsics)
        object.__setattr__(self, "size", (int(self.size[0]), int(self.size[1])))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PosedImage):
            return NotImplemented
        return (
            self.name == other.name
            and self.size == other.size
            and np.array_equal(self.extrinsics, other.extrinsics)
            and np.array_equal(self.intrinsics, other.intrinsics)
        )


# --- Dispatch ----------------------------------------------------------------------------------

_COLMAP_FILES = ("cameras.txt", "images.txt", "cameras.bin", "images.bin")


def read_cameras(path: str | Path) -> list[PosedImage]:
    """Read posed-image cameras from any supported source, chosen from the path.

    - a directory: a COLMAP sparse model (:func:`read_colmap`); a path to one of its
      ``cameras``/``images`` ``.txt``/``.bin`` files reads the folder it is in;
    - a file named ``transforms.json``, or a JSON file whose top level has a ``"frames"`` key:
      nerfstudio (:func:`read_nerfstudio`);
    - any other JSON file: mvdepth's schema (:func:`read_cameras_json`).

    Raises:
        CameraFormatError: the path does not exist, is not one of the above, or is malformed.
    """
    path = Path(path)
    if path.is_dir():
        return read_colmap(path)
    if not path.is_file():
        raise CameraFormatError(f"{path}: no such file or directory")
    if path.name in _COLMAP_FILES:
        return read_colmap(path.parent)
    if path.name == "transforms.json":
        return read_nerfstudio(path)
    if path.suffix.lower() == ".json":
        data = _load_json(path)
        if isinstance(data, dict) and "frames" in data:
            return _nerfstudio_from_data(path, data)
        return _cameras_json_from_data(path, data)
    raise CameraFormatError(
        f"{path}: cannot tell the camera format; expected a COLMAP sparse model folder "
        "(cameras.txt + images.txt or cameras.bin + images.bin), a nerfstudio transforms.json, "
        "or an mvdepth cameras .json"
    )


# --- COLMAP --------------------------------------------------------------------------------------

# Model id -> (name, number of parameters), from COLMAP's src/colmap/sensor/models.h.
_COLMAP_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3),
    1: ("PINHOLE", 4),
    2: ("SIMPLE_RADIAL", 4),
    3: ("RADIAL", 5),
    4: ("OPENCV", 8),
    5: ("OPENCV_FISHEYE", 8),
    6: ("FULL_OPENCV", 12),
    7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4),
    9: ("RADIAL_FISHEYE", 5),
    10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16),
    12: ("SIMPLE_DIVISION", 4),
    13: ("DIVISION", 5),
    14: ("SIMPLE_FISHEYE", 3),
    15: ("FISHEYE", 4),
    16: ("EUCM", 6),
    17: ("EQUIRECTANGULAR", 2),
}
_COLMAP_PARAM_COUNT = dict(_COLMAP_MODELS.values())
# Perspective models whose parameters start with "f, cx, cy" or "fx, fy, cx, cy"; whatever
# follows is lens distortion, which must be zero.
_COLMAP_ONE_FOCAL = {"SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_DIVISION"}
_COLMAP_TWO_FOCALS = {"PINHOLE", "OPENCV", "FULL_OPENCV", "DIVISION"}
_COLMAP_FISHEYE = {
    "OPENCV_FISHEYE",
    "FOV",
    "SIMPLE_RADIAL_FISHEYE",
    "RADIAL_FISHEYE",
    "THIN_PRISM_FISHEYE",
    "RAD_TAN_THIN_PRISM_FISHEYE",
    "SIMPLE_FISHEYE",
    "FISHEYE",
    "EUCM",
}


@dataclass(frozen=True)
class _ColmapCamera:
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class _ColmapImage:
    image_id: int
    quaternion: tuple[float, float, float, float]  # (w, x, y, z)
    translation: tuple[float, float, float]
    camera_id: int
    name: str
    points2d: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # x, y, point3D id


def read_colmap(model_dir: str | Path) -> list[PosedImage]:
    """Read a COLMAP sparse model folder (``points3D`` is not needed and not read).

    The binary files ``cameras.bin`` + ``images.bin`` are read when both exist, else the text
    files ``cameras.txt`` + ``images.txt`` (COLMAP's own ``Reconstruction::Read`` also prefers
    binary).

    COLMAP stores each image's pose as world-to-camera (``cam_from_world``) quaternion
    ``(QW, QX, QY, QZ)`` (Hamilton, w first) and translation, with OpenCV camera axes, so the
    extrinsics are used as they are. Its principal point puts the top-left pixel's centre at
    ``(0.5, 0.5)``; it is shifted by -0.5 to mvdepth's integer-centred pixels.

    Accepted camera models: ``SIMPLE_PINHOLE``, ``PINHOLE``, and ``SIMPLE_RADIAL``, ``RADIAL``,
    ``OPENCV``, ``FULL_OPENCV``, ``SIMPLE_DIVISION``, ``DIVISION`` when all their distortion
    coefficients are exactly 0. Distorted images must be undistorted first (``colmap
    image_undistorter`` writes a ``PINHOLE`` model next to the undistorted images); fisheye and
    spherical models are rejected.

    Raises:
        CameraFormatError: missing or malformed files, an unsupported or distorted camera, an
            image whose camera id is not in the cameras file, or duplicate image names.
    """
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise CameraFormatError(f"{model_dir}: not a COLMAP model folder (not a directory)")
    if (model_dir / "cameras.bin").is_file() and (model_dir / "images.bin").is_file():
        cameras_path, images_path = model_dir / "cameras.bin", model_dir / "images.bin"
        cameras = _read_colmap_cameras_bin(cameras_path)
        images = _read_colmap_images_bin(images_path)
    elif (model_dir / "cameras.txt").is_file() and (model_dir / "images.txt").is_file():
        cameras_path, images_path = model_dir / "cameras.txt", model_dir / "images.txt"
        cameras = _read_colmap_cameras_txt(cameras_path)
        images = _read_colmap_images_txt(images_path)
    else:
        raise CameraFormatError(_missing_colmap_model_message(model_dir))

    posed = []
    intrinsics_cache: dict[int, np.ndarray] = {}
    for image in images:
        where = f"{images_path}: image {image.image_id} ({image.name!r})"
        camera = cameras.get(image.camera_id)
        if camera is None:
            raise CameraFormatError(
                f"{where}: camera id {image.camera_id} is not in {cameras_path}"
            )
        if image.camera_id not in intrinsics_cache:
            intrinsics_cache[image.camera_id] = _colmap_intrinsics(
                camera, f"{cameras_path}: camera {image.camera_id}"
            )
        quaternion = np.array(image.quaternion)
        if not np.all(np.isfinite(quaternion)) or np.linalg.norm(quaternion) == 0:
            raise CameraFormatError(f"{where}: invalid quaternion {image.quaternion}")
        extrinsics = rigid(quaternion_to_matrix(quaternion)[0], np.array(image.translation))
        posed.append(
            _posed_image(
                where,
                image.name,
                extrinsics,
                intrinsics_cache[image.camera_id],
                camera.height,
                camera.width,
            )
        )
    return _sorted_unique(posed, images_path)


@dataclass(frozen=True)
class Observations:
    """COLMAP's triangulated points where its images see them: for observation ``n``, image
    ``names[n]`` sees world point ``points[n]`` (``(N, 3)``) at pixel ``pixels[n]`` (``(N, 2)``,
    mvdepth's integer-centred convention: COLMAP's ``xy - 0.5``)."""

    names: list[str]
    points: np.ndarray
    pixels: np.ndarray


def read_colmap_observations(model_dir: str | Path) -> Observations | None:
    """The observations of a COLMAP model's ``points3D`` (``.bin`` with the binary model, else
    ``.txt``), or ``None`` when the model has no points file (cameras-only exports)."""
    model_dir = Path(model_dir)
    binary = (model_dir / "images.bin").is_file() and (model_dir / "points3D.bin").is_file()
    if binary:
        images, points = (
            _read_colmap_images_bin(model_dir / "images.bin"),
            _read_colmap_points_bin(model_dir / "points3D.bin"),
        )
    elif (model_dir / "images.txt").is_file() and (model_dir / "points3D.txt").is_file():
        images = _read_colmap_images_txt(model_dir / "images.txt")
        points = _read_colmap_points_txt(model_dir / "points3D.txt")
    else:
        return None
    names, xyz, pixels = [], [], []
    for image in images:
        for x, y, point_id in image.points2d:
            point = points.get(int(point_id))
            if point_id >= 0 and point is not None:
                names.append(image.name)
                xyz.append(point)
                pixels.append((x - 0.5, y - 0.5))
    return Observations(names, np.array(xyz).reshape(-1, 3), np.array(pixels).reshape(-1, 2))


def _read_colmap_points_txt(path: Path) -> dict[int, np.ndarray]:
    """``POINT3D_ID X Y Z R G B ERROR TRACK[]`` per line: ``{id: xyz}``."""
    points = {}
    for line_number, line in enumerate(_read_text(path).splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"{path}:{line_number}"
        if len(fields) < 8:
            raise CameraFormatError(f"{where}: expected POINT3D_ID X Y Z R G B ERROR TRACK[]")
        points[_parse(int, fields[0], where, "point id")] = np.array(
            [_parse(float, v, where, "coordinate") for v in fields[1:4]]
        )
    return points


def _read_colmap_points_bin(path: Path) -> dict[int, np.ndarray]:
    """uint64 count, then per point: uint64 id, float64 xyz[3], uint8 rgb[3], float64 error,
    uint64 track length, track x (uint32 image id, uint32 point2D index)."""
    reader = _BinaryReader(path)
    points = {}
    for _ in range(reader.read("<Q")[0]):
        point_id, x, y, z, _r, _g, _b, _error, length = reader.read("<Q3d3BdQ")
        reader.block(length * struct.calcsize("<II"), f"point {point_id}")
        points[point_id] = np.array([x, y, z])
    return points


@dataclass(frozen=True)
class CameraCheck:
    """How well cameras agree with points they observed: ``in_front`` the fraction of
    observations in front of their camera, ``reprojection_px`` the median distance between the
    projected point and its observed pixel, over ``count`` observations."""

    in_front: float
    reprojection_px: float
    count: int

    MIN_IN_FRONT = 0.9
    MAX_REPROJECTION_PX = 4.0

    @property
    def ok(self) -> bool:
        return (
            self.in_front >= self.MIN_IN_FRONT and self.reprojection_px <= self.MAX_REPROJECTION_PX
        )

    def problem(self) -> str:
        """What is wrong, for an error message (empty when :attr:`ok`)."""
        if self.ok:
            return ""
        return (
            f"the cameras disagree with the model's own 3D points: {self.in_front:.0%} of "
            f"{self.count:,} observations are in front of their camera (a good model: ~100 %) and "
            f"the median reprojection error is {self.reprojection_px:.1f} px (a good model: about "
            "1). Quaternions written x, y, z, w instead of COLMAP's w, x, y, z, camera-to-world "
            "poses where world-to-camera belong, or images scaled after calibration do this"
        )


def check_cameras(posed: list[PosedImage], observations: Observations) -> CameraCheck | None:
    """Project every observation of the images in ``posed`` with their cameras (``None`` when
    none of them has one)."""
    cameras = {p.name: p for p in posed}
    keep = [i for i, name in enumerate(observations.names) if name in cameras]
    if not keep:
        return None
    extrinsics = np.stack([cameras[observations.names[i]].extrinsics for i in keep])
    intrinsics = np.stack([cameras[observations.names[i]].intrinsics for i in keep])
    local = np.einsum("nij,nj->ni", extrinsics[:, :3, :3], observations.points[keep])
    local += extrinsics[:, :3, 3]
    front = local[:, 2] > 0
    projected = np.einsum("nij,nj->ni", intrinsics, local)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = projected[:, :2] / projected[:, 2:]
    error = np.linalg.norm(uv - observations.pixels[keep], axis=-1)
    error = np.where(front, error, np.inf)  # a point behind its camera is not seen at all
    return CameraCheck(float(front.mean()), float(np.median(error)), len(keep))


def write_colmap_text(
    folder: str | Path,
    posed: list[PosedImage],
    points: np.ndarray,
    colors: np.ndarray,
) -> Path:
    """A COLMAP text model (``cameras.txt``, ``images.txt``, ``points3D.txt``) of ``posed``
    images and a coloured cloud ``points (N, 3)`` / ``colors (N, 3)`` uint8 in their world
    frame: what Gaussian-splatting and MVS tools start from. One ``PINHOLE`` camera per image
    (COLMAP's pixel convention: the principal point shifted by +0.5), poses as COLMAP's
    world-to-camera ``(QW, QX, QY, QZ, TX, TY, TZ)``, points without tracks (they come from
    predicted depth, not from matched features). Files are written atomically."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cameras = ["# CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[] (fx fy cx cy)"]
    images = ["# IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "# POINTS2D[] (none)"]
    for i, image in enumerate(posed, start=1):
        k = image.intrinsics.tolist()
        height, width = image.size
        params = (k[0][0], k[1][1], k[0][2] + 0.5, k[1][2] + 0.5)
        cameras.append(f"{i} PINHOLE {width} {height} " + " ".join(map(repr, params)))
        quaternion = matrix_to_quaternion(image.extrinsics[:3, :3])[0]
        pose = " ".join(repr(float(v)) for v in (*quaternion, *image.extrinsics[:3, 3]))
        images += [f"{i} {pose} {i} {image.name}", ""]
    lines = ["# POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] (none)"]
    lines += [
        f"{n} {x!r} {y!r} {z!r} {r} {g} {b} 0.0"
        for n, ((x, y, z), (r, g, b)) in enumerate(
            zip(points.astype(float).tolist(), colors.astype(int).tolist(), strict=True), start=1
        )
    ]
    write_text_atomic(folder / "cameras.txt", "\n".join(cameras) + "\n")
    write_text_atomic(folder / "images.txt", "\n".join(images) + "\n")
    write_text_atomic(folder / "points3D.txt", "\n".join(lines) + "\n")
    return folder


def _missing_colmap_model_message(model_dir: Path) -> str:
    found = [name for name in _COLMAP_FILES if (model_dir / name).is_file()]
    message = (
        f"{model_dir}: not a COLMAP sparse model; it needs cameras.bin + images.bin or "
        f"cameras.txt + images.txt (found: {', '.join(found) or 'none of them'})"
    )
    # A common slip is to pass the `sparse` folder whose model is in `sparse/0`.
    nested = sorted(
        str(child)
        for child in model_dir.iterdir()
        if child.is_dir() and any((child / name).is_file() for name in _COLMAP_FILES)
    )
    if nested:
        message += f"; models found in sub-folders: {', '.join(nested)}"
    return message


def _colmap_intrinsics(camera: _ColmapCamera, where: str) -> np.ndarray:
    """Pixel ``K`` in mvdepth's integer-centred convention from a COLMAP camera."""
    model, params = camera.model, camera.params
    if model in _COLMAP_FISHEYE:
        raise CameraFormatError(
            f"{where}: unsupported camera model (fisheye) {model}; mvdepth needs pinhole images"
        )
    if model == "EQUIRECTANGULAR":
        raise CameraFormatError(
            f"{where}: unsupported camera model (spherical) {model}; mvdepth needs pinhole images"
        )
    if model in _COLMAP_ONE_FOCAL:
        fx = fy = params[0]
        cx, cy = params[1:3]
        distortion = params[3:]
    elif model in _COLMAP_TWO_FOCALS:
        fx, fy, cx, cy = params[:4]
        distortion = params[4:]
    else:
        raise CameraFormatError(f"{where}: unsupported camera model {model}")
    if any(value != 0 for value in distortion):
        raise CameraFormatError(
            f"{where}: model {model} has nonzero lens distortion {list(distortion)}; the images "
            "must be undistorted first (`colmap image_undistorter`), then read the undistorted "
            "model it writes"
        )
    return pinhole(fx, fy, cx - _HALF_PIXEL, cy - _HALF_PIXEL)


def _read_colmap_cameras_txt(path: Path) -> dict[int, _ColmapCamera]:
    """``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` per line; ``#`` starts a comment line."""
    cameras: dict[int, _ColmapCamera] = {}
    for line_number, line in enumerate(_read_text(path).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{line_number}"
        fields = line.split()
        if len(fields) < 4:
            raise CameraFormatError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        camera_id = _parse(int, fields[0], where, "camera id")
        where = f"{path}: camera {camera_id}"
        model = fields[1]
        if model not in _COLMAP_PARAM_COUNT:
            raise CameraFormatError(f"{where}: unknown camera model {model!r}")
        width = _parse(int, fields[2], where, "width")
        height = _parse(int, fields[3], where, "height")
        params = tuple(_parse(float, value, where, "parameter") for value in fields[4:])
        _add_colmap_camera(cameras, camera_id, _ColmapCamera(model, width, height, params), where)
    return cameras


def _read_colmap_images_txt(path: Path) -> list[_ColmapImage]:
    """Two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then POINTS2D.

    As in COLMAP's reader, the line after an image line is always its POINTS2D line, even
    when empty; comments and blank lines are skipped only where an image line is expected.
    The name is the rest of the line after CAMERA_ID.
    """
    images = []
    lines = iter(enumerate(_read_text(path).splitlines(), start=1))
    for line_number, line in lines:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{line_number}"
        fields = line.split(maxsplit=9)
        if len(fields) != 10:
            raise CameraFormatError(
                f"{where}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {line!r}"
            )
        image_id = _parse(int, fields[0], where, "image id")
        where = f"{path}: image {image_id} ({fields[9]!r})"
        pose = [_parse(float, value, where, "pose value") for value in fields[1:8]]
        camera_id = _parse(int, fields[8], where, "camera id")
        points = next(lines, (line_number + 1, ""))[1].split()
        if len(points) % 3:
            raise CameraFormatError(f"{where}: its POINTS2D line is not X Y POINT3D_ID triples")
        points2d = np.array([_parse(float, v, where, "POINTS2D value") for v in points])
        images.append(
            _ColmapImage(
                image_id, tuple(pose[:4]), tuple(pose[4:]), camera_id, fields[9],
                points2d.reshape(-1, 3),
            )
        )  # fmt: skip
    return images


def _read_colmap_cameras_bin(path: Path) -> dict[int, _ColmapCamera]:
    """uint64 count, then per camera: uint32 id, int32 model, uint64 width, uint64 height,
    float64 params[n(model)] (COLMAP's ``ReadCamerasBinary``; little-endian)."""
    reader = _BinaryReader(path)
    cameras: dict[int, _ColmapCamera] = {}
    for _ in range(reader.read("<Q")[0]):
        camera_id, model_id, width, height = reader.read("<IiQQ")
        where = f"{path}: camera {camera_id}"
        if model_id not in _COLMAP_MODELS:
            raise CameraFormatError(f"{where}: unknown camera model id {model_id}")
        model, num_params = _COLMAP_MODELS[model_id]
        params = reader.read(f"<{num_params}d")
        _add_colmap_camera(cameras, camera_id, _ColmapCamera(model, width, height, params), where)
    return cameras


def _read_colmap_images_bin(path: Path) -> list[_ColmapImage]:
    """uint64 count, then per image: uint32 id, float64 qvec[4] (w, x, y, z), float64 tvec[3],
    uint32 camera id, null-terminated name, uint64 n, n x (float64 x, float64 y, uint64
    point3D id) (COLMAP's ``ReadImagesBinary``; little-endian)."""
    reader = _BinaryReader(path)
    images = []
    for _ in range(reader.read("<Q")[0]):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = reader.read("<I7dI")
        name = reader.read_name(f"image {image_id}")
        num_points = reader.read("<Q")[0]
        raw = reader.block(num_points * struct.calcsize("<ddQ"), f"image {image_id} ({name!r})")
        table = np.frombuffer(raw, dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<u8")])
        ids = np.where(table["id"] == np.iinfo(np.uint64).max, -1, table["id"].astype(np.int64))
        points2d = np.stack([table["x"], table["y"], ids.astype(np.float64)], axis=-1)
        images.append(
            _ColmapImage(image_id, (qw, qx, qy, qz), (tx, ty, tz), camera_id, name, points2d)
        )
    return images


def _add_colmap_camera(
    cameras: dict[int, _ColmapCamera], camera_id: int, camera: _ColmapCamera, where: str
) -> None:
    if camera_id in cameras:
        raise CameraFormatError(f"{where}: camera id appears twice")
    expected = _COLMAP_PARAM_COUNT[camera.model]
    if len(camera.params) != expected:
        raise CameraFormatError(
            f"{where}: model {camera.model} needs {expected} parameters, got {len(camera.params)}"
        )
    cameras[camera_id] = camera


class _BinaryReader:
    """Sequential little-endian reads from a whole file, with errors naming the file."""

    def __init__(self, path: Path) -> None:
        self.path = path
        try:
            self.data = path.read_bytes()
        except OSError as error:
            raise CameraFormatError(f"{path}: cannot read ({error})") from error
        self.offset = 0

    def read(self, fmt: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.offset + size > len(self.data):
            raise CameraFormatError(f"{self.path}: file is truncated at byte {self.offset}")
        values = struct.unpack_from(fmt, self.data, self.offset)
        self.offset += size
        return values

    def read_name(self, what: str) -> str:
        end = self.data.find(b"\0", self.offset)
        if end < 0:
            raise CameraFormatError(f"{self.path}: {what}: file is truncated in the image name")
        raw = self.data[self.offset : end]
        self.offset = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as error:
            raise CameraFormatError(f"{self.path}: {what}: name is not UTF-8 {raw!r}") from error

    def block(self, size: int, what: str) -> bytes:
        if self.offset + size > len(self.data):
            raise CameraFormatError(f"{self.path}: {what}: file is truncated in its points")
        self.offset += size
        return self.data[self.offset - size : self.offset]


# --- nerfstudio ----------------------------------------------------------------------------------

_NERFSTUDIO_INTRINSICS = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_NERFSTUDIO_DISTORTION = ("k1", "k2", "k3", "k4", "p1", "p2")
# nerfstudio's CAMERA_MODEL_TO_TYPE (nerfstudio/cameras/cameras.py) maps these to PERSPECTIVE.
_NERFSTUDIO_PINHOLE = {"SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV"}
_NERFSTUDIO_FISHEYE = {"OPENCV_FISHEYE", "FISHEYE624"}


def read_nerfstudio(path: str | Path) -> list[PosedImage]:
    """Read a nerfstudio ``transforms.json``.

    Intrinsics ``fl_x, fl_y, cx, cy, w, h``, ``camera_model`` (default ``"OPENCV"``) and the
    distortion ``k1, k2, k3, k4, p1, p2`` (or a ``distortion_params`` list in that order;
    absent = 0) come from the top level; a frame that sets any of them uses its own value
    instead (instant-ngp's rule; nerfstudio's own dataparser would ignore a per-frame value when
    the top level also has it; ``ns-process-data`` never writes both). Every frame needs
    ``file_path`` (relative to the json's folder; ``name`` is it normalised, without a leading
    ``./``) and ``transform_matrix``, a 4x4 (or 3x4) camera-to-world with OpenGL/Blender camera
    axes (+x right, +y up, looking down -z); it is turned into OpenCV world-to-camera.

    ``cx, cy`` are shifted by -0.5: nerfstudio casts the ray of pixel ``(x, y)`` through
    ``(x + 0.5, y + 0.5)``, the same half-pixel convention as COLMAP.

    ``applied_transform`` / ``applied_scale`` (how nerfstudio moved the poses away from, e.g.,
    COLMAP's frame) are ignored: the poses are returned in the json's own world frame.

    Raises:
        CameraFormatError: malformed file, a missing intrinsic, a fisheye / spherical /
            non-perspective ``camera_model``, nonzero distortion, a non-rigid pose, or
            duplicate file paths.
    """
    path = Path(path)
    return _nerfstudio_from_data(path, _load_json(path))


def _nerfstudio_from_data(path: Path, meta: Any) -> list[PosedImage]:
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise CameraFormatError(f"{path}: a nerfstudio transforms.json needs a 'frames' list")
    if not meta["frames"]:
        raise CameraFormatError(f"{path}: 'frames' is empty")
    posed = [
        _nerfstudio_frame(f"{path}: frame {index}", frame, meta)
        for index, frame in enumerate(meta["frames"])
    ]
    return _sorted_unique(posed, path)


def _nerfstudio_frame(where: str, frame: Any, meta: dict) -> PosedImage:
    """One entry of ``frames``; ``meta`` (the whole file) gives the intrinsics it lacks."""
    if not isinstance(frame, dict):
        raise CameraFormatError(f"{where}: must be an object")
    file_path = frame.get("file_path")
    if not isinstance(file_path, str) or not file_path:
        raise CameraFormatError(f"{where}: needs a 'file_path' string")
    name = PurePosixPath(file_path).as_posix()
    where = f"{where} ({name!r})"

    def value(key: str, default: Any = None) -> Any:
        return frame[key] if key in frame else meta.get(key, default)

    camera_model = value("camera_model", "OPENCV")
    if camera_model in _NERFSTUDIO_FISHEYE:
        raise CameraFormatError(
            f"{where}: unsupported camera model (fisheye) {camera_model!r}; mvdepth needs "
            "undistorted pinhole images"
        )
    if camera_model not in _NERFSTUDIO_PINHOLE:
        raise CameraFormatError(
            f"{where}: unsupported camera model {camera_model!r}; mvdepth needs perspective "
            f"pinhole cameras ({', '.join(sorted(_NERFSTUDIO_PINHOLE))})"
        )

    distortion = {key: value(key, 0.0) for key in _NERFSTUDIO_DISTORTION}
    if value("distortion_params") is not None:
        distortion["distortion_params"] = value("distortion_params")
    for key, coefficients in distortion.items():
        if np.any(_float_array(coefficients, where, key) != 0):
            raise CameraFormatError(
                f"{where}: nonzero lens distortion {key}={coefficients}; the images must be "
                "undistorted first (e.g. `colmap image_undistorter`) and given pinhole intrinsics"
            )

    missing = [key for key in _NERFSTUDIO_INTRINSICS if value(key) is None]
    if missing:
        raise CameraFormatError(
            f"{where}: missing intrinsics {', '.join(missing)} (neither in the frame nor at the "
            "top level)"
        )
    fx, fy, cx, cy = (_float_scalar(value(key), where, key) for key in ("fl_x", "fl_y", "cx", "cy"))
    width = _positive_int(value("w"), where, "w")
    height = _positive_int(value("h"), where, "h")

    if "transform_matrix" not in frame:
        raise CameraFormatError(f"{where}: needs a 'transform_matrix'")
    camera_to_world = _rigid_4x4(frame["transform_matrix"], where, "transform_matrix")
    return _posed_image(
        where,
        name,
        from_opengl_camera_to_world(camera_to_world),
        pinhole(fx, fy, cx - _HALF_PIXEL, cy - _HALF_PIXEL),
        height,
        width,
    )


# --- mvdepth's JSON ------------------------------------------------------------------------------


def read_cameras_json(path: str | Path) -> list[PosedImage]:
    """Read mvdepth's camera JSON (schema in the module docstring).

    Raises:
        CameraFormatError: malformed JSON, a missing key, a wrong shape, a non-finite number, a
            rotation that is not orthonormal with det +1, intrinsics that are not an upper
            triangular zero-skew ``K`` with positive focal lengths, a non-positive size, or
            duplicate names.
    """
    path = Path(path)
    return _cameras_json_from_data(path, _load_json(path))


def _cameras_json_from_data(path: Path, data: Any) -> list[PosedImage]:
    if not isinstance(data, dict) or not isinstance(data.get("images"), list):
        raise CameraFormatError(
            f"{path}: an mvdepth cameras JSON needs an 'images' list at the top level "
            "(a nerfstudio transforms.json has 'frames' instead)"
        )
    if not data["images"]:
        raise CameraFormatError(f"{path}: 'images' is empty")
    posed = []
    for index, entry in enumerate(data["images"]):
        where = f"{path}: image {index}"
        if not isinstance(entry, dict):
            raise CameraFormatError(f"{where}: must be an object")
        name = entry.get("name")
        if not isinstance(name, str) or not name:
            raise CameraFormatError(f"{where}: needs a 'name' string")
        where = f"{path}: image {name!r}"
        missing = [
            key for key in ("extrinsics", "intrinsics", "width", "height") if key not in entry
        ]
        if missing:
            raise CameraFormatError(f"{where}: missing {', '.join(missing)}")
        extrinsics = _rigid_4x4(entry["extrinsics"], where, "extrinsics")
        intrinsics = _float_array(entry["intrinsics"], where, "intrinsics")
        if intrinsics.shape != (3, 3):
            raise CameraFormatError(
                f"{where}: intrinsics must be 3x3, got shape {intrinsics.shape}"
            )
        width = _positive_int(entry["width"], where, "width")
        height = _positive_int(entry["height"], where, "height")
        posed.append(_posed_image(where, name, extrinsics, intrinsics, height, width))
    return _sorted_unique(posed, path)


# --- Shared validation ---------------------------------------------------------------------------


def _posed_image(
    where: str,
    name: str,
    extrinsics: np.ndarray,
    intrinsics: np.ndarray,
    height: int,
    width: int,
) -> PosedImage:
    """A validated :class:`PosedImage`; ``where`` prefixes every error message."""
    if not np.all(np.isfinite(extrinsics)):
        raise CameraFormatError(f"{where}: extrinsics contain non-finite numbers")
    rotation = extrinsics[:3, :3]
    error = np.abs(rotation @ rotation.T - np.eye(3)).max()
    if error > ROTATION_TOLERANCE:
        raise CameraFormatError(
            f"{where}: rotation is not orthonormal (max |R R^T - I| = {error:.1e} > "
            f"{ROTATION_TOLERANCE:.0e})"
        )
    if np.linalg.det(rotation) <= 0:
        raise CameraFormatError(f"{where}: rotation has det <= 0 (a reflection), not +1")

    if not np.all(np.isfinite(intrinsics)):
        raise CameraFormatError(f"{where}: intrinsics contain non-finite numbers")
    fx, fy = intrinsics[0, 0], intrinsics[1, 1]
    if fx <= 0 or fy <= 0:
        raise CameraFormatError(f"{where}: focal lengths must be positive, got fx={fx}, fy={fy}")
    if abs(intrinsics[0, 1]) > 1e-9 * fx:
        raise CameraFormatError(f"{where}: intrinsics must have zero skew, got {intrinsics[0, 1]}")
    if intrinsics[1, 0] != 0 or intrinsics[2, 0] != 0 or intrinsics[2, 1] != 0:
        raise CameraFormatError(f"{where}: intrinsics must be upper triangular")
    if intrinsics[2, 2] != 1:
        raise CameraFormatError(f"{where}: intrinsics bottom row must be [0, 0, 1]")
    if height <= 0 or width <= 0:
        raise CameraFormatError(f"{where}: image size must be positive, got {width}x{height}")
    return PosedImage(name, extrinsics, intrinsics, (height, width))


def _sorted_unique(images: list[PosedImage], path: Path) -> list[PosedImage]:
    images = sorted(images, key=lambda image: image.name)
    for previous, current in pairwise(images):
        if previous.name == current.name:
            raise CameraFormatError(f"{path}: image name {current.name!r} appears twice")
    return images


def _rigid_4x4(values: Any, where: str, key: str) -> np.ndarray:
    """A 4x4 float64 matrix from nested lists of 4 rows or of the first 3 rows."""
    matrix = _float_array(values, where, key)
    if matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
    if matrix.shape != (4, 4):
        raise CameraFormatError(f"{where}: {key} must be 4x4 or 3x4, got shape {matrix.shape}")
    if np.abs(matrix[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise CameraFormatError(f"{where}: the bottom row of {key} must be [0, 0, 0, 1]")
    return matrix


def _float_array(values: Any, where: str, key: str) -> np.ndarray:
    try:
        array = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise CameraFormatError(f"{where}: {key} must be numbers ({error})") from error
    if not np.all(np.isfinite(array)):
        raise CameraFormatError(f"{where}: {key} contains non-finite numbers")
    return array


def _float_scalar(value: Any, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CameraFormatError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def _positive_int(value: Any, where: str, key: str) -> int:
    # JSON writers sometimes emit 640.0 for 640; anything else fractional is an error.
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not is_number or not math.isfinite(value) or value != int(value) or value <= 0:
        raise CameraFormatError(f"{where}: {key} must be a positive integer, got {value!r}")
    return int(value)


def _parse(kind: type, text: str, where: str, what: str) -> Any:
    try:
        return kind(text)
    except ValueError as error:
        raise CameraFormatError(
            f"{where}: {what} {text!r} is not a valid {kind.__name__}"
        ) from error


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise CameraFormatError(f"{path}: cannot read ({error})") from error


def _load_json(path: Path) -> Any:
    try:
        return json.loads(_read_text(path))
    except json.JSONDecodeError as error:
        raise CameraFormatError(f"{path}: not valid JSON ({error})") from error
