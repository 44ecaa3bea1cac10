"""Naive reference of :func:`mvdepth.pe.multiview_attention`, for tests only.

Float64, explicit per token pair, ``O(N^2 D^2)`` memory. It shares no code with the fast path:
camera matrices are composed as ``lift(Kn) @ T(t) @ R(R)`` and inverted with ``torch.linalg.inv``,
RoPE is a dense rotation matrix, and every encoding is a homogeneous ``(D+1) x (D+1)`` operator
per token (tAdd is affine). Then, for each pair ``(i, j)``,

    s_ij = q~_i^T (Q_i^T J K_j) k~_j / sqrt(D),    out_i = sum_j softmax_j(s_ij) (O_i V_j) v~_j

with ``x~ = [x; 1]``, ``J = diag(1, ..., 1, 0)`` and per-token operators ``Q, K, V, O``. With
``tadd_attention=blockwise`` each group of dims ``g`` has its own ``J_g`` (ones on ``g``),
``1/sqrt(|g|)`` and softmax, and output dims in ``g`` take that group's weights.

Token rays (``cameras=ray``, ``rope_positions=angles``) are rebuilt here token by token: the
patch-centre pixel is unprojected with ``inv(K)``, the ray frame is assembled as a
ray-to-world matrix and inverted with ``torch.linalg.inv``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from torch import Tensor

from mvdepth.pe.spec import CameraTerm, EncodingSpec, StreamSpec, resolve_encoding

_BASE = 100.0


def _normalized_k(intrinsics: Tensor, image_size: tuple[int, int]) -> Tensor:
    height, width = image_size
    fx, fy = intrinsics[..., 0, 0] / width, intrinsics[..., 1, 1] / height
    cx, cy = intrinsics[..., 0, 2] / width - 0.5, intrinsics[..., 1, 2] / height - 0.5
    zero, one = torch.zeros_like(fx), torch.ones_like(fx)
    rows = [
        torch.stack([fx, zero, cx], -1),
        torch.stack([zero, fy, cy], -1),
        torch.stack([zero, zero, one], -1),
    ]
    return torch.stack(rows, -2)


def _camera_parts(viewmats: Tensor, kn: Tensor) -> dict[str, Tensor]:
    """4x4 factors ``K = lift(Kn)``, ``T = [[I, t], [0, 1]]``, ``R = [[R, 0], [0, 1]]``."""
    eye = torch.eye(4, dtype=viewmats.dtype).expand(viewmats.shape).clone()
    k_mat, t_mat, r_mat = eye.clone(), eye.clone(), eye.clone()
    k_mat[..., :3, :3] = kn
    t_mat[..., :3, 3] = viewmats[..., :3, 3]
    r_mat[..., :3, :3] = viewmats[..., :3, :3]
    return {"K": k_mat, "t": t_mat, "R": r_mat, "I": eye}


def _token_rays(
    viewmats: Tensor,
    intrinsics: Tensor,
    image_size: tuple[int, int],
    grid_size: tuple[int, int],
    num_special_tokens: int,
) -> tuple[Tensor, Tensor]:
    """World-to-ray frames ``(B, S, T, 4, 4)`` and ``(elevation, azimuth)`` ``(B, S, T, 2)``."""
    (height, width), (h, w) = image_size, grid_size
    B, S = viewmats.shape[:2]
    T = num_special_tokens + h * w
    frames = torch.zeros(B, S, T, 4, 4, dtype=torch.float64)
    angles = torch.zeros(B, S, T, 2, dtype=torch.float64)
    for b in range(B):
        for s in range(S):
            k_inv = torch.linalg.inv(intrinsics[b, s])
            to_world = torch.linalg.inv(viewmats[b, s])
            for t in range(T):
                if t < num_special_tokens:
                    d = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
                else:
                    r, c = divmod(t - num_special_tokens, w)
                    u, v = (c + 0.5) * width / w - 0.5, (r + 0.5) * height / h - 0.5
                    d = k_inv @ torch.tensor([u, v, 1.0], dtype=torch.float64)
                    d = d / d.norm()
                z = to_world[:3, :3] @ d
                x = torch.linalg.cross(to_world[:3, 1], z)
                x = x / x.norm()
                ray_to_world = torch.eye(4, dtype=torch.float64)
                ray_to_world[:3, 0], ray_to_world[:3, 1], ray_to_world[:3, 2] = (
                    x,
                    torch.linalg.cross(z, x),
                    z,
                )
                ray_to_world[:3, 3] = to_world[:3, 3]
                frames[b, s, t] = torch.linalg.inv(ray_to_world)
                angles[b, s, t, 0] = -math.asin(float(d[1]))
                angles[b, s, t, 1] = math.atan2(float(d[0]), float(d[2]))
    return frames, angles


def _compose(parts: str, factors: dict[str, Tensor]) -> Tensor:
    """``X = K^[K] @ T^[t] @ R^[R]`` (so ``Rt`` is the viewmat and ``KRt`` is ``P``)."""
    out = factors["I"]
    for name in ("K", "t", "R"):
        if name in parts:
            out = out @ factors[name]
    return out


def _rope_matrix(position: Tensor, dims: int) -> Tensor:
    """Dense ``(dims, dims)`` rotation that VGGT's RoPE applies to a token at ``(y, x)``."""
    out = torch.zeros(dims, dims, dtype=torch.float64)
    half = dims // 2
    num_freqs = half // 2
    for axis in range(2):  # y on the first half, x on the second
        for k in range(num_freqs):
            angle = float(position[axis]) * _BASE ** (-k / num_freqs)
            i, j = axis * half + k, axis * half + k + num_freqs
            c, s = math.cos(angle), math.sin(angle)
            # x'_i = x_i cos - x_j sin ; x'_j = x_j cos + x_i sin   (rotate-half pairing)
            out[i, i], out[i, j], out[j, i], out[j, j] = c, -s, s, c
    return out


