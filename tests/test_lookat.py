"""The ``lookat`` trajectory: a baseline the views' turn does not tell, views that overlap, and
the older modes' seeded items unchanged."""

import functools
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from mvdepth.data.statistics import mean_relative_rotation, rotation_fit
from mvdepth.data.synthetic import (
    _INSIDE,
    _LOOKAT_HEIGHT,
    _LOOKAT_TURN,
    MIXED_TRAJECTORIES,
    TRAJECTORIES,
    SyntheticDataset,
    draw_baseline,
    trajectory_cameras,
)
from mvdepth.geometry import camera_centers, depth_to_world_points, project

SAMPLES = 300


def _first_target(seed: int, baseline) -> tuple[float, np.ndarray, np.ndarray]:
    """Replay the draws every trajectory starts with: ``b``, the first centre and target."""
    rng = np.random.default_rng(seed)
    b = draw_baseline(rng, baseline)
    radius, height, azimuth = (
        rng.uniform(3.0, 4.5),
        rng.uniform(-0.5, 1.5),
        rng.uniform(0, 2 * np.pi),
    )
    target = rng.normal(0, 0.3, 3)
    start = np.array([radius * np.cos(azimuth), radius * np.sin(azimuth), height])
    return b, start, target


@pytest.mark.parametrize("baseline", [(0.05, 1.0), (0.05, 0.05), (1.0, 1.0)])
def test_lookat_cameras_are_rigid_at_baseline_distances(baseline):
    for seed in range(40):
        cameras = trajectory_cameras("lookat", 4, np.random.default_rng(seed), baseline)
        assert cameras.shape == (4, 4, 4)
        rotations = cameras[:, :3, :3]
        np.testing.assert_allclose(
            rotations @ rotations.transpose(0, 2, 1),
            np.eye(3)[None] * np.ones((4, 1, 1)),
            atol=1e-12,
        )
        np.testing.assert_allclose(np.linalg.det(rotations), 1.0, atol=1e-12)
        np.testing.assert_array_equal(cameras[:, 3], np.array([[0, 0, 0, 1.0]] * 4))
        b, start, target = _first_target(seed, baseline)
        assert baseline[0] <= b <= baseline[1]
        centres = camera_centers(torch.from_numpy(cameras)).numpy()
        np.testing.assert_allclose(centres[0], start, atol=1e-12)
        # The first view looks at its target; the others stand b * d from the first centre.
        axes = rotations[:, 2]
        distance = np.linalg.norm(target - start)
        np.testing.assert_allclose(axes[0], (target - start) / distance, atol=1e-12)
        np.testing.assert_allclose(
            np.linalg.norm(centres[1:] - centres[0], axis=1), b * distance, rtol=1e-9
        )
        # Inside the room (the dataset's retries keep them off the objects).
        assert np.abs(centres[:, :2]).max() < _INSIDE
        assert (_LOOKAT_HEIGHT[0] < centres[1:, 2]).all() and (
            centres[1:, 2] < _LOOKAT_HEIGHT[1]
        ).all()
        # Each view's optical axis is turned from the first by an angle in _LOOKAT_TURN.
        turns = np.arccos(np.clip(axes[1:] @ axes[0], -1, 1))
        assert (_LOOKAT_TURN[0] - 1e-9 <= turns).all() and (turns <= _LOOKAT_TURN[1] + 1e-9).all()


def test_lookat_turn_is_independent_of_the_baseline_cameras_only():
    """Over many draws of the cameras alone: log angle and log b are (nearly) uncorrelated,
    where the orbit's are tied."""
    correlations = {}
    for mode in ("lookat", "orbit"):
        rng = np.random.default_rng(11)
        logs_b, logs_angle = [], []
        for _ in range(400):
            state = rng.bit_generator.state
            b = draw_baseline(rng, (0.05, 1.0))  # the first draw of trajectory_cameras
            rng.bit_generator.state = state
            cameras = trajectory_cameras(mode, 4, rng, (0.05, 1.0))
            logs_b.append(math.log(b))
            logs_angle.append(math.log(mean_relative_rotation(torch.from_numpy(cameras))))
        correlations[mode] = np.corrcoef(logs_b, logs_angle)[0, 1]
    assert abs(correlations["lookat"]) < 0.1 and correlations["orbit"] > 0.9, correlations


def _overlap(item, source: int, target: int) -> float:
    """Fraction of ``source``'s valid pixels whose 3D points project inside ``target`` with
    positive depth (occlusion not checked)."""
    depth, extrinsics, intrinsics = (
        item[k][source].double() for k in ("depths", "extrinsics", "intrinsics")
    )
    points = depth_to_world_points(depth, extrinsics, intrinsics)[item["valid"][source]]
    uv, z = project(
        points, item["extrinsics"][target].double(), item["intrinsics"][target].double()
    )
    height, width = item["depths"].shape[-2:]
    u, v = uv[:, 0], uv[:, 1]
    inside = (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5) & (z > 0)
    return float(inside.double().mean())


@functools.cache
def _statistics(mode: str) -> dict:
    """Rotation R^2 and overlap over SAMPLES items of the scale_spread tool's setting (seed 1,
    fields of view 50-70 degrees, 4 views), at 24 x 24."""
    dataset = SyntheticDataset(
        4, (24, 24), seed=1, trajectory=mode, length=SAMPLES, fov_degrees=(50, 70)
    )
    angles, log_medians, overlap, overlap_all, valid = [], [], [], [], []
    for i in range(SAMPLES):
        item = dataset[i]
        mask = item["valid"] & (item["depths"] > 0)
        log_medians.append(math.log(float(item["depths"][mask].double().median())))
        angles.append(mean_relative_rotation(item["extrinsics"]))
        overlap.append(_overlap(item, 0, 1))
        overlap_all.append(np.mean([_overlap(item, 0, j) for j in (1, 2, 3)]))
        valid.append(bool(item["valid"].all()))
    r2, _ = rotation_fit(np.array(angles), np.array(log_medians))
    return {
        "r2": r2,
        "overlap": float(np.mean(overlap)),
        "overlap_all": float(np.mean(overlap_all)),
        "valid": float(np.mean(valid)),
    }


