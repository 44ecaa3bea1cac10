"""``mvdepth-eval``: checkpoints on the fixed validation splits -> Markdown, CSV and JSON tables.

mvdepth-eval runs/demo/dppe_dual-seed0                      # every checkpoint of a run
mvdepth-eval runs/demo/dppe_dual-seed0/model.safetensors    # one model
mvdepth-eval RUN --alignment median --max-depth 10 data.val.0.items=8
mvdepth-eval RUN/model.safetensors --split test             # the held-out test sets, once

Writes ``results.jsonl`` (one row per file, set and units; re-running resumes and replaces a
row, never repeats it) and ``results.md|csv|json`` into ``--out`` (default ``<run>/eval``, with
``--split test`` ``<run>/eval-test``); one evaluation at a time per ``--out``.

``--split test`` reads each configured validation set's dataset on its held-out ``test`` split
instead: same views, image size and options; 256 samples of ``synthetic`` and a real dataset's
whole test fold (``data.val.<i>.items`` is a validation size and does not apply; ``--items``
caps). ARKitScenes and WildRGB-D have no test fold and are refused. Every row (``split``) and
table (a column, "test split" in the Markdown titles) names its split.

A user error (a missing path, ``--items 0``, a bad override, weights of another model size,
every file unreadable, no sample evaluated, a dataset without a test fold, a full disk) ends
with one line ``mvdepth-eval: <message>`` and exit status 2; an unreadable checkpoint among
others is skipped with a warning.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from mvdepth.eval.evaluate import EvalInputError, eval_dir, evaluate_checkpoints, markdown_tables
from mvdepth.metrics import ALIGNMENTS
from mvdepth.runs import RunDir
from mvdepth.utils.cli import one_line_errors
from mvdepth.validation import SPLITS, UNITS

PROG = "mvdepth-eval"


def positive_int(text: str) -> int:
    """An ``argparse`` type: an integer >= 1 (``--items 0`` would evaluate nothing)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {value}")
    return value


def positive_float(text: str) -> float:
    """An ``argparse`` type: a finite number > 0 (a cap of 0, < 0 or NaN drops every pixel)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return value


def checkpoints_of(path: Path) -> list[Path]:
    """A file as given; a run directory's checkpoints (oldest first) and its final model.

    Raises :class:`~mvdepth.eval.evaluate.EvalInputError` naming ``path`` when it is neither,
    or a folder without either."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise EvalInputError(f"{path} is neither a checkpoint nor a run directory")
    found = RunDir(path).model_files()
    if not found:
        raise EvalInputError(f"{path} has no checkpoints/ and no model.safetensors")
    return found


def _check_device(parser: argparse.ArgumentParser, device: str | None) -> None:
    import torch

    if device is None:
        return
    try:
        kind = torch.device(device).type
    except RuntimeError as error:
        parser.error(f"argument --device: {error}")
    if kind == "cuda" and not torch.cuda.is_available():
        parser.error(f"argument --device: {device}, but torch sees no CUDA device here")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("path", type=Path, help="a checkpoint, model.safetensors or run directory")
    parser.add_argument("overrides", nargs="*", help="config changes, e.g. data.val.0.items=8")
    parser.add_argument(
        "--out", type=Path, help="output folder (default: <run dir>/eval, eval-test for test)"
    )
    parser.add_argument(
        "--split", choices=SPLITS, default="val",
        help="val: the configured validation sets; test: the same datasets' test splits",
    )  # fmt: skip
    parser.add_argument("--alignment", choices=ALIGNMENTS, default="none")
    parser.add_argument(
        "--max-depth", type=positive_float, help="ignore targets beyond (table units; > 0)"
    )
    parser.add_argument("--items", type=positive_int, help="at most this many samples per set")
    parser.add_argument("--units", nargs="+", choices=UNITS, default=list(UNITS))
    parser.add_argument("--device", help="cpu, cuda, cuda:1 (default: cuda if available)")
    return parser


@one_line_errors(PROG)
def main(argv: list[str] | None = None) -> None:
    """Evaluate, print the tables and where they are; a user error ends in one line, exit 2."""
    parser = build_parser()
    args = parser.parse_intermixed_args(argv)
    _check_device(parser, args.device)
    checkpoints = checkpoints_of(args.path)
    out = args.out or eval_dir(args.path, args.split)
    rows = evaluate_checkpoints(
        checkpoints, out, overrides=tuple(args.overrides), alignment=args.alignment,
        max_depth=args.max_depth, items=args.items, units=tuple(args.units), device=args.device,
        split=args.split,
    )  # fmt: skip
    print(markdown_tables(rows))
    print(f"tables: {out}/results.md, results.csv, results.json")


if __name__ == "__main__":
    main()
