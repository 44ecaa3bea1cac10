"""Depth metrics on hand-made inputs, and mvdepth-eval on a tiny trained run."""

import json
import math
import shutil

import pytest
import torch
from hydra import compose, initialize_config_dir

from mvdepth.config import CONFIG_DIR
from mvdepth.eval import cli as eval_cli
from mvdepth.metrics import METRICS, MetricMeans, alignment_scale, depth_metrics
from mvdepth.train.trainer import Trainer
from mvdepth.utils.io import read_jsonl


def test_metrics_by_hand():
    target = torch.tensor([1.0, 2.0, 4.0, 8.0]).reshape(1, 1, 2, 2)
    depth = torch.tensor([1.0, 3.0, 2.0, 8.0]).reshape(1, 1, 2, 2)
    valid = torch.ones_like(target, dtype=torch.bool)
    m = depth_metrics(depth, target, valid)
    assert m["l1"].item() == pytest.approx((0 + 1 + 2 + 0) / 4)
    assert m["absrel"].item() == pytest.approx((0 + 0.5 + 0.5 + 0) / 4)
    assert m["rmse"].item() == pytest.approx(math.sqrt((1 + 4) / 4))
    # ratios max(d/t, t/d): 1, 1.5, 2, 1 -> below 1.25: 2 of 4; below 1.5625 and 1.953: 3
    assert m["delta1"].item() == 0.5 and m["delta2"].item() == m["delta3"].item() == 0.75
    assert m["pixels"].item() == 4
    # Invalid pixels, non-finite or non-positive targets and max_depth drop out.
    valid[0, 0, 0, 1] = False
    target2 = target.clone()
    target2[0, 0, 1, 1] = float("nan")
    m = depth_metrics(depth, target2, valid)
    assert m["l1"].item() == pytest.approx(2 / 2) and m["pixels"].item() == 2
    m = depth_metrics(depth, target, torch.ones_like(valid), max_depth=4.0)
    assert m["l1"].item() == pytest.approx(3 / 3)
    # Dataset units: both depths times the sample's scale.
    m = depth_metrics(depth, target, torch.ones_like(valid), scale=torch.tensor([2.0]))
    assert m["l1"].item() == pytest.approx(1.5) and m["absrel"].item() == pytest.approx(0.25)
    # A sample without valid pixels: NaN metrics, counted apart by MetricMeans.
    empty = depth_metrics(depth, target, torch.zeros_like(valid))
    assert math.isnan(empty["l1"].item()) and empty["pixels"].item() == 0
    means = MetricMeans()
    means.add(depth_metrics(depth, target, torch.ones_like(valid)))
    means.add(empty)
    assert means.count == 1 and means.empty == 1 and means.means()["l1"] == pytest.approx(0.75)
    copy = MetricMeans()
    copy.load_state(means.state())
    assert copy.means() == means.means()
    with pytest.raises(ValueError, match="B, S, H, W"):
        depth_metrics(depth[0], target[0], valid[0])


def test_alignment():
    target = torch.rand(2, 3, 4, 5, generator=torch.Generator().manual_seed(0)) + 0.5
    factors = torch.tensor([[2.0, 3.0, 4.0], [0.5, 0.5, 0.5]])
    depth = target / factors[..., None, None]
    valid = torch.ones_like(target, dtype=torch.bool)
    torch.testing.assert_close(alignment_scale(depth, target, valid, "median"), factors)
    torch.testing.assert_close(alignment_scale(depth, target, valid, "none"), torch.ones(2, 3))
    scene = alignment_scale(depth, target, valid, "scene")
    assert torch.allclose(scene[1], torch.full((3,), 0.5)) and scene[0].unique().numel() == 1
    m = depth_metrics(depth, target, valid, alignment="median")
    assert m["l1"].max().item() < 1e-6 and m["delta1"].min().item() == 1.0
    assert depth_metrics(depth, target, valid, alignment="scene")["l1"][1].item() < 1e-6
    with pytest.raises(ValueError, match="alignment"):
        alignment_scale(depth, target, valid, "affine")


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("run")
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[
            "experiment=demo", f"run_dir={run_dir}", "train.steps=4", "train.save_every=2",
            "train.val_every=4", "train.tensorboard=false", "data.image_width=56",
            "data.max_images=4", "data.views=[2,2]", "data.val.0.items=3",
            "data.val.0.image_size=[28,56]", "model.backbone.embed_dim=32",
            "model.aggregator.embed_dim=32", "resume=null",
        ])  # fmt: skip
    summary = Trainer(cfg).run()
    return run_dir, summary


