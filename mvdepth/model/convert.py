"""Import an official VGGT checkpoint (the released ``model.pt``) into :class:`MVDepthModel`.

Kept: the aggregator (its DINOv2 ``patch_embed`` goes through timm's DINOv2 filter, which moves
the register tokens and splits the class position embedding) and the depth head; module names
are otherwise VGGT's. Dropped: the camera, point and track heads. Strict on what is kept: every
model key must be filled with a tensor of the right shape and every kept key must land; the
modules VGGT lacks (:attr:`MVDepthModel.ADDED_PREFIXES`, e.g. a Plücker ray embedding) are filled
with zeros, their initialisation, so the converted model computes what VGGT does.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import torch
from timm.models.vision_transformer import checkpoint_filter_fn
from torch import Tensor

from mvdepth.model.depth_model import MVDepthModel

KEPT_PREFIXES = ("aggregator.", "depth_head.")
DROPPED_PREFIXES = ("camera_head.", "point_head.", "track_head.")
_BACKBONE = "aggregator.patch_embed."
_BACKBONE_TARGET = "aggregator.patch_embed.vit."


@dataclass
class ConversionReport:
    """What :func:`convert_vggt_state_dict` did, by top-level module."""

    mapped: Counter = field(default_factory=Counter)
    dropped: Counter = field(default_factory=Counter)
    added: Counter = field(default_factory=Counter)

    def __str__(self) -> str:
        lines = [f"mapped {sum(self.mapped.values())} tensors:"]
        lines += [f"  {name}: {count}" for name, count in sorted(self.mapped.items())]
        lines.append(f"dropped {sum(self.dropped.values())} tensors:")
        lines += [f"  {name}: {count}" for name, count in sorted(self.dropped.items())]
        if self.added:
            lines.append(f"added {sum(self.added.values())} zero tensors (not in VGGT):")
            lines += [f"  {name}: {count}" for name, count in sorted(self.added.items())]
        return "\n".join(lines)


def _group(key: str) -> str:
    parts = key.split(".")
    return ".".join(parts[:2]) if parts[0] == "aggregator" else parts[0]


def convert_vggt_state_dict(
    state: dict[str, Tensor], model: MVDepthModel
) -> tuple[dict[str, Tensor], ConversionReport]:
    """Map a VGGT state dict onto ``model``'s names (``model`` may live on the meta device).

    Raises:
        ValueError: unknown keys, or anything missing or mis-shaped for the model.
    """
    for key in ("model", "state_dict"):
        if isinstance(state.get(key), dict):
            state = state[key]
    report = ConversionReport()
    mapped: dict[str, Tensor] = {}
    backbone: dict[str, Tensor] = {}
    unknown = []
    for key, value in state.items():
        if key.startswith(_BACKBONE):
            backbone[key[len(_BACKBONE) :]] = value
        elif key.startswith(KEPT_PREFIXES):
            mapped[key] = value
            report.mapped[_group(key)] += 1
        elif key.startswith(DROPPED_PREFIXES):
            report.dropped[_group(key)] += 1
        else:
            unknown.append(key)
    if unknown:
        raise ValueError(f"unknown VGGT keys (not aggregator/heads): {unknown[:5]}")
    if not backbone:
        raise ValueError("the checkpoint has no aggregator.patch_embed.* (DINOv2) weights")
    vit = model.aggregator.patch_embed.vit
    for key, value in checkpoint_filter_fn(dict(backbone), vit).items():
        mapped[_BACKBONE_TARGET + key] = value
    report.mapped["aggregator.patch_embed"] = len(backbone)

    expected = {k: v.shape for k, v in model.state_dict().items()}
    for key in expected:
        if key.startswith(model.ADDED_PREFIXES) and key not in mapped:
            mapped[key] = torch.zeros(expected[key])
            report.added[_group(key)] += 1
    missing = sorted(set(expected) - set(mapped))
    extra = sorted(set(mapped) - set(expected))
    wrong = [k for k in set(expected) & set(mapped) if tuple(mapped[k].shape) != tuple(expected[k])]
    if missing or extra or wrong:
        raise ValueError(
            f"checkpoint does not fit the model: missing {missing[:5]} ({len(missing)}), "
            f"unexpected {extra[:5]} ({len(extra)}), wrong shape {sorted(wrong)[:5]} ({len(wrong)})"
        )
    return {k: mapped[k].contiguous() for k in expected}, report
