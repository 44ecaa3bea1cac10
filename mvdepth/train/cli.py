"""``mvdepth-train``: the Hydra entry point over :func:`mvdepth.train.trainer.train`.

mvdepth-train experiment=demo
mvdepth-train experiment=paper_depth pe=dppe_dual seed=1
accelerate launch --config_file mvdepth/configs/accelerate/8gpu.yaml -m mvdepth.train.cli \
    experiment=...
"""

from __future__ import annotations

import logging
import sys

import hydra
from omegaconf import DictConfig

from mvdepth.config import CONFIG_DIR, GROUPS, group_options


def usage() -> str:
    """``mvdepth-train --help``: the choosable groups with their options, the PE presets with
    their streams, and how to see or change the composed config."""
    from mvdepth.pe import PRESETS

    lines = [
        "usage: mvdepth-train [group=option ...] [key=value ...]",
        "",
        "Trains one model; the config is mvdepth/configs/train.yaml composed with the choices",
        "and overrides below (Hydra). The same overrides work in mvdepth-eval, mvdepth-predict,",
        "mvdepth-study and tools/build_index.py.",
        "",
        "Config groups (group=option):",
    ]
    lines += [f"  {group}: {', '.join(group_options(group))}" for group in GROUPS]
    lines += ["", "PE presets (pe=<name>; pe=ablation pe.qk=... pe.vo=... for any other point):"]
    for name, preset in PRESETS.items():
        options = " ".join(f"{k}={v}" for k, v in preset.items() if k not in ("qk", "vo"))
        lines.append(f"  {name:<10} qk={preset['qk']:<13} vo={preset['vo']:<15} {options}".rstrip())
    lines += [
        "",
        "Any key of the composed config: train.steps=100 data.val.0.items=8 run_dir=runs/x",
        "mvdepth-train <overrides> --cfg job   prints the composed config; --hydra-help: Hydra's",
    ]
    return "\n".join(lines)


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train")
def _train(cfg: DictConfig) -> None:
    from mvdepth.runs import ResumeMismatchError, RunLockedError
    from mvdepth.train.trainer import train

    logging.getLogger("mvdepth").setLevel(logging.INFO)
    try:
        summary = train(cfg)
    except (ResumeMismatchError, RunLockedError) as error:  # refusals: the message says it all
        raise SystemExit(f"mvdepth-train: {error}") from None
    initial, final = summary.get("initial"), summary.get("final")
    if initial and final:
        for key in final:
            if key.endswith("/l1"):
                base = key.replace("/l1", "/mean_depth_l1")
                print(
                    f"{key}: step 0 {initial[key]:.4f} -> final {final[key]:.4f} "
                    f"(predicting the training mean depth: {final[base]:.4f})"
                )


def main() -> None:
    if any(arg in ("-h", "--help") for arg in sys.argv[1:]):
        print(usage())
        return
    _train()


if __name__ == "__main__":
    main()
