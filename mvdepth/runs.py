"""The run directory: the one place that knows where a training run keeps what.

A run directory (``run_dir``, written by :mod:`mvdepth.train.trainer`) holds

- ``config.yaml``: the resolved config the run was (last) started with;
- ``checkpoints/checkpoint-<step>.pt``: the full training state (trainable weights, optimiser,
  scheduler, step, RNG states, data position, the config), written atomically, the last
  ``train.keep`` kept;
- ``model.safetensors``: all weights, written when the run finishes (a run is complete when
  this file exists), with the config in its metadata (:data:`CONFIG_METADATA_KEY`);
- ``metrics.jsonl``: one JSON object per log or validation event, each step once;
- ``machines.jsonl``: the machine of each start (``step`` it started from and
  :func:`mvdepth.utils.machine.machine_info`): a run resumed elsewhere has one row per machine;
- ``curves.png``, ``tensorboard/``, ``eval/`` (the tables of ``mvdepth-eval``);
- ``train.log``: the console output of a run launched by ``mvdepth-study``.

Resuming (``resume=auto``) continues the newest checkpoint only when the requested config
trains the same thing: :func:`check_resume` refuses every other difference, naming the keys.
:func:`load_model` loads a model from a run, a checkpoint or a weights file (its config from
the file's metadata, else ``config.yaml`` beside it: a converted VGGT file loads alone).
"""

from __future__ import annotations

import json
import os
import random
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from mvdepth.errors import UserError
from mvdepth.utils.io import append_jsonl, atomic_path, read_jsonl, write_text_atomic
from mvdepth.utils.machine import machine_info

_CHECKPOINT = re.compile(r"checkpoint-(\d+)\.pt$")

RESUMABLE_KEYS = (
    "run_dir",
    "resume",
    "train.steps",
    "train.log_every",
    "train.val_every",
    "train.validate_at_start",
    "train.save_every",
    "train.keep",
    "train.keep_every",
    "train.tensorboard",
    "train.max_nonfinite",
    "data.num_workers",
)
"""Config keys that may change when a run resumes: where it lives, how far it goes (steps, to
extend a run), how often it logs, validates and saves, which checkpoints it keeps, and the data
workers. Any other
difference trains something else and is refused (:func:`check_resume`)."""


@dataclass(frozen=True)
class RunDir:
    """The paths of one run directory (see the module docstring)."""

    root: Path

    def __init__(self, root: str | Path):
        object.__setattr__(self, "root", Path(root))

    @property
    def config(self) -> Path:
        return self.root / "config.yaml"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def model(self) -> Path:
        return self.root / "model.safetensors"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def machines(self) -> Path:
        return self.root / "machines.jsonl"

    @property
    def curves(self) -> Path:
        return self.root / "curves.png"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tensorboard"

    @property
    def eval(self) -> Path:
        return self.root / "eval"

    @property
    def log(self) -> Path:
        """The console output of a run that ``mvdepth-study`` launched (written before the
        trainer starts, so a folder holding only it and ``.lock`` counts as empty)."""
        return self.root / "train.log"

    @property
    def complete(self) -> bool:
        """The run finished: its final weights exist."""
        return self.model.is_file()

    def record_machine(self, step: int, device: torch.device | str = "cpu") -> None:
        """Append where the run (re)starts: ``step`` and the machine's description."""
        append_jsonl(self.machines, [{"step": step, **machine_info(device)}])

    def read_machines(self) -> list[dict]:
        """The rows of :meth:`record_machine`, oldest first ([] for runs from before it)."""
        return read_jsonl(self.machines) if self.machines.is_file() else []

    def list_checkpoints(self) -> list[Path]:
        return list_checkpoints(self.checkpoints)

    def model_files(self) -> list[Path]:
        """Every checkpoint (oldest first), then the final weights if the run finished."""
        return [*self.list_checkpoints(), *([self.model] if self.complete else [])]

    @classmethod
    def of(cls, path: str | Path) -> RunDir:
        """The run directory of ``path``: the directory itself, or the run a checkpoint or a
        ``model.safetensors`` belongs to."""
        path = Path(path)
        if path.is_dir():
            return cls(path)
        parent = path.parent
        return cls(parent.parent if parent.name == "checkpoints" else parent)


# --- the run directory's lifecycle --------------------------------------------------------------