def test_lookat_rotation_does_not_tell_the_depth_scale():
    lookat, orbit = _statistics("lookat"), _statistics("orbit")
    # Measured: lookat 0.001, orbit 0.885 (300 samples at 24 x 24; 0.00 and 0.88 over 1,000 at
    # 112 x 112, tools/scale_spread.py).
    assert lookat["r2"] <= 0.15, lookat
    assert orbit["r2"] > 0.5, orbit


def test_lookat_views_overlap():
    lookat = _statistics("lookat")
    # Measured: 0.74 of frame 0's pixels inside view 1 (0.72 over views 1-3); orbit 0.82 (0.73).
    assert lookat["overlap"] > 0.6 and lookat["overlap_all"] > 0.6, lookat
    assert lookat["valid"] == 1.0  # every camera inside the room: every ray hits


# Values of items computed before lookat was added (seed 3, 4 views of 16 x 16, item 1):
# (scale, extrinsics[3, :3] row-major to 5 decimals, image mean).
_BEFORE = {
    "orbit": (
        5.73646924,
        [
            -0.76615,
            0.00341,
            0.64266,
            -0.46155,
            -0.00351,
            0.99995,
            -0.00949,
            0.00682,
            -0.64266,
            -0.00953,
            -0.76609,
            1.24853,
        ],
        0.51126,
    ),  # fmt: skip
    "pan": (
        7.05149826,
        [
            0.91967,
            0.00208,
            0.39269,
            -0.0,
            -0.00208,
            1.0,
            -0.00043,
            0.0,
            -0.39269,
            -0.00043,
            0.91967,
            -0.0,
        ],
        0.52112,
    ),  # fmt: skip
    "dolly": (
        2.62285986,
        [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -0.0, 0.0, 0.0, 1.0, 1.5],
        0.51305,
    ),  # fmt: skip
    "truck": (
        2.62285986,
        [1.0, 0.0, 0.0, -1.5, 0.0, 1.0, 0.0, -0.0, 0.0, 0.0, 1.0, -0.0],
        0.50523,
    ),  # fmt: skip
    "random": (
        2.75630635,
        [
            -0.03254,
            -0.46251,
            0.88602,
            -0.70588,
            0.91775,
            0.33724,
            0.20975,
            -0.28051,
            -0.39581,
            0.81997,
            0.4135,
            0.65042,
        ],
        0.55213,
    ),  # fmt: skip
}
# ``mixed`` items 0-7 (seed 3): (mode, scale).
_MIXED_BEFORE = [
    ("random", 0.21307098), ("random", 0.69008598), ("random", 0.58393506), ("pan", 7.50595737),
    ("orbit", 2.1375689), ("orbit", 2.1303167), ("dolly", 1.14197475), ("dolly", 2.42266226),
]  # fmt: skip


@pytest.mark.parametrize("mode", sorted(_BEFORE))
def test_existing_modes_are_unchanged(mode):
    scale, extrinsics, image_mean = _BEFORE[mode]
    item = SyntheticDataset(4, (16, 16), seed=3, trajectory=mode, length=8)[1]
    assert item["scale"] == pytest.approx(scale, rel=1e-6)
    np.testing.assert_allclose(
        item["extrinsics"][3, :3].double().numpy().ravel(), extrinsics, atol=2e-5
    )
    assert float(item["images"].mean()) == pytest.approx(image_mean, abs=2e-4)


def test_mixed_keeps_its_five_modes():
    assert MIXED_TRAJECTORIES == ("orbit", "pan", "dolly", "truck", "random")
    assert "lookat" in TRAJECTORIES and "lookat" not in MIXED_TRAJECTORIES
    mixed = SyntheticDataset(4, (16, 16), seed=3, trajectory="mixed", length=8)
    for i, (mode, scale) in enumerate(_MIXED_BEFORE):
        item = mixed[i]
        assert item["scene"] == f"synthetic-3-{i}-{mode}"
        assert item["scale"] == pytest.approx(scale, rel=1e-6)
    # Mixing all six modes would have moved the draws (which is why mixed keeps five).
    six = SyntheticDataset(4, (16, 16), seed=3, trajectory=list(TRAJECTORIES), length=8)
    modes = [six[i]["scene"].rsplit("-", 1)[1] for i in range(8)]
    assert modes != [mode for mode, _ in _MIXED_BEFORE]
    lookat = SyntheticDataset(4, (16, 16), seed=3, trajectory="lookat", length=8)[0]
    assert lookat["scene"] == "synthetic-3-0-lookat" and lookat["valid"].all()


def test_scale_spread_takes_one_baseline_range(monkeypatch, capsys):
    path = Path(__file__).resolve().parents[1] / "tools" / "scale_spread.py"
    spec = importlib.util.spec_from_file_location("scale_spread_tool", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    assert tool._range("0.05:1.0") == (0.05, 1.0) and tool._range("0.3") == (0.3, 0.3)
    argv = ["scale_spread", "--trajectories", "lookat", "--baselines", "0.05:1.0",
            "--samples", "6", "--size", "16", "16", "--layout-samples", "3"]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    tool.main()
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| lookat")]
    assert len(rows) == 1 and "| 0.05-1 |" in rows[0], rows
