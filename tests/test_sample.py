"""tools/export_sample.py --colmap (a posed project with its true depth) and what
mvdepth-predict does with it: --depth-gt, the step of a run's weights, --max-views beyond the
run's, list files kept anywhere, and the cap on the cloud's points."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import test_export
import test_predict_safety
import trimesh

from mvdepth.data import build_dataset
from mvdepth.export import cli as predict_cli
from mvdepth.export.cameras import read_cameras
from mvdepth.export.pointcloud import PointCloud, thin_cloud
from mvdepth.export.predict import (
    PredictInputError,
    Prediction,
    choose_images,
    depth_errors,
    depth_gt_files,
    load_posed_views,
)

tiny_run, no_model = test_export.tiny_run, test_predict_safety.no_model
one_error_line, surface_distance = test_predict_safety.one_error_line, test_export.surface_distance
SIZE, VIEWS = (84, 112), 3
NAMES = [f"view_{i:03d}.png" for i in range(VIEWS)]


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """``tools/export_sample.py --colmap``: 3 views of the synthetic test scene 0 at 84x112."""
    root = tmp_path_factory.mktemp("sample") / "project"
    command = [
        sys.executable, str(test_export.ROOT / "tools" / "export_sample.py"), "--colmap",
        str(root), "--views", str(VIEWS), "--size", *map(str, SIZE),
    ]  # fmt: skip
    out = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "COLMAP model" in out.stdout
    return root


def scene():
    """The geometry behind the sample (as the tool builds the dataset: the held-out test split,
    not the val split training validates on)."""
    return build_dataset("synthetic", None, "test", num_views=VIEWS, image_size=SIZE).scene(0)


def unproject(camera, depth: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """World points of ``pixels (N, 2)`` (row, column) at their ``depth``."""
    v, u = pixels.T
    z = depth[v, u].astype(np.float64)
    rays = np.linalg.inv(camera.intrinsics) @ np.stack([u, v, np.ones_like(u)]).astype(float)
    local = rays * z
    rotation, translation = camera.extrinsics[:3, :3], camera.extrinsics[:3, 3]
    return (rotation.T @ (local - translation[:, None])).T


def test_the_sample_is_a_colmap_project_with_its_true_depth(sample):
    import pycolmap

    reconstruction = pycolmap.Reconstruction(str(sample / "sparse" / "0"))
    assert reconstruction.num_images() == VIEWS and reconstruction.num_points3D() > 1000
    images = {image.name: image for image in reconstruction.images.values()}
    assert sorted(images) == NAMES == sorted(p.name for p in (sample / "images").iterdir())
    for name, image in images.items():
        camera = reconstruction.cameras[image.camera_id]
        assert (camera.height, camera.width) == SIZE
        assert cv2.imread(str(sample / "images" / name)).shape == (*SIZE, 3)
        depth = np.load(sample / "depth" / f"{name}.npy")
        assert depth.dtype == np.float32 and depth.shape == SIZE
        assert (depth >= 0).all() and (depth > 0).mean() > 0.5
    # The points3D lie on the scene's surfaces.
    surfaces = scene()
    xyz = np.array([p.xyz for p in reconstruction.points3D.values()])
    assert np.median(surface_distance(surfaces, xyz)) < 2e-3
    # Depth unprojected through the cameras (as mvdepth reads them) lands on the surfaces and
    # agrees with the other view's depth where it projects.
    cameras = {c.name: c for c in read_cameras(sample / "sparse" / "0")}
    rng = np.random.default_rng(0)
    depth0 = np.load(sample / "depth" / f"{NAMES[0]}.npy")
    valid = np.argwhere(depth0 > 0)
    pixels = valid[rng.choice(len(valid), 200, replace=False)]
    points = unproject(cameras[NAMES[0]], depth0, pixels)
    assert np.percentile(surface_distance(surfaces, points), 95) < 5e-3
    other, depth1 = cameras[NAMES[1]], np.load(sample / "depth" / f"{NAMES[1]}.npy")
    local = (other.extrinsics[:3, :3] @ points.T).T + other.extrinsics[:3, 3]
    uv = (other.intrinsics @ local.T).T
    u, v = np.round(uv[:, 0] / uv[:, 2]).astype(int), np.round(uv[:, 1] / uv[:, 2]).astype(int)
    inside = (u >= 0) & (u < SIZE[1]) & (v >= 0) & (v < SIZE[0]) & (local[:, 2] > 0)
    assert inside.sum() > 50
    seen = depth1[v[inside], u[inside]]
    agree = np.abs(seen - local[inside, 2]) < 0.02 * local[inside, 2]
    assert agree.mean() > 0.8, agree.mean()


def test_depth_errors_of_a_scaled_prediction(sample):
    chosen = choose_images(sample / "sparse" / "0", sample / "images")
    files = depth_gt_files(sample / "depth", chosen)
    views = load_posed_views(sample / "sparse" / "0", sample / "images")
    truth = [np.load(files[v.name]) for v in views]
    doubled = [np.where(gt > 0, 2 * gt, 5.0).astype(np.float32) for gt in truth]
    result = depth_errors(
        Prediction(NAMES, doubled, [np.ones(SIZE, np.float32)] * VIEWS, views), files
    )
    overall = result["overall"]
    assert result["scale"] == pytest.approx(0.5)
    assert overall["abs_rel"] == pytest.approx(1.0) and overall["abs_rel_aligned"] < 1e-6
    valid = np.concatenate([gt[gt > 0] for gt in truth])
    assert overall["pixels"] == valid.size and overall["mae"] == pytest.approx(valid.mean())
    assert result["views"][NAMES[1]]["pixels"] == int((truth[1] > 0).sum())


def test_predict_with_depth_gt_and_a_point_cap(sample, tiny_run, tmp_path, capsys):
    out = tmp_path / "pred"
    predict_cli.main([
        str(tiny_run), "--images", str(sample / "images"), "--cameras", str(sample / "sparse/0"),
        "--out", str(out), "--width", "56", "--depth-gt", str(sample / "depth"),
        "--max-points", "1000", "--confidence-percentile", "0",
    ])  # fmt: skip
    printed = capsys.readouterr().out
    record = json.loads((out / "prediction.json").read_text())
    assert record["confidence_percentile"] == 0  # where mvdepth-view's slider starts
    errors = record["depth_error"]
    assert errors["ground_truth"] == str((sample / "depth").resolve())
    assert sorted(errors["views"]) == NAMES
    # The recorded errors are those of the written depth against the truth.
    predicted, truth = [], []
    for name in NAMES:
        gt, depth = (
            np.load(sample / "depth" / f"{name}.npy"),
            np.load(out / "depth" / f"{name}.npy"),
        )
        predicted.append(depth[gt > 0]), truth.append(gt[gt > 0])
        view = errors["views"][name]
        assert view["mae"] == pytest.approx(np.abs(depth - gt)[gt > 0].mean(), rel=1e-5)
        assert f"{name}: MAE {view['mae']:.4g}, AbsRel {view['abs_rel']:.4f}" in printed
    predicted, truth = np.concatenate(predicted), np.concatenate(truth)
    scale = np.median(truth) / np.median(predicted)
    assert errors["scale"] == pytest.approx(scale, rel=1e-5)
    aligned = np.abs(predicted * scale - truth) / truth
    assert errors["overall"]["abs_rel_aligned"] == pytest.approx(aligned.mean(), rel=1e-5)
    assert "all views: MAE" in printed and "median-aligned" in printed
    # --max-points: 1000 of all 3 x 84 x 112 points, the same ones every time.
    assert f"wrote 1,000 of {VIEWS * SIZE[0] * SIZE[1]:,} points" in printed
    assert len(trimesh.load(out / "cloud.ply").vertices) == 1000
    assert record["step"] is None  # a bare model.safetensors: no run to take it from


def test_bad_depth_gt_is_one_line_before_the_model_loads(sample, tmp_path, capsys, no_model):
    args = ["run", "--images", str(sample / "images"), "--cameras", str(sample / "sparse" / "0")]
    gt = tmp_path / "gt"
    gt.mkdir()
    for name in NAMES[:2]:
        (gt / f"{name}.npy").write_bytes((sample / "depth" / f"{name}.npy").read_bytes())
    line = one_error_line(capsys, [*args, "--out", str(tmp_path / "o"), "--depth-gt", str(gt)])
    assert "no ground truth" in line and f"{NAMES[2]}.npy" in line
    np.save(gt / f"{NAMES[2]}.npy", np.zeros((10, 20), np.float32))
    line = one_error_line(capsys, [*args, "--out", str(tmp_path / "o"), "--depth-gt", str(gt)])
    assert f"{NAMES[2]}.npy is 20x10 but image {NAMES[2]} is 112x84" in line
    assert not (tmp_path / "o").exists()


def test_step_of_a_run_and_max_views_beyond_the_run(sample, finished_run, tmp_path, capsys):
    """A finished run's model.safetensors has the step of its newest checkpoint (2); 3 views
    per forward warn for a run that trained with at most 2."""
    predict_cli.main([
        str(finished_run), "--images", str(sample / "images"), "--cameras",
        str(sample / "sparse" / "0"), "--out", str(tmp_path / "p"), "--max-views", "3",
    ])  # fmt: skip
    record = json.loads((tmp_path / "p" / "prediction.json").read_text())
    assert record["weights"].endswith("model.safetensors") and record["step"] == 2
    err = capsys.readouterr().err
    assert "mvdepth-predict: warning: --max-views 3 is above the most views" in err
    assert "(2, data.views)" in err


def test_a_list_file_kept_anywhere_names_images_as_the_cameras_do(sample, tmp_path):
    cameras = sample / "sparse" / "0"
    listing = tmp_path / "elsewhere" / "list.txt"
    listing.parent.mkdir()
    listing.write_text(f"{NAMES[2]}\n{NAMES[0]}\n")
    chosen = choose_images(cameras, listing)
    assert [name for name, _, _ in chosen] == [NAMES[0], NAMES[2]]
    assert [path for _, path, _ in chosen] == [
        sample / "images" / NAMES[0],
        sample / "images" / NAMES[2],
    ]
    # Beside the list file first.
    cv2.imwrite(str(listing.parent / NAMES[0]), cv2.imread(str(sample / "images" / NAMES[0])))
    assert choose_images(cameras, listing)[0][1] == listing.parent / NAMES[0]
    listing.write_text("view_009.png\n")
    with pytest.raises(PredictInputError) as error:
        choose_images(cameras, listing)
    assert str(listing.parent) in str(error.value) and str(sample / "images") in str(error.value)
    assert "view_009.png" in str(error.value)


def test_thin_cloud_keeps_a_fixed_random_subset():
    cloud = PointCloud(np.arange(30, dtype=np.float32).reshape(10, 3), np.zeros((10, 3), np.uint8))
    thinned = thin_cloud(cloud, 4)
    assert len(thinned) == 4 and np.array_equal(thinned.points, thin_cloud(cloud, 4).points)
    assert (np.diff(thinned.points[:, 0]) > 0).all()  # in the cloud's order
    assert thin_cloud(cloud, 0) is cloud and thin_cloud(cloud, 10) is cloud
    help_text = subprocess.run(
        [sys.executable, "-m", "mvdepth.export.cli", "--help"], capture_output=True, text=True
    ).stdout
    help_text = " ".join(help_text.split())
    assert "--max-points" in help_text and "default 200,000; 0: no cap" in help_text
    assert "<project>/images" in help_text and "--depth-gt" in help_text


def test_the_sample_can_follow_one_trajectory(tmp_path):
    """--trajectory picks the synthetic camera path (the quick start's sample is an orbit, as
    its training scenes are); another dataset refuses it in one line."""
    tool = str(test_export.ROOT / "tools" / "export_sample.py")
    common = ["--views", "2", "--size", "28", "42", "--trajectory", "orbit"]
    out = subprocess.run(
        [sys.executable, tool, "--colmap", str(tmp_path / "orbit"), *common],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    expected = build_dataset(
        "synthetic", None, "test", num_views=2, image_size=(28, 42), trajectory="orbit"
    )[0]
    assert out.stdout.startswith(f"{expected['scene']}:") and expected["scene"].endswith("-orbit")
    depth = np.load(tmp_path / "orbit" / "depth" / "view_000.png.npy")
    truth = expected["depths"][0].numpy() * expected["scale"]
    assert np.allclose(depth[depth > 0], truth[depth > 0], rtol=1e-5)
    refused = subprocess.run(
        [sys.executable, tool, "--dataset", "co3d", "--root", str(tmp_path), "--colmap",
         str(tmp_path / "x"), "--trajectory", "orbit"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert refused.returncode == 2 and "--trajectory is for --dataset synthetic" in refused.stderr
    assert not (tmp_path / "x").exists()
