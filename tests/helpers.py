"""Helpers shared by the test modules: the tiny training config every trainer test uses."""

from __future__ import annotations

import sys
from pathlib import Path

from omegaconf import DictConfig

TINY_TRAIN = (
    "experiment=demo", "train.log_every=1", "train.tensorboard=false", "data.image_width=56",
    "data.max_images=4", "data.views=[2,2]", "data.val.0.items=2",
    "data.val.0.image_size=[28,56]", "model.backbone.embed_dim=32",
    "model.aggregator.embed_dim=32",
)  # fmt: skip
"""Overrides of the demo experiment that train a step in well under a second on one core."""


def tiny_config(run_dir: str | Path, *overrides: str) -> DictConfig:
    """The composed tiny training config in ``run_dir``, with ``overrides`` on top."""
    from mvdepth.config import compose

    return compose([*TINY_TRAIN, f"run_dir={run_dir}", *overrides])


def train_command(run_dir: str | Path, *overrides: str) -> list[str]:
    """``mvdepth-train`` of :func:`tiny_config` as a subprocess command line."""
    return [
        sys.executable,
        "-m",
        "mvdepth.train.cli",
        *TINY_TRAIN,
        f"run_dir={run_dir}",
        *overrides,
    ]


def train_finished_run(run_dir: str | Path) -> Path:
    """A finished tiny run in ``run_dir``: checkpoints at steps 1 and 2, and model.safetensors."""
    from mvdepth.train.trainer import Trainer

    config = tiny_config(run_dir, "train.steps=2", "train.save_every=1", "train.val_every=2")
    Trainer(config).run()
    return Path(run_dir)


def copy_run(run: Path, to: Path) -> Path:
    """A copy of the run folder ``run`` at ``to`` (to break without touching a shared one)."""
    import shutil

    shutil.copytree(run, to)
    return to
