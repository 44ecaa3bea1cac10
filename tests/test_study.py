"""The PE study tool: the grid, the table by hand, and a toy study end to end (resumable)."""

import json
import math
import time

import numpy as np
import pytest

from mvdepth.eval import study as study_module
from mvdepth.eval.study import (
    RunResult,
    Study,
    check_design,
    comparison_table,
    factorial_effects,
    level_contrasts,
    run_study,
)
from mvdepth.utils.io import read_jsonl
from mvdepth.utils.machine import cpu_name


def test_presets_expand_to_their_grids(tmp_path):
    small = Study.load("small_cpu")
    runs = small.runs(tmp_path)
    assert len(runs) == 8 * 3
    # Seeds outside encodings: a study stopped part-way has whole seeds of every encoding.
    assert [r.pe for r in runs[:8]] == small.pes and {r.seed for r in runs[:8]} == {0}
    first = runs[0]
    assert first.run_dir == tmp_path / "none-seed0"
    assert "pe=none" in first.overrides and "experiment=study_small" in first.overrides
    trajectories = Study.load("trajectories").runs(tmp_path)
    assert len(trajectories) == 4 * 3 * 5
    assert {r.levels["trajectory"] for r in trajectories} == {
        "orbit", "pan", "dolly", "truck", "random"
    }  # fmt: skip
    assert "data.val.0.options.trajectory=random" in trajectories[-1].overrides
    controls = Study.load("proxy_controls").runs(tmp_path)
    assert {r.levels["control"] for r in controls} == {"fixed_baseline", "trainable_backbone"}
    assert "model.backbone.trainable=all" in controls[-1].overrides
    qk_vo = Study.load("ablation_qk_vo").runs(tmp_path)
    assert len(qk_vo) == 16 * 3
    assert "pe.qk=P+2D" in qk_vo[-1].overrides and "pe.vo=P+2D" in qk_vo[-1].overrides
    vo_camera = Study.load("ablation_vo_camera").runs(tmp_path)
    assert len(vo_camera) == 9 * 3 and "pe.vo=none" in vo_camera[8].overrides
    frame_rope = Study.load("ablation_frame_rope").runs(tmp_path)
    assert len(frame_rope) == 2 * 3 * 3
    assert "model.aggregator.frame_encoding=rope" in frame_rope[-1].overrides
    long = Study.load("small_cpu_long").runs(tmp_path)
    assert len(long) == 4 * 3 and "train.steps=2400" in long[0].overrides
    assert long[0].run_dir == tmp_path / "rope-seed0"
    assert Study.load("paper_depth").launch[:2] == ["accelerate", "launch"]
    ray_space = Study.load("ray_space").runs(tmp_path)
    assert len(ray_space) == 8 * 3 and "pe=ucpe_tadd" in ray_space[-1].overrides
    assert {r.pe for r in Study.load("ray_space_gpu").runs(tmp_path)} >= {"plucker", "ucpe"}
    # An ablation point may carry the ray options; a bad one fails before any run starts.
    point = {"name": "ucpe_grid", "qk": "Rt+2D", "vo": "Rt+2D", "cameras": "ray"}
    (run,) = Study.load("ablation_vo_camera", ["seeds=[0]", f"pes=[{point}]"]).runs(tmp_path)
    assert run.overrides[1:6] == [
        "pe=ablation", "pe.name=ucpe_grid", "pe.qk=Rt+2D", "pe.vo=Rt+2D", "pe.cameras=ray"
    ]  # fmt: skip
    for bad, message in (({"camera": "ray"}, "unknown keys"), ({"cameras": "rays"}, "cameras=")):
        with pytest.raises(ValueError, match=message):
            Study.load("ablation_vo_camera", [f"pes=[{dict(point, **bad)}]"]).runs(tmp_path)
    assert Study.load("small_cpu", ["seeds=[4]"]).seeds == [4]
    with pytest.raises(FileNotFoundError, match="small_cpu"):
        Study.load("nope")


