"""A PE study: a grid of encodings x seeds (x optional factors such as the camera trajectory),
each trained, every checkpoint evaluated, then one comparison table and one curve figure.

A study preset (``mvdepth/configs/study/<name>.yaml``) names the training experiment, the encodings
(preset names or ``{name, qk, vo}`` ablation points), the seeds, optional factors (each level a
list of config overrides) and how to launch one run. Runs live in
``<out>/<factor levels>/<pe>-seed<seed>/``; a run whose ``model.safetensors`` exists is complete
and skipped, an interrupted one resumes from its newest checkpoint (``resume=auto``), and the
evaluation of finished checkpoints is never repeated (:mod:`mvdepth.eval.evaluate`). Each run is
its own process, so one failing run is reported and the others go on.
"""

from __future__ import annotations

import itertools
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from mvdepth.config import CONFIG_DIR, apply_overrides
from mvdepth.eval.evaluate import evaluate_checkpoints
from mvdepth.pe import ENCODING_OPTIONS, resolve_encoding
from mvdepth.runs import RunDir
from mvdepth.utils.markdown import markdown_table

STUDY_DIR = CONFIG_DIR / "study"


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
        return "/".join(f"{k}={v}" for k, v in self.levels.items()) or "all"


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

    @classmethod
    def load(cls, preset: str | Path, overrides: list[str] = ()) -> Study:
        """``preset``: a name in ``mvdepth/configs/study/`` or a YAML path; ``overrides``: a
        dotlist."""
        path = Path(preset)
        if not path.suffix:
            path = STUDY_DIR / f"{preset}.yaml"
        if not path.is_file():
            known = sorted(p.stem for p in STUDY_DIR.glob("*.yaml"))
            raise FileNotFoundError(f"study preset {preset!r} not found; known: {known}")
        cfg = OmegaConf.load(path)
        apply_overrides(cfg, overrides)
        data = OmegaConf.to_container(cfg, resolve=True)
        data.setdefault("name", path.stem)
        missing = {"experiment", "pes", "seeds"} - set(data)
        if missing:
            raise ValueError(f"{path}: a study needs {sorted(missing)}")
        return cls(**data)

    def runs(self, out: Path) -> list[RunSpec]:
        """Every run of the grid: factors outermost, then seeds, then encodings, so that a
        study stopped part-way has every encoding of the first seeds (a paired comparison)."""
        names = list(self.factors)
        grids = [list(self.factors[n].items()) for n in names]
        runs = []
        for combination in itertools.product(*grids) if names else [()]:
            levels = {n: level for n, (level, _) in zip(names, combination, strict=True)}
            factor_overrides = [o for _, extra in combination for o in extra]
            folder = out.joinpath(*(f"{n}-{lv}" for n, lv in levels.items()))
            for seed in self.seeds:
                for pe in self.pes:
                    label, pe_overrides = _pe_overrides(pe)
                    run_dir = folder / f"{label}-seed{seed}"
                    overrides = [
                        f"experiment={self.experiment}", *pe_overrides, f"seed={seed}",
                        f"run_dir={run_dir}", "resume=auto", *self.overrides, *factor_overrides,
                    ]  # fmt: skip
                    runs.append(RunSpec(label, seed, levels, overrides, run_dir))
        return runs


def _pe_overrides(pe) -> tuple[str, list[str]]:
    """``(label, overrides)`` of a preset name or an ``{name, qk, vo, [options]}`` point of the
    ablation grid (options as in :mod:`mvdepth.pe.spec`, e.g. ``cameras: ray``)."""
    if isinstance(pe, str):
        return pe, [f"pe={pe}"]
    if not isinstance(pe, dict) or not {"name", "qk", "vo"} <= set(pe):
        raise ValueError(f"a study PE is a preset name or {{name, qk, vo}}, got {pe!r}")
    unknown = set(pe) - {"name", "qk", "vo", *ENCODING_OPTIONS}
    if unknown:
        raise ValueError(f"study PE {pe['name']!r}: unknown keys {sorted(unknown)}")
    resolve_encoding(pe)  # a bad stream or option fails here, before any run starts
    name = str(pe["name"])
    fields = ["qk", "vo", *(key for key in ENCODING_OPTIONS if key in pe)]
    return name, ["pe=ablation", f"pe.name={name}", *(f"pe.{key}={pe[key]}" for key in fields)]


def is_complete(run: RunSpec) -> bool:
    return RunDir(run.run_dir).complete


def train_run(study: Study, run: RunSpec) -> tuple[RunSpec, int]:
    """Launch one run (its output to ``<run_dir>/train.log``); returns its exit code."""
    run.run_dir.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ)
    if study.threads_per_run:
        env["OMP_NUM_THREADS"] = str(study.threads_per_run)
    with open(run.run_dir / "train.log", "a") as log:
        code = subprocess.call(
            [*study.launch, *run.overrides], stdout=log, stderr=subprocess.STDOUT, env=env
        )
    return run, code


