"""Read the cameras of a user's posed images, for prediction, into mvdepth's conventions.

Every reader returns a list of :class:`PosedImage`, sorted by name, in the conventions of
:mod:`mvdepth.geometry.camera`:

- ``extrinsics``: ``(4, 4)`` float64 **world-to-camera**, ``x_cam = R @ x_world + t``, OpenCV
  camera axes (+x right, +y down, +z forward), in the source's world frame and units;
- ``intrinsics``: ``(3, 3)`` float64 pixel matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``
  for the image at ``size``, with the centre of pixel ``(x, y)`` at ``(u, v) = (x, y)``
  (integer-centred, like OpenCV);
- ``size``: ``(height, width)`` the camera was calibrated for.

Three sources are understood (:func:`read_cameras` picks one from the path), one module each:

1. A COLMAP sparse model folder (:func:`read_colmap`, :mod:`mvdepth.export.colmap`), e.g.
   ``sparse/0`` or the ``sparse`` folder written by ``colmap image_undistorter``; the same
   module reads its points' observations (:func:`read_colmap_observations`) and writes a text
   model (:func:`write_colmap_text`).
2. A nerfstudio ``transforms.json`` (:func:`read_nerfstudio`, :mod:`mvdepth.export.nerfstudio`).
3. mvdepth's own camera JSON (:func:`read_cameras_json`, :mod:`mvdepth.export.camera_json`,
   whose docstring gives the format and every rule).

Only undistorted pinhole cameras are accepted. Every malformed or unsupported input raises
:class:`CameraFormatError`, naming the file and the image or camera at fault.

Layout: the shared part (:class:`PosedImage`, :class:`CameraFormatError`, the validation,
:func:`check_cameras` / :class:`CameraCheck` / :class:`Observations`) lives in
:mod:`mvdepth.export.camera_checks`, which imports nothing of :mod:`mvdepth.export`; the format
modules import only it; this module imports them all, holds the dispatcher
:func:`read_cameras` and re-exports every name above, so no import runs upward or in a circle.
"""

from __future__ import annotations

from pathlib import Path

from mvdepth.export.camera_checks import (
    CameraCheck,
    CameraFormatError,
    Observations,
    PosedImage,
    check_cameras,
    load_json_file,
)
from mvdepth.export.camera_json import _cameras_json_from_data, read_cameras_json
from mvdepth.export.colmap import (
    _COLMAP_FILES,
    read_colmap,
    read_colmap_observations,
    write_colmap_text,
)
from mvdepth.export.nerfstudio import _nerfstudio_from_data, read_nerfstudio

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
        data = load_json_file(path)
        if isinstance(data, dict) and "frames" in data:
            return _nerfstudio_from_data(path, data)
        return _cameras_json_from_data(path, data)
    raise CameraFormatError(
        f"{path}: cannot tell the camera format; expected a COLMAP sparse model folder "
        "(cameras.txt + images.txt or cameras.bin + images.bin), a nerfstudio transforms.json, "
        "or an mvdepth cameras .json"
    )
