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


def prediction_folder(root, views=("a.png", "b.png"), size=(12, 16)):
    """A mvdepth-predict --out folder of ``views`` (images, mvdepth camera JSON, depth and
    confidence maps, prediction.json) under ``root``, built by hand (no model)."""
    import json

    import cv2

    from mvdepth.export.predict import output_stem

    height, width = size
    (root / "images").mkdir(parents=True)
    cameras = []
    for i, name in enumerate(views):
        cv2.imwrite(str(root / "images" / name), np.full((height, width, 3), 40 * i, np.uint8))
        cameras.append({
            "name": name, "width": width, "height": height,
            "extrinsics": [[1, 0, 0, 0.1 * i], [0, 1, 0, 0], [0, 0, 1, 2], [0, 0, 0, 1]],
            "intrinsics": [[20, 0, width / 2 - 0.5], [0, 20, height / 2 - 0.5], [0, 0, 1]],
        })  # fmt: skip
    (root / "cameras.json").write_text(json.dumps({"images": cameras}))
    out = root / "pred"
    for kind in ("depth", "confidence"):
        (out / kind).mkdir(parents=True)
        for name in views:
            np.save(out / kind / f"{output_stem(name)}.npy", np.ones(size, np.float32))
    record = {"cameras": str(root / "cameras.json"), "images": str(root / "images"),
              "views": list(views), "width": width}  # fmt: skip
    (out / "prediction.json").write_text(json.dumps(record))
    return out


@pytest.fixture
def never_serve(monkeypatch):
    """mvdepth-view fails the test instead of serving forever if it gets as far as serving."""
    from types import SimpleNamespace

    from mvdepth.export import view_cli

    def sleep(_seconds):
        raise AssertionError("mvdepth-view started serving")

    monkeypatch.setattr(view_cli, "time", SimpleNamespace(sleep=sleep))


def one_error_line(capsys, main, argv) -> str:
    """Run ``main(argv)``: it must exit with status 2 and one stderr line; that line."""
    with pytest.raises(SystemExit) as stop:
        main(argv)
    err = capsys.readouterr().err
    assert stop.value.code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mvdepth-view: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("{not json", "not JSON"),
        ("\xff\xfe garbage", "not JSON"),
        ("[1, 2, 3]", "a JSON list"),
        ('{"views": ["a.png"]}', "no 'cameras', 'images' key"),
        ('{"cameras": "c.json", "images": "i"}', "no 'views' key"),
        ('{"cameras": 3, "images": "i", "views": ["a.png"]}', "'cameras' must be a path"),
        ('{"cameras": "c", "images": "i", "views": "a.png"}', "'views' must be a non-empty list"),
        ('{"cameras": "c", "images": "i", "views": ["a.png", 7]}', "not an image name"),
    ],
)
def test_a_garbage_prediction_json_is_named(tmp_path, capsys, never_serve, text, says):
    """prediction.json that is not JSON or not what mvdepth-predict writes: prediction_scene
    raises a ViewerInputError naming the file and what is wrong; mvdepth-view says it in one
    line with status 2."""
    from mvdepth.errors import UserError
    from mvdepth.export import view_cli
    from mvdepth.export.viewer import ViewerInputError, prediction_scene

    folder = prediction_folder(tmp_path)
    (folder / "prediction.json").write_bytes(text.encode("latin-1"))
    with pytest.raises(ViewerInputError, match=says) as error:
        prediction_scene(folder)
    assert str(folder / "prediction.json") in str(error.value)
    assert isinstance(error.value, UserError) and "\n" not in str(error.value)
    line = one_error_line(capsys, view_cli.main, [str(folder)])
    assert str(folder / "prediction.json") in line and says in line


