"""A PE study: a grid of encodings x seeds (x optional factors such as the camera trajectory),
each trained, every checkpoint evaluated, then one comparison table and one curve figure.

A study preset (``mvdepth/configs/study/<name>.yaml``) names the training experiment, the encodings
(preset names or ``{name, qk, vo}`` ablation points), the seeds, optional factors (each level a
list of config overrides) and how to launch one run. Runs live in
``<out>/<factor levels>/<pe>-seed<seed>/``; a run whose ``model.safetensors`` exists is complete
and skipped, an interrupted one resumes from its newest checkpoint (``resume=auto``), and the
evaluation of finished checkpoints is never repeated (:mod:`mvdepth.eval.evaluate`). Each run is
its own process, so one failing run is reported and the others go on.

What the table and the figure need of a finished run (its checkpoints' scores and validation
curves, a few kilobytes) is kept as one row of a results file (``<out>/results.jsonl`` unless
another is named, e.g. one committed beside the study's write-up). A run with a row there counts
as done even when its folder is gone, so a study spans sessions and machines by carrying that
file alone. A row, or a finished run folder, that was trained with another config than the
study would train now (other overrides, or a preset such as ``experiment=study_small`` changed
since) is refused, naming what differs, never reused. Rows recorded before rows kept their
config are checked by their overrides and their number of steps.

The table compares every encoding with the preset's ``references``, paired by seed: ``rope``
and ``prope`` unless the preset names the runs of its grid that are them (an ablation grid calls
PRoPE ``qk_P+2D__vo_P+2D``). A grid that is a two-level factorial (the ablations: each stream
part in or out) declares it as ``design``, and the table adds each part's main effect and each
pair's interaction (:func:`factorial_effects`); a factor named in ``contrasts`` gets its levels
compared with its first, per encoding, paired by seed (:func:`level_contrasts`). A preset's
``hypotheses`` are its pre-registered comparisons (``docs/study-protocol.md``): each a paired
difference of an encoding and a reference with its confidence interval and t test, some also a
test of equivalence (TOST), Holm-corrected per family, with the protocol's verdict
(:func:`evaluate_hypotheses`, :func:`hypotheses_table`; the statistics in
:mod:`mvdepth.eval.stats`). A tuning grid's ``select`` names its tuned factor and tie rule, and
the table adds the level chosen per encoding (:func:`select_levels`); a reporting grid's
``pe_overrides`` gives each encoding (per factor level) its own overrides, e.g. its tuned
learning rate.

Failure behaviour: the results file is read strictly (:func:`read_record`): a line that is not
JSON, or not a row of this tool, raises :class:`StudyRecordError` naming the file and the line,
never an empty table; with ``train=False`` a study that has neither a row there nor a finished
run folder raises it too, naming the file. Every refusal here is a
:class:`~mvdepth.errors.UserError` (``mvdepth-study`` prints it as one line, exit status 2).
"""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import MISSING, asdict, dataclass, field, fields
from functools import cached_property
from pathlib import Path

import numpy as np
import torch
import yaml
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from mvdepth.config import CONFIG_DIR, apply_overrides, compose
from mvdepth.errors import ConfigError, UserError
from mvdepth.eval.evaluate import evaluate_checkpoints
from mvdepth.eval.stats import PairedDifference, Tost, holm, paired_difference, tost, verdict
from mvdepth.pe import ENCODING_OPTIONS, resolve_encoding
from mvdepth.runs import RunDir, config_differences, stored_config
from mvdepth.utils.io import read_jsonl, write_text_atomic
from mvdepth.utils.markdown import markdown_table

STUDY_DIR = CONFIG_DIR / "study"


class StudyError(UserError, ValueError):
    """A study that cannot be run as asked: a bad preset, a row or run folder trained with
    another config than the study asks for now; the message names the preset, row or folder."""


class StudyRecordError(StudyError):
    """A results file that is not a study record (not JSON, not rows of this tool), or one with
    nothing of the study to tabulate; the message names the file and the line."""


class StudyPresetNotFoundError(UserError, FileNotFoundError):
    """No study preset of that name or path."""


@dataclass
class RunSpec:
    """One training run of a study."""

    pe: str
    seed: int
    levels: dict[str, str]
    overrides: list[str]
    run_dir: Path

    @property
    def group(self) -> str:
        return _group(self.levels)

    @property
    def settings(self) -> list[str]:
        """The overrides that define what is trained (all but where it is written)."""
        return [o for o in self.overrides if not o.startswith("run_dir=")]

    @cached_property
    def config(self) -> dict:
        """The training config these overrides compose to now, as plain data, without
        :data:`WHERE_KEYS` (composed once per run)."""
        return _what_is_trained(compose(self.overrides))


WHERE_KEYS = ("run_dir", "resume")
"""Config keys that say where a run is written and how it was started, not what it trains."""


_REFUSED = "remove it to train it again, or write the study elsewhere (--out, --results)"


def _what_is_trained(cfg: DictConfig) -> dict:
    data = OmegaConf.to_container(cfg, resolve=True)
    return {key: value for key, value in data.items() if key not in WHERE_KEYS}


def check_trained_config(stored, run: RunSpec, source: str | Path) -> None:
    """Refuse ``stored`` (the config a run was trained with) if ``run`` would now train another.

    Raises:
        StudyError: (a ``ValueError``) naming ``source`` (the results file and row, or the
            run folder) and each differing key with both values.
    """
    now = OmegaConf.create(run.config)
    differences = config_differences(stored_config(stored, like=now), now, WHERE_KEYS)
    if differences:
        listed = "; ".join(f"{key}: {old!r} -> {new!r}" for key, old, new in differences)
        raise StudyError(
            f"{source} was trained with another config than the study asks for now "
            f"({len(differences)} differing keys: {listed}); {_REFUSED}"
        )


def _group(levels: dict[str, str]) -> str:
    return "/".join(f"{k}={v}" for k, v in levels.items()) or "all"


@dataclass
class RunResult:
    """What a study keeps of one finished run (a row of its results file).

    ``run``: the run folder relative to the study folder; ``settings``: its overrides but the
    run directory; ``scores``: ``{step: metric}`` of its evaluated checkpoints (the final
    weights at the last step); ``curves``: the trainer's validation curves as
    :class:`mvdepth.eval.curves.Run` holds them, ``{dataset: {metric: (steps, values)}}``;
    ``machines``: where it trained (:meth:`mvdepth.runs.RunDir.read_machines`; [] in rows of
    runs from before runs recorded it); ``config``: the config it trained with, without
    :data:`WHERE_KEYS` (None in rows from before rows kept it); ``test``: the final weights
    on the held-out test split, ``{metric: value, "samples": n, "split": "test"}`` (None when
    the study evaluates no test set, :attr:`Study.test_set`)."""

    run: str
    pe: str
    seed: int
    levels: dict[str, str]
    settings: list[str]
    name: str
    metric: str
    scores: dict[int, float]
    curves: dict[str, dict[str, tuple[list[float], list[float]]]]
    machines: list[dict] = field(default_factory=list)
    config: dict | None = None
    test: dict | None = None

    @property
    def group(self) -> str:
        return _group(self.levels)

    def to_json(self) -> dict:
        row = asdict(self)
        row["scores"] = [[step, value] for step, value in sorted(self.scores.items())]
        return row

    @classmethod
    def from_json(cls, row: dict) -> RunResult:
        row = dict(row)
        row["scores"] = {int(step): float(value) for step, value in row["scores"]}
        row["curves"] = {
            dataset: {metric: (list(steps), list(values)) for metric, (steps, values) in m.items()}
            for dataset, m in row["curves"].items()
        }
        return cls(**row)

    def as_curve_run(self):
        """The :class:`mvdepth.eval.curves.Run` the figure draws."""
        from mvdepth.eval.curves import Run

        curves = {
            dataset: {
                metric: (np.asarray(s, float), np.asarray(v, float)) for metric, (s, v) in m.items()
            }
            for dataset, m in self.curves.items()
        }
        return Run(Path(self.run), self.pe, self.seed, self.name, curves)