def fake_result(pe, seed, values, levels=None):
    """A recorded run whose checkpoints at steps 100, 200, 300 scored ``values``."""
    scores = dict(zip((100, 200, 300), values, strict=True))
    return RunResult(f"{pe}-seed{seed}", pe, seed, levels or {}, [f"pe={pe}"], "toy", "l1",
                     scores, {})  # fmt: skip


def test_comparison_table_by_hand():
    runs = [
        fake_result("rope", 0, [1.0, 0.8, 0.9]),
        fake_result("rope", 1, [1.2, 1.0, 1.1]),
        fake_result("prope", 0, [0.9, 0.6, 0.7]),
        fake_result("prope", 1, [1.1, 0.6, 0.5]),
    ]
    table = comparison_table(runs)
    std = np.std([0.9, 1.1], ddof=1)
    assert f"| rope | 2 | 1.0000 ± {std:.4f} | 0.9000 ± {std:.4f} | 200 | - |" in table
    # prope: final mean 0.6, best mean 0.6 at step 200 (first minimum), vs rope -0.4.
    diffs = np.array([0.7 - 0.9, 0.5 - 1.1])  # paired by seed
    t = diffs.mean() / (diffs.std(ddof=1) / math.sqrt(2))
    assert (
        f"| prope | 2 | 0.6000 ± {np.std([0.7, 0.5], ddof=1):.4f} | 0.6000 ± 0.0000 | 200 |"
        in table
    )
    # With its 95 % t interval (1 degree of freedom): mean +- t_0.975 * std / sqrt(2).
    from scipy.stats import t as t_dist

    half = t_dist.ppf(0.975, 1) * diffs.std(ddof=1) / math.sqrt(2)
    assert f"-0.4000 [{-0.4 - half:+.4f}, {-0.4 + half:+.4f}] (t = {t:+.1f})" in table
    assert "Trained on" not in table  # rows from before runs recorded their machine
    # Other references: the grid's names for them (an ablation grid's PRoPE, say).
    renamed = [RunResult(**{**vars(r), "pe": {"prope": "qk_P+2D__vo_P+2D"}.get(r.pe, r.pe)})
               for r in runs]  # fmt: skip
    table = comparison_table(renamed, references=["qk_P+2D__vo_P+2D"])
    assert "| final vs qk_P+2D__vo_P+2D |" in table and "final vs rope" not in table
    assert f"+0.4000 [{0.4 - half:+.4f}, {0.4 + half:+.4f}] (t = {-t:+.1f})" in table  # rope


def test_factorial_effects_by_hand():
    design = {"none": [], "A": ["A"], "B": ["B"], "AB": ["A", "B"]}
    finals = {  # seed -> final L1 per encoding; seed 2 lacks AB, so it does not count
        0: {"none": 1.0, "A": 0.8, "B": 0.9, "AB": 0.5},
        1: {"none": 1.2, "A": 0.9, "B": 1.0, "AB": 0.9},
        2: {"none": 1.0, "A": 0.8, "B": 0.9},
    }
    runs = [
        fake_result(pe, seed, [2.0, 1.5, value])
        for seed, values in finals.items()
        for pe, value in values.items()
    ]
    runs.append(fake_result("other", 0, [1.0, 1.0, 0.1]))  # outside the design: ignored
    table = factorial_effects(runs, design)
    assert "| effect on final l1 | seed 0 | seed 1 | mean (paired t) |" in table
    assert "seed 2" not in table
    # A: mean(A, AB) - mean(none, B); A x B: mean(none, AB) - mean(A, B).
    a = np.array([0.65 - 0.95, 0.9 - 1.1])
    b = np.array([0.7 - 0.9, 0.95 - 1.05])
    ab = np.array([0.75 - 0.85, 1.05 - 0.95])
    for name, effect in (("A", a), ("B", b), ("A x B", ab)):
        t = effect.mean() / (effect.std(ddof=1) / math.sqrt(2))
        cells = " | ".join(f"{e:+.4f}" for e in effect)
        assert f"| {name} | {cells} | {effect.mean():+.4f} (t = {t:+.1f}) |" in table, name
    # An additive grid (each part subtracts a fixed amount) has no interaction.
    additive = [fake_result(pe, 0, [2.0, 1.5, 1.0 - 0.3 * ("A" in pe) - 0.2 * ("B" in pe)])
                for pe in design]  # fmt: skip
    assert "| A x B | +0.0000 | +0.0000 |" in factorial_effects(additive, design)
    assert factorial_effects(runs[:3], design) == ""  # no seed complete yet


