"""An interactive 3D viewer in the browser (viser, the library VGGT's demo uses).

It shows one or more :class:`Scene` objects side by side (a prediction and its ground truth): per
view a coloured point cloud and its camera frustum with the image, a confidence-percentile
slider (predictions), and a checkbox per view. Scenes come from a ``mvdepth-predict`` folder
(:func:`prediction_scene`), a run's validation sample (:func:`run_sample_scenes`, prediction and
ground truth) or a dataset sample (:func:`dataset_scene`). Coordinates are the scene's own world
frame (OpenCV axes, so "up" is -y); nothing is sent anywhere but to the browser that connects
(viser's share button, which would open a public tunnel, is removed).

Who may connect: :mod:`mvdepth.export.viewer_access` (only this machine's own page; a foreign
``Host`` or WebSocket ``Origin`` is refused). Reading a prediction never runs code from a file
(``.npy`` without pickles, ``prediction.json`` as JSON).
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvdepth.errors import ConfigError, UserError
from mvdepth.export.pointcloud import cloud_from_depth
from mvdepth.export.viewer_access import (
    RequestGuard,
    ViewerInputError,
    allowed_host_names,
    canonical_host,
    free_port,
    is_wildcard,
    listening_ports,
    no_share_url,
    viser_serve_guarded,
)
from mvdepth.geometry import camera_centers
from mvdepth.utils.cli import one_line

MAX_POINTS_PER_VIEW = 40_000
"""Points drawn per view at most (a regular subsample of the valid pixels): a browser stays fluid
with a few hundred thousand points."""

RECORD_KEYS = ("views", "cameras", "images")
"""What a ``prediction.json`` must hold for the viewer (``mvdepth-predict`` writes more)."""


@dataclass
class Scene:
    """What one side of the viewer shows, per view: ``images (H, W, 3)`` uint8 RGB,
    ``depths (H, W)`` z-depth in the cameras' units (0 or non-finite: no point),
    ``confidences (H, W)`` or ``None``, ``extrinsics (S, 4, 4)`` world-to-camera (OpenCV axes)
    and ``intrinsics (S, 3, 3)`` in pixels of each view."""

    label: str
    names: list[str]
    images: list[np.ndarray]
    depths: list[np.ndarray]
    extrinsics: np.ndarray
    intrinsics: np.ndarray
    confidences: list[np.ndarray] | None = None
    confidence_percentile: float = 0.0
    """Where the confidence slider starts (a prediction: the percentile its cloud was filtered
    at, ``mvdepth-predict --confidence-percentile``), so the viewer first shows that cloud."""

    def __post_init__(self) -> None:
        count = len(self.names)
        sizes = {len(self.images), len(self.depths), len(self.extrinsics), len(self.intrinsics)}
        if self.confidences is not None:
            sizes.add(len(self.confidences))
        if sizes != {count} or count == 0:
            raise ViewerInputError(
                f"scene {self.label!r}: every per-view list needs {count} entries"
            )


def read_prediction_record(record_path: Path) -> dict[str, Any]:
    """``prediction.json`` as a dict with :data:`RECORD_KEYS` checked: ``cameras`` and
    ``images`` are path strings, ``views`` a non-empty list of image names. Raises
    :class:`ViewerInputError` naming the file and what is wrong (not JSON, not an object, a key
    missing or of the wrong type)."""
    try:
        record = json.loads(record_path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise ViewerInputError(f"{record_path}: not JSON (not UTF-8 text)") from None
    except json.JSONDecodeError as error:
        raise ViewerInputError(
            f"{record_path}: not JSON ({error.msg} at line {error.lineno} column {error.colno})"
        ) from None
    if not isinstance(record, dict):
        raise ViewerInputError(
            f"{record_path}: a JSON {type(record).__name__}, not the object mvdepth-predict writes"
        )
    missing = [key for key in RECORD_KEYS if key not in record]
    if missing:
        raise ViewerInputError(
            f"{record_path}: no {', '.join(map(repr, missing))} key (not written by "
            "mvdepth-predict?)"
        )
    for key in ("cameras", "images"):
        if not isinstance(record[key], str) or not record[key]:
            raise ViewerInputError(f"{record_path}: {key!r} must be a path, got {record[key]!r}")
    views = record["views"]
    if not isinstance(views, list) or not views:
        raise ViewerInputError(f"{record_path}: 'views' must be a non-empty list of image names")
    for name in views:
        if not isinstance(name, str) or not name:
            raise ViewerInputError(f"{record_path}: view {name!r} is not an image name")
    return record


def _map_path(folder: Path, kind: str, name: str, record_path: Path) -> Path:
    """Where view ``name``'s ``kind`` map is (``<folder>/<kind>/<output_stem(name)>.npy``,
    mvdepth-predict's naming); :class:`ViewerInputError` if that is not inside ``folder/kind``
    (a view name that climbs out of it is never followed)."""
    from mvdepth.export.predict import output_stem

    try:
        stem = output_stem(name)
    except UserError as error:
        raise ViewerInputError(f"{record_path}: view {name!r}: {one_line(error)}") from None
    inside = Path(os.path.normpath(folder / kind))
    path = Path(os.path.normpath(inside / f"{stem}.npy"))
    if inside not in path.parents:
        raise ViewerInputError(f"{record_path}: view {name!r} names a file outside {inside}")
    return path


def _read_map(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A view's ``what`` map (depth, confidence) from ``path``: an ``.npy`` array of numbers of
    ``shape`` (its image's), never unpickled. Raises :class:`ViewerInputError` naming it."""
    try:
        array = np.load(path, allow_pickle=False)  # a .npy is data: never run a pickle
    except FileNotFoundError:
        raise ViewerInputError(f"{path}: no such file (the {what} of a view in its folder's "
                               "prediction.json)") from None  # fmt: skip
    except (ValueError, OSError, EOFError) as error:
        raise ViewerInputError(f"{path}: not a .npy array ({one_line(error)})") from None
    if not isinstance(array, np.ndarray):  # an .npz archive under a .npy name
        array.close()
        raise ViewerInputError(f"{path}: an .npz archive, not a .npy array")
    if array.shape != shape or array.dtype.kind not in "fiu":
        raise ViewerInputError(
            f"{path}: a {what} map of shape {array.shape} ({array.dtype}), not numbers of shape "
            f"{shape} like its image"
        )
    return array


