"""mvdepth-predict writes only under --out, never over an input, checks that it can before the
model loads, keeps its memory bounded for large images, and ends every user error in one line.
"""

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import test_export
import trimesh

from mvdepth.export import cli as predict_cli
from mvdepth.export.cameras import read_colmap
from mvdepth.export.predict import (
    CLOUD_POINTS_PER_VIEW,
    PosedView,
    PredictInputError,
    Prediction,
    load_posed_views,
    output_stem,
    output_stems,
    predict_depth,
    write_prediction,
)
from mvdepth.geometry import normalize_scene

# test_export's posed scene (3 views + a COLMAP text model), tiny run and oracle model.
posed_scene, tiny_run = test_export.posed_scene, test_export.tiny_run
SIZE, Oracle, surface_distance = test_export.SIZE, test_export.Oracle, test_export.surface_distance


def snapshot(root: Path) -> dict[Path, str]:
    """Every file under ``root`` and the SHA-256 of its bytes."""
    return {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*") if p.is_file()}


def camera_json(path: Path, root: Path, names: dict[str, str]) -> Path:
    """An mvdepth camera JSON at ``path`` of the posed scene's cameras, each image named
    ``names[its COLMAP name]``."""
    images = []
    for posed in read_colmap(root / "sparse"):
        height, width = posed.size
        images.append({
            "name": names[posed.name], "extrinsics": posed.extrinsics.tolist(),
            "intrinsics": posed.intrinsics.tolist(), "width": width, "height": height,
        })  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"images": images}))
    return path


def one_error_line(capsys, argv: list[str]) -> str:
    """Run mvdepth-predict: it must exit with status 2 and one stderr line, no traceback."""
    with pytest.raises(SystemExit) as stopped:
        predict_cli.main(argv)
    err = capsys.readouterr().err
    assert stopped.value.code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mvdepth-predict: "), err
    assert "Traceback" not in err
    return lines[0]


@pytest.fixture
def no_model(monkeypatch):
    """Loading the model fails the test: what is checked must be checked before it."""
    import mvdepth.runs

    def load_model(*args, **kwargs):
        raise AssertionError("the model was loaded before the outputs were checked")

    monkeypatch.setattr(mvdepth.runs, "load_model", load_model)


def test_output_stems_are_relative_keep_the_extension_and_never_meet():
    assert output_stem("view_0.png") == Path("view_0.png")
    assert output_stem("sub/a.jpg") == Path("sub/a.jpg")
    assert output_stem("/home/me/photos/a.png") == Path("home/me/photos/a.png")
    assert output_stem("../../../x.png") == Path("x.png")
    assert output_stem("a/./b/../c.png") == Path("a/b/c.png")
    assert output_stem("C:\\photos\\a.png") == Path("photos/a.png")
    assert output_stem("a.png") != output_stem("a.jpg")
    for name in ("/", "..", "./.."):
        with pytest.raises(PredictInputError, match="no file name"):
            output_stem(name)
    assert list(output_stems(["a.png", "a.jpg"]).values()) == [Path("a.png"), Path("a.jpg")]
    with pytest.raises(PredictInputError, match=r"images 'a.png' and './a.png' would write"):
        output_stems(["a.png", "./a.png"])


def test_absolute_names_write_only_under_out_and_leave_the_inputs_alone(
    posed_scene, tiny_run, tmp_path
):
    """A list file and a camera JSON naming the images by absolute path (and one by
    ``../../``) once made the contact sheets overwrite the photos and the .npy files land
    beside them: now every written file is under --out and the inputs are byte-identical."""
    root = posed_scene[0]
    photos = tmp_path / "photos"
    photos.mkdir()
    for i in range(3):
        (photos / f"view_{i}.png").write_bytes((root / "images" / f"view_{i}.png").read_bytes())
    names = {
        "view_0.png": str(photos / "view_0.png"),
        "view_1.png": str(photos / "view_1.png"),
        "view_2.png": "../../photos/view_2.png",  # relative to the list file's folder
    }
    listing = tmp_path / "lists" / "deep" / "chosen.txt"
    listing.parent.mkdir(parents=True)
    listing.write_text("".join(f"{name}\n" for name in names.values()))
    cameras = camera_json(tmp_path / "cams" / "cameras.json", root, names)
    before = snapshot(tmp_path)
    out = tmp_path / "out"
    predict_cli.main([
        str(tiny_run), "--images", str(listing), "--cameras", str(cameras), "--out", str(out),
        "--width", "56",
    ])  # fmt: skip
    after = snapshot(tmp_path)
    assert {p: after[p] for p in before} == before  # every input byte-identical
    written = set(after) - set(before)
    assert written and all(p.is_relative_to(out) for p in written), sorted(written)
    stem = str(photos / "view_0.png").lstrip("/")
    depth = np.load(out / "depth" / f"{stem}.npy")
    assert depth.shape == SIZE and (out / "sheets" / f"{stem}.png").is_file()
    assert (out / "depth" / "photos" / "view_2.png.npy").is_file()  # ../../ dropped
    record = json.loads((out / "prediction.json").read_text())
    assert record["views"] == sorted(names.values())


