"""Reading users' camera files (COLMAP, nerfstudio, mvdepth JSON), each checked against the
source format's own projection rule."""

import json
import re
import struct

import cv2
import numpy as np
import pytest
import torch

from mvdepth.export.cameras import (
    CameraFormatError,
    PosedImage,
    read_cameras,
    read_cameras_json,
    read_colmap,
    read_nerfstudio,
)
from mvdepth.geometry import project
from mvdepth.geometry.conventions import pinhole, rigid

# --- helpers --------------------------------------------------------------------------------------


def our_projection(image: PosedImage, point: np.ndarray) -> tuple[np.ndarray, float]:
    uv, z = project(
        torch.from_numpy(point)[None],
        torch.from_numpy(image.extrinsics.copy()),
        torch.from_numpy(image.intrinsics.copy()),
    )
    return uv[0].numpy(), float(z[0])


def axis_angle(axis, angle) -> tuple[np.ndarray, list[float]]:
    """Rotation matrix (by OpenCV's Rodrigues) and its Hamilton quaternion (w, x, y, z).

    Built independently of the module's quaternion code, so a reader that took the quaternion
    as (x, y, z, w) or transposed it would fail the projection test.
    """
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    rotation = cv2.Rodrigues(axis * angle)[0]
    quaternion = [np.cos(angle / 2), *(np.sin(angle / 2) * axis)]
    return rotation, [float(v) for v in quaternion]


COLMAP_MODEL_IDS = {
    "SIMPLE_PINHOLE": 0,
    "PINHOLE": 1,
    "SIMPLE_RADIAL": 2,
    "RADIAL": 3,
    "OPENCV": 4,
    "OPENCV_FISHEYE": 5,
    "FULL_OPENCV": 6,
}

# camera id -> (model, width, height, params); params in COLMAP's own pixel convention.
CAMERAS = {
    1: ("PINHOLE", 640, 480, [500.5, 510.25, 320.7, 240.3]),
    2: ("SIMPLE_PINHOLE", 320, 200, [300.0, 160.0, 100.0]),
    3: ("SIMPLE_RADIAL", 64, 48, [55.0, 32.5, 23.5, 0.0]),
    4: ("OPENCV", 64, 48, [50.0, 51.0, 31.0, 25.0, 0.0, 0.0, 0.0, 0.0]),
}


def make_images():
    """(image id, quaternion, translation, camera id, name, rotation) with non-trivial poses."""
    poses = [
        (7, [0.3, -1.0, 0.5], 0.9, [0.1, -0.2, 1.5], 1, "frame_0002.jpg"),
        (2, [1.0, 1.0, 0.2], 2.4, [-1.0, 0.3, 4.0], 2, "sub/dir/x.png"),
        (3, [0.0, 0.2, 1.0], -0.7, [0.5, 0.5, 2.0], 1, "frame_0001.jpg"),
        (4, [-0.4, 0.1, 0.9], 0.3, [0.0, 0.0, 3.0], 3, "radial.png"),
        (5, [0.2, 0.9, -0.1], 1.7, [0.2, 0.1, 2.5], 4, "opencv.png"),
    ]
    images = []
    for image_id, axis, angle, translation, camera_id, name in poses:
        rotation, quaternion = axis_angle(axis, angle)
        images.append((image_id, quaternion, translation, camera_id, name, rotation))
    return images


def write_colmap_text(folder, cameras, images):
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:", "# CAMERA_ID, MODEL, ..."]
    for camera_id, (model, width, height, params) in cameras.items():
        lines.append(" ".join([str(camera_id), model, str(width), str(height), *map(repr, params)]))
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", "#   POINTS2D[] as (X, Y, ID)"]
    for index, (image_id, quaternion, translation, camera_id, name, _) in enumerate(images):
        pose = " ".join(map(repr, [*quaternion, *translation]))
        lines.append(f"{image_id} {pose} {camera_id} {name}")
        # COLMAP's POINTS2D line: empty for some images; it is never an image line.
        lines.append("" if index % 2 else "12.5 30.25 -1 100.0 7.0 42")
    (folder / "images.txt").write_text("\n".join(lines) + "\n")


