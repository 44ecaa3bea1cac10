"""Per-view pipeline, frame sampling and the synthetic generator."""

import math

import numpy as np
import pytest
import torch
from conftest import reprojection

from mvdepth.data import build_dataset
from mvdepth.data.sampling import sample_overlap, sample_random, sample_window
from mvdepth.data.statistics import depth_scale_statistics, mean_layout, mean_relative_rotation
from mvdepth.data.synthetic import (
    TRAJECTORIES,
    SyntheticDataset,
    SyntheticScene,
    draw_baseline,
    trajectory_cameras,
)
from mvdepth.data.transforms import ColorJitter, View, crop_and_resize, target_shape
from mvdepth.geometry import camera_centers, depth_to_world_points, project
from mvdepth.geometry.conventions import look_at


@pytest.mark.parametrize("trajectory", TRAJECTORIES)
def test_synthetic_views_are_consistent(trajectory):
    item = SyntheticDataset(3, (56, 84), seed=2, trajectory=trajectory)[0]
    assert item["images"].shape == (3, 3, 56, 84) and item["images"].dtype == torch.float32
    assert 0 <= item["images"].min() and item["images"].max() <= 1
    assert item["valid"].all()  # the room closes the scene
    torch.testing.assert_close(item["extrinsics"][0], torch.eye(4))
    centers = camera_centers(item["extrinsics"].double())
    if trajectory == "pan":  # coinciding centres: scaled by the mean distance of depth points
        points = depth_to_world_points(
            *(item[k].double() for k in ("depths", "extrinsics", "intrinsics"))
        )
        mean_distance = points[item["valid"]].norm(dim=-1).mean()
    else:
        mean_distance = centers[1:].norm(dim=-1).mean()
    torch.testing.assert_close(mean_distance, torch.tensor(1.0).double(), rtol=1e-5, atol=1e-5)
    # Depth from view 0, projected into view 2, matches view 2's own depth where visible, and
    # view 2 never sees through a surface that view 0 saw (up to pixel rounding at edges).
    agree, through = reprojection(item, 0, 2)
    # Independent random cameras overlap less than the trajectory modes.
    assert agree > (0.1 if trajectory == "random" else 0.3) and through < 0.05, (agree, through)
    # Each mode moves what it should: pan turns only, dolly/truck translate only.
    rotations = item["extrinsics"][:, :3, :3]
    moves = centers[1:] - centers[:1]
    turned = (rotations[1:] - rotations[:1]).abs().amax()
    if trajectory == "pan":
        assert moves.abs().max() < 1e-4 and turned > 1e-2
    elif trajectory in ("dolly", "truck"):
        assert turned < 1e-5 and moves.abs().max() > 1e-2
    else:
        assert turned > 1e-2 and moves.abs().max() > 1e-2


def test_synthetic_is_deterministic_and_seeded():
    a = SyntheticDataset(2, (28, 42), seed=5)
    b = SyntheticDataset(2, (28, 42), seed=5)
    torch.testing.assert_close(a[3]["images"], b[3]["images"])
    assert a[3]["scene"] == b[3]["scene"]
    assert (a[3]["images"] - a[4]["images"]).abs().max() > 0.05
    assert (SyntheticDataset(2, (28, 42), seed=6)[3]["images"] - a[3]["images"]).abs().max() > 0.05
    with pytest.raises(ValueError, match="trajectory"):
        SyntheticDataset(2, (28, 42), trajectory="zoom")
    val = build_dataset("synthetic", split="val", num_views=2, image_size=(28, 42))
    train = build_dataset("synthetic", split="train", num_views=2, image_size=(28, 42))
    assert (val[0]["images"] - train[0]["images"]).abs().max() > 0.05
    with pytest.raises(ValueError, match="unknown dataset"):
        build_dataset("co4d", "/nowhere", num_views=2, image_size=(28, 42))