def test_views_differing_only_in_extension_keep_their_own_outputs(
    posed_scene, tiny_run, tmp_path, capsys
):
    """``view_0.png`` and ``view_0.jpg`` once shared ``depth/view_0.npy`` (one silently lost);
    names that still meet (``view_1.png`` and ``./view_1.png``) are refused naming both,
    before the model loads."""
    root = posed_scene[0]
    images = tmp_path / "images"
    images.mkdir()
    for i in range(3):
        (images / f"view_{i}.png").write_bytes((root / "images" / f"view_{i}.png").read_bytes())
    (images / "view_2.png").rename(images / "view_0.jpg")  # a PNG's bytes: the reader sniffs
    names = {"view_0.png": "view_0.png", "view_1.png": "view_1.png", "view_2.png": "view_0.jpg"}
    cameras = camera_json(tmp_path / "cameras.json", root, names)
    out = tmp_path / "out"
    args = ["--cameras", str(cameras), "--width", "56", "--confidence-percentile", "0"]
    predict_cli.main([str(tiny_run), "--images", str(images), "--out", str(out), *args])
    png, jpg = (np.load(out / "depth" / f"view_0.{ext}.npy") for ext in ("png", "jpg"))
    assert png.shape == jpg.shape == SIZE and not np.array_equal(png, jpg)  # two views

    listing = tmp_path / "twice.txt"
    listing.write_text("images/view_1.png\n./images/view_1.png\n")
    names = {"view_0.png": "images/view_1.png", "view_1.png": "./images/view_1.png"}
    names["view_2.png"] = "images/view_0.jpg"
    cameras = camera_json(tmp_path / "twice.json", root, names)
    line = one_error_line(capsys, [
        str(tiny_run), "--images", str(listing), "--cameras", str(cameras),
        "--out", str(tmp_path / "o"),
    ])  # fmt: skip
    assert "'./images/view_1.png' and 'images/view_1.png' would write the same outputs" in line
    assert not (tmp_path / "o").exists()


def test_an_output_over_an_input_is_refused_before_the_model_loads(
    posed_scene, tmp_path, capsys, no_model
):
    """--colmap-out pointed at the input COLMAP model, or an --out whose outputs would land on
    listed images: refused naming both files; nothing is written."""
    root = posed_scene[0]
    model = tmp_path / "sparse"
    model.mkdir()
    for name in ("cameras.txt", "images.txt"):
        (model / name).write_text((root / "sparse" / name).read_text())
    images = ["--images", str(root / "images"), "--cameras", str(model)]
    before = snapshot(tmp_path)
    line = one_error_line(
        capsys, ["run", *images, "--out", str(tmp_path / "o"), "--colmap-out", str(model)]
    )
    assert f"{model / 'cameras.txt'} would overwrite the input {model / 'cameras.txt'}" in line
    assert "--colmap-out" in line
    # Images kept in a folder named depth, listed, with --out its parent: the depth of
    # view_0.png would be written over the listed image view_0.png.png.
    folder = tmp_path / "work" / "depth"
    folder.mkdir(parents=True)
    for name in ("view_0.png", "view_0.png.png"):
        (folder / name).write_bytes((root / "images" / "view_0.png").read_bytes())
    (folder / "chosen.txt").write_text("view_0.png\nview_0.png.png\n")
    names = {"view_0.png": "view_0.png", "view_1.png": "view_0.png.png", "view_2.png": "x.png"}
    cameras = camera_json(tmp_path / "cams.json", root, names)
    before = snapshot(tmp_path)
    line = one_error_line(capsys, [
        "run", "--images", str(folder / "chosen.txt"), "--cameras", str(cameras),
        "--out", str(tmp_path / "work"),
    ])  # fmt: skip
    target = folder / "view_0.png.png"
    assert f"output {target} would overwrite the input {target}: choose another --out" in line
    assert snapshot(tmp_path) == before