def _positions(grid_size: tuple[int, int], num_special_tokens: int) -> Tensor:
    h, w = grid_size
    grid = [(0, 0)] * num_special_tokens + [(r + 1, c + 1) for r in range(h) for c in range(w)]
    return torch.tensor(grid, dtype=torch.float64)


def _homogeneous(linear: Tensor, offset: Tensor) -> Tensor:
    d = linear.shape[-1]
    out = torch.zeros(*linear.shape[:-2], d + 1, d + 1, dtype=torch.float64)
    out[..., :d, :d] = linear
    out[..., :d, d] = offset
    out[..., d, d] = 1.0
    return out


def _stream_operators(
    stream: StreamSpec,
    role: str,
    head_dim: int,
    token_cameras: dict[str, Tensor] | None,
    positions: Tensor,
) -> tuple[Tensor, Tensor]:
    """Per-token operators ``(first, second)``, each ``(B, S, T, D+1, D+1)``.

    qk: ``(Q, K)``; vo: ``(V, O)``. ``token_cameras`` are ``(B, S, T, 4, 4)`` factors;
    ``positions`` RoPE ``(y, x)`` per token, ``(B, S, T, 2)`` or ``(T, 2)``.
    """
    camera_dims, rope_dims = stream.layout(head_dim)
    if positions.ndim == 2:
        positions = positions[None, None]
    lead = token_cameras["I"].shape[:3] if token_cameras is not None else positions.shape[:3]
    linear = torch.eye(head_dim, dtype=torch.float64).repeat(*lead, 1, 1)
    offset = torch.zeros(*lead, head_dim, dtype=torch.float64)
    camera: CameraTerm | None = stream.camera
    if camera is not None:
        if camera.kind in ("matrix", "dual"):
            x = _compose(camera.parts, token_cameras)
            m = x if camera.kind == "matrix" else torch.linalg.inv(x).transpose(-1, -2)
            block = torch.kron(torch.eye(camera_dims // 4, dtype=torch.float64), m)
            linear[..., :camera_dims, :camera_dims] = block
        else:
            a = _compose(camera.parts, token_cameras)[..., :3, :3]
            trans = _compose(camera.translation, token_cameras)
            # b = Kn t (Kt) or t (t): the translation column of K^[K] @ T(t).
            b = trans[..., :3, 3]
            for n in range(camera_dims // 6):
                s = 6 * n
                linear[..., s : s + 3, s : s + 3] = a
                offset[..., s + 3 : s + 6] = b
    if stream.rope:
        rope = slice(camera_dims, camera_dims + rope_dims)
        positions = positions.expand(*lead, 2)
        for index in torch.cartesian_prod(*(torch.arange(n) for n in lead)).tolist():
            rot = _rope_matrix(positions[tuple(index)], rope_dims).T  # E = R(theta)^T
            linear[(*index, rope, rope)] = rot
    encoding = _homogeneous(linear, offset)  # E_t: x -> L x + c
    inverse = torch.linalg.inv(encoding)
    if role == "qk":
        # Q = [L^T | -c] (a transpose for matrix streams; tAdd subtracts b on both sides).
        first = _homogeneous(linear.transpose(-1, -2), -offset)
        return first, inverse
    return inverse, encoding


def naive_multiview_attention(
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
    return_scores: bool = False,
) -> Tensor | tuple[Tensor, Tensor]:
    """Float64 per-pair reference; same arguments as :func:`mvdepth.pe.multiview_attention`.

    With ``return_scores`` also returns the pre-softmax scores ``(B, heads, N, N)`` (with
    ``tadd_attention=blockwise`` one per group, stacked in front).
    """
    spec = resolve_encoding(encoding)
    B, heads, N, D = q.shape
    positions = _positions(grid_size, num_special_tokens)
    T = len(positions)
    S = N // T
    cameras = None
    if spec.uses_cameras:
        viewmats = viewmats.double()
        if viewmats.ndim == 4:  # per frame -> per token
            viewmats = viewmats[:, :, None].expand(-1, -1, T, -1, -1)
        if intrinsics is None:
            kn = torch.eye(3, dtype=torch.float64).expand(*viewmats.shape[:3], 3, 3)
        else:
            kn = _normalized_k(intrinsics.double(), image_size)
            if kn.ndim == 4:
                kn = kn[:, :, None].expand(-1, -1, T, -1, -1)
        if spec.per_token:
            frames, angles = _token_rays(
                viewmats[:, :, 0], intrinsics.double(), image_size, grid_size, num_special_tokens
            )
            if spec.cameras == "ray":
                viewmats, kn = frames, torch.eye(3, dtype=torch.float64).expand_as(kn)
            if spec.rope_positions == "angles":
                positions = angles * spec.angle_scale
        cameras = _camera_parts(viewmats, kn)
    q_op, k_op = _stream_operators(spec.qk, "qk", D, cameras, positions)
    v_op, o_op = _stream_operators(spec.vo, "vo", D, cameras, positions)

    def tokens(op: Tensor) -> Tensor:  # (B|1, S|1, T, E, E) -> (B, N, E, E)
        return op.expand(B, S, T, D + 1, D + 1).reshape(B, N, D + 1, D + 1)

    q_op, k_op, v_op, o_op = map(tokens, (q_op, k_op, v_op, o_op))
    ones = torch.ones(B, heads, N, 1, dtype=torch.float64)
    qh, kh, vh = (torch.cat([x.double(), ones], dim=-1) for x in (q, k, v))
    pair_values = torch.einsum("biac,bjcd->bijad", o_op, v_op)  # O_i V_j
    # One score per group of dims (all D but the homogeneous one; tAdd's blockwise form: its
    # rotation and its translation dims), each with its softmax and 1/sqrt(group dims); output
    # dim a takes the weights of its group.
    groups = spec.score_groups(D) or [list(range(D))]
    out = torch.zeros(B, heads, N, D, dtype=torch.float64)
    all_scores = []
    for group in groups:
        j_mask = torch.zeros(D + 1, dtype=torch.float64)
        j_mask[group] = 1.0
        pair_scores = torch.einsum("biac,a,bjad->bijcd", q_op, j_mask, k_op)  # Q_i^T J K_j
        scores = torch.einsum("bhic,bijcd,bhjd->bhij", qh, pair_scores, kh) / math.sqrt(len(group))
        weights = scores.softmax(dim=-1)
        values = torch.einsum("bhij,bijad,bhjd->bhia", weights, pair_values, vh)
        out[..., group] = values[..., group]
        all_scores.append(scores)
    scores = all_scores[0] if len(all_scores) == 1 else torch.stack(all_scores)
    return (out, scores) if return_scores else out