def test_synthetic_trajectory_options():
    """A list of modes mixes just those; a fixed baseline fixes the orbit's view spacing."""
    mixed = SyntheticDataset(2, (28, 42), trajectory=["pan", "dolly"], length=12)
    assert {mixed[i]["scene"].rsplit("-", 1)[1] for i in range(12)} == {"pan", "dolly"}
    item = SyntheticDataset(3, (28, 42), trajectory="orbit", baseline=(0.3, 0.3))[0]
    centres = camera_centers(item["extrinsics"].double())
    # Chords of one circle, 1 and 2 steps apart (similarity-invariant ratio): cos(theta / 2).
    ratio = (centres[2] - centres[0]).norm() / (centres[1] - centres[0]).norm()
    theta = 2 * math.acos(ratio.item() / 2)
    # chord = 0.3 x the distance to the target, which is 0.85-1.25 x the orbit radius here.
    assert 2 * math.asin(0.15 * 0.85) < theta < 2 * math.asin(0.15 * 1.25), theta
    with pytest.raises(ValueError, match="trajectory"):
        SyntheticDataset(2, (28, 42), trajectory=["orbit", "zoom"])
    for bad in [(0.0, 0.5), (0.5, 0.1), (-1, 1)]:
        with pytest.raises(ValueError, match="baseline"):
            SyntheticDataset(2, (28, 42), baseline=bad)


def test_baseline_draws_are_log_uniform_in_range():
    rng = np.random.default_rng(0)
    draws = np.array([draw_baseline(rng, (0.06, 0.6)) for _ in range(4000)])
    assert draws.min() >= 0.06 and draws.max() <= 0.6
    logs = np.log(draws)
    assert logs.mean() == pytest.approx(np.log(0.06 * 0.6) / 2, abs=0.03)  # log-midpoint
    assert logs.std() == pytest.approx(np.log(10) / math.sqrt(12), rel=0.05)  # log-uniform
    assert draw_baseline(rng, (0.3, 0.3)) == 0.3


@pytest.mark.parametrize("trajectory", ["orbit", "dolly", "truck", "random"])
def test_normalised_depth_scales_inversely_with_the_baseline(trajectory):
    """The same scene and first camera with twice the baseline: half the normalised depth of
    view 0 (exact where the path is straight, to the chord's curvature for orbit)."""
    rng_seed = 7
    depth = {}
    for b in (0.05, 0.1):
        rng = np.random.default_rng(rng_seed)
        extrinsics = trajectory_cameras(trajectory, 4, rng, baseline=(b, b))
        depth[b] = extrinsics
    # Identical first camera, so identical raw depth of view 0 ...
    np.testing.assert_allclose(depth[0.05][0], depth[0.1][0], atol=1e-12)
    # ... and the normalisation factor (mean distance of the other centres) doubles.
    factors = []
    for b in (0.05, 0.1):
        centres = camera_centers(torch.from_numpy(depth[b]))
        factors.append(float((centres[1:] - centres[:1]).norm(dim=-1).mean()))
    tolerance = 5e-3 if trajectory == "orbit" else 1e-9
    assert factors[1] / factors[0] == pytest.approx(2.0, rel=tolerance)


def test_synthetic_baseline_is_deterministic_and_varies_per_sample():
    a = SyntheticDataset(4, (28, 28), seed=3, trajectory="orbit", length=40)
    b = SyntheticDataset(4, (28, 28), seed=3, trajectory="orbit", length=40)
    torch.testing.assert_close(a[5]["extrinsics"], b[5]["extrinsics"])
    assert a[5]["scale"] == b[5]["scale"]
    varied = depth_scale_statistics(a, range(40))
    fixed = depth_scale_statistics(
        SyntheticDataset(4, (28, 28), seed=3, trajectory="orbit", baseline=(0.3, 0.3), length=40),
        range(40),
    )
    # log-uniform over 20x has std ln(20) / sqrt(12) = 0.86; a fixed step leaves the scene's
    # own spread only.
    assert varied["log_spread"] > 0.45 and fixed["log_spread"] < 0.3, (varied, fixed)
    assert varied["log_spread"] > 2 * fixed["log_spread"]
    # The statistic is the spread of -log(mean normalised depth), by hand:
    logs = [-math.log(float(a[i]["depths"][a[i]["valid"]].double().mean())) for i in range(40)]
    assert varied["log_spread"] == pytest.approx(np.std(logs, ddof=1), rel=1e-9)
    assert varied["mean_depth_l1"] > fixed["mean_depth_l1"]
    assert varied["median_depth_l1"] <= varied["mean_depth_l1"] * 1.05
    # Knowing each sample's scale is worth much more where the baseline varies.
    assert (
        varied["scale_oracle_l1"] / varied["mean_depth_l1"]
        < fixed["scale_oracle_l1"] / (fixed["mean_depth_l1"])
    )
    # On an orbit the relative rotations tell the varied scale (the angle grows with the step);
    # with a fixed step there is little scale left for them to tell.
    assert varied["rotation_r2"] > 0.7 and varied["rotation_r2"] > fixed["rotation_r2"], varied
    assert varied["scale_oracle_l1"] < varied["rotation_fit_l1"] < varied["median_depth_l1"]


