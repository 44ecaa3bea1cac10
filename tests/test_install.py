"""A normal (non-editable) install: the wheel carries the configs and trains from anywhere."""

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]


@pytest.mark.slow
def test_wheel_installs_and_trains_outside_the_repository(tmp_path):
    # Build from a copy, so the build leaves nothing in the checkout.
    source = tmp_path / "source"
    shutil.copytree(
        ROOT, source, ignore=shutil.ignore_patterns(".venv", ".git", "runs", "bench", "*.egg-info")
    )
    wheels = tmp_path / "wheels"
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
         "-w", str(wheels), str(source)],
        check=True, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    (wheel,) = wheels.glob("mvdepth-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for config in (
        "train.yaml",
        "experiment/demo.yaml",
        "pe/dppe_dual.yaml",
        "study/small_cpu.yaml",
    ):
        assert f"mvdepth/configs/{config}" in names, config
    assert "mvdepth/configs/accelerate/slurm.sh" in names

    site = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(site),
         str(wheel)],
        check=True, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "OMP_NUM_THREADS": "1"}
    where = subprocess.run(
        [sys.executable, "-c", "import mvdepth.config as c; print(c.CONFIG_DIR)"],
        cwd=elsewhere, env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert Path(where.stdout.strip()).is_relative_to(site)  # the installed copy, not the checkout
    for script in ("mvdepth-train", "mvdepth-eval", "mvdepth-predict", "mvdepth-study",
                   "mvdepth-benchmark"):  # fmt: skip
        assert (site / "bin" / script).is_file(), script
    train = subprocess.run(
        [str(site / "bin" / "mvdepth-train"), "experiment=demo", "pe=prope", "train.steps=2",
         "train.val_every=2", "run_dir=run", "data.val.0.items=1", "data.image_width=28",
         "data.max_images=2", "data.views=[2,2]", "data.val.0.image_size=[28,28]",
         "train.tensorboard=false"],
        cwd=elsewhere, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert train.returncode == 0, train.stderr[-3000:]
    assert (elsewhere / "run" / "model.safetensors").is_file()
    assert "val/synthetic/l1: step 0" in train.stdout