def write_colmap_binary(folder, cameras, images):
    folder.mkdir(parents=True, exist_ok=True)
    data = struct.pack("<Q", len(cameras))
    for camera_id, (model, width, height, params) in cameras.items():
        data += struct.pack("<iiQQ", camera_id, COLMAP_MODEL_IDS[model], width, height)
        data += struct.pack(f"<{len(params)}d", *params)
    (folder / "cameras.bin").write_bytes(data)
    data = struct.pack("<Q", len(images))
    for index, (image_id, quaternion, translation, camera_id, name, _) in enumerate(images):
        data += struct.pack("<i4d3di", image_id, *quaternion, *translation, camera_id)
        data += name.encode() + b"\0"
        points = [] if index % 2 else [(12.5, 30.25, 2**64 - 1), (100.0, 7.0, 42)]
        data += struct.pack("<Q", len(points))
        for x, y, point_id in points:
            data += struct.pack("<ddQ", x, y, point_id)
    (folder / "images.bin").write_bytes(data)


def colmap_intrinsics(model, params):
    """COLMAP's own K (top-left pixel centre at (0.5, 0.5))."""
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        f, cx, cy = params[:3]
        return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
    fx, fy, cx, cy = params[:4]
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def where(path) -> str:
    return re.escape(str(path))


# --- COLMAP ---------------------------------------------------------------------------------------


def test_colmap_text_and_binary_models_agree(tmp_path):
    images = make_images()
    write_colmap_text(tmp_path / "text", CAMERAS, images)
    write_colmap_binary(tmp_path / "bin", CAMERAS, images)
    from_text = read_colmap(tmp_path / "text")
    from_binary = read_colmap(tmp_path / "bin")
    assert from_text == from_binary
    names = [image.name for image in from_text]
    assert names == sorted(name for *_, name, _ in images)
    assert "sub/dir/x.png" in names
    by_name = {image.name: image for image in from_binary}
    assert by_name["frame_0002.jpg"].size == (480, 640)
    assert by_name["sub/dir/x.png"].size == (200, 320)
    for image in from_binary:
        assert image.extrinsics.dtype == np.float64 and image.intrinsics.dtype == np.float64
        assert not image.extrinsics.flags.writeable


def test_colmap_projection_follows_colmap_pixel_convention(tmp_path):
    images = make_images()
    write_colmap_binary(tmp_path, CAMERAS, images)
    by_name = {image.name: image for image in read_colmap(tmp_path)}
    rng = np.random.default_rng(0)
    for _, _, translation, camera_id, name, rotation in images:
        model, _, _, params = CAMERAS[camera_id]
        k_colmap = colmap_intrinsics(model, params)
        center = -rotation.T @ np.asarray(translation)
        for _ in range(4):
            # A point in front of the camera, written in world coordinates.
            point = center + rotation.T @ (rng.normal(size=3) * [0.5, 0.5, 0.2] + [0, 0, 3])
            x_cam = rotation @ point + np.asarray(translation)
            uv_colmap = (k_colmap @ x_cam)[:2] / x_cam[2]
            # COLMAP puts pixel i's centre at i + 0.5, mvdepth at i.
            expected = uv_colmap - 0.5
            uv, z = our_projection(by_name[name], point)
            np.testing.assert_allclose(uv, expected, atol=1e-9)
            assert z == pytest.approx(x_cam[2], abs=1e-12)
    np.testing.assert_allclose(
        by_name["frame_0002.jpg"].intrinsics, pinhole(500.5, 510.25, 320.2, 239.8)
    )


def test_colmap_binary_is_read_when_both_formats_are_present(tmp_path):
    images = make_images()
    write_colmap_binary(tmp_path, CAMERAS, images)
    write_colmap_text(tmp_path, CAMERAS, images[:1])
    assert len(read_colmap(tmp_path)) == len(images)