def test_level_contrasts_by_hand():
    finals = {  # (trajectory, frame blocks, pe) -> final L1 by seed
        ("orbit", "same", "prope"): {0: 1.0, 1: 1.2, 2: 1.1},
        ("orbit", "rope", "prope"): {0: 0.9, 1: 1.0},  # seed 2 unfinished: not paired
        ("orbit", "same", "tadd"): {0: 2.0},
        ("pan", "same", "prope"): {0: 0.3, 1: 0.4},
        ("pan", "rope", "prope"): {0: 0.35, 1: 0.5},
    }
    runs = [
        fake_result(pe, seed, [5.0, 4.0, value], {"trajectory": where, "frame": level})
        for (where, level, pe), values in finals.items()
        for seed, value in values.items()
    ]
    table = level_contrasts(runs, "frame", ["same", "rope"])
    diff = np.array([0.9 - 1.0, 1.0 - 1.2])
    t = diff.mean() / (diff.std(ddof=1) / math.sqrt(2))
    orbit = table.split("### frame: rope vs same, trajectory=pan")[0]
    assert "### frame: rope vs same, trajectory=orbit" in orbit
    assert "| PE | seeds | final l1: same | final l1: rope | rope - same (paired t) |" in orbit
    same, rope = (
        f"1.1000 ± {np.std([1.0, 1.2], ddof=1):.4f}",
        f"0.9500 ± {np.std([0.9, 1.0], ddof=1):.4f}",
    )
    assert f"| prope | 2 | {same} | {rope} | {diff.mean():+.4f} (t = {t:+.1f}) |" in orbit
    assert "tadd" not in table  # no run at the other level
    pan = table.split("trajectory=pan")[1]
    assert "| prope | 2 |" in pan and "+0.0750 (t = +3.0)" in pan  # diffs 0.05, 0.10
    with pytest.raises(ValueError, match="contrasts: 'trajectory' is not a factor"):
        Study.load("ablation_frame_rope", ["contrasts=[trajectory]"])
    assert Study.load("ablation_frame_rope").contrasts == ["frame_blocks"]


def test_a_design_must_be_a_full_factorial():
    check_design({"none": [], "A": ["A"], "B": ["B"], "AB": ["B", "A"]})
    with pytest.raises(ValueError, match=r"not a full factorial in \['A', 'B'\]: 3 encodings"):
        check_design({"none": [], "A": ["A"], "AB": ["A", "B"]})
    with pytest.raises(ValueError, match="repeated"):
        check_design({"none": [], "A": ["A"], "A2": ["A"], "AB": ["A", "B"]})
    with pytest.raises(ValueError, match="design"):
        Study.load("ablation_vo_camera", ["design={vo_KRt: [K], vo_R: [R]}"])


@pytest.mark.parametrize("preset", ["ablation_qk_vo", "ablation_vo_camera"])
def test_ablation_designs_name_the_parts_of_their_streams(preset):
    """Each encoding's declared parts are the ones its qk and vo specs switch on."""
    study = Study.load(preset)
    specs = {pe["name"]: pe for pe in study.pes}
    assert set(study.design) <= set(specs)
    for name, parts in study.design.items():
        qk, vo = specs[name]["qk"], specs[name]["vo"]
        if preset == "ablation_qk_vo":
            expected = {f"{stream} {p}" for stream, spec in (("qk", qk), ("vo", vo))
                        for p in spec.split("+") if p != "none"}  # fmt: skip
        else:  # qk P+2D throughout; vo the camera letters of "<letters>+2D"
            assert qk == "P+2D" and vo.endswith("2D")
            expected = set(vo.removesuffix("2D").removesuffix("+"))
        assert set(parts) == expected, name


