"""Validation: the configured validation sets and a model's metrics on them.

Used by the trainer (validation during training) and by :mod:`mvdepth.eval` (checkpoints into
tables); it sits below both, so neither imports the other.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Iterator
from contextlib import AbstractContextManager, nullcontext

import torch
from omegaconf import DictConfig
from tqdm.auto import tqdm

from mvdepth.config import data_entries, options_of
from mvdepth.data import LOADERS, build_dataset, collate_views
from mvdepth.data.index import BadSample
from mvdepth.errors import ConfigError
from mvdepth.metrics import METRICS, Alignment, MetricMeans, depth_metrics

UNITS = ("normalised", "dataset")
"""``normalised``: the camera-normalised scale the model predicts at (the paper's figure);
``dataset``: the dataset's own units (metres for ARKitScenes and WildRGB-D), by undoing the
normalisation with each sample's ``scale``."""


SPLITS = ("val", "test")
"""What :func:`build_val_sets` can build for each configured ``data.val`` entry: its ``val``
split (curves, tuning) or the same dataset's held-out ``test`` split (docs/study-protocol.md)."""

TEST_ITEMS = 256
"""Samples of a synthetic ``test`` set (docs/study-protocol.md, "Data sets"); ``items`` caps it.
A real dataset's ``test`` set is its whole test fold (``datasets/<name>/test.json``, or
CO3D's own set lists with ``set_list``)."""

NO_TEST_FOLD = {name: cls.no_test_fold for name, cls in LOADERS.items() if cls.no_test_fold}
"""The datasets whose loaders have no ``test`` split, and why (each loader's
``no_test_fold``)."""


class NoTestFoldError(ConfigError):
    """A ``test`` split was asked of a dataset without one (:data:`NO_TEST_FOLD`)."""


def build_val_sets(
    cfg: DictConfig, items: int | None = None, split: str = "val"
) -> dict[str, tuple]:
    """``{label: (dataset, number of samples)}`` from ``cfg.data.val``; ``items`` caps each.

    Each set is built with its entry's ``seed`` (default 0), never the run's: every run of a
    study is validated on the same samples. ``split="test"`` builds each entry's dataset on its
    ``test`` split instead, with the entry's ``num_views``, ``image_size``, ``seed`` and
    ``options`` but not its ``items`` (a validation size): :data:`TEST_ITEMS` samples of
    ``synthetic``, a real dataset's whole test fold. Raises :class:`NoTestFoldError` naming the
    first entry of a dataset without one (:data:`NO_TEST_FOLD`) before any set is built."""
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    entries = data_entries(cfg, "val")
    if split == "test":
        for i, entry in enumerate(entries):
            if entry.name in NO_TEST_FOLD:
                raise NoTestFoldError(
                    f"data.val.{i} ({entry.label or entry.name}): {entry.name} has no test "
                    f"fold ({NO_TEST_FOLD[entry.name]})"
                )
    out = {}
    for entry in entries:
        options = options_of(entry)
        size = tuple(entry.image_size or (cfg.data.image_width, cfg.data.image_width))
        # The same validation samples for every run: not the training seed (which would
        # change the procedural scenes and sampled frames, and the 3-seed comparison with them).
        dataset = build_dataset(
            entry.name, entry.root, split, num_views=int(entry.num_views),
            image_size=size, seed=int(entry.seed), centres=cfg.data.centres, **options,
        )  # fmt: skip
        count = len(dataset)
        limits = (entry["items"], items) if split == "val" else (_test_items(entry), items)
        for limit in limits:
            count = count if limit is None else min(int(limit), count)
        out[entry.label or entry.name] = (dataset, count)
    return out


def _test_items(entry) -> int | None:
    """The size of an entry's ``test`` set before ``items``: :data:`TEST_ITEMS` for
    ``synthetic`` (whose length is its ``length`` option otherwise), the whole fold (``None``)
    of a real dataset."""
    return TEST_ITEMS if entry.name == "synthetic" else None


def predict_each(
    model: torch.nn.Module,
    dataset,
    indices: Iterable[int],
    *,
    device: torch.device | str = "cpu",
    autocast: Callable[[], AbstractContextManager] = nullcontext,
    progress: str | None = None,
    on_bad_sample: Callable[[BadSample], None] | None = None,
) -> Iterator[tuple[int, dict, dict, torch.Tensor]]:
    """``model``'s prediction of ``dataset[i]`` for ``i in indices``, one sample at a time.

    Yields ``(i, item, batch, depth)``: the item, its one-sample batch
    (:func:`~mvdepth.data.collate_views`, tensors on ``device``) and the predicted ``depth (1, S,
    H, W)`` in float32 at the normalised scale. The model runs in eval mode without gradients
    and gets its mode back when the loop ends. A sample the dataset cannot read
    (:class:`~mvdepth.data.index.BadSample`: an evaluation never substitutes another) is left
    out, named in a warning and handed to ``on_bad_sample``. ``progress``: a progress-bar label.
    """
    was_training = model.training
    model.eval()
    try:
        for i in tqdm(list(indices), desc=progress, disable=progress is None, unit="sample"):
            try:
                item = dataset[i]
            except BadSample as error:
                warnings.warn(f"left out of the evaluation: {error}", stacklevel=3)
                if on_bad_sample is not None:
                    on_bad_sample(error)
                continue
            batch = {
                key: value.to(device) if isinstance(value, torch.Tensor) else value
                for key, value in collate_views([item]).items()
            }
            with torch.no_grad(), autocast():
                out = model(batch["images"], batch["extrinsics"], batch["intrinsics"])
            yield i, item, batch, out["depth"].float()
    finally:
        model.train(was_training)


def evaluate_dataset(
    model: torch.nn.Module,
    dataset,
    indices: Iterable[int],
    *,
    device: torch.device | str = "cpu",
    autocast: Callable[[], AbstractContextManager] = nullcontext,
    alignment: Alignment = "none",
    max_depth: float | None = None,
    units: tuple[str, ...] = ("normalised",),
    mean_depth: float | None = None,
    progress: str | None = None,
) -> dict[str, MetricMeans]:
    """Metrics of ``model`` over ``dataset[i]`` for ``i in indices``, one sample at a time.

    A sample the dataset cannot read (:class:`~mvdepth.data.index.BadSample`: validation sets
    never substitute another) is left out, named in a warning and counted in ``excluded``.
    Returns ``{units: MetricMeans}``; with ``mean_depth`` the normalised means also hold
    ``mean_depth_l1``, the L1 of predicting that depth everywhere (a floor any model must beat).
    ``max_depth`` is in the units of each table. ``progress``: a progress-bar label.
    """
    for unit in units:
        if unit not in UNITS:
            raise ValueError(f"units must be among {UNITS}, got {unit!r}")
    extra = ("mean_depth_l1",) if mean_depth is not None else ()
    means = {unit: MetricMeans(METRICS + (extra if unit == "normalised" else ())) for unit in units}

    def exclude(_: BadSample) -> None:
        for unit in units:
            means[unit].excluded += 1

    samples = predict_each(
        model, dataset, indices, device=device, autocast=autocast, progress=progress,
        on_bad_sample=exclude,
    )  # fmt: skip
    for _, _, batch, depth in samples:
        target, valid = batch["depths"], batch["valid"]
        for unit in units:
            scale = batch["scale"] if unit == "dataset" else None
            metrics = depth_metrics(
                depth, target, valid, scale=scale, alignment=alignment, max_depth=max_depth
            )
            if unit == "normalised" and mean_depth is not None:
                constant = torch.full_like(target, mean_depth)
                metrics["mean_depth_l1"] = depth_metrics(
                    constant, target, valid, max_depth=max_depth
                )["l1"]
            means[unit].add(metrics)
    return means
