"""The protocol's statistics (mvdepth.eval.stats) against scipy and by hand, and the study's
"Pre-registered hypotheses" table built from them."""

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy import stats as scipy_stats

from mvdepth.errors import UserError
from mvdepth.eval.stats import holm, paired_difference, tost, verdict
from mvdepth.eval.study import (
    Hypotheses,
    Hypothesis,
    RunResult,
    Study,
    StudyError,
    comparison_table,
    endpoint_values,
    evaluate_hypotheses,
    hypotheses_table,
    parse_hypotheses,
    select_levels,
    selection_table,
)

RNG = np.random.default_rng(0)
CASES = [  # (a, b): paired samples of several sizes and spreads
    (RNG.normal(1.0, 0.1, 10), RNG.normal(1.05, 0.1, 10)),
    (RNG.normal(0.5, 0.02, 3), RNG.normal(0.5, 0.02, 3)),
    (np.array([1.0, 2.0]), np.array([0.5, 2.5])),
    (RNG.normal(3.0, 1.0, 25), RNG.normal(2.0, 1.0, 25)),
]


@pytest.mark.parametrize("a, b", CASES)
@pytest.mark.parametrize("confidence", [0.95, 0.9])
def test_paired_difference_matches_scipy(a, b, confidence):
    d = paired_difference(a, b, confidence)
    reference = scipy_stats.ttest_rel(a, b)
    n = len(a)
    assert d.n == n and d.confidence == confidence
    assert d.mean == pytest.approx(np.mean(a - b), rel=1e-12)
    assert d.std == pytest.approx(np.std(a - b, ddof=1), rel=1e-12)
    assert d.t == pytest.approx(reference.statistic, rel=1e-10)
    assert d.p == pytest.approx(reference.pvalue, rel=1e-9)
    se = np.std(a - b, ddof=1) / math.sqrt(n)
    low, high = scipy_stats.t.interval(confidence, n - 1, loc=np.mean(a - b), scale=se)
    assert d.ci == pytest.approx((low, high), rel=1e-10)
    half = scipy_stats.t.ppf((1 + confidence) / 2, n - 1) * se
    assert d.ci[1] - d.ci[0] == pytest.approx(2 * half, rel=1e-10)
    # The interval excludes 0 exactly when the two-sided test rejects at 1 - confidence.
    assert (d.ci[0] > 0 or d.ci[1] < 0) == (d.p < 1 - confidence)
    if hasattr(reference, "confidence_interval"):  # scipy >= 1.10
        ci = reference.confidence_interval(confidence)
        assert d.ci == pytest.approx((ci.low, ci.high), rel=1e-10)


def test_paired_difference_is_antisymmetric():
    a, b = CASES[0]
    forward, backward = paired_difference(a, b), paired_difference(b, a)
    assert backward.mean == pytest.approx(-forward.mean) and backward.t == pytest.approx(-forward.t)
    assert backward.p == pytest.approx(forward.p)
    assert backward.ci == pytest.approx((-forward.ci[1], -forward.ci[0]))


@pytest.mark.parametrize("a, b", CASES)
@pytest.mark.parametrize("margin", [0.01, 0.05, 0.5, 2.0])
def test_tost_matches_two_one_sided_scipy_tests(a, b, margin):
    result = tost(a, b, margin)
    diff = a - b
    lower = scipy_stats.ttest_1samp(diff, -margin, alternative="greater")
    upper = scipy_stats.ttest_1samp(diff, margin, alternative="less")
    assert result.p_lower == pytest.approx(lower.pvalue, rel=1e-9, abs=1e-300)
    assert result.p_upper == pytest.approx(upper.pvalue, rel=1e-9, abs=1e-300)
    assert result.t_lower == pytest.approx(lower.statistic, rel=1e-10)
    assert result.t_upper == pytest.approx(upper.statistic, rel=1e-10)
    assert result.p == max(result.p_lower, result.p_upper)
    assert result.margin == margin and result.n == len(a)
    assert result.equivalent_at(0.05) == (lower.pvalue < 0.05 and upper.pvalue < 0.05)


