"""mvdepth-eval --split test: each configured validation set's dataset on its held-out test split
(docs/study-protocol.md, "Data sets"), rows and tables that name their split."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from helpers import copy_run, tiny_config

from mvdepth.data import build_dataset
from mvdepth.data import fixtures as fx
from mvdepth.eval import cli as eval_cli
from mvdepth.eval import evaluate as evaluation
from mvdepth.eval.evaluate import EvalInputError, check_settings, eval_dir, evaluate_checkpoints
from mvdepth.runs import load_model
from mvdepth.utils.io import read_jsonl
from mvdepth.validation import (
    NO_TEST_FOLD,
    TEST_ITEMS,
    NoTestFoldError,
    build_val_sets,
    evaluate_dataset,
)


def result_rows(path) -> list[dict]:
    return [r for r in read_jsonl(path) if "dataset" in r]


def synthetic_test_set(cfg, split: str = "test"):
    """``build_dataset``'s own ``split`` set of the config's first validation entry."""
    entry = cfg.data.val[0]
    return build_dataset(
        "synthetic", None, split, num_views=int(entry.num_views),
        image_size=tuple(entry.image_size), seed=0, centres=cfg.data.centres,
        **dict(entry.options),
    )  # fmt: skip


def test_the_test_sets_are_build_datasets_test_split_of_256_samples(tmp_path):
    cfg = tiny_config(tmp_path / "run")  # data.val.0: synthetic, items=2
    assert TEST_ITEMS == 256
    ((val, val_count),) = build_val_sets(cfg).values()
    ((test, test_count),) = build_val_sets(cfg, split="test").values()
    # The protocol's size, not the validation entry's items; --items still caps it.
    assert val_count == 2 and test_count == TEST_ITEMS
    assert [n for _, n in build_val_sets(cfg, 4, split="test").values()] == [4]
    # Same views, image size and options; other scenes: build_dataset's test seed.
    reference = synthetic_test_set(cfg)
    for i in range(2):
        sample, expected, held = test[i], reference[i], val[i]
        assert sample["scene"] == expected["scene"] != held["scene"]
        torch.testing.assert_close(sample["images"], expected["images"])
        assert sample["images"].shape == held["images"].shape == (4, 3, 28, 56)
        assert not torch.equal(sample["depths"], held["depths"])
    with pytest.raises(ValueError, match="split must be one of"):
        build_val_sets(cfg, split="train")


def test_split_test_rows_are_the_test_samples_and_coexist_with_val(finished_run, tmp_path):
    run = copy_run(finished_run, tmp_path / "run")
    weights = run / "model.safetensors"
    eval_cli.main([str(weights), "--split", "test", "--items", "3", "--units", "normalised"])
    # Its own folder by default: the validation folder is not touched.
    out = run / "eval-test"
    assert eval_dir(weights, "test") == out and eval_dir(run) == run / "eval"
    assert not (run / "eval" / "results.jsonl").exists()
    (test_row,) = result_rows(out / "results.jsonl")
    assert test_row["split"] == "test" and test_row["settings"]["split"] == "test"
    assert test_row["samples"] == 3 and test_row["settings"]["items"] == 3
    # The numbers are the model's on build_dataset(..., "test", ...)'s first 3 samples.
    model, cfg, _ = load_model(weights)
    expected = evaluate_dataset(model, synthetic_test_set(cfg), range(3))["normalised"].means()
    assert test_row["l1"] == pytest.approx(expected["l1"], rel=1e-6)
    on_val = evaluate_dataset(model, synthetic_test_set(cfg, "val"), range(3))["normalised"]
    assert test_row["l1"] != pytest.approx(on_val.means()["l1"], rel=1e-6)
    # The tables say so: a Markdown title and a CSV/JSON column.
    table = (out / "results.md").read_text()
    assert "### synthetic (normalised scale, test split)" in table
    assert "### synthetic (normalised scale)" not in table
    (csv_row,) = csv.DictReader((out / "results.csv").open())
    assert csv_row["split"] == "test"
    assert [r["split"] for r in json.loads((out / "results.json").read_text())] == ["test"]

    # Both splits into one folder: two row sets side by side, each resumed, never mixed.
    shared = tmp_path / "shared"
    common = ["--items", "3", "--units", "normalised", "--out", str(shared)]
    val_rows = evaluate_checkpoints([weights], shared, items=3, units=("normalised",))
    eval_cli.main([str(weights), "--split", "test", *common])  # evaluated afresh
    rows = result_rows(shared / "results.jsonl")
    assert sorted(r["split"] for r in rows) == ["test", "val"]
    by_split = {r["split"]: r for r in rows}
    assert by_split["val"]["l1"] == val_rows[0]["l1"] != by_split["test"]["l1"]
    assert by_split["test"]["l1"] == test_row["l1"]
    assert "test split" in (shared / "results.md").read_text()

    def no_loading(*args, **kwargs):
        raise AssertionError("a finished evaluation was computed again")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("mvdepth.runs.load_model", no_loading)
        again = evaluate_checkpoints(
            [weights], shared, items=3, units=("normalised",), split="test"
        )
        assert [r["l1"] for r in again] == [test_row["l1"]]
        eval_cli.main([str(weights), *common])  # the val rows resume too
    assert "test split" not in (shared / "results.md").read_text()
    assert len(result_rows(shared / "results.jsonl")) == 2


def test_without_items_the_test_split_evaluates_256_samples(finished_run, tmp_path, monkeypatch):
    """The default count reaches the evaluation (only its first sample is computed here)."""
    run = copy_run(finished_run, tmp_path / "run")
    asked = []

    def first_sample_only(model, dataset, indices, **kwargs):
        indices = list(indices)
        asked.append((dataset.seed, len(indices)))
        return evaluate_dataset(model, dataset, indices[:1], **kwargs)

    monkeypatch.setattr(evaluation, "evaluate_dataset", first_sample_only)
    rows = evaluate_checkpoints([run / "model.safetensors"], units=("normalised",), split="test")
    assert asked == [(2, TEST_ITEMS)]  # build_dataset's synthetic test seed, 3 * 0 + 2
    assert [(r["split"], r["settings"]["items"]) for r in rows] == [("test", None)]
    assert (run / "eval-test" / "results.jsonl").is_file()


def test_rows_from_before_the_split_read_as_val(finished_run, tmp_path, monkeypatch):
    run = copy_run(finished_run, tmp_path / "run")
    weights, out = run / "model.safetensors", tmp_path / "eval"
    evaluate_checkpoints([weights], out, items=2, units=("normalised",))
    old = [{k: v for k, v in r.items() if k != "split"} for r in read_jsonl(out / "results.jsonl")]
    (out / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in old))

    def no_loading(*args, **kwargs):
        raise AssertionError("an old validation row was evaluated again")

    monkeypatch.setattr("mvdepth.runs.load_model", no_loading)
    rows = evaluate_checkpoints([weights], out, items=2, units=("normalised",))
    assert [r["split"] for r in rows] == ["val"]
    assert "### synthetic (normalised scale)" in (out / "results.md").read_text()
    assert next(csv.DictReader((out / "results.csv").open()))["split"] == "val"
    assert "test split" not in (out / "results.md").read_text()


def test_an_unknown_split_is_argparses_one_line_error(finished_run, capsys):
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main([str(finished_run), "--split", "train"])
    assert exit_info.value.code == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("mvdepth-eval: error: argument --split: invalid choice: 'train'")
    with pytest.raises(EvalInputError, match="split must be one of"):
        check_settings(split="train")


@pytest.mark.parametrize("name", sorted(NO_TEST_FOLD))
def test_a_dataset_without_a_test_fold_is_refused_in_one_line(name, finished_run, tmp_path, capsys):
    assert set(NO_TEST_FOLD) == {"arkitscenes", "wildrgbd"}
    # Refused before anything is built: the root need not even exist.
    cfg = tiny_config(tmp_path / "run", f"data.val.0.name={name}", "+data.val.0.root=/nowhere")
    with pytest.raises(NoTestFoldError, match=rf"data\.val\.0 \({name}\): {name} has no test fold"):
        build_val_sets(cfg, split="test")
    run = copy_run(finished_run, tmp_path / "copy")
    argv = [str(run / "model.safetensors"), "--split", "test", f"data.val.0.name={name}"]
    with pytest.raises(SystemExit) as exit_info:
        eval_cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("mvdepth-eval: ") and f"{name} has no test fold" in line
    assert "model.safetensors" in line and not result_rows(run / "eval-test" / "results.jsonl")


def test_the_loaders_agree_with_no_test_fold(tmp_path):
    """Each loader without an entry in NO_TEST_FOLD reads split="test" from its split file;
    each with one refuses it; train never holds a test fold's scenes."""
    size = {"num_views": 2, "image_size": (28, 28), "cache_dir": tmp_path / "cache"}
    splits = tmp_path / "splits"
    fx.write_arkitscenes(tmp_path / "ark")
    fx.write_wildrgbd(tmp_path / "wild")
    for name, root in (("arkitscenes", tmp_path / "ark"), ("wildrgbd", tmp_path / "wild")):
        with pytest.raises(ValueError, match="not 'test'|not test"):
            build_dataset(name, root, "test", splits_dir=splits, progress=False, **size)
    held, kept = "0a1b2c3d-0000-4000-8000-00000000000a", "0a1b2c3d-0000-4000-8000-00000000000b"
    fx.write_megasynth(tmp_path / "mega", scene_id=held, count=3, seed=0)
    fx.write_megasynth(tmp_path / "mega", scene_id=kept, count=3, seed=1)
    (splits / "megasynth").mkdir(parents=True)
    (splits / "megasynth" / "test.json").write_text(
        json.dumps({"dataset": "megasynth", "split": "test", "scenes": [{"scene": held}]})
    )
    common = {"splits_dir": splits, "progress": False, **size}
    test = build_dataset("megasynth", tmp_path / "mega", "test", **common)
    assert test.index.scenes == [held] and test[0]["scene"] == held
    train = build_dataset("megasynth", tmp_path / "mega", "train", **common)
    assert train.index.scenes == [kept]
    # Through the configured sets: a megasynth entry's test set is that fold.
    cfg = tiny_config(tmp_path / "run")
    cfg.data.val[0] = {
        "name": "megasynth", "root": str(tmp_path / "mega"), "num_views": 2,
        "image_size": [28, 28], "items": 1,
        "options": {"splits_dir": str(splits), "cache_dir": str(tmp_path / "cache"),
                    "progress": False},
    }  # fmt: skip
    ((dataset, count),) = build_val_sets(cfg, split="test").values()
    assert dataset.split == "test" and dataset.index.scenes == [held] and count == 1