@pytest.mark.parametrize(
    ("camera", "message"),
    [
        (("SIMPLE_RADIAL", 64, 48, [50.0, 32.0, 24.0, 0.01]), "colmap image_undistorter"),
        (("RADIAL", 64, 48, [50.0, 32.0, 24.0, 0.0, -0.02]), "colmap image_undistorter"),
        (("OPENCV", 64, 48, [50.0, 51.0, 32.0, 24.0, 0, 0, 0, 1e-4]), "colmap image_undistorter"),
        (("FULL_OPENCV", 64, 48, [50.0, 51.0, 32, 24, *[0.0] * 7, 0.1]), "image_undistorter"),
        (("OPENCV_FISHEYE", 64, 48, [50.0, 51.0, 32.0, 24.0, 0, 0, 0, 0]), r"\(fisheye\)"),
        (("FOV", 64, 48, [50.0, 51.0, 32.0, 24.0, 0.9]), r"\(fisheye\)"),
        (("THIN_PRISM_FISHEYE", 64, 48, [50.0, 51.0, 32, 24, *[0.0] * 8]), r"\(fisheye\)"),
        (("PINHOLE", 64, 48, [50.0, 51.0, 32.0]), "needs 4 parameters, got 3"),
        (("NOT_A_MODEL", 64, 48, [50.0]), "unknown camera model"),
        (("PINHOLE", 0, 48, [50.0, 51.0, 32.0, 24.0]), "size must be positive"),
    ],
)
def test_colmap_unusable_cameras_are_rejected(tmp_path, camera, message):
    rotation, quaternion = axis_angle([0, 1, 0], 0.2)
    write_colmap_text(tmp_path, {7: camera}, [(1, quaternion, [0, 0, 1], 7, "a.png", rotation)])
    with pytest.raises(CameraFormatError, match=message) as error:
        read_colmap(tmp_path)
    text = str(error.value)
    assert "cameras.txt" in text or "images.txt" in text
    assert "camera 7" in text or "'a.png'" in text


def test_colmap_binary_fisheye_names_file_and_camera(tmp_path):
    rotation, quaternion = axis_angle([0, 1, 0], 0.2)
    camera = ("OPENCV_FISHEYE", 64, 48, [50.0, 51.0, 32.0, 24.0, 0.1, 0, 0, 0])
    write_colmap_binary(tmp_path, {3: camera}, [(1, quaternion, [0, 0, 1], 3, "a.png", rotation)])
    pattern = rf"{where(tmp_path / 'cameras.bin')}: camera 3: unsupported camera model \(fisheye\)"
    with pytest.raises(CameraFormatError, match=pattern):
        read_colmap(tmp_path)


def test_colmap_image_with_unknown_camera_is_rejected(tmp_path):
    rotation, quaternion = axis_angle([1, 0, 0], 0.4)
    write_colmap_text(tmp_path, CAMERAS, [(5, quaternion, [0, 0, 1], 9, "x.png", rotation)])
    pattern = rf"{where(tmp_path / 'images.txt')}: image 5 \('x.png'\): camera id 9 is not in"
    with pytest.raises(CameraFormatError, match=pattern):
        read_colmap(tmp_path)


def test_colmap_malformed_files_are_rejected(tmp_path):
    images = make_images()
    write_colmap_binary(tmp_path / "bin", CAMERAS, images)
    data = (tmp_path / "bin" / "images.bin").read_bytes()
    (tmp_path / "bin" / "images.bin").write_bytes(data[:-30])
    with pytest.raises(
        CameraFormatError, match=rf"{where(tmp_path / 'bin' / 'images.bin')}.*trunc"
    ):
        read_colmap(tmp_path / "bin")

    write_colmap_text(tmp_path / "text", CAMERAS, images)
    (tmp_path / "text" / "images.txt").write_text("1 1 0 0 0 0 0 one 1 a.png\n\n")
    with pytest.raises(CameraFormatError, match=r"images.txt: image 1 \('a.png'\): pose value"):
        read_colmap(tmp_path / "text")
    (tmp_path / "text" / "images.txt").write_text("1 1 0 0 0 0 0 1\n\n")
    with pytest.raises(CameraFormatError, match=r"images.txt:1: expected IMAGE_ID"):
        read_colmap(tmp_path / "text")

    (tmp_path / "only_cameras").mkdir()
    (tmp_path / "only_cameras" / "cameras.txt").write_text("")
    with pytest.raises(CameraFormatError, match=r"not a COLMAP sparse model.*found: cameras.txt"):
        read_colmap(tmp_path / "only_cameras")


# --- nerfstudio -----------------------------------------------------------------------------------

