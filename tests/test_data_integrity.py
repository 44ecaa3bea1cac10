"""Nothing stale, nothing substituted: the scene index follows the files it was read from, one
malformed annotation costs only its scene (named and counted), a validation sample that cannot
be read is left out and counted, and a scene never lends repeated frames."""

import gzip
import json
import logging
import os
import re

import numpy as np
import pytest
import torch

from mvdepth.data import build_dataset
from mvdepth.data import fixtures as fx
from mvdepth.data.index import BadSample, SceneIndex
from mvdepth.validation import evaluate_dataset

SIZE = (42, 56)
UUIDS = [f"{i:08d}-0000-4000-8000-000000000000" for i in range(4)]


def make(name, root, tmp_path, split="train", **options):
    options.setdefault("progress", False)
    options.setdefault("splits_dir", tmp_path / "no-splits")
    return build_dataset(
        name, root, split, num_views=options.pop("num_views", 2), image_size=SIZE,
        cache_dir=tmp_path / "cache", **options,
    )  # fmt: skip


def counting(monkeypatch, cls):
    """The keys ``cls.index_scene`` is called with, from now on."""
    calls, original = [], cls.index_scene

    def index_scene(self, key):
        calls.append(key)
        return original(self, key)

    monkeypatch.setattr(cls, "index_scene", index_scene)
    return calls


def touch(path, seconds=10):
    """Move ``path``'s mtime forward (a file rewritten in place)."""
    info = os.stat(path)
    os.utime(path, ns=(info.st_atime_ns, info.st_mtime_ns + seconds * 10**9))


def test_the_index_follows_the_files_it_was_read_from(tmp_path, monkeypatch, caplog):
    from mvdepth.data.megasynth import MegaSynthDataset

    root = tmp_path / "m"
    for i, uuid in enumerate(UUIDS[:3]):
        fx.write_megasynth(root, uuid, count=2, seed=i)
    first = make("megasynth", root, tmp_path)
    calls = counting(monkeypatch, MegaSynthDataset)
    assert make("megasynth", root, tmp_path).index.scenes == first.index.scenes and calls == []

    # An added scene is indexed, and only it.
    fx.write_megasynth(root, UUIDS[3], count=2, seed=3)
    caplog.set_level(logging.WARNING)
    added = make("megasynth", root, tmp_path)
    assert calls == [f"split_0/{UUIDS[3]}/hanwen"] and len(added) == 4
    assert "1 of 4 index keys are new or changed" in caplog.text

    # A camera moved in place: that scene is read again and the index has the new camera.
    cameras = root / "split_0" / UUIDS[1] / "hanwen" / "opencv_cameras.json"
    content = json.loads(cameras.read_text())
    content["frames"][0]["w2c"][0][3] += 0.5
    cameras.write_text(json.dumps(content))
    touch(cameras)
    calls.clear()
    moved = make("megasynth", root, tmp_path)
    assert calls == [f"split_0/{UUIDS[1]}/hanwen"]
    entry = moved.full_index[moved.full_index.position(UUIDS[1])]
    assert entry.extrinsics[0, 0, 3] == pytest.approx(content["frames"][0]["w2c"][0][3])
    np.testing.assert_array_equal(  # the reused scenes are unchanged
        moved.full_index.extrinsics[:2], added.full_index.extrinsics[:2]
    )

    # A removed scene leaves the index without a read.
    for path in sorted((root / "split_0" / UUIDS[2]).rglob("*"), reverse=True):
        path.rmdir() if path.is_dir() else path.unlink()
    (root / "split_0" / UUIDS[2]).rmdir()
    calls.clear()
    removed = make("megasynth", root, tmp_path)
    assert calls == [] and UUIDS[2] not in removed.full_index.scenes and len(removed) == 3

    # An index file of another version or a garbled one is rebuilt, not an error.
    (path,) = (tmp_path / "cache" / "index").glob("megasynth-*.npz")
    path.write_bytes(b"garbage")
    caplog.clear()
    rebuilt = make("megasynth", root, tmp_path)
    assert len(calls) == 3 and rebuilt.index.scenes == removed.index.scenes
    assert "rebuilding the index" in caplog.text and str(path) in caplog.text


def test_folder_listings_key_the_arkitscenes_index(tmp_path, monkeypatch):
    from mvdepth.data.arkitscenes import ARKitScenesDataset

    fx.write_arkitscenes(tmp_path / "ark", count=4)
    first = make("arkitscenes", tmp_path / "ark", tmp_path)
    images = tmp_path / "ark" / "Training" / "40753679" / "40753679_frames" / "lowres_wide"
    (frame,) = first.full_index[0].frames[-1:]
    (images / f"{frame}.png").unlink()  # a frame removed: its folder's listing changed
    calls = counting(monkeypatch, ARKitScenesDataset)
    again = make("arkitscenes", tmp_path / "ark", tmp_path)
    assert calls == ["Training/40753679"] and frame not in again.full_index[0].frames


