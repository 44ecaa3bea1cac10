"""Loss, schedules, checkpoints and the trainer (CPU, tiny model, synthetic data)."""

import itertools
import json
import math
import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from mvdepth.config import CONFIG_DIR
from mvdepth.pe import ENCODINGS
from mvdepth.runs import (
    ResumeMismatchError,
    RunDir,
    config_differences,
    drop_metrics_after,
    list_checkpoints,
    resolve_resume,
    save_checkpoint,
)
from mvdepth.train import DepthLoss, gradient_loss, lr_multiplier, multi_scale_gradient_loss
from mvdepth.train.trainer import NonFiniteError, Trainer, resolve_precision
from mvdepth.utils.machine import cpu_name

ROOT = Path(__file__).parents[1]


# --- loss -----------------------------------------------------------------------------------


def test_gradient_loss_on_a_ramp():
    """Prediction = target + a ramp of slope a along x: every horizontal pair differs by a."""
    target = torch.rand(1, 4, 6, generator=torch.Generator().manual_seed(0)) + 1
    ramp = 0.5 * torch.arange(6.0).expand(1, 4, 6)
    mask = torch.ones(1, 4, 6, dtype=torch.bool)
    # 4 rows x 5 horizontal pairs of |0.5|, no vertical differences, over 24 valid pixels.
    assert gradient_loss(target + ramp, target, mask).item() == pytest.approx(4 * 5 * 0.5 / 24)
    assert gradient_loss(target + 3.0, target, mask).item() == pytest.approx(0.0, abs=1e-6)
    # Invalid pixels: their pairs drop out, and the count shrinks.
    mask[0, :, 0] = False
    assert gradient_loss(target + ramp, target, mask).item() == pytest.approx(4 * 4 * 0.5 / 20)
    # Scales: stride 2 sees pairs 1 apart in the subsampled grid = 1.0 apart in the ramp.
    full = torch.ones(1, 4, 8, dtype=torch.bool)
    ramp8 = 0.5 * torch.arange(8.0).expand(1, 4, 8)
    target8 = torch.ones(1, 4, 8)
    s0 = 4 * 7 * 0.5 / 32
    s1 = 2 * 3 * 1.0 / 8
    s2 = 1 * 1 * 2.0 / 2
    s3 = 0.0  # a single pixel: no pair
    expected = (s0 + s1 + s2 + s3) / 4
    assert multi_scale_gradient_loss(target8 + ramp8, target8, full, 4).item() == pytest.approx(
        expected
    )


def test_depth_loss_terms_and_non_finite_inputs():
    target = torch.full((1, 2, 4, 4), 2.0)
    depth = target + 0.25
    valid = torch.ones_like(target, dtype=torch.bool)
    valid[0, 1, 0, 0] = False
    depth[0, 1, 0, 0] = float("nan")  # an invalid pixel may hold anything
    target[0, 0, 3, 3] = float("inf")  # a non-finite target is not valid
    terms = DepthLoss()(depth, target, valid)
    assert terms["l1"].item() == pytest.approx(0.25)
    assert terms["gradient"].item() == pytest.approx(0.0, abs=1e-6)
    assert terms["loss"].item() == pytest.approx(0.25)
    depth.requires_grad_(True)
    DepthLoss()(depth, target, valid)["loss"].backward()
    assert torch.isfinite(depth.grad).all()
    weighted = DepthLoss(l1_weight=2.0, gradient_weight=0.0)(depth.detach(), target, valid)
    assert weighted["loss"].item() == pytest.approx(0.5)
    # VGGT's confidence variant: gamma * err * c - alpha * log c, plus the plain L1.
    conf = torch.full_like(target, 2.0)
    terms = DepthLoss(confidence=True, gradient_weight=0.0)(depth.detach(), target, valid, conf)
    expected = 1.0 * 0.25 * 2.0 - 0.2 * math.log(2.0)
    assert terms["confidence"].item() == pytest.approx(expected)
    assert terms["loss"].item() == pytest.approx(expected + 0.25)
    with pytest.raises(ValueError, match="confidence"):
        DepthLoss(confidence=True)(depth.detach(), target, valid)


def test_precision_is_bf16_autocast_on_gpus_only():
    assert resolve_precision("auto", cuda=True) == "bf16"
    assert resolve_precision("auto", cuda=False) == "no"
    assert resolve_precision("fp16", cuda=True) == "fp16"
    with pytest.raises(ValueError, match="train.precision"):
        resolve_precision("fp8", cuda=True)


