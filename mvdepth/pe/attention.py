"""Fast multi-view attention with a camera-aware positional encoding.

Every encoding here is a per-token linear (or, for tAdd, affine) map ``D_t`` such that

    scores_ij = q_i^T D_i D_j^-1 k_j / sqrt(d),   out_i = sum_j softmax_j(scores_ij) D_i D_j^-1 v_j

(qk and vo streams may use different maps). Because ``D_i`` does not depend on ``j`` it can be
applied to ``q``, ``k`` and ``v`` before, and to the output after, one ordinary
``scaled_dot_product_attention`` call: extra work is ``O(N d)``, nothing is ``N x N``, and fused
flash / memory-efficient kernels stay usable (GTA, PRoPE and DPPE all use this trick).

Per matrix stream with matrix ``M`` per frame: ``q' = M_i^T q``, ``k' = M_j^-1 k``,
``v' = M_j^-1 v``, ``out = M_i out'``. RoPE is the matrix stream with ``M = R(theta)^T``.
tAdd (6-blocks ``[rot | trans]``): ``v_rot <- A_j^-1 v_rot``, ``v_trans <- v_trans - b_j``,
``out_rot <- A_i out_rot``, ``out_trans <- out_trans + b_i``; on queries/keys (the authors' code)
``q_rot <- A_i^T q_rot``, ``k_rot <- A_j^-1 k_rot`` and both translations ``- b`` (the paper's
appendix writes ``+ b``: the same up to the sign of the learnt translation dims). With
``tadd_attention=blockwise`` (the paper's appendix A) the rotation and translation dims are
attended separately, each with its own softmax (:meth:`PEContext._kernel`).

All per-frame matrices and RoPE tables are built once in :class:`PEContext`; a model builds one
context per forward and shares it across its layers.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from mvdepth.geometry.camera import (
    invert_intrinsics,
    normalized_intrinsics,
    rotation_translation,
    validate_cameras,
)
from mvdepth.pe.rays import patch_directions, ray_angles, world_to_ray
from mvdepth.pe.rope import ROPE_BASE, add_rotated_, grid_positions, rope_tables
from mvdepth.pe.spec import CameraTerm, EncodingSpec, StreamSpec, resolve_encoding


@dataclass
class _Affine:
    """Per-frame affine camera part ``x -> A x + b`` in right-multiplication form.

    ``right`` is ``A^T`` with shape ``(B, 1, S, 1, 4|3, 4|3)``: blocks are row vectors, so
    ``x @ A^T = (A x)^T``. ``offset`` (tAdd only) is ``b`` with shape ``(B, 1, S, 1, 1, 3)``.
    """

    right: Tensor
    offset: Tensor | None = None


def _broadcast(values: Tensor, per_token: bool) -> Tensor:
    """``(B, S, ...)`` -> ``(B, 1, S, 1, ...)``, or per token ``(B, S, T, ...)`` ->
    ``(B, 1, S, T, ...)``: to broadcast over heads (and tokens)."""
    return values[:, None] if per_token else values[:, None, :, None]


class _StreamTransforms:
    """Transforms of one stream for its two roles: (q, k) for qk, (v, o) for vo."""

    def __init__(
        self,
        stream: StreamSpec,
        role: str,
        head_dim: int,
        cameras: _FrameCameras | None,
        rope: tuple[Tensor, Tensor] | None,
    ):
        self.stream = stream
        self.is_vo = role == "vo"
        self.camera_dims, self.rope_dims = stream.layout(head_dim)
        if self.rope_dims:  # layout: camera dims [0:c], RoPE dims [c:D]
            cos, self.sin = rope
            ones = cos.new_ones(*cos.shape[:-1], self.camera_dims)
            self.cos = torch.cat([ones, cos], dim=-1)  # (..., T, D): camera dims multiplied by 1
        self.first: _Affine | None = None  # applied to q (qk) or v (vo)
        self.second: _Affine | None = None  # applied to k (qk) or out (vo)
        if stream.camera is not None and cameras is not None:
            self.first, self.second = cameras.affines(stream.camera, role)

    def apply(self, x: Tensor, which: str, with_camera: bool) -> Tensor:
        """Apply the ``first`` or ``second`` transform to ``x (B, h, S, T, D)``.

        Returns a new contiguous tensor; RoPE and camera parts are written into it in place
        (one multiply by ``cos`` over all dims, then in-place updates), no concatenation.
        """
        c, r = self.camera_dims, self.rope_dims
        affine = self.first if which == "first" else self.second
        camera = with_camera and affine is not None
        if not r:  # camera part on all dims
            return _apply_affine(x, affine, self.stream.camera) if camera else x
        out = x * self.cos  # 1 on camera and pass-through dims
        # vo stream's second transform is the output: rotate back by token i's inverse.
        inverse = which == "second" and self.is_vo
        add_rotated_(out[..., c : c + r], x[..., c : c + r], self.sin, inverse=inverse)
        if camera:
            out[..., :c] = _apply_affine(x[..., :c], affine, self.stream.camera)
        return out


def _apply_affine(x: Tensor, affine: _Affine, camera: CameraTerm) -> Tensor:
    """Apply a per-frame or per-token camera part to ``x (B, h, S, T, c)``; returns a new
    tensor."""
    B, h, S, T, c = x.shape
    if camera.kind != "tadd":
        if affine.right.shape[3] == 1:
            # Per frame: one (T * c/4, 4) @ (4, 4) product per (batch, head, frame).
            blocks = x.reshape(B, h, S, T * (c // 4), 4)
            return (blocks @ affine.right[:, :, :, 0]).view(B, h, S, T, c)
        return _blockwise_product(x.reshape(B, h, S, T, c // 4, 4), affine.right).view_as(x)
    out = x.clone()  # the trailing (c mod 6) dims pass through, as in the authors' code
    usable = c - c % 6
    blocks = x[..., :usable].unflatten(-1, (usable // 6, 6))
    out_blocks = out[..., :usable].unflatten(-1, (usable // 6, 6))
    out_blocks[..., :3] = _blockwise_product(blocks[..., :3], affine.right)
    out_blocks[..., 3:] += affine.offset
    return out


def _blockwise_product(blocks: Tensor, right: Tensor) -> Tensor:
    """``blocks (B, h, S, T, n, k) @ right (B, 1, S, T|1, k, k)``, per token or per frame.

    As one batched product per token (or frame) over all heads and blocks
    (``(h n, k) @ (k, k)``), which is several times faster than broadcasting the ``(k, k)``
    matrices over the heads.
    """
    return torch.einsum("bhstnj,bstji->bhstni", blocks, right[:, 0])


class _FrameCameras:
    """Camera quantities per frame ``(B, S, ...)`` or per token ``(B, S, T, ...)``, built once:
    ``Kn``, ``R``, ``t`` and their inverses (``Kn = I`` when no intrinsics are given)."""

    def __init__(
        self, viewmats: Tensor, intrinsics: Tensor | None, image_size: tuple[int, int] | None
    ):
        self.per_token = viewmats.ndim == 5
        self.rotation, self.translation = rotation_translation(viewmats)
        if intrinsics is None:
            eye = torch.eye(3, dtype=viewmats.dtype, device=viewmats.device)
            self.kn = eye.expand(*viewmats.shape[:-2], 3, 3)
        else:
            self.kn = normalized_intrinsics(intrinsics, image_size)
        self.kn_inv = invert_intrinsics(self.kn)

    def linear(self, parts: str) -> tuple[Tensor, Tensor]:
        """``A`` and ``A^-1`` (each ``(B, S, 3, 3)``) of ``X`` built from ``parts``."""
        eye = torch.eye(3, dtype=self.kn.dtype, device=self.kn.device)
        a = eye.expand_as(self.kn)
        a_inv = a
        if "R" in parts:
            a, a_inv = self.rotation, self.rotation.transpose(-1, -2)
        if "K" in parts:
            a, a_inv = self.kn @ a, a_inv @ self.kn_inv
        return a, a_inv

    def offset(self, parts: str) -> Tensor:
        """``b`` ``(B, S, 3)`` of ``X`` built from ``parts``: ``Kn t``, ``t`` or zero."""
        if "t" not in parts:
            return torch.zeros_like(self.translation)
        if "K" in parts:
            return (self.kn @ self.translation.unsqueeze(-1)).squeeze(-1)
        return self.translation

    def matrix(self, parts: str) -> tuple[Tensor, Tensor]:
        """``X`` and ``X^-1``, each ``(B, S, 4, 4)``, with ``X = [[A, b], [0, 1]]``."""
        a, a_inv = self.linear(parts)
        b = self.offset(parts)
        x = torch.zeros(*a.shape[:-2], 4, 4, dtype=a.dtype, device=a.device)
        x_inv = torch.zeros_like(x)
        x[..., :3, :3], x[..., :3, 3], x[..., 3, 3] = a, b, 1.0
        x_inv[..., :3, :3] = a_inv
        x_inv[..., :3, 3] = -(a_inv @ b.unsqueeze(-1)).squeeze(-1)
        x_inv[..., 3, 3] = 1.0
        return x, x_inv

    def affines(self, camera: CameraTerm, role: str) -> tuple[_Affine, _Affine]:
        """Right-multiplication transforms (first, second) of a camera term for a role."""
        if camera.kind == "tadd":
            a, a_inv = self.linear(camera.parts)
            # Shapes (B, 1, S, 1, 3, 3) and (B, 1, S, 1, 1, 3) against 6-blocks (B, h, S, T, n, 3).
            b = _broadcast(self.offset(camera.translation), self.per_token)[..., None, :]
            a, a_inv = _broadcast(a, self.per_token), _broadcast(a_inv, self.per_token)
            if role == "qk":  # q_rot <- A^T q_rot, k_rot <- A^-1 k_rot, both trans - b
                return _Affine(a, -b), _Affine(a_inv.transpose(-1, -2), -b)
            # v_rot <- A^-1 v_rot, v_trans - b; out_rot <- A out_rot, out_trans + b
            return _Affine(a_inv.transpose(-1, -2), -b), _Affine(a.transpose(-1, -2), b)
        x, x_inv = self.matrix(camera.parts)
        if camera.kind == "dual":  # M = X^-T: M^T = X^-1, M^-1 = X^T
            m, m_inv = x_inv.transpose(-1, -2), x.transpose(-1, -2)
        else:
            m, m_inv = x, x_inv
        # Right-multiplication forms: q' = M^T q -> q @ M; k' = M^-1 k -> k @ M^-T;
        # v' = M^-1 v -> v @ M^-T; out' = M out -> out @ M^T.
        first = m if role == "qk" else m_inv.transpose(-1, -2)
        second = m_inv.transpose(-1, -2) if role == "qk" else m.transpose(-1, -2)
        return _Affine(_broadcast(first, self.per_token)), _Affine(
            _broadcast(second, self.per_token)
        )


class PEContext:
    """Everything an encoding needs for one forward pass, built once and shared by all layers.

    Args:
        encoding: a preset name (see :data:`mvdepth.pe.ENCODINGS`), a ``{"qk", "vo"}`` mapping or
            an :class:`~mvdepth.pe.spec.EncodingSpec`.
        head_dim: per-head dim ``D`` of the attention this context serves.
        viewmats: ``(B, S, 4, 4)`` world-to-camera, OpenCV axes, one per frame; or one per
            token ``(B, S, T, 4, 4)`` (any per-token frames). Required when the encoding uses
            cameras; per-frame cameras are the broadcast special case of per-token ones
            (identical results). With the option ``cameras=ray`` (UCPE) pass per-frame cameras:
            the context turns them into world-to-ray frames, one per token
            (:func:`mvdepth.pe.rays.world_to_ray`).
        intrinsics: ``(B, S, 3, 3)`` (or ``(B, S, T, 3, 3)``) in pixels of an image of size
            ``image_size``; optional with per-token viewmats (then ``Kn = I``); needed for the
            ray options (``cameras=ray``, ``rope_positions=angles``).
        image_size: ``(H, W)`` of the image the intrinsics refer to.
        grid_size: ``(h, w)`` patch grid of one frame.
        num_special_tokens: per-frame tokens before the patches (camera, registers); they use
            their frame's camera and RoPE position ``(0, 0)``.
        dtype: precision of the matrices and tables; default float32, or the cameras' precision
            if higher.
        device: where the tables live; default ``viewmats.device``, else the CPU.
        validate: check the cameras (one device sync); turn off only for trusted inputs.

    Token layout: frame-major, inside a frame the special tokens first, then the patches
    row-major; ``T = num_special_tokens + h * w`` tokens per frame.
    """

    def __init__(
        self,
        encoding: str | EncodingSpec | Mapping,
        *,
        head_dim: int,
        grid_size: tuple[int, int],
        viewmats: Tensor | None = None,
        intrinsics: Tensor | None = None,
        image_size: tuple[int, int] | None = None,
        num_special_tokens: int = 0,
        dtype: torch.dtype | None = None,
        device: torch.device | str | None = None,
        validate: bool = True,
    ):
        self.spec = resolve_encoding(encoding)
        self.spec.check_head_dim(head_dim)
        self.head_dim = head_dim
        self.grid_size = _check_size(grid_size, "grid_size")
        if not isinstance(num_special_tokens, int) or num_special_tokens < 0:
            raise ValueError(f"num_special_tokens must be an int >= 0, got {num_special_tokens!r}")
        self.num_special_tokens = num_special_tokens
        self.tokens_per_frame = num_special_tokens + self.grid_size[0] * self.grid_size[1]
        self.num_frames: int | None = None
        self.batch_size: int | None = None
        self.per_token_cameras = False
        positions: Tensor | None = None  # RoPE (y, x) per token (B, S, T, 2), else the grid

        dtype = dtype or _promote(None if viewmats is None else viewmats.dtype)
        cameras = None
        if self.spec.uses_cameras:
            if viewmats is None:
                raise ValueError(f"encoding '{self.spec}' uses cameras: pass viewmats")
            per_token = viewmats.ndim == 5
            if (
                viewmats.ndim not in (4, 5)
                or viewmats.shape[-2:] != (4, 4)
                or (per_token and viewmats.shape[2] != self.tokens_per_frame)
            ):
                raise ValueError(
                    "viewmats must be (B, S, 4, 4) per frame or (B, S, T, 4, 4) per token with "
                    f"T = tokens_per_frame = {self.tokens_per_frame}, got {tuple(viewmats.shape)}"
                )
            if not per_token and intrinsics is None:
                raise ValueError(f"encoding '{self.spec}' needs intrinsics with per-frame viewmats")
            if self.spec.per_token and (per_token or intrinsics is None):
                raise ValueError(
                    f"encoding '{self.spec}' builds token rays: pass per-frame viewmats "
                    "(B, S, 4, 4) and intrinsics (B, S, 3, 3)"
                )
            if intrinsics is not None:
                if image_size is None:
                    raise ValueError("image_size is needed to normalise the intrinsics")
                image_size = _check_size(image_size, "image_size")
            if validate:
                validate_cameras(viewmats, intrinsics, extrinsics_name="viewmats")
            elif intrinsics is not None and intrinsics.shape != viewmats.shape[:-2] + (3, 3):
                raise ValueError(
                    f"intrinsics must be {tuple(viewmats.shape[:-2]) + (3, 3)}, "
                    f"got {tuple(intrinsics.shape)}"
                )
            self.batch_size, self.num_frames = viewmats.shape[:2]
            device = device or viewmats.device
            viewmats = viewmats.to(dtype)
            intrinsics = None if intrinsics is None else intrinsics.to(dtype)
            if self.spec.per_token:
                directions = patch_directions(
                    intrinsics, image_size, self.grid_size, num_special_tokens
                )  # (B, S, T, 3)
                if self.spec.cameras == "ray":  # UCPE: rigid ray frames, no intrinsics
                    viewmats, intrinsics = world_to_ray(viewmats, directions), None
                if self.spec.rope_positions == "angles":  # (y, x) = (elevation, azimuth)
                    positions = ray_angles(directions).flip(-1) * self.spec.angle_scale
            self.per_token_cameras = viewmats.ndim == 5
            cameras = _FrameCameras(viewmats, intrinsics, image_size)
        self.dtype = dtype
        self.device = torch.device(device or "cpu")
        # Whether tokens of one frame differ in camera or RoPE position (frame attention then
        # needs the frames' cameras).
        self.per_token = self.per_token_cameras or positions is not None
        if positions is None:  # (T, 2), made on the device (no host-device copy per forward)
            positions = grid_positions(self.grid_size, num_special_tokens, device=self.device)
        tables: dict[int, tuple[Tensor, Tensor]] = {}
        for stream in (self.spec.qk, self.spec.vo):
            dims = stream.layout(head_dim)[1]
            if dims and dims not in tables:
                cos, sin = rope_tables(positions, dims, base=ROPE_BASE, dtype=dtype)
                if positions.ndim == 4:  # per token (B, S, T, .) -> (B, 1, S, T, .)
                    cos, sin = _broadcast(cos, True), _broadcast(sin, True)
                tables[dims] = cos, sin
        groups = self.spec.score_groups(head_dim)
        self.groups = (
            None
            if groups is None
            else [torch.tensor(group, device=self.device) for group in groups]
        )
        self.qk = _StreamTransforms(
            self.spec.qk, "qk", head_dim, cameras, tables.get(self.spec.qk.layout(head_dim)[1])
        )
        self.vo = _StreamTransforms(
            self.spec.vo, "vo", head_dim, cameras, tables.get(self.spec.vo.layout(head_dim)[1])
        )

    # -- public entry points -----------------------------------------------------------------

    def attention(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """Global attention over all frames.

        Args:
            q: ``(B, heads, S * T, D)`` queries, tokens frame-major.
            k: keys, shaped as ``q``.
            v: values, shaped as ``q``.

        Returns:
            ``(B, heads, S * T, D)`` in ``q``'s dtype.
        """
        return self.decode(self._kernel(*self.encode(q, k, v)))

    def frame_attention(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """Attention inside each frame (VGGT's frame blocks).

        Args:
            q: ``(B * S, heads, T, D)`` queries, one frame per row, frames of a batch element
                consecutive.
            k: keys, shaped as ``q``.
            v: values, shaped as ``q``.

        With per-frame cameras all tokens of a row share one camera, so camera parts that
        cancel exactly (:attr:`EncodingSpec.camera_cancels_within_frame`) are skipped and RoPE
        remains; per-token cameras (ray frames) and ray-angle RoPE are applied in full.
        """
        encoded = self.encode(q, k, v, frame=True)
        return self.decode(self._kernel(*encoded), frame=True)

    def encode(
        self, q: Tensor, k: Tensor, v: Tensor, *, frame: bool = False
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Transform ``q, k, v`` for a plain attention kernel (shapes and dtype kept).

        ``frame=False``: global layout ``(B, heads, S * T, D)``; ``frame=True``: per-frame
        layout ``(B * S, heads, T, D)``. Pair with :meth:`decode` on the kernel's output; use
        this to call another kernel (masks, flash-attn) with the same encoding.
        """
        self._check_qkv(q, k, v)
        to5, restore, with_camera = self._layout(q, frame)
        qk = self.qk
        if not qk.stream.is_identity:
            q = restore(self._apply(qk, to5(q), "first", with_camera))
            k = restore(self._apply(qk, to5(k), "second", with_camera))
        return q, k, self.encode_values(v, frame=frame)

    def encode_values(self, v: Tensor, *, frame: bool = False) -> Tensor:
        """The value-output stream's input transform alone (layouts as :meth:`encode`): for a
        kernel whose weights do not depend on the scores, e.g. one key per query."""
        if self.vo.stream.is_identity:
            return v
        to5, restore, with_camera = self._layout(v, frame)
        return restore(self._apply(self.vo, to5(v), "first", with_camera))

    def decode(self, out: Tensor, *, frame: bool = False) -> Tensor:
        """Apply the value-output stream's output transform to an attention result."""
        if self.vo.stream.is_identity:
            return out
        to5, restore, with_camera = self._layout(out, frame)
        return restore(self._apply(self.vo, to5(out), "second", with_camera))

    # -- internals ---------------------------------------------------------------------------

    def _kernel(self, q: Tensor, k: Tensor, v: Tensor) -> Tensor:
        """Attention of the encoded ``q, k, v``: one SDPA call, or with
        ``tadd_attention=blockwise`` one per score group (rotation, translation dims), each
        with its own softmax and SDPA's ``1/sqrt(group dims)``; the groups are gathered with
        index tensors built once, so the extra work is ``O(N d)``."""
        if self.groups is None:
            return F.scaled_dot_product_attention(q, k, v)
        out = torch.empty_like(v)
        for index in self.groups:
            index = index.to(q.device)
            picked = (x.index_select(-1, index) for x in (q, k, v))
            out.index_copy_(-1, index, F.scaled_dot_product_attention(*picked))
        return out

    def _apply(self, stream: _StreamTransforms, x: Tensor, which: str, with_camera: bool):
        work = torch.promote_types(x.dtype, self.dtype)
        return stream.apply(x.to(work), which, with_camera).to(x.dtype)

    def _layout(self, x: Tensor, frame: bool):
        """Views to and from ``(B, heads, S, T, D)``; whether camera parts must be applied."""
        if x.ndim != 4:
            raise ValueError(f"expected (batch, heads, tokens, head_dim), got {tuple(x.shape)}")
        rows, h, n, D = x.shape
        T = self.tokens_per_frame
        if not frame:
            if n % T:
                raise ValueError(f"q has {n} tokens, not a multiple of tokens_per_frame = {T}")
            S = n // T
            if self.num_frames is not None and (rows, S) != (self.batch_size, self.num_frames):
                raise ValueError(
                    f"q has batch {rows} x {S} frames but the cameras are "
                    f"{self.batch_size} x {self.num_frames}"
                )
            return (lambda y: y.view(rows, h, S, T, D)), (lambda y: y.view(rows, h, n, D)), True
        if n != T:
            raise ValueError(f"q has {n} tokens per frame, expected tokens_per_frame = {T}")
        if self.num_frames is not None and rows != self.batch_size * self.num_frames:
            raise ValueError(
                f"q has {rows} rows, expected batch x frames = {self.batch_size * self.num_frames}"
            )
        cancels = self.spec.camera_cancels_within_frame and not self.per_token
        if cancels or self.num_frames is None:
            return (lambda y: y.view(rows, h, 1, T, D)), (lambda y: y.view(rows, h, T, D)), False
        B, S = self.batch_size, self.num_frames
        return (
            (lambda y: y.view(B, S, h, T, D).transpose(1, 2)),
            (lambda y: y.transpose(1, 2).reshape(rows, h, T, D)),
            True,
        )

    def _check_qkv(self, q: Tensor, k: Tensor, v: Tensor) -> None:
        if not all(isinstance(x, Tensor) for x in (q, k, v)) or q.ndim != 4:
            raise ValueError("q, k, v must be 4-D tensors (batch, heads, tokens, head_dim)")
        if k.shape != q.shape or v.shape != q.shape:
            raise ValueError(
                f"q, k, v must have the same shape, got {tuple(q.shape)}, {tuple(k.shape)}, "
                f"{tuple(v.shape)}"
            )
        if q.shape[-1] != self.head_dim:
            raise ValueError(f"q has head dim {q.shape[-1]}, context built for {self.head_dim}")
        if not q.is_floating_point() or k.dtype != q.dtype or v.dtype != q.dtype:
            raise ValueError(
                f"q, k, v must share one floating dtype, got {q.dtype}, {k.dtype}, {v.dtype}"
            )


def _promote(*dtypes: torch.dtype | None) -> torch.dtype:
    out = torch.float32
    for dtype in dtypes:
        if dtype is not None:
            out = torch.promote_types(out, dtype)
    return out


def _check_size(size, name: str) -> tuple[int, int]:
    try:
        height, width = (int(s) for s in size)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be (height, width), got {size!r}") from None
    if height <= 0 or width <= 0 or (height, width) != tuple(size):
        raise ValueError(f"{name} must be two positive ints (height, width), got {size!r}")
    return height, width


def multiview_attention(
    q: Tensor,
    k: Tensor,
    v: Tensor,
    *,
    encoding: str | EncodingSpec | Mapping,
    viewmats: Tensor | None,
    intrinsics: Tensor | None,
    image_size: tuple[int, int] | None,
    grid_size: tuple[int, int],
    num_special_tokens: int = 0,
) -> Tensor:
    """Scaled dot-product attention over ``S`` frames with a camera-aware positional encoding.

    Args:
        q: ``(B, heads, S * T, D)`` queries with ``T = num_special_tokens + h * w``;
            frame-major, inside a frame the special tokens first, then the patches row-major.
        k: keys, shaped as ``q``.
        v: values, shaped as ``q``.
        encoding: preset name (:data:`mvdepth.pe.ENCODINGS`), ``{"qk": ..., "vo": ...}`` or spec.
        viewmats: ``(B, S, 4, 4)`` world-to-camera, OpenCV axes (``None`` for ``rope``/``none``).
        intrinsics: ``(B, S, 3, 3)`` pixels of an image of size ``image_size = (H, W)``.
        grid_size: patch grid ``(h, w)``.
        num_special_tokens: per-frame special tokens; every token of frame ``s`` uses camera ``s``.

    Returns:
        ``(B, heads, S * T, D)`` in ``q``'s dtype.

    Builds a :class:`PEContext` on every call; a model with many layers should build one context
    per forward and call :meth:`PEContext.attention`.
    """
    if not isinstance(q, Tensor) or q.ndim != 4:
        raise ValueError("q must be a 4-D tensor (batch, heads, tokens, head_dim)")
    context = PEContext(
        encoding,
        head_dim=q.shape[-1],
        grid_size=grid_size,
        viewmats=viewmats,
        intrinsics=intrinsics,
        image_size=image_size,
        num_special_tokens=num_special_tokens,
        device=q.device,
        dtype=_promote(torch.float32, q.dtype, None if viewmats is None else viewmats.dtype),
    )
    return context.attention(q, k, v)