def _edit_co3d_annotations(path, edit):
    with gzip.open(path, "rt") as f:
        frames = json.load(f)
    edit(frames)
    with gzip.open(path, "wt") as f:
        json.dump(frames, f)


def _co3d_focal(frames):
    bad = next(f for f in frames if f["sequence_name"] == "110_13051_23361")
    bad["viewpoint"]["focal_length"] = "big"


def _co3d_viewpoint(frames):
    del next(f for f in frames if f["sequence_name"] == "110_13051_23361")["viewpoint"]


CASES = {
    # dataset, the scene that must be skipped, the file its reason names, the scene kept
    "garbage .traj": ("arkitscenes", "Training/40753679", "lowres_wide.traj", "40753680"),
    "stray file name": ("arkitscenes", "Training/40753679", "40753679_abc.png", "40753680"),
    'focal_length: "big"': (
        "co3d", "apple/110_13051_23361", "frame_annotations.jgz", "apple/112_7_9",
    ),
    "frame without viewpoint": (
        "co3d", "apple/110_13051_23361", "frame_annotations.jgz", "apple/112_7_9",
    ),
    "nvs_list.json as a list": ("wildrgbd", "cup/scene_000", "cup/nvs_list.json", "mug/scene_000"),
}  # fmt: skip


@pytest.mark.parametrize("case", CASES)
def test_a_malformed_annotation_skips_only_its_scene_and_names_the_file(tmp_path, case, caplog):
    name, skipped, named, kept = CASES[case]
    root = tmp_path / name
    options = {}
    if name == "arkitscenes":
        fx.write_arkitscenes(root, video="40753679", count=4)
        fx.write_arkitscenes(root, video="40753680", count=4, seed=1)
        frames = root / "Training" / "40753679" / "40753679_frames"
        if case == "garbage .traj":
            (frames / "lowres_wide.traj").write_text("0.0 1 2 three\n")
        else:
            (frames / "lowres_wide" / "40753679_abc.png").write_bytes(b"")
    elif name == "co3d":
        fx.write_co3d(root, sequences={"110_13051_23361": 3, "112_7_9": 3})
        edit = _co3d_focal if "focal" in case else _co3d_viewpoint
        _edit_co3d_annotations(root / "apple" / "frame_annotations.jgz", edit)
        options = {"categories": ["apple"], "min_frames": 2}
    else:
        fx.write_wildrgbd(root, "cup", count=3)
        fx.write_wildrgbd(root, "mug", count=3, seed=1)
        (root / "cup" / "nvs_list.json").write_text(json.dumps(["scene_000"]))
        options = {"min_frames": 2}
    caplog.set_level(logging.WARNING)
    dataset = make(name, root, tmp_path, **options)
    index = dataset.full_index
    assert list(index.skipped) == [skipped], index.skipped
    assert named in index.skipped[skipped] and str(root) in index.skipped[skipped]
    assert kept in index.scenes and len(index) == 1
    assert f"skipping {skipped}" in caplog.text and "1 scenes skipped while indexing" in caplog.text
    assert dataset[0]["scene"] == kept


def test_a_val_sample_that_cannot_be_read_is_left_out_and_counted(tmp_path):
    """The fixed split names 3 scenes; one has a truncated image: the evaluation scores the
    other two (never another sample in its place) and says 2 of 3."""
    root = tmp_path / "m"
    for i, uuid in enumerate(UUIDS[:3]):
        fx.write_megasynth(root, uuid, count=3, seed=i)
    splits = tmp_path / "splits" / "megasynth"
    splits.mkdir(parents=True)
    scenes = [{"scene": uuid, "frames": ["00000000", "00000001"]} for uuid in UUIDS[:3]]
    (splits / "val.json").write_text(json.dumps({"dataset": "megasynth", "scenes": scenes}))
    bad = root / "split_0" / UUIDS[1] / "hanwen" / "renderings" / "00000001_rgba.png"
    bad.write_bytes(bad.read_bytes()[:-200])
    val = make("megasynth", root, tmp_path, "val", splits_dir=tmp_path / "splits")
    with pytest.raises(BadSample, match=f"megasynth sample 1 is unusable.*{bad}"):
        val[1]
    assert [val[i]["scene"] for i in (0, 2)] == [UUIDS[0], UUIDS[2]]

    class Constant(torch.nn.Module):
        def forward(self, images, extrinsics, intrinsics):
            depth = torch.ones(images.shape[:2] + images.shape[-2:])
            return {"depth": depth, "depth_conf": torch.ones_like(depth)}

    with pytest.warns(UserWarning, match=f"left out of the evaluation.*{bad}"):
        means = evaluate_dataset(Constant(), val, range(3), units=("normalised", "dataset"))
    for unit in means.values():
        assert (unit.count, unit.excluded, unit.total) == (2, 1, 3)
    # The two scored samples alone give the same numbers.
    alone = evaluate_dataset(Constant(), val, [0, 2])["normalised"]
    assert alone.means() == means["normalised"].means()
    # In training (all 3 frames drawn) the sample is replaced by another scene, the skip counted.
    train = make("megasynth", root, tmp_path, "train", num_views=3, max_skip_fraction=1.0)
    item = train[1]
    assert item["scene"] != UUIDS[1] and str(bad) in item["skipped"][0]