INTRINSICS = {"fl_x": 120.0, "fl_y": 110.0, "cx": 50.0, "cy": 40.0, "w": 100, "h": 80}


def look_at_camera_to_world(center, forward, up) -> np.ndarray:
    """OpenGL/Blender camera-to-world: columns are the camera's +x (right), +y (up) and +z
    (backwards, the camera looks down -z) in world coordinates, then its centre."""
    forward = np.asarray(forward, dtype=np.float64)
    right = np.cross(forward, up)
    camera_to_world = np.eye(4)
    camera_to_world[:3, 0] = right
    camera_to_world[:3, 1] = np.cross(right, forward)
    camera_to_world[:3, 2] = -forward
    camera_to_world[:3, 3] = center
    return camera_to_world


def write_json(path, data):
    path.write_text(json.dumps(data))
    return path


def test_nerfstudio_pose_and_projection(tmp_path):
    center, forward, up = np.array([1.0, 2.0, 3.0]), np.array([1.0, 0, 0]), np.array([0, 0, 1.0])
    camera_to_world = look_at_camera_to_world(center, forward, up)
    right = camera_to_world[:3, 0]
    np.testing.assert_allclose(right, [0, -1, 0])
    frames = [{"file_path": "./images/a.png", "transform_matrix": camera_to_world.tolist()}]
    path = write_json(tmp_path / "transforms.json", {**INTRINSICS, "frames": frames})
    (image,) = read_nerfstudio(path)
    assert image.name == "images/a.png"
    assert image.size == (80, 100)

    # 5 ahead, 1 to the right, 0.5 up: OpenCV camera coordinates (1, -0.5, 5).
    point = center + 5 * forward + 1.0 * right + 0.5 * up
    np.testing.assert_allclose(image.extrinsics @ [*point, 1], [1.0, -0.5, 5.0, 1.0], atol=1e-12)
    # nerfstudio's ray for pixel (x, y) has OpenGL direction ((x + 0.5 - cx) / fx,
    # -(y + 0.5 - cy) / fy, -1); this point lies along (0.2, 0.1, -1).
    fx, fy, cx, cy = (INTRINSICS[key] for key in ("fl_x", "fl_y", "cx", "cy"))
    expected = [cx - 0.5 + 0.2 * fx, cy - 0.5 - 0.1 * fy]
    uv, z = our_projection(image, point)
    np.testing.assert_allclose(uv, expected, atol=1e-9)
    assert z == pytest.approx(5.0)


def test_nerfstudio_frames_override_intrinsics_and_are_sorted(tmp_path):
    pose = look_at_camera_to_world([0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]).tolist()
    frames = [
        {"file_path": "b.png", "transform_matrix": pose, "fl_x": 200.0, "cx": 60.0, "w": 120},
        {"file_path": "a.png", "transform_matrix": pose[:3], "k1": 0.0},  # 3x4 is fine
    ]
    path = write_json(tmp_path / "transforms.json", {**INTRINSICS, "k1": 0.0, "frames": frames})
    a, b = read_nerfstudio(path)
    assert (a.name, b.name) == ("a.png", "b.png")
    np.testing.assert_array_equal(a.intrinsics, pinhole(120.0, 110.0, 49.5, 39.5))
    np.testing.assert_array_equal(b.intrinsics, pinhole(200.0, 110.0, 59.5, 39.5))
    assert (a.size, b.size) == ((80, 100), (80, 120))
    np.testing.assert_array_equal(a.extrinsics, b.extrinsics)

    # A frame's zero replaces a distorted top-level value; every intrinsic may be per frame.
    per_frame = [{"file_path": "c.png", "transform_matrix": pose, **INTRINSICS, "k1": 0.0}]
    path = write_json(tmp_path / "per_frame.json", {"k1": 0.3, "frames": per_frame})
    (c,) = read_nerfstudio(path)
    np.testing.assert_array_equal(c.intrinsics, pinhole(120.0, 110.0, 49.5, 39.5))


