"""DPT depth head as VGGT's ``vggt/heads/dpt_head.py`` (module names kept for its checkpoints).

Four aggregator layers are normed, projected to ``out_channels``, resampled to strides 4, 8, 14
and 28 px (x4, x2, x1, x0.5 of the patch grid), fused coarse-to-fine by RefineNet blocks, upsampled
to the input resolution and decoded to ``exp`` depth and ``1 + exp`` confidence.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

_MAX_INTERPOLATE_ELEMENTS = 1_610_612_736  # above this, interpolate in batch chunks (int32 limits)


def interpolate(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear, ``align_corners=True``, chunked over the batch for very large outputs."""
    elements = size[0] * size[1] * x.shape[0] * x.shape[1]
    if elements <= _MAX_INTERPOLATE_ELEMENTS:
        return F.interpolate(x, size=size, mode="bilinear", align_corners=True)
    chunks = x.chunk(elements // _MAX_INTERPOLATE_ELEMENTS + 1, dim=0)
    return torch.cat([interpolate(chunk, size) for chunk in chunks], dim=0)


def uv_embedding(height: int, width: int, channels: int, aspect_ratio: float, like: Tensor):
    """VGGT's sin/cos embedding ``(channels, height, width)`` of a diagonal-normalised uv grid.

    ``u`` spans ``+-(a / sqrt(a^2 + 1)) (w - 1) / w``, ``v`` spans
    ``+-(1 / sqrt(a^2 + 1)) (h - 1) / h`` for aspect ratio ``a = W / H`` (MoGe's grid);
    channels are ``[sin u, cos u, sin v, cos v]`` with ``channels / 4`` frequencies
    ``100^(-k / (channels / 4))``.
    """
    diag = (aspect_ratio**2 + 1.0) ** 0.5
    span_u, span_v = aspect_ratio / diag, 1.0 / diag
    u = torch.linspace(-span_u * (width - 1) / width, span_u * (width - 1) / width, width)
    v = torch.linspace(-span_v * (height - 1) / height, span_v * (height - 1) / height, height)
    quarter = channels // 4
    omega = 1.0 / 100.0 ** (torch.arange(quarter, dtype=torch.float64) / quarter)

    def embed(coords: Tensor) -> Tensor:  # (n,) -> (2 * quarter, n), float64 then cast
        angles = coords.to(like.device, torch.float64)[None] * omega.to(like.device)[:, None]
        return torch.cat([angles.sin(), angles.cos()], dim=0).to(like.dtype)

    emb_u = embed(u)[:, None, :].expand(-1, height, -1)
    emb_v = embed(v)[:, :, None].expand(-1, -1, width)
    return torch.cat([emb_u, emb_v], dim=0)


class ResidualConvUnit(nn.Module):
    """``relu(x) + conv2(relu(conv1(relu(x))))``.

    The skip carries ``relu(x)``, not ``x``: VGGT's unit applies an in-place ReLU to its input
    before the convolutions, so its residual adds the rectified input. Kept for weight parity.
    """

    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, kernel_size=3, padding=1)
        self.conv2 = nn.Conv2d(features, features, kernel_size=3, padding=1)

    def forward(self, x: Tensor) -> Tensor:
        x = F.relu(x)
        return x + self.conv2(F.relu(self.conv1(x)))


class FeatureFusionBlock(nn.Module):
    """RefineNet fusion: add the refined skip, refine, upsample (bilinear), 1x1 conv."""

    def __init__(self, features: int, has_residual: bool = True):
        super().__init__()
        self.out_conv = nn.Conv2d(features, features, kernel_size=1)
        if has_residual:
            self.resConfUnit1 = ResidualConvUnit(features)  # noqa: N815 (checkpoint name)
        self.has_residual = has_residual
        self.resConfUnit2 = ResidualConvUnit(features)  # noqa: N815

    def forward(self, x: Tensor, skip: Tensor | None = None, size=None) -> Tensor:
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        size = size if size is not None else (2 * x.shape[-2], 2 * x.shape[-1])
        return self.out_conv(interpolate(x, size))