def test_schedules():
    common = dict(total_steps=100, warmup_steps=10, lr=1e-4, min_lr=1e-6)
    ws = [lr_multiplier(s, schedule="warmup_stable", **common) for s in range(100)]
    assert ws[0] == pytest.approx(0.01) and ws[5] == pytest.approx(0.01 + 0.99 * 0.5)
    assert all(m == 1.0 for m in ws[10:])
    cos = [lr_multiplier(s, schedule="cosine", **common) for s in range(101)]
    assert cos[10] == pytest.approx(1.0) and cos[100] == pytest.approx(0.01)
    assert cos[55] == pytest.approx(0.01 + 0.99 * 0.5)
    wsd = [
        lr_multiplier(s, schedule="warmup_stable_decay", decay_fraction=0.2, **common)
        for s in range(101)
    ]
    assert (
        wsd[79] == 1.0
        and wsd[90] == pytest.approx(1 - 0.99 * 0.5)
        and wsd[100] == pytest.approx(0.01)
    )
    with pytest.raises(ValueError, match="schedule"):
        lr_multiplier(0, schedule="step", **common)


# --- checkpoints ------------------------------------------------------------------------------


def test_atomic_save_keeps_last_k_and_survives_a_crash(tmp_path, monkeypatch):
    for step in (1, 2, 3, 4):
        save_checkpoint({"step": step}, tmp_path, step, keep=2)
    assert [p.name for p in list_checkpoints(tmp_path)] == [
        "checkpoint-00000003.pt",
        "checkpoint-00000004.pt",
    ]

    def crash(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"half a checkpo")
        raise KeyboardInterrupt  # killed mid-write

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint({"step": 5}, tmp_path, 5, keep=2)
    monkeypatch.undo()
    assert resolve_resume("auto", tmp_path).name == "checkpoint-00000004.pt"
    assert torch.load(resolve_resume("auto", tmp_path), weights_only=True)["step"] == 4
    assert not list(tmp_path.glob("*.tmp"))
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "checkpoint-00000004.pt").stat().st_mode & 0o777 == 0o666 & ~umask
    assert (
        resolve_resume(None, tmp_path) is None and resolve_resume("auto", tmp_path / "new") is None
    )
    with pytest.raises(FileNotFoundError, match="nothing.pt"):
        resolve_resume(str(tmp_path / "nothing.pt"), tmp_path)


# --- the trainer ------------------------------------------------------------------------------


def config(tmp_path, *overrides):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(
            "train",
            overrides=[
                "experiment=demo", f"run_dir={tmp_path}", "train.log_every=1",
                "train.tensorboard=false", "data.image_width=56", "data.max_images=4",
                "data.views=[2,2]", "data.val.0.items=2", "data.val.0.image_size=[28,56]",
                "model.backbone.embed_dim=32", "model.aggregator.embed_dim=32",
                *overrides,
            ],
        )  # fmt: skip


def weights(trainer):
    return {k: v.clone() for k, v in trainer.unwrapped.state_dict().items()}


def test_resume_reproduces_an_uninterrupted_run(tmp_path):
    straight = Trainer(
        config(tmp_path / "a", "train.steps=6", "train.save_every=100", "resume=null")
    )
    full = straight.run()
    first = Trainer(config(tmp_path / "b", "train.steps=3", "train.save_every=3", "resume=null"))
    first.run()
    resumed = Trainer(
        config(tmp_path / "b", "train.steps=6", "train.save_every=100", "resume=auto")
    )
    assert resumed.step == 3 and resumed.resumed_from.name == "checkpoint-00000003.pt"
    second = resumed.run()
    assert second["step"] == full["step"] == 6

    def losses(run_dir):
        rows = [
            __import__("json").loads(line)
            for line in (run_dir / "metrics.jsonl").read_text().splitlines()
        ]
        return {r["step"]: r["train/loss"] for r in rows if "train/loss" in r}

    assert losses(tmp_path / "a") == losses(tmp_path / "b")  # steps 1-6, bit for bit
    a, b = weights(straight), weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert (tmp_path / "a" / "model.safetensors").is_file()
    # Each start records its machine: the resumed run has two rows, from steps 0 and 3.
    machines = RunDir(tmp_path / "b").read_machines()
    assert [m["step"] for m in machines] == [0, 3] and machines[0]["cpu"] == cpu_name()
    assert [m["step"] for m in RunDir(tmp_path / "a").read_machines()] == [0]