def test_a_truck_leaves_the_scale_to_the_images():
    """Under a truck no view turns, so the cameras' rotations explain none of the scale."""
    truck = SyntheticDataset(4, (28, 28), seed=3, trajectory="truck", length=12)
    assert mean_relative_rotation(truck[0]["extrinsics"]) < 1e-6
    stats = depth_scale_statistics(truck, range(12))
    assert stats["log_spread"] > 0.3 and stats["rotation_r2"] < 1e-6, stats
    # One constant for every sample: the geometric mean of the medians, near the median's L1.
    assert stats["rotation_fit_l1"] == pytest.approx(stats["median_depth_l1"], rel=0.1)


def test_mean_relative_rotation_by_hand():
    turn = torch.eye(4).repeat(3, 1, 1)
    for view, angle in ((1, 0.3), (2, 0.5)):  # about z and about x, against an identity view 0
        c, s = math.cos(angle), math.sin(angle)
        block = (
            [[c, -s, 0], [s, c, 0], [0, 0, 1]] if view == 1 else [[1, 0, 0], [0, c, -s], [0, s, c]]
        )
        turn[view, :3, :3] = torch.tensor(block)
    assert mean_relative_rotation(turn) == pytest.approx(0.4, abs=1e-6)
    # Relative to view 0, whatever the world frame: the same rig in another world frame.
    moved = turn @ torch.linalg.inv(turn[1])
    assert moved[0, :3, :3].diagonal().sum() < 3 - 1e-3  # view 0 is no longer the identity
    assert mean_relative_rotation(moved) == pytest.approx(0.4, abs=1e-6)


def test_synthetic_depth_is_planar_z():
    """A camera facing a wall of the room head-on sees a constant depth."""
    scene = SyntheticScene(np.random.default_rng(0), num_primitives=(0, 1))
    extrinsics = look_at(np.array([0.0, 0.0, 0.0]), np.array([1.0, 0.0, 0.0]))  # wall at x = 6
    k = np.array([[40.0, 0, 15.5], [0, 40.0, 11.5], [0, 0, 1]])  # narrow: the floor stays out
    _, depth = scene.render(extrinsics, k, (24, 32))
    np.testing.assert_allclose(depth, 6.0, rtol=1e-5)


def test_target_shape_is_vggt():
    assert target_shape(1.0) == (518, 518)
    assert target_shape(0.75) == (378, 518)  # floor(388.5 / 14) * 14
    assert target_shape(0.33) == (168, 518)
    with pytest.raises(ValueError):
        target_shape(0.0)


