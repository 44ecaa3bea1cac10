"""Camera geometry: conventions (:mod:`.camera`) and scene normalisation (:mod:`.normalization`)."""

from mvdepth.geometry.camera import (
    ROTATION_TOLERANCE,
    camera_centers,
    crop_intrinsics,
    depth_to_world_points,
    invert_extrinsics,
    invert_intrinsics,
    lift,
    make_extrinsics,
    normalized_intrinsics,
    pixel_grid,
    project,
    resize_intrinsics,
    rotation_translation,
    unproject_depth,
    validate_cameras,
)
from mvdepth.geometry.normalization import (
    RULE_CAMERAS,
    RULE_DEPTH,
    NormalizedScene,
    normalize_scene,
)

__all__ = [
    "ROTATION_TOLERANCE",
    "RULE_CAMERAS",
    "RULE_DEPTH",
    "NormalizedScene",
    "camera_centers",
    "crop_intrinsics",
    "depth_to_world_points",
    "invert_extrinsics",
    "invert_intrinsics",
    "lift",
    "make_extrinsics",
    "normalize_scene",
    "normalized_intrinsics",
    "pixel_grid",
    "project",
    "resize_intrinsics",
    "rotation_translation",
    "unproject_depth",
    "validate_cameras",
]
