"""The multi-view depth model: frozen DINOv2 -> aggregator with a camera-aware PE -> DPT head."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from mvdepth.geometry import validate_cameras
from mvdepth.model.aggregator import ATTENTION_KINDS, Aggregator, grid_size
from mvdepth.model.dpt_head import DPTHead
from mvdepth.model.ray_embedding import RayEmbedding
from mvdepth.pe import EncodingSpec, PEContext, resolve_encoding


class MVDepthModel(nn.Module):
    """VGGT's depth path with the positional encoding of the attention swappable.

    Args:
        aggregator: the trunk (holds the frozen backbone as ``aggregator.patch_embed``).
        depth_head: DPT head over ``2 * embed_dim`` channels.
        encoding: PE preset name, ``{"qk", "vo"}`` mapping or spec (see :mod:`mvdepth.pe`).
            An encoding with a ``ray_map`` (``plucker``) also gets ``ray_embedding``
            (:class:`~mvdepth.model.ray_embedding.RayEmbedding`), added to the patch tokens.

    ``check_cameras`` (default on): validate the cameras in every forward. The trainer turns it
    off and checks each batch on the CPU instead, so a training forward never waits for the GPU.
    """

    check_cameras: bool = True
    ADDED_PREFIXES = ("ray_embedding.",)
    """Modules VGGT does not have; they start at zero, so weights without them (a converted VGGT
    checkpoint, a model trained with another PE) load and leave them at zero."""

    def __init__(
        self,
        aggregator: Aggregator,
        depth_head: DPTHead,
        encoding: str | Mapping | EncodingSpec = "rope",
    ):
        super().__init__()
        self.aggregator = aggregator
        self.depth_head = depth_head
        self.encoding = resolve_encoding(encoding)
        self.encoding.check_head_dim(aggregator.head_dim)
        self.ray_embedding = None
        if self.encoding.ray_map != "none":
            self.ray_embedding = RayEmbedding(
                aggregator.camera_token.shape[-1], self.encoding.ray_map
            )
        missing = set(depth_head.intermediate_layer_idx) - set(aggregator.output_layers)
        if missing:
            raise ValueError(
                f"depth head needs aggregator layers {sorted(missing)} it does not keep"
            )

    def forward(
        self,
        images: Tensor,
        extrinsics: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> dict[str, Tensor]:
        """Predict per-view depth.

        Args:
            images: ``(B, S, 3, H, W)`` RGB in ``[0, 1]``; H, W multiples of 14.
            extrinsics: ``(B, S, 4, 4)`` world-to-camera, OpenCV axes. Depth comes out in the
                units of these cameras (normalise the scene first, see
                :func:`mvdepth.geometry.normalize_scene`). May be omitted when
                :attr:`needs_cameras` is false (``rope``, ``none``).
            intrinsics: ``(B, S, 3, 3)`` in pixels of these ``H x W`` images.

        Returns:
            ``{"depth": (B, S, H, W), "depth_conf": (B, S, H, W)}``; depth is z-depth (> 0),
            confidence is > 1.
        """
        H, W = images.shape[-2:]
        layers = self.aggregate(images, extrinsics, intrinsics)
        # The head runs in float32 even under autocast, as VGGT's.
        with torch.autocast(device_type=images.device.type, enabled=False):
            layers = {i: layers[i].float() for i in self.depth_head.intermediate_layer_idx}
            depth, confidence = self.depth_head(layers, (H, W), self.aggregator.patch_start_idx)
        return {"depth": depth, "depth_conf": confidence}

    def aggregate(
        self,
        images: Tensor,
        extrinsics: Tensor | None = None,
        intrinsics: Tensor | None = None,
    ) -> dict[int, Tensor]:
        """The trunk alone (what VGGT calls the aggregator): ``{layer: (B, S, T, 2C)}`` for the
        aggregator's ``output_layers``; arguments as in :meth:`forward`. The cameras are
        checked (a few host-device syncs on a GPU) unless ``check_cameras`` is off."""
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"images must be (B, S, 3, H, W), got {tuple(images.shape)}")
        B, S, _, H, W = images.shape
        grid = grid_size((H, W))
        if extrinsics is not None and extrinsics.shape[:2] != (B, S):
            shape = tuple(extrinsics.shape)
            raise ValueError(f"extrinsics must be ({B}, {S}, 4, 4) to match images, got {shape}")
        if extrinsics is not None and self.check_cameras:
            validate_cameras(extrinsics, intrinsics)
        patch_offsets = None
        if self.ray_embedding is not None:
            if extrinsics is None or intrinsics is None:
                raise ValueError(f"encoding '{self.encoding}' embeds rays: pass the cameras")
            patch_offsets = self.ray_embedding(extrinsics, intrinsics, (H, W))
        # One context per distinct encoding: its camera matrices are computed once per forward
        # and shared by all blocks that use it.
        built: dict[EncodingSpec, PEContext] = {}
        contexts = {}
        for kind in ATTENTION_KINDS:
            encoding = self.aggregator.encoding_of(kind, self.encoding)
            if encoding not in built:
                with torch.autocast(images.device.type, enabled=False):  # cameras in fp32+
                    built[encoding] = self._context(
                        encoding, grid, extrinsics, intrinsics, (H, W), images.device
                    )
            contexts[kind] = built[encoding]
        return self.aggregator(images, contexts, patch_offsets)

    def _context(self, encoding, grid, extrinsics, intrinsics, image_size, device) -> PEContext:
        return PEContext(
            encoding,
            head_dim=self.aggregator.head_dim,
            grid_size=grid,
            viewmats=extrinsics if encoding.uses_cameras else None,
            intrinsics=intrinsics if encoding.uses_cameras else None,
            image_size=image_size,
            num_special_tokens=self.aggregator.patch_start_idx,
            device=device,
            validate=False,  # checked above, or trusted
        )

    @property
    def needs_cameras(self) -> bool:
        """Whether :meth:`forward` needs extrinsics and intrinsics (a camera-aware PE in the
        attention, or a ray embedding)."""
        return self.encoding.uses_cameras or self.ray_embedding is not None

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Everything but the frozen backbone."""
        return [p for p in self.parameters() if p.requires_grad]