OVERWRITE = "overwrite"
"""``resume=overwrite``: move an existing run aside (:func:`move_aside`) and start afresh."""

_RUN_MARKERS = ("checkpoints", "metrics.jsonl", "model.safetensors", "machines.jsonl")


class RunDirError(UserError, ValueError):
    """``run_dir`` cannot be used as asked: it names a file, is empty, is not writable, or is a
    folder of something else; or it holds a run that the request would overwrite."""


def run_dir_state(root: str | Path) -> str:
    """``"new"`` (absent, or empty but for a lock file and :attr:`RunDir.log`) or ``"run"`` (a
    ``config.yaml`` beside a run's files); raises :class:`RunDirError` for a file, and for a
    folder that holds anything else, naming what is there, so a mistyped ``run_dir`` never
    writes into a user's folder."""
    root = Path(root)
    if not root.exists():
        return "new"
    if not root.is_dir():
        raise RunDirError(f"run_dir {root} is a file, not a folder")
    entries = sorted(p.name for p in root.iterdir() if p.name not in (".lock", "train.log"))
    if not entries:
        return "new"
    if "config.yaml" in entries and any(name in entries for name in _RUN_MARKERS):
        return "run"
    shown = ", ".join(entries[:5]) + (f" and {len(entries) - 5} more" if len(entries) > 5 else "")
    raise RunDirError(
        f"run_dir {root} is not empty and is not an mvdepth run (it holds {shown}); choose "
        "another run_dir or empty this one"
    )


def check_run_dir(run_dir, resume) -> str:
    """Refuse what would lose a run or write where it should not, before anything is written:
    an empty ``run_dir``, one that is not writable, a folder that is not a run
    (:func:`run_dir_state`), and ``resume=null`` on an existing run (``resume=auto`` continues
    it, ``resume=overwrite`` moves it aside). Returns :func:`run_dir_state`."""
    if run_dir is None or not str(run_dir).strip():
        raise RunDirError("run_dir is empty: name the folder of the run (run_dir=runs/my-run)")
    root = Path(str(run_dir))
    state = run_dir_state(root)
    existing = root if root.exists() else next(p for p in root.parents if p.exists())
    if not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise RunDirError(f"run_dir {root}: {existing} is not a writable folder")
    if state == "run" and resume in (None, "", "none", "null"):
        run = RunDir(root)
        saved = run.list_checkpoints()
        at = f"step {checkpoint_step(saved[-1])}" if saved else "no checkpoint yet"
        raise RunDirError(
            f"run_dir {root} already holds a run ({at}{', finished' if run.complete else ''}); "
            f"resume=auto continues it, resume={OVERWRITE} moves it aside and starts afresh, "
            "or choose another run_dir"
        )
    return state


def move_aside(root: str | Path) -> Path:
    """Rename the run ``root`` to ``<root>.replaced-<UTC time>`` beside it (nothing is deleted)
    while holding its lock, so no live trainer's run is moved; returns the new path."""
    import time

    root = Path(root)
    with RunLock(root):
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
        target = root.with_name(f"{root.name}.replaced-{stamp}")
        counter = 1
        while target.exists():
            counter += 1
            target = root.with_name(f"{root.name}.replaced-{stamp}-{counter}")
        root.rename(target)
    return target


# --- checkpoints --------------------------------------------------------------------------------


class RunLockedError(UserError, RuntimeError):
    """Another live process writes this run directory."""


