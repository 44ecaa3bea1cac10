"""The benchmark scripts run end to end at toy sizes and print their tables."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[1]


def run(script: str, *args: str) -> str:
    command = [sys.executable, str(ROOT / "tools" / script), *args]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout


def test_benchmark_suite_writes_json_and_tables(tmp_path):
    import json

    text = run(
        "benchmark.py", "--out", str(tmp_path), "--repeats", "1",
        "--frames", "2", "--pes", "rope", "prope", "--image-size", "28", "42",
        "--attention-frames", "2", "--grid", "2", "3", "--heads", "2",
        "--datasets", "megasynth", "--items", "1", "--views", "2",
        "--view-size", "28", "56", "--predict-views", "3", "--max-views", "2", "3",
    )  # fmt: skip
    model = json.loads((tmp_path / "model.json").read_text())
    assert model["machine"]["torch"] and "tools/benchmark.py" in model["command"]
    assert [(r["pe"], r["frames"]) for r in model["rows"]] == [("rope", 2), ("prope", 2)]
    for row in model["rows"]:
        assert row["tokens"] == row["frames"] * (5 + 2 * 3)
        assert row["inference_s"] > 0 and row["train_peak_mib"] > row["inference_peak_mib"] > 0
    attention = json.loads((tmp_path / "attention.json").read_text())
    assert {r["method"] for r in attention["rows"]} == {
        "sdpa", "none", "rope", "gta", "prope", "dppe_tadd", "dppe_dual", "ucpe", "ucpe_dual",
        "ucpe_tadd",
    }  # fmt: skip
    data = json.loads((tmp_path / "data.json").read_text())
    assert [r["dataset"] for r in data["rows"]] == ["megasynth"]  # a spawned worker per dataset
    predict = json.loads((tmp_path / "predict.json").read_text())
    assert [(r["views"], r["max_views"], r["groups"]) for r in predict["rows"]] == [
        (3, 2, 2), (3, 3, 1),
    ]  # fmt: skip
    for row in predict["rows"]:
        assert row["seconds_per_view"] == row["seconds"] / 3 and row["peak_mib"] > 0
    for suite in ("model", "attention", "data", "predict"):
        table = (tmp_path / f"{suite}.md").read_text()
        assert table.startswith(f"## {suite}") and table.strip() in text


def test_data_tools_index_splits_and_bench(tmp_path):
    import json

    from mvdepth.data import build_dataset
    from mvdepth.data import fixtures as fx

    for i in range(4):
        fx.write_megasynth(tmp_path / "m", f"{i:08d}-0000-4000-8000-000000000000", count=4, seed=i)
    (tmp_path / "m" / "split_0" / "broken" / "hanwen").mkdir(parents=True)
    (tmp_path / "m" / "split_0" / "broken" / "hanwen" / "opencv_cameras.json").write_text("{")
    cache = str(tmp_path / "cache")
    text = run("build_index.py", "data=paper", f"data.train.1.root={tmp_path / 'm'}", "data.val=[]",
               "--only", "megasynth", "--cache-dir", cache)  # fmt: skip
    assert "megasynth: 4 scenes, 16 frames" in text and "skipped 1 scenes" in text
    assert "broken" in text and "unreadable JSON" in text
    text = run("make_splits.py", "--dataset", "megasynth", "--root", str(tmp_path / "m"),
               "--num-scenes", "2", "--num-views", "3", "--cache-dir", cache,
               "--out", str(tmp_path / "splits"))  # fmt: skip
    assert "2 scenes" in text
    content = json.loads((tmp_path / "splits" / "megasynth" / "val.json").read_text())
    assert len(content["scenes"]) == 2 and all(len(s["frames"]) == 3 for s in content["scenes"])
    common = dict(num_views=3, image_size=(28, 28), cache_dir=cache, splits_dir=tmp_path / "splits")
    val = build_dataset("megasynth", tmp_path / "m", "val", **common)
    assert [val[i]["frames"] for i in range(2)] == [s["frames"] for s in content["scenes"]]
    train = build_dataset("megasynth", tmp_path / "m", "train", **common)
    assert len(train) == 2 and not set(train.index.scenes) & set(val.index.scenes)
    # The test fold: drawn from what val.json does not name, then held out of train too. With
    # val's own seed a plain draw of one scene would be one of val's (scene 3 of 0-3).
    text = run("make_splits.py", "--dataset", "megasynth", "--root", str(tmp_path / "m"),
               "--split", "test", "--num-scenes", "1", "--num-views", "3", "--seed", "0",
               "--cache-dir", cache, "--out", str(tmp_path / "splits"))  # fmt: skip
    test_file = json.loads((tmp_path / "splits" / "megasynth" / "test.json").read_text())
    assert test_file["split"] == "test" and len(test_file["scenes"]) == 1
    test = build_dataset("megasynth", tmp_path / "m", "test", **common)
    assert not set(test.index.scenes) & set(val.index.scenes)
    train = build_dataset("megasynth", tmp_path / "m", "train", **common)
    assert len(train) == 1 and not set(train.index.scenes) & set(test.index.scenes)
    refused = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "make_splits.py"), "--dataset", "arkitscenes",
         "--csv", "x.csv", "--split", "test"], capture_output=True, text=True,
    )  # fmt: skip
    assert refused.returncode != 0 and len(refused.stderr.strip().splitlines()) == 1
    assert "--split test: arkitscenes has no test fold" in refused.stderr


def test_arkitscenes_official_validation_split_is_shipped():
    import json

    content = json.loads((ROOT / "datasets" / "arkitscenes" / "val.json").read_text())
    assert content["source"] == "3dod_train_val_splits.csv"
    assert len(content["scenes"]) == 549  # the official Validation fold of the 3dod subset


def test_scale_spread_tool_prints_one_row_per_trajectory_and_baseline():
    text = run(
        "scale_spread.py", "--trajectories", "orbit", "truck", "--baselines", "0.3", "0.05:1",
        "--samples", "4", "--size", "28", "28", "--layout-samples", "3",
    )  # fmt: skip
    lines = [line for line in text.splitlines() if line.startswith("|")]
    assert "rotation R^2" in lines[0] and "scale-oracle L1" in lines[0]
    assert lines[0].rstrip().endswith("layout x oracle L1 | layout x rotation L1 |")
    rows = [line.split("|")[1:-1] for line in lines[2:]]
    assert [(r[0].strip(), r[1].strip(), r[2].strip()) for r in rows] == [
        ("orbit", "0.3-0.3", "4"), ("orbit", "0.05-1", "4"),
        ("truck", "0.3-0.3", "4"), ("truck", "0.05-1", "4"),
    ]  # fmt: skip
    assert all(float(r[-4]) == 0.0 for r in rows[2:])  # a truck's views do not turn
    assert all(float(r[-1]) > 0 for r in rows)