def test_tost_is_equivalence_when_the_90_percent_interval_is_inside_the_margin():
    """The textbook duality: TOST at alpha rejects iff the 1 - 2 alpha interval lies inside
    (-margin, margin)."""
    a, b = CASES[0]
    ci = paired_difference(a, b, 0.90).ci
    inside = max(abs(ci[0]), abs(ci[1]))
    assert tost(a, b, inside * 1.001).equivalent_at(0.05)
    assert not tost(a, b, inside * 0.999).equivalent_at(0.05)


def test_holm_by_hand():
    assert holm([0.01, 0.04, 0.03, 0.005]) == pytest.approx([0.03, 0.06, 0.06, 0.02])
    # m = 3: sorted 0.01, 0.02, 0.5 -> x3, x2, x1 = 0.03, 0.04, 0.5; capped at 1 above.
    assert holm({"H2": 0.02, "H1": 0.01, "H3": 0.5}) == pytest.approx(
        {"H2": 0.04, "H1": 0.03, "H3": 0.5}
    )
    assert list(holm({"b": 0.3, "a": 0.2})) == ["b", "a"]  # the input's order
    assert holm([0.4, 0.6, 0.9]) == pytest.approx([1.0, 1.0, 1.0])
    assert holm([0.02]) == pytest.approx([0.02])
    assert len(holm([])) == 0
    # Ties get the same adjusted value.
    assert holm([0.01, 0.01, 0.2]) == pytest.approx([0.03, 0.03, 0.2])


@given(st.lists(st.floats(0, 1, allow_nan=False), min_size=1, max_size=30))
def test_holm_properties(pvalues):
    raw = np.array(pvalues)
    adjusted = holm(pvalues)
    assert adjusted.shape == raw.shape
    assert np.all(adjusted >= raw) and np.all(adjusted <= 1)
    # The adjusted values follow the raw ones' order (ties included).
    for i in range(len(raw)):
        for j in range(len(raw)):
            if raw[i] <= raw[j]:
                assert adjusted[i] <= adjusted[j]
    # Never below Bonferroni's smallest, never above Bonferroni's value.
    assert np.all(adjusted <= np.minimum(len(raw) * raw, 1) + 1e-12)
    # Rejections at alpha are Holm's step-down rule, by hand.
    alpha = 0.05
    rejected, m = set(), len(raw)
    for rank, index in enumerate(np.argsort(raw, kind="stable")):
        if raw[index] * (m - rank) >= alpha:
            break
        rejected.add(int(index))
    assert {int(i) for i in np.flatnonzero(adjusted < alpha)} == rejected


def test_zero_variance():
    same = paired_difference([1.0, 2.0, 3.0], [1.0, 2.0, 3.0])
    assert (same.mean, same.std, same.t, same.p, same.ci) == (0.0, 0.0, 0.0, 1.0, (0.0, 0.0))
    # Every pair differs by the same amount: a float mean of equal values (3 x 0.1) can be
    # off in the last digit; the std is exactly 0 all the same.
    shifted = paired_difference([0.2, 0.2, 0.2], [0.1, 0.1, 0.1])
    assert shifted.std == 0.0 and shifted.t == math.inf and shifted.p == 0.0
    assert shifted.ci == (shifted.mean, shifted.mean) == (0.1, 0.1)
    down = paired_difference([0.1, 0.1], [0.2, 0.2])
    assert down.t == -math.inf and down.p == 0.0
    # TOST: a constant difference inside the margin is equivalent, outside is not; at the
    # boundary t = 0 and the one-sided p is 0.5.
    inside = tost([0.2, 0.2, 0.2], [0.1, 0.1, 0.1], margin=0.5)
    assert (inside.p_lower, inside.p_upper, inside.p) == (0.0, 0.0, 0.0)
    outside = tost([0.2, 0.2, 0.2], [0.1, 0.1, 0.1], margin=0.05)
    assert (outside.p_lower, outside.p_upper) == (0.0, 1.0) and not outside.equivalent_at()
    boundary = tost([1.5, 1.5], [1.0, 1.0], margin=0.5)
    assert boundary.t_upper == 0.0 and boundary.p_upper == 0.5