def test_eval_reproduces_validation_and_resumes(trained_run, tmp_path, monkeypatch, capsys):
    run_dir, summary = trained_run
    out = tmp_path / "eval"
    eval_cli.main([str(run_dir), "--out", str(out)])
    rows = read_jsonl(out / "results.jsonl")
    results = [r for r in rows if "dataset" in r]
    # checkpoints at steps 2 and 4, and the final model.safetensors; two unit systems each.
    assert len(results) == 6 and sum(1 for r in rows if r.get("complete")) == 3
    final = [r for r in results if r["step"] == 4 and r["units"] == "normalised"][0]
    assert final["l1"] == pytest.approx(summary["final"]["val/synthetic/l1"], rel=1e-6)
    weights = [r for r in results if r["checkpoint"].endswith("model.safetensors")]
    assert all(r["l1"] == pytest.approx(final["l1"], rel=1e-6) for r in weights[:1])
    units = {r["units"]: r for r in results if r["step"] == 4}
    assert units["dataset"]["l1"] != pytest.approx(units["normalised"]["l1"])
    assert units["dataset"]["absrel"] == pytest.approx(units["normalised"]["absrel"])
    table = (out / "results.md").read_text()
    assert "### synthetic (normalised scale)" in table and "checkpoint-00000004.pt" in table
    # The final weights are the last checkpoint's: one row says so, no duplicate row; the
    # constant predictor's row matches the trainer's closing baseline.
    normalised = table.split("### synthetic (normalised scale)")[1].split("###")[0]
    assert "checkpoint-00000004.pt (= final weights)" in normalised
    assert "model.safetensors" not in normalised
    (baseline,) = [line for line in normalised.splitlines() if "training mean depth" in line]
    floor = summary["final"]["val/synthetic/mean_depth_l1"]
    assert f"| {floor:.4f} |" in baseline
    assert (out / "results.csv").read_text().splitlines()[0].startswith("checkpoint,step,pe")
    assert len(json.loads((out / "results.json").read_text())) == 6
    # Deterministic: the same model evaluated afresh gives the same numbers.
    again = tmp_path / "again"
    eval_cli.main([str(run_dir / "model.safetensors"), "--out", str(again)])
    fresh = {r["units"]: r for r in read_jsonl(again / "results.jsonl") if "dataset" in r}
    for r in weights:
        assert all(fresh[r["units"]][m] == r[m] for m in METRICS)
    # Resume: nothing is recomputed, even after a kill left a torn line behind.
    with open(out / "results.jsonl", "a") as f:
        f.write('{"checkpoint": "x", "dat')

    def no_loading(*args, **kwargs):
        raise AssertionError("a finished checkpoint was evaluated again")

    monkeypatch.setattr("mvdepth.runs.load_model", no_loading)
    eval_cli.main([str(run_dir), "--out", str(out)])
    assert "checkpoint-00000002.pt" in capsys.readouterr().out
    # Other settings are new rows, not mixed with the old ones.
    monkeypatch.undo()
    eval_cli.main([
        str(run_dir / "model.safetensors"), "--out", str(out), "--alignment", "median",
        "data.val.0.items=2",  # a config override among the options
    ])  # fmt: skip
    median = [
        r
        for r in read_jsonl(out / "results.jsonl")
        if r.get("settings", {}).get("alignment") == "median" and "dataset" in r
    ]
    assert all(r["samples"] == 2 for r in median)
    assert (
        len(median) == 2
        and json.loads((out / "results.json").read_text())[0]["settings"]["alignment"] == "median"
    )
    # A group choice as in mvdepth-train (pe=none: the cameras dropped at test time) is its own
    # setting, never served from the rows of the run's own PE.
    eval_cli.main([str(run_dir / "model.safetensors"), "--out", str(out), "pe=none"])
    blind = [r for r in read_jsonl(out / "results.jsonl") if r.get("pe") == "none"]
    assert len(blind) == 2 and blind[0]["settings"]["overrides"] == ["pe=none"]
    assert blind[0]["l1"] != weights[0]["l1"]  # computed afresh (a little off: 4 steps' blocks)


def test_eval_errors(tmp_path, capsys):
    """A path that is no model is one line naming it, exit status 2 (the user errors' status)."""
    missing = tmp_path / "missing"
    for path, line in (
        (missing, f"{missing} is neither a checkpoint nor a run directory"),
        (tmp_path, f"{tmp_path} has no checkpoints/ and no model.safetensors"),
    ):
        with pytest.raises(SystemExit) as exit_info:
            eval_cli.main([str(path)])
        assert exit_info.value.code == 2
        assert capsys.readouterr().err == f"mvdepth-eval: {line}\n"


def test_items_caps_every_validation_set():
    from mvdepth.validation import build_val_sets

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=["experiment=demo"])
    assert build_val_sets(cfg)["synthetic"][1] == 32
    assert build_val_sets(cfg, items=5)["synthetic"][1] == 5