REFERENCES = ("rope", "prope")
"""The encodings every other one is compared with, paired by seed: VGGT's RoPE (is the camera
worth having?) and PRoPE (is the decoupling worth having?)."""


@dataclass
class Study:
    """A parsed study preset (see the module docstring)."""

    name: str
    experiment: str
    pes: list
    seeds: list[int]
    factors: dict[str, dict[str, list[str]]] = field(default_factory=dict)
    overrides: list[str] = field(default_factory=list)
    launch: list[str] = field(default_factory=lambda: [sys.executable, "-m", "mvdepth.train.cli"])
    metric: str = "l1"
    ema: float = 0.95  # curve smoothing per ``ema_per`` iterations (the paper: 0.95 per 1k)
    ema_per: int = 1000
    threads_per_run: int | None = None
    # :data:`REFERENCES` under this grid's names (an ablation grid's qk_P+2D__vo_P+2D, say).
    references: list[str] = field(default_factory=lambda: list(REFERENCES))
    # A two-level factorial over the grid's encodings, {pe: [its parts]}, for the table of main
    # effects and interactions (:func:`factorial_effects`); {} for none.
    design: dict[str, list[str]] = field(default_factory=dict)
    # Factors whose levels the table compares, each against the factor's first level, per PE
    # and paired by seed (:func:`level_contrasts`); [] for none.
    contrasts: list[str] = field(default_factory=list)
    # Pre-registered comparisons, {equivalence_margin, alpha, tests: [{id, encoding, reference,
    # equivalence}]} (:func:`parse_hypotheses`); {} for none.
    hypotheses: dict = field(default_factory=dict)
    # Evaluate each finished run's final weights once on the held-out test split
    # (:func:`~mvdepth.eval.evaluate.evaluate_checkpoints` with ``split="test"``) and record it
    # in its row (:attr:`RunResult.test`): the protocol's primary endpoint (docs/study-protocol.md).
    test_set: bool = False
    # At most this many test samples per set (None: the test split's own size,
    # :data:`mvdepth.validation.TEST_ITEMS` for synthetic data); for smoke tests only.
    test_items: int | None = None
    # With test_set: also every checkpoint on the test split, recorded as the test row's
    # "curve" ([[step, value], ...]): the protocol's late-training test curves, descriptive only.
    test_curve: bool = False
    # Training overrides of one encoding, after every other override (the protocol's tuned
    # learning rate per encoding): {pe: [overrides]} for every factor level, or
    # {pe: {group: [overrides]}} per combination of factor levels (a group is "setting=orbit",
    # "a=x/b=y": see RunSpec.group), every group of the grid named.
    pe_overrides: dict = field(default_factory=dict)
    # A tuning grid's rule, {factor, tie}: per encoding (and levels of the other factors) the
    # level of ``factor`` with the lowest final validation metric, a tie within the fraction
    # ``tie`` of the best going to the earliest level in the preset's order (select_levels).
    select: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        parse_hypotheses(self.hypotheses)  # a bad one fails here, before any run starts
        self._check_pe_overrides()
        if self.test_curve and not self.test_set:
            raise StudyError("test_curve: true needs test_set: true")
        if self.select:
            _parse_select(self.select, self.factors)
        if self.design:
            check_design(self.design)
        for factor in self.contrasts:
            if len(self.factors.get(factor, {})) < 2:
                raise StudyError(
                    f"contrasts: {factor!r} is not a factor of two or more levels "
                    f"(factors: {sorted(self.factors)})"
                )

    @classmethod
    def load(cls, preset: str | Path, overrides: Sequence[str] = ()) -> Study:
        """``preset``: a name in ``mvdepth/configs/study/`` or a YAML path. ``overrides``: the
        preset's own keys (``seeds=[0]``, ``experiment=demo``, ``pes=[rope,prope]``), ``pe=X`` and
        ``seed=N`` for a grid of that one encoding or seed, and any other ``mvdepth-train``
        override (``model=small``, ``train.steps=100``), which every run gets; the composed
        training config is checked here, so a bad override fails before any run starts."""
        path = Path(preset)
        if not path.suffix:
            path = STUDY_DIR / f"{preset}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in STUDY_DIR.glob("*.yaml"))
            raise StudyPresetNotFoundError(f"study preset {preset!r} not found; known: {known}")
        own, training = [], []
        for override in overrides:
            key, _, value = override.partition("=")
            if key == "pe":
                own.append(f"pes=[{value}]")
            elif key == "seed":
                own.append(f"seeds=[{value}]")
            elif key in {f.name for f in fields(cls)}:
                own.append(override)
            else:
                training.append(override)
        try:
            cfg = OmegaConf.load(path)
            apply_overrides(cfg, own)
            data = OmegaConf.to_container(cfg, resolve=True)
        except (OmegaConfBaseException, yaml.YAMLError) as error:  # a preset or override typo
            where = f"{path} with {own}" if own else str(path)
            raise ConfigError(f"{where}: {' '.join(str(error).split())}") from error
        if not isinstance(data, dict):
            raise StudyError(f"{path}: a study preset is a mapping of keys, got {data!r}")
        data.setdefault("name", path.stem)
        missing = {"experiment", "pes", "seeds"} - set(data)
        if missing:
            raise StudyError(f"{path}: a study needs {sorted(missing)}")
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise StudyError(
                f"{path}: unknown study keys {sorted(unknown)}; a study has "
                f"{sorted(f.name for f in fields(cls))}"
            )
        data["overrides"] = [*data.get("overrides", []), *training]
        study = cls(**data)
        compose([f"experiment={study.experiment}", *study.overrides])  # raises naming a bad one
        extras = {
            tuple(study.extra_overrides(pe, group))
            for pe in study.pe_overrides
            for group in study.groups
        }
        for extra in extras - {()}:
            compose([f"experiment={study.experiment}", *study.overrides, *extra])
        return study

    def level_combinations(self) -> list[tuple[dict[str, str], list[str]]]:
        """Every combination of factor levels, ``({factor: level}, its overrides)``, in the
        preset's order (one empty combination without factors)."""
        names = list(self.factors)
        return [
            (
                {n: level for n, (level, _) in zip(names, combination, strict=True)},
                [o for _, extra in combination for o in extra],
            )
            for combination in itertools.product(*(self.factors[n].items() for n in names))
        ]

    @property
    def groups(self) -> list[str]:
        """The grid's combinations of factor levels (:attr:`RunSpec.group`), ``["all"]``
        without factors."""
        return [_group(levels) for levels, _ in self.level_combinations()]

    def extra_overrides(self, pe: str, group: str) -> list[str]:
        """The :attr:`pe_overrides` of encoding ``pe`` in factor-level group ``group``."""
        extra = self.pe_overrides.get(pe, [])
        return list(extra[group] if isinstance(extra, Mapping) else extra)

    def _check_pe_overrides(self) -> None:
        if not isinstance(self.pe_overrides, Mapping):
            raise StudyError(
                f"pe_overrides: a mapping {{pe: [overrides]}}, got {self.pe_overrides!r}"
            )
        labels = [_pe_overrides(pe)[0] for pe in self.pes]
        unknown = sorted(set(self.pe_overrides) - set(labels))
        if unknown:
            raise StudyError(f"pe_overrides: {unknown} are not encodings of the grid {labels}")
        groups = self.groups

        def check_list(value, where: str) -> None:
            if not isinstance(value, list) or not all(isinstance(o, str) for o in value):
                raise StudyError(f"{where}: a list of overrides, got {value!r}")

        for pe, extra in self.pe_overrides.items():
            if not isinstance(extra, Mapping):
                check_list(extra, f"pe_overrides.{pe}")
                continue
            missing = [g for g in groups if g not in extra]
            unknown = sorted(set(extra) - set(groups))
            if missing or unknown:
                raise StudyError(
                    f"pe_overrides.{pe}: needs exactly the groups {groups}"
                    + (f"; missing {missing}" if missing else "")
                    + (f"; unknown {unknown}" if unknown else "")
                )
            for group, value in extra.items():
                check_list(value, f"pe_overrides.{pe}.{group}")

    @property
    def hypothesis_plan(self) -> Hypotheses | None:
        """The parsed :attr:`hypotheses` (None for none)."""
        return parse_hypotheses(self.hypotheses)

    def runs(self, out: Path) -> list[RunSpec]:
        """Every run of the grid: factors outermost, then seeds, then encodings, so that a
        study stopped part-way has every encoding of the first seeds (a paired comparison)."""
        runs = []
        for levels, factor_overrides in self.level_combinations():
            folder = out.joinpath(*(f"{n}-{lv}" for n, lv in levels.items()))
            for seed in self.seeds:
                for pe in self.pes:
                    label, pe_overrides = _pe_overrides(pe)
                    run_dir = folder / f"{label}-seed{seed}"
                    overrides = [
                        f"experiment={self.experiment}", *pe_overrides, f"seed={seed}",
                        f"run_dir={run_dir}", "resume=auto", *self.overrides, *factor_overrides,
                        *self.extra_overrides(label, _group(levels)),
                    ]  # fmt: skip
                    runs.append(RunSpec(label, seed, levels, overrides, run_dir))
        return runs