def prediction_scene(folder: str | Path) -> Scene:
    """The prediction in a ``mvdepth-predict`` output folder (its ``prediction.json`` names
    the images, the cameras and the views). Raises :class:`ViewerInputError` naming the file for
    a missing folder or record, a record that is not what mvdepth-predict writes
    (:func:`read_prediction_record`), cameras or images that cannot be read, or a depth or
    confidence map that is missing or not an array of its image's size."""
    from mvdepth.export.predict import load_posed_views

    folder = Path(folder)
    record_path = folder / "prediction.json"
    if not folder.is_dir():
        raise ViewerInputError(f"{folder}: no such folder (give a mvdepth-predict --out folder)")
    if not record_path.is_file():
        raise ViewerInputError(f"{folder}: no prediction.json (is it a mvdepth-predict --out?)")
    record = read_prediction_record(record_path)
    try:
        posed = load_posed_views(record["cameras"], record["images"])
    except (UserError, OSError) as error:
        raise ViewerInputError(f"{record_path}: its cameras or images: {one_line(error)}") from None
    views = {v.name: v for v in posed}
    missing = [name for name in record["views"] if name not in views]
    if missing:
        raise ViewerInputError(f"{record_path}: views {missing[:3]} are no longer in the images")
    names = list(record["views"])

    def maps(kind: str) -> list[np.ndarray]:
        return [
            _read_map(_map_path(folder, kind, n, record_path), views[n].image.shape[:2], kind)
            for n in names
        ]

    return Scene(
        label="prediction",
        names=names,
        images=[views[n].image for n in names],
        depths=maps("depth"),
        confidences=maps("confidence"),
        extrinsics=np.stack([views[n].extrinsics for n in names]),
        intrinsics=np.stack([views[n].intrinsics for n in names]),
        confidence_percentile=float(record.get("confidence_percentile") or 0.0),
    )


