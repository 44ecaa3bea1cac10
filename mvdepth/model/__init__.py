"""The depth model: backbone, blocks, aggregator, DPT head, builder and VGGT weight import."""

from mvdepth.model.aggregator import Aggregator
from mvdepth.model.backbone import DINOV2_MODELS, DinoBackbone
from mvdepth.model.build import build_model, load_model_weights
from mvdepth.model.depth_model import MVDepthModel
from mvdepth.model.dpt_head import DPTHead

__all__ = [
    "DINOV2_MODELS",
    "Aggregator",
    "DPTHead",
    "DinoBackbone",
    "MVDepthModel",
    "build_model",
    "load_model_weights",
]