def run_study(
    study: Study, out: Path, *, jobs: int = 1, items: int | None = None, progress: bool = True
) -> dict:
    """Train what is missing, evaluate every checkpoint, write the table and the figure."""
    from tqdm.auto import tqdm

    out = Path(out)
    runs = study.runs(out)
    todo = [r for r in runs if not is_complete(r)]
    failed = []
    bar = tqdm(total=len(runs), initial=len(runs) - len(todo), desc="runs", disable=not progress)
    with ThreadPoolExecutor(max_workers=max(1, jobs)) as pool:
        for run, code in pool.map(lambda r: train_run(study, r), todo):
            bar.update(1)
            if code:
                failed.append(run)
                bar.write(f"run {run.run_dir} failed (exit {code}); see its train.log")
    bar.close()
    done = [r for r in runs if is_complete(r)]
    for run in tqdm(done, desc="evaluating", disable=not progress):
        files = RunDir(run.run_dir)
        evaluate_checkpoints(
            files.model_files(), files.eval,
            items=items, units=("normalised",),
        )  # fmt: skip
    table = comparison_table(done, study.metric)
    figures = []
    if done:
        from mvdepth.eval.curves import plot_pe_curves

        for group in sorted({r.group for r in done}):
            members = [r.run_dir for r in done if r.group == group]
            label = group.replace("/", "_").replace("=", "-")
            stem = out / ("curves" if group == "all" else f"curves-{label}")
            figures += plot_pe_curves(
                members, out=stem, metric=study.metric, ema=study.ema, ema_per=study.ema_per
            )
    (out / "table.md").write_text(table)
    return {"runs": len(runs), "failed": [str(r.run_dir) for r in failed], "figures": figures}


def _eval_curve(run: RunSpec, metric: str) -> dict[int, float]:
    """``{step: value}`` of the run's evaluated checkpoints (final weights as the last step)."""
    from mvdepth.utils.io import read_jsonl

    rows = read_jsonl(RunDir(run.run_dir).eval / "results.jsonl")
    curve: dict[int, float] = {}
    final = None
    for r in rows:
        if "dataset" not in r or r["units"] != "normalised":
            continue
        if r["step"] is None:
            final = r[metric]
        else:
            curve[int(r["step"])] = r[metric]
    if final is not None and curve:
        curve[max(curve)] = final  # the exported weights are the last checkpoint's
    return curve


REFERENCES = ("rope", "prope")
"""The encodings every other one is compared with, paired by seed: VGGT's RoPE (is the camera
worth having?) and PRoPE (is the decoupling worth having?)."""


def comparison_table(runs: list[RunSpec], metric: str = "l1") -> str:
    """Markdown: per factor level, per PE, mean +- std over seeds at the final step and at
    the best step (lowest mean over seeds), and the final difference to each of
    :data:`REFERENCES` (paired by seed, with its t)."""
    lines = []
    for group in sorted({r.group for r in runs}):
        members = [r for r in runs if r.group == group]
        stats = {}
        for pe in dict.fromkeys(r.pe for r in members):
            curves = {r.seed: _eval_curve(r, metric) for r in members if r.pe == pe}
            curves = {seed: curve for seed, curve in sorted(curves.items()) if curve}
            if curves:
                steps = sorted(set.intersection(*(set(c) for c in curves.values())))
                values = np.array([[c[s] for s in steps] for c in curves.values()])
                stats[pe] = (steps, values, list(curves))
        # Final values of the references by seed: differences are paired on common seeds.
        references = {
            name: dict(zip(stats[name][2], stats[name][1][:, -1], strict=True))
            for name in REFERENCES
            if name in stats
        }
        rows = []
        for pe, (steps, values, seeds) in stats.items():  # values: (seeds, steps)
            ddof = 1 if len(values) > 1 else 0
            mean, std = values.mean(axis=0), values.std(axis=0, ddof=ddof)
            best = int(np.argmin(mean))
            finals = dict(zip(seeds, values[:, -1], strict=True))
            versus = [
                "-" if pe == name else _versus(finals, references.get(name)) for name in REFERENCES
            ]
            rows.append([
                pe, len(values), f"{mean[-1]:.4f} ± {std[-1]:.4f}",
                f"{mean[best]:.4f} ± {std[best]:.4f}", steps[best], *versus,
            ])  # fmt: skip
        headers = [
            "PE", "seeds", f"final {metric}", f"best {metric}", "best step",
            *(f"final vs {name}" for name in REFERENCES),
        ]  # fmt: skip
        lines += [f"### {group}\n", markdown_table(headers, rows), ""]
    return "\n".join(lines)


def _versus(values: dict[int, float], reference: dict[int, float] | None) -> str:
    """Mean difference to a reference on the seeds both have and the paired t statistic (runs
    of one seed share their data stream, so pairing removes the seed-to-seed spread; with 3
    seeds |t| > 4.3 is p < 0.05). The number of pairs follows in brackets when it is fewer
    than the PE's seeds."""
    common = sorted(set(values) & set(reference or {}))
    if not common:
        return "-"
    diff = np.array([values[seed] - reference[seed] for seed in common])
    note = f" [{len(common)} seeds]" if len(common) < len(values) else ""
    if len(diff) < 2:
        return f"{diff.mean():+.4f}{note}"
    spread = diff.std(ddof=1) / math.sqrt(len(diff))
    t = diff.mean() / spread if spread > 0 else math.copysign(math.inf, diff.mean())
    return f"{diff.mean():+.4f} (t = {t:+.1f}){note}"
