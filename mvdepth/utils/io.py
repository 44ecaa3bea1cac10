"""Crash-safe file writing: write to a temporary file beside the target, then rename."""

from __future__ import annotations

import errno
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from torch import Tensor


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def publish(tmp: str | Path, path: str | Path) -> None:
    """Give a finished temporary file the usual permissions and rename it onto ``path``
    (atomic on POSIX: readers see the old file or the new one, never a partial one)."""
    os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates files readable by their owner only
    os.replace(tmp, path)


TEMPORARY_SUFFIX = ".tmp"
"""Temporary files of :func:`atomic_path` are ``.<name>.<random>.tmp`` beside their target."""

_ORPHAN = re.compile(r"\..+\.[a-z0-9_]{8}" + re.escape(TEMPORARY_SUFFIX))
"""A name :func:`atomic_path` gives (``mkstemp``'s 8 random characters): nothing else is an
orphan, so a user's own ``notes.tmp`` or ``.cache.tmp`` is never removed."""


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; renamed onto ``path`` when the block ends
    without an error, removed otherwise (so a crash mid-write never leaves a partial file).

    A write that fails because the disk filled up (``ENOSPC``, or a writer's own error such as
    torch's "unexpected pos" or safetensors' ``SafetensorError`` while the device has no space
    left) is re-raised as an ``OSError``
    that says so: the file, the bytes written before it filled and the space left."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX)
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        publish(tmp, path)
    except Exception as error:  # torch's RuntimeError, safetensors' SafetensorError, OSError
        written = tmp.stat().st_size if tmp.exists() else 0
        free = shutil.disk_usage(path.parent).free
        if getattr(error, "errno", None) == errno.ENOSPC or free < (1 << 20):
            raise OSError(
                errno.ENOSPC,
                f"no space left on device writing {path}: {written:,} bytes written before "
                f"the disk filled, {free:,} bytes free ({error})",
            ) from error
        raise
    finally:
        tmp.unlink(missing_ok=True)


def remove_orphans(folder: str | Path) -> list[Path]:
    """Delete the temporary files :func:`atomic_path` left in ``folder`` when its writer was
    killed mid-write; call it only while no other process writes there (the run lock). Returns
    what was removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    orphans = [p for p in folder.iterdir() if _ORPHAN.fullmatch(p.name) and p.is_file()]
    for orphan in orphans:
        orphan.unlink(missing_ok=True)
    return orphans


def write_bytes_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (see :func:`atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | Path, text: str) -> Path:
    """:func:`write_bytes_atomic` for UTF-8 text."""
    return write_bytes_atomic(path, text.encode())


def save_safetensors_atomic(
    tensors: dict[str, Tensor], path: str | Path, metadata: dict[str, str] | None = None
) -> None:
    """Save ``tensors`` to ``path`` atomically (see :func:`atomic_path`), with the text
    ``metadata`` in the file's header if given (e.g. :func:`mvdepth.runs.config_metadata`)."""
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:
        save_file({k: v.contiguous() for k, v in tensors.items()}, str(tmp), metadata=metadata)


def append_jsonl(path: str | Path, rows: list[dict]) -> None:
    """Append ``rows`` to a JSON-lines file, one object per line.

    A run killed mid-append leaves at most a torn last line; it is closed with a newline here
    first so that the new rows stay whole (:func:`read_jsonl` skips the torn one).
    """
    import json

    path = Path(path)
    torn = False
    if path.is_file() and path.stat().st_size:
        with open(path, "rb") as f:
            f.seek(-1, os.SEEK_END)
            torn = f.read(1) != b"\n"
    with open(path, "a") as f:
        f.write(("\n" if torn else "") + "".join(json.dumps(row) + "\n" for row in rows))


def read_jsonl(path: str | Path) -> list[dict]:
    """The objects of a JSON-lines file (none if it does not exist; torn lines skipped)."""
    import json

    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue  # a run killed mid-write leaves at most a partial line
    return rows
