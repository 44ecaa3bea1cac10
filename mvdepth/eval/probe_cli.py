"""``mvdepth-probe``: the identifiability probe (``docs/probe.md``, :mod:`mvdepth.eval.probe`).

    mvdepth-probe --encoding prope --motion joint --seed 0          # one run, ~1-2 min on 1 core
    mvdepth-probe --qk P+2D --vo Rt --motion translation --seed 3   # an ablation point
    mvdepth-probe --encoding gta --vo none --motion joint           # a preset with vo replaced
    mvdepth-probe --encoding prope --json runs/probe.jsonl          # also append the JSON row
    mvdepth-probe --grid --jobs 2 --out runs/probe                   # the pre-registered grid

One run ends with one line, ``probe: <encoding> <motion> seed <s>: final error <x> (chance <c>),
steps to <threshold>: <n|never>`` (the threshold is ``--threshold`` x chance, 0.1 by default).
The grid runs every encoding x motion x seed not yet in ``<out>/results.jsonl`` (resumable),
appending a row per run, and writes ``<out>/table.md``. A bad argument ends with one line
``mvdepth-probe: <message>``, exit status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from pathlib import Path

from mvdepth.eval.cli import positive_float, positive_int
from mvdepth.utils.cli import bounded_int, one_line_errors

PROG = "mvdepth-probe"


def _fraction(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {text!r}") from None
    if not 0 < value < 1:
        raise argparse.ArgumentTypeError(f"must be a number in (0, 1), got {value}")
    return value


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, as every mvdepth command
        print(f"{self.prog}: {' '.join(message.split())}", file=sys.stderr)
        raise SystemExit(2)


@one_line_errors(PROG)
def main(argv: list[str] | None = None) -> None:
    """Run one probe (or the grid); a user error ends in one line, exit status 2."""
    parser = _Parser(
        prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--encoding",
        help="a PE preset (none, gta, prope, dppe_tadd, dppe_dual, ...) or 'qk=<s>;vo=<s>' "
        "(default prope; with --qk/--vo their base)",
    )
    parser.add_argument("--qk", help="replace the query-key stream, e.g. P+2D")
    parser.add_argument("--vo", help="replace the value-output stream, e.g. Rt, KRt, R, t, none")
    parser.add_argument("--motion", default="joint", help="rotation, translation or joint")
    parser.add_argument("--seed", type=bounded_int(0), default=0)
    parser.add_argument("--steps", type=positive_int, help="training steps (default 1000)")
    parser.add_argument("--lr", type=positive_float, help="Adam learning rate (default 3e-3)")
    parser.add_argument("--batch", type=positive_int, help="scenes per step (default 64)")
    parser.add_argument("--views", type=positive_int, help="views per scene (default 2)")
    parser.add_argument(
        "--eval-every", type=positive_int, help="steps between held-out evaluations (100)"
    )
    parser.add_argument(
        "--eval-scenes", type=positive_int, help="held-out scenes per motion (1024)"
    )
    parser.add_argument(
        "--threshold", type=_fraction, help="steps-to-threshold level, a fraction of chance (0.1)"
    )
    parser.add_argument(
        "--world", choices=("first", "random"), help="world frame: view 0's (default) or random"
    )
    parser.add_argument(
        "--target", choices=("point", "camera"),
        help="point: view j's point in view i's frame (default); camera: V_i V_j^-1",
    )  # fmt: skip
    parser.add_argument(
        "--routing", choices=("source", "free"),
        help="source: each token attends to one key, so qk cannot matter (default); "
        "free: full attention (before the protocol's amendment 1)",
    )  # fmt: skip
    parser.add_argument(
        "--mlp", action=argparse.BooleanOptionalAction, default=None,
        help="an MLP after each attention (default on; --no-mlp: attention and linear maps only)",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, help="append the result as a JSON row to this file")
    parser.add_argument("--grid", action="store_true", help="run the grid (needs --out)")
    parser.add_argument(
        "--seeds", default="10-19", help="grid seeds, e.g. 10-19 or 0,3 (10-19: the protocol's)"
    )
    parser.add_argument("--jobs", type=positive_int, default=1, help="grid runs at a time")
    parser.add_argument("--out", type=Path, help="grid folder: results.jsonl, table.md")
    parser.add_argument(
        "--encodings", nargs="+", help="grid encodings (default: the protocol's ten)"
    )
    parser.add_argument("--motions", nargs="+", help="grid motions (default: all three)")
    args = parser.parse_args(argv)

    import torch

    from mvdepth.eval.probe import (
        GRID_ENCODINGS,
        MOTIONS,
        ProbeConfig,
        ProbeError,
        format_result,
        parse_seeds,
        run_grid,
        run_probe,
    )
    from mvdepth.utils.io import append_jsonl

    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(1)  # a probe is sized for one core; the grid runs --jobs of them
    overrides = {
        name: getattr(args, name)
        for name in (
            "steps", "lr", "batch", "views", "eval_every", "eval_scenes", "threshold", "world",
            "target", "routing", "mlp",
        )
        if getattr(args, name) is not None
    }  # fmt: skip
    config = replace(ProbeConfig(), **overrides)
    config.check()

    if args.grid:
        single = [("--encoding", args.encoding), ("--qk", args.qk), ("--vo", args.vo),
                  ("--json", args.json)]  # fmt: skip
        given = [name for name, value in single if value is not None]
        if given:
            raise ProbeError(f"--grid runs its own encodings; drop {', '.join(given)}")
        if args.out is None:
            raise ProbeError("--grid needs --out DIR (results.jsonl and table.md go there)")
        encodings = args.encodings or list(GRID_ENCODINGS)
        motions = args.motions or list(MOTIONS)
        from tqdm.auto import tqdm

        result = run_grid(
            args.out, parse_seeds(args.seeds), encodings=encodings, motions=motions,
            config=config, jobs=args.jobs, progress=tqdm.write,
        )  # fmt: skip
        print(result["table"])
        print(
            f"probe grid: {result['ran']} run(s), {result['skipped']} already in "
            f"{args.out / 'results.jsonl'}; table: {args.out / 'table.md'}"
        )
        return
    if args.encodings or args.motions or args.out:
        raise ProbeError("--encodings, --motions and --out belong to --grid")
    encoding = args.encoding or "prope"
    row = run_probe(encoding, args.motion, args.seed, config, qk=args.qk, vo=args.vo)
    if args.json is not None:
        append_jsonl(args.json, [row])
    print(format_result(row))


if __name__ == "__main__":
    main()