def _pe_overrides(pe) -> tuple[str, list[str]]:
    """``(label, overrides)`` of a preset name or an ``{name, qk, vo, [options]}`` point of the
    ablation grid (options as in :mod:`mvdepth.pe.spec`, e.g. ``cameras: ray``)."""
    if isinstance(pe, str):
        return pe, [f"pe={pe}"]
    if not isinstance(pe, dict) or not {"name", "qk", "vo"} <= set(pe):
        raise StudyError(f"a study PE is a preset name or {{name, qk, vo}}, got {pe!r}")
    unknown = set(pe) - {"name", "qk", "vo", *ENCODING_OPTIONS}
    if unknown:
        raise StudyError(f"study PE {pe['name']!r}: unknown keys {sorted(unknown)}")
    try:
        resolve_encoding(pe)  # a bad stream or option fails here, before any run starts
    except UserError:
        raise
    except ValueError as error:  # the PE spec's own message names the stream or option
        raise StudyError(f"study PE {pe['name']!r}: {error}") from error
    name = str(pe["name"])
    fields = ["qk", "vo", *(key for key in ENCODING_OPTIONS if key in pe)]
    return name, ["pe=ablation", f"pe.name={name}", *(f"pe.{key}={pe[key]}" for key in fields)]


def is_complete(run: RunSpec) -> bool:
    return RunDir(run.run_dir).complete


def train_run(study: Study, run: RunSpec) -> tuple[RunSpec, int]:
    """Launch one run (its output to :attr:`mvdepth.runs.RunDir.log`, ``<run_dir>/train.log``);
    returns its exit code."""
    run.run_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if study.threads_per_run:
        env["OMP_NUM_THREADS"] = str(study.threads_per_run)
    with open(RunDir(run.run_dir).log, "a") as log:
        code = subprocess.call(
            [*study.launch, *run.overrides], stdout=log, stderr=subprocess.STDOUT, env=env
        )
    return run, code


_ROW_KEYS = tuple(f.name for f in fields(RunResult))
_REQUIRED_ROW_KEYS = tuple(
    f.name for f in fields(RunResult) if f.default is MISSING and f.default_factory is MISSING
)


def _record_rows(path: Path) -> dict[str, dict]:
    """The rows of a study's results file by run folder, each checked to be a
    :class:`RunResult` (``{}`` when the file does not exist).

    Raises:
        StudyRecordError: naming the file and the line for a line that is not JSON, not a JSON
            object, or lacks (or has unknown) keys of a row; the file for one that is not text.
        OSError: a file that cannot be read (a folder, no permission), with its name.
    """
    path = Path(path)
    if not path.exists():
        return {}
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise StudyRecordError(
            f"{path}: not a results file of mvdepth-study (not UTF-8 text: byte {error.start})"
        ) from None
    rows = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"{path}, line {number}"
        try:
            row = json.loads(line)
        except json.JSONDecodeError as error:
            raise StudyRecordError(
                f"{where}: not JSON ({error.msg} at column {error.colno}); a results file of "
                "mvdepth-study holds one JSON object per run"
            ) from None
        _check_row(row, where)
        rows[row["run"]] = row
    return rows


def _check_row(row, where: str) -> None:
    """Raise :class:`StudyRecordError` at ``where`` unless ``row`` reads as a
    :class:`RunResult`."""
    if not isinstance(row, dict):
        raise StudyRecordError(
            f"{where}: not a row of mvdepth-study (a JSON object with keys "
            f"{list(_REQUIRED_ROW_KEYS)}), got a JSON {type(row).__name__}"
        )
    missing = [key for key in _REQUIRED_ROW_KEYS if key not in row]
    unknown = sorted(set(row) - set(_ROW_KEYS))
    if missing or unknown:
        found = f"no {missing}" if missing else ""
        found += ("; " if found else "") + (f"unknown keys {unknown}" if unknown else "")
        raise StudyRecordError(f"{where}: not a row of mvdepth-study ({found})")
    try:
        if not isinstance(row["run"], str) or not isinstance(row["settings"], list):
            raise TypeError("run must be a string, settings a list")
        RunResult.from_json(row)
    except (TypeError, ValueError, AttributeError, KeyError) as error:
        raise StudyRecordError(
            f"{where}: not a row of mvdepth-study ({type(error).__name__}: {error})"
        ) from None


def read_record(path: Path) -> dict[str, RunResult]:
    """Every row of a study's results file, by run folder (:func:`_record_rows` checks them)."""
    return {run: RunResult.from_json(row) for run, row in _record_rows(path).items()}


def read_results(path: Path, runs: list[RunSpec], out: Path) -> dict[str, RunResult]:
    """The rows of ``path`` that belong to ``runs`` (by folder), checked: a row recorded with
    other settings than the run would now have raises :class:`StudyError`, naming the row and
    what differs; a file that is not a study record raises :class:`StudyRecordError`
    (:func:`read_record`)."""
    expected = {_key(run, out): run for run in runs}
    results = {}
    for result in read_record(path).values():
        run = expected.get(result.run)
        if run is None:
            continue  # another preset's row, or a run no longer in the grid: kept, not used
        if result.settings != run.settings:
            changed = sorted(set(result.settings) ^ set(run.settings))
            raise StudyError(
                f"{path}: the row of {result.run} was trained with other settings than the "
                f"study asks for now ({', '.join(changed)}); {_REFUSED}"
            )
        source = f"{path}: the row of {result.run}"
        if result.config is not None:
            check_trained_config(result.config, run, source)
        elif result.scores and max(result.scores) != (steps := run.config["train"]["steps"]):
            # A row from before rows kept their config: its length at least is on record.
            raise StudyError(
                f"{source} was trained for {max(result.scores)} steps, the study asks for "
                f"{steps} now; {_REFUSED}"
            )
        results[result.run] = result
    return results


