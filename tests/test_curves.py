"""Validation curves per PE: EMA on irregular steps, seed aggregation, loading and the figure."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mvdepth.eval.curves import (
    aggregate,
    ema,
    load_runs,
    mean_depth_floor,
    pe_colours,
    plot_pe_curves,
    summary_table,
)

ROOT = Path(__file__).parents[1]


def write_run(
    root: Path, pe: str, seed: int, rows: list[dict], *, name: str = "exp", tail: str = ""
) -> Path:
    """A fake run directory: ``config.yaml`` as the trainer writes it, ``metrics.jsonl``."""
    run_dir = root / f"{pe}-seed{seed}"
    run_dir.mkdir(parents=True)
    (run_dir / "config.yaml").write_text(f"pe:\n  name: {pe}\nname: {name}\nseed: {seed}\n")
    lines = [json.dumps(row) for row in rows]
    (run_dir / "metrics.jsonl").write_text("\n".join(lines) + "\n" + tail)
    return run_dir


def val_rows(steps, values, dataset: str = "co3d", metric: str = "l1") -> list[dict]:
    return [{"step": s, f"val/{dataset}/{metric}": v} for s, v in zip(steps, values, strict=True)]


# --- EMA --------------------------------------------------------------------------------------


def test_ema_irregular_spacing_by_hand():
    """Bias-corrected: the first point is the first value, then m / w with
    m_i = d_i m_{i-1} + (1 - d_i) v_i, w_i = d_i w_{i-1} + (1 - d_i), d_0 = d_1."""
    steps, values = np.array([0, 1000, 3000, 3500]), np.array([1.0, 0.0, 0.0, 2.0])
    d = [0.5, 0.5, 0.25, 0.5**0.5]  # 0.5 ** (delta / 1000), the first repeated

    def by_hand(d):
        m = w = 0.0
        out = []
        for di, v in zip(d, values, strict=True):
            m, w = di * m + (1 - di) * v, di * w + (1 - di)
            out.append(m / w)
        return out

    expected = by_hand(d)
    assert expected[0] == 1.0 and expected[1] == pytest.approx(1 / 3)
    np.testing.assert_allclose(ema(steps, values, 0.5), expected)
    # per=500 doubles the exponents.
    np.testing.assert_allclose(ema(steps, values, 0.5, per=500), by_hand([x * x for x in d]))
    # The untrained first value is not a prior: a short run's last point follows its values
    # (the old form kept d^n of the first value: 0.05 ** 3 here would still weigh it).
    late = ema(np.arange(0, 4000, 500), np.r_[10.0, np.ones(7)], 0.95, per=12.5)
    assert late[-1] == pytest.approx(1.0, abs=1e-3)


def test_relative_smoothing_follows_the_run_length(tmp_path):
    from mvdepth.eval.curves import relative_ema_per

    short = load_runs([write_run(tmp_path / "a", "rope", 0, val_rows([0, 3000], [2.0, 1.0]))])
    long = load_runs([write_run(tmp_path / "b", "rope", 0, val_rows([0, 240000], [2.0, 1.0]))])
    assert relative_ema_per(short) == pytest.approx(12.5) and relative_ema_per(long) == 1000


def test_ema_decay_zero_is_identity_and_bad_input_is_rejected():
    steps, values = np.array([0, 10, 500, 20000]), np.array([3.0, 1.0, 4.0, 1.5])
    np.testing.assert_array_equal(ema(steps, values, 0.0), values)
    with pytest.raises(ValueError, match="strictly increasing"):
        ema(np.array([0, 10, 10]), np.ones(3), 0.9)
    with pytest.raises(ValueError, match="decay"):
        ema(steps, values, 1.0)


# --- aggregation ------------------------------------------------------------------------------


def test_aggregate_mean_and_std_over_seeds(tmp_path):
    write_run(tmp_path, "rope", 0, val_rows([0, 500, 1000], [1.0, 2.0, 3.0]))
    write_run(tmp_path, "rope", 1, val_rows([0, 500, 1000], [3.0, 4.0, 8.0]))
    write_run(tmp_path, "gta", 0, val_rows([0, 500, 1000], [5.0, 6.0, 7.0]))
    runs = load_runs([tmp_path])
    result = aggregate(runs, "co3d", "l1", decay=0.0)
    assert list(result) == ["gta", "rope"]
    rope = result["rope"]
    np.testing.assert_array_equal(rope.steps, [0, 500, 1000])
    np.testing.assert_allclose(rope.mean, [2.0, 3.0, 5.5])
    np.testing.assert_allclose(rope.std, [2**0.5, 2**0.5, 5 / 2**0.5])  # ddof=1
    assert rope.n_seeds == 2
    gta = result["gta"]
    assert gta.n_seeds == 1 and np.all(gta.std == 0)
    np.testing.assert_allclose(gta.mean, [5.0, 6.0, 7.0])
    # smoothing happens per run, before the mean: decay 0.5 per 1k, steps 500 apart
    seed0 = ema([0, 500, 1000], [1.0, 2.0, 3.0], 0.5)
    seed1 = ema([0, 500, 1000], [3.0, 4.0, 8.0], 0.5)
    smoothed = aggregate(runs, "co3d", "l1", decay=0.5)["rope"]
    np.testing.assert_allclose(smoothed.mean, (np.array(seed0) + np.array(seed1)) / 2)


def test_aggregate_uses_shared_steps_and_warns(tmp_path):
    a = write_run(tmp_path, "rope", 0, val_rows([0, 500, 1000], [1.0, 2.0, 3.0]))
    b = write_run(tmp_path, "rope", 1, val_rows([0, 1000, 1500], [3.0, 5.0, 9.0]))
    runs = load_runs([a, b])
    with pytest.warns(UserWarning, match=r"different steps of val/co3d/l1.* 2 steps") as record:
        result = aggregate(runs, "co3d", "l1", decay=0.5)["rope"]
    assert str(a) in str(record[0].message) and str(b) in str(record[0].message)
    np.testing.assert_array_equal(result.steps, [0, 1000])
    # each run is smoothed over all its own points, then read at the shared steps
    np.testing.assert_allclose(
        result.mean,
        [2.0, (ema([0, 500, 1000], [1, 2, 3], 0.5)[2] + ema([0, 1000], [3, 5], 0.5)[1]) / 2],
    )
    d = 0.5**0.5  # seed 0 by hand: d_0 = d_1 = d_2 = d
    m = d * (d * (1 - d) * 1 + (1 - d) * 2) + (1 - d) * 3
    w = d * (d * (1 - d) + (1 - d)) + (1 - d)
    assert ema([0, 500, 1000], [1, 2, 3], 0.5)[2] == pytest.approx(m / w)


def test_aggregate_without_shared_steps_raises_naming_runs(tmp_path):
    a = write_run(tmp_path, "rope", 0, val_rows([0, 500], [1.0, 2.0]))
    b = write_run(tmp_path, "rope", 1, val_rows([1000, 1500], [3.0, 4.0]))
    c = write_run(tmp_path, "rope", 2, val_rows([0, 500], [1.0, 2.0], dataset="megasynth"))
    runs = load_runs([tmp_path])
    with pytest.raises(ValueError, match="share no steps of val/co3d/l1") as info:
        aggregate(runs, "co3d")
    assert str(a) in str(info.value) and str(b) in str(info.value)
    assert f"{c} (no points)" in str(info.value)


# --- loading ----------------------------------------------------------------------------------


def test_parent_folder_expands_into_runs(tmp_path):
    exp = tmp_path / "runs" / "paper_depth"
    rows = val_rows([0, 500], [1.0, 0.5]) + [{"step": 510, "train/loss": 0.3}]
    write_run(exp, "rope", 0, rows, tail='{"step": 520, "val/co')  # truncated last line
    write_run(exp, "rope", 1, rows + val_rows([500], [0.25]))  # step 500 re-logged
    write_run(exp, "dppe_dual", 0, rows + val_rows([500], [0.4], dataset="megasynth"))
    (exp / "prope-seed0").mkdir()
    (exp / "prope-seed0" / "config.yaml").write_text("pe:\n  name: prope\nseed: 0\nname: exp\n")
    with pytest.warns(UserWarning, match="prope-seed0: config.yaml without metrics.jsonl"):
        runs = load_runs([tmp_path / "runs", exp / "rope-seed0"])  # the same run twice: once
    assert [(r.path.name, r.pe, r.seed, r.name) for r in runs] == [
        ("dppe_dual-seed0", "dppe_dual", 0, "exp"),
        ("rope-seed0", "rope", 0, "exp"),
        ("rope-seed1", "rope", 1, "exp"),
    ]
    steps, values = runs[1].curves["co3d"]["l1"]
    np.testing.assert_array_equal(steps, [0, 500])
    np.testing.assert_array_equal(values, [1.0, 0.5])
    np.testing.assert_array_equal(runs[2].curves["co3d"]["l1"][1], [1.0, 0.25])  # the last one
    assert set(runs[0].curves) == {"co3d", "megasynth"}


def test_errors_name_the_path(tmp_path):
    good = write_run(tmp_path, "rope", 0, val_rows([0, 500], [1.0, 0.5]))
    no_metrics = tmp_path / "empty"
    no_metrics.mkdir()
    (no_metrics / "config.yaml").write_text("pe:\n  name: gta\nseed: 0\nname: exp\n")
    with pytest.raises(FileNotFoundError, match=f"{no_metrics}: run directory without metrics"):
        load_runs([no_metrics])
    with pytest.raises(FileNotFoundError, match=f"{tmp_path / 'missing'}: no such run directory"):
        load_runs([tmp_path / "missing"])
    (good / "config.yaml").rename(good / "config.bak")
    with pytest.raises(FileNotFoundError, match=f"{good}: run directory without config.yaml"):
        load_runs([good])
    (good / "config.bak").rename(good / "config.yaml")
    other = write_run(tmp_path / "other", "rope", 0, val_rows([0], [1.0]))
    with pytest.raises(ValueError, match=r"duplicate \(pe, seed\) = \('rope', 0\)") as info:
        load_runs([good, other])
    assert str(good) in str(info.value) and str(other) in str(info.value)
    train_only = write_run(tmp_path / "t", "gta", 0, [{"step": 10, "train/loss": 1.0}])
    runs = load_runs([good, train_only])
    with pytest.raises(ValueError, match=f"{train_only}: no validation rows for metric 'l1'"):
        plot_pe_curves(runs, out=tmp_path / "fig")
    with pytest.raises(ValueError, match=f"{good}: no validation rows for metric 'absrel'"):
        plot_pe_curves([good], out=tmp_path / "fig", metric="absrel")


# --- the figure, the table, the script --------------------------------------------------------


def fake_experiment(root: Path) -> Path:
    rng = np.random.default_rng(0)
    steps = np.arange(0, 20001, 500)
    for pe, level in (("rope", 0.5), ("dppe_dual", 0.4)):
        for seed in range(3 if pe == "rope" else 1):
            rows = []
            for dataset in ("megasynth", "co3d"):
                values = level + np.exp(-steps / 5000) + 0.03 * rng.standard_normal(steps.size)
                rows += val_rows(steps.tolist(), values.tolist(), dataset=dataset)
            write_run(root, pe, seed, rows)
    return root


def test_plot_writes_png_and_pdf(tmp_path):
    runs = load_runs([fake_experiment(tmp_path / "runs")])
    paths = plot_pe_curves(runs, out=tmp_path / "figures" / "sub" / "pe_curves")
    assert paths == [tmp_path / "figures" / "sub" / f"pe_curves.{ext}" for ext in ("png", "pdf")]
    png, pdf = (p.read_bytes() for p in paths)
    assert png.startswith(b"\x89PNG\r\n\x1a\n") and len(png) > 10_000
    assert pdf.startswith(b"%PDF") and len(pdf) > 5_000
    # the datasets option: a given order, and unknown names are refused
    plot_pe_curves(runs, out=tmp_path / "one.png", datasets=["megasynth"], ema=0)
    assert (tmp_path / "one.png").is_file() and (tmp_path / "one.pdf").is_file()
    with pytest.raises(ValueError, match="no 'l1' validation rows for arkitscenes"):
        plot_pe_curves(runs, out=tmp_path / "x", datasets=["arkitscenes"])


def test_sixteen_encodings_get_sixteen_colours_and_room_for_their_legend(tmp_path):
    assert list(pe_colours(["a", "b"]).values()) == ["#1f77b4", "#ff7f0e"]  # tab10's first two
    names = [f"pe{i:02d}" for i in range(16)]
    assert len(set(pe_colours(names).values())) == 16
    steps = [0, 100, 200]
    runs = load_runs([write_run(tmp_path / "runs", pe, 0, val_rows(steps, [3.0, 2.0, 1.5]))
                      for pe in names])  # fmt: skip
    import matplotlib.image

    tall = matplotlib.image.imread(plot_pe_curves(runs, out=tmp_path / "many")[0])
    short = matplotlib.image.imread(plot_pe_curves(runs[:2], out=tmp_path / "two")[0])
    assert tall.shape[0] > short.shape[0] == int(3.6 * 150)


def test_mean_depth_floor_is_the_runs_last_baseline(tmp_path):
    """The dashed line of the figure: each run's last logged mean-depth L1, averaged."""
    rows = [
        [{"step": 0, "val/co3d/l1": 3.0, "val/co3d/mean_depth_l1": 2.0},
         {"step": 10, "val/co3d/l1": 1.0, "val/co3d/mean_depth_l1": 2.5}],
        [{"step": 0, "val/co3d/l1": 3.0, "val/co3d/mean_depth_l1": 1.0},
         {"step": 10, "val/co3d/l1": 1.0, "val/co3d/mean_depth_l1": 1.5}],
    ]  # fmt: skip
    runs = load_runs([write_run(tmp_path, "rope", seed, r) for seed, r in enumerate(rows)])
    assert mean_depth_floor(runs, "co3d") == pytest.approx((2.5 + 1.5) / 2)
    assert mean_depth_floor(runs, "megasynth") is None
    paths = plot_pe_curves(runs, out=tmp_path / "floor", ema=0)
    assert paths[0].stat().st_size > 10_000


