"""What every camera reader of :mod:`mvdepth.export` shares: the type they return, their
error, their validation, and the check of cameras against the points they observed.

- :class:`PosedImage`: one image's camera in mvdepth's conventions (those of
  :mod:`mvdepth.geometry.camera`), whatever format it was read from:

  - ``extrinsics``: ``(4, 4)`` float64 **world-to-camera**, ``x_cam = R @ x_world + t``,
    OpenCV camera axes (+x right, +y down, +z forward), in the source's world frame and units;
  - ``intrinsics``: ``(3, 3)`` float64 pixel matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
    for the image at ``size``, with the centre of pixel ``(x, y)`` at ``(u, v) = (x, y)``
    (integer-centred, like OpenCV);
  - ``size``: ``(height, width)`` the camera was calibrated for.

- :class:`CameraFormatError`: raised for every malformed or unsupported input, naming the file
  and the image or camera at fault.
- The validation every format's values pass before they become a :class:`PosedImage`
  (``posed_image``: finite numbers, a rotation orthonormal with det +1, an upper triangular
  zero-skew ``K`` with positive focal lengths, a positive size; ``sorted_unique``: sorted,
  unique names) and the parsers of matrices, numbers and files they share (``rigid_4x4``,
  ``float_array``, ``float_scalar``, ``positive_int``, ``parse_field``, ``read_text_file``,
  ``load_json_file``). The ``_`` names are for the format modules of this package, not for users.
- ``HALF_PIXEL``: the principal-point shift between COLMAP's and nerfstudio's pixel-centre
  convention and mvdepth's.
- :class:`Observations`, :func:`check_cameras`, :class:`CameraCheck`: how well cameras agree
  with the 3D points they observed (COLMAP's ``points3D`` tracks, read by
  :func:`mvdepth.export.colmap.read_colmap_observations`).

Imports: this is the bottom of the camera modules; it imports nothing from
:mod:`mvdepth.export` (only :mod:`mvdepth.errors` and :mod:`mvdepth.geometry`). The format
modules (:mod:`~mvdepth.export.colmap`, :mod:`~mvdepth.export.nerfstudio`,
:mod:`~mvdepth.export.camera_json`) import it, and :mod:`mvdepth.export.cameras` imports them
all, so no import runs upward or in a circle.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from mvdepth.errors import UserError
from mvdepth.geometry.camera import ROTATION_TOLERANCE

__all__ = [
    "CameraCheck",
    "CameraFormatError",
    "Observations",
    "PosedImage",
    "check_cameras",
]

# COLMAP and nerfstudio both put the centre of the top-left pixel at (0.5, 0.5), mvdepth at
# (0, 0): their principal points are this much larger than ours.
#  - COLMAP, src/colmap/sensor/models.h: "The camera models follow the convention that the upper
#    left image corner has the coordinate (0, 0), the lower right corner (width, height), i.e.
#    that the upper left pixel center has coordinate (0.5, 0.5)"; doc/cameras.rst says the same.
#  - nerfstudio, nerfstudio/cameras/cameras.py: rays go through ``get_image_coords(pixel_offset
#    =0.5)``, i.e. pixel index + 0.5, with direction ``((x - cx) / fx, (y - cy) / fy)``; and
#    ``ns-process-data`` (process_data/colmap_utils.py) copies COLMAP's cx, cy unchanged.
HALF_PIXEL = 0.5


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


# --- Checks against observed points ---------------------------------------------------------------


@dataclass(frozen=True)
class Observations:
    """COLMAP's triangulated points where its images see them: for observation ``n``, image
    ``names[n]`` sees world point ``points[n]`` (``(N, 3)``) at pixel ``pixels[n]`` (``(N, 2)``,
    mvdepth's integer-centred convention: COLMAP's ``xy - 0.5``)."""

    names: list[str]
    points: np.ndarray
    pixels: np.ndarray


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


# --- Shared validation ---------------------------------------------------------------------------


def posed_image(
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


def sorted_unique(images: list[PosedImage], path: Path) -> list[PosedImage]:
    images = sorted(images, key=lambda image: image.name)
    for previous, current in pairwise(images):
        if previous.name == current.name:
            raise CameraFormatError(f"{path}: image name {current.name!r} appears twice")
    return images


def rigid_4x4(values: Any, where: str, key: str) -> np.ndarray:
    """A 4x4 float64 matrix from nested lists of 4 rows or of the first 3 rows."""
    matrix = float_array(values, where, key)
    if matrix.shape == (3, 4):
        matrix = np.vstack([matrix, [0.0, 0.0, 0.0, 1.0]])
    if matrix.shape != (4, 4):
        raise CameraFormatError(f"{where}: {key} must be 4x4 or 3x4, got shape {matrix.shape}")
    if np.abs(matrix[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise CameraFormatError(f"{where}: the bottom row of {key} must be [0, 0, 0, 1]")
    return matrix


def float_array(values: Any, where: str, key: str) -> np.ndarray:
    try:
        array = np.array(values, dtype=np.float64)
    except (TypeError, ValueError) as error:
        raise CameraFormatError(f"{where}: {key} must be numbers ({error})") from error
    if not np.all(np.isfinite(array)):
        raise CameraFormatError(f"{where}: {key} contains non-finite numbers")
    return array


def float_scalar(value: Any, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise CameraFormatError(f"{where}: {key} must be a finite number, got {value!r}")
    return float(value)


def positive_int(value: Any, where: str, key: str) -> int:
    # JSON writers sometimes emit 640.0 for 640; anything else fractional is an error.
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not is_number or not math.isfinite(value) or value != int(value) or value <= 0:
        raise CameraFormatError(f"{where}: {key} must be a positive integer, got {value!r}")
    return int(value)


def parse_field(kind: type, text: str, where: str, what: str) -> Any:
    try:
        return kind(text)
    except ValueError as error:
        raise CameraFormatError(
            f"{where}: {what} {text!r} is not a valid {kind.__name__}"
        ) from error


def read_text_file(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as error:
        raise CameraFormatError(f"{path}: cannot read ({error})") from error


def load_json_file(path: Path) -> Any:
    try:
        return json.loads(read_text_file(path))
    except json.JSONDecodeError as error:
        raise CameraFormatError(f"{path}: not valid JSON ({error})") from error
