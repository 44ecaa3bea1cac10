"""File decoders shared by the dataset modules; each raises :class:`BadSample` naming the file."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import cv2
import numpy as np

from mvdepth.data.index import BadSample

_JPEG_END = b"\xff\xd9"
_PNG_END = b"IEND\xaeB`\x82"


def _check_complete(path: str | Path, data: bytes) -> None:
    """OpenCV decodes a truncated JPEG or PNG into a partly grey picture without an error:
    refuse files that end before their format's end marker (JPEG's EOI may be followed by a
    few bytes of padding or metadata)."""
    if data[:2] == b"\xff\xd8" and _JPEG_END not in data[-64:]:
        raise BadSample(f"truncated image {path}: no JPEG end-of-image marker")
    if data[:8] == b"\x89PNG\r\n\x1a\n" and not data.rstrip(b"\x00").endswith(_PNG_END):
        raise BadSample(f"truncated image {path}: no PNG IEND chunk at its end")


def _decode(path: str | Path, flags: int) -> np.ndarray | None:
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    _check_complete(path, data)
    return cv2.imdecode(np.frombuffer(data, np.uint8), flags)


def read_rgb(path: str | Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB; RGBA is composited on white (VGGT's inference convention).
    A truncated JPEG or PNG is an unreadable sample (:class:`BadSample` naming the file)."""
    image = _decode(path, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise BadSample(f"unreadable image {path}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.dtype != np.uint8:
        raise BadSample(f"image {path} is {image.dtype}, expected 8-bit")
    if image.shape[2] == 4:
        alpha = image[..., 3:].astype(np.float32) / 255
        image = (image[..., :3] * alpha + 255 * (1 - alpha)).round().astype(np.uint8)
    return np.ascontiguousarray(image[..., ::-1])


def read_rgb_of_size(path: str | Path, size) -> np.ndarray:
    """:func:`read_rgb`, and the image must have the ``(H, W)`` its camera record was made for
    (else its intrinsics are off by the ratio): a :class:`BadSample` naming the file."""
    image = read_rgb(path)
    if size is not None and list(image.shape[:2]) != [int(s) for s in size]:
        raise BadSample(
            f"{path} is {image.shape[0]}x{image.shape[1]}, its camera record says "
            f"{int(size[0])}x{int(size[1])}"
        )
    return image


def read_png16(path: str | Path) -> np.ndarray:
    """A 16-bit single-channel PNG as ``(H, W)`` uint16 (a truncated file is a bad sample)."""
    data = _decode(path, cv2.IMREAD_UNCHANGED)
    if data is None:
        raise BadSample(f"unreadable depth file {path}")
    if data.dtype != np.uint16 or data.ndim != 2:
        raise BadSample(f"depth file {path} is {data.dtype} {data.shape}, expected 16-bit gray")
    return data


def read_mask(path: str | Path) -> np.ndarray:
    """A (1-bit or 8-bit) mask PNG as ``(H, W)`` bool, True where the pixel is set."""
    data = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if data is None:
        raise BadSample(f"unreadable mask {path}")
    return data > 127


def read_exr_channel(path: str | Path) -> np.ndarray:
    """First depth-like channel (``R``, ``Z``, ``V``, ``Y`` or the first) of an EXR as float32."""
    import OpenEXR  # OpenCV wheels ship without EXR support

    try:
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            channels = exr.channels()
            for name in ("R", "Z", "V", "Y", *channels):
                if name in channels:
                    return np.asarray(channels[name].pixels, dtype=np.float32)
    except (OSError, RuntimeError) as error:
        raise BadSample(f"unreadable EXR {path}: {error}") from error
    raise BadSample(f"EXR {path} has no channel")


def read_json(path: str | Path):
    """JSON, gzip-compressed when the name ends in ``.gz`` / ``.jgz``."""
    path = Path(path)
    try:
        if path.suffix in (".gz", ".jgz"):
            with gzip.open(path, "rt") as f:
                return json.load(f)
        return json.loads(path.read_text())
    except (OSError, ValueError, EOFError) as error:
        raise BadSample(f"unreadable JSON {path}: {error}") from error