@pytest.mark.parametrize(
    ("top", "frame", "message"),
    [
        ({"k1": 0.1}, {}, "nonzero lens distortion k1"),
        ({}, {"p1": 0.01}, "nonzero lens distortion p1"),
        (
            {},
            {"distortion_params": [0, 0, 0, 0, 0, 1e-3]},
            "nonzero lens distortion distortion_params",
        ),
        ({"camera_model": "OPENCV_FISHEYE"}, {}, r"unsupported camera model \(fisheye\)"),
        ({}, {"camera_model": "OPENCV_FISHEYE"}, r"unsupported camera model \(fisheye\)"),
        ({"camera_model": "EQUIRECTANGULAR"}, {}, "unsupported camera model 'EQUIRECTANGULAR'"),
        ({"fl_y": None}, {}, "missing intrinsics fl_y"),
        ({"w": 100.5}, {}, "w must be a positive integer"),
        ({}, {"transform_matrix": np.diag([1.0, 1, -1, 1]).tolist()}, "rotation has det <= 0"),
        ({}, {"transform_matrix": np.diag([2.0, 2, 2, 1]).tolist()}, "rotation is not orthonormal"),
        ({}, {"transform_matrix": [[1, 0, 0, 0]] * 4}, "the bottom row of transform_matrix"),
    ],
)
def test_nerfstudio_unusable_cameras_are_rejected(tmp_path, top, frame, message):
    meta = {key: value for key, value in {**INTRINSICS, **top}.items() if value is not None}
    frames = [{"file_path": "./img.png", "transform_matrix": np.eye(4).tolist(), **frame}]
    path = write_json(tmp_path / "transforms.json", {**meta, "frames": frames})
    with pytest.raises(
        CameraFormatError, match=rf"{where(path)}: frame 0 \('img.png'\): {message}"
    ):
        read_nerfstudio(path)


def test_nerfstudio_duplicate_paths_are_rejected(tmp_path):
    frames = [
        {"file_path": p, "transform_matrix": np.eye(4).tolist()} for p in ("./x.png", "x.png")
    ]
    path = write_json(tmp_path / "transforms.json", {**INTRINSICS, "frames": frames})
    with pytest.raises(
        CameraFormatError, match=rf"{where(path)}: image name 'x.png' appears twice"
    ):
        read_nerfstudio(path)


# --- mvdepth JSON ---------------------------------------------------------------------------------


def make_posed_images():
    images = []
    for index, (axis, angle) in enumerate([([1, 2, 3], 0.4), ([0, -1, 0.5], 2.0), ([1, 0, 0], 0)]):
        rotation, _ = axis_angle(axis, angle)
        extrinsics = rigid(rotation, np.array([0.1 * index, -0.3, 2.0 + index]))
        intrinsics = pinhole(500.0 + index, 490.25, 319.5, 239.5 - index)
        images.append(PosedImage(f"view_{2 - index}.png", extrinsics, intrinsics, (480, 640)))
    return images


def as_entry(image: PosedImage, rows: int = 4) -> dict:
    return {
        "name": image.name,
        "extrinsics": image.extrinsics[:rows].tolist(),
        "intrinsics": image.intrinsics.tolist(),
        "width": image.size[1],
        "height": image.size[0],
    }


def test_cameras_json_round_trip(tmp_path):
    images = make_posed_images()
    entries = [as_entry(images[0]), as_entry(images[1], rows=3), as_entry(images[2])]
    path = write_json(tmp_path / "cameras.json", {"images": entries})
    read = read_cameras_json(path)
    assert read == sorted(images, key=lambda image: image.name)
    assert [image.name for image in read] == ["view_0.png", "view_1.png", "view_2.png"]


def _bad_rotation(entry):
    entry["extrinsics"][0][0] *= 1.01


def _reflection(entry):
    entry["extrinsics"][2] = [-value for value in entry["extrinsics"][2][:3]] + [2.0]


