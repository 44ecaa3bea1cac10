"""File decoders shared by the dataset modules; each raises :class:`BadSample` naming the file.

What every reader refuses (a :class:`BadSample` naming the file, before or instead of a picture
that is partly made up):

- anything that is not a regular file (a FIFO would block the loader forever, a directory or a
  device is no image), checked before the file is opened;
- an image whose header claims more than :data:`MAX_IMAGE_PIXELS` pixels (a decompression bomb:
  a few kilobytes that decode to gigabytes), checked before decoding;
- a truncated JPEG or PNG (OpenCV decodes it into a partly grey picture without an error);
- a corrupt JPEG: marker structure out of place in the entropy-coded data
  (:func:`_jpeg_size`), or libjpeg's "Corrupt JPEG data" / "Premature end" warning while
  decoding (:func:`_decode_jpeg`); OpenCV only prints those and returns the damaged picture;
- any ``cv2.error`` of the decoder.

Cost (a 518x392 JPEG, one core): decoding takes ~1.5 ms; the structure walk and the warning
capture add ~0.1 ms.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import re
import stat
import tempfile
import threading
from pathlib import Path

import cv2
import numpy as np

from mvdepth.data.index import BadSample

MAX_IMAGE_PIXELS = 100_000_000
"""Images whose header claims more pixels (100 megapixels) are refused before decoding: a
decompression bomb (a PNG of a few kilobytes claiming 40000x40000) would otherwise take
gigabytes or end in OpenCV's own error."""

JPEG_SLACK_BYTES = 16
"""Up to this many stray bytes before the JPEG end marker are tolerated (libjpeg calls them
"extraneous bytes"; some encoders leave a byte or two of padding). Garbage that desynchronises
the Huffman decoder leaves dozens to thousands."""

_JPEG_START = b"\xff\xd8"
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_END = b"IEND\xaeB`\x82"

# JPEG markers (the byte after 0xFF). Start-of-frame: C0-CF but DHT (C4), JPG (C8), DAC (CC).
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_SOS, _EOI, _DRI = 0xDA, 0xD9, 0xDD
# After a scan: tables, restart interval, DNL, comments, APPn, the next scan or the end.
_AFTER_SCAN = frozenset({0xC4, 0xCC, 0xDB, 0xDC, _DRI, 0xFE, _SOS, _EOI, *range(0xE0, 0xF0)})
# Markers without a length field; never legal between segments (RSTn only inside a scan).
_STANDALONE = frozenset({0x01, 0xD8, *range(0xD0, 0xD8)})

_CORRUPT_JPEG = re.compile(r"Corrupt JPEG data|Premature end of JPEG|found marker|Invalid SOS")
_EXTRANEOUS = re.compile(r"Corrupt JPEG data: (\d+) extraneous bytes before marker 0xd9")


def _read_regular(path: str | Path, what: str) -> bytes:
    """The bytes of ``path``, refusing anything but a regular file before opening it (a FIFO
    would block forever) and again on the opened descriptor (the path may change between)."""
    _check_regular(path, what)
    try:
        # O_NONBLOCK: should a FIFO replace the file after the check, opening it does not block.
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
        with os.fdopen(fd, "rb") as f:
            if not stat.S_ISREG(os.fstat(f.fileno()).st_mode):
                raise BadSample(f"{what} {path} is not a regular file")
            return f.read()
    except OSError as error:
        raise BadSample(f"unreadable {what} {path}: {error.strerror}") from None