def test_a_table_names_the_machines_its_runs_trained_on():
    runs = [fake_result("rope", seed, [1.0, 0.9, 0.8]) for seed in range(4)]
    runs[0].machines = [{"step": 0, "cpu": "EPYC"}]
    runs[1].machines = [{"step": 0, "cpu": "Xeon"}]
    runs[2].machines = [{"step": 0, "cpu": "EPYC"}, {"step": 200, "cpu": "Xeon"}]  # resumed
    table = comparison_table(runs)
    assert (
        "Trained on: EPYC (1 run), Xeon (1 run), EPYC + Xeon (1 run), not recorded (1 run)" in table
    )
    # A round trip through the results file keeps them; old rows read as "not recorded".
    assert RunResult.from_json(runs[2].to_json()).machines == runs[2].machines
    old = runs[3].to_json()
    del old["machines"]
    assert RunResult.from_json(old).machines == []


def test_a_toy_study_end_to_end_and_again(tmp_path, monkeypatch):
    preset = tmp_path / "toy.yaml"
    preset.write_text(
        "experiment: study_small\n"
        "pes: [rope, prope]\n"
        "seeds: [0]\n"
        "factors:\n"
        "  trajectory:\n"
        "    orbit: [data.train.0.options.trajectory=orbit]\n"
        "    broken: [train.steps=-1]\n"  # this level's runs fail: the study goes on
        "overrides: [train.steps=2, train.val_every=1, train.save_every=1, data.val.0.items=2,\n"
        "            data.image_width=28, 'data.val.0.image_size=[28,28]',\n"
        "            model.backbone.embed_dim=32, model.aggregator.embed_dim=32]\n"
    )
    study = Study.load(preset, ["threads_per_run=1"])
    out = tmp_path / "study"
    # A study stopped halfway keeps every finished run: each is recorded as it finishes.
    train_run = study_module.train_run

    def stopped_after_the_orbit_runs(study, run):
        if "broken" not in str(run.run_dir):
            return train_run(study, run)
        deadline = time.monotonic() + 120
        while len(read_jsonl(out / "results.jsonl")) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        raise KeyboardInterrupt  # the machine goes away after the orbit level

    orbit_runs = ["trajectory-orbit/prope-seed0", "trajectory-orbit/rope-seed0"]

    def recorded_when_stopped(stopping_train_run) -> list[str]:
        monkeypatch.setattr(study_module, "train_run", stopping_train_run)
        with pytest.raises(KeyboardInterrupt):
            run_study(study, out, jobs=1, progress=False)
        return [r["run"] for r in read_jsonl(out / "results.jsonl")]

    assert recorded_when_stopped(stopped_after_the_orbit_runs) == orbit_runs
    monkeypatch.setattr(study_module, "train_run", train_run)
    result = run_study(study, out, jobs=2, progress=False)
    assert len(result["failed"]) == 2 and all("broken" in f for f in result["failed"])
    table = (out / "table.md").read_text()
    assert "### trajectory=orbit" in table and "| rope | 1 |" in table and "| prope | 1 |" in table
    assert "broken" not in table
    assert (out / "curves-trajectory-orbit.png").stat().st_size > 10_000
    assert (out / "curves-trajectory-orbit.pdf").read_bytes().startswith(b"%PDF")
    evaluated = (out / "trajectory-orbit" / "rope-seed0" / "eval" / "results.jsonl").read_text()
    assert evaluated.count('"complete": true') == 3  # checkpoints 1, 2 and the final weights

    # Again: finished runs are not trained again, finished evaluations not repeated.
    def no_training(study, run):
        assert "broken" in str(run.run_dir), f"{run.run_dir} was trained again"
        return run, 1

    monkeypatch.setattr(study_module, "train_run", no_training)
    run_study(study, out, jobs=1, progress=False)
    assert (
        out / "trajectory-orbit" / "rope-seed0" / "eval" / "results.jsonl"
    ).read_text() == evaluated

    # The record alone carries the study: with the run folders gone, nothing is trained again
    # and the table is the same.
    record = out / "results.jsonl"
    rows = [json.loads(line) for line in record.read_text().splitlines()]
    assert [r["run"] for r in rows] == orbit_runs
    assert rows[1]["scores"][-1][0] == 2 and "val" not in rows[1]["settings"][0]
    # Each row says where its run trained; the table says it too.
    assert [m["step"] for m in rows[1]["machines"]] == [0]
    assert rows[1]["machines"][0]["cpu"] == cpu_name() and rows[1]["machines"][0]["torch"]
    assert f"Trained on: {cpu_name()} (2 runs)" in table
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    moved = elsewhere / "results.jsonl"
    record.rename(moved)
    run_study(study, elsewhere, jobs=1, results=moved, progress=False)
    assert (elsewhere / "table.md").read_text() == table
    assert (elsewhere / "curves-trajectory-orbit.png").is_file()
    # --no-train: what is there is tabulated, nothing is launched (another seed is missing).
    more = Study.load(preset, ["threads_per_run=1", "seeds=[0,1]"])
    run_study(more, elsewhere, results=moved, train=False, progress=False)
    assert "| rope | 1 |" in (elsewhere / "table.md").read_text()
    # A row trained with other settings than the preset now asks for is refused, by name.
    changed = Study.load(preset, ["threads_per_run=1", "seeds=[0]", "overrides=[train.steps=3]"])
    with pytest.raises(
        ValueError, match=r"results.jsonl: the row of trajectory-orbit/prope-seed0.*train.steps"
    ):
        run_study(changed, elsewhere, results=moved, progress=False)
    # The same overrides over a preset changed since (the row's config, or the finished
    # folder's, says what the run trained with): refused too, naming the key.
    assert rows[1]["config"]["train"]["steps"] == 2 and "run_dir" not in rows[1]["config"]
    rows[1]["config"]["train"]["lr"] = 0.5
    moved.write_text("".join(json.dumps(row) + "\n" for row in rows))
    with pytest.raises(ValueError, match=r"row of trajectory-orbit/rope-seed0 .*train.lr: 0.5 ->"):
        run_study(study, elsewhere, results=moved, progress=False)
    # A row from before rows kept their config: its number of steps is still checked.
    del rows[1]["config"]
    moved.write_text("".join(json.dumps(row) + "\n" for row in rows))
    run_study(study, elsewhere, results=moved, progress=False)  # the same length: taken
    rows[1]["scores"].append([3, 1.0])  # as if the preset had trained it for 3 steps then
    moved.write_text("".join(json.dumps(row) + "\n" for row in rows))
    with pytest.raises(ValueError, match=r"rope-seed0 was trained for 3 steps, .* asks for 2 now"):
        run_study(study, elsewhere, results=moved, progress=False)

    # Finished folders missing from the record (here all of it: it was moved away) are recorded
    # before anything trains, so a study stopped while training keeps them.
    def stopped_at_once(study, run):
        raise KeyboardInterrupt

    assert recorded_when_stopped(stopped_at_once) == orbit_runs
    stored = out / "trajectory-orbit" / "prope-seed0" / "config.yaml"
    stored.write_text(stored.read_text().replace("lr: 0.001", "lr: 0.002", 1))
    (out / "results.jsonl").unlink(missing_ok=True)
    with pytest.raises(ValueError, match=r"prope-seed0 was trained with another config.*train.lr"):
        run_study(study, out, progress=False)