def test_bad_depth_maps_are_named_and_never_unpickled(tmp_path, capsys, never_serve):
    """A good folder loads; a depth map that is missing, of another size, or a pickle (whose
    loading would run code) is named in one line, and the pickle's code never runs."""
    import pickle

    from mvdepth.export import view_cli
    from mvdepth.export.viewer import ViewerInputError, prediction_scene

    folder = prediction_folder(tmp_path)
    scene = prediction_scene(folder)
    assert scene.names == ["a.png", "b.png"] and scene.depths[0].shape == (12, 16)
    depth = next((folder / "depth").glob("b*.npy"))
    np.save(depth, np.ones((3, 4), np.float32))
    with pytest.raises(ViewerInputError, match=r"shape \(3, 4\)"):
        prediction_scene(folder)
    marker = tmp_path / "ran"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    depth.write_bytes(pickle.dumps(Payload()))
    line = one_error_line(capsys, view_cli.main, [str(folder)])
    assert str(depth) in line and "not a .npy array" in line and not marker.exists()
    depth.unlink()
    assert str(depth) in one_error_line(capsys, view_cli.main, [str(folder)])


def test_user_errors_and_bad_arguments_end_in_one_line(tmp_path, capsys, never_serve):
    """mvdepth-view's user errors: one line naming the folder or argument, status 2 (a missing
    folder, a folder without prediction.json, an unknown dataset, an index past the end); a
    port outside 1-65535 or not a number is argparse's error naming --port, not a hang."""
    from mvdepth.data import build_dataset
    from mvdepth.export import view_cli

    missing = tmp_path / "nowhere"
    assert str(missing) in one_error_line(capsys, view_cli.main, [str(missing)])
    assert "no prediction.json" in one_error_line(capsys, view_cli.main, [str(tmp_path)])
    line = one_error_line(capsys, view_cli.main, ["--dataset", "nosuch"])
    assert "--dataset nosuch" in line
    count = len(build_dataset("synthetic", split="val", num_views=4, image_size=(392, 518)))
    line = one_error_line(capsys, view_cli.main, ["--dataset", "synthetic", "--index", str(count)])
    assert f"--index {count}" in line
    for port in ["99999", "0", "-1", "http"]:
        with pytest.raises(SystemExit) as stop:
            view_cli.main(["--dataset", "synthetic", "--port", port])
        assert stop.value.code == 2
        assert "argument --port" in capsys.readouterr().err


def test_a_port_in_use_or_an_address_not_this_machines_ends_in_one_line(
    capsys, monkeypatch, never_serve
):
    """--port in use (and the ports after it, here one searched) or --host an address this
    machine does not have: one line naming it, status 2, no server left running."""
    from mvdepth.export import view_cli, viewer

    real_free_port = viewer.free_port
    monkeypatch.setattr(viewer, "free_port", lambda host, port: real_free_port(host, port, 1))
    args = ["--dataset", "synthetic", "--views", "2", "--size", "14", "14"]
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        taken = busy.getsockname()[1]
        line = one_error_line(capsys, view_cli.main, [*args, "--port", str(taken)])
    assert f"--port {taken}: in use" in line
    line = one_error_line(capsys, view_cli.main, [*args, "--host", "192.0.2.1"])  # TEST-NET-1
    assert "--host '192.0.2.1'" in line and "cannot listen" in line


def test_the_confidence_slider_starts_where_predict_filtered(tmp_path):
    """prediction.json's confidence_percentile (mvdepth-predict --confidence-percentile) is
    where the slider starts: the first cloud drawn is the one predict wrote, not every point."""
    import json

    from mvdepth.export.viewer import prediction_scene

    folder = prediction_folder(tmp_path)
    ramp = np.arange(12 * 16, dtype=np.float32).reshape(12, 16)
    for path in (folder / "confidence").glob("*.npy"):
        np.save(path, ramp)
    record = json.loads((folder / "prediction.json").read_text())
    assert prediction_scene(folder).confidence_percentile == 0.0  # older records: every point
    (folder / "prediction.json").write_text(json.dumps({**record, "confidence_percentile": 30}))
    scene = prediction_scene(folder)
    assert scene.confidence_percentile == 30.0
    viewer = Viewer([scene], port=free_port())
    try:
        drawn = viewer._handles[0, 0][0].points
        assert viewer.percentile == 30.0 and len(drawn) == int(
            np.sum(ramp >= np.percentile(ramp, 30))
        )
    finally:
        viewer.close()
