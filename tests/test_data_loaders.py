"""Native dataset loaders on fixtures written in each dataset's exact byte format."""

import json
import re

import cv2
import numpy as np
import pytest
import torch
from conftest import reprojection

from mvdepth.data import DataQualityError, build_dataset
from mvdepth.data import fixtures as fx
from mvdepth.data.co3d import clip_top_percentile, decode_depth
from mvdepth.data.index import SceneIndex
from mvdepth.data.megasynth import decode_depth as decode_exr_depth
from mvdepth.data.transforms import View, crop_and_resize
from mvdepth.geometry import camera_centers

SIZE = (42, 56)


def make(name, root, tmp_path, split="train", **options):
    options.setdefault("progress", False)
    options.setdefault("splits_dir", tmp_path / "no-splits")
    return build_dataset(
        name,
        root,
        split,
        num_views=options.pop("num_views", 3),
        image_size=options.pop("image_size", SIZE),
        cache_dir=tmp_path / "cache",
        **options,
    )


def co3d(tmp_path, **options):
    truths = fx.write_co3d(tmp_path / "co3d", sequences={"110_13051_23361": 5, "112_7_9": 5})
    options.setdefault("categories", ["apple"])
    options.setdefault("min_frames", 2)
    return make("co3d", tmp_path / "co3d", tmp_path, **options), truths


def arkit(tmp_path, layout="3dod", portrait=False, **options):
    truth = fx.write_arkitscenes(tmp_path / "ark", layout=layout, portrait=portrait, count=5)
    return make("arkitscenes", tmp_path / "ark", tmp_path, **options), [truth]


def wildrgbd(tmp_path, **options):
    truths = [fx.write_wildrgbd(tmp_path / "wild", count=5)]
    truths.append(fx.write_wildrgbd(tmp_path / "wild", scene_name="scene_001", count=5, val=True))
    options.setdefault("min_frames", 2)
    return make("wildrgbd", tmp_path / "wild", tmp_path, **options), truths[:1]


def megasynth(tmp_path, **options):
    truths = [fx.write_megasynth(tmp_path / "mega", count=5)]
    uuid = "ffffffff-0000-4000-8000-000000000001"
    truths.append(fx.write_megasynth(tmp_path / "mega", uuid, prefix="data/split_1", count=5))
    return make("megasynth", tmp_path / "mega", tmp_path, **options), truths


LOADERS = {"co3d": co3d, "arkitscenes": arkit, "wildrgbd": wildrgbd, "megasynth": megasynth}


@pytest.mark.parametrize("name", LOADERS)
def test_cameras_and_depth_decode_to_the_truth(name, tmp_path):
    dataset, truths = LOADERS[name](tmp_path)
    assert len(dataset) == len(truths)
    for truth in truths:
        entry = dataset.index[dataset.index.position(truth.scene)]
        assert entry.frames == truth.frames
        np.testing.assert_allclose(entry.extrinsics, truth.extrinsics, atol=1e-7)
        np.testing.assert_allclose(entry.intrinsics, truth.intrinsics, atol=1e-9)
        for i in range(len(truth.frames)):
            frame = dataset.read_frame(entry, i)
            valid = frame.depth > 0
            assert valid.mean() > 0.75
            # Loader-valid pixels are truth-valid and carry the stored value exactly.
            assert (truth.depth[i][valid] > 0).all()
            np.testing.assert_allclose(frame.depth[valid], truth.depth[i][valid], rtol=1e-6)


@pytest.mark.parametrize("name", LOADERS)
def test_items_are_consistent_across_views(name, tmp_path):
    dataset, _ = LOADERS[name](tmp_path, augment=False)
    item = dataset[0]
    assert item["images"].shape == (3, 3, *SIZE) and item["depths"].shape == (3, *SIZE)
    assert item["images"].dtype == torch.float32 and 0 <= item["images"].min() <= 1
    assert item["valid"].dtype == torch.bool and (item["depths"][~item["valid"]] == 0).all()
    assert item["scene"] in dataset.index.scenes and len(item["frames"]) == 3
    # Normalisation: frame 0 identity, mean distance of the other centres 1.
    torch.testing.assert_close(item["extrinsics"][0], torch.eye(4), atol=1e-5, rtol=0)
    centers = camera_centers(item["extrinsics"].double())
    assert abs(float(centers[1:].norm(dim=-1).mean()) - 1) < 1e-4
    # Depth lifted from one view lands on the other view's own depth.
    a, b = 0, 1
    if len(set(item["frames"])) < 3:
        pytest.fail(f"expected distinct frames, got {item['frames']}")
    agree, through = reprojection(item, a, b, tolerance=0.03)
    assert agree > 0.5 and through < 0.08, (agree, through)  # tiny views: edge pixels