def test_validation_samples_do_not_depend_on_the_run_seed():
    from mvdepth.validation import build_val_sets

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        runs = [compose("train", overrides=["experiment=demo", f"seed={s}"]) for s in (0, 3)]
    first, second = (build_val_sets(cfg)["synthetic"][0][0] for cfg in runs)
    assert first["scene"] == second["scene"]
    assert torch.equal(first["images"], second["images"])


@pytest.mark.parametrize("pe", ["plucker", "ucpe_tadd"])
def test_ray_space_runs_evaluate_as_they_validated(tmp_path, pe):
    """The PE options (ray frames, angle RoPE, the Plücker embedding's weights) survive the run
    directory: evaluating it rebuilds the same model and reproduces the trainer's validation."""
    run_dir = tmp_path / "run"
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose("train", overrides=[
            "experiment=demo", f"pe={pe}", f"run_dir={run_dir}", "train.steps=2",
            "train.val_every=2", "train.tensorboard=false", "data.image_width=56",
            "data.max_images=4", "data.views=[2,2]", "data.val.0.items=2",
            "data.val.0.image_size=[28,56]", "resume=null",  # width 64: tAdd needs head dim 16
        ])  # fmt: skip
    summary = Trainer(cfg).run()
    eval_cli.main([str(run_dir / "model.safetensors"), "--out", str(tmp_path / "eval")])
    (row,) = (
        r for r in read_jsonl(tmp_path / "eval" / "results.jsonl") if r.get("units") == "normalised"
    )
    assert row["pe"] == pe
    assert row["l1"] == pytest.approx(summary["final"]["val/synthetic/l1"], rel=1e-10)
    # Guard: the options matter (another ray map / RoPE positions change the numbers; little,
    # as two steps from the small layer-scale init the blocks add little to the tokens).
    other = "pe.ray_map=camray" if pe == "plucker" else "pe.rope_positions=grid"
    eval_cli.main([str(run_dir / "model.safetensors"), "--out", str(tmp_path / "e2"), other])
    (changed,) = (
        r for r in read_jsonl(tmp_path / "e2" / "results.jsonl") if r.get("units") == "normalised"
    )
    assert abs(changed["l1"] - row["l1"]) > 1e-8 * row["l1"]


def test_eval_never_serves_numbers_of_replaced_weights(trained_run, tmp_path):
    """The cache is keyed by the file's content: weights replaced in place are evaluated
    afresh (different numbers), an unchanged file is not."""
    from safetensors.torch import load_file, save_file

    run_dir, _ = trained_run
    copy = tmp_path / "run"
    shutil.copytree(run_dir, copy)
    weights = copy / "model.safetensors"
    out = tmp_path / "eval"
    first = [r for r in eval_cli_rows(weights, out) if r["units"] == "normalised"]
    state = load_file(weights)
    key = next(k for k in state if k.startswith("depth_head.") and k.endswith("weight"))
    state[key] = state[key] * 1.5
    save_file(state, weights)
    second = [r for r in eval_cli_rows(weights, out) if r["units"] == "normalised"]
    assert len(second) == 1 and second[0]["l1"] != first[0]["l1"]
    again = [r for r in eval_cli_rows(weights, out) if r["units"] == "normalised"]
    assert again == second and sum(1 for _ in open(out / "results.jsonl")) == 2 * 3


def eval_cli_rows(weights, out):
    from mvdepth.eval.evaluate import evaluate_checkpoints

    return evaluate_checkpoints([weights], out, units=("normalised", "dataset"))


class _Lookup(torch.nn.Module):
    """A stand-in model that answers from a table keyed by the cameras: each item's target
    depth times ``factor``, or the rotation line's constant scale."""

    def __init__(self, answers: dict[bytes, torch.Tensor]):
        super().__init__()
        self.answers = answers

    def forward(self, images, extrinsics, intrinsics):
        return {"depth": self.answers[extrinsics[0].numpy().tobytes()][None]}


