"""Checkpoints: written atomically, the last K kept, found again by ``resume=auto``.

A checkpoint is one ``checkpoint-<step>.pt`` holding the full training state (trainable
weights, optimiser, scheduler, step, RNG states, data-sampler state). It is written to a
temporary file in the same folder and renamed, so a kill during a save leaves the previous
checkpoints intact and never a truncated one under a checkpoint name.
"""

from __future__ import annotations

import os
import random
import re
import tempfile
from pathlib import Path

import numpy as np
import torch

_NAME = re.compile(r"checkpoint-(\d+)\.pt$")


def save_checkpoint(state: dict, folder: str | Path, step: int, keep: int = 3) -> Path:
    """Write ``state`` as ``folder/checkpoint-<step>.pt`` atomically; keep the newest ``keep``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"checkpoint-{step:08d}.pt"
    with tempfile.NamedTemporaryFile(
        dir=folder, prefix=".checkpoint-", suffix=".tmp", delete=False
    ) as f:
        tmp = Path(f.name)
    try:
        torch.save(state, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    for old in list_checkpoints(folder)[:-keep] if keep > 0 else []:
        old.unlink(missing_ok=True)
    return path


def list_checkpoints(folder: str | Path) -> list[Path]:
    """Complete checkpoints in ``folder``, oldest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.search(p.name))]
    return [p for _, p in sorted(found)]


def resolve_resume(resume: str | None, folder: str | Path) -> Path | None:
    """``None`` -> no resume; ``auto`` -> the newest checkpoint in ``folder`` (or none yet);
    a path -> that file (an error naming it when it does not exist)."""
    if resume in (None, "", "none", "null"):
        return None
    if resume == "auto":
        found = list_checkpoints(folder)
        return found[-1] if found else None
    path = Path(resume)
    if not path.is_file():
        raise FileNotFoundError(f"resume checkpoint {path} does not exist")
    return path


def rng_state() -> dict:
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),  # noqa: NPY002 (third-party code may use it)
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