def test_studies_of_the_cpu_proxy_draw_unsmoothed_curves():
    """Each run of the CPU proxy has 14 validation points in 1,300 steps; the paper's smoothing
    (0.95 per 1k iterations) would draw them as a lagging running mean that ends far above the
    final values the tables report."""
    studies = [Study.load(p) for p in sorted(study_module.STUDY_DIR.glob("*.yaml"))]
    proxy = [s for s in studies if s.experiment == "study_small"]
    assert len(proxy) >= 6
    assert {s.name: s.ema for s in proxy} == {s.name: 0 for s in proxy}


def test_study_small_is_the_camera_informative_proxy(tmp_path):
    """experiment=study_small: varied baselines, at least 8 x 8 patches per view, the paper's
    frozen backbone; a few steps train it and the checkpoint resumes it."""
    import torch
    from hydra import compose, initialize_config_dir

    from mvdepth.config import CONFIG_DIR
    from mvdepth.geometry.camera import PATCH_SIZE
    from mvdepth.runs import list_checkpoints, read_checkpoint
    from mvdepth.train.trainer import Trainer

    def config(*overrides):
        with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
            return compose(
                "train",
                overrides=[
                    "experiment=study_small", "pe=prope", f"run_dir={tmp_path}",
                    "train.log_every=1", "data.val.0.items=2", *overrides,
                ],
            )  # fmt: skip

    cfg = config("train.steps=2", "train.val_every=2", "train.save_every=2")
    train, val = cfg.data.train[0].options, cfg.data.val[0].options
    assert train.trajectory == val.trajectory == "orbit"
    low, high = train.baseline
    assert high / low >= 10 and list(val.baseline) == [low, high]
    assert cfg.data.image_width // PATCH_SIZE >= 8
    assert min(cfg.data.aspects) * cfg.data.image_width // PATCH_SIZE >= 8
    assert cfg.model.backbone.trainable == "none"
    trainer = Trainer(cfg)
    summary = trainer.run()
    assert summary["step"] == 2 and math.isfinite(summary["final"]["val/synthetic/l1"])
    (checkpoint,) = list_checkpoints(tmp_path / "checkpoints")
    state = read_checkpoint(checkpoint)
    assert not any(".vit." in key for key in state["model"])  # the frozen backbone is not stored
    # Resuming continues from the trained weights.
    resumed = Trainer(config("train.steps=3", "train.val_every=3", "train.save_every=3"))
    assert resumed.step == 2
    key = next(k for k in state["model"] if "frame_blocks" in k)
    torch.testing.assert_close(resumed.unwrapped.state_dict()[key], state["model"][key])


