"""VGGT's aggregator: DINOv2 patch tokens + special tokens, alternating frame/global attention."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor, nn

from mvdepth.geometry.camera import PATCH_SIZE
from mvdepth.model.backbone import DinoBackbone
from mvdepth.model.layers import Block, run_block
from mvdepth.pe import EncodingSpec, PEContext, resolve_encoding

ATTENTION_KINDS = ("frame", "global")
NO_ENCODING = resolve_encoding("none")


class Aggregator(nn.Module):
    """Frame and global attention over the tokens of ``S`` views.

    Per frame the tokens are ``[camera (1) | registers | patches (h * w)]``. Frame 0 gets its own
    camera and register tokens (index 0 of the learned tensors), the other frames share index 1:
    that split is the only thing that marks the reference view.

    Args:
        patch_embed: the (frozen) backbone producing patch tokens of width ``embed_dim``.
        embed_dim: token width of the blocks.
        depth: blocks of each kind (frame and global).
        num_heads: attention heads per block.
        mlp_ratio: MLP hidden width over ``embed_dim``.
        init_values: LayerScale's initial value.
        qk_norm: normalise queries and keys per head (VGGT: on).
        num_register_tokens: register tokens per frame.
        aa_order: order of the attention kinds inside one step, e.g. ``("frame", "global")``.
        aa_block_size: consecutive blocks of one kind per step.
        pe_blocks: the attention kinds that use the configured PE; the others use none.
        frame_encoding: another encoding for the frame blocks (``None``: the configured one).
            With a camera preset the frame blocks get RoPE on its 2D half of each head only
            (the per-frame camera part cancels within a frame); ``"rope"`` gives them VGGT's
            full-head RoPE instead, the camera encoding then acting in the global blocks only.
        output_layers: aggregator outputs to keep (indices into the ``depth`` outputs); others
            are dropped as soon as they are made.
        gradient_checkpointing: recompute each block in the backward pass (training).
        compile: ``torch.compile`` the blocks (see :meth:`compile_blocks`).
    """

    def __init__(
        self,
        patch_embed: DinoBackbone,
        embed_dim: int = 1024,
        depth: int = 24,
        num_heads: int = 16,
        mlp_ratio: float = 4.0,
        num_register_tokens: int = 4,
        init_values: float = 0.01,
        qk_norm: bool = True,
        aa_order: Sequence[str] = ATTENTION_KINDS,
        aa_block_size: int = 1,
        pe_blocks: Sequence[str] = ATTENTION_KINDS,
        frame_encoding: str | Mapping | None = None,
        output_layers: Sequence[int] = (4, 11, 17, 23),
        gradient_checkpointing: bool = False,
        compile: bool = False,
    ):
        super().__init__()
        if patch_embed.embed_dim != embed_dim:
            raise ValueError(
                f"backbone width {patch_embed.embed_dim} != aggregator embed_dim {embed_dim}"
            )
        if depth % aa_block_size:
            raise ValueError(f"depth {depth} must be divisible by aa_block_size {aa_block_size}")
        for name, kinds in (("aa_order", aa_order), ("pe_blocks", pe_blocks)):
            if any(kind not in ATTENTION_KINDS for kind in kinds):
                raise ValueError(f"{name} entries must be in {ATTENTION_KINDS}, got {list(kinds)}")
        if sorted(aa_order) != sorted(ATTENTION_KINDS):
            raise ValueError(f"aa_order must name frame and global once each, got {list(aa_order)}")
        if any(not 0 <= i < depth for i in output_layers):
            raise ValueError(f"output_layers {list(output_layers)} out of range for depth {depth}")
        self.patch_embed = patch_embed
        self.depth = depth
        self.num_heads = num_heads
        self.aa_order = tuple(aa_order)
        self.aa_block_size = aa_block_size
        self.pe_blocks = frozenset(pe_blocks)
        self.frame_encoding = None if frame_encoding is None else resolve_encoding(frame_encoding)
        if self.frame_encoding is not None:
            self.frame_encoding.check_head_dim(embed_dim // num_heads)
        self.output_layers = tuple(sorted(set(output_layers)))
        self.gradient_checkpointing = gradient_checkpointing
        self.patch_start_idx = 1 + num_register_tokens

        def blocks() -> nn.ModuleList:
            return nn.ModuleList(
                Block(embed_dim, num_heads, mlp_ratio, init_values, qk_norm) for _ in range(depth)
            )

        self.frame_blocks = blocks()
        self.global_blocks = blocks()
        if compile:
            self.compile_blocks()
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-6)

    def compile_blocks(self, **options) -> None:
        """``torch.compile`` every block in place (``options`` go to ``torch.compile``, e.g.
        ``backend``, ``mode``); the weights and the state dict stay the same."""
        for block in (*self.frame_blocks, *self.global_blocks):
            block.compile(**options)

    def encoding_of(self, kind: str, encoding: EncodingSpec) -> EncodingSpec:
        """The encoding the blocks of ``kind`` use when the model's is ``encoding``."""
        if kind not in self.pe_blocks:
            return NO_ENCODING
        if kind == "frame" and self.frame_encoding is not None:
            return self.frame_encoding
        return encoding

    @property
    def head_dim(self) -> int:
        return self.camera_token.shape[-1] // self.num_heads

    def special_tokens(self, batch: int, frames: int) -> Tensor:
        """``(B * S, 1 + registers, C)``: frame 0 takes index 0, the others index 1."""
        special = torch.cat([self.camera_token, self.register_token], dim=2)  # (1, 2, X, C)
        first = special[:, :1].expand(batch, 1, -1, -1)
        others = special[:, 1:].expand(batch, frames - 1, -1, -1)
        return torch.cat([first, others], dim=1).flatten(0, 1)

    def forward(
        self,
        images: Tensor,
        contexts: Mapping[str, PEContext],
        patch_offsets: Tensor | None = None,
    ) -> dict[int, Tensor]:
        """Run the blocks.

        Args:
            images: ``(B, S, 3, H, W)`` in ``[0, 1]``, H and W multiples of 14.
            contexts: ``{"frame": ..., "global": ...}``, the PE context each kind of block
                uses (of the encodings :meth:`encoding_of` names).
            patch_offsets: ``(B * S, h * w, C)`` added to the backbone's patch tokens (a ray
                embedding), or ``None``.

        Returns:
            ``{layer: (B, S, T, 2C)}`` for ``output_layers``: the frame block's and the global
            block's output of that layer, concatenated.
        """
        B, S, _, H, W = images.shape
        patches = self.patch_embed(images.flatten(0, 1))  # (B * S, h * w, C)
        if patch_offsets is not None:
            patches = patches + patch_offsets.to(patches.dtype)
        tokens = torch.cat([self.special_tokens(B, S).to(patches.dtype), patches], dim=1)
        T, C = tokens.shape[1:]
        checkpoint = self.gradient_checkpointing and self.training
        outputs: dict[int, Tensor] = {}
        latest: dict[str, list[Tensor]] = {}
        index = {"frame": 0, "global": 0}
        for _ in range(self.depth // self.aa_block_size):
            for kind in self.aa_order:
                blocks = self.frame_blocks if kind == "frame" else self.global_blocks
                shape = (B * S, T, C) if kind == "frame" else (B, S * T, C)
                tokens = tokens.reshape(shape)
                latest[kind] = []
                for _ in range(self.aa_block_size):
                    block = blocks[index[kind]]
                    tokens = run_block(block, tokens, contexts[kind], kind, checkpoint)
                    index[kind] += 1
                    latest[kind].append(tokens.view(B, S, T, C))
            first_layer = index["frame"] - self.aa_block_size
            for offset, (frame, glob) in enumerate(
                zip(latest["frame"], latest["global"], strict=True)
            ):
                if first_layer + offset in self.output_layers:
                    outputs[first_layer + offset] = torch.cat([frame, glob], dim=-1)
        return outputs


def grid_size(image_size: tuple[int, int]) -> tuple[int, int]:
    """Patch grid ``(h, w)`` of an image ``(H, W)``; both must be multiples of 14."""
    height, width = image_size
    if height % PATCH_SIZE or width % PATCH_SIZE or height <= 0 or width <= 0:
        raise ValueError(
            f"images must be H x W with H, W positive multiples of 14, got {height} x {width}"
        )
    return height // PATCH_SIZE, width // PATCH_SIZE