class RunLock:
    """An OS advisory lock (``flock``) on ``<run_dir>/.lock``, held for the life of the process
    that trains into the run: the OS releases it on any exit, kill -9 included. The file names
    its holder (PID, host); a second writer refuses at once with them. A lock file left by a
    dead process holds no lock: it is taken over, and :attr:`stale` says whose it was.

    Use as a context manager or call :meth:`acquire` / :meth:`release`.
    """

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / ".lock"
        self.stale: str | None = None
        self._file = None

    def acquire(self) -> RunLock:
        import fcntl
        import socket

        self.path.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.path, "a+")  # noqa: SIM115 - held until release
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "an unknown process"
            handle.close()
            raise RunLockedError(
                f"{self.path.parent} is being written by {holder} (lock {self.path}); wait for "
                "it, stop it, or use another run_dir"
            ) from None
        handle.seek(0)
        previous = handle.read().strip()
        self.stale = previous or None  # the lock was free: whoever wrote this has exited
        handle.seek(0)
        handle.truncate()
        handle.write(f"PID {os.getpid()} on host {socket.gethostname()}")
        handle.flush()
        self._file = handle
        return self

    def release(self) -> None:
        """Clear the holder's name (a clean exit leaves no stale lock) and unlock."""
        if self._file is not None:
            self._file.seek(0)
            self._file.truncate()
            self._file.close()  # closing the descriptor releases the flock
            self._file = None

    def __enter__(self) -> RunLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def save_checkpoint(
    state: dict, folder: str | Path, step: int, keep: int = 3, keep_every: int | None = None
) -> Path:
    """Write ``state`` as ``folder/checkpoint-<step>.pt`` atomically (a kill during the save
    leaves the previous checkpoints intact, never a truncated one under a checkpoint name);
    keep the newest ``keep`` and, with ``keep_every``, every checkpoint whose step is a multiple
    of it (the ones evaluated on the full validation sets)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"checkpoint-{step:08d}.pt"
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    for old in list_checkpoints(folder)[:-keep] if keep > 0 else []:
        if keep_every and checkpoint_step(old) % keep_every == 0:
            continue
        old.unlink(missing_ok=True)
    return path


def checkpoint_step(path: str | Path) -> int:
    """The step in a ``checkpoint-<step>.pt`` name."""
    match = _CHECKPOINT.search(Path(path).name)
    if match is None:
        raise ValueError(f"{path} is not named checkpoint-<step>.pt")
    return int(match.group(1))


def list_checkpoints(folder: str | Path) -> list[Path]:
    """Complete checkpoints in ``folder``, oldest first."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _CHECKPOINT.search(p.name))]
    return [p for _, p in sorted(found)]


class CorruptCheckpointError(UserError, ValueError):
    """A checkpoint file cannot be read or is not a complete mvdepth checkpoint."""


class UnsafeCheckpointError(UserError, ValueError):
    """A ``.pt`` file holds Python objects that would run code when unpickled: it is refused,
    never loaded (mvdepth checkpoints hold only tensors, numbers, strings and containers)."""


def _legacy_numpy_globals() -> list:
    """What a checkpoint of mvdepth before 0.2 holds besides tensors: numpy's RNG state, one
    ``uint32`` array. Rebuilding an array of a plain dtype runs no code from the file, so these
    few globals are allowed (the ``numpy.core`` name is numpy 1's spelling of the same function)."""
    from numpy._core.multiarray import _reconstruct

    return [
        _reconstruct, (_reconstruct, "numpy.core.multiarray._reconstruct"), np.ndarray, np.dtype,
        type(np.dtype(np.uint32)),
    ]  # fmt: skip


def load_pt(path: str | Path, *, mmap: bool = False):
    """``torch.load`` of a checkpoint without ever running code from it: ``weights_only=True``
    (tensors, numbers, strings, containers), plus the numpy array type of older mvdepth
    checkpoints (:func:`_legacy_numpy_globals`). Any other object in the file raises
    :class:`UnsafeCheckpointError` naming the file and the object; an unreadable file raises
    :class:`CorruptCheckpointError`."""
    import pickle

    path = Path(path)
    try:
        with torch.serialization.safe_globals(_legacy_numpy_globals()):
            return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError as error:
        found = re.findall(r"Unsupported global: GLOBAL (\S+)", str(error))
        if found:
            raise UnsafeCheckpointError(
                f"{path}: refused, it holds the Python object {found[0]}, which would run code "
                "when loaded (an mvdepth checkpoint holds only tensors and numbers); do not use "
                "files of unknown origin"
            ) from None
        raise CorruptCheckpointError(f"{path}: unreadable checkpoint ({error})") from error
    except FileNotFoundError:
        raise
    except Exception as error:  # truncated, garbled, not a zip: torch raises many kinds
        message = " ".join(str(error).split())
        raise CorruptCheckpointError(
            f"{path}: unreadable checkpoint ({type(error).__name__}: {message})"
        ) from error


def read_checkpoint(path: str | Path, *, mmap: bool = False) -> dict:
    """A training checkpoint's state (loaded by :func:`load_pt`: no code from the file runs;
    ``mmap``: tensors are read only when used); :class:`CorruptCheckpointError` naming the
    file for a truncated, garbled or incomplete one, :class:`UnsafeCheckpointError` for one
    that holds code."""
    path = Path(path)
    state = load_pt(path, mmap=mmap)
    missing = [
        k for k in ("model", "config", "step") if not isinstance(state, dict) or k not in state
    ]
    if missing:
        raise CorruptCheckpointError(f"{path}: not a complete mvdepth checkpoint (no {missing})")
    return state


