"""``mvdepth-train``: the Hydra entry point over :func:`mvdepth.train.trainer.train`.

mvdepth-train experiment=demo
mvdepth-train experiment=paper_depth pe=dppe_dual seed=1
accelerate launch --config_file mvdepth/configs/accelerate/8gpu.yaml -m mvdepth.train.cli \
    experiment=...

A user error (a bad override or value, a refused run_dir or resume) ends in one line naming the
key or file, exit status 2. SIGTERM or Ctrl-C stops after the current step with a checkpoint and
exit status 75 (:data:`mvdepth.train.stop.STOPPED_STATUS`); the same command resumes.
"""

from __future__ import annotations

import logging
import sys

import hydra
from omegaconf import DictConfig

from mvdepth.config import CONFIG_DIR, GROUPS, group_options
from mvdepth.utils.cli import one_line_errors

PROG = "mvdepth-train"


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
        "resume=auto (default) continues the run in run_dir; resume=overwrite moves it aside.",
        "mvdepth-train <overrides> --cfg job   prints the composed config; --hydra-help: Hydra's",
    ]
    return "\n".join(lines)


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train")
@one_line_errors(PROG)  # inside Hydra's app: it would print a traceback for any exception
def _train(cfg: DictConfig) -> None:
    from mvdepth.train.stop import STOPPED_STATUS
    from mvdepth.train.trainer import train

    logging.getLogger("mvdepth").setLevel(logging.INFO)
    summary = train(cfg)
    if summary.get("stopped"):
        print(
            f"{PROG}: stopped by {summary['stopped']} at step {summary['step']}, checkpoint "
            f"{summary['checkpoint']}; the same command resumes it (resume=auto)",
            file=sys.stderr,
        )
        raise SystemExit(STOPPED_STATUS)
    initial, final = summary.get("initial"), summary.get("final")
    if initial and final:
        for key in final:
            if key.endswith("/l1"):
                base = key.replace("/l1", "/mean_depth_l1")
                print(
                    f"{key}: step 0 {initial[key]:.4f} -> final {final[key]:.4f} "
                    f"(predicting the training mean depth: {final[base]:.4f})"
                )
    print(next_steps(summary["run_dir"]))


def next_steps(run_dir: str) -> str:
    """What a finished run prints last: where it is and the commands that use it."""
    return "\n".join([
        f"run: {run_dir} (model.safetensors, metrics.jsonl, curves.png)",
        "next:",
        f"  mvdepth-eval {run_dir}                     # every checkpoint on the validation sets",
        f"  mvdepth-view --run {run_dir}               # a validation sample in 3D, with its truth",
        f"  mvdepth-predict {run_dir} --images IMAGES --cameras CAMERAS --out OUT",
    ])  # fmt: skip


@one_line_errors(PROG)
def check_command_line(argv: list[str]) -> None:
    """Refuse a bad command line in one line naming the override before Hydra's app runs
    (Hydra would report it in several): ``pe.name`` renames always, and, without Hydra's own
    flags and settings (``--cfg``, ``-m`` sweeps, ``hydra.*``), whatever composing the
    overrides as every other command does refuses (an unknown key, group or option)."""
    from mvdepth.config import check_overrides, command_line_overrides, compose

    overrides = command_line_overrides(argv)
    check_overrides(overrides)
    if overrides == argv and not any(arg.startswith("hydra") for arg in argv):
        compose(overrides)


def main() -> None:
    argv = sys.argv[1:]
    if any(arg in ("-h", "--help") for arg in argv):
        print(usage())
        return
    check_command_line(argv)
    _train()


if __name__ == "__main__":
    main()
