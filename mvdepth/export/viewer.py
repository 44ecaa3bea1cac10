"""An interactive 3D viewer in the browser (viser, the library VGGT's demo uses).

It shows one or more :class:`Scene` objects side by side (a prediction and its ground truth): per
view a coloured point cloud and its camera frustum with the image, a confidence-percentile
slider (predictions), and a checkbox per view. Scenes come from a ``mvdepth-predict`` folder
(:func:`prediction_scene`), a run's validation sample (:func:`run_sample_scenes`, prediction and
ground truth) or a dataset sample (:func:`dataset_scene`). Coordinates are the scene's own world
frame (OpenCV axes, so "up" is -y); nothing is sent anywhere but to the browser that connects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from mvdepth.export.pointcloud import cloud_from_depth
from mvdepth.geometry import camera_centers

MAX_POINTS_PER_VIEW = 40_000
"""Points drawn per view at most (a regular subsample of the valid pixels): a browser stays fluid
with a few hundred thousand points."""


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

    def __post_init__(self) -> None:
        count = len(self.names)
        sizes = {len(self.images), len(self.depths), len(self.extrinsics), len(self.intrinsics)}
        if self.confidences is not None:
            sizes.add(len(self.confidences))
        if sizes != {count} or count == 0:
            raise ValueError(f"scene {self.label!r}: every per-view list needs {count} entries")


def prediction_scene(folder: str | Path) -> Scene:
    """The prediction in a ``mvdepth-predict`` output folder (its ``prediction.json`` names
    the images, the cameras and the views)."""
    from mvdepth.export.predict import load_posed_views, output_stem

    folder = Path(folder)
    record_path = folder / "prediction.json"
    if not record_path.is_file():
        raise FileNotFoundError(f"{folder}: no prediction.json (is it a mvdepth-predict --out?)")
    record = json.loads(record_path.read_text())
    views = {v.name: v for v in load_posed_views(record["cameras"], record["images"])}
    missing = [name for name in record["views"] if name not in views]
    if missing:
        raise FileNotFoundError(f"{record_path}: views {missing[:3]} are no longer in the images")
    names = list(record["views"])
    stems = [output_stem(name) for name in names]
    return Scene(
        label="prediction",
        names=names,
        images=[views[n].image for n in names],
        depths=[np.load(folder / "depth" / f"{s}.npy") for s in stems],
        confidences=[np.load(folder / "confidence" / f"{s}.npy") for s in stems],
        extrinsics=np.stack([views[n].extrinsics for n in names]),
        intrinsics=np.stack([views[n].intrinsics for n in names]),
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
        raise ValueError(f"{run}: its config has no data.val set to take a sample from")
    label, (dataset, count) = next(iter(val_sets.items()))
    if index >= count:
        raise ValueError(f"{run}: validation set {label} has {count} samples, not {index + 1}")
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
    """The ground truth of one dataset sample."""
    from mvdepth.data import build_dataset

    dataset = build_dataset(name, root, split, num_views=views, image_size=tuple(size))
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
    ``port`` (the next free one if taken). ``url`` is where to point a browser."""

    def __init__(
        self,
        scenes: list[Scene],
        host: str = "127.0.0.1",
        port: int = 8080,
        max_points: int = MAX_POINTS_PER_VIEW,
        point_size: float | None = None,
    ):
        import viser
        import viser.transforms as tf

        if not scenes:
            raise ValueError("the viewer needs at least one scene")
        self.server = viser.ViserServer(host=host, port=port, verbose=False)
        self.server.scene.set_up_direction("-y")  # OpenCV world: y points down
        self.url = f"http://{host}:{self.server.get_port()}"
        self._clouds: dict[tuple[int, int], tuple] = {}
        self._handles: dict[tuple[int, int], list] = {}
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
                self._handles[k, i] = [self._draw_cloud(k, i, 0.0)]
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
            slider = gui.add_slider("confidence percentile", 0, 95, 5, 0)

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
        self.server.stop()
