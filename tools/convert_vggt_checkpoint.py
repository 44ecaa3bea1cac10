"""Convert an official VGGT checkpoint (``model.pt``) into an mvdepth safetensors file.

    python tools/convert_vggt_checkpoint.py model.pt vggt_1b_depth.safetensors [--model vggt_1b]
    python tools/convert_vggt_checkpoint.py model.pt custom.safetensors model=small \
        model.aggregator.depth=4      # any config overrides, as every mvdepth command takes

Keeps the aggregator (DINOv2 included) and the depth head, drops the camera/point/track heads,
prints what it mapped and dropped, and writes atomically (a crash never leaves a partial file).
The output carries the config it was built from (``pe=rope``, VGGT's; width 518; in its
safetensors metadata, ``mvdepth.config``), so it loads on its own: ``mvdepth-predict OUT --images
... --cameras ... --out pred/`` and ``mvdepth-eval OUT`` work on it directly (with overrides on
top, e.g. ``data.image_width=392``). Load it with ``model.weights=<OUT>`` in a model config to
train from it: it is the natural initialisation for fine-tuning with a camera-aware PE (the
attention PEs add no parameters; the ``plucker`` ray embedding, absent from the file, starts at
zero).
"""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import torch

from mvdepth.config import compose
from mvdepth.model import build_model
from mvdepth.model.backbone import load_state_dict_file
from mvdepth.model.convert import convert_vggt_state_dict
from mvdepth.runs import config_metadata
from mvdepth.utils.cli import one_line_errors
from mvdepth.utils.io import save_safetensors_atomic


@one_line_errors("convert_vggt_checkpoint")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("input", type=Path, help="VGGT checkpoint (.pt/.pth or .safetensors)")
    parser.add_argument("output", type=Path, help="output .safetensors")
    parser.add_argument(
        "overrides", nargs="*", help="config overrides of the model to convert into (model=small)"
    )
    parser.add_argument(
        "--model", default="vggt_1b", help="a model preset (mvdepth/configs/model/)"
    )
    args = parser.parse_intermixed_args(argv)
    if args.output.resolve() == args.input.resolve():
        parser.error(f"output {args.output} is the input: write the conversion to a new file")
    cfg = compose([
        f"model={args.model}", "pe=rope", *args.overrides, "model.backbone.weights=none",
        "model.weights=null",
    ])  # fmt: skip
    with warnings.catch_warnings(), torch.device("meta"):
        warnings.simplefilter("ignore")
        model = build_model(cfg)
    state, report = convert_vggt_state_dict(load_state_dict_file(args.input), model)
    print(report)
    # The config the file was built from, so that it loads without a run's config.yaml.
    save_safetensors_atomic(state, args.output, metadata=config_metadata(cfg))
    print(f"wrote {len(state)} tensors to {args.output}")


if __name__ == "__main__":
    main()
