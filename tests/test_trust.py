"""Trust: checkpoints never run code, run directories are never overwritten by mistake, and a
stopped run keeps its work (the trainer's side of the failure behaviour)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import test_export
import torch
from helpers import copy_run, tiny_config, train_command

from mvdepth.runs import (
    CorruptCheckpointError,
    RunDir,
    RunDirError,
    UnsafeCheckpointError,
    list_checkpoints,
    load_model,
    model_file,
    read_checkpoint,
)
from mvdepth.train.stop import STOPPED_STATUS, StopSignals
from mvdepth.train.trainer import Trainer
from mvdepth.utils.io import read_jsonl

posed_scene = test_export.posed_scene  # 3 posed views with a COLMAP model


class Payload:
    """What an attacker pickles into a ``.pt``: unpickling it writes ``marker``."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (exec, (f"open({str(self.marker)!r}, 'w').write('ran')",))


def plant_payload(run: Path, marker: Path) -> Path:
    """A checkpoint-00000003.pt beside the real ones: a real state plus an object that runs
    code when unpickled (the newest, so every command that takes the newest meets it)."""
    state = read_checkpoint(list_checkpoints(run / "checkpoints")[-1])
    state["step"] = 3
    state["extra"] = Payload(marker)
    path = run / "checkpoints" / "checkpoint-00000003.pt"
    torch.save(state, path)
    return path


# --- checkpoints -------------------------------------------------------------------------------


def test_checkpoints_hold_only_what_weights_only_loads(finished_run):
    """A checkpoint reads with torch's plain ``weights_only=True`` (no allowlist at all):
    tensors, numbers, strings and containers; numpy's RNG state is a tensor."""
    for path in list_checkpoints(finished_run / "checkpoints"):
        state = torch.load(path, map_location="cpu", weights_only=True)
        assert isinstance(state["rng"]["numpy"]["keys"], torch.Tensor)
        assert state["step"] in (1, 2)


def test_a_checkpoint_of_an_older_version_resumes(finished_run, tmp_path):
    """Checkpoints written before stored numpy's RNG state as a numpy array: they load (the
    array type alone is allowed) and resume to the same numpy state."""
    run = copy_run(finished_run, tmp_path / "run")
    (run / "model.safetensors").unlink()
    newest = list_checkpoints(run / "checkpoints")[-1]
    state = read_checkpoint(newest)
    np.random.seed(7)  # noqa: NPY002
    legacy_numpy = np.random.get_state()  # noqa: NPY002
    state["rng"]["numpy"] = legacy_numpy
    torch.save(state, newest)
    with pytest.raises(Exception, match="numpy"):  # torch alone refuses it
        torch.load(newest, weights_only=True)
    assert isinstance(read_checkpoint(newest)["rng"]["numpy"][1], np.ndarray)
    trainer = Trainer(tiny_config(run, "train.steps=2", "train.save_every=1", "train.val_every=2"))
    trainer.close()
    assert trainer.step == 2
    assert np.array_equal(np.random.get_state()[1], legacy_numpy[1])  # noqa: NPY002


