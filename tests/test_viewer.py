"""mvdepth-view: the browser viewer draws the scene (headless Chromium screenshot)."""

import shutil
import socket
import subprocess

import numpy as np
import pytest

from mvdepth.export.viewer import Scene, Viewer, dataset_scene

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def screenshot(url: str, path, size=(900, 600)) -> np.ndarray:
    import cv2

    subprocess.run(
        [CHROMIUM, "--headless=new", "--no-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", f"--window-size={size[0]},{size[1]}",
         "--virtual-time-budget=15000", f"--screenshot={path}", url],
        check=True, capture_output=True, timeout=120,
    )  # fmt: skip
    return cv2.imread(str(path))[..., ::-1]


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium to load the page (.ci/run installs it)")
def test_viewer_draws_the_scene_in_a_browser(tmp_path):
    """A synthetic sample's ground truth, served on a free loopback port: the page's 3D canvas
    shows coloured points and frusta, not just its white background."""
    scene = dataset_scene("synthetic", index=2, views=4, size=(168, 224))
    viewer = Viewer([scene], port=free_port())
    try:
        assert viewer.url.startswith("http://127.0.0.1:")
        image = screenshot(viewer.url, tmp_path / "viewer.png")
    finally:
        viewer.close()
    canvas = image[170:, :540].astype(int)  # below the software-rendering notice, left of the GUI
    coloured = (canvas.max(axis=-1) - canvas.min(axis=-1)) > 40
    assert coloured.mean() > 0.02, f"only {coloured.mean():.2%} coloured pixels"


def test_scene_checks_its_views_and_clouds_subsample():
    from mvdepth.export.viewer import _view_cloud

    image = np.full((20, 30, 3), 200, np.uint8)
    depth = np.ones((20, 30), np.float32)
    scene = Scene(
        "x",
        ["a"],
        [image],
        [depth],
        np.eye(4)[None],
        np.array([[[20.0, 0, 15], [0, 20, 10], [0, 0, 1]]]),
    )
    points, colors, confidence = _view_cloud(scene, 0, max_points=100)
    assert len(points) <= 100 and confidence is None and (colors == 200).all()
    assert np.allclose(points[:, 2], 1.0)  # z-depth 1 in front of an identity camera
    with pytest.raises(ValueError, match="entries"):
        Scene("x", ["a", "b"], [image], [depth], np.eye(4)[None], np.eye(3)[None])


def test_a_runs_sample_has_prediction_truth_and_sheets(tmp_path):
    """--run: the prediction and the ground truth of one validation sample, same views and
    cameras; --sheets writes one contact sheet per view with the error panel."""
    import cv2
    from omegaconf import OmegaConf

    from mvdepth.config import compose
    from mvdepth.export.viewer import run_sample_scenes, write_sheets
    from mvdepth.runs import seeded_model
    from mvdepth.utils.io import save_safetensors_atomic

    cfg = compose([
        "experiment=demo", "model.backbone.embed_dim=32", "model.aggregator.embed_dim=32",
        "data.val.0.items=2", "data.val.0.image_size=[56,84]",
    ])  # fmt: skip
    save_safetensors_atomic(seeded_model(cfg).state_dict(), tmp_path / "model.safetensors")
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))
    prediction, truth = run_sample_scenes(tmp_path, index=1)
    assert (prediction.label, truth.label) == ("prediction", "ground truth")
    assert prediction.names == truth.names and len(prediction.names) == 4
    np.testing.assert_array_equal(prediction.extrinsics, truth.extrinsics)
    assert prediction.confidences is not None and truth.confidences is None
    sheets = write_sheets(prediction, truth, tmp_path / "sheets")
    assert len(sheets) == 4 and cv2.imread(str(sheets[0])).shape[1] > 1000  # four panels
