"""Scene index: every scene's frames and cameras in one compact file, built once per dataset.

Scanning a raw dataset (millions of files, per-category annotation archives) at every start is
too slow, so each loader describes its scenes once (:meth:`SceneIndex.build`) and later runs
load one ``.npz``. Building is resumable: scenes are indexed in chunks, each chunk is written
atomically as soon as it is done, and a restarted build skips finished chunks. Scenes that fail
to index are recorded with the reason and left out.

The default cache directory is ``$MVDEPTH_CACHE`` or ``$XDG_CACHE_HOME/mvdepth``
(``~/.cache/mvdepth``): dataset roots are often read-only.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from mvdepth.utils.io import atomic_path

logger = logging.getLogger(__name__)

INDEX_VERSION = 1
CHUNK_SCENES = 64


class BadSample(Exception):
    """A scene or sample that cannot be used; the message names the file and the reason."""


@dataclass
class SceneEntry:
    """One scene as a loader describes it.

    ``extrinsics (N, 4, 4)`` world-to-camera OpenCV and ``intrinsics (N, 3, 3)`` pixels of the
    frames as stored on disk (before any crop or rotation); ``frames`` are the dataset's frame
    ids; ``info`` is JSON-serialisable per-scene data the loader needs to read the frames.
    """

    scene: str
    frames: list[str]
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    info: dict = field(default_factory=dict)


def default_cache_dir() -> Path:
    """Where indices go unless ``cache_dir`` is given."""
    if "MVDEPTH_CACHE" in os.environ:
        return Path(os.environ["MVDEPTH_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "mvdepth"


def _atomic_savez(path: Path, **arrays) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


class SceneIndex:
    """Scenes of one dataset, with frames and cameras in flat arrays.

    ``frames``, ``extrinsics (F, 4, 4)`` and ``intrinsics (F, 3, 3)`` hold all scenes' frames;
    scene ``i`` owns rows ``offsets[i]:offsets[i + 1]``. ``skipped`` maps scenes left out at
    build time to the reason.
    """

    def __init__(
        self,
        dataset: str,
        scenes: list[str],
        offsets: np.ndarray,
        frames: np.ndarray,
        extrinsics: np.ndarray,
        intrinsics: np.ndarray,
        info: list[dict],
        skipped: dict[str, str] | None = None,
    ):
        self.dataset = dataset
        self.scenes = list(scenes)
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.frames = np.asarray(frames, dtype=str)
        self.extrinsics = np.asarray(extrinsics, dtype=np.float64)
        self.intrinsics = np.asarray(intrinsics, dtype=np.float64)
        self.info = list(info)
        self.skipped = dict(skipped or {})
        self._position = {scene: i for i, scene in enumerate(self.scenes)}

    def __len__(self) -> int:
        return len(self.scenes)

    def position(self, scene: str) -> int:
        """Row of ``scene`` (KeyError naming it when it is not indexed)."""
        try:
            return self._position[scene]
        except KeyError:
            raise KeyError(f"scene {scene!r} is not in the {self.dataset} index") from None

    def __getitem__(self, i: int) -> SceneEntry:
        rows = slice(self.offsets[i], self.offsets[i + 1])
        return SceneEntry(
            self.scenes[i],
            [str(f) for f in self.frames[rows]],
            self.extrinsics[rows],
            self.intrinsics[rows],
            self.info[i],
        )

    def num_frames(self, i: int) -> int:
        return int(self.offsets[i + 1] - self.offsets[i])

    def subset(self, keep: Iterable[int]) -> SceneIndex:
        """A new index with the scenes at positions ``keep`` (in that order)."""
        entries = [self[i] for i in keep]
        return SceneIndex.from_entries(self.dataset, entries, self.skipped)

    @staticmethod
    def from_entries(
        dataset: str, entries: Sequence[SceneEntry], skipped: dict[str, str] | None = None
    ) -> SceneIndex:
        counts = [len(e.frames) for e in entries]
        return SceneIndex(
            dataset,
            [e.scene for e in entries],
            np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]),
            np.array([f for e in entries for f in e.frames], dtype=str),
            np.concatenate([e.extrinsics for e in entries]) if entries else np.zeros((0, 4, 4)),
            np.concatenate([e.intrinsics for e in entries]) if entries else np.zeros((0, 3, 3)),
            [e.info for e in entries],
            skipped,
        )

    # --- storage ---------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write atomically: a crash mid-write never leaves a truncated index behind."""
        _atomic_savez(
            Path(path),
            meta=np.array(
                json.dumps(
                    {
                        "version": INDEX_VERSION,
                        "dataset": self.dataset,
                        "scenes": self.scenes,
                        "info": self.info,
                        "skipped": self.skipped,
                    }
                )
            ),
            offsets=self.offsets,
            frames=self.frames,
            extrinsics=self.extrinsics.astype(np.float64),
            intrinsics=self.intrinsics.astype(np.float64),
        )

    @staticmethod
    def load(path: str | Path) -> SceneIndex:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("version") != INDEX_VERSION:
                raise ValueError(
                    f"{path}: index version {meta.get('version')}, need {INDEX_VERSION}"
                )
            return SceneIndex(
                meta["dataset"],
                meta["scenes"],
                data["offsets"],
                data["frames"],
                data["extrinsics"],
                data["intrinsics"],
                meta["info"],
                meta["skipped"],
            )

    # --- building --------------------------------------------------------------------------

    @staticmethod
    def build(
        dataset: str,
        keys: Sequence[str],
        index_scene: Callable[[str], SceneEntry | list[SceneEntry]],
        path: str | Path,
        *,
        chunk_size: int = CHUNK_SCENES,
        progress: bool = True,
    ) -> SceneIndex:
        """Index ``keys`` with ``index_scene`` (which raises :class:`BadSample` to skip one).

        Chunks of finished scenes live in ``<path>.parts/`` until the whole index is written,
        so an interrupted build resumes where it stopped. ``index_scene`` may return several
        entries for one key (e.g. one annotation file holding many sequences); such loaders
        pass a small ``chunk_size`` so that each file is a resume point.
        """
        path = Path(path)
        parts = path.with_name(path.name + ".parts")
        parts.mkdir(parents=True, exist_ok=True)
        keys = list(keys)
        # The chunk layout depends on the key list: a changed list must not reuse old chunks.
        digest = hashlib.sha1("\n".join(keys).encode()).hexdigest()[:12]
        chunks = [keys[i : i + chunk_size] for i in range(0, len(keys), chunk_size)]
        entries: list[SceneEntry] = []
        skipped: dict[str, str] = {}
        bar = tqdm(total=len(keys), desc=f"indexing {dataset}", unit="scene", disable=not progress)
        for c, chunk in enumerate(chunks):
            part = parts / f"{digest}-{c:06d}.npz"
            if part.exists():
                done = SceneIndex.load(part)
                entries.extend(done[i] for i in range(len(done)))
                skipped.update(done.skipped)
                bar.update(len(chunk))
                continue
            chunk_entries, chunk_skipped = [], {}
            for key in chunk:
                try:
                    result = index_scene(key)
                except BadSample as error:
                    chunk_skipped[key] = str(error)
                    logger.warning("%s: skipping %s: %s", dataset, key, error)
                else:
                    chunk_entries.extend(result if isinstance(result, list) else [result])
                bar.update(1)
            SceneIndex.from_entries(dataset, chunk_entries, chunk_skipped).save(part)
            entries.extend(chunk_entries)
            skipped.update(chunk_skipped)
        bar.close()
        index = SceneIndex.from_entries(dataset, entries, skipped)
        index.save(path)
        for part in parts.glob("*.npz"):
            part.unlink()
        parts.rmdir()
        if skipped:
            logger.warning(
                "%s: %d of %d scenes skipped while indexing", dataset, len(skipped), len(keys)
            )
        return index


def index_path(dataset: str, root: str | Path, options: dict, cache_dir: str | Path | None) -> Path:
    """Cache file for ``dataset`` at ``root`` with the options that change what is indexed."""
    key = json.dumps(
        {"root": str(Path(root).resolve()), "options": options, "version": INDEX_VERSION},
        sort_keys=True,
    )
    digest = hashlib.sha1(key.encode()).hexdigest()[:16]
    base = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return base / "index" / f"{dataset}-{digest}.npz"