def test_resume_refuses_a_config_that_trains_something_else(tmp_path):
    """resume=auto compares the checkpoint's config with the requested one: a changed PE or
    learning rate is refused naming every differing key; steps and cadence may change."""
    Trainer(config(tmp_path, "pe=prope", "train.steps=2", "train.save_every=2")).run()
    with pytest.raises(ResumeMismatchError) as error:
        Trainer(config(tmp_path, "pe=rope", "train.steps=2", "train.lr=1e-3"))
    message = str(error.value)
    for key in ("pe.name: 'prope' -> 'rope'", "pe.qk", "pe.vo", "train.lr"):
        assert key in message, message
    assert "checkpoint-00000002.pt" in message and "(4 differing keys" in message
    stored = (tmp_path / "config.yaml").read_text()
    assert "name: prope" in stored  # the refused run rewrote nothing
    resumed = Trainer(
        config(tmp_path, "pe=prope", "train.steps=4", "train.log_every=2", "train.val_every=2")
    )
    assert resumed.step == 2
    assert config_differences({"a": {"b": [1, 2]}, "c": 1}, {"a": {"b": [1, 3]}}, ["c"]) == [
        ("a.b.1", 2, 3)
    ]


def test_resume_drops_metrics_rows_past_the_checkpoint(tmp_path):
    """A run killed after logging steps its last checkpoint does not hold: the resumed run logs
    them again, so they are dropped first and every step appears once."""
    Trainer(config(tmp_path, "train.steps=4", "train.save_every=2", "train.val_every=2")).run()
    (tmp_path / "checkpoints" / "checkpoint-00000004.pt").unlink()  # "killed" before step 4's save
    (tmp_path / "model.safetensors").unlink()
    resumed = Trainer(config(tmp_path, "train.steps=4", "train.save_every=2", "train.val_every=2"))
    assert resumed.step == 2
    resumed.run()
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    logged = [r["step"] for r in rows if "train/loss" in r]
    validated = [r["step"] for r in rows if "val/synthetic/l1" in r]
    assert logged == [1, 2, 3, 4] and validated == [0, 2, 4], (logged, validated)
    assert drop_metrics_after(tmp_path / "metrics.jsonl", 4) == 0