@pytest.mark.parametrize(
    "a, b, message",
    [
        ([1.0], [2.0], "at least 2 pairs, got 1"),
        ([], [], "at least 2 pairs, got 0"),
        ([1.0, 2.0, 3.0], [1.0, 2.0], "got 3 and 2 values"),
        ([[1.0, 2.0]], [[1.0, 2.0]], r"1-D arrays .* shapes \(1, 2\) and \(1, 2\)"),
        ([1.0, np.nan, 2.0], [1.0, 2.0, 3.0], r"non-finite values at pairs \[1\]"),
        ([1.0, 2.0], [np.inf, 2.0], r"non-finite values at pairs \[0\]"),
    ],
)
def test_bad_inputs_are_refused_by_name(a, b, message):
    with pytest.raises(ValueError, match=message):
        paired_difference(a, b)
    with pytest.raises(ValueError, match=message):
        tost(a, b, 0.1)


def test_bad_parameters_are_refused_by_name():
    for margin in (0.0, -0.1, math.nan, math.inf):
        with pytest.raises(ValueError, match="margin must be finite and > 0"):
            tost([1.0, 2.0], [1.0, 2.0], margin)
    with pytest.raises(ValueError, match="confidence must be in"):
        paired_difference([1.0, 2.0], [1.0, 3.0], confidence=95)
    with pytest.raises(ValueError, match=r"in \[0, 1\], got \[1.5\] at \[1\]"):
        holm([0.1, 1.5])
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        holm([math.nan])
    with pytest.raises(ValueError, match="1-D"):
        holm([[0.1, 0.2]])


def test_verdicts():
    assert verdict(-0.1, 0.01) == "better"
    assert verdict(+0.1, 0.01) == "worse"
    assert verdict(-0.1, 0.2) == "inconclusive"  # never "no difference"
    assert verdict(-0.1, 0.2, p_equivalence=0.01) == "equivalent"
    assert verdict(-0.1, 0.01, p_equivalence=0.2) == "better"
    assert verdict(-0.1, 0.01, p_equivalence=0.01) == "better, within the margin"
    assert verdict(+0.1, 0.01, p_equivalence=0.01) == "worse, within the margin"
    assert verdict(-0.1, 0.05) == "inconclusive"  # p < alpha, strictly
    assert verdict(-0.1, 0.08, alpha=0.1) == "better"
    assert verdict(-0.1, 0.01, lower_is_better=False) == "worse"  # e.g. an accuracy


# --- the study's "Pre-registered hypotheses" table -------------------------------------------


PLAN = {
    "equivalence_margin": 0.02,
    "tests": [
        {"id": "H1a", "encoding": "prope", "reference": "rope"},
        {"id": "H2", "encoding": "dppe_dual", "reference": "prope", "equivalence": True},
    ],
}


def draw(rng, seeds, mean, spread=0.01):
    """``{seed: value}``, normal around ``mean``."""
    seeds = list(seeds)
    values = rng.normal(mean, spread, len(seeds))
    return {seed: float(v) for seed, v in zip(seeds, values, strict=True)}