def _key(run: RunSpec, out: Path) -> str:
    return run.run_dir.relative_to(out).as_posix()


def collect_result(
    run: RunSpec, out: Path, metric: str, rows: list[dict] | None = None
) -> RunResult:
    """The :class:`RunResult` of a finished, evaluated run folder (its scores from ``rows``,
    the rows :func:`~mvdepth.eval.evaluate.evaluate_checkpoints` returned, else from its
    ``eval/results.jsonl``)."""
    from mvdepth.eval.curves import load_runs

    (loaded,) = load_runs([run.run_dir])
    curves = {
        dataset: {name: (steps.tolist(), values.tolist()) for name, (steps, values) in m.items()}
        for dataset, m in loaded.curves.items()
    }
    return RunResult(
        _key(run, out), run.pe, run.seed, run.levels, run.settings, loaded.name, metric,
        _scores(run.run_dir, metric, rows), curves, RunDir(run.run_dir).read_machines(),
        _what_is_trained(OmegaConf.load(RunDir(run.run_dir).config)),
    )  # fmt: skip


SCENE_ALIGNED = "{metric}_scene"
"""The key of a test row's secondary endpoint: ``metric`` after per-sample median scaling
(alignment ``scene``: one scale for all views of a sample), which reads shape apart from
scale."""


def test_result(weights: Path, metric: str, items: int | None = None) -> dict:
    """``weights`` (a run's ``model.safetensors``) on the held-out test split, evaluated once
    (a re-run reads the cached rows of ``<run>/eval-test``): ``{metric: value of the
    normalised-scale row, "<metric>_scene": the same after per-sample median scaling,
    "samples": n, "split": "test"}``, each the mean over the run's test sets weighted by their
    samples when it has several; ``items`` caps the samples per set."""
    from mvdepth.eval.evaluate import eval_dir

    result: dict = {}
    for alignment, key in (("none", metric), ("scene", SCENE_ALIGNED.format(metric=metric))):
        rows = evaluate_checkpoints(
            [weights], eval_dir(weights, "test"), items=items, units=("normalised",),
            split="test", alignment=alignment,
        )  # fmt: skip
        means = _means_by_step(rows, metric)  # one file: one step
        if not means:
            raise StudyError(f"{weights}: the test-set evaluation ({alignment}) returned no row")
        (result[key], samples), *_ = means.values()
    return {**result, "samples": samples, "split": "test"}


def held_out_curve(
    files: Sequence[Path], metric: str, items: int | None = None
) -> list[list[float]]:
    """A run's checkpoints (``files``, the final weights last) on the test split:
    ``[[step, metric], ...]`` at the normalised scale, the final weights at the last step
    (cached in ``<run>/eval-test`` like :func:`test_result`)."""
    from mvdepth.eval.evaluate import eval_dir

    rows = evaluate_checkpoints(
        list(files), eval_dir(files[-1], "test"), items=items, units=("normalised",),
        split="test",
    )  # fmt: skip
    return [[step, value] for step, value in sorted(_scores(Path(), metric, rows).items())]


def held_out_table(runs: Sequence[RunResult], metric: str = "l1") -> str:
    """Markdown: the final checkpoints on the test set, per factor-level group and PE: seeds,
    the primary endpoint (``metric``) and the secondary (:data:`SCENE_ALIGNED`), mean +- std
    over seeds; empty when no run has a test row."""
    aligned = SCENE_ALIGNED.format(metric=metric)
    cells: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        if r.test and metric in r.test:
            cells.setdefault((r.group, r.pe), []).append(r.test)
    if not cells:
        return ""
    with_group = any(group != "all" for group, _ in cells)
    rows = []
    for (group, pe), tests in cells.items():
        primary = np.array([t[metric] for t in tests])
        secondary = np.array([t[aligned] for t in tests if aligned in t])
        rows.append([
            *([group] if with_group else []), pe, len(tests), _mean_std(primary),
            _mean_std(secondary) if len(secondary) == len(tests) else "-",
            ", ".join(sorted({str(t["samples"]) for t in tests})),
        ])  # fmt: skip
    headers = [*(["group"] if with_group else []), "PE", "seeds", f"test {metric}",
               f"test {metric}, scene-aligned", "samples"]  # fmt: skip
    return "\n".join([
        "### Test set (final checkpoint, evaluated once)\n", markdown_table(headers, rows), "",
        f"Primary endpoint: test {metric} at the normalised scale. Secondary: after per-sample "
        "median scaling (one scale for all views of a sample), descriptive.", "",
    ])  # fmt: skip


def _scores(run_dir: Path, metric: str, rows: list[dict] | None = None) -> dict[int, float]:
    """``{step: value}`` of the run's evaluated checkpoints (final weights as the last step):
    from ``rows`` (one evaluation's: the files as they are, one settings) where given."""
    if rows is None:
        rows = read_jsonl(RunDir(run_dir).eval / "results.jsonl")
    means = _means_by_step(rows, metric)
    scores = {step: value for step, (value, _) in means.items() if step is not None}
    if None in means and scores:
        scores[max(scores)] = means[None][0]  # the exported weights are the last checkpoint's
    return scores


def _means_by_step(rows: list[dict], metric: str) -> dict[int | None, tuple[float, int]]:
    """``{step: (metric, samples)}`` of an evaluation's normalised-scale rows (step None: the
    final weights), a checkpoint on several sets scoring their mean weighted by samples."""
    sums: dict[int | None, list[float]] = {}
    for r in rows:
        if "dataset" not in r or r["units"] != "normalised":
            continue
        step = None if r["step"] is None else int(r["step"])
        weight = int(r.get("samples") or 1)
        total = sums.setdefault(step, [0.0, 0])
        total[0] += float(r[metric]) * weight
        total[1] += weight
    return {step: (value / count, int(count)) for step, (value, count) in sums.items()}