class DPTHead(nn.Module):
    """Dense depth head over aggregator tokens.

    Args:
        dim_in: channels of the aggregator outputs (``2 * embed_dim``: frame and global concat).
        features: fusion width (256 in VGGT).
        out_channels: projection widths of the four levels.
        intermediate_layer_idx: which aggregator outputs feed the four levels.
        patch_size: pixels per token.
        frames_chunk_size: frames decoded at a time (memory); ``None`` for all at once.
    """

    def __init__(
        self,
        dim_in: int,
        features: int = 256,
        out_channels: tuple[int, ...] = (256, 512, 1024, 1024),
        intermediate_layer_idx: tuple[int, ...] = (4, 11, 17, 23),
        patch_size: int = 14,
        frames_chunk_size: int | None = 8,
    ):
        super().__init__()
        if len(out_channels) != 4 or len(intermediate_layer_idx) != 4:
            raise ValueError("out_channels and intermediate_layer_idx must have 4 entries each")
        self.patch_size = patch_size
        self.intermediate_layer_idx = tuple(intermediate_layer_idx)
        self.frames_chunk_size = frames_chunk_size
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList([nn.Conv2d(dim_in, c, kernel_size=1) for c in out_channels])
        c = out_channels
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(c[0], c[0], kernel_size=4, stride=4),
                nn.ConvTranspose2d(c[1], c[1], kernel_size=2, stride=2),
                nn.Identity(),
                nn.Conv2d(c[3], c[3], kernel_size=3, stride=2, padding=1),
            ]
        )
        self.scratch = nn.Module()
        for level, channels in enumerate(out_channels, start=1):
            conv = nn.Conv2d(channels, features, kernel_size=3, padding=1, bias=False)
            setattr(self.scratch, f"layer{level}_rn", conv)
        for level in (1, 2, 3):
            setattr(self.scratch, f"refinenet{level}", FeatureFusionBlock(features))
        self.scratch.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.scratch.output_conv1 = nn.Conv2d(features, features // 2, kernel_size=3, padding=1)
        self.scratch.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, kernel_size=3, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 2, kernel_size=1),
        )

    def forward(
        self, layers: dict[int, Tensor], image_size: tuple[int, int], patch_start: int
    ) -> tuple[Tensor, Tensor]:
        """Decode depth and confidence.

        Args:
            layers: aggregator outputs ``{index: (B, S, T, dim_in)}`` for the head's indices.
            image_size: ``(H, W)`` of the input images.
            patch_start: index of the first patch token in each frame.

        Returns:
            ``depth (B, S, H, W)`` (``exp``, > 0) and ``confidence (B, S, H, W)`` (``1 + exp``).
        """
        frames = next(iter(layers.values())).shape[1]
        chunk = self.frames_chunk_size or frames
        embeddings: dict[tuple[int, int, int], Tensor] = {}  # built once, shared by all chunks
        depths, confs = [], []
        for start in range(0, frames, chunk):
            window = {i: x[:, start : start + chunk] for i, x in layers.items()}
            depth, conf = self._decode(window, image_size, patch_start, embeddings)
            depths.append(depth)
            confs.append(conf)
        return torch.cat(depths, dim=1), torch.cat(confs, dim=1)

    def _decode(self, layers, image_size, patch_start, embeddings: dict) -> tuple[Tensor, Tensor]:
        height, width = image_size
        grid_h, grid_w = height // self.patch_size, width // self.patch_size
        B, S = next(iter(layers.values())).shape[:2]
        aspect = width / height

        def with_uv(x: Tensor) -> Tensor:  # x + 0.1 * uv embedding of x's size, cached
            key = (x.shape[-2], x.shape[-1], x.shape[1])
            if key not in embeddings:
                embeddings[key] = 0.1 * uv_embedding(key[0], key[1], key[2], aspect, x)
            return x + embeddings[key]

        levels = []
        for level, index in enumerate(self.intermediate_layer_idx):
            x = self.norm(layers[index][:, :, patch_start:].reshape(B * S, grid_h * grid_w, -1))
            x = x.transpose(1, 2).reshape(B * S, -1, grid_h, grid_w)
            levels.append(self.resize_layers[level](with_uv(self.projects[level](x))))
        s = self.scratch
        l1, l2, l3, l4 = (getattr(s, f"layer{i}_rn")(x) for i, x in enumerate(levels, start=1))
        x = s.refinenet4(l4, size=l3.shape[-2:])
        x = s.refinenet3(x, l3, size=l2.shape[-2:])
        x = s.refinenet2(x, l2, size=l1.shape[-2:])
        x = s.output_conv1(s.refinenet1(x, l1))
        x = interpolate(x, (grid_h * self.patch_size, grid_w * self.patch_size))
        x = s.output_conv2(with_uv(x))  # (B * S, 2, H, W)
        depth = x[:, 0].exp().view(B, S, height, width)
        confidence = (1.0 + x[:, 1].exp()).view(B, S, height, width)
        return depth, confidence
