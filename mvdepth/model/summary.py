"""Parameter counts of a model (works on the meta device: nothing is allocated)."""

from __future__ import annotations

from mvdepth.model.depth_model import MVDepthModel


def parameter_counts(model: MVDepthModel) -> dict[str, int]:
    """Counts: ``total``, ``backbone`` (frozen), ``aggregator`` (without it), ``head``,
    ``trainable``."""

    def count(module) -> int:
        return sum(p.numel() for p in module.parameters())

    backbone = count(model.aggregator.patch_embed)
    return {
        "total": count(model),
        "backbone": backbone,
        "aggregator": count(model.aggregator) - backbone,
        "head": count(model.depth_head),
        "trainable": sum(p.numel() for p in model.parameters() if p.requires_grad),
    }
