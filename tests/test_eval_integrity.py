"""mvdepth-eval's failure behaviour: tables that never mislead (final weights compared by
content, no doubled rows), and every user error one line with exit status 2."""

from __future__ import annotations

import errno
import json
import threading
from pathlib import Path

import pytest
from helpers import copy_run, tiny_config

from mvdepth.eval import cli as eval_cli
from mvdepth.eval.evaluate import (
    EvalInputError,
    EvalLockedError,
    NothingEvaluatedError,
    evaluate_checkpoints,
)
from mvdepth.runs import read_checkpoint
from mvdepth.utils.io import read_jsonl, save_safetensors_atomic


def fails_in_one_line(capsys, argv: list[str], prog: str = "mvdepth-eval") -> str:
    """Run ``main(argv)``; assert exit status 2 and a last stderr line ``<prog>: ...`` without
    a traceback; return that line (progress bars may precede it)."""
    main = eval_cli.main
    if prog == "mvdepth-study":
        from mvdepth.eval import study_cli

        main = study_cli.main
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith(f"{prog}: "), err
    return line


def normalised_table(out: Path) -> str:
    return (out / "results.md").read_text().split("### synthetic (normalised scale)")[1]


def test_replaced_final_weights_are_not_shown_as_the_last_checkpoint(finished_run, tmp_path):
    """model.safetensors stands for the last checkpoint only when it holds its trained
    weights, compared tensor by tensor."""
    run = copy_run(finished_run, tmp_path / "run")
    out = tmp_path / "eval"
    eval_cli.main([str(run), "--out", str(out)])
    # Unchanged: one row stands for both, and the rows say what was compared.
    assert "checkpoint-00000002.pt (= final weights)" in normalised_table(out)
    assert "model.safetensors" not in normalised_table(out)
    final = [r for r in read_jsonl(out / "results.jsonl") if "final_check" in r]
    check = final[0]["final_check"]
    trained = read_checkpoint(run / "checkpoints" / "checkpoint-00000002.pt")["model"]
    assert check["equal"] and check["step"] == 2 and check["tensors"] == len(trained) > 0
    assert check["checkpoint"].endswith("checkpoint-00000002.pt")

    # Replaced weights (another training's, or edited) are their own row, never "= final".
    from safetensors.torch import load_file, save_file

    weights = run / "model.safetensors"
    state = load_file(weights)
    key = next(k for k in trained if k.startswith("depth_head.") and k.endswith("weight"))
    state[key] = state[key] * 1.5
    save_file(state, weights)
    eval_cli.main([str(run), "--out", str(out)])
    table = normalised_table(out)
    assert "(= final weights)" not in table
    assert "| checkpoint-00000002.pt | 2 |" in table and "| model.safetensors |" in table
    rows = evaluate_checkpoints([weights], out, units=("normalised",))
    assert rows[0]["final_check"]["equal"] is False
    assert rows[0]["final_check"]["differs"] == f"{key} (values)"


def test_two_evaluations_into_one_out_never_double_a_row(finished_run, tmp_path):
    """A row is identified by its file (path, fingerprint), set, units and settings: however
    often one evaluates into one --out, each is there once."""
    out = tmp_path / "eval"
    eval_cli.main([str(finished_run), "--out", str(out)])
    lines = (out / "results.jsonl").read_text()
    table = (out / "results.md").read_text()
    assert len(json.loads((out / "results.json").read_text())) == 3 * 2  # 3 files x 2 units
    # Rows appended twice (as two evaluators racing on one --out used to leave them): the
    # re-evaluation keeps one row per identity, in the tables and in results.jsonl.
    with open(out / "results.jsonl", "a") as f:
        f.write(lines)
    eval_cli.main([str(finished_run), "--out", str(out)])
    assert len(json.loads((out / "results.json").read_text())) == 3 * 2
    assert (out / "results.md").read_text() == table
    assert (out / "results.jsonl").read_text() == lines


def test_a_second_evaluator_of_one_out_refuses(finished_run, tmp_path, monkeypatch, capsys):
    """Two evaluators at once would each append every row: the second refuses at once, naming
    the first (an OS lock on ``<out>/.lock``), and the first's rows are there once."""
    import mvdepth.eval.evaluate as evaluate

    entered, release = threading.Event(), threading.Event()
    real = evaluate.evaluate_dataset
    calls = []

    def held(*args, **kwargs):
        calls.append(1)
        if len(calls) == 1:
            entered.set()
            release.wait(60)
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate, "evaluate_dataset", held)
    weights = str(finished_run / "model.safetensors")
    second = tmp_path / "second"
    first = threading.Thread(target=evaluate_checkpoints, args=([weights], second))
    first.start()
    try:
        assert entered.wait(60)
        line = fails_in_one_line(capsys, [weights, "--out", str(second)])
        assert "is being written by another evaluation (PID" in line and str(second) in line
        with pytest.raises(EvalLockedError):
            evaluate_checkpoints([weights], second)
    finally:
        release.set()
        first.join(60)
    rows = [r for r in read_jsonl(second / "results.jsonl") if "dataset" in r]
    assert len(rows) == 2 and len(calls) == 1
    # Free again once the first is done.
    assert len(evaluate_checkpoints([weights], second)) == 2