def test_scale_errors_tell_the_rotation_line_from_triangulation():
    """The two slopes on three stand-in models: one that knows each scale (0, 0), the rotation
    line itself (1, 0) and a camera-blind constant (1, 1)."""
    import numpy as np

    from mvdepth.data.statistics import (
        depth_scale_statistics,
        mean_relative_rotation,
        rotation_fit,
    )
    from mvdepth.data.synthetic import SyntheticDataset
    from mvdepth.eval.scale import scale_errors

    dataset = SyntheticDataset(4, (28, 28), seed=3, trajectory="orbit", length=10)
    items = [dataset[i] for i in range(10)]
    key = [item["extrinsics"].numpy().tobytes() for item in items]
    medians = [float(it["depths"][it["valid"] & (it["depths"] > 0)].median()) for it in items]
    angles = np.array([mean_relative_rotation(item["extrinsics"]) for item in items])
    _, line = rotation_fit(angles, np.log(medians))

    def constants(values):
        pairs = zip(key, items, values, strict=True)
        return _Lookup({k: torch.full_like(it["depths"], v) for k, it, v in pairs})

    # Each scene's depth, 1.5x too far: a constant log error, the shape exact.
    far = {k: 1.5 * it["depths"] for k, it in zip(key, items, strict=True)}
    exact = scale_errors(_Lookup(far), dataset, range(10))
    np.testing.assert_allclose(exact.log_errors, math.log(1.5), atol=1e-6)
    assert exact.scene_aligned_l1 < 1e-5 and exact.l1 > 0.1
    assert abs(exact.residual_kept) < 1e-5 and abs(exact.turn_missed) < 1e-5
    assert exact.unexplained < 1e-6
    # The residuals are a least-squares fit's: mean 0, uncorrelated with the line's scales.
    r, f = exact.rotation_residuals, exact.log_turn_scales
    assert abs(r.mean()) < 1e-9 and r.std() > 0.01 and f.std() > 0.1
    assert abs(np.corrcoef(r, f)[0, 1]) < 1e-9

    # The line's scale everywhere: exactly the line's errors; its L1 is the data statistics'.
    turn = scale_errors(constants(line), dataset, range(10))
    np.testing.assert_allclose(turn.log_errors, turn.rotation_residuals, atol=1e-6)
    assert turn.residual_kept == pytest.approx(1, abs=1e-5)
    assert turn.turn_missed == pytest.approx(0, abs=1e-5) and turn.unexplained < 1e-6
    stats = depth_scale_statistics(dataset, range(10))
    assert turn.l1 == pytest.approx(stats["rotation_fit_l1"], rel=1e-4)

    # One constant for every sample: blind to the turn and to what the line misses.
    blind = scale_errors(constants([2.0] * 10), dataset, range(10))
    assert blind.residual_kept == pytest.approx(1, abs=1e-5)
    assert blind.turn_missed == pytest.approx(1, abs=1e-5) and blind.unexplained < 1e-6
    summary = blind.summary()
    assert summary["samples"] == 10 and summary["turn_missed"] == blind.turn_missed
    # A sample without a valid pixel has no scale: named, not averaged in as NaN.
    blank = [dict(items[0], valid=torch.zeros_like(items[0]["valid"]))]
    with pytest.raises(ValueError, match="item 0 has no valid pixel"):
        scale_errors(_Lookup(far), blank, [0])
    # No turn at all (a truck): nothing to follow, so no slope on it.
    truck = SyntheticDataset(4, (28, 28), seed=3, trajectory="truck", length=4)
    knows = _Lookup({t["extrinsics"].numpy().tobytes(): t["depths"] for t in truck})
    assert math.isnan(scale_errors(knows, truck, range(4)).turn_missed)


def test_scale_errors_leave_out_an_unreadable_sample_and_restore_the_mode():
    from mvdepth.data.index import BadSample
    from mvdepth.data.synthetic import SyntheticDataset
    from mvdepth.eval.scale import scale_errors

    dataset = SyntheticDataset(4, (28, 28), seed=3, trajectory="orbit", length=4)
    items = [dataset[i] for i in range(4)]

    class OneBad:
        def __getitem__(self, i):
            if i == 2:
                raise BadSample("synthetic sample 2 is unusable: /data/scene2/depth.png")
            return items[i]

    model = _Lookup({it["extrinsics"].numpy().tobytes(): it["depths"] for it in items}).train()
    with pytest.warns(UserWarning, match="left out of the evaluation.*scene2/depth.png"):
        errors = scale_errors(model, OneBad(), range(4))
    assert len(errors.log_errors) == 3 and errors.l1 < 1e-6
    assert model.training
    with pytest.raises(ValueError, match="no readable samples"), pytest.warns(UserWarning):
        scale_errors(model, OneBad(), [2])


def test_scale_errors_tool_reads_a_run(trained_run):
    import subprocess
    import sys
    from pathlib import Path

    run_dir, summary = trained_run
    tool = Path(__file__).parents[1] / "tools" / "scale_errors.py"
    text = subprocess.run(
        [sys.executable, str(tool), str(run_dir)], capture_output=True, text=True, check=True
    ).stdout
    lines = [line for line in text.splitlines() if line.startswith("|")]
    assert "scene-aligned L1" in lines[0] and "residual kept" in lines[0]
    (row,) = [line.split("|")[1:-1] for line in lines[2:]]
    assert row[1].strip() == "final" and row[2].strip() == "synthetic" and row[3].strip() == "3"
    assert float(row[4]) == pytest.approx(summary["final"]["val/synthetic/l1"], abs=1e-4)