def test_a_payload_checkpoint_never_runs(finished_run, posed_scene, tmp_path, capsys):
    """A planted checkpoint whose unpickling would run code: train (resume), eval, predict and
    view refuse it, naming the file, and the code never runs."""
    from mvdepth.eval import cli as eval_cli
    from mvdepth.export import cli as predict_cli
    from mvdepth.export import view_cli

    run = copy_run(finished_run, tmp_path / "run")
    marker = tmp_path / "marker"
    payload = plant_payload(run, marker)
    with pytest.raises(UnsafeCheckpointError, match=re.escape(str(payload)) + ".*exec"):
        read_checkpoint(payload)
    with pytest.raises(UnsafeCheckpointError, match=re.escape(str(payload))):
        Trainer(tiny_config(run, "train.steps=4", "train.save_every=1", "train.val_every=4"))
    assert not (run / ".lock").read_text()  # the refusal released the run
    # model.safetensors is evaluated; the newest checkpoint, read for its training mean depth
    # (the baseline row) and to compare weights, is refused with a warning naming it.
    with pytest.warns(UserWarning, match=re.escape(str(payload)) + ": refused"):
        eval_cli.main([str(run / "model.safetensors"), "--out", str(tmp_path / "eval2")])
    assert not marker.exists()
    commands = [
        (eval_cli.main, [str(run), "--out", str(tmp_path / "eval")]),
        (predict_cli.main, [str(payload), "--images", str(posed_scene[0] / "images"),
                            "--cameras", str(posed_scene[0] / "sparse"), "--out",
                            str(tmp_path / "pred")]),
    ]  # fmt: skip
    for main, argv in commands:
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code != 0, argv
        assert str(payload) in capsys.readouterr().err, argv
        assert not marker.exists(), argv
    (run / "model.safetensors").unlink()  # the viewer then loads the newest checkpoint
    with pytest.raises(SystemExit) as stop:
        view_cli.main(["--run", str(run)])
    assert stop.value.code != 0 and str(payload) in capsys.readouterr().err
    assert not marker.exists()


def test_garbage_and_truncated_checkpoints_are_named(tmp_path):
    text = tmp_path / "checkpoint-00000001.pt"
    text.write_text("not a checkpoint\n")
    with pytest.raises(CorruptCheckpointError, match=re.escape(str(text))):
        read_checkpoint(text)
    torch.save({"model": {}, "config": {}}, text)
    with pytest.raises(CorruptCheckpointError, match=r"no \['step'\]"):
        read_checkpoint(text)


def test_a_truncated_final_weights_file_falls_back_to_a_checkpoint(finished_run, tmp_path):
    """``mvdepth-predict RUN`` and every loader of a run: an unreadable model.safetensors is
    named in a warning and the newest intact checkpoint is used."""
    run = copy_run(finished_run, tmp_path / "run")
    weights = run / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:5000])
    with pytest.warns(UserWarning, match=re.escape(str(weights))):
        assert model_file(run) == list_checkpoints(run / "checkpoints")[-1]
    with pytest.warns(UserWarning, match=re.escape(str(weights))):
        _, _, step = load_model(run)
    assert step == 2
    for checkpoint in list_checkpoints(run / "checkpoints"):
        checkpoint.write_bytes(b"")
    with pytest.raises(FileNotFoundError, match="unreadable model.safetensors"):
        model_file(run)


def test_final_weights_on_a_full_disk_say_so(tmp_path, monkeypatch):
    """safetensors' own error on a full disk becomes the ENOSPC message naming the file."""
    import errno
    from collections import namedtuple

    import safetensors.torch
    from safetensors import SafetensorError

    from mvdepth.utils import io

    def full(tensors, filename):
        Path(filename).write_bytes(b"x" * 64)
        raise SafetensorError("Error while serializing: IoError(No space left on device)")

    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(io.shutil, "disk_usage", lambda _: usage(10, 10, 0))
    monkeypatch.setattr(safetensors.torch, "save_file", full)
    target = tmp_path / "model.safetensors"
    with pytest.raises(OSError, match=f"no space left on device writing {re.escape(str(target))}"):
        io.save_safetensors_atomic({"a": torch.zeros(3)}, target)
    assert errno.ENOSPC == 28 and not list(tmp_path.iterdir())


# --- the run directory ---------------------------------------------------------------------------


