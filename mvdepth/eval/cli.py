"""``mvdepth-eval``: checkpoints on the fixed validation splits -> Markdown, CSV and JSON tables.

mvdepth-eval runs/demo/dppe_dual-seed0                      # every checkpoint of a run
mvdepth-eval runs/demo/dppe_dual-seed0/model.safetensors    # one model
mvdepth-eval RUN --alignment median --max-depth 10 data.val.0.items=8
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mvdepth.eval.evaluate import evaluate_checkpoints, markdown_tables
from mvdepth.metrics import ALIGNMENTS
from mvdepth.runs import RunDir
from mvdepth.validation import UNITS


def checkpoints_of(path: Path) -> list[Path]:
    """A file as given; a run directory's checkpoints (oldest first) and its final model."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise SystemExit(f"mvdepth-eval: {path} is neither a checkpoint nor a run directory")
    found = RunDir(path).model_files()
    if not found:
        raise SystemExit(f"mvdepth-eval: {path} has no checkpoints/ and no model.safetensors")
    return found


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mvdepth-eval", description=__doc__.split("\n")[0])
    parser.add_argument("path", type=Path, help="a checkpoint, model.safetensors or run directory")
    parser.add_argument("overrides", nargs="*", help="config changes, e.g. data.val.0.items=8")
    parser.add_argument("--out", type=Path, help="output folder (default: <run dir>/eval)")
    parser.add_argument("--alignment", choices=ALIGNMENTS, default="none")
    parser.add_argument("--max-depth", type=float, help="ignore targets beyond (table units)")
    parser.add_argument("--items", type=int, help="at most this many samples per set")
    parser.add_argument("--units", nargs="+", choices=UNITS, default=list(UNITS))
    parser.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda if available)")
    args = parser.parse_intermixed_args(argv)
    checkpoints = checkpoints_of(args.path)
    out = args.out or RunDir.of(args.path).eval
    rows = evaluate_checkpoints(
        checkpoints, out, overrides=tuple(args.overrides), alignment=args.alignment,
        max_depth=args.max_depth, items=args.items, units=tuple(args.units), device=args.device,
    )  # fmt: skip
    print(markdown_tables(rows))
    print(f"tables: {out}/results.md, results.csv, results.json")


if __name__ == "__main__":
    main()
