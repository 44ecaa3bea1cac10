"""Point-cloud export and mvdepth-predict: clouds land on the true surfaces, files are whole."""

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch
import trimesh
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from mvdepth.config import CONFIG_DIR
from mvdepth.data.synthetic import SyntheticDataset
from mvdepth.data.transforms import target_shape
from mvdepth.export import (
    EmptyCloudError,
    PointCloud,
    PredictInputError,
    cloud_from_depth,
    export_cloud,
    filter_confidence,
    load_posed_views,
    predict_depth,
    render_preview,
    sample_cloud,
    write_prediction,
)
from mvdepth.export import cli as predict_cli
from mvdepth.geometry import denormalize_extrinsics, normalize_scene
from mvdepth.geometry.conventions import matrix_to_quaternion
from mvdepth.runs import seeded_model
from mvdepth.utils.io import save_safetensors_atomic

SIZE = (84, 112)
ROOT = Path(__file__).parents[1]


def surface_distance(scene, points: np.ndarray) -> np.ndarray:
    query = o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))
    return scene.raycaster.compute_distance(query).numpy()


@pytest.fixture(scope="module")
def posed_scene(tmp_path_factory):
    """A synthetic scene written as images + a COLMAP text model in its own world frame."""
    root = tmp_path_factory.mktemp("posed")
    dataset = SyntheticDataset(3, SIZE, seed=4, trajectory="orbit", length=1)
    item = dataset[0]
    world = denormalize_extrinsics(
        item["extrinsics"].double(), item["reference_extrinsics"], item["scale"]
    )
    (root / "images").mkdir()
    (root / "sparse").mkdir()
    cameras, images = [], []
    for i in range(3):
        rgb = (item["images"][i].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
        cv2.imwrite(str(root / "images" / f"view_{i}.png"), rgb[..., ::-1])
        fx, fy = item["intrinsics"][i, 0, 0].item(), item["intrinsics"][i, 1, 1].item()
        cx, cy = item["intrinsics"][i, 0, 2].item(), item["intrinsics"][i, 1, 2].item()
        # COLMAP puts the top-left pixel centre at (0.5, 0.5).
        cameras.append(f"{i + 1} PINHOLE {SIZE[1]} {SIZE[0]} {fx} {fy} {cx + 0.5} {cy + 0.5}")
        q = matrix_to_quaternion(world[i, :3, :3].numpy())[0]
        t = world[i, :3, 3].numpy()
        images.append(
            f"{i + 1} {' '.join(map(str, q))} {' '.join(map(str, t))} {i + 1} view_{i}.png\n"
        )
    (root / "sparse" / "cameras.txt").write_text("# cameras\n" + "\n".join(cameras) + "\n")
    (root / "sparse" / "images.txt").write_text("# images\n" + "\n".join(images))
    return root, dataset, item, world


def test_ground_truth_cloud_lies_on_the_scene_surfaces(posed_scene, tmp_path):
    _, dataset, item, world = posed_scene
    scene = dataset.scene(0)
    cloud = sample_cloud(item)
    assert len(cloud) == int(item["valid"].sum())
    distance = surface_distance(scene, cloud.points)
    assert distance.max() < 2e-3, distance.max()
    # The normalised frame is not the world frame: there the points are off the surfaces.
    normalised = cloud_from_depth(
        item["depths"], item["extrinsics"], item["intrinsics"], item["images"]
    )
    assert np.median(surface_distance(scene, normalised.points)) > 0.05
    paths = export_cloud(
        cloud, tmp_path, extrinsics=world, intrinsics=item["intrinsics"], image_sizes=[SIZE] * 3
    )
    ply = trimesh.load(paths["ply"])
    assert len(ply.vertices) == len(cloud) and np.allclose(ply.vertices, cloud.points, atol=1e-5)
    assert (np.asarray(ply.colors)[:, :3] == cloud.colors).all()
    glb = trimesh.load(paths["glb"])
    kinds = sorted(type(g).__name__ for g in glb.geometry.values())
    assert kinds == ["Path3D"] * 3 + ["PointCloud"]
    # glTF is Y-up: the GLB holds (x, -y, -z) of the world (OpenCV axes), the PLY the world.
    flip = np.array([1.0, -1.0, -1.0])
    glb_points = glb.geometry["cloud"].vertices
    assert np.allclose(np.sort(glb_points[:, 0]), np.sort(cloud.points[:, 0]), atol=1e-5)
    assert np.allclose(np.sort(glb_points[:, 1]), np.sort(-cloud.points[:, 1]), atol=1e-5)
    frustum = glb.geometry["camera_000"]
    apex = -world[0, :3, :3].T.numpy() @ world[0, :3, 3].numpy()
    assert np.abs(frustum.vertices - apex * flip).sum(axis=1).min() < 1e-4  # from the centre
    # The preview: a title band above each panel (not over the points), frusta drawn in.
    preview = cv2.imread(str(paths["preview"]))
    assert preview.shape == (390, 964, 3) and (preview[30:] < 250).any(axis=2).mean() > 0.2
    assert (preview[:30, :480] == 245).all(axis=2).mean() > 0.9  # the band: text on plain grey
    without = render_preview(cloud, tmp_path / "plain.png", world)
    framed = cv2.imread(str(without))
    colour = lambda im: ((im.max(-1).astype(int) - im.min(-1)) > 100).sum()  # noqa: E731
    assert colour(preview) > colour(framed)  # the frusta add coloured lines
    down = export_cloud(cloud, tmp_path / "voxel", voxel_size=0.2)
    assert 0 < len(trimesh.load(down["ply"]).vertices) < len(cloud) / 4


class Oracle(torch.nn.Module):
    """Renders the true depth for the cameras it is given (normalised in, normalised out)."""

    def __init__(self, scene, world, scale):
        super().__init__()
        self.scene, self.world, self.scale = scene, world, scale
        self.calls = []

    def forward(self, images, extrinsics, intrinsics):
        size = tuple(images.shape[-2:])
        self.calls.append(size)
        cameras = denormalize_extrinsics(extrinsics[0].double(), self.world[0], self.scale)
        depth = [
            self.scene.render(e.numpy(), k.double().numpy(), size)[1]
            for e, k in zip(cameras, intrinsics[0], strict=True)
        ]
        depth = torch.from_numpy(np.stack(depth))[None] / self.scale
        return {"depth": depth, "depth_conf": torch.ones_like(depth)}


def test_predicted_cloud_is_back_in_the_input_world(posed_scene, tmp_path):
    """An oracle model at a lower resolution: resizing, K, normalisation and the COLMAP
    conventions must all be right for the cloud to land on the surfaces."""
    root, dataset, item, world = posed_scene
    views = load_posed_views(root / "sparse", root / "images")
    assert [v.name for v in views] == ["view_0.png", "view_1.png", "view_2.png"]
    np.testing.assert_allclose(views[1].extrinsics, world[1].numpy(), atol=1e-6)
    scale = float(1 / normalize_scene(world).scale)
    oracle = Oracle(dataset.scene(0), world, scale)
    prediction = predict_depth(oracle, views, width=56)
    assert oracle.calls == [target_shape(SIZE[0] / SIZE[1], 56)]
    assert prediction.depth[0].shape == SIZE and prediction.depth[0].dtype == np.float32
    paths = write_prediction(prediction, tmp_path, confidence_percentile=0)
    cloud = trimesh.load(paths["ply"]).vertices
    distance = surface_distance(dataset.scene(0), cloud)
    # Bilinear upsampling blends depths across occlusion edges; the rest lies on the surfaces.
    assert np.median(distance) < 5e-3 and np.percentile(distance, 80) < 0.03, np.percentile(
        distance, [50, 80]
    )
    depth = np.load(tmp_path / "depth" / "view_0.png.npy")  # the extension stays in the stem
    truth = item["depths"][0].numpy() * item["scale"]
    assert np.median(np.abs(depth - truth) / truth) < 0.01
    assert (tmp_path / "depth" / "view_0.png.png").is_file() and (
        tmp_path / "confidence" / "view_2.png.npy"
    ).is_file()


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("tiny")
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        cfg = compose(
            "train",
            overrides=[
                "experiment=demo",
                "model.backbone.embed_dim=32",
                "model.aggregator.embed_dim=32",
            ],
        )
    model = seeded_model(cfg)
    save_safetensors_atomic(model.state_dict(), run_dir / "model.safetensors")
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    return run_dir


def test_predict_command_on_a_colmap_model(posed_scene, tiny_run, tmp_path):
    root = posed_scene[0]
    out = tmp_path / "pred"
    predict_cli.main([
        str(tiny_run), "--images", str(root / "images"), "--cameras", str(root / "sparse"),
        "--out", str(out), "--width", "56", "--confidence-percentile", "50",
    ])  # fmt: skip
    depth = np.load(out / "depth" / "view_1.png.npy")
    assert depth.shape == SIZE and depth.dtype == np.float32 and (depth > 0).all()
    colored = cv2.imread(str(out / "depth" / "view_1.png.png"))
    assert colored.shape == (*SIZE, 3)
    points = trimesh.load(out / "cloud.ply").vertices
    assert abs(len(points) - 3 * SIZE[0] * SIZE[1] / 2) <= 3 * SIZE[0] * SIZE[1] * 0.02
    assert len(trimesh.load(out / "cloud.glb").geometry) == 4
    assert (out / "cloud_preview.png").stat().st_size > 5_000


def test_bad_inputs(posed_scene, tiny_run, tmp_path, capsys):
    root = posed_scene[0]
    images = tmp_path / "images"
    images.mkdir()
    for name in ("view_0.png", "view_1.png", "view_2.png", "extra.png"):
        (images / name).write_bytes((root / "images" / "view_0.png").read_bytes())
    with pytest.raises(PredictInputError, match="have no camera.*extra.png"):
        load_posed_views(root / "sparse", images)
    (images / "extra.png").unlink()
    (images / "view_2.png").unlink()
    # A subset of the cameras' images is fine (a few photos of a large model).
    assert [v.name for v in load_posed_views(root / "sparse", images)] == [
        "view_0.png",
        "view_1.png",
    ]
    # A list file: names as the camera file has them, relative to the list's folder.
    listing = root / "images" / "chosen.txt"
    listing.write_text("# two of three\nview_2.png\n\nview_0.png\n")
    assert [v.name for v in load_posed_views(root / "sparse", listing)] == [
        "view_0.png",
        "view_2.png",
    ]
    listing.write_text("view_0.png\nview_9.png\n")
    with pytest.raises(PredictInputError, match="listed in .* are not under.*view_9.png"):
        load_posed_views(root / "sparse", listing)
    listing.unlink()
    # A 16-bit or a truncated image is named, not a traceback.
    deep = cv2.imread(str(root / "images" / "view_0.png")).astype(np.uint16) * 257
    cv2.imwrite(str(images / "view_1.png"), deep)
    with pytest.raises(PredictInputError, match="view_1.png is uint16, expected 8-bit"):
        load_posed_views(root / "sparse", images)
    data = (root / "images" / "view_1.png").read_bytes()
    (images / "view_1.png").write_bytes(data[: len(data) // 2])
    with pytest.raises(PredictInputError, match="view_1.png"):
        load_posed_views(root / "sparse", images)
    (images / "view_1.png").write_bytes(data)
    small = cv2.resize(cv2.imread(str(root / "images" / "view_0.png")), (56, 42))
    cv2.imwrite(str(images / "view_2.png"), small)
    with pytest.raises(PredictInputError, match="view_2.png is 56x42 but its camera"):
        load_posed_views(root / "sparse", images)
    fisheye = tmp_path / "fisheye"
    fisheye.mkdir()
    (fisheye / "images.txt").write_text((root / "sparse" / "images.txt").read_text())
    (fisheye / "cameras.txt").write_text(
        "\n".join(f"{i} OPENCV_FISHEYE 112 84 50 50 56 42 0.1 0 0 0" for i in (1, 2, 3)) + "\n"
    )
    with pytest.raises(SystemExit) as stopped:
        predict_cli.main(
            [
                str(tiny_run),
                "--images",
                str(root / "images"),
                "--cameras",
                str(fisheye),
                "--out",
                str(tmp_path / "o"),
            ]
        )
    assert stopped.value.code == 2 and "fisheye" in capsys.readouterr().err
    views = load_posed_views(root / "sparse", root / "images")
    for view in views:
        view.extrinsics = views[0].extrinsics
    with pytest.raises(PredictInputError, match="coincide"):
        predict_depth(torch.nn.Identity(), views, width=56)  # a pure rotation
    with pytest.raises(PredictInputError, match="a single view"):
        predict_depth(torch.nn.Identity(), views[:1], width=56)
    cloud = PointCloud(
        np.zeros((3, 3), np.float32), np.zeros((3, 3), np.uint8), np.full(3, np.nan, np.float32)
    )
    with pytest.raises(EmptyCloudError, match="empty"):
        filter_confidence(cloud, 30)
    with pytest.raises(EmptyCloudError, match="empty"):
        export_cloud(cloud.subset(np.zeros(3, bool)), tmp_path / "none")


def test_export_sample_tool(tmp_path):
    command = [
        sys.executable, str(ROOT / "tools" / "export_sample.py"), "--dataset", "synthetic",
        "--views", "2", "--size", "28", "42", "--out", str(tmp_path),
    ]  # fmt: skip
    out = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert len(trimesh.load(tmp_path / "synthetic-0.ply").vertices) == 2 * 28 * 42
    assert (tmp_path / "synthetic-0_preview.png").is_file() and "synthetic-" in out.stdout


def test_predict_reads_its_defaults_from_the_run(posed_scene, tiny_run, tmp_path, capsys):
    """No --width: the training width (112 for experiment=demo); a width 4x off warns; the
    run's weights load without the random-backbone warning; overrides go through the run's
    config (pe=none); prediction.json names what was used; bad arguments stop before loading."""
    import json
    import warnings

    root = posed_scene[0]
    args = ["--images", str(root / "images"), "--cameras", str(root / "sparse")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the backbone warning would fail here
        predict_cli.main([str(tiny_run), *args, "--out", str(tmp_path / "a")])
    record = json.loads((tmp_path / "a" / "prediction.json").read_text())
    assert record["width"] == 112 and record["input_size"] == [84, 112]
    assert record["weights"] == str((tiny_run / "model.safetensors").resolve())
    assert record["views"] == ["view_0.png", "view_1.png", "view_2.png"]
    assert record["pe"] == "dppe_dual" and record["cameras"] == str((root / "sparse").resolve())
    assert "warning" not in capsys.readouterr().err
    predict_cli.main(
        [str(tiny_run), *args, "--out", str(tmp_path / "b"), "--width", "28", "pe=none"]
    )
    assert (
        "--width 28 is 4.0x off the width this model was trained at (112" in capsys.readouterr().err
    )
    record = json.loads((tmp_path / "b" / "prediction.json").read_text())
    assert record["width"] == 28 and record["pe"] == "none"
    for bad, message in (
        (["--width", "0"], "multiple of 14"),
        (["--confidence-percentile", "100"], "confidence-percentile"),
        (["--voxel-size", "-1"], "voxel-size"),
        (["pe=bogus"], "pe/bogus"),
        (["pe.name=bogus"], "renames the encoding without changing it"),
        (["pe.nmae=rope"], "has no 'pe.nmae'"),
    ):
        with pytest.raises(SystemExit) as stopped:
            predict_cli.main([str(tiny_run), *args, "--out", str(tmp_path / "c"), *bad])
        assert message in f"{stopped.value.code} {capsys.readouterr().err}"
        assert not (tmp_path / "c").exists()  # stopped before any output


def test_predict_warns_outside_the_trained_aspects():
    from mvdepth.config import compose
    from mvdepth.export.predict import PosedView, aspect_warning

    cfg = compose(["experiment=demo"])  # data.aspects [0.5, 1.0]

    def views(height, width):
        return [PosedView("a.png", np.zeros((height, width, 3), np.uint8), np.eye(4), np.eye(3))]

    assert (
        aspect_warning(cfg, views(84, 112)) is None and aspect_warning(cfg, views(56, 112)) is None
    )
    assert "aspect (height / width) 1.50 is outside" in aspect_warning(cfg, views(168, 112))


def test_contact_sheet_shows_each_panel_with_its_scale(tmp_path):
    """image | depth (colour bar in units) | confidence | error vs ground truth: four panels,
    each drawn (not blank); without confidence and truth only two."""
    from mvdepth.export.predict import contact_sheet

    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (42, 56, 3), dtype=np.uint8)
    depth = np.linspace(1, 3, 42 * 56, dtype=np.float32).reshape(42, 56)
    truth = depth + 0.1
    full = cv2.imread(str(contact_sheet(tmp_path / "a.png", image, depth, depth, truth, "m")))
    small = cv2.imread(str(contact_sheet(tmp_path / "b.png", image, depth)))
    assert full.shape[1] > 1.8 * small.shape[1]
    colourful = lambda im: ((im.max(-1).astype(int) - im.min(-1)) > 60).mean()  # noqa: E731
    assert colourful(full) > 0.15 and colourful(small) > 0.15


class GroupOracle(torch.nn.Module):
    """The true depth for any group of views: it finds which views it was given (by their
    pixels) and undoes that group's own normalisation."""

    def __init__(self, scene, views, size):
        super().__init__()
        self.scene, self.views, self.size, self.calls = scene, views, size, []
        self.pixels = torch.stack([self._pixels(v.image) for v in views])

    def _pixels(self, image):
        small = cv2.resize(image, self.size[::-1], interpolation=cv2.INTER_AREA)
        return torch.from_numpy(small).float().div(255).permute(2, 0, 1)

    def forward(self, images, extrinsics, intrinsics):
        which = [int((self.pixels - x).abs().mean((1, 2, 3)).argmin()) for x in images[0]]
        self.calls.append(which)
        world = torch.from_numpy(np.stack([self.views[i].extrinsics for i in which]))
        scale = float(1 / normalize_scene(world).scale)
        cameras = denormalize_extrinsics(extrinsics[0].double(), world[0], scale)
        depth = [
            self.scene.render(e.numpy(), k.double().numpy(), tuple(images.shape[-2:]))[1]
            for e, k in zip(cameras, intrinsics[0], strict=True)
        ]
        depth = torch.from_numpy(np.stack(depth))[None] / scale
        return {"depth": depth, "depth_conf": torch.ones_like(depth)}


def test_views_are_predicted_in_groups_of_nearby_cameras_and_fused(posed_scene):
    from mvdepth.export.predict import PosedView, view_groups

    root, dataset, _, _ = posed_scene
    views = load_posed_views(root / "sparse", root / "images")
    size = target_shape(SIZE[0] / SIZE[1], 56)
    oracle = GroupOracle(dataset.scene(0), views, size)
    together = predict_depth(oracle, views, width=56)
    grouped = predict_depth(oracle, views, width=56, max_views=2)
    assert len(oracle.calls) == 1 + 2 and all(len(c) == 2 for c in oracle.calls[1:])
    assert set().union(*map(set, oracle.calls[1:])) == {0, 1, 2}
    for a, b in zip(together.depth, grouped.depth, strict=True):
        valid = np.isfinite(a) & (a > 0)
        np.testing.assert_allclose(b[valid], a[valid], rtol=1e-4)
    # Groups are each first uncovered view with its nearest cameras (centres on a line here).
    line = [
        PosedView(f"{i}", np.zeros((4, 4, 3), np.uint8), np.eye(4), np.eye(3)) for i in range(6)
    ]
    for i, view in enumerate(line):
        view.extrinsics[0, 3] = -float(i) if i < 3 else -float(10 + i)  # two clusters
    groups = view_groups(line, 3)
    assert groups[0] == [0, 1, 2] and sorted(set().union(*map(set, groups))) == list(range(6))
    assert all(len(g) == 3 for g in groups) and [3, 4, 5] in [sorted(g) for g in groups]


def colmap_points(root, item, world, per_view=40):
    """points3D.txt and POINTS2D lines from the true depth: each view observes some of its own
    pixels' surface points (COLMAP pixel convention: top-left centre at (0.5, 0.5))."""
    from mvdepth.geometry import depth_to_world_points

    points = depth_to_world_points(
        item["depths"].double() * item["scale"], world, item["intrinsics"].double()
    )
    rng = np.random.default_rng(0)
    lines, per_image, point_id = [], [], 1
    for i in range(len(world)):
        valid = np.argwhere(item["valid"][i].numpy())
        chosen = valid[rng.choice(len(valid), per_view, replace=False)]
        triples = []
        for v, u in chosen:
            x, y, z = points[i, v, u].tolist()
            lines.append(f"{point_id} {x} {y} {z} 128 128 128 0.5 {i + 1} {len(triples) // 3}")
            triples += [f"{u + 0.5}", f"{v + 0.5}", f"{point_id}"]
            point_id += 1
        per_image.append(" ".join(triples))
    return lines, per_image


def test_cameras_are_checked_against_the_colmap_points(posed_scene, tiny_run, tmp_path, capsys):
    """With points3D: right cameras pass (all in front, ~0 px); quaternions written x, y, z, w
    (a common mistake) stop the prediction with what is wrong and how to override."""
    import shutil

    from mvdepth.export.predict import check_colmap_cameras

    root, _, item, world = posed_scene
    model = tmp_path / "sparse"
    shutil.copytree(root / "sparse", model)
    points, per_image = colmap_points(root, item, world)
    (model / "points3D.txt").write_text("# points\n" + "\n".join(points) + "\n")
    image_lines = [
        line for line in (root / "sparse" / "images.txt").read_text().splitlines()[1:] if line
    ]
    (model / "images.txt").write_text(
        "# images\n" + "".join(f"{line}\n{per_image[i]}\n" for i, line in enumerate(image_lines))
    )
    views = load_posed_views(model, root / "images")
    check = check_colmap_cameras(model, views)
    assert check.count == 3 * 40 and check.in_front == 1.0 and check.reprojection_px < 0.05
    assert check_colmap_cameras(root / "sparse", views) is None  # no points3D: no check here
    # The same model with each quaternion written x, y, z, w.
    swapped = []
    for line in image_lines:
        fields = line.split()
        fields[1:5] = [*fields[2:5], fields[1]]
        swapped.append(" ".join(fields))
    (model / "images.txt").write_text(
        "# images\n" + "".join(f"{line}\n{per_image[i]}\n" for i, line in enumerate(swapped))
    )
    bad = check_colmap_cameras(model, load_posed_views(model, root / "images"))
    assert not bad.ok and "x, y, z, w" in bad.problem()
    args = [str(tiny_run), "--images", str(root / "images"), "--cameras", str(model)]
    with pytest.raises(SystemExit) as stopped:
        predict_cli.main([*args, "--out", str(tmp_path / "a")])
    err = capsys.readouterr().err
    assert stopped.value.code == 2 and "disagree with the model's own 3D points" in err
    assert "--skip-camera-check" in err and not (tmp_path / "a").exists()
    predict_cli.main([*args, "--out", str(tmp_path / "b"), "--skip-camera-check"])
    assert (tmp_path / "b" / "prediction.json").is_file()


def test_cameras_without_points_are_checked_against_the_fused_cloud(posed_scene):
    from mvdepth.export.predict import cameras_facing_cloud

    root, _, item, world = posed_scene
    views = load_posed_views(root / "sparse", root / "images")
    cloud = sample_cloud(item)
    facing = cameras_facing_cloud(views, cloud.points)
    assert (facing > 0.8).all()
    views[1].extrinsics = np.diag([1.0, -1.0, -1.0, 1.0]) @ views[1].extrinsics  # turned around
    assert cameras_facing_cloud(views, cloud.points)[1] < 0.2


def test_colmap_out_round_trips(posed_scene, tiny_run, tmp_path):
    """--colmap-out: the cloud and cameras as a COLMAP text model; read back by mvdepth's
    reader (the same cameras) and by pycolmap (the maintained reader: points and images)."""
    import pycolmap

    from mvdepth.export.cameras import read_colmap

    root = posed_scene[0]
    colmap = tmp_path / "colmap"
    predict_cli.main([
        str(tiny_run), "--images", str(root / "images"), "--cameras", str(root / "sparse"),
        "--out", str(tmp_path / "pred"), "--colmap-out", str(colmap),
    ])  # fmt: skip
    original = {p.name: p for p in read_colmap(root / "sparse")}
    back = read_colmap(colmap)
    assert [p.name for p in back] == sorted(original)
    for image in back:
        np.testing.assert_allclose(image.extrinsics, original[image.name].extrinsics, atol=1e-9)
        np.testing.assert_allclose(image.intrinsics, original[image.name].intrinsics, atol=1e-9)
    reconstruction = pycolmap.Reconstruction(str(colmap))
    ply = trimesh.load(tmp_path / "pred" / "cloud.ply").vertices
    assert reconstruction.num_images() == 3 and reconstruction.num_points3D() == len(ply)
    xyz = np.array([p.xyz for p in reconstruction.points3D.values()])
    np.testing.assert_allclose(np.sort(xyz[:, 0]), np.sort(ply[:, 0]), atol=1e-5)