def test_a_folder_that_is_not_a_run_is_refused_untouched(tmp_path):
    folder = tmp_path / "mine"
    folder.mkdir()
    (folder / "config.yaml").write_text("my: own\n")
    (folder / "notes.tmp").write_text("keep")
    with pytest.raises(RunDirError, match=r"not an mvdepth run \(it holds config.yaml, notes.tmp"):
        Trainer(tiny_config(folder, "train.steps=1"))
    assert (folder / "config.yaml").read_text() == "my: own\n"
    assert (folder / "notes.tmp").read_text() == "keep"
    assert sorted(p.name for p in folder.iterdir()) == ["config.yaml", "notes.tmp"]
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(RunDirError, match="is a file"):
        Trainer(tiny_config(afile, "train.steps=1"))
    with pytest.raises(RunDirError, match="run_dir is empty"):
        Trainer(tiny_config(tmp_path, "train.steps=1", "run_dir="))


def test_only_temporary_files_of_atomic_writes_are_orphans(tmp_path):
    """A kill mid-write leaves ``.<name>.<8 random>.tmp`` (atomic_path's mkstemp): only such
    files are removed by the next writer, never a user's own ``.tmp`` files."""
    import tempfile

    from mvdepth.utils.io import remove_orphans

    mine = [tmp_path / name for name in ("notes.tmp", ".cache.tmp", ".x.tmp")]
    for path in mine:
        path.write_text("keep")
    handle, name = tempfile.mkstemp(dir=tmp_path, prefix=".model.safetensors.", suffix=".tmp")
    os.close(handle)
    assert remove_orphans(tmp_path) == [Path(name)]
    assert all(path.read_text() == "keep" for path in mine)


def test_a_run_dir_that_is_not_writable_is_refused(tmp_path, monkeypatch):
    """(Tests run as root, for whom every folder is writable: the check is os.access.)"""
    from mvdepth import runs

    monkeypatch.setattr(runs.os, "access", lambda path, mode: False)
    with pytest.raises(RunDirError, match=f"{re.escape(str(tmp_path))} is not a writable folder"):
        Trainer(tiny_config(tmp_path / "new", "train.steps=1"))


def test_resume_null_on_a_run_refuses_and_overwrite_moves_it_aside(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}
    with pytest.raises(
        RunDirError, match="already holds a run .step 2, finished.*resume=overwrite"
    ):
        Trainer(tiny_config(run, "train.steps=2", "resume=null", "pe=prope"))
    with pytest.raises(RunDirError, match="train.steps=1 is below step 2"):
        Trainer(tiny_config(run, "train.steps=1"))
    after = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".lock"}
    assert after == before  # config.yaml and weights as they were
    Trainer(tiny_config(run, "train.steps=1", "resume=overwrite", "pe=prope")).run()
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert len(aside) == 1
    moved = {aside[0] / p.relative_to(run): data for p, data in before.items()}
    assert {p: p.read_bytes() for p in moved} == moved  # the old run, intact, beside
    assert "pe:\n  name: prope" in (run / "config.yaml").read_text()
    assert [r["step"] for r in read_jsonl(run / "metrics.jsonl") if "train/loss" in r] == [1]


def test_a_fresh_start_logs_each_step_once(tmp_path):
    """A run killed before its first checkpoint restarts at step 0: its old rows go."""
    run = tmp_path / "run"
    trainer = Trainer(tiny_config(run, "train.steps=3", "train.save_every=100"))
    trainer.log({"train/loss": 1.0}, 1)  # as if killed after logging steps 1 and 2
    trainer.log({"train/loss": 1.0}, 2)
    trainer.close()
    Trainer(tiny_config(run, "train.steps=3", "train.save_every=100")).run()
    steps = [r["step"] for r in read_jsonl(run / "metrics.jsonl") if "train/loss" in r]
    assert steps == [1, 2, 3]


# --- stopping --------------------------------------------------------------------------------


def test_stop_signals_set_a_flag_then_act_as_usual():
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    with StopSignals() as signals:
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.05)
        assert signals.received == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):  # the second Ctrl-C interrupts at once
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    signal.signal(signal.SIGINT, before)