def _set(*path_and_value):
    """Edit of an entry: ``_set("intrinsics", 0, 1, 1.0)`` sets ``entry["intrinsics"][0][1]``."""
    *path, value = path_and_value

    def edit(entry):
        target = entry
        for step in path[:-1]:
            target = target[step]
        target[path[-1]] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (_bad_rotation, "rotation is not orthonormal"),
        (_reflection, r"rotation has det <= 0"),
        (_set("intrinsics", 0, 1, 1.0), "intrinsics must have zero skew"),
        (_set("intrinsics", 1, 0, 1.0), "intrinsics must be upper triangular"),
        (_set("intrinsics", 0, 0, -500.0), "focal lengths must be positive"),
        (_set("intrinsics", 2, 2, 2.0), r"intrinsics bottom row must be \[0, 0, 1\]"),
        (_set("intrinsics", [[500.0, 0], [0, 500.0]]), "intrinsics must be 3x3"),
        (_set("extrinsics", 1, 3, float("nan")), "extrinsics contains non-finite"),
        (_set("extrinsics", 3, 0, 1.0), r"the bottom row of extrinsics must be \[0, 0, 0, 1\]"),
        (_set("extrinsics", [[1, 0, 0, 0], [0, 1, 0, 0]]), "extrinsics must be 4x4 or 3x4"),
        (_set("extrinsics", 0, 0, "one"), "extrinsics must be numbers"),
        (_set("width", 0), "width must be a positive integer"),
        (_set("height", 47.5), "height must be a positive integer"),
        (lambda entry: entry.pop("intrinsics"), "missing intrinsics"),
    ],
)
def test_cameras_json_validation_names_file_and_image(tmp_path, edit, message):
    good, bad = (as_entry(image) for image in make_posed_images()[:2])
    edit(bad)
    path = write_json(tmp_path / "cameras.json", {"images": [good, bad]})
    with pytest.raises(CameraFormatError, match=rf"{where(path)}: image 'view_1.png': {message}"):
        read_cameras_json(path)


def test_cameras_json_file_level_errors(tmp_path):
    entry = as_entry(make_posed_images()[0])
    path = write_json(tmp_path / "dup.json", {"images": [entry, entry]})
    with pytest.raises(CameraFormatError, match=rf"{where(path)}: .*'view_2.png' appears twice"):
        read_cameras_json(path)
    path = write_json(tmp_path / "list.json", [entry])
    with pytest.raises(CameraFormatError, match=rf"{where(path)}: .*'images' list"):
        read_cameras_json(path)
    path = tmp_path / "broken.json"
    path.write_text('{"images": [')
    with pytest.raises(CameraFormatError, match=rf"{where(path)}: not valid JSON"):
        read_cameras_json(path)
    path = write_json(tmp_path / "unnamed.json", {"images": [{**entry, "name": 3}]})
    with pytest.raises(CameraFormatError, match=rf"{where(path)}: image 0: needs a 'name'"):
        read_cameras_json(path)


# --- dispatch -------------------------------------------------------------------------------------


def test_read_cameras_dispatches_on_the_path(tmp_path):
    write_colmap_text(tmp_path / "sparse" / "0", CAMERAS, make_images())
    colmap = read_colmap(tmp_path / "sparse" / "0")
    assert read_cameras(tmp_path / "sparse" / "0") == colmap
    assert read_cameras(tmp_path / "sparse" / "0" / "images.txt") == colmap
    with pytest.raises(CameraFormatError, match=r"sub-folders: .*sparse.0"):
        read_cameras(tmp_path / "sparse")

    frames = [{"file_path": "a.png", "transform_matrix": np.eye(4).tolist()}]
    nerfstudio = write_json(tmp_path / "transforms.json", {**INTRINSICS, "frames": frames})
    renamed = write_json(tmp_path / "scene.json", {**INTRINSICS, "frames": frames})
    assert read_cameras(nerfstudio) == read_nerfstudio(nerfstudio) == read_cameras(renamed)
    assert read_cameras(nerfstudio)[0].name == "a.png"

    ours = write_json(tmp_path / "cams.json", {"images": [as_entry(make_posed_images()[0])]})
    assert read_cameras(ours) == read_cameras_json(ours)
    assert read_cameras(ours)[0].name == "view_2.png"

    other = tmp_path / "cams.yaml"
    other.write_text("images: []")
    with pytest.raises(CameraFormatError, match=rf"{where(other)}: cannot tell the camera format"):
        read_cameras(other)
    with pytest.raises(CameraFormatError, match="no such file or directory"):
        read_cameras(tmp_path / "missing.json")
    neither = write_json(tmp_path / "neither.json", {"poses": []})
    with pytest.raises(CameraFormatError, match=rf"{where(neither)}: .*'images' list.*'frames'"):
        read_cameras(neither)
