"""The training loop: one code path for CPU, one GPU, DDP and multi-node (Hugging Face accelerate).

``train(cfg)`` takes the composed Hydra config (``mvdepth/configs/train.yaml`` + an experiment) and
runs it in ``cfg.run_dir`` (its layout: :mod:`mvdepth.runs`). ``resume=auto`` continues the
newest checkpoint there, and refuses, naming the keys, when the requested config trains
something else (:func:`mvdepth.runs.check_resume`).

Determinism: the data stream is a pure function of ``(seed, epoch, position)`` (see
:class:`mvdepth.data.DynamicBatchSampler`) and items of their key, so ``resume`` continues with
exactly the batches the run would have seen; with fixed seeds on CPU a resumed run reproduces
the losses and weights of an uninterrupted one.
"""

from __future__ import annotations

import itertools
import logging
import math
import time
from collections.abc import Iterator
from contextlib import nullcontext
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader
from tqdm.auto import tqdm

from mvdepth.config import check_train_config, data_entries, options_of
from mvdepth.data import DynamicBatchSampler, MixtureDataset, build_dataset, collate_views
from mvdepth.errors import ConfigError, UserError
from mvdepth.geometry import validate_cameras
from mvdepth.runs import (
    OVERWRITE,
    CorruptCheckpointError,
    RunDir,
    RunDirError,
    RunLock,
    check_resume,
    check_run_dir,
    config_metadata,
    drop_metrics_after,
    list_checkpoints,
    load_trainable_weights,
    move_aside,
    newest_intact_checkpoint,
    read_checkpoint,
    resolve_resume,
    rng_state,
    save_checkpoint,
    seeded_model,
    set_rng_state,
)
from mvdepth.train.loss import DepthLoss
from mvdepth.train.plots import plot_curves
from mvdepth.train.schedule import lr_multiplier
from mvdepth.train.stop import StopSignals, ignore_stop_signals
from mvdepth.utils.io import append_jsonl, remove_orphans, save_safetensors_atomic
from mvdepth.validation import build_val_sets, evaluate_dataset

logger = logging.getLogger(__name__)


class NonFiniteError(UserError, RuntimeError):
    """Too many steps in a row had a non-finite loss or gradient."""


def build_train_data(cfg: DictConfig, rank: int, world_size: int):
    """The training mixture and its dynamic batch sampler from ``cfg.data``."""
    data = cfg.data
    width = int(data.image_width)
    datasets, weights = [], []
    for entry in data_entries(cfg, "train"):
        options = options_of(entry)
        datasets.append(
            build_dataset(
                entry.name,
                entry.root,
                "train",
                num_views=int(data.views[1]),
                image_size=(width, width),
                seed=int(cfg.seed),
                centres=data.centres,
                **options,
            )  # fmt: skip
        )
        weights.append(float(entry.weight))
    mixture = MixtureDataset(datasets, weights)
    sampler = DynamicBatchSampler(
        mixture, int(cfg.train.batches_per_epoch), max_images=int(data.max_images),
        views=tuple(data.views), aspects=tuple(data.aspects), seed=int(cfg.seed), rank=rank,
        world_size=world_size,
    )  # fmt: skip
    return mixture, sampler


def resolve_precision(setting: str, cuda: bool) -> str:
    """accelerate's ``mixed_precision`` for ``train.precision``: ``auto`` is bf16 autocast on a
    GPU and fp32 on a CPU; ``no``, ``bf16`` and ``fp16`` are taken as given."""
    if setting == "auto":
        return "bf16" if cuda else "no"
    if setting not in ("no", "bf16", "fp16"):
        raise ValueError(f"train.precision must be auto, no, bf16 or fp16, not {setting!r}")
    return setting


def _to_device(batch: dict, device: torch.device) -> dict:
    return {
        k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()
    }


def _trainable_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    names = {n for n, p in model.named_parameters() if p.requires_grad}
    return {k: v.detach().cpu() for k, v in model.state_dict().items() if k in names}