def test_crop_and_resize_keeps_geometry():
    """Unprojecting resized depth and projecting it back into the original view agrees."""
    item = SyntheticDataset(2, (90, 120), seed=3, trajectory="orbit")[0]
    image = (item["images"][0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    k = item["intrinsics"][0].double().numpy().copy()
    k[0, 2] += 7.0  # an off-centre principal point
    view = View(image, item["depths"][0].numpy(), k)
    out = crop_and_resize(view, (42, 70))
    assert out.image.shape == (42, 70, 3) and out.depth.shape == (42, 70)
    # Every pixel of the new view, lifted with its depth and new K, lands on the old pixel ray.
    d = torch.from_numpy(out.depth).double()
    eye = torch.eye(4, dtype=torch.float64)
    points = depth_to_world_points(d, eye, torch.from_numpy(out.intrinsics))
    uv, z = project(points.reshape(-1, 3), eye, torch.from_numpy(k))
    old = torch.from_numpy(view.depth).double()
    u, v = uv[:, 0].round().long(), uv[:, 1].round().long()
    torch.testing.assert_close(old[v, u], z, rtol=1e-6, atol=1e-6)  # nearest depth: exact values


def test_color_jitter_is_seeded_and_keeps_range():
    images = torch.rand(3, 3, 8, 8, generator=torch.Generator().manual_seed(0))
    jitter = ColorJitter(p=1.0)
    a = jitter(images, np.random.default_rng(1))
    b = jitter(images, np.random.default_rng(1))
    torch.testing.assert_close(a, b)
    assert a.min() >= 0 and a.max() <= 1 and (a - images).abs().max() > 1e-3
    shared = ColorJitter(p=1.0, p_gray=0.0, p_shared=1.0)(
        images[:1].expand(3, -1, -1, -1), np.random.default_rng(2)
    )
    torch.testing.assert_close(shared[0], shared[2])


def test_frame_sampling_modes():
    rng = np.random.default_rng(0)
    ids = sample_random(30, 8, rng)
    assert len(set(ids.tolist())) == 8
    with pytest.raises(ValueError):  # never repeated frames
        sample_random(3, 5, rng)
    window = sample_window(100, 4, rng, expand_ratio=2)
    assert (np.abs(window - window[0]) <= 4).all()
    # Overlap mode: a ring of inward-looking cameras; each new view within 60 deg of a chosen one.
    angles = np.linspace(0, 2 * np.pi, 36, endpoint=False)
    cams = np.stack(
        [look_at(np.array([3 * np.cos(a), 3 * np.sin(a), 0.0]), np.zeros(3)) for a in angles]
    )
    for seed in range(5):
        chosen = sample_overlap(cams, 6, np.random.default_rng(seed))
        axes = cams[chosen, 2, :3]
        for i in range(1, 6):
            best = max(float(axes[i] @ axes[j]) for j in range(i))
            assert best >= np.cos(np.deg2rad(60)) - 1e-9
    np.testing.assert_array_equal(sample_overlap(cams, 6, np.random.default_rng(3)),
                                  sample_overlap(cams, 6, np.random.default_rng(3)))  # fmt: skip


def test_synthetic_endless_stream():
    endless = SyntheticDataset(2, (28, 42), seed=1, length=None)
    assert len(endless) == 2**62
    far = endless[2**62 - 1]
    assert far["images"].shape == (2, 3, 28, 42)
    with pytest.raises(IndexError):
        endless[2**62]


def test_the_normalisation_reading_reaches_the_data():
    """data.centres=all: the mean over all S centres (frame 0's zero included), so with 4 views
    every normalised length is 4/3 of the default reading's; the config key reaches the sets."""
    from mvdepth.config import compose
    from mvdepth.data.synthetic import SyntheticDataset
    from mvdepth.validation import build_val_sets

    def item(centres):
        return SyntheticDataset(4, (28, 28), trajectory="orbit", length=1, centres=centres)[0]

    others, every = item("others"), item("all")
    torch.testing.assert_close(every["depths"], others["depths"] * 4 / 3)
    assert every["scale"] == pytest.approx(others["scale"] * 3 / 4)
    ((dataset, _),) = build_val_sets(compose(["data.centres=all"]), items=1).values()
    assert dataset.centres == "all"


def test_mean_layout_is_the_shape_a_camera_blind_model_can_learn():
    """One sample's own layout times its own scale is that sample; the layout of other orbits
    beats a flat map at the exact scale, and times the rotation line's scale it is a predictor
    that never looks at the images."""
    one = SyntheticDataset(4, (28, 28), seed=3, trajectory="orbit", length=1)
    own = mean_layout(one, [0])
    item = one[0]
    valid = item["valid"] & (item["depths"] > 0)
    assert own[valid].median() == pytest.approx(1.0, abs=0.05)
    assert depth_scale_statistics(one, [0], layout=own)["layout_oracle_l1"] < 1e-5

    training = SyntheticDataset(4, (28, 28), seed=0, trajectory="orbit", length=40)
    layout = mean_layout(training, range(40))
    assert layout.shape == (4, 28, 28) and torch.isfinite(layout).all()
    scenes = SyntheticDataset(4, (28, 28), seed=3, trajectory="orbit", length=30)
    stats = depth_scale_statistics(scenes, range(30), layout=layout)
    assert stats["layout_oracle_l1"] < 0.95 * stats["scale_oracle_l1"], stats
    assert stats["layout_rotation_l1"] < stats["rotation_fit_l1"], stats
    assert "layout_oracle_l1" not in depth_scale_statistics(scenes, range(3))
    # By hand: ratios to each item's median (torch's lower median of an even count), the
    # median over the items that see a pixel, 1 where none does.
    items = [
        {"depths": torch.tensor([[[2.0, 4.0, 5.0]]]), "valid": torch.tensor([[[1, 0, 0]]]).bool()},
        {"depths": torch.tensor([[[1.0, 3.0, 5.0]]]), "valid": torch.tensor([[[1, 1, 0]]]).bool()},
    ]
    torch.testing.assert_close(mean_layout(items, [0, 1]), torch.tensor([[[1.0, 3.0, 1.0]]]))