@pytest.mark.parametrize("name", LOADERS)
def test_scale_restores_dataset_units(name, tmp_path):
    """Without augmentation, depth * scale is the cropped and resized stored depth."""
    dataset, truths = LOADERS[name](tmp_path, augment=False)
    truth = {t.scene: t for t in truths}[dataset.index.scenes[0]]
    item = dataset.load_item(0, 2, SIZE, np.random.default_rng(0))
    rows = [truth.frames.index(f) for f in item["frames"]]
    entry = dataset.index[0]
    for view, row in enumerate(rows):
        frame = dataset.read_frame(entry, row)
        expected = crop_and_resize(View(frame.image, frame.depth, frame.intrinsics), SIZE)
        restored = item["depths"][view].double() * item["scale"]
        np.testing.assert_allclose(restored.numpy(), expected.depth, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(item["intrinsics"][view].numpy(), expected.intrinsics, rtol=1e-6)
    # The scale is the distance between the two centres in dataset units.
    centers = camera_centers(torch.from_numpy(truth.extrinsics[rows]))
    assert abs(float((centers[1] - centers[0]).norm()) - item["scale"]) < 1e-5


def test_co3d_depth_decoding_and_clip(tmp_path):
    depth = np.array([[0.0, 1.5], [np.inf, 2.25]], dtype=np.float16)
    cv2.imwrite(str(tmp_path / "d.png"), depth.view(np.uint16))
    np.testing.assert_array_equal(decode_depth(tmp_path / "d.png"), [[0, 1.5], [0, 2.25]])
    # VGGT's clip: the 98th percentile of the whole map (holes included).
    values = np.arange(100, dtype=np.float32)
    clipped = clip_top_percentile(values, 98)
    assert (clipped[:98] == values[:98]).all() and (clipped[99:] == 0).all()


def test_co3d_selection_options(tmp_path):
    everything, _ = co3d(tmp_path)
    assert sorted(everything.index.scenes) == ["apple/110_13051_23361", "apple/112_7_9"]
    listed, _ = co3d(tmp_path, set_list="fewview_train")  # train: sequences 0 (even)
    assert listed.index.scenes == ["apple/110_13051_23361"]
    held_out = make(
        "co3d", tmp_path / "co3d", tmp_path, "test", categories=["apple"], min_frames=2,
        set_list="fewview_train",
    )  # fmt: skip
    assert held_out.index.scenes == ["apple/112_7_9"]
    quality = make(
        "co3d", tmp_path / "co3d", tmp_path, categories=["apple"], min_frames=2, min_quality=0.5
    )
    assert quality.index.scenes == ["apple/110_13051_23361"]
    with pytest.raises(ValueError, match="no usable scene"):
        make("co3d", tmp_path / "co3d", tmp_path, categories=["apple"], min_frames=24)
    # A default (VGGT) category list with missing folders indexes what exists and says why.
    default = make("co3d", tmp_path / "co3d", tmp_path, min_frames=2)
    assert len(default) == 2 and "banana" in default.full_index.skipped


def test_co3d_frame_without_sequence_name_drops_its_sequence_not_the_category(tmp_path, caplog):
    """Before, one frame annotation without ``sequence_name`` (a KeyError) dropped the whole
    category. Now a frame whose image path names its sequence takes only that sequence with it
    (a sequence lacking a frame, as with any malformed frame); one that names no sequence at
    all is left out alone; both are counted, named by the annotation file."""
    import gzip

    fx.write_co3d(tmp_path / "co3d", sequences={"110_13051_23361": 5, "112_7_9": 5})
    annotations = tmp_path / "co3d" / "apple" / "frame_annotations.jgz"
    with gzip.open(annotations, "rt") as f:
        frames = json.load(f)
    (broken,) = (i for i, f in enumerate(frames) if f["sequence_name"] == "112_7_9"
                 and f["frame_number"] == 2)  # fmt: skip
    del frames[broken]["sequence_name"]
    frames.append({"frame_number": 9, "image": {"size": [48, 64]}})  # no sequence, no path
    with gzip.open(annotations, "wt") as f:
        json.dump(frames, f)
    with caplog.at_level("WARNING", logger="mvdepth"):
        dataset = make("co3d", tmp_path / "co3d", tmp_path, categories=["apple"], min_frames=2)
    assert dataset.index.scenes == ["apple/110_13051_23361"]
    skipped = dataset.full_index.skipped
    assert f"frame annotation #{broken} has no sequence_name" in skipped["apple/112_7_9"]
    assert str(annotations) in skipped["apple/112_7_9"]
    (unnamed,) = (reason for scene, reason in skipped.items() if "without" in scene)
    assert str(annotations) in unnamed and "1 frame annotations without a sequence_name" in unnamed
    assert f"#{len(frames) - 1}" in unnamed
    assert "apple" not in skipped  # the category itself is indexed
    warned = [r.getMessage() for r in caplog.records if "skipping apple/112_7_9" in r.getMessage()]
    assert warned and str(annotations) in warned[0]


def test_arkitscenes_layouts_folds_and_portrait(tmp_path):
    raw, truths = arkit(tmp_path / "raw", layout="raw")
    assert raw.layout == "raw" and raw.index[0].info["turns"] == 0
    assert raw.read_frame(raw.index[0], 0).image.shape == (96, 128, 3)  # depth was 24x32
    with pytest.raises(ValueError, match="no usable scene"):
        arkit(tmp_path / "val", split="val")  # the fixture capture is in Training
    with pytest.raises(ValueError, match="folds"):
        arkit(tmp_path / "test", split="test")
    portrait, truths = arkit(tmp_path / "portrait", portrait=True, augment=False)
    entry = portrait.index[0]
    assert entry.info["turns"] == 1
    frame = portrait.read_frame(entry, 0)
    assert frame.image.shape == (64, 48, 3) and frame.depth.shape == (64, 48)
    up = -frame.extrinsics[1, :3]  # image up (camera -y) in the gravity-aligned world
    assert up[2] > 0.9
    # Turned cameras and turned pixels still agree: reprojection in the upright frames.
    item = portrait.load_item(0, 2, (56, 42), np.random.default_rng(0))
    agree, through = reprojection(item, 0, 1, tolerance=0.03)
    assert agree > 0.5 and through < 0.08


def test_wildrgbd_splits(tmp_path):
    train, _ = wildrgbd(tmp_path)
    assert train.index.scenes == ["cup/scene_000"]
    val = make("wildrgbd", tmp_path / "wild", tmp_path, "val", min_frames=2)
    assert val.index.scenes == ["cup/scene_001"]
    every = make("wildrgbd", tmp_path / "wild", tmp_path, "train", min_frames=2,
                 train_on_val_lists=True)  # fmt: skip
    assert every.index.scenes == ["cup/scene_000", "cup/scene_001"]


def test_megasynth_sky_sentinel_and_prefixes(tmp_path):
    dataset, truths = megasynth(tmp_path)
    assert sorted(dataset.index.scenes) == sorted(t.scene for t in truths)
    entry = dataset.index[0]
    depth = decode_exr_depth(
        tmp_path / "mega" / entry.info["folder"] / "renderings" / "00000000_depth.exr"
    )
    assert (depth[:5, 30] == 0).all() and (depth[20:] > 0).all()  # the window: no hit
    opaque = make("megasynth", tmp_path / "mega", tmp_path, opaque_only=True)
    frame = opaque.read_frame(opaque.index[0], 0)
    assert frame.depth[-1, -1] == 0 and frame.depth[-2, -2] > 0


def test_megasynth_indexes_each_scene_once_through_symlinks(tmp_path, caplog):
    """A link back up the tree (``root/loop -> root``) or a second link to a scene folder
    reached the same scenes again (each indexed twice, the second under the link's name); now
    every real folder is indexed once, under its path without links. A link to data outside the
    root still counts."""
    import os

    root = tmp_path / "mega"
    inside = fx.write_megasynth(root, count=3)
    outside = fx.write_megasynth(
        tmp_path / "elsewhere", "ffffffff-0000-4000-8000-000000000002", count=3, seed=1
    )
    os.symlink(tmp_path / "elsewhere" / "split_0", root / "split_1")  # data on another disk
    os.symlink(".", root / "loop")  # loop/split_0/<uuid>/hanwen: the same scene again
    os.symlink(inside.scene, root / "split_0" / "alias")  # split_0/alias/hanwen: again
    with caplog.at_level("WARNING", logger="mvdepth"):
        dataset = make("megasynth", root, tmp_path)
    assert sorted(dataset.index.scenes) == sorted([inside.scene, outside.scene])
    folders = sorted(dataset.index[i].info["folder"] for i in range(len(dataset)))
    assert folders == [f"split_0/{inside.scene}/hanwen", f"split_1/{outside.scene}/hanwen"]
    assert any("reached again through symlinks" in r.getMessage() for r in caplog.records)


def corrupt(path, mode):
    if mode == "garbage":
        path.write_bytes(b"not a png")
    elif mode == "small":
        cv2.imwrite(str(path), np.ones((5, 7), np.uint16))
    elif mode == "empty":
        cv2.imwrite(str(path), np.zeros(cv2.imread(str(path), -1).shape, np.uint16))


@pytest.mark.parametrize("mode", ["garbage", "small", "empty", "nan-camera"])
def test_bad_samples_are_skipped_and_counted(tmp_path, mode):
    truths = [
        fx.write_wildrgbd(tmp_path / "w", scene_name=f"scene_{i:03d}", count=3, seed=i)
        for i in range(3)
    ]
    folder = tmp_path / "w" / "cup" / "scenes" / "scene_001"
    if mode == "garbage":
        corrupt(folder / "rgb" / "00001.png", mode)
    elif mode == "nan-camera":
        lines = (folder / "cam_poses.txt").read_text().splitlines()
        lines[1] = " ".join(["1"] + ["nan"] * 16)
        (folder / "cam_poses.txt").write_text("\n".join(lines))
    else:
        corrupt(folder / "depth" / "00001.png", mode)
    dataset = make(
        "wildrgbd", tmp_path / "w", tmp_path, min_frames=2, max_skip_fraction=1.0, num_views=3
    )
    assert len(dataset) == len(truths)
    item = dataset[1]  # scene_001 needs all of its 3 frames: the bad one is always drawn
    assert item["scene"] != "cup/scene_001"
    assert len(item["skipped"]) >= 1 and "scene_001" in item["skipped"][0]
    expected = {"garbage": "unreadable image", "small": "depth is 5x7", "empty": "valid depth",
                "nan-camera": "non-finite camera"}[mode]  # fmt: skip
    assert expected in item["skipped"][0]
    assert dataset.stats["skipped"] >= 1 and dataset.stats["attempts"] >= 2
    # Above the allowed fraction the run stops, naming the dataset and the files.
    strict = make("wildrgbd", tmp_path / "w", tmp_path, min_frames=2, max_skip_fraction=0.0)
    with pytest.raises(DataQualityError, match="wildrgbd.*scene_001"):
        for _ in range(40):
            strict[1]


def test_index_is_built_once_and_resumes(tmp_path, monkeypatch):
    for i in range(5):
        fx.write_megasynth(tmp_path / "m", f"{i:08d}-0000-4000-8000-000000000000", count=2, seed=i)
    from mvdepth.data import index as index_module
    from mvdepth.data.megasynth import MegaSynthDataset

    monkeypatch.setattr(index_module, "CHUNK_SCENES", 2)
    monkeypatch.setattr(MegaSynthDataset, "index_chunk_size", 2)
    calls = []
    original = MegaSynthDataset.index_scene

    def failing(self, key):
        calls.append(key)
        if len(calls) == 4:
            raise KeyboardInterrupt  # the machine goes away mid-build
        return original(self, key)

    monkeypatch.setattr(MegaSynthDataset, "index_scene", failing)
    with pytest.raises(KeyboardInterrupt):
        make("megasynth", tmp_path / "m", tmp_path, num_views=2)
    assert len(list((tmp_path / "cache" / "index").glob("*.parts/*.npz"))) == 1
    calls.clear()
    dataset = make("megasynth", tmp_path / "m", tmp_path, num_views=2)
    assert len(calls) == 3 and len(dataset) == 5  # the first chunk (2 scenes) was kept
    calls.clear()
    again = make("megasynth", tmp_path / "m", tmp_path, num_views=2)
    assert calls == [] and again.index.scenes == dataset.index.scenes
    files = list((tmp_path / "cache" / "index").iterdir())
    assert len(files) == 1 and files[0].suffix == ".npz"
    loaded = SceneIndex.load(files[0])
    np.testing.assert_array_equal(loaded.extrinsics, dataset.full_index.extrinsics)


def test_split_files_fix_scenes_and_frames(tmp_path):
    dataset, truths = megasynth(tmp_path)
    scene = truths[1].scene
    splits = tmp_path / "splits" / "megasynth"
    splits.mkdir(parents=True)
    fixed = ["00000004", "00000001", "00000002"]
    (splits / "val.json").write_text(
        json.dumps(
            {"dataset": "megasynth", "split": "val", "scenes": [{"scene": scene, "frames": fixed}]}
        )
    )
    val = make("megasynth", tmp_path / "mega", tmp_path, "val", splits_dir=tmp_path / "splits")
    assert len(val) == 1 and val[0]["frames"] == fixed and val[0]["scene"] == scene
    train = make("megasynth", tmp_path / "mega", tmp_path, "train", splits_dir=tmp_path / "splits")
    assert train.index.scenes == [truths[0].scene]  # the held-out scene is not trained on
    # Tuple keys from the batch sampler pick the views and the aspect.
    item = train[(0, 2, 0.5, 123)]
    assert item["images"].shape == (2, 3, 28, 56)
    again = train[(0, 2, 0.5, 123)]
    assert item["frames"] == again["frames"]


def test_a_val_split_without_its_file_is_refused_not_guessed(tmp_path):
    """No silent fallback to the first (training) scenes: without datasets/<name>/val.json a
    dataset whose data defines no val scenes refuses, naming the command that writes the file;
    train then holds nothing out. CO3D with a set list has its own val scenes."""
    megasynth(tmp_path)
    empty = tmp_path / "no_splits"
    with pytest.raises(
        FileNotFoundError, match=r"no val split file .*tools/make_splits.py --dataset megasynth"
    ):
        make("megasynth", tmp_path / "mega", tmp_path, "val", splits_dir=empty)
    train = make("megasynth", tmp_path / "mega", tmp_path, "train", splits_dir=empty)
    assert len(train.index) == 2
    fx.write_co3d(tmp_path / "co3d", sequences={"110_13051_23361": 5, "112_7_9": 5})
    with pytest.raises(FileNotFoundError, match="co3d: no val split file"):
        make("co3d", tmp_path / "co3d", tmp_path, "val", splits_dir=empty)


def test_augmentation_keeps_geometry_and_shared_jitter(tmp_path):
    from mvdepth.data.transforms import ColorJitter

    shared = ColorJitter(p=1.0, p_gray=0.0, p_shared=1.0)
    dataset, _ = megasynth(tmp_path, augment=True, color_jitter=shared)
    plain, _ = megasynth(tmp_path / "plain", augment=False)
    item, reference = dataset[0], plain[0]
    assert item["frames"] == reference["frames"]
    assert (item["images"] - reference["images"]).abs().max() > 0.02  # jittered
    # Crop-scale augmentation changes K consistently: views still agree with each other.
    agree, through = reprojection(item, 0, 1, tolerance=0.03)
    assert agree > 0.5 and through < 0.08


@pytest.mark.parametrize("suffix", [".jpg", ".png"])
def test_truncated_images_are_bad_samples_not_grey_pictures(tmp_path, suffix):
    """OpenCV decodes a truncated JPEG or PNG into a partly grey picture without an error; the
    readers refuse it, naming the file (the loaders then skip and count the sample)."""
    import cv2

    from mvdepth.data.index import BadSample
    from mvdepth.data.readers import read_png16, read_rgb

    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
    whole = tmp_path / f"whole{suffix}"
    cv2.imwrite(str(whole), image)
    assert read_rgb(whole).shape == (48, 64, 3)
    cut = tmp_path / f"cut{suffix}"
    data = whole.read_bytes()
    # JPEG: two thirds of the file (OpenCV fills the rest grey); PNG: all but its IEND chunk.
    cut.write_bytes(data[: len(data) * 2 // 3] if suffix == ".jpg" else data[:-12])
    if suffix == ".jpg":
        assert cv2.imread(str(cut)) is not None  # OpenCV alone would accept it, grey-filled
    with pytest.raises(BadSample, match=re.escape(str(cut))):
        read_rgb(cut)
    if suffix == ".png":
        depth = tmp_path / "depth.png"
        cv2.imwrite(str(depth), rng.integers(0, 5000, (48, 64)).astype(np.uint16))
        depth.write_bytes(depth.read_bytes()[:-20])
        with pytest.raises(BadSample, match=re.escape(str(depth))):
            read_png16(depth)


@pytest.mark.parametrize("name", sorted(LOADERS))
def test_every_loader_checks_the_image_size_against_its_camera(name, tmp_path, monkeypatch):
    """A frame stored at 0.8x would get intrinsics 1.25x too large: every loader refuses it,
    naming the file and both sizes (the sample is then skipped and counted)."""
    import cv2

    from mvdepth.data import readers
    from mvdepth.data.index import BadSample

    dataset = LOADERS[name](tmp_path)[0]
    entry = dataset.index[0]
    dataset.read_frame(entry, 0)  # as written: fine
    original = readers.read_rgb

    def shrunk(path):
        image = original(path)
        return cv2.resize(image, (image.shape[1] * 4 // 5, image.shape[0] * 4 // 5))

    monkeypatch.setattr(readers, "read_rgb", shrunk)
    with pytest.raises(BadSample, match=r"is \d+x\d+, its camera record says \d+x\d+"):
        dataset.read_frame(entry, 0)