def test_study_takes_the_training_overrides(tmp_path):
    """pe=/seed= pick one cell of the grid; other keys that are not the preset's reach every run
    and are checked by composing the training config before anything runs."""
    study = Study.load("small_cpu", ["pe=prope", "seed=2", "model=small", "train.steps=5"])
    (run,) = study.runs(tmp_path)
    assert (run.pe, run.seed) == ("prope", 2)
    assert run.overrides[-2:] == ["model=small", "train.steps=5"]
    with pytest.raises(ValueError, match="train.stepz"):
        Study.load("small_cpu", ["train.stepz=5"])
    with pytest.raises(ValueError, match="model/huge"):
        Study.load("small_cpu", ["model=huge"])


def test_evaluation_beside_training_runs_on_one_thread():
    import torch

    from mvdepth.eval.study import torch_threads

    before = torch.get_num_threads()
    with torch_threads(1):
        assert torch.get_num_threads() == 1
    assert torch.get_num_threads() == before


@pytest.mark.parametrize(
    "preset, roles",
    [("ablation_qk_vo", ["rope", "prope"]), ("ablation_vo_camera", ["prope", None])],
)
def test_ablation_grids_compare_with_their_runs_of_rope_and_prope(preset, roles):
    """A grid's references are its own runs of those encodings, stream for stream."""
    import dataclasses

    from mvdepth.pe import resolve_encoding

    study = Study.load(preset)
    specs = {pe["name"]: resolve_encoding(pe) for pe in study.pes}
    for reference, role in zip(study.references, roles, strict=True):
        assert reference in specs
        if role is not None:
            same = dataclasses.replace(specs[reference], name=role)
            assert same == resolve_encoding(role), (reference, role)


# --- the failure behaviour: a results file that is not a record, --no-train with nothing ----


