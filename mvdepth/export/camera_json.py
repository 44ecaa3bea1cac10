"""mvdepth's own camera JSON, read into :class:`~mvdepth.export.camera_checks.PosedImage`.

The file stores cameras already in mvdepth's conventions, so nothing is converted, only
checked::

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

``name`` is the image's file name (a relative path such as ``"sub/x.png"`` is fine; names must
be unique). ``extrinsics`` is **world-to-camera** with OpenCV axes (+x right, +y down,
+z forward), as nested lists of 4 rows (the last one ``[0, 0, 0, 1]``) or of the first 3 rows;
its rotation part must be orthonormal with determinant +1 (to within 1e-4). ``intrinsics`` is
the pixel matrix ``K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` (upper triangular, zero skew,
positive focal lengths), integer-centred like OpenCV: the centre of an ``W x H`` image is
``((W - 1) / 2, (H - 1) / 2)``. ``width`` and ``height`` are positive integers, in pixels of
the image the intrinsics describe. All numbers must be finite; other keys are ignored.

Imports: only :mod:`mvdepth.export.camera_checks` from this package (the shared types and
validation); :mod:`mvdepth.export.cameras` imports this module, never the other way round.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mvdepth.export.camera_checks import (
    CameraFormatError,
    PosedImage,
    float_array,
    load_json_file,
    posed_image,
    positive_int,
    rigid_4x4,
    sorted_unique,
)

__all__ = ["read_cameras_json"]


def read_cameras_json(path: str | Path) -> list[PosedImage]:
    """Read mvdepth's camera JSON (schema in the module docstring).

    Raises:
        CameraFormatError: malformed JSON, a missing key, a wrong shape, a non-finite number, a
            rotation that is not orthonormal with det +1, intrinsics that are not an upper
            triangular zero-skew ``K`` with positive focal lengths, a non-positive size, or
            duplicate names.
    """
    path = Path(path)
    return _cameras_json_from_data(path, load_json_file(path))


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
        extrinsics = rigid_4x4(entry["extrinsics"], where, "extrinsics")
        intrinsics = float_array(entry["intrinsics"], where, "intrinsics")
        if intrinsics.shape != (3, 3):
            raise CameraFormatError(
                f"{where}: intrinsics must be 3x3, got shape {intrinsics.shape}"
            )
        width = positive_int(entry["width"], where, "width")
        height = positive_int(entry["height"], where, "height")
        posed.append(posed_image(where, name, extrinsics, intrinsics, height, width))
    return sorted_unique(posed, path)