def item_scene(
    item: dict,
    label: str = "ground truth",
    depth: torch.Tensor | None = None,
    confidence: torch.Tensor | None = None,
) -> Scene:
    """A dataset item (its normalised frame) with its own depth, or with a prediction's
    ``depth``/``confidence`` ``(S, H, W)`` in its place."""
    images = (item["images"].permute(0, 2, 3, 1).clamp(0, 1) * 255).round().byte().numpy()
    depths = (item["depths"] * item["valid"] if depth is None else depth).float().numpy()
    return Scene(
        label=label,
        names=[str(f) for f in item["frames"]],
        images=list(images),
        depths=list(depths),
        confidences=None if confidence is None else list(confidence.float().numpy()),
        extrinsics=item["extrinsics"].double().numpy(),
        intrinsics=item["intrinsics"].double().numpy(),
    )


@torch.no_grad()
def run_sample_scenes(run: str | Path, index: int = 0) -> list[Scene]:
    """A run's prediction on sample ``index`` of its first validation set, and that sample's
    ground truth."""
    from mvdepth.data import collate_views
    from mvdepth.runs import load_model
    from mvdepth.validation import build_val_sets

    model, cfg, _ = load_model(run)
    val_sets = build_val_sets(cfg, items=index + 1)
    if not val_sets:
        raise ViewerInputError(f"{run}: its config has no data.val set to take a sample from")
    label, (dataset, count) = next(iter(val_sets.items()))
    if not 0 <= index < count:
        raise ViewerInputError(
            f"--index {index}: validation set {label} of {run} has {count} samples"
        )
    item = dataset[index]
    batch = collate_views([item])
    out = model(batch["images"], batch["extrinsics"], batch["intrinsics"])
    prediction = item_scene(item, "prediction", out["depth"][0], out["depth_conf"][0])
    return [prediction, item_scene(item)]


def write_sheets(prediction: Scene, truth: Scene, folder: str | Path) -> list[Path]:
    """A contact sheet per view (:func:`mvdepth.export.predict.contact_sheet`): the image, the
    predicted depth and confidence, and the error against ``truth`` (normalised units)."""
    from mvdepth.export.predict import contact_sheet

    paths = []
    for i, name in enumerate(prediction.names):
        confidence = None if prediction.confidences is None else prediction.confidences[i]
        paths.append(
            contact_sheet(
                Path(folder) / f"{i:03d}.png",
                prediction.images[i],
                prediction.depths[i],
                confidence,
                truth.depths[i],
                "normalised units",
                f"view {name}",
            )  # fmt: skip
        )
    return paths


def dataset_scene(
    name: str,
    root: str | None = None,
    split: str = "val",
    index: int = 0,
    views: int = 4,
    size: tuple[int, int] = (392, 518),
) -> Scene:
    """The ground truth of one dataset sample. Raises :class:`ViewerInputError` for a dataset
    that cannot be built from these arguments or an ``index`` past its end."""
    from mvdepth.data import build_dataset

    try:
        dataset = build_dataset(name, root, split, num_views=views, image_size=tuple(size))
    except ConfigError as error:  # build_dataset's own checks (name, split, root): say which
        raise ViewerInputError(f"--dataset {name}: {error}") from None
    if not 0 <= index < len(dataset):
        raise ViewerInputError(f"--index {index}: dataset {name} has {len(dataset)} samples")
    return item_scene(dataset[index])