class Trainer:
    """See the module docstring; ``Trainer(cfg).run()`` returns the final summary dict."""

    def __init__(self, cfg: DictConfig):
        from accelerate import Accelerator

        check_train_config(cfg)
        self.cfg = cfg
        precision = resolve_precision(cfg.train.precision, torch.cuda.is_available())
        self.accelerator = Accelerator(mixed_precision=precision, cpu=not torch.cuda.is_available())
        self.device = self.accelerator.device
        self.main = self.accelerator.is_main_process
        processes = self.accelerator.num_processes
        if int(cfg.train.batches_per_epoch) < processes:  # a process without batches would wait
            raise ConfigError(
                f"train.batches_per_epoch must be >= the {processes} training processes, got "
                f"{cfg.train.batches_per_epoch}"
            )
        self.lock = None
        if self.main:
            self._claim_run_dir(cfg)
        self.accelerator.wait_for_everyone()  # the others start once the folder is settled
        self.run_dir = RunDir(cfg.run_dir)
        self.checkpoints = self.run_dir.checkpoints
        try:
            self._setup(cfg)
        except BaseException:
            self.close()  # a refused resume or a bad config leaves the run free
            raise

    def _claim_run_dir(self, cfg: DictConfig) -> None:
        """Check ``run_dir`` (:func:`mvdepth.runs.check_run_dir`: nothing of a user's folder or
        of a finished run is overwritten), move an old run aside for ``resume=overwrite``, and
        take the run's lock: one writer per run, refused before anything is read."""
        state = check_run_dir(cfg.run_dir, cfg.resume)
        if cfg.resume == OVERWRITE and state == "run":
            logger.warning("moved the run in %s aside to %s", cfg.run_dir, move_aside(cfg.run_dir))
        self.lock = RunLock(cfg.run_dir).acquire()
        if self.lock.stale:
            logger.warning("%s: took over the lock of %s, which is no longer running",
                           cfg.run_dir, self.lock.stale)  # fmt: skip
        # No other writer is alive (the lock): temporary files are orphans of a killed save.
        for folder in (Path(cfg.run_dir), RunDir(cfg.run_dir).checkpoints):
            for orphan in remove_orphans(folder):
                logger.warning("removed %s, left by a writer killed mid-save", orphan)

    def _setup(self, cfg: DictConfig) -> None:
        train_cfg = cfg.train
        self.model = seeded_model(cfg).to(self.device)
        # Batches are checked on the CPU before they move (check_first_batch and train_step),
        # so the forward never waits for the GPU to validate cameras.
        self.model.check_cameras = False
        self.params = self.model.trainable_parameters()
        self.optimizer = torch.optim.AdamW(
            self.params, lr=float(train_cfg.lr), weight_decay=float(train_cfg.weight_decay)
        )
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer,
            lambda step: lr_multiplier(
                step,
                schedule=train_cfg.schedule,
                total_steps=int(train_cfg.steps),
                warmup_steps=int(train_cfg.warmup_steps),
                lr=float(train_cfg.lr),
                min_lr=float(train_cfg.min_lr),
                decay_fraction=float(train_cfg.decay_fraction),
            ),  # fmt: skip
        )
        self.loss_fn = DepthLoss(**OmegaConf.to_container(cfg.loss, resolve=True))
        self.model, self.optimizer = self.accelerator.prepare(self.model, self.optimizer)

        self.mixture, self.sampler = build_train_data(
            cfg, self.accelerator.process_index, self.accelerator.num_processes
        )
        self.val_sets = build_val_sets(cfg, cfg.train.val_items)
        self.step = 0
        self.checked = False
        self.nonfinite = {"total": 0, "in_a_row": 0}
        self.depth_stats = torch.zeros(2, dtype=torch.float64)  # sum, count of train targets
        self.resumed_from = self._maybe_resume(cfg.resume)
        self.data_epoch = self.sampler.epoch
        self.writer = None
        if self.main:
            self.run_dir.root.mkdir(parents=True, exist_ok=True)
            self.run_dir.config.write_text(OmegaConf.to_yaml(cfg, resolve=True))
            self.run_dir.record_machine(self.step, self.accelerator.device)

    # --- state ------------------------------------------------------------------------------

    @property
    def unwrapped(self):
        return self.accelerator.unwrap_model(self.model)

    def state_dict(self) -> dict:
        return {
            "model": _trainable_state(self.unwrapped),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "step": self.step,
            # Where the trainer stands in the stream (the loader may have prefetched further).
            "sampler": {
                "seed": self.sampler.seed,
                "epoch": self.data_epoch,
                "position": self.consumed,
            },
            "rng": rng_state(),
            "nonfinite": dict(self.nonfinite),
            "depth_stats": self.depth_stats.clone(),
            "config": OmegaConf.to_container(self.cfg, resolve=True),
        }

    def _maybe_resume(self, resume) -> Path | None:
        self.consumed = 0
        if resume in ("auto", OVERWRITE):
            # The newest checkpoint that reads: a corrupt newer one is named and skipped.
            found = newest_intact_checkpoint(self.checkpoints)
            if found is None and list_checkpoints(self.checkpoints):
                raise CorruptCheckpointError(
                    f"{self.checkpoints}: no checkpoint is readable; resume={OVERWRITE} moves "
                    "the run aside and starts afresh"
                )
            if found is None:
                return self._start_afresh()
            path, state = found
        else:
            path = resolve_resume(resume, self.checkpoints)
            if path is None:
                return self._start_afresh()
            state = read_checkpoint(path)
        check_resume(state["config"], self.cfg, path)
        if int(self.cfg.train.steps) < int(state["step"]):
            raise RunDirError(
                f"train.steps={self.cfg.train.steps} is below step {state['step']} of {path}: "
                f"a run is not shortened; train.steps>={state['step']} continues it, "
                f"resume={OVERWRITE} starts afresh"
            )
        load_trainable_weights(self.unwrapped, state["model"], path)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        self.sampler.load_state_dict(state["sampler"])
        self.consumed = int(state["sampler"]["position"])
        set_rng_state(state["rng"])
        self.nonfinite = dict(state["nonfinite"])
        self.depth_stats = state["depth_stats"].clone()
        if self.main:
            # Rows logged after this checkpoint by the run that stopped are logged again.
            dropped = drop_metrics_after(self.run_dir.metrics, self.step)
            logger.info(
                "resumed from %s at step %d (%d later metrics rows dropped)",
                path, self.step, dropped,
            )  # fmt: skip
        return path

    def _start_afresh(self) -> None:
        """Step 0 in a run directory without a checkpoint to resume: refused for a finished run
        (its final weights would be replaced); the rows of an attempt killed before its first
        checkpoint are dropped, since this start logs those steps again."""
        if self.run_dir.complete:
            raise RunDirError(
                f"run_dir {self.run_dir.root} holds a finished run without a checkpoint to "
                f"resume from; resume={OVERWRITE} moves it aside and starts afresh"
            )
        if self.main:
            drop_metrics_after(self.run_dir.metrics, -1)
        return None

    def save(self) -> Path | None:
        """Checkpoint (main process; all processes wait for it)."""
        self.accelerator.wait_for_everyone()
        path = None
        if self.main:
            train = self.cfg.train
            path = save_checkpoint(
                self.state_dict(), self.checkpoints, self.step, int(train.keep), train.keep_every
            )
        self.accelerator.wait_for_everyone()
        return path

    # --- data -------------------------------------------------------------------------------

    def batches(self) -> Iterator[dict]:
        """Micro-batches forever, epoch after epoch; ``self.consumed`` counts this epoch's."""
        workers = int(self.cfg.data.num_workers)
        while True:
            self.data_epoch = self.sampler.epoch
            loader = DataLoader(
                self.mixture, batch_sampler=self.sampler, collate_fn=collate_views,
                num_workers=workers, pin_memory=self.device.type == "cuda",
                prefetch_factor=2 if workers else None,
                worker_init_fn=ignore_stop_signals if workers else None,
            )  # fmt: skip
            for batch in loader:
                self.consumed += 1
                yield batch
            self.consumed = 0
            self.sampler.set_epoch(self.data_epoch + 1)

    def check_first_batch(self, batch: dict) -> None:
        """Fail at the start, not at step 10,000, when data and model do not fit together."""
        encoding = self.unwrapped.encoding
        if self.unwrapped.needs_cameras and (
            batch.get("extrinsics") is None or batch.get("intrinsics") is None
        ):
            raise ValueError(
                f"the PE {encoding} needs cameras, but the training data gives none; use pe=rope "
                "or pe=none, or data with extrinsics and intrinsics"
            )
        for key in ("images", "depths", "valid"):
            if key not in batch:
                raise ValueError(f"training batches need {key!r}; got keys {sorted(batch)}")

    # --- steps ------------------------------------------------------------------------------

    def forward_loss(self, batch: dict) -> dict[str, torch.Tensor]:
        with self.accelerator.autocast():
            out = self.model(batch["images"], batch["extrinsics"], batch["intrinsics"])
        return self.loss_fn(out["depth"], batch["depths"], batch["valid"], out["depth_conf"])

    def train_step(self, batches: Iterator[dict]) -> dict | None:
        """One optimiser step over ``train.accumulation`` micro-batches; None when skipped."""
        accumulation = int(self.cfg.train.accumulation)
        totals: dict[str, float] = {}
        images = 0
        skipped = None
        for micro in range(accumulation):
            batch = next(batches)
            if not self.checked:  # the first batch of this run, fresh or resumed
                self.check_first_batch(batch)
                self.checked = True
            if batch.get("extrinsics") is not None:
                validate_cameras(batch["extrinsics"], batch["intrinsics"])  # on the CPU
            batch = _to_device(batch, self.device)
            images += batch["images"].shape[0] * batch["images"].shape[1]
            valid = batch["valid"]
            self.depth_stats += torch.tensor(
                [float(batch["depths"][valid].double().sum()), float(valid.sum())],
                dtype=torch.float64,
            )
            sync = micro == accumulation - 1
            context = nullcontext() if sync else self.accelerator.no_sync(self.model)
            with context:
                terms = self.forward_loss(batch)
                # Every process must agree before backward (DDP reduces inside it).
                finite = torch.tensor(float(torch.isfinite(terms["loss"])), device=self.device)
                if (
                    float(self.accelerator.reduce(finite, reduction="sum"))
                    < self.accelerator.num_processes
                ):
                    skipped = "loss"
                    break
                self.accelerator.backward(terms["loss"] / accumulation)
            for name, value in terms.items():
                totals[name] = totals.get(name, 0.0) + float(value.detach()) / accumulation
        grad_norm = float("nan")
        if skipped is None:
            grad_norm = float(
                self.accelerator.clip_grad_norm_(self.params, float(self.cfg.train.clip_norm))
            )
            if not math.isfinite(grad_norm):
                skipped = "gradient"
        if skipped is not None:
            self.optimizer.zero_grad(set_to_none=True)
            self.nonfinite["total"] += 1
            self.nonfinite["in_a_row"] += 1
            logger.warning("step %d: non-finite %s, step skipped", self.step, skipped)
            if self.nonfinite["in_a_row"] >= int(self.cfg.train.max_nonfinite):
                path = self.save()
                raise NonFiniteError(
                    f"{self.nonfinite['in_a_row']} steps in a row had a non-finite {skipped} "
                    f"(train.max_nonfinite={self.cfg.train.max_nonfinite}); last good state saved "
                    f"as {path or self.checkpoints}. Lower train.lr or check the data."
                )
            return None
        self.optimizer.step()
        self.scheduler.step()
        self.optimizer.zero_grad(set_to_none=True)
        self.nonfinite["in_a_row"] = 0
        return {**totals, "grad_norm": grad_norm, "images": images}

    # --- validation ---------------------------------------------------------------------------

    @torch.no_grad()
    def validate(self, mean_depth: float | None = None) -> dict[str, float]:
        """Per validation set, the metrics of :mod:`mvdepth.metrics` at the normalised
        scale (``val/<set>/l1`` is the paper's curve) and ``mean_depth_l1``: the L1 of
        predicting the training targets' mean depth everywhere (a floor any model must beat;
        the mean of all targets trained on so far unless ``mean_depth`` is given)."""
        if mean_depth is None:
            mean_depth = float(self.depth_stats[0] / self.depth_stats[1].clamp(min=1))
        rank, world = self.accelerator.process_index, self.accelerator.num_processes
        results = {}
        for name, (dataset, count) in self.val_sets.items():
            means = evaluate_dataset(
                self.model, dataset, range(rank, count, world), device=self.device,
                autocast=self.accelerator.autocast, mean_depth=mean_depth,
            )["normalised"]  # fmt: skip
            state = self.accelerator.reduce(means.state().to(self.device), reduction="sum")
            means.load_state(state)
            results.update({f"val/{name}/{k}": v for k, v in means.means().items()})
            if means.excluded:  # unreadable samples are left out, not replaced
                results[f"val/{name}/excluded"] = means.excluded
        return results

    # --- logging ------------------------------------------------------------------------------

    def log(self, values: dict, step: int) -> None:
        if not self.main:
            return
        if self.writer is None and self.cfg.train.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(self.run_dir.tensorboard))
        for key, value in values.items():
            if self.writer is not None and isinstance(value, (int, float)):
                self.writer.add_scalar(key, value, step)
        append_jsonl(self.run_dir.metrics, [{"step": step, **values}])

    # --- the run ------------------------------------------------------------------------------

    def run(self) -> dict:
        """Train to ``train.steps``, save the final weights; returns the summary. On SIGTERM or
        SIGINT (:class:`mvdepth.train.stop.StopSignals`) it finishes the step, checkpoints and
        returns early: the summary's ``stopped`` names the signal, ``checkpoint`` the file. The
        run directory's lock is released at the end, whatever happens."""
        try:
            with StopSignals() as signals:
                return self._run(signals)
        finally:
            self.close()

    def close(self) -> None:
        """Release the run directory (also done by the OS when the process exits)."""
        if self.lock is not None:
            self.lock.release()

    def _stop_requested(self, signals: StopSignals) -> bool:
        """Whether any process received a stop signal: all stop at the same step."""
        received = torch.tensor(float(signals.received is not None), device=self.device)
        if self.accelerator.num_processes > 1:
            received = self.accelerator.reduce(received, reduction="sum")
        return float(received) > 0

    def _run(self, signals: StopSignals) -> dict:
        cfg = self.cfg.train
        total = int(cfg.steps)
        batches = self.batches()
        summary: dict = {"resumed_from": str(self.resumed_from) if self.resumed_from else None}
        if self.step == 0 and self.val_sets and cfg.validate_at_start:
            # The step-0 baseline needs a training-target mean: the first batch's, which is
            # then trained on as usual (put back in front of the stream).
            first = next(batches)
            batches = itertools.chain([first], batches)
            valid = first["valid"]
            mean = float(first["depths"][valid].double().mean())
            summary["initial"] = values = self.validate(mean)
            self.log(values, 0)
            if self.main:
                tqdm.write("step 0: " + ", ".join(f"{k} {v:.4f}" for k, v in values.items()))
        bar = tqdm(
            total=total,
            initial=self.step,
            desc="train",
            unit="step",
            disable=not self.main,
            dynamic_ncols=True,
        )
        window_start, window_images = time.perf_counter(), 0
        while self.step < total:
            result = self.train_step(batches)
            if result is None:
                continue
            self.step += 1
            window_images += result["images"] * self.accelerator.num_processes
            bar.update(1)
            lr = self.scheduler.get_last_lr()[0]
            if self.step % int(cfg.log_every) == 0 or self.step == total:
                elapsed = time.perf_counter() - window_start
                values = {f"train/{k}": v for k, v in result.items() if k not in ("images",)}
                values["train/lr"] = lr
                values["train/images_per_s"] = window_images / max(elapsed, 1e-9)
                values["train/nonfinite_steps"] = self.nonfinite["total"]
                if self.device.type == "cuda":
                    values["train/gpu_memory_gb"] = torch.cuda.max_memory_allocated() / 2**30
                self.log(values, self.step)
                bar.set_postfix(
                    loss=f"{result['loss']:.4f}",
                    lr=f"{lr:.2e}",
                    img_s=f"{values['train/images_per_s']:.1f}",
                )
                window_start, window_images = time.perf_counter(), 0
            if self.val_sets and (self.step % int(cfg.val_every) == 0 or self.step == total):
                values = self.validate()
                self.log(values, self.step)
                summary["final"] = values
                if self.main:
                    bar.write(
                        f"step {self.step}: " + ", ".join(f"{k} {v:.4f}" for k, v in values.items())
                    )
            saved = self.step % int(cfg.save_every) == 0 or self.step == total
            if saved:
                path = self.save()
            if self._stop_requested(signals):
                if not saved:
                    path = self.save()
                bar.close()
                received = signals.received.name if signals.received else "a stop signal"
                logger.warning("%s at step %d: checkpoint %s", received, self.step, path)
                summary.update(step=self.step, stopped=received, checkpoint=str(path))
                if self.writer is not None:
                    self.writer.close()
                return summary
        bar.close()
        if self.main:
            save_safetensors_atomic(
                {k: v.detach().cpu().contiguous() for k, v in self.unwrapped.state_dict().items()},
                self.run_dir.model,
                metadata=config_metadata(self.cfg),
            )
            if self.run_dir.metrics.is_file():
                plot_curves(self.run_dir.metrics, self.run_dir.curves)
        if self.writer is not None:
            self.writer.close()
        summary.update(
            step=self.step, nonfinite_steps=self.nonfinite["total"], run_dir=str(self.run_dir.root)
        )
        self.accelerator.wait_for_everyone()
        return summary


def train(cfg: DictConfig) -> dict:
    """Run a training config (see the module docstring)."""
    return Trainer(cfg).run()