def test_hypotheses_by_hand():
    rng = np.random.default_rng(1)
    seeds = range(10)
    values = {
        "trajectory=orbit": {
            "rope": draw(rng, seeds, 1.0),
            "prope": draw(rng, seeds, 0.8),
            "dppe_dual": draw(rng, range(1, 10), 0.8, 0.002),  # seed 0 missing: 9 pairs
        },
        "trajectory=lookat": {
            "rope": draw(rng, seeds, 1.0),
            "prope": draw(rng, seeds, 0.99),
            "dppe_dual": draw(rng, seeds, 0.9),
        },
    }
    plan = parse_hypotheses(PLAN)
    outcomes = evaluate_hypotheses(values, plan)
    assert [(o.setting, o.hypothesis.id) for o in outcomes] == [
        ("trajectory=orbit", "H1a"), ("trajectory=orbit", "H2"),
        ("trajectory=lookat", "H1a"), ("trajectory=lookat", "H2"),
    ]  # fmt: skip
    raw, raw_tost = [], []
    for o in outcomes:
        by_pe = values[o.setting]
        a, b = by_pe[o.hypothesis.encoding], by_pe[o.hypothesis.reference]
        common = sorted(set(a) & set(b))
        assert list(o.seeds) == common
        x, y = np.array([a[s] for s in common]), np.array([b[s] for s in common])
        reference = scipy_stats.ttest_rel(x, y)
        assert o.difference.t == pytest.approx(reference.statistic)
        assert o.difference.p == pytest.approx(reference.pvalue)
        raw.append(reference.pvalue)
        if o.hypothesis.equivalence:
            margin = 0.02 * y.mean()
            assert o.margin == pytest.approx(margin)
            lower = scipy_stats.ttest_1samp(x - y, -margin, alternative="greater").pvalue
            upper = scipy_stats.ttest_1samp(x - y, margin, alternative="less").pvalue
            assert o.equivalence.p == pytest.approx(max(lower, upper))
            raw_tost.append(max(lower, upper))
        else:
            assert o.equivalence is None and o.p_tost_holm is None
    assert outcomes[1].n == 9
    # Holm: one family of the four difference tests, one of the two equivalence tests.
    assert [o.p_holm for o in outcomes] == pytest.approx(holm(raw).tolist())
    assert [outcomes[1].p_tost_holm, outcomes[3].p_tost_holm] == pytest.approx(
        holm(raw_tost).tolist()
    )
    assert [o.verdict for o in outcomes] == [
        verdict(o.difference.mean, o.p_holm, o.p_tost_holm) for o in outcomes
    ]
    assert outcomes[0].verdict == "better"  # prope 0.8 against rope 1.0 over ten seeds
    assert outcomes[1].verdict == "equivalent"  # dppe_dual ~ prope, tight spread

    table = hypotheses_table(values, plan, source="final test l1")
    print(table)
    assert table.startswith("### Pre-registered hypotheses: final test l1\n")
    assert (
        "| id | setting | comparison | n | mean diff | 95 % CI | t | p | Holm p | margin "
        "| TOST p | Holm TOST p | verdict |" in table
    )
    h2 = outcomes[1]
    low, high = h2.difference.ci
    assert (
        f"| H2 | trajectory=orbit | dppe_dual - prope | 9 | {h2.difference.mean:+.4f} | "
        f"[{low:+.4f}, {high:+.4f}] | {h2.difference.t:+.2f} |" in table
    )
    assert f"| ±{h2.margin:.4f} |" in table
    assert "over the 4 difference tests and, separately, the 2 equivalence tests" in table
    assert "margin ±2 % of the reference's mean" in table


def test_hypotheses_without_pairs_keep_their_family_size():
    values = {
        "all": {
            "rope": {0: 1.0, 1: 1.1, 2: 1.2},
            "prope": {0: 0.8, 1: 0.85, 2: 0.95},
            "dppe_dual": {5: 0.8},  # no seed in common with prope
        }
    }
    plan = parse_hypotheses(PLAN)
    h1a, h2 = evaluate_hypotheses(values, plan)
    assert h2.n == 0 and h2.difference is None and h2.verdict == "not tested"
    # H2 counts with p = 1: Holm over two tests.
    assert h1a.p_holm == pytest.approx(min(1.0, 2 * h1a.difference.p))
    table = hypotheses_table(values, plan)
    assert "setting" not in table.splitlines()[2]  # one setting: no column
    assert (
        "| H2 | dppe_dual - prope | 0 | - | - | - | - | - | - | - | - | not tested (0 paired"
        in (table)
    )


def test_a_registered_setting_without_runs_keeps_its_tests_in_the_families():
    """hypotheses.settings: a registered setting that has no run yet (the protocol's S2 while
    it is suspended) counts its tests with p = 1, so S1's Holm correction is over all ten."""
    values = {
        "setting=orbit": {"rope": {0: 1.0, 1: 1.1, 2: 1.2}, "prope": {0: 0.8, 1: 0.85, 2: 0.9}}
    }
    plan = parse_hypotheses({**PLAN, "settings": ["setting=orbit", "setting=lookat"]})
    outcomes = evaluate_hypotheses(values, plan)
    assert [(o.setting, o.hypothesis.id) for o in outcomes] == [
        ("setting=orbit", "H1a"), ("setting=orbit", "H2"),
        ("setting=lookat", "H1a"), ("setting=lookat", "H2"),
    ]  # fmt: skip
    h1a = outcomes[0]
    assert h1a.p_holm == pytest.approx(min(1.0, 4 * h1a.difference.p))
    assert all(o.verdict == "not tested" for o in outcomes[1:])
    with pytest.raises(StudyError, match="settings must be a list"):
        parse_hypotheses({**PLAN, "settings": "setting=orbit"})


def test_hypotheses_with_non_finite_values_are_not_tested():
    values = {"all": {"rope": {0: 1.0, 1: math.nan}, "prope": {0: 0.8, 1: 0.9}}}
    plan = parse_hypotheses({"tests": [{"id": "H1a", "encoding": "prope", "reference": "rope"}]})
    (outcome,) = evaluate_hypotheses(values, plan)
    assert outcome.verdict == "not tested" and outcome.untested == "non-finite values at seeds [1]"


