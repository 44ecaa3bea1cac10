"""nerfstudio's ``transforms.json`` (also instant-ngp's), read into
:class:`~mvdepth.export.camera_checks.PosedImage`.

What the file stores, and how it is converted:

- per frame, ``file_path`` (relative to the json's folder; the image's name) and
  ``transform_matrix``, a 4x4 (or 3x4) **camera-to-world** with OpenGL/Blender camera axes
  (+x right, +y up, looking down -z): inverted and its axes flipped into mvdepth's
  **world-to-camera** with OpenCV axes (+x right, +y down, +z forward)
  (:func:`~mvdepth.geometry.conventions.from_opengl_camera_to_world`);
- at the top level, or per frame, the pixel intrinsics ``fl_x, fl_y, cx, cy, w, h``, a
  ``camera_model`` and distortion coefficients. nerfstudio casts the ray of pixel ``(x, y)``
  through ``(x + 0.5, y + 0.5)``: ``cx, cy`` are shifted by -0.5 to mvdepth's integer-centred
  pixels. Only perspective models with zero distortion are accepted.

Imports: only :mod:`mvdepth.export.camera_checks` from this package (the shared types and
validation); :mod:`mvdepth.export.cameras` imports this module, never the other way round.
"""

from __future__ import annotations

from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from mvdepth.export.camera_checks import (
    HALF_PIXEL,
    CameraFormatError,
    PosedImage,
    float_array,
    float_scalar,
    load_json_file,
    posed_image,
    positive_int,
    rigid_4x4,
    sorted_unique,
)
from mvdepth.geometry.conventions import from_opengl_camera_to_world, pinhole

__all__ = ["read_nerfstudio"]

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
    return _nerfstudio_from_data(path, load_json_file(path))


def _nerfstudio_from_data(path: Path, meta: Any) -> list[PosedImage]:
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise CameraFormatError(f"{path}: a nerfstudio transforms.json needs a 'frames' list")
    if not meta["frames"]:
        raise CameraFormatError(f"{path}: 'frames' is empty")
    posed = [
        _nerfstudio_frame(f"{path}: frame {index}", frame, meta)
        for index, frame in enumerate(meta["frames"])
    ]
    return sorted_unique(posed, path)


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
        if np.any(float_array(coefficients, where, key) != 0):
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
    fx, fy, cx, cy = (float_scalar(value(key), where, key) for key in ("fl_x", "fl_y", "cx", "cy"))
    width = positive_int(value("w"), where, "w")
    height = positive_int(value("h"), where, "h")

    if "transform_matrix" not in frame:
        raise CameraFormatError(f"{where}: needs a 'transform_matrix'")
    camera_to_world = rigid_4x4(frame["transform_matrix"], where, "transform_matrix")
    return posed_image(
        where,
        name,
        from_opengl_camera_to_world(camera_to_world),
        pinhole(fx, fy, cx - HALF_PIXEL, cy - HALF_PIXEL),
        height,
        width,
    )