def _view_cloud(scene: Scene, i: int, max_points: int):
    """``(points, colors, confidence)`` of view ``i``, a regular subsample of its valid pixels."""
    depth = torch.from_numpy(np.ascontiguousarray(scene.depths[i], dtype=np.float32))[None]
    image = torch.from_numpy(scene.images[i]).permute(2, 0, 1).float().div(255)[None]
    confidence = None
    if scene.confidences is not None:
        confidence = torch.from_numpy(np.asarray(scene.confidences[i], np.float32))[None]
    cloud = cloud_from_depth(
        depth,
        torch.from_numpy(scene.extrinsics[i : i + 1]),
        torch.from_numpy(scene.intrinsics[i : i + 1]),
        image,
        confidence=confidence,
    )
    step = max(1, int(np.ceil(len(cloud) / max_points)))
    keep = np.arange(0, len(cloud), step)
    return (
        cloud.points[keep],
        cloud.colors[keep],
        (None if cloud.confidence is None else cloud.confidence[keep]),
    )


class Viewer:
    """A viser server showing ``scenes`` side by side (each shifted along +x past the previous
    one); bound to ``host`` (loopback by default: nothing is exposed to the network) on
    ``port`` (the next free one if taken, :func:`free_port`; ``0``: any). ``url`` is where to
    point a browser; with ``host`` ``0.0.0.0`` (all interfaces) it is the loopback URL and
    ``network_url`` the one to give others (this machine's name; its IP address works too).

    Guaranteed: every request is checked by :func:`request_refusal` with
    :func:`allowed_host_names` of ``host`` before viser sees it (a foreign ``Host`` gets 421, a
    foreign or missing WebSocket ``Origin`` 403), answers carry :data:`SECURITY_HEADERS`, and
    viser's share button and share requests are disabled. A port forward must keep the port
    number (``ssh -L 8080:localhost:8080``): the ``Host`` a browser sends names the port it
    opened. Raises :class:`ViewerInputError` for no scenes or a host/port it cannot serve on,
    ``RuntimeError`` if viser started its server in a way this guard does not cover.
    """

    def __init__(
        self,
        scenes: list[Scene],
        host: str = "127.0.0.1",
        port: int = 8080,
        max_points: int = MAX_POINTS_PER_VIEW,
        point_size: float | None = None,
    ):
        import viser

        if not scenes:
            raise ViewerInputError("the viewer needs at least one scene")
        port = free_port(host, port)
        names = allowed_host_names(host)
        with viser_serve_guarded(RequestGuard(names)) as started:
            self.server = viser.ViserServer(host=host, port=port, verbose=False)
        if self.server.get_port() not in listening_ports(started):
            self.server.stop()
            raise RuntimeError(
                f"viser {viser.__version__} did not start its server through "
                "websockets.asyncio.server.serve: mvdepth-view cannot check who connects (it "
                "is written for viser 1.1.1)"
            )
        # The share button would tunnel the scene to share.viser.studio for anyone to see.
        self.server.request_share_url = no_share_url
        self.server.gui.configure_theme(show_share_button=False)
        bound = self.server.get_port()
        shown = canonical_host(host)
        if is_wildcard(host):
            shown = "127.0.0.1"
        elif ":" in shown:
            shown = f"[{shown}]"
        self.url = f"http://{shown}:{bound}"
        self.network_url = f"http://{socket.gethostname()}:{bound}" if is_wildcard(host) else None
        try:
            self._draw(scenes, max_points, point_size)
        except BaseException:  # not left serving half a scene in a daemon thread
            self.server.stop()
            raise

    def _draw(self, scenes: list[Scene], max_points: int, point_size: float | None) -> None:
        import viser.transforms as tf

        self.server.scene.set_up_direction("-y")  # OpenCV world: y points down
        self._clouds: dict[tuple[int, int], tuple] = {}
        self._handles: dict[tuple[int, int], list] = {}
        # Every cloud starts as filtered as the most filtered scene was written (the slider's).
        self.percentile = max(float(s.confidence_percentile) for s in scenes)
        centres = [camera_centers(torch.from_numpy(s.extrinsics)).numpy() for s in scenes]
        extent = max(float(np.ptp(np.concatenate(centres), axis=0).max()), 1e-3)
        shift = 0.0
        for k, scene in enumerate(scenes):
            clouds = [_view_cloud(scene, i, max_points) for i in range(len(scene.names))]
            points = np.concatenate([c[0] for c in clouds]) if clouds else np.zeros((0, 3))
            size = max(float(np.ptp(points, axis=0).max()) if len(points) else 0.0, extent)
            offset = np.array([shift, 0.0, 0.0])
            shift += 1.3 * size
            radius = point_size or size / 900
            for i, cloud in enumerate(clouds):
                self._clouds[k, i] = (cloud, offset, radius, f"/{scene.label}/{i:03d}")
                self._handles[k, i] = [self._draw_cloud(k, i, self.percentile)]
                height, width = scene.images[i].shape[:2]
                fy = scene.intrinsics[i][1, 1]
                c2w = np.linalg.inv(scene.extrinsics[i])
                self._handles[k, i].append(
                    self.server.scene.add_camera_frustum(
                        f"/{scene.label}/{i:03d}/camera",
                        fov=float(2 * np.arctan(height / (2 * fy))),
                        aspect=width / height,
                        scale=0.15 * extent,
                        image=scene.images[i],
                        wxyz=tf.SO3.from_matrix(c2w[:3, :3]).wxyz,
                        position=c2w[:3, 3] + offset,
                    )
                )
        self._frame_view(scenes)
        self._gui(scenes)

    def _frame_view(self, scenes: list[Scene]) -> None:
        """Open behind the first camera, looking at the middle of everything drawn."""
        drawn = [cloud[0] + offset for cloud, offset, _, _ in self._clouds.values()]
        points = np.concatenate(drawn) if drawn else np.zeros((1, 3))
        target = np.median(points, axis=0) if len(points) else np.zeros(3)
        first = np.linalg.inv(scenes[0].extrinsics[0])[:3, 3]
        camera = self.server.initial_camera
        camera.look_at = tuple(float(x) for x in target)
        camera.position = tuple(float(x) for x in first + 1.5 * (first - target))
        camera.up = (0.0, -1.0, 0.0)

    def _draw_cloud(self, k: int, i: int, percentile: float):
        (points, colors, confidence), offset, radius, name = self._clouds[k, i]
        if confidence is not None and percentile > 0 and len(confidence):
            keep = confidence >= np.percentile(confidence, percentile)
            points, colors = points[keep], colors[keep]
        return self.server.scene.add_point_cloud(
            f"{name}/points", (points + offset).astype(np.float32), colors, point_size=radius
        )

    def _gui(self, scenes: list[Scene]) -> None:
        gui = self.server.gui
        gui.add_markdown(" | ".join(f"**{s.label}** ({len(s.names)} views)" for s in scenes))
        if any(s.confidences is not None for s in scenes):
            slider = gui.add_slider("confidence percentile", 0, 95, 5, self.percentile)

            @slider.on_update
            def _(_event) -> None:
                for (k, i), handles in self._handles.items():
                    visible = handles[0].visible
                    handles[0].remove()
                    handles[0] = self._draw_cloud(k, i, float(slider.value))
                    handles[0].visible = visible

        with gui.add_folder("views"):
            for (k, i), handles in self._handles.items():
                box = gui.add_checkbox(f"{scenes[k].label}: {scenes[k].names[i]}", True)

                def toggle(_event, handles=handles, box=box) -> None:
                    for handle in handles:
                        handle.visible = box.value

                box.on_update(toggle)

    def close(self) -> None:
        """Stop the server and its threads."""
        self.server.stop()

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