def newest_intact_checkpoint(folder: str | Path) -> tuple[Path, dict] | None:
    """The newest checkpoint in ``folder`` that reads, with its state; every newer unreadable
    one is skipped with a warning naming it (``None`` when there is none)."""
    import warnings

    for path in reversed(list_checkpoints(folder)):
        try:
            return path, read_checkpoint(path)
        except CorruptCheckpointError as error:
            warnings.warn(f"{error}; using the previous checkpoint", stacklevel=2)
    return None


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
    """Every RNG a training step draws from (Python, numpy's global, torch, CUDA), in types that
    ``torch.load(weights_only=True)`` reads back: numpy's state array is stored as a tensor."""
    algorithm, keys, position, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    state = {
        "python": random.getstate(),
        # Third-party code may draw from numpy's global generator.
        "numpy": {
            "algorithm": str(algorithm), "keys": torch.from_numpy(keys.astype(np.int64)),
            "position": int(position), "has_gauss": int(has_gauss), "cached": float(cached),
        },
        "torch": torch.get_rng_state(),
    }  # fmt: skip
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    """Restore :func:`rng_state` (also the tuple with a numpy array of older checkpoints)."""
    random.setstate(state["python"])
    numpy_state = state["numpy"]
    if isinstance(numpy_state, dict):
        numpy_state = (
            numpy_state["algorithm"], numpy_state["keys"].numpy().astype(np.uint32),
            numpy_state["position"], numpy_state["has_gauss"], numpy_state["cached"],
        )  # fmt: skip
    np.random.set_state(numpy_state)  # noqa: NPY002
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


# --- resume integrity ---------------------------------------------------------------------------


class ResumeMismatchError(UserError, ValueError):
    """The requested config trains something other than the checkpoint to resume."""