def study_fails_in_one_line(capsys, argv: list[str]) -> str:
    """``mvdepth-study argv``: exit status 2 and one line ``mvdepth-study: ...`` on stderr."""
    from mvdepth.eval import study_cli

    with pytest.raises(SystemExit) as exit_info:
        study_cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith("mvdepth-study: ")
    return err.strip()


def test_a_results_file_that_is_not_a_record_is_an_error_naming_the_line(tmp_path, capsys):
    study = ["small_cpu", "--no-train", "--out", str(tmp_path / "study")]
    garbage = tmp_path / "garbage.jsonl"
    garbage.write_text("this is not a results file\n")
    line = study_fails_in_one_line(capsys, [*study, "--results", str(garbage)])
    assert line.startswith(f"mvdepth-study: {garbage}, line 1: not JSON")
    # JSON, but not rows of this tool: the line and what it lacks.
    row = fake_result("rope", 0, [1.0, 0.9, 0.8]).to_json()
    garbage.write_text(json.dumps(row) + "\n" + json.dumps({"run": "x", "l1": 1.0}) + "\n")
    line = study_fails_in_one_line(capsys, [*study, "--results", str(garbage)])
    assert f"{garbage}, line 2: not a row of mvdepth-study (no ['pe'," in line
    garbage.write_text(json.dumps([row]) + "\n")
    assert "line 1: not a row of mvdepth-study" in study_fails_in_one_line(
        capsys, [*study, "--results", str(garbage)]
    )
    garbage.write_text(json.dumps({**row, "scores": "high"}) + "\n")
    assert "line 1: not a row of mvdepth-study (ValueError" in study_fails_in_one_line(
        capsys, [*study, "--results", str(garbage)]
    )
    garbage.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff")
    assert "not UTF-8 text" in study_fails_in_one_line(capsys, [*study, "--results", str(garbage)])
    with pytest.raises(study_module.StudyRecordError, match="garbage.jsonl: not a results"):
        run_study(Study.load("small_cpu"), tmp_path / "study", results=garbage, train=False)


def test_no_train_with_nothing_recorded_is_an_error_naming_the_file(tmp_path, capsys):
    study = ["small_cpu", "--no-train", "--out", str(tmp_path / "study")]
    other = tmp_path / "other.jsonl"  # a record of another study: valid, none of its rows ours
    row = fake_result("rope", 0, [1.0, 0.9, 0.8]).to_json()
    other.write_text(json.dumps({**row, "run": "trajectory-pan/rope-seed0"}) + "\n")
    for results in (other, tmp_path / "absent.jsonl"):
        line = study_fails_in_one_line(capsys, [*study, "--results", str(results)])
        assert line.startswith(f"mvdepth-study: {results}: no row of study 'small_cpu'")
        assert "nothing to tabulate" in line
    assert not (tmp_path / "study" / "table.md").exists()


def test_study_user_errors_end_in_one_line(tmp_path, capsys):
    assert "study preset 'nope' not found" in study_fails_in_one_line(capsys, ["nope"])
    assert "train.stepz" in study_fails_in_one_line(capsys, ["small_cpu", "train.stepz=5"])
    from mvdepth.eval import study_cli

    with pytest.raises(SystemExit) as exit_info:  # argparse's own: usage, then the error
        study_cli.main(["small_cpu", "--jobs", "0"])
    assert exit_info.value.code == 2
    assert "argument --jobs: must be an integer >= 1, got 0" in capsys.readouterr().err
    preset = tmp_path / "typo.yaml"
    preset.write_text("experiment: study_small\npes: [rope]\nseeds: [0]\nseed: [1]\n")
    assert "unknown study keys ['seed']" in study_fails_in_one_line(capsys, [str(preset)])