def test_eval_tables_say_how_many_samples_were_evaluated(tmp_path):
    from mvdepth.eval.evaluate import markdown_tables
    from mvdepth.metrics import METRICS

    row = {
        "checkpoint": str(tmp_path / "run" / "checkpoints" / "checkpoint-10.pt"), "step": 10,
        "dataset": "megasynth", "units": "normalised", "samples": 497, "empty_samples": 1,
        "excluded_samples": 2, **dict.fromkeys(METRICS, 1.0),
    }  # fmt: skip
    assert "| 497 of 500 |" in markdown_tables([row])


def test_a_scene_with_fewer_frames_than_views_is_never_padded_with_repeats(tmp_path):
    root = tmp_path / "m"
    fx.write_megasynth(root, UUIDS[0], count=2)
    fx.write_megasynth(root, UUIDS[1], count=4, seed=1)
    for sampling in ("random", "window", "overlap"):
        dataset = make("megasynth", root, tmp_path, "train", num_views=3, sampling=sampling,
                       max_skip_fraction=1.0)  # fmt: skip
        position = dataset.index.position(UUIDS[0])
        item = dataset[position]
        assert item["scene"] == UUIDS[1] and len(set(item["frames"])) == 3
        assert f"{UUIDS[0]}: 2 frames, 3 views asked" in item["skipped"][0]
        # The batch sampler's keys ask for views per item: 2 views of the short scene are fine.
        assert dataset[(position, 2, 1.0, 0)]["scene"] == UUIDS[0]
    val = make("megasynth", root, tmp_path, "all", num_views=3)  # no substitutes by default
    with pytest.raises(BadSample, match="2 frames, 3 views asked"):
        val[val.index.position(UUIDS[0])]


def test_index_records_its_keys_and_sources(tmp_path):
    fx.write_megasynth(tmp_path / "m", UUIDS[0], count=2)
    dataset = make("megasynth", tmp_path / "m", tmp_path)
    (path,) = (tmp_path / "cache" / "index").glob("megasynth-*.npz")
    loaded = SceneIndex.load(path)
    assert loaded.keys == [f"split_0/{UUIDS[0]}/hanwen"] and list(loaded.sources) == loaded.keys
    assert loaded.sources == dataset.full_index.sources


# --- the readers refuse what would block, explode or be made up ------------------------------