def _file_kind(mode: int) -> str:
    for test, kind in (
        (stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a named pipe"),
        (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
    ):  # fmt: skip
        if test(mode):
            return kind
    return "not a file"


def _jpeg_size(path: str | Path, data: bytes) -> tuple[int, int]:
    """``(height, width)`` from the frame header of a JPEG whose marker structure is whole.

    Walks the segments from SOI to EOI by their lengths; in each scan's entropy-coded data every
    0xFF must be a stuffed ``FF 00``, a fill byte or a restart marker in sequence (only with a
    restart interval), and the scan must end in a marker that may follow a scan. Random bytes
    written over a JPEG's body break this with near certainty once they hold a 0xFF (a garbage
    run of ~1 KB or more); a file that ends before EOI is truncated. Data after EOI is allowed
    (appended gain maps, motion-photo videos). ~60 us for a 40 KB file (numpy over the bytes).
    """
    size = len(data)
    array = np.frombuffer(data, np.uint8)
    ff = np.flatnonzero(array[:-1] == 0xFF)
    follower = array[ff + 1]
    restart = (follower >= 0xD0) & (follower <= 0xD7)
    markers = ff[(follower != 0x00) & (follower != 0xFF) & ~restart]  # scan ends
    restarts, restart_numbers = ff[restart], follower[restart].astype(np.int64) - 0xD0
    height = width = 0
    scans, restart_interval, pos = 0, 0, 2
    while True:
        if pos >= size:
            raise BadSample(f"truncated image {path}: no JPEG end-of-image marker")
        if data[pos] != 0xFF:
            raise BadSample(f"corrupt JPEG {path}: no marker at byte {pos}")
        while pos < size and data[pos] == 0xFF:  # fill bytes may precede a marker
            pos += 1
        if pos >= size:
            raise BadSample(f"truncated image {path}: no JPEG end-of-image marker")
        marker = data[pos]
        pos += 1
        if marker == _EOI:
            if not scans:
                raise BadSample(f"corrupt JPEG {path}: it ends before its image data")
            return height, width
        if marker in _STANDALONE or marker == 0x00 or (scans and marker not in _AFTER_SCAN):
            raise BadSample(f"corrupt JPEG {path}: marker 0x{marker:02X} out of place at {pos}")
        if pos + 2 > size:
            raise BadSample(f"truncated image {path}: cut in a JPEG segment header")
        length = int.from_bytes(data[pos : pos + 2], "big")
        end = pos + length
        if length < 2 or end > size:
            raise BadSample(f"truncated image {path}: JPEG segment 0x{marker:02X} cut short")
        if marker in _SOF and length >= 7:
            height = int.from_bytes(data[pos + 3 : pos + 5], "big")
            width = int.from_bytes(data[pos + 5 : pos + 7], "big")
        elif marker == _DRI and length >= 4:
            restart_interval = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker != _SOS:
            pos = end
            continue
        if not height:
            raise BadSample(f"corrupt JPEG {path}: image data before the frame header")
        scans += 1
        following = int(np.searchsorted(markers, end))
        if following == len(markers):
            raise BadSample(f"truncated image {path}: no JPEG end-of-image marker")
        scan_end = int(markers[following])
        first, last = np.searchsorted(restarts, [end, scan_end])
        numbers = restart_numbers[first:last]
        if len(numbers) and (
            not restart_interval or (numbers != np.arange(len(numbers)) % 8).any()
        ):
            raise BadSample(f"corrupt JPEG {path}: restart markers out of sequence")
        pos = scan_end
        while pos > end and data[pos - 1] == 0xFF:  # back to the first fill byte
            pos -= 1


def _png_size(path: str | Path, data: bytes) -> tuple[int, int]:
    """``(height, width)`` from a PNG's IHDR (the first chunk); refuses a PNG cut before its
    IEND chunk (OpenCV decodes it into a partly grey picture without an error)."""
    if len(data) < 24 or data[12:16] != b"IHDR":
        raise BadSample(f"corrupt PNG {path}: no IHDR header chunk")
    if not data.rstrip(b"\x00").endswith(_PNG_END):
        raise BadSample(f"truncated image {path}: no PNG IEND chunk at its end")
    return int.from_bytes(data[20:24], "big"), int.from_bytes(data[16:20], "big")


def _other_size(data: bytes) -> tuple[int, int] | None:
    """``(height, width)`` of a BMP, TIFF, WebP... from Pillow's header-only open; ``None``
    when Pillow does not know the format (OpenCV then decides, with its own 1-gigapixel cap)."""
    import warnings

    try:
        from PIL import Image
    except ImportError:  # Pillow is matplotlib's dependency; without it OpenCV's cap applies
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        try:
            with Image.open(io.BytesIO(data)) as image:
                width, height = image.size
        except Image.DecompressionBombError:  # Pillow's cap (~179 MP) is above ours
            return MAX_IMAGE_PIXELS + 1, 1
        except Exception:  # noqa: BLE001 - not Pillow's format or broken: OpenCV decides
            return None
    return height, width


# --- libjpeg's warnings --------------------------------------------------------------------
# OpenCV keeps libjpeg's default message handler: a corrupt entropy-coded segment is a warning
# printed to stderr (fd 2), and the damaged picture is returned as if it were fine. The only
# way to see it from Python is to point fd 2 at a file while decoding. fd 2 is per process:
# decodes that capture are serialised by a lock (DataLoader workers are processes, unaffected).

_capture_lock = threading.Lock()
_capture: tuple[int, int] | None = None  # (pid, fd of an unlinked temporary file)


def _reset_capture() -> None:
    """In a forked child: a fresh lock (another thread may have held the parent's) and its own
    capture file (the parent's shares its file offset with the parent)."""
    global _capture_lock, _capture
    if _capture is not None:
        os.close(_capture[1])
    _capture_lock, _capture = threading.Lock(), None


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_reset_capture)


def _decode_jpeg(buffer: np.ndarray, flags: int) -> tuple[np.ndarray | None, str]:
    """``cv2.imdecode`` of a JPEG and what libjpeg printed meanwhile (its warnings). Text that
    other threads wrote to stderr during the decode is passed on to stderr."""
    global _capture
    with _capture_lock:
        if _capture is None or _capture[0] != os.getpid():
            with tempfile.TemporaryFile() as file:  # unlinked: nothing is left on disk
                _capture = (os.getpid(), os.dup(file.fileno()))
        fd = _capture[1]
        try:
            saved = os.dup(2)
        except OSError:  # no stderr at all (a daemon): decode without the warning check
            return cv2.imdecode(buffer, flags), ""
        try:
            os.dup2(fd, 2)
            try:
                image = cv2.imdecode(buffer, flags)
            finally:
                os.dup2(saved, 2)
        finally:
            os.close(saved)
        written = os.lseek(fd, 0, os.SEEK_CUR)
        if not written:
            return image, ""
        os.lseek(fd, 0, os.SEEK_SET)
        text = os.read(fd, written).decode(errors="replace")
        os.ftruncate(fd, 0)
    ours = [line for line in text.splitlines() if _CORRUPT_JPEG.search(line)]
    others = "".join(line for line in text.splitlines(True) if not _CORRUPT_JPEG.search(line))
    if others:
        os.write(2, others.encode())
    return image, "\n".join(ours)


def _jpeg_problem(messages: str) -> str | None:
    """The first of libjpeg's warnings that means damaged image data, else ``None``."""
    for line in messages.splitlines():
        extraneous = _EXTRANEOUS.search(line)
        if extraneous and int(extraneous.group(1)) <= JPEG_SLACK_BYTES:
            continue  # a little padding before EOI: the picture itself is whole
        return line.strip()
    return None


def _decode(path: str | Path, flags: int, what: str = "image") -> np.ndarray:
    """Decode an image file with OpenCV after the checks of the module docstring."""
    data = _read_regular(path, what)
    if data[:2] == _JPEG_START:
        height, width = _jpeg_size(path, data)
    elif data[:8] == _PNG_SIGNATURE:
        height, width = _png_size(path, data)
    else:
        height, width = _other_size(data) or (0, 0)
    if height * width > MAX_IMAGE_PIXELS:
        raise BadSample(
            f"{what} {path} is {width}x{height}, over the {MAX_IMAGE_PIXELS / 1e6:g}-megapixel "
            "limit (mvdepth.data.readers.MAX_IMAGE_PIXELS)"
        )
    buffer = np.frombuffer(data, np.uint8)
    try:
        if data[:2] == _JPEG_START:
            image, messages = _decode_jpeg(buffer, flags)
            problem = _jpeg_problem(messages)
            if problem:
                raise BadSample(f"corrupt JPEG {path}: {problem} (libjpeg)")
        else:
            image = cv2.imdecode(buffer, flags)
    except cv2.error as error:
        raise BadSample(f"unreadable {what} {path}: {' '.join(str(error).split())}") from None
    if image is None:
        raise BadSample(f"unreadable {what} {path}")
    return image


def read_rgb(path: str | Path) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB; RGBA is composited on white (VGGT's inference convention).
    A damaged, oversized or non-regular file is a :class:`BadSample` naming it (module
    docstring)."""
    image = _decode(path, cv2.IMREAD_UNCHANGED)
    if image.dtype != np.uint8:
        raise BadSample(f"image {path} is {image.dtype}, expected 8-bit")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        # Integer compositing, round(c * a / 255 + 255 * (1 - a / 255)): exact, and a third of
        # the memory of float32 (c * a + 255 * (255 - a) <= 65025 fits uint16).
        alpha = image[..., 3:].astype(np.uint16)
        mixed = image[..., :3].astype(np.uint16) * alpha
        mixed += 255 * (255 - alpha) + 127
        image = (mixed // 255).astype(np.uint8)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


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
    data = _decode(path, cv2.IMREAD_UNCHANGED, "depth file")
    if data.dtype != np.uint16 or data.ndim != 2:
        raise BadSample(f"depth file {path} is {data.dtype} {data.shape}, expected 16-bit gray")
    return data


def read_mask(path: str | Path) -> np.ndarray:
    """A (1-bit or 8-bit) mask PNG as ``(H, W)`` bool, True where the pixel is set."""
    return _decode(path, cv2.IMREAD_GRAYSCALE, "mask") > 127


def _check_regular(path: str | Path, what: str) -> None:
    """Refuse a path that is not a regular file before a library opens it (and blocks)."""
    try:
        mode = os.stat(path).st_mode
    except OSError as error:
        raise BadSample(f"unreadable {what} {path}: {error.strerror}") from None
    if not stat.S_ISREG(mode):
        raise BadSample(f"{what} {path} is not a regular file ({_file_kind(mode)})")


def read_exr_channel(path: str | Path) -> np.ndarray:
    """First depth-like channel (``R``, ``Z``, ``V``, ``Y`` or the first) of an EXR as float32."""
    import OpenEXR  # OpenCV wheels ship without EXR support

    _check_regular(path, "EXR")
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
    _check_regular(path, "JSON")
    try:
        if path.suffix in (".gz", ".jgz"):
            with gzip.open(path, "rt") as f:
                return json.load(f)
        return json.loads(path.read_text())
    except (OSError, ValueError, EOFError) as error:
        raise BadSample(f"unreadable JSON {path}: {error}") from error