def test_outputs_inside_the_images_folder_are_never_read_as_inputs(posed_scene, tiny_run, tmp_path):
    """--out inside --images: a second run reads the same three photos, not the depth maps and
    sheets the first one wrote (once: "have no camera: pred/depth/view_0.png"); so does one
    into the images folder itself, and the viewer's reload of the views (no --out given:
    folders holding a prediction.json are outputs)."""
    root = posed_scene[0]
    images = tmp_path / "images"
    images.mkdir()
    for i in range(3):
        (images / f"view_{i}.png").write_bytes((root / "images" / f"view_{i}.png").read_bytes())
    args = ["--images", str(images), "--cameras", str(root / "sparse"), "--width", "56"]
    for out in (images / "pred", images / "pred", images):
        predict_cli.main([str(tiny_run), *args, "--out", str(out)])
        record = json.loads((out / "prediction.json").read_text())
        assert record["views"] == ["view_0.png", "view_1.png", "view_2.png"]
    assert (images / "pred" / "sheets" / "view_0.png.png").is_file()
    assert (images / "depth" / "view_0.png.png").is_file()
    views = load_posed_views(root / "sparse", images)
    assert [v.path for v in views] == [images / f"view_{i}.png" for i in range(3)]


def test_an_unwritable_out_fails_in_one_line_before_the_model_loads(
    posed_scene, tmp_path, capsys, no_model
):
    """--out under a file, --out a file, --out in a folder no file can be made in (root
    ignores permissions: /sys then), and the same for --colmap-out: one line naming the
    option, before the model is loaded (once it was a traceback after the forward)."""
    import os

    root = posed_scene[0]
    args = ["run", "--images", str(root / "images"), "--cameras", str(root / "sparse")]
    afile = tmp_path / "notes.txt"
    afile.write_text("a file")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    read_only = Path("/sys") if os.geteuid() == 0 else locked
    try:
        for out, says in (
            (afile / "pred", f"--out {afile / 'pred'} cannot be created: {afile} is a file"),
            (afile, f"--out {afile} exists and is not a folder"),
            (read_only / "pred", f"--out {read_only / 'pred'}: cannot write in {read_only}"),
        ):
            assert says in one_error_line(capsys, [*args, "--out", str(out)])
        line = one_error_line(
            capsys, [*args, "--out", str(tmp_path / "o"), "--colmap-out", str(afile / "c")]
        )
        assert line.startswith(f"mvdepth-predict: --colmap-out {afile / 'c'} cannot be created")
    finally:
        locked.chmod(0o755)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "case",
    [
        "images missing", "camera file garbage", "image without camera", "corrupt JPEG",
        "width", "voxel size", "percentile", "max views", "model missing", "override",
    ],
)  # fmt: skip
def test_every_user_error_ends_in_one_line_with_status_2(
    posed_scene, tiny_run, tmp_path, capsys, case
):
    root = posed_scene[0]
    model, images, cameras = str(tiny_run), str(root / "images"), str(root / "sparse")
    extra, says = [], None
    if case == "images missing":
        images, says = str(tmp_path / "nowhere"), f"--images {tmp_path / 'nowhere'}"
    elif case == "camera file garbage":
        (tmp_path / "cameras.json").write_text("{not json")
        cameras, says = str(tmp_path / "cameras.json"), str(tmp_path / "cameras.json")
    elif case == "image without camera":
        folder = tmp_path / "images"
        folder.mkdir()
        (folder / "extra.png").write_bytes((root / "images" / "view_0.png").read_bytes())
        images, says = str(folder), "extra.png"
    elif case == "corrupt JPEG":
        folder = tmp_path / "images"
        folder.mkdir()
        rgb = cv2.imread(str(root / "images" / "view_0.png"))
        data = bytearray(cv2.imencode(".jpg", rgb)[1].tobytes())
        data[len(data) // 2 : len(data) // 2 + 200] = np.random.default_rng(0).bytes(200)
        (folder / "view_0.png").write_bytes(bytes(data))  # named as the cameras name it
        images, says = str(folder), f"corrupt JPEG {folder / 'view_0.png'}"
    elif case == "model missing":
        model, says = str(tmp_path / "no-run"), str(tmp_path / "no-run")
    else:
        extra, says = {
            "width": (["--width", "15"], "--width must be a positive multiple of 14"),
            "voxel size": (["--voxel-size", "0"], "--voxel-size must be > 0"),
            "percentile": (["--confidence-percentile", "-1"], "--confidence-percentile"),
            "max views": (["--max-views", "1"], "--max-views must be >= 2"),
            "override": (["pe=bogus"], "pe/bogus"),
        }[case]
    line = one_error_line(capsys, [
        model, "--images", images, "--cameras", cameras, "--out", str(tmp_path / "out"), *extra,
    ])  # fmt: skip
    assert says in line, line
    assert not (tmp_path / "out").exists()


def test_large_views_bound_the_cloud_and_sheets_not_the_depth_maps(
    posed_scene, tmp_path, monkeypatch
):
    """Two 1500x2000 views: their .npy maps and colourised depth stay at full resolution, the
    cloud has at most CLOUD_POINTS_PER_VIEW points a view, and the contact sheets are drawn
    from copies of at most SHEET_SIDE pixels a side. A capped cloud of the oracle's prediction
    still lies on the scene's surfaces (the subsampled grid's intrinsics are right)."""
    from matplotlib.axes import Axes

    from mvdepth.export.predict import SHEET_SIDE

    drawn = []
    imshow = Axes.imshow
    monkeypatch.setattr(
        Axes, "imshow", lambda ax, x, **kw: drawn.append(x.shape) or imshow(ax, x, **kw)
    )
    height, width = 1500, 2000
    rng = np.random.default_rng(0)
    image = cv2.resize(rng.integers(0, 255, (15, 20, 3), dtype=np.uint8), (width, height))
    views = []
    for i in range(2):
        extrinsics = np.eye(4)
        extrinsics[0, 3] = -0.2 * i
        intrinsics = np.array(
            [[1500.0, 0, (width - 1) / 2], [0, 1500, (height - 1) / 2], [0, 0, 1]]
        )
        views.append(PosedView(f"big_{i}.png", image, extrinsics, intrinsics))
    depth = np.linspace(2, 3, height * width, dtype=np.float32).reshape(height, width)
    confidence = np.ones((height, width), np.float32)
    prediction = Prediction([v.name for v in views], [depth] * 2, [confidence] * 2, views)
    paths = write_prediction(
        prediction, tmp_path / "big", confidence_percentile=0, max_points=None
    )  # no cap on the whole cloud: only the per-view bound
    points = trimesh.load(paths["ply"]).vertices
    assert 0.5 * CLOUD_POINTS_PER_VIEW < len(points) / 2 <= CLOUD_POINTS_PER_VIEW, len(points)
    assert np.load(tmp_path / "big" / "depth" / "big_0.png.npy").shape == (height, width)
    colored = cv2.imread(str(tmp_path / "big" / "depth" / "big_1.png.png"))
    assert colored.shape[:2] == (height, width)
    assert len(drawn) == 2 * 3 and max(max(shape[:2]) for shape in drawn) <= SHEET_SIDE, drawn
    # Every 3rd pixel of the 84x112 posed views: the points are on the true surfaces.
    root, dataset, _, world = posed_scene
    posed = load_posed_views(root / "sparse", root / "images")
    oracle = Oracle(dataset.scene(0), world, float(1 / normalize_scene(world).scale))
    small = predict_depth(oracle, posed, width=56)
    paths = write_prediction(
        small, tmp_path / "small", confidence_percentile=0, max_points_per_view=1100, sheets=False
    )
    cloud = trimesh.load(paths["ply"]).vertices
    assert 3 * 900 < len(cloud) <= 3 * 1100, len(cloud)
    distance = surface_distance(dataset.scene(0), cloud)
    assert np.median(distance) < 5e-3, np.median(distance)