@pytest.mark.parametrize(
    "data, message",
    [
        ({**PLAN, "margin": 0.02}, r"^hypotheses: unknown keys \['margin'\]; hypotheses has"),
        ({"tests": [{"id": "H1", "encoding": "a", "reference": "b", "ref": 1}]},
         r"test 'H1': unknown keys \['ref'\]"),
        ({"tests": [{"id": "H1", "encoding": "a"}]}, r"test 'H1': needs \['reference'\]"),
        ({"tests": []}, "'tests' must be a non-empty list"),
        ({"equivalence_margin": 0.02}, "'tests' must be a non-empty list"),
        ({"tests": [{"id": "H", "encoding": "a", "reference": "b"}] * 2}, r"repeated.*\['H'\]"),
        ({"tests": [{"id": "H", "encoding": "a", "reference": "a"}]}, "with itself"),
        ({"tests": [{"id": "H", "encoding": "a", "reference": "b", "equivalence": True}]},
         r"equivalence tests \['H'\] need an equivalence_margin"),
        ({**PLAN, "equivalence_margin": -0.02}, "equivalence_margin must be a fraction > 0"),
        ({**PLAN, "alpha": 5}, r"alpha must be in \(0, 1\)"),
        ({"tests": [{"id": "H", "encoding": "a", "reference": "b", "equivalence": "yes"}]},
         "equivalence must be true or false"),
        ([1, 2], "hypotheses: a mapping"),
    ],
)  # fmt: skip
def test_bad_hypotheses_are_refused_by_name(data, message):
    with pytest.raises(StudyError, match=message) as error:
        parse_hypotheses(data)
    assert "\n" not in str(error.value)


def test_a_preset_declares_its_hypotheses(tmp_path, capsys):
    preset = tmp_path / "protocol.yaml"
    preset.write_text(
        "experiment: study_small\n"
        "pes: [rope, prope, dppe_dual]\n"
        "seeds: [0, 1]\n"
        "hypotheses:\n"
        "  equivalence_margin: 0.02   # fraction of the reference's mean\n"
        "  tests:\n"
        "    - {id: H1a, encoding: prope, reference: rope}\n"
        "    - {id: H2, encoding: dppe_dual, reference: prope, equivalence: true}\n"
    )
    study = Study.load(preset)
    assert study.hypothesis_plan == Hypotheses(
        (Hypothesis("H1a", "prope", "rope"), Hypothesis("H2", "dppe_dual", "prope", True)),
        equivalence_margin=0.02,
    )
    assert Study.load("small_cpu").hypothesis_plan is None
    # An unknown key fails the preset in one line of mvdepth-study, naming it.
    from mvdepth.eval import study_cli

    preset.write_text(preset.read_text().replace("equivalence_margin", "margin"))
    with pytest.raises(StudyError, match=r"unknown keys \['margin'\]"):
        Study.load(preset)
    with pytest.raises(SystemExit) as exit_info:
        study_cli.main([str(preset)])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1
    assert err.startswith("mvdepth-study: hypotheses: unknown keys ['margin']")


def fake_result(pe, seed, final, levels=None, test=None):
    result = RunResult(f"{pe}-seed{seed}", pe, seed, levels or {}, [f"pe={pe}"], "toy", "l1",
                       {100: 9.0, 200: final}, {})  # fmt: skip
    if test is not None:
        result.test = test  # what a study with test_set: true records
    return result


def test_endpoint_values_use_the_test_set_only_when_every_run_has_it():
    runs = [fake_result("rope", 0, 1.0), fake_result("rope", 1, 1.2, {"trajectory": "pan"})]
    values, source = endpoint_values(runs)
    assert values == {"all": {"rope": {0: 1.0}}, "trajectory=pan": {"rope": {1: 1.2}}}
    assert source == "final validation l1 (no test values)"
    runs[0].test = {"l1": 0.5}
    assert endpoint_values(runs)[1] == "final validation l1 (test values for 1 of 2 runs only)"
    runs[1].test = {"l1": 0.7}
    assert endpoint_values(runs) == (
        {"all": {"rope": {0: 0.5}}, "trajectory=pan": {"rope": {1: 0.7}}},
        "final test l1",
    )