def run_study(
    study: Study,
    out: Path,
    *,
    jobs: int = 1,
    items: int | None = None,
    results: Path | None = None,
    train: bool = True,
    progress: bool = True,
) -> dict:
    """Train what is neither finished nor recorded (unless ``train`` is false: then only what
    is there is evaluated, e.g. while another process trains), evaluate every finished
    checkpoint, record the runs in ``results`` (default ``<out>/results.jsonl``; finished
    folders missing from it before anything trains, then each run as soon as it finishes, so a
    study stopped halfway keeps every finished run), write the table and figures.

    Raises :class:`StudyRecordError` for a ``results`` file that is not a study record (naming
    the line), and with ``train`` false when there is nothing of the study to tabulate (no row
    in ``results``, no finished run folder), naming the file."""
    from tqdm.auto import tqdm

    out = Path(out)
    results = Path(results) if results else out / "results.jsonl"
    runs = study.runs(out)
    recorded = read_results(results, runs, out)
    if not train and not recorded and not any(is_complete(r) for r in runs):
        raise StudyRecordError(
            f"{results}: no row of study {study.name!r} ({len(runs)} runs under {out}) and no "
            "finished run folder there: nothing to tabulate; train without --no-train, or name "
            "the study's record with --results and its folder with --out"
        )
    for run in runs:  # before anything trains: a stale finished folder is never tabulated
        if is_complete(run):
            check_trained_config(OmegaConf.load(RunDir(run.run_dir).config), run, run.run_dir)
    todo = [r for r in runs if not is_complete(r) and _key(r, out) not in recorded] if train else []

    def record(run: RunSpec) -> None:
        files = RunDir(run.run_dir)
        rows = evaluate_checkpoints(
            files.model_files(), files.eval, items=items, units=("normalised",)
        )
        result = collect_result(run, out, study.metric, rows)
        if study.test_set:
            result.test = test_result(files.model, study.metric, study.test_items)
            if study.test_curve:
                result.test["curve"] = held_out_curve(
                    files.model_files(), study.metric, study.test_items
                )
        recorded[_key(run, out)] = result
        _write_results(results, recorded)

    # Finished folders missing from the record (moved in, or left by a study stopped before it
    # recorded them) are recorded before anything trains, so a study stopped while training
    # keeps them.
    fresh = set()
    unrecorded = [r for r in runs if is_complete(r) and _key(r, out) not in recorded]
    for run in tqdm(unrecorded, desc="recording", disable=not progress or not unrecorded):
        record(run)
        fresh.add(_key(run, out))
    failed = []
    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), desc="runs", disable=not progress)
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for future in as_completed([pool.submit(train_run, study, r) for r in todo]):
            run, code = future.result()
            bar.update(1)
            if code:
                failed.append(run)
                bar.write(f"run {run.run_dir} failed (exit {code}); see its train.log")
            else:
                # Beside the runs still training: as many threads as one of them.
                with torch_threads(study.threads_per_run or 1):
                    record(run)
                fresh.add(_key(run, out))
    bar.close()
    finished = [r for r in runs if is_complete(r) and _key(r, out) not in fresh]
    for run in tqdm(finished, desc="evaluating", disable=not progress):
        record(run)
    done = [recorded[_key(r, out)] for r in runs if _key(r, out) in recorded]
    figures = []
    if done:
        from mvdepth.eval.curves import plot_pe_curves
    for group in dict.fromkeys(r.group for r in done):
        members = [r.as_curve_run() for r in done if r.group == group]
        label = group.replace("/", "_").replace("=", "-")
        stem = out / ("curves" if group == "all" else f"curves-{label}")
        figures += plot_pe_curves(
            members, out=stem, metric=study.metric, ema=study.ema, ema_per=study.ema_per
        )
    out.mkdir(parents=True, exist_ok=True)
    table = comparison_table(done, study.metric, study.references)
    if study.design:
        table += "\n" + factorial_effects(done, study.design, study.metric)
    for factor in study.contrasts:
        table += "\n" + level_contrasts(done, factor, list(study.factors[factor]), study.metric)
    if study.test_set and (tests := held_out_table(done, study.metric)):
        table += "\n" + tests
    if study.select:
        factor, tie = _parse_select(study.select, study.factors)
        table += "\n" + selection_table(
            done, factor, list(study.factors[factor]), tie, study.metric
        )
    if (plan := study.hypothesis_plan) is not None:
        values, source = endpoint_values(done, study.metric)
        table += "\n" + hypotheses_table(values, plan, source=source)
    (out / "table.md").write_text(table)
    return {"runs": len(runs), "failed": [str(r.run_dir) for r in failed], "figures": figures}


@contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """torch's intra-op threads for a block. Evaluating beside training runs that already
    fill the cores with more threads than are free makes OpenMP spin: measured 25x slower
    (2.5 s against 0.10 s per validation sample of ``study_small`` beside two runs)."""
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, count))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _write_results(path: Path, results: dict[str, RunResult]) -> None:
    """Rewrite ``path`` with ``results`` merged into the rows it has (rows of runs outside this
    study are kept), atomically, one row per run folder, in folder order."""
    rows = _record_rows(path)
    rows.update({key: result.to_json() for key, result in results.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, "".join(json.dumps(rows[key]) + "\n" for key in sorted(rows)))


def comparison_table(
    runs: list[RunResult], metric: str = "l1", references: Sequence[str] = REFERENCES
) -> str:
    """Markdown: per factor level, per PE, mean +- std over seeds at the final step and at
    the best step (lowest mean over seeds), and the final difference to each of
    ``references`` (PE names, default :data:`REFERENCES`; paired by seed, with its 95 %
    confidence interval and t: ``-0.0450 [-0.0812, -0.0088] (t = -2.8)``)."""
    lines = []
    for group in dict.fromkeys(r.group for r in runs):
        members = [r for r in runs if r.group == group]
        stats = {}
        for pe in dict.fromkeys(r.pe for r in members):
            curves = {r.seed: r.scores for r in members if r.pe == pe}
            curves = {seed: curve for seed, curve in sorted(curves.items()) if curve}
            if curves:
                steps = sorted(set.intersection(*(set(c) for c in curves.values())))
                values = np.array([[c[s] for s in steps] for c in curves.values()])
                stats[pe] = (steps, values, list(curves))
        # Final values of the references by seed: differences are paired on common seeds.
        paired = {
            name: dict(zip(stats[name][2], stats[name][1][:, -1], strict=True))
            for name in references
            if name in stats
        }
        rows = []
        for pe, (steps, values, seeds) in stats.items():  # values: (seeds, steps)
            best = int(np.argmin(values.mean(axis=0)))
            finals = dict(zip(seeds, values[:, -1], strict=True))
            versus = [
                "-" if pe == name else _versus(finals, paired.get(name)) for name in references
            ]
            rows.append([
                pe, len(values), _mean_std(values[:, -1]), _mean_std(values[:, best]),
                steps[best], *versus,
            ])  # fmt: skip
        headers = [
            "PE", "seeds", f"final {metric}", f"best {metric}", "best step",
            *(f"final vs {name}" for name in references),
        ]  # fmt: skip
        lines += [f"### {group}\n", markdown_table(headers, rows), ""]
        if any(name in paired for name in references):
            lines += [_VERSUS_LEGEND, ""]
        if note := _trained_on(members):
            lines += [note, ""]
    return "\n".join(lines)


def check_design(design: dict[str, list[str]]) -> None:
    """Raise unless ``design`` ({pe: [its parts]}) is a full two-level factorial: each subset
    of its parts is the parts of exactly one encoding (else main effects are confounded)."""
    parts = list(dict.fromkeys(p for ps in design.values() for p in ps))
    subsets = Counter(frozenset(ps) for ps in design.values())
    repeated = [sorted(s) for s, n in subsets.items() if n > 1]
    if repeated or len(subsets) != 2 ** len(parts):
        raise StudyError(
            f"design: not a full factorial in {parts}: {len(design)} encodings for "
            f"{2 ** len(parts)} subsets" + (f", repeated {repeated}" if repeated else "")
        )


def factorial_effects(
    runs: list[RunResult], design: dict[str, list[str]], metric: str = "l1"
) -> str:
    """Markdown: per factor level, the main effect of each part of a two-level factorial
    ``design`` ({pe: [its parts]}, see :func:`check_design`) and of each pair's interaction on
    the final ``metric``, per seed and over seeds (mean and paired t).

    The usual +-1 contrasts: a part's main effect is the mean over the encodings with it minus
    the mean over those without; the interaction of A and B the mean over the encodings with
    both or neither minus the mean over those with one, so an additive grid has interactions 0
    and a positive one means A and B together are worse (for a lower-is-better ``metric``)
    than their separate effects add up to. Only seeds on which every encoding of the design
    has finished count."""
    parts = list(dict.fromkeys(p for ps in design.values() for p in ps))
    contrasts = [(p, {pe: 1 if p in ps else -1 for pe, ps in design.items()}) for p in parts]
    contrasts += [
        (f"{a} x {b}", {pe: signs_a[pe] * signs_b[pe] for pe in design})
        for (a, signs_a), (b, signs_b) in itertools.combinations(contrasts, 2)
    ]
    lines = []
    for group in dict.fromkeys(r.group for r in runs):
        finals = {
            (r.pe, r.seed): r.scores[max(r.scores)]
            for r in runs
            if r.group == group and r.pe in design and r.scores
        }
        seeds = sorted({s for _, s in finals if all((pe, s) in finals for pe in design)})
        if not seeds:
            continue
        rows = []
        for name, signs in contrasts:
            effects = np.array([
                np.mean([finals[pe, s] for pe in design if signs[pe] > 0])
                - np.mean([finals[pe, s] for pe in design if signs[pe] < 0])
                for s in seeds
            ])  # fmt: skip
            rows.append([name, *(f"{e:+.4f}" for e in effects), _mean_t(effects)])
        headers = ["effect on final " + metric, *(f"seed {s}" for s in seeds), "mean (paired t)"]
        lines += [
            f"### {group}: factorial effects ({len(design)} encodings, parts {', '.join(parts)})\n",
            markdown_table(headers, rows),
            "",
        ]
    return "\n".join(lines)


def level_contrasts(
    runs: list[RunResult], factor: str, levels: Sequence[str], metric: str = "l1"
) -> str:
    """Markdown: each level of ``factor`` after the first against the first (``levels`` in the
    preset's order), per PE and per combination of the other factors' levels: the final
    ``metric`` of both (mean +- std over the seeds both have) and the difference, paired by
    seed, with its t. Runs of one seed share their data stream, so the pairing removes the
    seed-to-seed spread as in the comparison with the references."""
    base, *others = levels
    finals: dict[tuple, dict[int, float]] = {}
    for r in runs:
        if r.scores and factor in r.levels:
            rest = tuple((k, v) for k, v in r.levels.items() if k != factor)
            finals.setdefault((rest, r.pe, r.levels[factor]), {})[r.seed] = r.scores[max(r.scores)]
    lines = []
    for level in others:
        for rest in dict.fromkeys(rest for rest, _, _ in finals):
            rows = []
            for pe in dict.fromkeys(pe for r, pe, _ in finals if r == rest):
                a, b = finals.get((rest, pe, base), {}), finals.get((rest, pe, level), {})
                seeds = sorted(set(a) & set(b))
                if not seeds:
                    continue
                first, second = np.array([a[s] for s in seeds]), np.array([b[s] for s in seeds])
                rows.append([pe, len(seeds), _mean_std(first), _mean_std(second),
                             _mean_t(second - first)])  # fmt: skip
            if rows:
                where = "".join(f", {k}={v}" for k, v in rest)
                headers = [
                    "PE", "seeds", f"final {metric}: {base}", f"final {metric}: {level}",
                    f"{level} - {base} (paired t)",
                ]  # fmt: skip
                lines += [
                    f"### {factor}: {level} vs {base}{where}\n",
                    markdown_table(headers, rows),
                    "",
                ]
    return "\n".join(lines)


def _parse_select(select, factors: Mapping) -> tuple[str, float]:
    """``(factor, tie)`` of a preset's ``select``, checked."""
    if not isinstance(select, Mapping) or set(select) - {"factor", "tie"} or "factor" not in select:
        raise StudyError(f"select: a mapping {{factor, tie}}, got {select!r}")
    factor, tie = select["factor"], select.get("tie", 0.0)
    if len(factors.get(factor, {})) < 2:
        raise StudyError(
            f"select: {factor!r} is not a factor of two or more levels (factors: {sorted(factors)})"
        )
    if isinstance(tie, bool) or not isinstance(tie, (int, float)) or not 0 <= tie < 1:
        raise StudyError(f"select: tie must be a fraction in [0, 1), got {tie!r}")
    return str(factor), float(tie)


def select_levels(
    runs: Sequence[RunResult], factor: str, levels: Sequence[str], tie: float = 0.0
) -> dict[tuple[str, str], tuple[str | None, dict[str, float]]]:
    """A tuning grid's choice of ``factor``'s level per encoding.

    Args:
        runs: Finished runs with scores (their final validation metric is read; several seeds
            of a level are averaged).
        factor: The tuned factor (e.g. ``lr``).
        levels: Its levels in the preset's order (the protocol lists learning rates ascending,
            so "earliest" is "lowest").
        tie: A level within ``tie`` (a fraction) of the best value counts as tied with it; of
            tied levels the earliest is chosen.

    Returns:
        ``{(group of the other factors, pe): (chosen level, {level: final value})}``; the chosen
        level is None until every level of that encoding has a finished run (no choice is made
        from part of the sweep).
    """
    finals: dict[tuple[str, str], dict[str, list[float]]] = {}
    for r in runs:
        if r.scores and factor in r.levels:
            rest = _group({k: v for k, v in r.levels.items() if k != factor})
            by_level = finals.setdefault((rest, r.pe), {})
            by_level.setdefault(r.levels[factor], []).append(r.scores[max(r.scores)])
    chosen = {}
    for key, by_level in finals.items():
        means = {lv: float(np.mean(by_level[lv])) for lv in levels if lv in by_level}
        level = None
        if len(means) == len(levels):
            best = min(means.values())
            level = next(lv for lv in levels if means[lv] <= best + tie * abs(best))
        chosen[key] = (level, means)
    return chosen


def selection_table(
    runs: Sequence[RunResult], factor: str, levels: Sequence[str], tie: float, metric: str = "l1"
) -> str:
    """Markdown: :func:`select_levels` as a table, per encoding the final validation ``metric``
    at each level and the chosen level."""
    chosen = select_levels(runs, factor, levels, tie)
    with_rest = any(rest != "all" for rest, _ in chosen)
    rows = []
    for (rest, pe), (level, means) in chosen.items():
        cells = [f"{means[lv]:.4f}" if lv in means else "-" for lv in levels]
        where = [rest] if with_rest else []
        rows.append([*where, pe, *cells, level or f"(waiting for {len(levels) - len(means)} runs)"])
    headers = [*(["group"] if with_rest else []), "PE", *(f"{factor}={lv}" for lv in levels),
               f"chosen {factor}"]  # fmt: skip
    return "\n".join([
        f"### Selected {factor} (final validation {metric})\n",
        markdown_table(headers, rows),
        "",
        f"Per encoding: the level with the lowest final validation {metric}; a level within "
        f"{100 * tie:g} % of the best ties with it, and of tied levels the earliest listed "
        f"({', '.join(levels)}) is chosen.",
        "",
    ])  # fmt: skip


def _mean_std(values: np.ndarray) -> str:
    """``1.2345 ± 0.0678``: mean and sample std over seeds (0 for one seed)."""
    std = values.std(ddof=1) if len(values) > 1 else 0.0
    return f"{values.mean():.4f} ± {std:.4f}"


def _trained_on(runs: list[RunResult]) -> str:
    """``Trained on: <processor> (8 runs), not recorded (4 runs)``, or "" where no run says.

    The same run on two processors diverges after a few hundred steps (their floating-point
    results differ in the last digits), so a table says when its runs come from several."""
    counts = Counter(
        " + ".join(dict.fromkeys(m.get("gpu") or m.get("cpu", "?") for m in r.machines))
        or "not recorded"
        for r in runs
    )
    if set(counts) == {"not recorded"}:
        return ""
    return "Trained on: " + ", ".join(
        f"{name} ({count} run{'s' if count > 1 else ''})" for name, count in counts.items()
    )


_VERSUS_LEGEND = (
    "final vs: the mean over seeds of PE - reference paired by seed, [its 95 % confidence "
    "interval] (paired t)."
)


def _versus(values: dict[int, float], reference: dict[int, float] | None) -> str:
    """Mean difference to a reference on the seeds both have, its 95 % t confidence interval
    and the paired t statistic, ``-0.0450 [-0.0812, -0.0088] (t = -2.8)`` (runs of one seed
    share their data stream, so pairing removes the seed-to-seed spread; with 3 seeds |t| >
    4.3 is p < 0.05). The number of pairs follows the t, ``(t = -2.8, 2 seeds)``, when it is
    fewer than the PE's seeds; one pair (or a non-finite value) gives the mean alone."""
    common = sorted(set(values) & set(reference or {}))
    if not common:
        return "-"
    a = np.array([values[seed] for seed in common])
    b = np.array([reference[seed] for seed in common])
    note = f", {len(common)} seeds" if len(common) < len(values) else ""
    if len(common) < 2 or not np.isfinite(a - b).all():
        return f"{(a - b).mean():+.4f}" + (f" ({note[2:]})" if note else "")
    d = paired_difference(a, b)
    low, high = d.ci
    return f"{d.mean:+.4f} [{low:+.4f}, {high:+.4f}] (t = {d.t:+.1f}{note})"


def _mean_t(diff: np.ndarray) -> str:
    """``+0.1234 (t = -5.6)``: the mean of paired differences and its one-sample t (the mean
    alone for one pair)."""
    if len(diff) < 2:
        return f"{diff.mean():+.4f}"
    spread = diff.std(ddof=1) / math.sqrt(len(diff))
    t = diff.mean() / spread if spread > 0 else math.copysign(math.inf, diff.mean())
    return f"{diff.mean():+.4f} (t = {t:+.1f})"


# --- pre-registered hypotheses: paired tests, TOST, Holm, verdicts ------------------------------


@dataclass(frozen=True)
class Hypothesis:
    """One pre-registered comparison: ``encoding - reference`` paired by seed (lower is
    better), with a test of equivalence (TOST) too when ``equivalence``."""

    id: str
    encoding: str
    reference: str
    equivalence: bool = False


@dataclass(frozen=True)
class Hypotheses:
    """A preset's ``hypotheses``: its tests, the equivalence margin as a fraction of the
    reference's mean (``0.02``: +-2 %; needed when a test has ``equivalence``), the
    family-wise level of Holm's correction, and the registered ``settings`` (factor-level
    groups such as ``"setting=orbit"``) whose tests belong to the families even when the grid
    has no run of them (then they count with p = 1: the families keep their registered size)."""

    tests: tuple[Hypothesis, ...]
    equivalence_margin: float | None = None
    alpha: float = 0.05
    settings: tuple[str, ...] = ()


_HYPOTHESES_KEYS = ("tests", "equivalence_margin", "alpha", "settings")
_TEST_KEYS = tuple(f.name for f in fields(Hypothesis))


def parse_hypotheses(data) -> Hypotheses | None:
    """The :class:`Hypotheses` of a preset's ``hypotheses`` mapping (None for an empty one).

    Raises:
        StudyError: (one line) for unknown keys (naming them), a test without an ``id``,
            ``encoding`` or ``reference``, a repeated id, a test of an encoding against
            itself, an equivalence test without a margin > 0, or an alpha outside (0, 1).
    """
    if not data:
        return None
    if not isinstance(data, Mapping):
        raise StudyError(f"hypotheses: a mapping of {list(_HYPOTHESES_KEYS)}, got {data!r}")
    unknown = sorted(set(data) - set(_HYPOTHESES_KEYS))
    if unknown:
        raise StudyError(
            f"hypotheses: unknown keys {unknown}; hypotheses has {list(_HYPOTHESES_KEYS)}"
        )
    raw = data.get("tests")
    if not isinstance(raw, list) or not raw:
        raise StudyError(f"hypotheses: 'tests' must be a non-empty list, got {raw!r}")
    tests = []
    for number, test in enumerate(raw):
        where = f"hypotheses: test {number}"
        if not isinstance(test, Mapping):
            raise StudyError(f"{where}: a mapping of {list(_TEST_KEYS)}, got {test!r}")
        where = f"hypotheses: test {test.get('id', number)!r}"
        unknown = sorted(set(test) - set(_TEST_KEYS))
        if unknown:
            raise StudyError(f"{where}: unknown keys {unknown}; a test has {list(_TEST_KEYS)}")
        missing = [key for key in ("id", "encoding", "reference") if key not in test]
        if missing:
            raise StudyError(f"{where}: needs {missing}")
        if not isinstance(test.get("equivalence", False), bool):
            raise StudyError(f"{where}: equivalence must be true or false")
        hypothesis = Hypothesis(
            str(test["id"]), str(test["encoding"]), str(test["reference"]),
            test.get("equivalence", False),
        )  # fmt: skip
        if hypothesis.encoding == hypothesis.reference:
            raise StudyError(f"{where}: compares {hypothesis.encoding!r} with itself")
        tests.append(hypothesis)
    repeated = sorted(i for i, n in Counter(t.id for t in tests).items() if n > 1)
    if repeated:
        raise StudyError(f"hypotheses: repeated test ids {repeated}")
    margin = data.get("equivalence_margin")
    if margin is not None and (
        isinstance(margin, bool) or not isinstance(margin, (int, float)) or not margin > 0
    ):
        raise StudyError(
            f"hypotheses: equivalence_margin must be a fraction > 0 of the reference's mean, "
            f"got {margin!r}"
        )
    if margin is None and any(t.equivalence for t in tests):
        raise StudyError(
            "hypotheses: equivalence tests "
            f"{[t.id for t in tests if t.equivalence]} need an equivalence_margin"
        )
    alpha = data.get("alpha", 0.05)
    if isinstance(alpha, bool) or not isinstance(alpha, (int, float)) or not 0 < alpha < 1:
        raise StudyError(f"hypotheses: alpha must be in (0, 1), got {alpha!r}")
    settings = data.get("settings", [])
    if not isinstance(settings, list) or not all(isinstance(s, str) for s in settings):
        raise StudyError(f"hypotheses: settings must be a list of groups, got {settings!r}")
    return Hypotheses(
        tuple(tests), None if margin is None else float(margin), float(alpha), tuple(settings)
    )


@dataclass(frozen=True)
class HypothesisOutcome:
    """The result of one :class:`Hypothesis` in one setting (factor levels).

    ``seeds``: the seeds both encodings have (the pairs); ``difference``: the paired analysis
    (None when it cannot be made: fewer than 2 pairs, or a non-finite value; ``untested`` says
    why); ``p_holm``: its Holm-adjusted p value over the family of every difference test of the
    preset; ``margin``: the equivalence margin in the metric's units (``equivalence_margin``
    times the absolute mean of the reference over the pairs); ``equivalence`` and
    ``p_tost_holm``: the TOST and its p value adjusted over the family of the preset's
    equivalence tests (None for a test without equivalence)."""

    hypothesis: Hypothesis
    setting: str
    seeds: tuple[int, ...]
    difference: PairedDifference | None
    p_holm: float | None
    margin: float | None
    equivalence: Tost | None
    p_tost_holm: float | None
    verdict: str
    untested: str = ""

    @property
    def n(self) -> int:
        """The number of pairs (seeds both encodings have)."""
        return len(self.seeds)


def evaluate_hypotheses(
    values: Mapping[str, Mapping[str, Mapping[int, float]]], plan: Hypotheses
) -> list[HypothesisOutcome]:
    """Every hypothesis of ``plan`` in every setting of ``values``, Holm-corrected.

    Args:
        values: ``{setting: {encoding: {seed: value}}}``, the endpoint of each run (a grid
            without factors has the one setting ``"all"``; see :func:`endpoint_values`).
        plan: The preset's hypotheses.

    Returns:
        One :class:`HypothesisOutcome` per setting and hypothesis (settings outer, in the order
        of ``values``, tests inner, in the order of ``plan``), each paired on the seeds that
        both its encodings have. The two Holm families are every difference test, and every
        equivalence test, of all settings; a test that cannot be made (fewer than 2 pairs)
        counts in its family with p = 1, so the family keeps its pre-registered size; so do the
        tests of a registered setting (:attr:`Hypotheses.settings`) that ``values`` lacks.
    """
    values = {**values, **{s: {} for s in plan.settings if s not in values}}
    rows = []
    for setting, by_pe in values.items():
        for h in plan.tests:
            a, b = by_pe.get(h.encoding, {}), by_pe.get(h.reference, {})
            seeds = tuple(sorted(set(a) & set(b)))
            x = np.array([a[s] for s in seeds], dtype=float)
            y = np.array([b[s] for s in seeds], dtype=float)
            untested = ""
            if len(seeds) < 2:
                untested = f"{len(seeds)} paired seeds"
            elif not (np.isfinite(x).all() and np.isfinite(y).all()):
                bad = [s for s, u, v in zip(seeds, x, y, strict=True) if not np.isfinite(u - v)]
                untested = f"non-finite values at seeds {bad}"
            difference = equivalence = margin = None
            if not untested:
                difference = paired_difference(x, y)
                if h.equivalence:
                    margin = plan.equivalence_margin * abs(float(y.mean()))
                    if margin > 0:
                        equivalence = tost(x, y, margin)
                    else:
                        untested = "the reference's mean is 0: no margin"
            rows.append((h, setting, seeds, difference, margin, equivalence, untested))
    p_diff = holm([1.0 if d is None else d.p for _, _, _, d, _, _, _ in rows])
    equivalence_rows = [i for i, row in enumerate(rows) if row[0].equivalence]
    p_tost = holm([1.0 if rows[i][5] is None else rows[i][5].p for i in equivalence_rows])
    p_tost_by_row = dict(zip(equivalence_rows, p_tost.tolist(), strict=True))
    outcomes = []
    for i, (h, setting, seeds, difference, margin, equivalence, untested) in enumerate(rows):
        p_holm = None if difference is None else float(p_diff[i])
        p_tost_holm = None if equivalence is None else p_tost_by_row[i]
        if difference is None:
            result = "not tested"
        else:
            result = verdict(difference.mean, p_holm, p_tost_holm, plan.alpha)
        outcomes.append(HypothesisOutcome(
            h, setting, seeds, difference, p_holm, margin, equivalence, p_tost_holm, result,
            untested,
        ))  # fmt: skip
    return outcomes


def _p(p: float | None) -> str:
    """A p value: 3 decimals, scientific below 0.001, "-" for none."""
    if p is None:
        return "-"
    return f"{p:.3f}" if p >= 0.001 or p == 0 else f"{p:.1e}"


def hypotheses_table(
    values: Mapping[str, Mapping[str, Mapping[int, float]]],
    plan: Hypotheses,
    *,
    source: str = "final l1",
) -> str:
    """Markdown: the "Pre-registered hypotheses" table of :func:`evaluate_hypotheses`.

    Per setting (a column when ``values`` has more than the one setting ``"all"``) and
    hypothesis: n (paired seeds), the mean difference, its 95 % confidence interval, t, the
    two-sided p and its Holm-adjusted value, and for the equivalence tests the margin, the
    TOST p and its Holm-adjusted value; then the verdict (:func:`mvdepth.eval.stats.verdict`).
    ``source`` names the values (``"final test l1"``) in the heading.
    """
    outcomes = evaluate_hypotheses(values, plan)
    with_setting = list(values) != ["all"]
    rows = []
    for o in outcomes:
        h, d = o.hypothesis, o.difference
        stats = ["-"] * 5
        if d is not None:
            low, high = d.ci
            stats = [f"{d.mean:+.4f}", f"[{low:+.4f}, {high:+.4f}]", f"{d.t:+.2f}", _p(d.p),
                     _p(o.p_holm)]  # fmt: skip
        if o.equivalence is not None:
            tost_cells = [f"±{o.margin:.4f}", _p(o.equivalence.p), _p(o.p_tost_holm)]
        else:
            tost_cells = ["-", "-", "-"]
        result = f"{o.verdict} ({o.untested})" if o.untested else o.verdict
        rows.append([
            h.id, *([o.setting] if with_setting else []), f"{h.encoding} - {h.reference}",
            o.n, *stats, *tost_cells, result,
        ])  # fmt: skip
    headers = [
        "id", *(["setting"] if with_setting else []), "comparison", "n", "mean diff", "95 % CI",
        "t", "p", "Holm p", "margin", "TOST p", "Holm TOST p", "verdict",
    ]  # fmt: skip
    differences = len(outcomes)
    equivalences = sum(o.hypothesis.equivalence for o in outcomes)
    notes = (
        f"Paired by seed: n is the number of seeds both encodings have; mean diff is encoding - "
        f"reference (lower is better), with its 95 % t interval and the two-sided paired t test. "
        f"Holm's correction at family-wise alpha {plan.alpha:g} over the {differences} "
        f"difference test{'s' if differences > 1 else ''}"
    )
    if equivalences:
        notes += (
            f" and, separately, the {equivalences} equivalence "
            f"test{'s' if equivalences > 1 else ''} (TOST, margin "
            f"±{100 * plan.equivalence_margin:g} % of the reference's mean over the paired "
            "seeds)"
        )
    notes += "; a test without 2 pairs counts in its family with p = 1."
    return "\n".join([
        f"### Pre-registered hypotheses: {source}\n", markdown_table(headers, rows), "", notes, ""
    ])  # fmt: skip


def _test_value(run: RunResult, metric: str) -> float | None:
    """The run's final test ``metric`` (:attr:`RunResult.test`), None when not recorded."""
    value = (run.test or {}).get(metric)
    return None if value is None else float(value)


def endpoint_values(
    runs: Sequence[RunResult], metric: str = "l1"
) -> tuple[dict[str, dict[str, dict[int, float]]], str]:
    """The protocol's endpoint of each run, ``{setting: {pe: {seed: value}}}``, and the name
    of the set it comes from: the final checkpoint's test ``metric`` when every run with
    scores has one recorded (:attr:`RunResult.test`), else the final validation ``metric`` of
    every run (never a mix), labelled so."""
    scored = [r for r in runs if r.scores]
    tests = {id(r): _test_value(r, metric) for r in scored}
    use_test = bool(scored) and all(v is not None for v in tests.values())
    values: dict[str, dict[str, dict[int, float]]] = {}
    for r in scored:
        value = tests[id(r)] if use_test else r.scores[max(r.scores)]
        values.setdefault(r.group, {}).setdefault(r.pe, {})[r.seed] = value
    if use_test:
        return values, f"final test {metric}"
    recorded = sum(v is not None for v in tests.values())
    why = f"test values for {recorded} of {len(scored)} runs only" if recorded else "no test values"
    return values, f"final validation {metric} ({why})"
