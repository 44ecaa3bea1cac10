"""Print a model's parameter counts without allocating it (meta device).

python tools/count_params.py --model vggt_1b
"""

from __future__ import annotations

import argparse
import warnings

import torch

from mvdepth.config import compose
from mvdepth.model import build_model
from mvdepth.model.summary import parameter_counts
from mvdepth.utils.cli import one_line_errors


@one_line_errors("count_params")
def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument(
        "--model", default="vggt_1b", help="a model preset (mvdepth/configs/model/)"
    )
    parser.add_argument("--pe", default="rope")
    args = parser.parse_args()
    cfg = compose(
        [
            f"model={args.model}",
            f"pe={args.pe}",
            "model.backbone.weights=none",
            "model.weights=null",
        ]
    )
    with warnings.catch_warnings(), torch.device("meta"):
        warnings.simplefilter("ignore")  # the random-backbone warning: no weights are needed here
        model = build_model(cfg)
    for name, value in parameter_counts(model).items():
        print(f"{name:>10}: {value:>13,d}  ({value / 1e9:.3f} B)")


if __name__ == "__main__":
    main()