def test_comparison_cells_carry_the_confidence_interval():
    runs = [fake_result("rope", s, v) for s, v in enumerate([1.0, 1.1, 1.3])]
    runs += [fake_result("prope", s, v) for s, v in enumerate([0.8, 0.95, 1.0, 2.0])]
    table = comparison_table(runs)
    d = paired_difference([0.8, 0.95, 1.0], [1.0, 1.1, 1.3])
    cell = f"{d.mean:+.4f} [{d.ci[0]:+.4f}, {d.ci[1]:+.4f}] (t = {d.t:+.1f}, 3 seeds)"
    assert f"| {cell} |" in table  # prope has 4 seeds, 3 of them paired
    assert "[its 95 % confidence interval] (paired t)" in table


def test_a_study_writes_its_hypotheses_table(tmp_path):
    """run_study (``--no-train`` over a record) appends the hypotheses table to table.md,
    labelled with the set its values come from."""
    import json

    from mvdepth.eval.study import run_study

    preset = tmp_path / "protocol.yaml"
    preset.write_text(
        "experiment: study_small\npes: [rope, prope, dppe_dual]\nseeds: [0, 1, 2]\n"
        "hypotheses:\n  equivalence_margin: 0.02\n  tests:\n"
        "    - {id: H1a, encoding: prope, reference: rope}\n"
        "    - {id: H2, encoding: dppe_dual, reference: prope, equivalence: true}\n"
    )
    study = Study.load(preset)
    out = tmp_path / "study"
    runs = study.runs(out)
    steps = runs[0].config["train"]["steps"]
    finals = {"rope": [1.0, 1.1, 1.2], "prope": [0.8, 0.85, 0.95], "dppe_dual": [0.81, 0.85, 0.96]}
    rows = [
        RunResult(
            r.run_dir.relative_to(out).as_posix(), r.pe, r.seed, r.levels, r.settings, "toy",
            "l1", {steps: finals[r.pe][r.seed]},
            {"synthetic": {"l1": ([0, steps], [2.0, finals[r.pe][r.seed]])}},
        ).to_json()
        for r in runs
    ]  # fmt: skip
    record = tmp_path / "results.jsonl"
    record.write_text("".join(json.dumps(row) + "\n" for row in rows))
    run_study(study, out, results=record, train=False, progress=False)
    table = (out / "table.md").read_text()
    print(table)
    hypotheses = table.split("### Pre-registered hypotheses: final validation l1 (no test values)")
    assert len(hypotheses) == 2
    h1a = paired_difference(finals["prope"], finals["rope"])
    h2 = paired_difference(finals["dppe_dual"], finals["prope"])
    h2_tost = tost(finals["dppe_dual"], finals["prope"], 0.02 * np.mean(finals["prope"]))
    adjusted = holm([h1a.p, h2.p])
    assert (
        f"| H1a | prope - rope | 3 | {h1a.mean:+.4f} | [{h1a.ci[0]:+.4f}, {h1a.ci[1]:+.4f}] | "
        f"{h1a.t:+.2f} | {h1a.p:.3f} | {adjusted[0]:.3f} | - | - | - | better |" in hypotheses[1]
    )
    assert (
        f"| H2 | dppe_dual - prope | 3 | {h2.mean:+.4f} |" in hypotheses[1]
        and f"| {h2_tost.p:.3f} | {h2_tost.p:.3f} | equivalent |" in hypotheses[1]
    )
    assert "the 2 difference tests and, separately, the 1 equivalence test (TOST" in table
    # The comparison table above it carries the same interval in its cells.
    assert (
        f"{h1a.mean:+.4f} [{h1a.ci[0]:+.4f}, {h1a.ci[1]:+.4f}] (t = {h1a.t:+.1f})"
        in (hypotheses[0])
    )


