"""``mvdepth-train``: the Hydra entry point over :func:`mvdepth.train.trainer.train`.

mvdepth-train experiment=demo
mvdepth-train experiment=paper_depth pe=dppe_dual seed=1
accelerate launch --config_file mvdepth/configs/accelerate/8gpu.yaml -m mvdepth.train.cli \
    experiment=...
"""

from __future__ import annotations

import logging

import hydra
from omegaconf import DictConfig

from mvdepth.config import CONFIG_DIR


@hydra.main(version_base="1.3", config_path=str(CONFIG_DIR), config_name="train")
def main(cfg: DictConfig) -> None:
    from mvdepth.train.trainer import train

    logging.getLogger("mvdepth").setLevel(logging.INFO)
    summary = train(cfg)
    initial, final = summary.get("initial"), summary.get("final")
    if initial and final:
        for key in final:
            if key.endswith("/l1"):
                base = key.replace("/l1", "/mean_depth_l1")
                print(
                    f"{key}: step 0 {initial[key]:.4f} -> final {final[key]:.4f} "
                    f"(predicting the training mean depth: {final[base]:.4f})"
                )


if __name__ == "__main__":
    main()