@pytest.mark.slow
def test_a_study_with_a_test_set_records_it_and_tests_its_hypotheses_on_it(tmp_path):
    """test_set: true evaluates each finished run's final weights once on the held-out test
    split and records it in the row (test_items caps it here, for speed; the split's own size
    is tests/test_eval_test_split.py's); the pre-registered table then reads the test values,
    not the validation ones."""
    preset = tmp_path / "toy.yaml"
    preset.write_text(
        "experiment: study_small\n"
        "pes: [rope, prope]\n"
        "seeds: [0, 1]\n"
        "test_set: true\n"
        "test_items: 6\n"
        "hypotheses: {tests: [{id: H1a, encoding: prope, reference: rope}]}\n"
        "overrides: [train.steps=2, train.val_every=2, train.save_every=2, data.val.0.items=2,\n"
        "            data.image_width=28, 'data.val.0.image_size=[28,28]', 'data.views=[2,2]',\n"
        "            data.val.0.num_views=2, model.backbone.embed_dim=32,\n"
        "            model.aggregator.embed_dim=32]\n"
    )
    study = Study.load(preset, ["threads_per_run=1"])
    out = tmp_path / "study"
    run_study(study, out, jobs=2, progress=False)
    rows = read_jsonl(out / "results.jsonl")
    assert len(rows) == 4
    for row in rows:
        test = row["test"]
        assert test["split"] == "test" and test["samples"] == 6
        evaluated = [
            r for r in read_jsonl(out / row["run"] / "eval-test" / "results.jsonl")
            if r.get("units") == "normalised" and "dataset" in r
        ]  # fmt: skip
        assert [r["split"] for r in evaluated] == ["test", "test"]
        by_alignment = {r["settings"]["alignment"]: r["l1"] for r in evaluated}
        assert test["l1"] == pytest.approx(by_alignment["none"])
        assert test["l1_scene"] == pytest.approx(by_alignment["scene"])  # secondary endpoint
        assert test["l1"] != pytest.approx(test["l1_scene"])
        assert test["l1"] != pytest.approx(row["scores"][-1][1])  # not the validation value
    table = (out / "table.md").read_text()
    assert "### Pre-registered hypotheses: final test l1" in table
    prope = [r["test"] for r in rows if r["pe"] == "prope"]
    l1, scene = (np.array([t[k] for t in prope]) for k in ("l1", "l1_scene"))
    cells = f"| prope | 2 | {l1.mean():.4f} ± {l1.std(ddof=1):.4f} | "
    assert cells + f"{scene.mean():.4f} ± {scene.std(ddof=1):.4f} | 6 |" in table
    by_seed = {(r["pe"], r["seed"]): r["test"]["l1"] for r in rows}
    mean = np.mean([by_seed["prope", s] - by_seed["rope", s] for s in (0, 1)])
    assert f"| H1a | prope - rope | 2 | {mean:+.4f} |" in table


def test_a_study_with_test_curves_records_every_checkpoint_on_the_test_set(tmp_path):
    """test_curve: true (the protocol's late-training curves) adds every checkpoint's test L1
    to the run's test row, the final weights at the last step; it needs test_set."""
    preset = tmp_path / "late.yaml"
    preset.write_text(
        "experiment: study_small\npes: [prope]\nseeds: [0]\ntest_set: true\ntest_curve: true\n"
        "test_items: 3\n"
        "overrides: [train.steps=4, train.val_every=2, train.save_every=2, data.val.0.items=2,\n"
        "            data.image_width=28, 'data.val.0.image_size=[28,28]', 'data.views=[2,2]',\n"
        "            data.val.0.num_views=2, model.backbone.embed_dim=32,\n"
        "            model.aggregator.embed_dim=32]\n"
    )
    out = tmp_path / "study"
    run_study(Study.load(preset, ["threads_per_run=1"]), out, progress=False)
    (row,) = read_jsonl(out / "results.jsonl")
    curve = row["test"]["curve"]
    assert [step for step, _ in curve] == [2, 4]
    assert curve[-1][1] == pytest.approx(row["test"]["l1"]) and curve[0][1] != curve[-1][1]
    preset.write_text(preset.read_text().replace("test_set: true\n", ""))
    with pytest.raises(study_module.StudyError, match="test_curve: true needs test_set: true"):
        Study.load(preset)
