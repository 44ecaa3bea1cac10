"""COLMAP sparse models: reading ``cameras``/``images`` (``.txt`` or ``.bin``) and the
observations of ``points3D``, and writing a text model.

What COLMAP stores, and how it becomes a :class:`~mvdepth.export.camera_checks.PosedImage`:

- per image (``images.txt``/``.bin``): its pose as **world-to-camera** (``cam_from_world``),
  a Hamilton quaternion ``(QW, QX, QY, QZ)`` (w first) and a translation ``(TX, TY, TZ)``,
  with OpenCV camera axes (+x right, +y down, +z forward): turned into the ``(4, 4)``
  extrinsics as they are; its camera id; its name (relative to the image folder); its
  ``POINTS2D`` (pixel and ``points3D`` id, for :func:`read_colmap_observations`);
- per camera (``cameras.txt``/``.bin``): model, width, height and parameters. Pixel
  intrinsics with the top-left pixel's centre at ``(0.5, 0.5)``: the principal point is
  shifted by -0.5 to mvdepth's integer-centred pixels (``+0.5`` on writing). Only pinhole
  models, or perspective models whose distortion is exactly zero, are accepted.

:func:`read_colmap` reads a model folder, :func:`read_colmap_observations` its points as seen
by its images (for :func:`~mvdepth.export.camera_checks.check_cameras`),
:func:`write_colmap_text` writes ``cameras.txt``, ``images.txt``, ``points3D.txt``.

Imports: only :mod:`mvdepth.export.camera_checks` from this package (the shared types and
validation); :mod:`mvdepth.export.cameras` imports this module, never the other way round.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mvdepth.export.camera_checks import (
    HALF_PIXEL,
    CameraFormatError,
    Observations,
    PosedImage,
    parse_field,
    posed_image,
    read_text_file,
    sorted_unique,
)
from mvdepth.geometry.conventions import (
    matrix_to_quaternion,
    pinhole,
    quaternion_to_matrix,
    rigid,
)
from mvdepth.utils.io import write_text_atomic

__all__ = ["read_colmap", "read_colmap_observations", "write_colmap_text"]

_COLMAP_FILES = ("cameras.txt", "images.txt", "cameras.bin", "images.bin")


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
            posed_image(
                where,
                image.name,
                extrinsics,
                intrinsics_cache[image.camera_id],
                camera.height,
                camera.width,
            )
        )
    return sorted_unique(posed, images_path)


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
    for line_number, line in enumerate(read_text_file(path).splitlines(), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"{path}:{line_number}"
        if len(fields) < 8:
            raise CameraFormatError(f"{where}: expected POINT3D_ID X Y Z R G B ERROR TRACK[]")
        points[parse_field(int, fields[0], where, "point id")] = np.array(
            [parse_field(float, v, where, "coordinate") for v in fields[1:4]]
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
    return pinhole(fx, fy, cx - HALF_PIXEL, cy - HALF_PIXEL)


def _read_colmap_cameras_txt(path: Path) -> dict[int, _ColmapCamera]:
    """``CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`` per line; ``#`` starts a comment line."""
    cameras: dict[int, _ColmapCamera] = {}
    for line_number, line in enumerate(read_text_file(path).splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{path}:{line_number}"
        fields = line.split()
        if len(fields) < 4:
            raise CameraFormatError(f"{where}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS...")
        camera_id = parse_field(int, fields[0], where, "camera id")
        where = f"{path}: camera {camera_id}"
        model = fields[1]
        if model not in _COLMAP_PARAM_COUNT:
            raise CameraFormatError(f"{where}: unknown camera model {model!r}")
        width = parse_field(int, fields[2], where, "width")
        height = parse_field(int, fields[3], where, "height")
        params = tuple(parse_field(float, value, where, "parameter") for value in fields[4:])
        _add_colmap_camera(cameras, camera_id, _ColmapCamera(model, width, height, params), where)
    return cameras


def _read_colmap_images_txt(path: Path) -> list[_ColmapImage]:
    """Two lines per image: ``IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME``, then POINTS2D.

    As in COLMAP's reader, the line after an image line is always its POINTS2D line, even
    when empty; comments and blank lines are skipped only where an image line is expected.
    The name is the rest of the line after CAMERA_ID.
    """
    images = []
    lines = iter(enumerate(read_text_file(path).splitlines(), start=1))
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
        image_id = parse_field(int, fields[0], where, "image id")
        where = f"{path}: image {image_id} ({fields[9]!r})"
        pose = [parse_field(float, value, where, "pose value") for value in fields[1:8]]
        camera_id = parse_field(int, fields[8], where, "camera id")
        points = next(lines, (line_number + 1, ""))[1].split()
        if len(points) % 3:
            raise CameraFormatError(f"{where}: its POINTS2D line is not X Y POINT3D_ID triples")
        points2d = np.array([parse_field(float, v, where, "POINTS2D value") for v in points])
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