def _png_claiming(width: int, height: int) -> bytes:
    """A PNG of a few hundred bytes whose header claims ``width x height`` RGB pixels."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + data))
        return struct.pack(">I", len(data)) + kind + data + crc

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(bytes(1000))) + chunk(b"IEND", b"")
    )  # fmt: skip


def _photo_jpeg(**params) -> bytes:
    """A 518x392 JPEG with photo-like content (smooth gradients and texture)."""
    import cv2

    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:392, 0:518]
    image = np.stack([x * 255 // 518, y * 255 // 392, (x + y) % 256], -1).astype(np.uint8)
    image = cv2.GaussianBlur(image + rng.integers(0, 40, image.shape, dtype=np.uint8), (5, 5), 0)
    flags = [getattr(cv2, f"IMWRITE_JPEG_{key.upper()}") for key in params]
    options = [v for pair in zip(flags, params.values(), strict=True) for v in pair]
    return cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90, *options])[1].tobytes()


def _garbage_body(data: bytes, size: int, seed: int, top: int = 256) -> bytes:
    """``data`` with ``size`` random bytes (each below ``top``) written over the middle of its
    entropy-coded segment; the headers and the FFD9 end marker are kept."""
    start = data.index(b"\xff\xda")
    start += 2 + int.from_bytes(data[start + 2 : start + 4], "big")
    middle = (start + len(data) - 2) // 2
    noise = np.random.default_rng(seed).integers(0, top, size, dtype=np.uint8).tobytes()
    bad = data[: middle - size // 2] + noise + data[middle - size // 2 + size :]
    assert len(bad) == len(data) and bad.endswith(b"\xff\xd9") and bad[:600] == data[:600]
    return bad


def test_a_fifo_in_place_of_a_file_is_refused_not_waited_on(tmp_path):
    """A named pipe where an image, depth map, mask or JSON belongs would block the loader
    forever: every reader refuses it at once, naming it (so do a folder and a missing file)."""
    import threading

    from mvdepth.data import readers

    fifo = tmp_path / "frame.png"
    os.mkfifo(fifo)
    for read in (readers.read_rgb, readers.read_png16, readers.read_mask, readers.read_json):
        outcome = []

        def call(read=read, outcome=outcome):
            try:
                read(fifo)
                outcome.append("decoded")
            except BadSample as error:
                outcome.append(str(error))

        worker = threading.Thread(target=call, daemon=True)
        worker.start()
        worker.join(5)
        if worker.is_alive():  # blocked in open(): release it, then fail
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            worker.join(5)
        assert outcome and "is not a regular file (a named pipe)" in outcome[0], (read, outcome)
        assert str(fifo) in outcome[0]
    with pytest.raises(BadSample, match=f"{tmp_path} is not a regular file \\(a directory\\)"):
        readers.read_rgb(tmp_path)
    with pytest.raises(BadSample, match="unreadable image .*absent.png: No such file"):
        readers.read_rgb(tmp_path / "absent.png")


def test_an_image_bomb_is_refused_from_its_header(tmp_path):
    """A PNG or JPEG whose header claims 40000x40000 (1.6 gigapixels) is refused before it is
    decoded, naming the file and the limit; OpenCV's own error (its 1-gigapixel cap) becomes a
    BadSample too."""
    import cv2

    from mvdepth.data import readers

    bomb = tmp_path / "bomb.png"
    bomb.write_bytes(_png_claiming(40000, 40000))
    assert bomb.stat().st_size < 1000
    with pytest.raises(BadSample, match=r"bomb.png is 40000x40000, over the 100-megapixel limit"):
        readers.read_rgb(bomb)
    # A JPEG whose frame header claims 60000x60000.
    data = bytearray(_photo_jpeg())
    frame = data.index(b"\xff\xc0") + 5
    data[frame : frame + 4] = (60000).to_bytes(2, "big") * 2
    (tmp_path / "bomb.jpg").write_bytes(data)
    with pytest.raises(BadSample, match=r"bomb.jpg is 60000x60000, over the 100-megapixel"):
        readers.read_rgb(tmp_path / "bomb.jpg")
    # Above our limit: OpenCV's own check raises cv2.error, reported as a bad sample.
    with pytest.raises(cv2.error):
        cv2.imdecode(np.frombuffer(bomb.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
    readers_limit, readers.MAX_IMAGE_PIXELS = readers.MAX_IMAGE_PIXELS, 10**12
    try:
        with pytest.raises(BadSample, match=r"unreadable image .*bomb.png: OpenCV"):
            readers.read_rgb(bomb)
    finally:
        readers.MAX_IMAGE_PIXELS = readers_limit


def _write(path, data: bytes):
    """``path`` with ``data`` written to it."""
    path.write_bytes(data)
    return path


def test_a_jpeg_with_a_garbage_body_is_refused(tmp_path, capfd):
    """Random bytes over the middle of a JPEG's entropy-coded data (headers and the FFD9 end
    marker intact) decode in OpenCV with only a libjpeg warning on stderr; the readers refuse
    them: garbage holding 0xFF bytes by the marker structure, garbage without any by libjpeg's
    warning. Whole JPEGs (baseline, progressive, with restart markers) read as OpenCV does."""
    import cv2

    from mvdepth.data.readers import read_rgb

    for name, params in (
        ("baseline", {}), ("progressive", {"progressive": 1}), ("restarts", {"rst_interval": 4}),
    ):  # fmt: skip
        path = _write(tmp_path / f"{name}.jpg", _photo_jpeg(**params))
        np.testing.assert_array_equal(read_rgb(path), cv2.imread(str(path))[..., ::-1])
    data = _photo_jpeg()
    for kind, bad in (
        ("markers", _garbage_body(data, 4000, seed=0)),
        ("no 0xFF", _garbage_body(data, 2000, seed=1, top=255)),
    ):
        path = _write(tmp_path / f"garbage-{kind}.jpg", bad)
        decoded = cv2.imdecode(np.frombuffer(bad, np.uint8), cv2.IMREAD_COLOR)
        assert decoded is not None and decoded.shape == (392, 518, 3)  # OpenCV alone accepts
        with pytest.raises(BadSample, match=f"corrupt JPEG {re.escape(str(path))}"):
            read_rgb(path)
    capfd.readouterr()
    read_rgb(tmp_path / "baseline.jpg")
    assert capfd.readouterr().err == ""  # the warning capture leaves stderr as it was
