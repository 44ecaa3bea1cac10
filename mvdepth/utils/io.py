"""Crash-safe file writing: write to a temporary file beside the target, then rename."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from torch import Tensor


def save_safetensors_atomic(tensors: dict[str, Tensor], path: str | Path) -> None:
    """Save ``tensors`` to ``path`` so that a crash mid-write never leaves a partial file."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file({k: v.contiguous() for k, v in tensors.items()}, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