def test_pe_overrides_give_each_encoding_its_own_setting(tmp_path):
    """The protocol's reporting grids: every encoding at its own tuned learning rate, per
    factor level; they come last, so they win over the study's and the factor's overrides."""
    preset = tmp_path / "report.yaml"
    preset.write_text(
        "experiment: study_small\npes: [rope, prope]\nseeds: [0]\n"
        "overrides: [train.lr=1e-2]\n"
        "factors:\n  setting:\n    orbit: [data.train.0.options.trajectory=orbit]\n"
        "    lookat: [data.train.0.options.trajectory=lookat]\n"
        "pe_overrides:\n"
        "  rope: [train.lr=3e-3]\n"
        "  prope: {setting=orbit: [train.lr=1e-3], setting=lookat: [train.lr=3e-4]}\n"
    )
    study = Study.load(preset)
    assert study.groups == ["setting=orbit", "setting=lookat"]
    lr = {(r.group, r.pe): r.config["train"]["lr"] for r in study.runs(tmp_path / "out")}
    assert lr == {
        ("setting=orbit", "rope"): 3e-3, ("setting=orbit", "prope"): 1e-3,
        ("setting=lookat", "rope"): 3e-3, ("setting=lookat", "prope"): 3e-4,
    }  # fmt: skip
    text = preset.read_text()
    bad = {
        "gta": text.replace("  rope: [train", "  gta: [train"),
        "needs exactly the groups": text.replace(", setting=lookat: [train.lr=3e-4]", ""),
        "a list of overrides": text.replace("rope: [train.lr=3e-3]", "rope: train.lr=3e-3"),
        "train.nope": text.replace("rope: [train.lr=3e-3]", "rope: [train.nope=1]"),
    }
    for message, broken in bad.items():
        preset.write_text(broken)
        with pytest.raises(UserError, match=message):
            Study.load(preset)


def test_select_levels_follows_the_protocols_rule():
    """Lowest final validation value; a level within the tie fraction of the best ties, and of
    tied levels the earliest listed (the lowest learning rate) wins; no choice from part of a
    sweep."""
    levels = ["3e-4", "1e-3", "3e-3"]
    finals = {"rope": [3.10, 3.03, 2.90], "prope": [1.7796, 1.7878, 1.90], "gta": [2.0, 1.5]}
    runs = [
        fake_result(pe, 100, value, {"lr": level})
        for pe, values in finals.items()
        for level, value in zip(levels, values, strict=False)
    ]
    chosen = select_levels(runs, "lr", levels, tie=0.005)
    assert chosen[("all", "rope")][0] == "3e-3"  # clearly best
    assert chosen[("all", "prope")][0] == "3e-4"  # best outright
    assert chosen[("all", "gta")] == (None, {"3e-4": 2.0, "1e-3": 1.5})  # one run missing
    # Now 1e-3 (1.7878) is the best and 3e-4 (1.7900) within 0.5 % of it: the tie goes to the
    # earlier 3e-4; without a tie band 1e-3 wins.
    runs[3] = fake_result("prope", 100, 1.7900, {"lr": "3e-4"})
    assert select_levels(runs, "lr", levels, tie=0.005)[("all", "prope")][0] == "3e-4"
    assert select_levels(runs, "lr", levels, tie=0.0)[("all", "prope")][0] == "1e-3"
    table = selection_table(runs, "lr", levels, 0.005)
    assert "| prope | 1.7900 | 1.7878 | 1.9000 | 3e-4 |" in table
    assert "| gta | 2.0000 | 1.5000 | - | (waiting for 1 runs) |" in table
    # Per level of another factor, separately.
    other = [fake_result("rope", 100, v, {"setting": "lookat", "lr": lv})
             for lv, v in zip(levels, [1.0, 2.0, 3.0], strict=True)]  # fmt: skip
    assert select_levels(other, "lr", levels)[("setting=lookat", "rope")][0] == "3e-4"


def test_scores_of_several_sets_are_their_sample_weighted_mean():
    """A run validated on several sets scores the mean weighted by samples at each step, the
    final weights at the last step (as its test row does)."""
    from pathlib import Path

    from mvdepth.eval.study import _scores

    def row(step, dataset, l1, samples):
        return {"step": step, "dataset": dataset, "units": "normalised", "l1": l1,
                "samples": samples}  # fmt: skip

    rows = [row(100, "a", 1.0, 10), row(100, "b", 4.0, 30), row(200, "a", 2.0, 10),
            row(200, "b", 2.0, 30), row(None, "a", 0.5, 10), row(None, "b", 1.5, 30),
            {"step": 100, "dataset": "a", "units": "metric", "l1": 9.0, "samples": 10}]  # fmt: skip
    assert _scores(Path(), "l1", rows) == {100: 3.25, 200: 1.25}