def test_summary_table_and_script(tmp_path):
    write_run(tmp_path / "runs", "rope", 0, val_rows([0, 1000], [1.0, 2.0]))
    write_run(tmp_path / "runs", "rope", 1, val_rows([0, 1000], [3.0, 4.0]))
    write_run(tmp_path / "runs", "gta", 0, val_rows([0, 1000], [5.0, 6.0], dataset="arkit"))
    table = summary_table(load_runs([tmp_path / "runs"]), decay=0.5)
    assert table.splitlines() == [
        "| PE | arkit | co3d |",
        "| --- | --- | --- |",
        "| gta | 5.6667 (n=1, step 1000) | – |",
        f"| rope | – | 2.6667 ± {2**0.5:.4f} (n=2, step 1000) |",  # smoothed: 5/3, 11/3
    ]
    out = tmp_path / "fig" / "curves"
    command = [sys.executable, str(ROOT / "tools" / "plot_curves.py"), str(tmp_path / "runs"),
               "--out", str(out), "--ema", "0.5", "--ema-per", "1000",
               "--datasets", "co3d", "arkit"]  # fmt: skip
    text = subprocess.run(command, capture_output=True, text=True, check=True).stdout
    assert "| PE | co3d | arkit |" in text and "2.6667 ± 1.4142 (n=2, step 1000)" in text
    assert out.with_suffix(".png").is_file() and out.with_suffix(".pdf").is_file()
    failed = subprocess.run([*command[:2], str(tmp_path / "nope")], capture_output=True, text=True)
    assert failed.returncode == 1 and f"error: {tmp_path / 'nope'}: no such run" in failed.stderr