def test_data_workers_leave_the_stop_to_the_main_process():
    from mvdepth.train.stop import SIGNALS, ignore_stop_signals

    previous = {number: signal.getsignal(number) for number in SIGNALS}
    try:
        ignore_stop_signals(0)
        assert all(signal.getsignal(number) is signal.SIG_IGN for number in SIGNALS)
    finally:
        for number, handler in previous.items():
            signal.signal(number, handler)


@pytest.mark.slow
def test_sigterm_checkpoints_and_the_restart_logs_each_step_once(tmp_path):
    """A real SIGTERM mid-run: the step finishes, a checkpoint is written, exit status 75 with
    how to resume; the same command continues and every step is logged once."""
    run = tmp_path / "run"
    command = train_command(
        run, "train.steps=400", "train.save_every=1000", "train.val_every=1000",
        "train.validate_at_start=false",
    )  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    metrics = run / "metrics.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and len(read_jsonl(metrics)) < 3:
        time.sleep(0.2)
    assert len(read_jsonl(metrics)) >= 3, process.communicate(timeout=60)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    err = err.decode()
    assert process.returncode == STOPPED_STATUS, err[-2000:]
    match = re.search(r"stopped by SIGTERM at step (\d+), checkpoint (\S+);", err)
    assert match and "Traceback" not in err, err[-2000:]
    step = int(match.group(1))
    assert Path(match.group(2)) == list_checkpoints(run / "checkpoints")[-1]
    assert read_checkpoint(match.group(2))["step"] == step and not RunDir(run).complete
    assert not (run / "mvdepth-train.log").exists()  # Hydra writes no file of its own
    resumed = subprocess.run(
        [*command[:-4], f"train.steps={step + 2}", *command[-3:]],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    steps = [r["step"] for r in read_jsonl(metrics) if "train/loss" in r]
    assert steps == list(range(1, step + 3))
    assert json.loads(metrics.read_text().splitlines()[-1])["step"] == step + 2


def test_train_command_line_errors_are_one_line(tmp_path, capsys):
    """A bad override ends mvdepth-train in one line naming it, before anything is written."""
    from mvdepth.train.cli import check_command_line

    result = subprocess.run(
        train_command(tmp_path / "run", "train.stepz=3"),
        capture_output=True,
        text=True,
        timeout=120,
    )
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr[-1500:]
    assert lines[0].startswith("mvdepth-train: ") and "train.stepz" in lines[0]
    for override, expected in [("pe.name=prope", "pe.name=prope"), ("pe=nosuch", "nosuch")]:
        with pytest.raises(SystemExit) as stop:
            check_command_line([override])
        lines = capsys.readouterr().err.strip().splitlines()
        assert stop.value.code == 2 and len(lines) == 1 and expected in lines[0], lines
    assert not (tmp_path / "run").exists()


def test_one_line_errors_keep_tracebacks_for_bugs(monkeypatch, capsys):
    import errno

    from mvdepth.errors import UserError
    from mvdepth.utils.cli import DEBUG_VARIABLE, one_line_errors

    @one_line_errors("mvdepth-x")
    def fails(error):
        raise error

    monkeypatch.delenv(DEBUG_VARIABLE, raising=False)
    cases = [
        (UserError("data.views: must be\n[min, max]"), "mvdepth-x: data.views: must be [min, max]"),
        (OSError(errno.ENOSPC, "No space left on device", "/d/f"),
         "mvdepth-x: /d/f: No space left on device"),
        (FileNotFoundError("model file m.pt does not exist"), "mvdepth-x: model file m.pt does"),
    ]  # fmt: skip
    for error, expected in cases:
        with pytest.raises(SystemExit) as stop:
            fails(error)
        assert stop.value.code == 2 and capsys.readouterr().err.startswith(expected)
    with pytest.raises(KeyError):  # a bug: its traceback stays
        fails(KeyError("x"))
    monkeypatch.setenv(DEBUG_VARIABLE, "1")
    with pytest.raises(UserError):
        fails(UserError("shown with its traceback"))
