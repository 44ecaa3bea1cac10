"""Prediction on posed images (``mvdepth-predict``) and point-cloud export."""

from mvdepth.export.cameras import (
    CameraFormatError,
    PosedImage,
    read_cameras,
    read_cameras_json,
    read_colmap,
    read_nerfstudio,
)
from mvdepth.export.pointcloud import (
    EmptyCloudError,
    PointCloud,
    cloud_from_depth,
    export_cloud,
    filter_confidence,
    merge_clouds,
    render_preview,
    sample_cloud,
    voxel_downsample,
    write_glb,
    write_ply,
)
from mvdepth.export.predict import (
    PredictInputError,
    Prediction,
    load_posed_views,
    predict_depth,
    write_prediction,
)

__all__ = [
    "CameraFormatError",
    "EmptyCloudError",
    "PointCloud",
    "PosedImage",
    "PredictInputError",
    "Prediction",
    "cloud_from_depth",
    "export_cloud",
    "filter_confidence",
    "load_posed_views",
    "merge_clouds",
    "predict_depth",
    "read_cameras",
    "read_cameras_json",
    "read_colmap",
    "read_nerfstudio",
    "render_preview",
    "sample_cloud",
    "voxel_downsample",
    "write_glb",
    "write_ply",
    "write_prediction",
]
