"""``mvdepth-study``: encodings x seeds (x factors) trained, evaluated, tabulated and plotted.

    mvdepth-study small_cpu                      # mvdepth/configs/study/small_cpu.yaml
    mvdepth-study small_cpu --jobs 2 seeds=[0]   # overrides of the preset
    mvdepth-study small_cpu pe=prope seed=0 train.steps=100   # one cell, a training override
    mvdepth-study paper_depth --out runs/study-paper   # 8 GPUs per run (see the preset)
    mvdepth-study small_cpu --results docs/results/small_cpu.jsonl   # a committed record

(``python tools/study.py ...`` is the same command.)

Writes ``<out>/table.md`` (with a "Pre-registered hypotheses" table when the preset declares
``hypotheses``: paired t tests with 95 % intervals, TOST, Holm-adjusted p values and verdicts)
and ``<out>/curves*.png|pdf``; runs live below ``<out>``. Running the same command again
skips finished runs and evaluations and resumes interrupted ones. Each
finished run is also recorded in the results file (``<out>/results.jsonl`` unless ``--results``
names another): a run recorded there is not trained again even if its folder is gone, so a study
continues in another session or on another machine from that file alone.

A user error ends with one line ``mvdepth-study: <message>`` and exit status 2: an unknown
preset or a bad override, a results file that is not a study record (naming the file and the
line), ``--no-train`` with nothing of the study recorded or finished (naming the file), a row
trained with another config than the study asks for now. Runs that fail to train are reported
and the others go on; the command then exits with status 1.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvdepth.eval.cli import positive_int
from mvdepth.eval.study import Study, run_study
from mvdepth.utils.cli import one_line_errors

PROG = "mvdepth-study"


@one_line_errors(PROG)
def main(argv: list[str] | None = None) -> None:
    """Run the study, print its table; a user error ends in one line, exit status 2."""
    parser = argparse.ArgumentParser(
        prog=PROG,
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("preset", help="a preset of mvdepth/configs/study/ or a YAML path")
    parser.add_argument(
        "overrides",
        nargs="*",
        help="the preset's keys (seeds=[0,1]), pe=/seed= for one cell, or training overrides",
    )
    parser.add_argument("--out", type=Path, help="study folder (default: runs/study-<name>)")
    parser.add_argument(
        "--jobs", type=positive_int, default=1, help="runs trained at the same time"
    )
    parser.add_argument(
        "--items", type=positive_int, help="evaluate at most this many samples per set"
    )
    parser.add_argument(
        "--results", type=Path, help="the study's record (default: <out>/results.jsonl)"
    )
    parser.add_argument(
        "--no-train", action="store_true",
        help="only evaluate, record and tabulate the runs already finished",
    )  # fmt: skip
    args = parser.parse_intermixed_args(argv)
    study = Study.load(args.preset, args.overrides)
    out = args.out or Path("runs") / f"study-{study.name}"
    result = run_study(
        study, out, jobs=args.jobs, items=args.items, results=args.results,
        train=not args.no_train,
    )  # fmt: skip
    print((out / "table.md").read_text())
    print("figures:", ", ".join(str(p) for p in result["figures"]))
    if result["failed"]:
        raise SystemExit(f"{PROG}: {len(result['failed'])} run(s) failed: {result['failed']}")


if __name__ == "__main__":
    main()
