"""Frozen DINOv2 backbone through timm.

Images in ``[0, 1]`` are ImageNet-normalised inside, patchified with patch 14 at any size that is a
multiple of 14 (the 37 x 37 position embedding of a 518-pixel model is resampled bicubically with
antialiasing, which reproduces DINOv2's and VGGT's interpolation), and the final-normed patch
tokens are returned. The backbone is frozen: no parameter takes gradients, it stays in eval mode
under ``model.train()``, and its forward builds no autograd graph.

One exception, for CPU proxies only (``trainable``): a small randomly initialised backbone
gives random features that a few hundred steps cannot fix from the outside, so the CPU study
may train its patch embedding (``patch_embed``) or all of it (``all``). The paper's presets
keep DINOv2 frozen (``none``).
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import timm
import torch
from timm.models.vision_transformer import checkpoint_filter_fn
from torch import Tensor, nn

from mvdepth.errors import ConfigError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
TRAINABLE = ("none", "patch_embed", "all")

DINOV2_MODELS = {
    "vits14": "vit_small_patch14_dinov2",
    "vits14_reg4": "vit_small_patch14_reg4_dinov2",
    "vitb14": "vit_base_patch14_dinov2",
    "vitb14_reg4": "vit_base_patch14_reg4_dinov2",
    "vitl14": "vit_large_patch14_dinov2",
    "vitl14_reg4": "vit_large_patch14_reg4_dinov2",
    "vitg14": "vit_giant_patch14_dinov2",
    "vitg14_reg4": "vit_giant_patch14_reg4_dinov2",
}
"""Short names -> timm model names (Meta's checkpoints are ``dinov2_<short>_pretrain.pth``)."""


def load_state_dict_file(path: str | Path, key: str | None = None) -> dict[str, Tensor]:
    """Read a ``.safetensors`` or torch checkpoint into a flat state dict (CPU tensors).

    ``torch.load`` runs with ``weights_only=True``: no code from the file ever runs. A file that
    is not a state dict (a text file, a Git LFS pointer, a pickled model object, a truncated
    download) raises :class:`~mvdepth.errors.ConfigError` naming the file and ``key``, the
    config key that gave it (``model.backbone.weights``)."""
    path = Path(path)
    given = f" (given as {key})" if key else ""
    if not path.is_file():
        raise FileNotFoundError(f"weights file not found: {path}{given}")
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.torch import load_file

        try:
            return load_file(str(path))
        except SafetensorError as error:
            raise _not_a_state_dict(path, given, f"safetensors: {error}") from None
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except OSError:
        raise  # unreadable (permissions, disk): the OS's message names the file
    except Exception as error:  # torch.load on foreign bytes fails in many types
        raise _not_a_state_dict(path, given, _load_failure(path, error)) from None
    for name in ("model", "state_dict"):
        if isinstance(state, dict) and isinstance(state.get(name), dict):
            state = state[name]
    if not isinstance(state, dict) or not all(torch.is_tensor(v) for v in state.values()):
        found = f"a {type(state).__name__}" if not isinstance(state, dict) else "non-tensors"
        raise _not_a_state_dict(path, given, f"it holds {found}, not a mapping of names to tensors")
    return state


BACKBONE_KEY = "model.backbone.weights"
"""The config key that names the backbone's checkpoint (named in its errors)."""


def _not_a_state_dict(path: Path, given: str, why: str) -> ConfigError:
    hint = (
        "; give a DINOv2 checkpoint such as Meta's dinov2_vitl14_reg4_pretrain.pth, a "
        ".safetensors file, 'timm' or none"
        if BACKBONE_KEY in given
        else ""
    )
    return ConfigError(f"{path}{given} is not a PyTorch state dict ({why}){hint}")


def _load_failure(path: Path, error: Exception) -> str:
    """Why ``torch.load`` refused ``path``, in one clause and without torch's advice to load it
    with ``weights_only=False`` (which would run code from the file)."""
    with open(path, "rb") as f:
        head = f.read(64)
    if head.startswith(b"version https://git-lfs"):
        return "a Git LFS pointer, not the file: fetch it with git lfs pull"
    found = re.findall(r"GLOBAL (\S+) was not an allowed global", str(error))
    if found:
        return (
            f"it pickles the Python object {found[0]}, which would run code when loaded; save "
            "the model's state_dict() instead"
        )
    if not head:
        return "the file is empty"
    return f"torch.load cannot read it: {type(error).__name__}"


class DinoBackbone(nn.Module):
    """A frozen DINOv2 ViT (timm) returning final-normed patch tokens.

    Args:
        name: a key of :data:`DINOV2_MODELS` (e.g. ``vitl14_reg4``) or a timm model name.
        weights: path to a checkpoint (Meta's DINOv2 ``.pth`` or a timm ``.pth``/``.safetensors``),
            ``"timm"`` for timm's pretrained weights (needs the network or the timm cache),
            ``"none"`` for a random backbone (warns), or ``None``: random without a warning, for
            a model whose weights are loaded from a trained run right after.
        img_size: the image size the position embedding is defined for (518 for DINOv2).
        overrides: architecture overrides passed to timm (``embed_dim``, ``depth``,
            ``num_heads``) to build small backbones for tests; only with ``weights="none"`` or a
            matching file.
        trainable: which part takes gradients: ``none`` (frozen, the paper's), ``patch_embed``
            (the patch projection; gradients flow through the frozen blocks) or ``all``.
    """

    def __init__(
        self,
        name: str = "vitl14_reg4",
        weights: str | Path | None = "none",
        img_size: int = 518,
        trainable: str = "none",
        **overrides: int,
    ):
        super().__init__()
        if trainable not in TRAINABLE:
            raise ValueError(f"backbone trainable must be one of {TRAINABLE}, got {trainable!r}")
        self.trainable = trainable
        timm_name = DINOV2_MODELS.get(name, name)
        if not str(timm_name).startswith("vit_") or "dinov2" not in str(timm_name):
            raise ValueError(
                f"backbone name {name!r} is not a DINOv2 model; use one of {sorted(DINOV2_MODELS)}"
            )
        pretrained = weights == "timm"
        try:
            self.vit = timm.create_model(
                timm_name,
                pretrained=pretrained,
                img_size=img_size,
                dynamic_img_size=True,
                num_classes=0,
                **overrides,
            )
        except Exception as error:  # download and cache failures come in many types
            if not pretrained:
                raise
            raise RuntimeError(
                f"could not get timm's pretrained weights for {timm_name}: {error}. Offline, pass "
                "a local DINOv2 checkpoint path as the backbone weights instead"
            ) from error
        if weights not in ("timm", "none", None):
            self.load_weights(weights)
        elif weights == "none":
            warnings.warn(
                f"backbone {timm_name} is randomly initialised (weights='none'); pass a DINOv2 "
                "checkpoint path or 'timm' for real features",
                stacklevel=2,
            )
        self.embed_dim = self.vit.embed_dim
        self.num_prefix_tokens = self.vit.num_prefix_tokens
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.requires_grad_(trainable == "all")
        if trainable == "patch_embed":
            self.vit.patch_embed.requires_grad_(True)
        self.eval()

    def load_weights(self, path: str | Path) -> None:
        """Load a DINOv2 (Meta or timm naming) checkpoint; every key must match."""
        state = load_state_dict_file(path, key=BACKBONE_KEY)
        state = checkpoint_filter_fn(state, self.vit)
        try:
            self.vit.load_state_dict(state, strict=True)
        except RuntimeError as error:
            name = self.vit.default_cfg.get("architecture")
            message = " ".join(str(error).split())
            raise ConfigError(
                f"{path} ({BACKBONE_KEY}) does not match backbone {name}: {message}"
            ) from None

    def train(self, mode: bool = True) -> DinoBackbone:
        """Stay in eval mode (DINOv2's layers behave the same either way; frozen or not)."""
        return super().train(False)

    def forward(self, images: Tensor) -> Tensor:
        """``images (N, 3, H, W)`` in ``[0, 1]``, H and W multiples of 14 -> ``(N, P, C)`` tokens.

        ``P = (H / 14) * (W / 14)`` patch tokens, row-major, after the final LayerNorm.
        """
        with torch.set_grad_enabled(self.trainable != "none" and torch.is_grad_enabled()):
            images = (images - self.mean.to(images.dtype)) / self.std.to(images.dtype)
            tokens = self.vit.forward_features(images)
            return tokens[:, self.num_prefix_tokens :]
