"""File decoders shared by the dataset modules; each raises :class:`BadSample` naming the file."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

import cv2
import numpy as np

from mvdepth.data.index import BadSample


def read_rgb(path: str | Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB; RGBA is composited on white (VGGT's inference convention)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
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


def read_png16(path: str | Path) -> np.ndarray:
    """A 16-bit single-channel PNG as ``(H, W)`` uint16."""
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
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
