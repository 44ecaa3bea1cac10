"""Checkpoints: written atomically, the last K kept, found again by ``resume=auto``.

A checkpoint is one ``checkpoint-<step>.pt`` holding the full training state (trainable
weights, optimiser, scheduler, step, RNG states, data-sampler state). It is written to a
temporary file in the same folder and renamed, so a kill during a save leaves the previous
checkpoints intact and never a truncated one under a checkpoint name.
"""

from __future__ import annotations

import random
import re
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from mvdepth.utils.io import atomic_path

_NAME = re.compile(r"checkpoint-(\d+)\.pt$")


def save_checkpoint(state: dict, folder: str | Path, step: int, keep: int = 3) -> Path:
    """Write ``state`` as ``folder/checkpoint-<step>.pt`` atomically; keep the newest ``keep``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"checkpoint-{step:08d}.pt"
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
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


# --- models from checkpoints ------------------------------------------------------------------


def seeded_model(cfg: DictConfig) -> torch.nn.Module:
    """``build_model(cfg)`` after seeding every RNG with ``cfg.seed``: the model the trainer
    starts from. Checkpoints hold only the trainable weights, so a randomly initialised frozen
    backbone (``weights: none``, tests and the demo) is rebuilt identically from the seed."""
    from accelerate.utils import set_seed

    from mvdepth.model import build_model

    set_seed(int(cfg.seed))
    return build_model(cfg)


def load_trainable_weights(model: torch.nn.Module, weights: dict, source: str | Path) -> None:
    """Load a checkpoint's trainable weights; every trainable parameter must be there."""
    missing, unexpected = model.load_state_dict(weights, strict=False)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    lacking = sorted(trainable & set(missing))
    if unexpected or lacking:
        raise RuntimeError(
            f"{source} does not match this model: missing {lacking[:5]}, "
            f"unexpected {sorted(unexpected)[:5]}"
        )


def load_model(path: str | Path, overrides: list[str] | tuple[str, ...] = ()):
    """A trained model for inference: ``(model in eval mode, config, step)``.

    ``path``: a ``checkpoint-<step>.pt`` (its config is inside), a ``model.safetensors`` with
    the run's ``config.yaml`` beside it, or a run directory (its ``model.safetensors`` if the run
    finished, else its newest checkpoint). ``overrides``: ``key=value`` config changes, e.g.
    ``model.backbone.weights=/new/place/dinov2.pth`` after moving files.
    """
    from mvdepth.config import apply_overrides
    from mvdepth.model.build import load_model_weights

    path = Path(path)
    if path.is_dir():
        final = path / "model.safetensors"
        found = list_checkpoints(path / "checkpoints")
        if not final.is_file() and not found:
            raise FileNotFoundError(f"{path}: no model.safetensors and no checkpoints/")
        path = final if final.is_file() else found[-1]
    if not path.is_file():
        raise FileNotFoundError(f"model file {path} does not exist")
    if path.suffix == ".pt":
        state = torch.load(path, map_location="cpu", weights_only=False)
        if not isinstance(state, dict) or "model" not in state or "config" not in state:
            raise ValueError(f"{path} is not an mvdepth training checkpoint")
        cfg, step = OmegaConf.create(state["config"]), state["step"]
    else:
        config = path.parent / "config.yaml"
        if not config.is_file():
            raise FileNotFoundError(f"{path}: the run's config.yaml is not beside it ({config})")
        cfg, step = OmegaConf.load(config), None
    model = seeded_model(apply_overrides(cfg, overrides))
    if path.suffix == ".pt":
        load_trainable_weights(model, state["model"], path)
    else:
        load_model_weights(model, path)  # all weights, strictly
    return model.eval(), cfg, step
