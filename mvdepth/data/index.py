"""Scene index: every scene's frames and cameras in one compact file, built once per dataset.

Scanning a raw dataset (millions of files, per-category annotation archives) at every start is
too slow, so each loader describes its scenes once (:meth:`SceneIndex.build`) and later runs
load one ``.npz``. Building is resumable: scenes are indexed in chunks, each chunk is written
atomically as soon as it is done, and a restarted build skips finished chunks. A scene that
fails to index (a malformed or missing annotation) is left out, recorded with the reason naming
its file, and counted; it never stops the build.

The index is keyed by what it read: per key (a scene, or a CO3D category), the size and mtime of
its annotation files and the mtime of the folders whose listing it read
(:func:`source_fingerprint`). A dataset whose keys or sources changed since its index was built
re-indexes exactly those keys and reuses the rest (:meth:`SceneIndex.build` with ``previous``).

The default cache directory is ``$MVDEPTH_CACHE`` or ``$XDG_CACHE_HOME/mvdepth``
(``~/.cache/mvdepth``): dataset roots are often read-only.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import stat
import zipfile
import zlib
from collections.abc import Callable, Iterable, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from mvdepth.utils.io import atomic_path

logger = logging.getLogger(__name__)

INDEX_VERSION = 2
CHUNK_SCENES = 64


class BadSample(Exception):
    """A scene or sample that cannot be used; the message names the file and the reason."""


PARSE_ERRORS = (
    ValueError, KeyError, TypeError, IndexError, AttributeError, OSError, EOFError, zlib.error,
)  # fmt: skip
"""What parsing a malformed annotation raises (a string where a number belongs, a list where a
dict does, a missing key, a truncated archive): :func:`naming` turns them into
:class:`BadSample`."""


@contextmanager
def naming(path: str | Path):
    """Errors while reading ``path`` become a :class:`BadSample` that names it."""
    try:
        yield
    except BadSample:
        raise
    except PARSE_ERRORS as error:
        raise BadSample(f"{path}: {type(error).__name__}: {error}") from error


@dataclass
class SkippedScene:
    """A scene left out by ``index_scene`` among several that one key holds (a CO3D category's
    sequences), with the reason naming its file."""

    scene: str
    reason: str


def source_fingerprint(root: str | Path, paths: Iterable[str | Path]) -> str:
    """A digest of the size and mtime of each file in ``paths`` (a folder: its mtime, which
    changes when entries are added, removed or renamed; a missing path: that it is missing),
    named relative to ``root``."""
    digest = hashlib.sha1()
    for path in paths:
        path = Path(path)
        name = path.relative_to(root) if path.is_relative_to(root) else path
        try:
            info = os.stat(path)
        except FileNotFoundError:
            digest.update(f"{name}\0missing\n".encode())
            continue
        size = 0 if stat.S_ISDIR(info.st_mode) else info.st_size
        digest.update(f"{name}\0{size}\0{info.st_mtime_ns}\n".encode())
    return digest.hexdigest()[:16]


@dataclass
class SceneEntry:
    """One scene as a loader describes it.

    ``extrinsics (N, 4, 4)`` world-to-camera OpenCV and ``intrinsics (N, 3, 3)`` pixels of the
    frames as stored on disk (before any crop or rotation); ``frames`` are the dataset's frame
    ids; ``info`` is JSON-serialisable per-scene data the loader needs to read the frames;
    ``key`` is the index key it was read under (set by :meth:`SceneIndex.build`).
    """

    scene: str
    frames: list[str]
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    info: dict = field(default_factory=dict)
    key: str = ""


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
    scene ``i`` owns rows ``offsets[i]:offsets[i + 1]`` and was read under index key
    ``keys[i]``. ``skipped`` maps scenes left out at build time to the reason (``skipped_keys``:
    to their key); ``sources`` maps every indexed key to its :func:`source_fingerprint`.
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
        *,
        keys: list[str] | None = None,
        skipped_keys: dict[str, str] | None = None,
        sources: dict[str, str] | None = None,
    ):
        self.dataset = dataset
        self.scenes = list(scenes)
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.frames = np.asarray(frames, dtype=str)
        self.extrinsics = np.asarray(extrinsics, dtype=np.float64)
        self.intrinsics = np.asarray(intrinsics, dtype=np.float64)
        self.info = list(info)
        self.skipped = dict(skipped or {})
        self.keys = list(keys) if keys is not None else [""] * len(self.scenes)
        self.skipped_keys = dict(skipped_keys or {})
        self.sources = dict(sources or {})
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
            self.keys[i],
        )

    def num_frames(self, i: int) -> int:
        return int(self.offsets[i + 1] - self.offsets[i])

    def subset(self, keep: Iterable[int]) -> SceneIndex:
        """A new index with the scenes at positions ``keep`` (in that order)."""
        entries = [self[i] for i in keep]
        return SceneIndex.from_entries(
            self.dataset, entries, self.skipped, self.skipped_keys, self.sources
        )

    @staticmethod
    def from_entries(
        dataset: str,
        entries: Sequence[SceneEntry],
        skipped: dict[str, str] | None = None,
        skipped_keys: dict[str, str] | None = None,
        sources: dict[str, str] | None = None,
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
            keys=[e.key for e in entries],
            skipped_keys=skipped_keys,
            sources=sources,
        )

    # --- storage ---------------------------------------------------------------------------

    def save(self, path: str | Path) -> None:
        """Write atomically: a crash mid-write never leaves a truncated index behind."""
        meta = {
            "version": INDEX_VERSION,
            "dataset": self.dataset,
            "scenes": self.scenes,
            "keys": self.keys,
            "info": self.info,
            "skipped": self.skipped,
            "skipped_keys": self.skipped_keys,
            "sources": self.sources,
        }
        _atomic_savez(
            Path(path),
            meta=np.array(json.dumps(meta)),
            offsets=self.offsets,
            frames=self.frames,
            extrinsics=self.extrinsics.astype(np.float64),
            intrinsics=self.intrinsics.astype(np.float64),
        )

    @staticmethod
    def load(path: str | Path) -> SceneIndex:
        """Read an index; ``ValueError`` naming ``path`` when it is unreadable or of another
        :data:`INDEX_VERSION` (the dataset then rebuilds it)."""
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta.get("version") != INDEX_VERSION:
                    raise ValueError(f"index version {meta.get('version')}, need {INDEX_VERSION}")
                return SceneIndex(
                    meta["dataset"],
                    meta["scenes"],
                    data["offsets"],
                    data["frames"],
                    data["extrinsics"],
                    data["intrinsics"],
                    meta["info"],
                    meta["skipped"],
                    keys=meta["keys"],
                    skipped_keys=meta["skipped_keys"],
                    sources=meta["sources"],
                )
        except (*PARSE_ERRORS, zipfile.BadZipFile) as error:
            raise ValueError(f"{path}: unreadable scene index: {error}") from error

    def by_key(self) -> dict[str, tuple[list[SceneEntry], dict[str, str]]]:
        """Per index key: its scenes and its skipped scenes with their reasons."""
        grouped: dict[str, tuple[list[SceneEntry], dict[str, str]]] = {}
        for i in range(len(self)):
            grouped.setdefault(self.keys[i], ([], {}))[0].append(self[i])
        for scene, reason in self.skipped.items():
            grouped.setdefault(self.skipped_keys.get(scene, ""), ([], {}))[1][scene] = reason
        return grouped

    # --- building --------------------------------------------------------------------------

    @staticmethod
    def build(
        dataset: str,
        sources: dict[str, str],
        index_scene: Callable[[str], SceneEntry | list[SceneEntry | SkippedScene]],
        path: str | Path,
        *,
        previous: SceneIndex | None = None,
        chunk_size: int = CHUNK_SCENES,
        progress: bool = True,
    ) -> SceneIndex:
        """Index the keys of ``sources`` (key -> :func:`source_fingerprint`, in order) with
        ``index_scene``, reusing from ``previous`` every key whose fingerprint is unchanged.

        ``index_scene`` raises :class:`BadSample` (or, from a malformed file, one of
        :data:`PARSE_ERRORS`) to skip its key, or returns several entries for one key (one
        annotation file holding many sequences), among them :class:`SkippedScene` for those
        left out. Chunks of finished keys live in ``<path>.parts/`` until the whole index is
        written, so an interrupted build resumes where it stopped; loaders whose keys are
        large files pass a small ``chunk_size`` so that each file is a resume point.
        """
        path = Path(path)
        done: dict[str, tuple[list[SceneEntry], dict[str, str]]] = {}
        if previous is not None:
            old = previous.by_key()
            done = {
                key: old.get(key, ([], {}))
                for key, fingerprint in sources.items()
                if previous.sources.get(key) == fingerprint
            }
        todo = [key for key in sources if key not in done]
        parts = path.with_name(path.name + ".parts")
        parts.mkdir(parents=True, exist_ok=True)
        # A chunk holds what its keys' sources were when it was read: a changed key or source
        # must not reuse it.
        digest = hashlib.sha1("".join(f"{k}\0{sources[k]}\n" for k in todo).encode())
        digest = digest.hexdigest()[:12]
        bar = tqdm(total=len(todo), desc=f"indexing {dataset}", unit="key", disable=not progress)
        for c in range(0, len(todo), chunk_size):
            chunk = todo[c : c + chunk_size]
            part = parts / f"{digest}-{c // chunk_size:06d}.npz"
            if part.exists():
                grouped = SceneIndex.load(part).by_key()
                done.update({key: grouped.get(key, ([], {})) for key in chunk})
                bar.update(len(chunk))
                continue
            for key in chunk:
                done[key] = _index_key(dataset, key, index_scene)
                bar.update(1)
            SceneIndex._assemble(dataset, chunk, done, sources).save(part)
        bar.close()
        index = SceneIndex._assemble(dataset, list(sources), done, sources)
        index.save(path)
        for part in parts.glob("*.npz"):
            part.unlink()
        parts.rmdir()
        if index.skipped:
            logger.warning(
                "%s: %d scenes skipped while indexing (%d keys read)",
                dataset, len(index.skipped), len(sources),
            )  # fmt: skip
        return index

    @staticmethod
    def _assemble(dataset, keys, done, sources) -> SceneIndex:
        entries, skipped, skipped_keys = [], {}, {}
        for key in keys:
            scenes, skips = done[key]
            entries += scenes
            skipped.update(skips)
            skipped_keys.update(dict.fromkeys(skips, key))
        return SceneIndex.from_entries(
            dataset, entries, skipped, skipped_keys, {k: sources[k] for k in keys}
        )


def _index_key(dataset: str, key: str, index_scene) -> tuple[list[SceneEntry], dict[str, str]]:
    """One key's scenes and skipped scenes; a failure skips the key, never the build."""
    try:
        result = index_scene(key)
    except (BadSample, *PARSE_ERRORS) as error:
        # Loaders name the file in a BadSample; anything else gets the key and the error type.
        reason = str(error) if isinstance(error, BadSample) else f"{type(error).__name__}: {error}"
        logger.warning("%s: skipping %s: %s", dataset, key, reason)
        return [], {key: reason}
    scenes, skipped = [], {}
    for item in result if isinstance(result, list) else [result]:
        if isinstance(item, SkippedScene):
            logger.warning("%s: skipping %s: %s", dataset, item.scene, item.reason)
            skipped[item.scene] = item.reason
        else:
            item.key = key
            scenes.append(item)
    return scenes, skipped


def index_path(dataset: str, root: str | Path, options: dict, cache_dir: str | Path | None) -> Path:
    """Cache file for ``dataset`` at ``root`` with the options that change what is indexed."""
    key = json.dumps(
        {"root": str(Path(root).resolve()), "options": options, "version": INDEX_VERSION},
        sort_keys=True,
    )
    digest = hashlib.sha1(key.encode()).hexdigest()[:16]
    base = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    return base / "index" / f"{dataset}-{digest}.npz"
