"""Build the model from a Hydra/OmegaConf config (``mvdepth/configs/model/*.yaml`` and
``mvdepth/configs/pe``)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from mvdepth.errors import UserError
from mvdepth.model.aggregator import Aggregator
from mvdepth.model.backbone import DinoBackbone, load_state_dict_file
from mvdepth.model.depth_model import MVDepthModel
from mvdepth.model.dpt_head import DPTHead


class ModelMismatchError(UserError, ValueError):
    """A weights file of another model than the config builds (other sizes or names)."""


def check_weights_fit(model, state: Mapping, source: str | Path) -> None:
    """Refuse ``state`` whose tensors have other shapes than ``model``'s of the same name (a
    run of another size), naming the file, how many differ and one of them; torch's own error
    is a list of every mismatch."""
    own = model.state_dict()
    differ = [
        (name, list(tensor.shape), list(own[name].shape))
        for name, tensor in state.items()
        if name in own and tuple(tensor.shape) != tuple(own[name].shape)
    ]
    if differ:
        name, stored, built = differ[0]
        raise ModelMismatchError(
            f"{source}: weights of another model than its config builds: {len(differ)} tensors "
            f"differ in shape (e.g. {name}: {stored} in the file, {built} in the model); load it "
            "with the config of the run it comes from"
        )


def _plain(cfg) -> dict:
    """OmegaConf node or mapping -> plain dict (lists stay lists)."""
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            return OmegaConf.to_container(cfg, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf comes with hydra-core
        pass
    return dict(cfg)


def build_model(cfg: Mapping) -> MVDepthModel:
    """Build :class:`MVDepthModel` from a config with ``model`` and ``pe`` entries.

    ``cfg.model`` has ``backbone`` (``name``, ``weights``, ``img_size``, optional size
    overrides), ``aggregator`` (block hyper-parameters, ``pe_blocks``,
    ``gradient_checkpointing``), ``head`` (``features``, ``out_channels``,
    ``intermediate_layer_idx``, ``frames_chunk_size``) and optional ``weights``: a file of this
    model's state dict (e.g. from ``tools/convert_vggt_checkpoint.py``) loaded strictly.
    ``cfg.pe`` is a preset name or a ``{name, qk, vo}`` mapping.
    """
    cfg = _plain(cfg)
    model_cfg, pe_cfg = _plain(cfg["model"]), cfg["pe"]
    backbone_cfg = dict(model_cfg["backbone"])
    if backbone_cfg["weights"] == REQUIRED:
        if not model_cfg["weights"]:
            raise ValueError(
                "model.backbone.weights is required by this experiment (its DINOv2 is "
                "pretrained): give a DINOv2 checkpoint (e.g. dinov2_vitl14_reg4_pretrain.pth), "
                "'timm', or model.weights (a whole model, e.g. converted VGGT-1B); "
                "model.backbone.weights=none trains on a random backbone (smoke tests only)"
            )
        backbone_cfg["weights"] = None  # model.weights below holds the backbone too
    backbone = DinoBackbone(
        name=backbone_cfg.pop("name"),
        weights=backbone_cfg.pop("weights"),  # None: loaded from a run right after
        img_size=backbone_cfg.pop("img_size"),
        **backbone_cfg,
    )
    agg_cfg = dict(model_cfg["aggregator"])
    head_cfg = dict(model_cfg["head"])
    layers = tuple(head_cfg["intermediate_layer_idx"])
    aggregator = Aggregator(backbone, output_layers=layers, **agg_cfg)
    head = DPTHead(dim_in=2 * aggregator.camera_token.shape[-1], **head_cfg)
    model = MVDepthModel(
        aggregator, head, encoding=_plain(pe_cfg) if isinstance(pe_cfg, Mapping) else pe_cfg
    )
    weights = model_cfg["weights"]
    if weights:
        load_model_weights(model, weights)
    return model


REQUIRED = "required"
"""``model.backbone.weights: required``: a preset that trains on a pretrained DINOv2 (the paper's)
names no default file, and the model refuses to build until one is given."""


def load_model_weights(model: MVDepthModel, path: str | Path) -> None:
    """Load a full mvdepth state dict strictly (clear error on any missing/unexpected key).

    One exception: a file with none of the modules VGGT lacks (:attr:`MVDepthModel.ADDED_PREFIXES`,
    e.g. a converted VGGT checkpoint loaded into a ``plucker`` model) leaves them at their zero
    initialisation.
    """
    state = load_state_dict_file(path)
    check_weights_fit(model, state, path)
    missing, unexpected = model.load_state_dict(state, strict=False)
    if not any(key.startswith(model.ADDED_PREFIXES) for key in state):
        missing = [key for key in missing if not key.startswith(model.ADDED_PREFIXES)]
    if missing or unexpected:
        raise ModelMismatchError(
            f"{path}: does not match the model: {len(missing)} missing keys "
            f"(e.g. {missing[:3]}), {len(unexpected)} unexpected keys (e.g. {unexpected[:3]})"
        )