@pytest.mark.parametrize(
    "argument, value",
    [("--items", "0"), ("--items", "-1"), ("--max-depth", "-1"), ("--max-depth", "0"),
     ("--max-depth", "nan")],
)  # fmt: skip
def test_arguments_that_evaluate_nothing_are_refused(
    finished_run, tmp_path, capsys, argument, value
):
    out = tmp_path / "eval"
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main([str(finished_run / "model.safetensors"), "--out", str(out), argument, value])
    assert exit_info.value.code == 2
    assert f"argument {argument}: must be" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(EvalInputError, match=argument.strip("-").replace("-", "_")):
        evaluate_checkpoints(
            [finished_run / "model.safetensors"], out, **{argument.strip("-").replace("-", "_"): 0}
        )


def test_an_evaluation_of_no_sample_is_an_error_naming_the_sets(finished_run, tmp_path, capsys):
    out = tmp_path / "eval"
    weights = str(finished_run / "model.safetensors")
    line = fails_in_one_line(capsys, [weights, "--out", str(out), "data.val.0.items=0"])
    assert "no sample was evaluated" in line and "synthetic: 0 of 0 samples" in line
    assert not (out / "results.md").exists()  # no NaN table
    # Rows of no sample are never served from the cache: the data may be readable later.
    with pytest.raises(NothingEvaluatedError):
        evaluate_checkpoints([weights], out, overrides=("data.val.0.items=0",))
    rows = evaluate_checkpoints([weights], out, units=("normalised",))
    assert rows[0]["samples"] == 2


def test_weights_of_another_model_size_are_an_error(finished_run, tmp_path, capsys):
    from mvdepth.runs import seeded_model

    run = copy_run(finished_run, tmp_path / "run")
    bigger = seeded_model(
        tiny_config(tmp_path / "x", "model.backbone.embed_dim=64", "model.aggregator.embed_dim=64")
    )
    state = {k: v.detach().clone() for k, v in bigger.state_dict().items()}
    save_safetensors_atomic(state, run / "model.safetensors")
    out = tmp_path / "eval"
    line = fails_in_one_line(capsys, [str(run / "model.safetensors"), "--out", str(out)])
    assert f"mvdepth-eval: {run / 'model.safetensors'}: weights of another model" in line
    assert "differ in shape" in line and "64] in the file" in line
    # Among the run's checkpoints too: the whole evaluation fails, it is not a warning.
    fails_in_one_line(capsys, [str(run), "--out", str(tmp_path / "all")])


def test_an_unreadable_checkpoint_is_skipped_unless_all_are(finished_run, tmp_path, capsys):
    run = copy_run(finished_run, tmp_path / "run")
    broken = run / "checkpoints" / "checkpoint-00000001.pt"
    broken.write_bytes(broken.read_bytes()[:1000])  # truncated
    out = tmp_path / "eval"
    with pytest.warns(UserWarning, match="checkpoint-00000001.pt.*not evaluated"):
        eval_cli.main([str(run), "--out", str(out)])
    assert "checkpoint-00000002.pt (= final weights)" in normalised_table(out)
    with pytest.warns(UserWarning):
        line = fails_in_one_line(capsys, [str(broken), "--out", str(tmp_path / "alone")])
    assert "no file could be evaluated (1 tried)" in line and str(broken) in line


def test_user_errors_end_in_one_line(finished_run, tmp_path, capsys, monkeypatch):
    weights = str(finished_run / "model.safetensors")
    out = str(tmp_path / "eval")
    missing = tmp_path / "missing"
    line = fails_in_one_line(capsys, [str(missing)])
    assert line == f"mvdepth-eval: {missing} is neither a checkpoint nor a run directory"
    line = fails_in_one_line(capsys, [str(tmp_path)])
    assert "has no checkpoints/ and no model.safetensors" in line
    line = fails_in_one_line(capsys, [weights, "--out", out, "nosuchkey=1"])
    assert "nosuchkey" in line
    line = fails_in_one_line(capsys, [weights, "--out", out, "pe=nosuch"])
    assert "pe/nosuch" in line
    afile = tmp_path / "afile"
    afile.write_text("")
    assert str(afile) in fails_in_one_line(capsys, [weights, "--out", str(afile)])

    # A full disk writing the tables.
    import mvdepth.eval.evaluate as evaluate

    def full(path, text):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(evaluate, "write_text_atomic", full)
    line = fails_in_one_line(capsys, [weights, "--out", out])
    assert line == f"mvdepth-eval: {tmp_path / 'eval' / 'results.md'}: No space left on device"
