"""Fixed evaluation splits: which scenes, and which frames of each, every evaluation sees.

A split file is JSON: ``{"dataset", "split", "seed", "num_views", "sampling", "scenes":
[{"scene": id, "frames": [frame ids] | null}, ...]}``. ``frames: null`` leaves the choice to
the loader (deterministic by seed and position). Loaders read ``datasets/<name>/<split>.json``
by default and hold the ``val`` and ``test`` scenes out of ``train``.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from mvdepth.data.base import MultiViewDataset
from mvdepth.utils.io import write_text_atomic


def sample_split(
    dataset: MultiViewDataset,
    num_scenes: int | None,
    num_views: int,
    seed: int = 0,
    *,
    split: str = "val",
    exclude: Iterable[str] = (),
) -> dict:
    """Draw ``num_scenes`` scenes (all when None) of ``dataset`` and fix ``num_views`` frames each.

    Frames come from the dataset's own sampling mode (``random``, ``window`` or ``overlap``)
    with one generator per scene, so the file does not depend on the order of drawing.
    ``split`` names the fold the file is for (``val`` or ``test``); scenes in ``exclude`` (the
    other fold's) are never drawn, so the two folds are disjoint.
    """
    excluded = set(exclude)
    candidates = [i for i in range(len(dataset)) if dataset.index.scenes[i] not in excluded]
    rng = np.random.default_rng(seed)
    count = len(candidates) if num_scenes is None else min(num_scenes, len(candidates))
    positions = np.sort(rng.choice(candidates, size=count, replace=False))
    scenes = []
    for position in positions:
        frame_rng = np.random.default_rng([seed, int(position)])
        entry = dataset.index[int(position)]
        chosen = dataset.choose_frames(int(position), num_views, frame_rng)
        scenes.append({"scene": entry.scene, "frames": [entry.frames[i] for i in chosen]})
    return {
        "dataset": dataset.name,
        "split": split,
        "seed": seed,
        "num_views": num_views,
        "sampling": dataset.sampling,
        "scenes": scenes,
    }


def arkitscenes_official_split(csv_path: str | Path, fold: str = "Validation") -> dict:
    """The official ARKitScenes fold from ``*_train_val_splits.csv`` (``video_id,visit_id,fold``).

    Frames are left to the loader (``null``): the CSV names captures, not frames.
    """
    with open(csv_path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or not {"video_id", "fold"} <= set(rows[0]):
        raise ValueError(f"{csv_path} has no video_id,fold columns")
    videos = sorted(r["video_id"] for r in rows if r["fold"] == fold)
    return {
        "dataset": "arkitscenes",
        "split": "val",
        "source": Path(csv_path).name,
        "scenes": [{"scene": v, "frames": None} for v in videos],
    }


def write_split(content: dict, path: str | Path) -> None:
    """Write a split file atomically, one scene per line (readable diffs)."""
    head = {k: v for k, v in content.items() if k != "scenes"}
    lines = ",\n".join("    " + json.dumps(s) for s in content["scenes"])
    text = json.dumps(head, indent=2)[:-2] + ',\n  "scenes": [\n' + lines + "\n  ]\n}\n"
    json.loads(text)  # the hand-made layout must stay valid JSON
    write_text_atomic(path, text)