def _flatten(value, prefix: str = "") -> dict[str, object]:
    if isinstance(value, DictConfig):
        value = OmegaConf.to_container(value, resolve=True)
    if isinstance(value, Mapping):
        items = value.items()
    elif isinstance(value, (list, tuple)):
        items = enumerate(value)
    else:
        return {prefix: value}
    flat = {}
    for key, item in items:
        flat.update(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
    return flat or {prefix: value}


def config_differences(
    stored: Mapping | DictConfig, requested: Mapping | DictConfig, allowed: Sequence[str] = ()
) -> list[tuple[str, object, object]]:
    """``(key, stored value, requested value)`` of every leaf that differs, sorted by key
    (``"<missing>"`` where one side lacks it); keys in ``allowed``, or below one, are ignored."""
    old, new = _flatten(stored), _flatten(requested)
    missing = "<missing>"
    out = []
    for key in sorted(set(old) | set(new)):
        if any(key == a or key.startswith(a + ".") for a in allowed):
            continue
        if old.get(key, missing) != new.get(key, missing):
            out.append((key, old.get(key, missing), new.get(key, missing)))
    return out


STORED_CONFIG_UPGRADES = {
    "data.centres": "others",
    "train.val_items": None,
    "train.keep_every": None,
    "model.aggregator.frame_encoding": None,
    "pe.tadd_attention": "joint",
}
"""Keys added to the configs after runs were stored, with what those runs did: a stored config
lacking one means that value (:func:`stored_config`)."""


def stored_config(raw: Mapping | DictConfig, like: DictConfig | None = None) -> DictConfig:
    """A run's stored config (``config.yaml`` or a checkpoint's ``config``) with the keys of
    :data:`STORED_CONFIG_UPGRADES` it predates filled in, so old runs resume and load; with
    ``like`` (the requested config of a resume) only the keys that ``like`` has."""
    cfg = OmegaConf.create(raw if isinstance(raw, DictConfig) else dict(raw))
    for key, value in STORED_CONFIG_UPGRADES.items():
        if like is not None and OmegaConf.select(like, key, default=_ABSENT) is _ABSENT:
            continue
        if OmegaConf.select(cfg, key, default=_ABSENT) is _ABSENT:
            OmegaConf.update(cfg, key, value, force_add=True)
    return cfg


_ABSENT = object()


def check_resume(
    stored: Mapping | DictConfig, requested: Mapping | DictConfig, source: str | Path
) -> None:
    """Refuse to resume ``source`` (a checkpoint) with a config that trains something else.

    Raises:
        ResumeMismatchError: naming every differing key with both values; only
            :data:`RESUMABLE_KEYS` may change.
    """
    requested = OmegaConf.create(requested) if not isinstance(requested, DictConfig) else requested
    differences = config_differences(
        stored_config(stored, like=requested), requested, RESUMABLE_KEYS
    )
    if differences:
        listed = "; ".join(f"{key}: {old!r} -> {new!r}" for key, old, new in differences)
        raise ResumeMismatchError(
            f"{source} was trained with another config ({len(differences)} differing keys: "
            f"{listed}). Use another run_dir for a different run, resume={OVERWRITE} to move "
            f"this one aside and start afresh, or change only {', '.join(RESUMABLE_KEYS)}"
        )


def drop_metrics_after(path: str | Path, step: int) -> int:
    """Remove the rows of ``metrics.jsonl`` logged after ``step`` (by a run killed after its
    last checkpoint, which the resumed run logs again); returns how many were dropped."""
    path = Path(path)
    if not path.is_file():
        return 0
    rows = read_jsonl(path)
    kept = [row for row in rows if row.get("step", 0) <= step]
    if len(kept) < len(rows):
        write_text_atomic(path, "".join(json.dumps(row) + "\n" for row in kept))
    return len(rows) - len(kept)


# --- models from runs ---------------------------------------------------------------------------


def seeded_model(cfg: DictConfig) -> torch.nn.Module:
    """``build_model(cfg)`` after seeding every RNG with ``cfg.seed``: the model the trainer
    starts from. Checkpoints hold only the trainable weights, so a randomly initialised frozen
    backbone (``weights: none``, tests and the demo) is rebuilt identically from the seed."""
    from accelerate.utils import set_seed

    from mvdepth.model import build_model

    set_seed(int(cfg.seed))
    return build_model(cfg)


def load_trainable_weights(model: torch.nn.Module, weights: dict, source: str | Path) -> None:
    """Load a checkpoint's trainable weights; every trainable parameter must be there
    (:class:`mvdepth.model.build.ModelMismatchError` naming ``source`` otherwise)."""
    from mvdepth.model.build import ModelMismatchError, check_weights_fit

    check_weights_fit(model, weights, source)
    missing, unexpected = model.load_state_dict(weights, strict=False)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    lacking = sorted(trainable & set(missing))
    if unexpected or lacking:
        raise ModelMismatchError(
            f"{source} does not match this model: missing {lacking[:5]}, "
            f"unexpected {sorted(unexpected)[:5]}"
        )


def file_fingerprint(path: str | Path, block: int = 1 << 20) -> str:
    """What identifies a weights file's content without reading gigabytes: its size, its
    modification time and a SHA-256 of its first and last ``block`` bytes. Replacing the file
    (a retrained run, copied weights) changes it."""
    import hashlib

    path = Path(path)
    stat = path.stat()
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        digest.update(f.read(block))
        if stat.st_size > block:
            f.seek(max(block, stat.st_size - block))
            digest.update(f.read(block))
    return f"{stat.st_size}:{stat.st_mtime_ns}:{digest.hexdigest()[:16]}"


def training_mean_depth(path: str | Path) -> float | None:
    """The mean depth of the training targets a model file saw (the constant predictor any
    model must beat): from a checkpoint's ``depth_stats``, for ``model.safetensors`` from its
    run's newest checkpoint; ``None`` when there is none. Checkpoints are memory-mapped: only
    the two numbers are read."""
    path = Path(path)
    if path.suffix != ".pt":
        saved = RunDir.of(path).list_checkpoints()
        if not saved:
            return None
        path = saved[-1]
    state = load_pt(path, mmap=True)
    stats = state.get("depth_stats") if isinstance(state, dict) else None
    if stats is None or float(stats[1]) == 0:
        return None
    return float(stats[0] / stats[1])


def safetensors_problem(path: str | Path) -> str | None:
    """Why a ``.safetensors`` file cannot be loaded (a truncated or garbled file: its header
    does not cover the file), or ``None`` when it reads; only the header is read."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), "pt"):
            return None
    except Exception as error:  # safetensors raises its own SafetensorError for every case
        return " ".join(str(error).split())


CONFIG_METADATA_KEY = "mvdepth.config"
"""The safetensors metadata key under which a weights file carries the resolved config it was
built from (JSON text): written by ``tools/convert_vggt_checkpoint.py`` and into a run's
``model.safetensors``; :func:`load_model` reads it first, ``config.yaml`` beside the file
only for files without it."""


class MissingConfigError(UserError, FileNotFoundError):
    """A ``.safetensors`` file with no config: no ``config.yaml`` beside it, none inside it."""


class EmbeddedConfigError(UserError, ValueError):
    """A ``.safetensors`` file whose embedded config (:data:`CONFIG_METADATA_KEY`) is not a
    readable mvdepth config."""


def config_metadata(cfg: DictConfig) -> dict[str, str]:
    """The safetensors metadata that records ``cfg`` (resolved) in a weights file:
    ``{CONFIG_METADATA_KEY: <JSON>}``, read back by :func:`embedded_config`."""
    return {CONFIG_METADATA_KEY: json.dumps(OmegaConf.to_container(cfg, resolve=True))}


def embedded_config(path: str | Path) -> DictConfig | None:
    """The config recorded in the metadata of the ``.safetensors`` file ``path``
    (:func:`config_metadata`), ``None`` when it has none. The text is parsed as JSON data only
    (never evaluated) and must be a mapping with ``model``, ``pe`` and ``data`` sections and no
    ``${...}`` interpolations (a resolved config has none).

    Raises:
        CorruptCheckpointError: the file's header does not read.
        EmbeddedConfigError: the recorded text is not such a config; the message names ``path``.
    """
    from safetensors import safe_open

    try:
        with safe_open(str(path), "pt") as f:
            metadata = f.metadata() or {}
    except Exception as error:  # safetensors raises its own SafetensorError for every case
        raise CorruptCheckpointError(
            f"{path}: unreadable weights ({' '.join(str(error).split())})"
        ) from error
    text = metadata.get(CONFIG_METADATA_KEY)
    if text is None:
        return None

    def refuse(why: str) -> EmbeddedConfigError:
        return _embedded_config_error(path, why)

    try:
        raw = json.loads(text)
    except ValueError as error:
        raise refuse(f"is not JSON ({error})") from None
    if not isinstance(raw, dict):
        raise refuse(f"is a JSON {type(raw).__name__}, not a mapping")
    lacking = [k for k in ("model", "pe", "data") if not isinstance(raw.get(k), dict)]
    if lacking:
        raise refuse(f"has no {', '.join(lacking)} section")
    if _has_interpolation(raw):
        raise refuse("holds a ${...} interpolation (a stored config is resolved)")
    try:
        return OmegaConf.create(raw)
    except Exception as error:  # omegaconf's own errors for keys or values it cannot hold
        raise refuse(f"is not a config ({' '.join(str(error).split())})") from None


def _embedded_config_error(path: str | Path, why: str) -> EmbeddedConfigError:
    return EmbeddedConfigError(
        f"{path}: its embedded config (metadata {CONFIG_METADATA_KEY!r}) {why}; convert the "
        "weights again with tools/convert_vggt_checkpoint.py, or put the run's config.yaml "
        "beside the file"
    )


def _has_interpolation(value) -> bool:
    if isinstance(value, str):
        return "${" in value
    if isinstance(value, dict):
        return any(_has_interpolation(k) or _has_interpolation(v) for k, v in value.items())
    if isinstance(value, list):
        return any(_has_interpolation(v) for v in value)
    return False


def weights_config(path: str | Path) -> DictConfig:
    """The config of the ``.safetensors`` file ``path``: the one embedded in the file
    (:func:`embedded_config`: the config of exactly these weights, wherever the file was
    moved), else its run's ``config.yaml`` beside it (files written before configs were
    embedded), with :func:`stored_config`'s upgrades.

    Raises:
        MissingConfigError: neither exists; the message says how to get one.
        EmbeddedConfigError: the embedded config is unreadable.
    """
    embedded = embedded_config(path)
    if embedded is None:
        config = RunDir.of(path).config
        if config.is_file():
            return stored_config(OmegaConf.load(config))
        raise MissingConfigError(
            f"{path}: no config for these weights (no config.yaml beside it, none embedded in "
            "the file): pass the run directory or its model.safetensors, or convert VGGT "
            "weights with tools/convert_vggt_checkpoint.py, which embeds the config"
        )
    return stored_config(embedded)


def weights_step(weights: str | Path) -> int | None:
    """The training step of a run's ``model.safetensors`` (which does not store it): the step
    of the run's newest checkpoint (the trainer saves one at the last step), else the last
    step in its ``metrics.jsonl``; ``None`` for weights outside a run."""
    run = RunDir.of(weights)
    saved = run.list_checkpoints()
    if saved:
        return checkpoint_step(saved[-1])
    steps = [row["step"] for row in read_jsonl(run.metrics) if isinstance(row.get("step"), int)]
    return max(steps, default=None)


def model_file(path: str | Path) -> Path:
    """The weights file that ``path`` stands for: a file as given, a run directory's
    ``model.safetensors`` if the run finished and the file reads (:func:`safetensors_problem`),
    else its newest readable checkpoint (with a warning naming the unreadable file)."""
    import warnings

    path = Path(path)
    if path.is_dir():
        run = RunDir(path)
        problem = safetensors_problem(run.model) if run.complete else None
        if run.complete and problem is None:
            return run.model
        found = newest_intact_checkpoint(run.checkpoints)
        if found is None:
            what = (
                f"an unreadable {run.model.name} ({problem})" if problem else "no model.safetensors"
            )
            raise FileNotFoundError(f"{path}: {what} and no readable checkpoint")
        if problem is not None:
            warnings.warn(
                f"{run.model}: unreadable weights ({problem}); using {found[0]}", stacklevel=2
            )
        return found[0]
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} does not exist")
    return path


def load_model(path: str | Path, overrides: Sequence[str] = ()):
    """A trained model for inference: ``(model in eval mode, config, step)``.

    ``path``: a ``checkpoint-<step>.pt`` (its config is inside), a ``.safetensors`` with its
    config embedded (a run's ``model.safetensors``, ``tools/convert_vggt_checkpoint.py``'s
    output; step ``None``) or the run's ``config.yaml`` beside it (:func:`weights_config`), or a
    run directory (its ``model.safetensors`` if the run finished, else its newest checkpoint).
    ``overrides`` change the stored config as :func:`mvdepth.config.compose` does (``pe=none``,
    ``model.backbone.weights=/new/place.pth`` after moving files). The run's weights are loaded
    into a model built without its original weights files (``model.safetensors`` holds every
    weight; a checkpoint holds the trained ones, so only the frozen parts' files are read), and
    a randomly initialised backbone, rebuilt from the run's seed, is not warned about again.
    """
    from mvdepth.config import compose
    from mvdepth.model.build import load_model_weights

    given = Path(path)
    path = model_file(given)
    if path.suffix == ".pt":
        state = read_checkpoint(path)
        cfg, step = stored_config(state["config"]), state["step"]
    else:
        cfg, step = weights_config(path), None
    try:
        cfg = compose(overrides, base=cfg)
        build = cfg.copy()
        if path.suffix != ".pt":
            build.model.weights = None
            build.model.backbone.weights = None
        elif build.model.backbone.get("weights", "none") == "none":
            build.model.backbone.weights = None
        model = seeded_model(build)
    except (AttributeError, KeyError, TypeError, ValueError, OmegaConfBaseException) as error:
        if isinstance(error, UserError) or path.suffix == ".pt" or embedded_config(path) is None:
            raise
        # An embedded config that parsed but does not describe a model.
        why = f"does not build a model ({type(error).__name__}: {' '.join(str(error).split())})"
        raise _embedded_config_error(path, why) from error
    if path.suffix == ".pt":
        load_trainable_weights(model, state["model"], path)
        return model.eval(), cfg, step
    try:
        load_model_weights(model, path)  # all weights, strictly
    except ValueError:
        raise  # a file of another model: named by the loader
    except Exception as error:  # a truncated or garbled file
        fallback = newest_intact_checkpoint(RunDir.of(path).checkpoints) if given.is_dir() else None
        if fallback is None:
            raise CorruptCheckpointError(f"{path}: unreadable weights ({error})") from error
        import warnings

        warnings.warn(f"{path}: unreadable weights ({error}); using {fallback[0]}", stacklevel=2)
        return load_model(fallback[0], overrides)
    return model.eval(), cfg, step