def test_cli_refuses_to_continue_another_pe_in_the_same_run_dir(tmp_path):
    """The issue's case: two mvdepth-train commands with different PEs and one run_dir."""
    base = [
        str(Path(sys.executable).parent / "mvdepth-train"), "experiment=demo", "train.steps=1",
        f"run_dir={tmp_path}", "data.val.0.items=1", "data.image_width=28", "data.max_images=2",
        "data.views=[2,2]", "data.val.0.image_size=[28,28]", "train.tensorboard=false",
    ]  # fmt: skip
    first = subprocess.run([*base, "pe=prope"], capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    second = subprocess.run([*base, "pe=rope"], capture_output=True, text=True, timeout=300)
    assert second.returncode != 0
    assert "pe.name: 'prope' -> 'rope'" in second.stderr, second.stderr[-2000:]


def test_one_batch_overfits(tmp_path):
    """The real optimiser step, fed the same batch again and again, drives its loss down."""
    cfg = config(tmp_path, "train.lr=1e-3", "train.warmup_steps=1", "resume=null")
    trainer = Trainer(cfg)
    batch = next(trainer.batches())
    steps = [trainer.train_step(itertools.repeat(batch)) for _ in range(100)]
    first, last = steps[0], steps[-1]
    assert last["loss"] < 0.5 * first["loss"] and last["l1"] < 0.3 * first["l1"], (first, last)


def test_gradient_accumulation_averages_micro_batches(tmp_path):
    """Two micro-batches of the same batch make the same step as that batch alone."""
    single = Trainer(config(tmp_path / "a", "resume=null"))
    double = Trainer(config(tmp_path / "b", "resume=null", "train.accumulation=2"))
    batch = next(single.batches())
    source = iter([batch, batch])
    assert double.train_step(source)["images"] == 2 * single.train_step(iter([batch]))["images"]
    assert next(source, None) is None  # both micro-batches consumed by one step
    a, b = weights(single), weights(double)
    assert all(torch.allclose(a[k], b[k], atol=1e-6) for k in a)
    assert any(
        not torch.equal(a[k], weights(Trainer(config(tmp_path / "c", "resume=null")))[k]) for k in a
    )


def test_nan_guard_skips_counts_and_stops_with_a_checkpoint(tmp_path, monkeypatch):
    cfg = config(tmp_path, "train.steps=20", "train.max_nonfinite=3", "resume=null",
                 "train.save_every=1000", "train.val_every=1000",
                 "train.validate_at_start=false")  # fmt: skip
    trainer = Trainer(cfg)
    original = trainer.forward_loss
    calls = {"n": 0}

    def sometimes_nan(batch):
        calls["n"] += 1
        terms = original(batch)
        if calls["n"] in (2,) or calls["n"] >= 5:
            terms = {k: v * float("nan") for k, v in terms.items()}
        return terms

    monkeypatch.setattr(trainer, "forward_loss", sometimes_nan)
    before = weights(trainer)
    with pytest.raises(NonFiniteError, match="3 steps in a row"):
        trainer.run()
    # Steps 1 and 3-4 trained; the NaN batch 2 was skipped, then 3 NaNs in a row stop the run.
    assert trainer.step == 3 and trainer.nonfinite["total"] == 4
    after = weights(trainer)
    assert all(torch.isfinite(v).all() for v in after.values())
    assert any(not torch.equal(before[k], after[k]) for k in before)
    saved = list_checkpoints(tmp_path / "checkpoints")
    assert saved and torch.load(saved[-1], weights_only=True)["step"] == 3


def test_non_finite_gradient_skips_the_step(tmp_path, monkeypatch):
    trainer = Trainer(config(tmp_path, "resume=null"))
    batch = next(trainer.batches())
    clip = trainer.accelerator.clip_grad_norm_
    monkeypatch.setattr(
        trainer.accelerator, "clip_grad_norm_", lambda *a: torch.tensor(float("inf"))
    )
    before = weights(trainer)
    assert trainer.train_step(iter([batch])) is None
    assert trainer.nonfinite == {"total": 1, "in_a_row": 1}
    assert all(torch.equal(before[k], v) for k, v in weights(trainer).items())
    assert all(p.grad is None for p in trainer.params)  # nothing carried into the next step
    monkeypatch.setattr(trainer.accelerator, "clip_grad_norm_", clip)
    assert trainer.train_step(iter([batch])) is not None
    assert trainer.nonfinite == {"total": 1, "in_a_row": 0}


def test_camera_pe_without_cameras_fails_at_start(tmp_path):
    trainer = Trainer(
        config(tmp_path, "train.steps=2", "resume=null", "train.validate_at_start=false")
    )
    # Only trainable parameters reach AdamW: the frozen backbone's do not.
    optimised = {id(p) for group in trainer.optimizer.param_groups for p in group["params"]}
    backbone = {id(p) for p in trainer.unwrapped.aggregator.patch_embed.parameters()}
    assert optimised == {id(p) for p in trainer.unwrapped.parameters() if p.requires_grad}
    assert backbone and not optimised & backbone
    # Data without cameras: the first step fails, before any training.
    stream = trainer.batches
    no_cameras = ({**b, "extrinsics": None, "intrinsics": None} for b in stream())
    trainer.batches = lambda: no_cameras
    with pytest.raises(ValueError, match="needs cameras"):
        trainer.run()
    assert trainer.step == 0


def test_cli_runs_the_demo_for_a_few_steps(tmp_path):
    """The training page's main command (the installed console script), shortened."""
    page = (ROOT / "docs" / "training.md").read_text()
    assert "```bash\n.venv/bin/mvdepth-train experiment=demo\n```" in page
    command = [
        str(Path(sys.executable).parent / "mvdepth-train"), "experiment=demo",
        f"run_dir={tmp_path}",
        "train.steps=3", "train.val_every=3", "data.val.0.items=2", "data.image_width=56",
        "data.max_images=4", "data.views=[2,2]", "data.val.0.image_size=[28,56]",
    ]  # fmt: skip
    out = subprocess.run(command, capture_output=True, text=True, cwd=tmp_path, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"run: {tmp_path} (" in out.stdout and f"mvdepth-eval {tmp_path}" in out.stdout
    assert (
        "val/synthetic/l1: step 0" in out.stdout
        and "predicting the training mean depth" in out.stdout
    )
    assert (tmp_path / "checkpoints" / "checkpoint-00000003.pt").is_file()
    assert list((tmp_path / "tensorboard").glob("events.*"))
    curves = (tmp_path / "curves.png").read_bytes()
    assert curves.startswith(b"\x89PNG") and len(curves) > 10_000


def test_two_cpu_processes_end_with_identical_weights(tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(
        "import sys, torch\n"
        "from hydra import compose, initialize_config_dir\n"
        "from mvdepth.config import CONFIG_DIR\n"
        "from mvdepth.train.trainer import Trainer\n"
        "with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base='1.3'):\n"
        "    cfg = compose('train', overrides=['experiment=demo', f'run_dir={sys.argv[1]}/run',\n"
        "        'train.steps=3', 'train.tensorboard=false', 'data.image_width=56',\n"
        "        'data.max_images=4', 'data.views=[2,2]', 'data.val.0.items=2',\n"
        "        'data.val.0.image_size=[28,56]', 'resume=null'])\n"
        "t = Trainer(cfg)\n"
        "assert t.accelerator.num_processes == 2\n"
        "t.run()\n"
        "state = {k: v for k, v in t.unwrapped.state_dict().items()}\n"
        "torch.save(state, f'{sys.argv[1]}/rank{t.accelerator.process_index}.pt')\n"
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
               "--master_port", "29517", str(script), str(tmp_path)]  # fmt: skip
    out = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("pe", ENCODINGS)
def test_paper_config_is_the_paper_recipe_with_only_the_pe_switched(tmp_path, pe):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=paper_depth", f"pe={pe}", "seed=2"])
    assert cfg.pe.name == pe and cfg.run_dir == f"runs/paper_depth/{pe}-seed2"
    assert cfg.model.backbone.name == "vitl14_reg4" and cfg.model.aggregator.embed_dim == 1024
    train = cfg.train
    assert (train.steps, train.lr, train.weight_decay, train.warmup_steps, train.min_lr) == (
        240000, 1e-4, 0.05, 1000, 1e-6,
    )  # fmt: skip
    assert train.schedule == "warmup_stable" and train.clip_norm == 1.0
    weights = {entry.name: entry.weight for entry in cfg.data.train}
    assert weights == {"co3d": 34998, "megasynth": 65200, "wildrgbd": 23280, "arkitscenes": 4498}
    assert [v.name for v in cfg.data.val] == ["co3d", "megasynth", "arkitscenes"]
    assert tuple(cfg.data.views) == (2, 24) and cfg.data.max_images == 48
    assert (cfg.loss.l1_weight, cfg.loss.gradient_weight, cfg.loss.scales) == (1.0, 1.0, 4)


def test_curves_from_metrics_with_a_torn_last_line(tmp_path):
    from mvdepth.train.plots import plot_curves
    from mvdepth.utils.io import append_jsonl, read_jsonl

    metrics = tmp_path / "metrics.jsonl"
    lines = [f'{{"step": {s}, "train/loss": {3.0 / s}}}' for s in range(1, 41)]
    lines += ['{"step": 0, "val/a/l1": 2.0, "val/a/mean_depth_l1": 1.5}']
    lines += ['{"step": 40, "val/a/l1": 1.0, "val/a/mean_depth_l1": 1.5}', '{"step": 41, "tr']
    metrics.write_text("\n".join(lines))
    rows = read_jsonl(metrics)
    assert len(rows) == 42 and rows[-1]["val/a/l1"] == 1.0
    append_jsonl(metrics, [{"step": 42, "train/loss": 0.1}])  # a resumed run goes on writing
    rows = read_jsonl(metrics)
    assert len(rows) == 43 and rows[-1] == {"step": 42, "train/loss": 0.1}
    png = plot_curves(metrics, tmp_path / "curves.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000


@pytest.mark.parametrize("low, high", [(1.2, 1.9), (0.7, 1.3), (0.01, 10.0), (3.0, 300.0)])
def test_the_loss_axis_is_readable_at_any_range(low, high):
    """At least three labelled ticks inside the data range, for a short run whose loss moves
    little as for a long one that falls by decades."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mvdepth.train.plots import loss_axis

    fig, ax = plt.subplots()
    losses = np.geomspace(high, low, 50)
    ax.plot(np.arange(50), losses)
    loss_axis(ax, losses)
    fig.canvas.draw()
    inside = [
        t.get_text() for t in ax.get_yticklabels()
        if t.get_text() and low <= t.get_position()[1] <= high
    ]  # fmt: skip
    plt.close(fig)
    assert len(inside) >= 3, inside


def test_bad_training_settings_fail_at_start(tmp_path):
    with pytest.raises(ValueError, match="train.steps must be >= 1"):
        Trainer(config(tmp_path, "train.steps=0"))
    with pytest.raises(ValueError, match="train.lr must be positive"):
        Trainer(config(tmp_path, "train.lr=0"))


def quiet(function, *args):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return function(*args)


def test_paper_presets_need_backbone_weights_and_validate_densely(tmp_path):
    """experiment=paper_depth refuses a random DINOv2 unless asked for one, validates every 1k
    steps on a fixed subset and keeps every 10k checkpoint for the full evaluation."""
    from mvdepth.config import compose
    from mvdepth.model import build_model

    cfg = compose(["experiment=paper_depth", "model=tiny"])  # the tiny layout: cheap to build
    cfg.model.backbone.weights = "required"  # as paper_depth sets it for its own model
    with pytest.raises(ValueError, match=r"model.backbone.weights is required.*=none"):
        build_model(cfg)
    paper = compose(["experiment=paper_depth"])
    assert (paper.train.val_every, paper.train.val_items, paper.train.keep_every) == (
        1000,
        500,
        10000,
    )
    assert paper.model.backbone.weights == "required"
    smoke = compose(["experiment=paper_depth", "model.backbone.weights=none"])
    assert smoke.model.backbone.weights == "none"
    # Whole-model weights (VGGT-1B converted) hold the backbone too: no separate file needed.
    whole = tmp_path / "whole.safetensors"
    from mvdepth.utils.io import save_safetensors_atomic

    save_safetensors_atomic(quiet(build_model, compose(["model=tiny"])).state_dict(), whole)
    cfg.model.weights = str(whole)
    assert quiet(build_model, cfg) is not None


def test_checkpoints_at_multiples_of_keep_every_stay(tmp_path):
    from mvdepth.runs import checkpoint_step, list_checkpoints, save_checkpoint

    for step in range(2, 31, 2):
        save_checkpoint({"step": step}, tmp_path, step, keep=2, keep_every=10)
    assert [checkpoint_step(p) for p in list_checkpoints(tmp_path)] == [10, 20, 28, 30]


def test_runs_stored_before_a_key_existed_resume_and_load(tmp_path):
    """A checkpoint's config from before data.centres, val_items, keep_every, frame_encoding and
    tadd_attention existed resumes under today's config (those keys read as what old runs did)
    and is refused for a real change."""
    from omegaconf import OmegaConf

    from mvdepth.config import compose
    from mvdepth.runs import ResumeMismatchError, check_resume, stored_config

    requested = compose(["experiment=demo", "pe=ablation"])
    old = OmegaConf.to_container(requested, resolve=True)
    for section, key in (("data", "centres"), ("train", "val_items"), ("train", "keep_every"),
                         ("model", "aggregator"), ("pe", "tadd_attention")):  # fmt: skip
        if section == "model":
            del old["model"]["aggregator"]["frame_encoding"]
        else:
            del old[section][key]
    check_resume(old, requested, tmp_path / "checkpoint-00000010.pt")
    preset = compose(["experiment=demo", "pe=prope"])  # a preset has no tadd_attention key
    check_resume(OmegaConf.to_container(preset, resolve=True), preset, tmp_path / "c.pt")
    assert stored_config(old).data.centres == "others"
    old["data"]["centres"] = "all"
    with pytest.raises(ResumeMismatchError, match="data.centres: 'all' -> 'others'"):
        check_resume(old, requested, tmp_path / "checkpoint-00000010.pt")


def test_one_writer_per_run_directory(tmp_path):
    """A second writer refuses at once naming the holder's PID and host; the lock goes with
    the holder's process (kill -9 included) and its leftover file is reported as stale."""
    import signal
    import socket
    import time

    from mvdepth.runs import RunLock, RunLockedError

    holder = subprocess.Popen(
        [sys.executable, "-c", (
            "import time; from mvdepth.runs import RunLock; "
            f"lock = RunLock({str(tmp_path)!r}).acquire(); "
            "print('held', flush=True); time.sleep(60)"
        )],
        stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(
            RunLockedError, match=rf"PID {holder.pid} on host {socket.gethostname()}"
        ):
            RunLock(tmp_path).acquire()
        with pytest.raises(RunLockedError, match="being written by"):
            Trainer(config(tmp_path, "train.steps=1"))
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    time.sleep(0.1)
    lock = RunLock(tmp_path).acquire()
    assert lock.stale == f"PID {holder.pid} on host {socket.gethostname()}"
    lock.release()
    with RunLock(tmp_path) as clean:  # a clean release leaves nothing stale
        assert clean.stale is None


def test_a_corrupt_newest_checkpoint_is_named_and_skipped(tmp_path):
    """Resume, loading a run and evaluating it fall back to the newest readable checkpoint with
    a warning naming the bad file; an explicit bad file is an error naming it; orphan
    temporary files of a killed save are removed by the next writer."""
    from mvdepth.eval.evaluate import evaluate_checkpoints
    from mvdepth.runs import CorruptCheckpointError, list_checkpoints, load_model, read_checkpoint

    Trainer(config(tmp_path, "train.steps=4", "train.save_every=2", "train.val_every=4")).run()
    (tmp_path / "model.safetensors").unlink()  # as if killed before the end
    early, late = list_checkpoints(tmp_path / "checkpoints")
    late.write_bytes(late.read_bytes()[:1000])  # truncated mid-write by a full disk, say
    orphan = tmp_path / "checkpoints" / ".checkpoint-00000006.pt.x1y2z3w4.tmp"
    orphan.write_bytes(b"partial")
    with pytest.raises(CorruptCheckpointError, match=re.escape(str(late))):
        read_checkpoint(late)
    with pytest.warns(UserWarning, match=re.escape(str(late))):
        model, cfg, step = load_model(tmp_path)
    assert step == 2
    with pytest.warns(UserWarning, match=re.escape(str(late))):
        resumed = Trainer(
            config(tmp_path, "train.steps=6", "train.save_every=2", "train.val_every=6")
        )
    assert resumed.step == 2 and not orphan.exists()
    resumed.close()
    with pytest.warns(UserWarning, match="not evaluated"):
        rows = evaluate_checkpoints([early, late], tmp_path / "eval", units=("normalised",))
    assert {r["step"] for r in rows} == {2}


def test_a_full_disk_says_so(tmp_path, monkeypatch):
    import errno
    from collections import namedtuple

    from mvdepth.utils import io

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(io.shutil, "disk_usage", lambda _: usage(10, 10, 0))
    target = tmp_path / "checkpoint-00000010.pt"
    with pytest.raises(
        OSError, match=rf"no space left on device writing {re.escape(str(target))}"
    ) as info:
        with io.atomic_path(target) as tmp:
            tmp.write_bytes(b"x" * 100)
            raise RuntimeError("unexpected pos 2358784 vs 2358672")  # torch.save on a full disk
    assert info.value.errno == errno.ENOSPC and "100 bytes written" in str(info.value)
    assert not list(tmp_path.iterdir())  # no partial file left


def test_ray_encodings_train_in_bf16(tmp_path):
    """pe=ucpe_tadd train.precision=bf16 (autocast): the ray frames are built in float32
    whatever the autocast, so a step runs (it crashed in pe/rays.py). Its own process:
    accelerate fixes the precision once per process."""
    result = subprocess.run(
        [sys.executable, "-m", "mvdepth.train.cli", "experiment=demo", "pe=ucpe_tadd",
         "train.precision=bf16", "train.steps=1", "train.val_every=1", "train.tensorboard=false",
         "data.image_width=56", "data.max_images=4", "data.views=[2,2]", "data.val.0.items=2",
         "data.val.0.image_size=[28,56]", "model.backbone.embed_dim=32",
         "model.aggregator.embed_dim=32", "model.aggregator.num_heads=1", f"run_dir={tmp_path}"],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert (
        "val/synthetic/l1: step 0" in result.stdout and (tmp_path / "model.safetensors").is_file()
    )
