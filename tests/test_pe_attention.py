"""The fast multi-view attention against the naive reference, and the encodings' properties."""

import math

import pytest
import torch
import torch.nn.functional as F
from conftest import random_cameras, random_qkv, random_rotations

from mvdepth.geometry import make_extrinsics, normalized_intrinsics, resize_intrinsics
from mvdepth.pe import (
    ENCODINGS,
    PEContext,
    apply_rope,
    grid_positions,
    multiview_attention,
    naive_multiview_attention,
    resolve_encoding,
    rope_tables,
)
from mvdepth.pe.rays import patch_directions, world_to_ray

# (batch, frames, heads, grid (h, w), special tokens, head dim, image (H, W))
SHAPES = [
    (2, 3, 2, (2, 3), 1, 64, (28, 42)),
    (1, 2, 3, (3, 2), 0, 48, (45, 30)),
    (1, 4, 1, (1, 2), 5, 64, (14, 28)),
]
ABLATIONS = (
    [
        {"qk": qk, "vo": vo}
        for qk in ("none", "2D", "P", "P+2D")
        for vo in ("none", "2D", "P", "P+2D")
    ]
    + [
        {"qk": "P+2D", "vo": f"{p}{r}"}
        for p in ("KRt", "Rt", "KR", "Kt", "K", "R", "t")
        for r in ("", "+2D")
    ]
    + [
        {"qk": "tadd+2D", "vo": "tadd+2D"},  # Table 2(b): tAdd on both streams
        {"qk": "P+2D", "vo": "tadd(KR,t)+2D"},  # the paper's tAdd (translation without Kn)
        {"qk": "none", "vo": "tadd(R,t)"},
        {"qk": "dual(Rt)", "vo": "dual(KRt)"},
        # The paper's block-wise tAdd (appendix A): rotation and translation scores apart.
        {"qk": "tadd+2D", "vo": "tadd+2D", "tadd_attention": "blockwise"},
        {"qk": "tadd(R,t)", "vo": "tadd(R,t)", "tadd_attention": "blockwise"},
        {"qk": "tadd+2D", "vo": "none", "tadd_attention": "blockwise"},
    ]
)
# Ray-space options beyond the presets: grid RoPE on ray frames (UCPE's released pipeline),
# scaled angles, angle RoPE with per-frame cameras or alone.
RAY_OPTIONS = [
    {"qk": "Rt+2D", "vo": "Rt+2D", "cameras": "ray"},
    {"qk": "dual(Rt)+2D", "vo": "tadd(R,t)+2D", "cameras": "ray", "rope_positions": "angles",
     "angle_scale": 3.0},
    {"qk": "KRt+2D", "vo": "KRt+2D", "rope_positions": "angles"},
    {"qk": "2D", "vo": "none", "rope_positions": "angles", "angle_scale": 20.0},
]  # fmt: skip
# The presets whose cameras are per frame (the ray presets build per-token frames themselves).
FRAME_PRESETS = [name for name in ENCODINGS if not resolve_encoding(name).per_token]
UCPE = ["ucpe", "ucpe_dual", "ucpe_tadd"]


def make_case(shape, seed=0, dtype=torch.float64):
    batch, frames, heads, grid, special, dim, image = shape
    viewmats, intrinsics = random_cameras(batch, frames, image, seed=seed)
    tokens = frames * (special + grid[0] * grid[1])
    q, k, v = random_qkv((batch, heads, tokens, dim), seed=seed + 1, dtype=dtype)
    kwargs = dict(
        viewmats=viewmats.to(dtype),
        intrinsics=intrinsics.to(dtype),
        image_size=image,
        grid_size=grid,
        num_special_tokens=special,
    )
    return q, k, v, kwargs


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"D{s[5]}-S{s[1]}-sp{s[4]}")
@pytest.mark.parametrize("encoding", list(ENCODINGS) + ABLATIONS + RAY_OPTIONS, ids=str)
def test_fast_equals_naive(encoding, shape):
    q, k, v, kwargs = make_case(shape)
    fast = multiview_attention(q, k, v, encoding=encoding, **kwargs)
    naive = naive_multiview_attention(q, k, v, encoding=encoding, **kwargs)
    assert fast.dtype == torch.float64 and fast.shape == q.shape
    torch.testing.assert_close(fast, naive, rtol=1e-10, atol=1e-10)


def test_cameras_change_the_output():
    """Guard against a vacuous comparison: camera presets differ from rope and from each other
    (but plucker's attention is rope's: its cameras enter the tokens)."""
    q, k, v, kwargs = make_case(SHAPES[0])
    outs = {name: multiview_attention(q, k, v, encoding=name, **kwargs) for name in ENCODINGS}
    assert torch.equal(outs.pop("plucker"), outs["rope"])
    names = list(outs)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert (outs[a] - outs[b]).abs().max() > 1e-3, (a, b)


def scores_of(context: PEContext, q, k, v):
    q_enc, k_enc, _ = context.encode(q, k, v)
    return q_enc @ k_enc.transpose(-1, -2) / math.sqrt(q.shape[-1])


def rigid(seed: int, translation: bool = True) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    rotation = random_rotations(1, g)[0]
    t = torch.tensor([0.7, -1.3, 2.1], dtype=torch.float64) if translation else torch.zeros(3)
    return make_extrinsics(rotation, t.double())


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_global_rigid_change_of_world(encoding):
    q, k, v, kwargs = make_case(SHAPES[0])
    moved = dict(kwargs, viewmats=kwargs["viewmats"] @ rigid(7))
    head_dim = q.shape[-1]
    common = dict(head_dim=head_dim, grid_size=kwargs["grid_size"], image_size=kwargs["image_size"])
    ctx = PEContext(
        encoding,
        viewmats=kwargs["viewmats"],
        intrinsics=kwargs["intrinsics"],
        num_special_tokens=1,
        **common,
    )
    ctx_moved = PEContext(
        encoding,
        viewmats=moved["viewmats"],
        intrinsics=kwargs["intrinsics"],
        num_special_tokens=1,
        **common,
    )
    # Attention scores are invariant for every preset.
    torch.testing.assert_close(scores_of(ctx, q, k, v), scores_of(ctx_moved, q, k, v))
    out = ctx.attention(q, k, v)
    out_moved = ctx_moved.attention(q, k, v)
    if encoding in ("dppe_tadd", "ucpe_tadd"):
        # tAdd's translation bias Kn_i t_i - Kn_j t_j is not invariant to a world translation...
        assert (out - out_moved).abs().max() > 1e-3
        # ...but it is to a rotation about the world origin.
        rotated = PEContext(
            encoding,
            viewmats=kwargs["viewmats"] @ rigid(7, translation=False),
            intrinsics=kwargs["intrinsics"],
            num_special_tokens=1,
            **common,
        )
        torch.testing.assert_close(rotated.attention(q, k, v), out, rtol=1e-10, atol=1e-10)
    else:
        torch.testing.assert_close(out_moved, out, rtol=1e-10, atol=1e-10)


def rope_only_reference(q, k, v, *, qk_rope_dims, vo_rope_dims, grid, special):
    """Plain attention with VGGT RoPE on the last dims of each stream and nothing else."""
    positions = grid_positions(grid, special)
    T = positions.shape[0]
    B, h, N, D = q.shape

    def rope(x, dims, inverse=False):
        if not dims:
            return x
        cos, sin = rope_tables(positions, dims, dtype=x.dtype)
        x5 = x.view(B, h, N // T, T, D)
        rotated = apply_rope(x5[..., D - dims :], cos, sin, inverse=inverse)
        return torch.cat([x5[..., : D - dims], rotated], -1).view(B, h, N, D)

    out = F.scaled_dot_product_attention(
        rope(q, qk_rope_dims), rope(k, qk_rope_dims), rope(v, vo_rope_dims)
    )
    return rope(out, vo_rope_dims, inverse=True)


@pytest.mark.parametrize("encoding", ["gta", "prope", "dppe_dual", "dppe_tadd"])
def test_identical_cameras_make_the_camera_part_the_identity(encoding):
    q, k, v, kwargs = make_case(SHAPES[0])
    same = dict(
        kwargs,
        viewmats=kwargs["viewmats"][:, :1].expand_as(kwargs["viewmats"]),
        intrinsics=kwargs["intrinsics"][:, :1].expand_as(kwargs["intrinsics"]),
    )
    out = multiview_attention(q, k, v, encoding=encoding, **same)
    expected = rope_only_reference(
        q, k, v, qk_rope_dims=32, vo_rope_dims=32, grid=(2, 3), special=1
    )
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("encoding", ["prope", "dppe_dual", "dppe_tadd"])  # gta has no K
def test_scaling_image_and_intrinsics_together(encoding):
    q, k, v, kwargs = make_case(SHAPES[0])
    (height, width), sx, sy = kwargs["image_size"], 3.0, 0.5
    scaled_k = torch.diag(torch.tensor([sx, sy, 1.0], dtype=torch.float64)) @ kwargs["intrinsics"]
    scaled = dict(kwargs, intrinsics=scaled_k, image_size=(int(height * sy), int(width * sx)))
    out = multiview_attention(q, k, v, encoding=encoding, **kwargs)
    torch.testing.assert_close(
        multiview_attention(q, k, v, encoding=encoding, **scaled), out, rtol=1e-10, atol=1e-10
    )
    # Swapping width and height is caught (it changes Kn when fx != fy and W != H).
    swapped = dict(kwargs, image_size=(width, height))
    assert (multiview_attention(q, k, v, encoding=encoding, **swapped) - out).abs().max() > 1e-3


@pytest.mark.parametrize("translation", ["Kt", "t"])
def test_tadd_rotation_and_translation_blocks(translation):
    """Values: rot blocks see A_i A_j^-1 only; trans blocks get exactly v_j + b_i - b_j."""
    shape = (1, 3, 2, (2, 3), 1, 64, (28, 42))
    q, k, v, kwargs = make_case(shape)
    encoding = {"qk": "none", "vo": f"tadd(KR,{translation})+2D"}
    out = multiview_attention(q, k, v, encoding=encoding, **kwargs)
    T = 7
    weights = (q @ k.transpose(-1, -2) / 8.0).softmax(-1)  # qk stream is plain attention
    kn = normalized_intrinsics(kwargs["intrinsics"], kwargs["image_size"])[0]  # (S, 3, 3)
    rotation, t = kwargs["viewmats"][0, :, :3, :3], kwargs["viewmats"][0, :, :3, 3]
    a = kn @ rotation
    b = (kn @ t.unsqueeze(-1)).squeeze(-1) if translation == "Kt" else t
    frame = torch.arange(q.shape[2]) // T
    a_tok, b_tok = a[frame], b[frame]  # per token (N, 3, 3), (N, 3)
    for block in range(5):  # 32 camera dims = 5 six-blocks + 2 passed through
        rot, trans = slice(6 * block, 6 * block + 3), slice(6 * block + 3, 6 * block + 6)
        rel = a_tok[:, None] @ torch.linalg.inv(a_tok)[None]  # (N, N, 3, 3): A_i A_j^-1
        expected_rot = torch.einsum("hij,ijab,hjb->hia", weights[0], rel, v[0, :, :, rot])
        torch.testing.assert_close(out[0, :, :, rot], expected_rot, rtol=1e-10, atol=1e-10)
        bias = b_tok[:, None] - b_tok[None]  # (N, N, 3): b_i - b_j
        expected_trans = weights[0] @ v[0, :, :, trans] + torch.einsum(
            "hij,ija->hia", weights[0], bias
        )
        torch.testing.assert_close(out[0, :, :, trans], expected_trans, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out[..., 30:32], weights @ v[..., 30:32], rtol=1e-10, atol=1e-10)

    # Perturbing every translation leaves the rotation blocks untouched.
    moved = kwargs["viewmats"].clone()
    moved[..., :3, 3] += torch.randn(moved.shape[:2] + (3,), dtype=torch.float64)
    out_moved = multiview_attention(q, k, v, encoding=encoding, **dict(kwargs, viewmats=moved))
    rot_dims = [6 * n + i for n in range(5) for i in range(3)]
    trans_dims = [6 * n + 3 + i for n in range(5) for i in range(3)]
    torch.testing.assert_close(out_moved[..., rot_dims], out[..., rot_dims], rtol=1e-10, atol=1e-10)
    assert (out_moved[..., trans_dims] - out[..., trans_dims]).abs().max() > 1e-3


def test_blockwise_tadd_is_the_papers_formula():
    """Appendix A written out for one head without RoPE (qk = vo = tadd(R,t), head dim 12:
    rotation dims [0:3] + [6:9], translation dims [3:6] + [9:12]):

        s^R_ij = q_i^R . g^R(i) g^R(j)^-1 k_j^R / sqrt(d/2)
        s^t_ij = (q_i^t + g^t(i)) . (k_j^t + g^t(j)) / sqrt(d/2)
        o^R_i = g^R(i) sum_j a^R_ij g^R(j)^-1 v_j^R
        o^t_i = g^t(i) + sum_j a^t_ij (v_j^t - g^t(j))

    with g^R = I (x) R, g^t = 1 (x) t. mvdepth follows the authors' code on q/k, subtracting t
    (q - t_i).(k - t_j): the paper's formula with the translation dims of q and k negated."""
    shape = (1, 3, 1, (2, 2), 0, 12, (28, 28))
    q, k, v, kwargs = make_case(shape)
    encoding = {"qk": "tadd(R,t)", "vo": "tadd(R,t)", "tadd_attention": "blockwise"}
    out = multiview_attention(q, k, v, encoding=encoding, **kwargs)
    rot, trans = [0, 1, 2, 6, 7, 8], [3, 4, 5, 9, 10, 11]
    frame = torch.arange(q.shape[2]) // 4
    rotation = kwargs["viewmats"][0, frame, :3, :3]  # (N, 3, 3)
    t = kwargs["viewmats"][0, frame, :3, 3]  # (N, 3)
    g_r = torch.stack([torch.block_diag(r, r) for r in rotation])  # I_2 (x) R, (N, 6, 6)
    g_t = t.repeat(1, 2)  # 1_2 (x) t, (N, 6)
    q0, k0, v0 = q[0, 0], k[0, 0], v[0, 0]
    sign = torch.ones(12, dtype=torch.float64)
    sign[trans] = -1.0  # the authors' code's sign convention on q/k
    qp, kp = q0 * sign, k0 * sign
    rel = g_r[:, None] @ torch.linalg.inv(g_r)[None]  # (N, N, 6, 6)
    s_r = torch.einsum("ia,ijab,jb->ij", qp[:, rot], rel, kp[:, rot]) / math.sqrt(6)
    s_t = (qp[:, trans] + g_t) @ (kp[:, trans] + g_t).T / math.sqrt(6)
    a_r, a_t = s_r.softmax(-1), s_t.softmax(-1)
    o_r = torch.einsum("ij,ijab,jb->ia", a_r, rel, v0[:, rot])
    o_t = g_t + a_t @ (v0[:, trans] - g_t)
    torch.testing.assert_close(out[0, 0, :, rot], o_r, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(out[0, 0, :, trans], o_t, rtol=1e-10, atol=1e-10)
    # Guard: the joint form (one softmax) gives another result.
    joint = multiview_attention(q, k, v, encoding=dict(encoding, tadd_attention="joint"), **kwargs)
    assert (joint - out).abs().max() > 1e-3
    with pytest.raises(ValueError, match="blockwise"):
        resolve_encoding({"qk": "P+2D", "vo": "tadd+2D", "tadd_attention": "blockwise"})


def test_dual_puts_translation_only_in_the_homogeneous_dim():
    shape = (1, 3, 2, (2, 3), 1, 64, (28, 42))
    q, k, v, kwargs = make_case(shape)
    moved = kwargs["viewmats"].clone()
    moved[..., :3, 3] += torch.randn(moved.shape[:2] + (3,), dtype=torch.float64)
    for vo, translation_free in (("dual(KRt)", True), ("KRt", False)):
        encoding = {"qk": "none", "vo": vo}
        out = multiview_attention(q, k, v, encoding=encoding, **kwargs)
        out_moved = multiview_attention(q, k, v, encoding=encoding, **dict(kwargs, viewmats=moved))
        first3 = [4 * n + i for n in range(16) for i in range(3)]
        fourth = [4 * n + 3 for n in range(16)]
        diff3 = (out_moved[..., first3] - out[..., first3]).abs().max()
        if translation_free:  # dual: (P_i P_j^-1)^-T has a zero top-right column
            assert diff3 < 1e-12
            assert (out_moved[..., fourth] - out[..., fourth]).abs().max() > 1e-3
        else:  # PRoPE mixes translation into the first three dims
            assert diff3 > 1e-3
            torch.testing.assert_close(out_moved[..., fourth], out[..., fourth])


def test_rope_preset_is_sdpa_with_vggt_rope_on_q_and_k():
    q, k, v, kwargs = make_case(SHAPES[0])
    out = multiview_attention(
        q,
        k,
        v,
        encoding="rope",
        viewmats=None,
        intrinsics=None,
        image_size=None,
        grid_size=(2, 3),
        num_special_tokens=1,
    )
    expected = rope_only_reference(q, k, v, qk_rope_dims=64, vo_rope_dims=0, grid=(2, 3), special=1)
    torch.testing.assert_close(out, expected, rtol=1e-12, atol=1e-12)


def vggt_rope_formula(tokens, positions, base=100.0):
    """VGGT's RotaryPositionEmbedding2D as documented: y on the first half, x on the second."""
    dim = tokens.shape[-1] // 2
    inv_freq = 1.0 / base ** (torch.arange(0, dim, 2, dtype=torch.float64) / dim)
    halves = []
    for axis, feats in enumerate(tokens.chunk(2, dim=-1)):
        angles = positions[..., axis].double()[..., None] * inv_freq  # (B, N, dim/2)
        angles = torch.cat([angles, angles], -1)[:, None]  # (B, 1, N, dim)
        x1, x2 = feats[..., : dim // 2], feats[..., dim // 2 :]
        halves.append(feats * angles.cos() + torch.cat([-x2, x1], -1) * angles.sin())
    return torch.cat(halves, -1)


def test_rope_tables_match_vggt_formula():
    grid, special, frames = (3, 4), 5, 2
    positions = grid_positions(grid, special)
    assert positions[:special].abs().sum() == 0
    assert positions[special].tolist() == [1, 1] and positions[special + 1].tolist() == [1, 2]
    assert positions[-1].tolist() == [3, 4]
    g = torch.Generator().manual_seed(0)
    tokens = torch.randn(2, 3, frames * positions.shape[0], 64, generator=g, dtype=torch.float64)
    all_positions = positions.repeat(frames, 1).expand(2, -1, -1)
    cos, sin = rope_tables(positions, 64, dtype=torch.float64)
    ours = apply_rope(tokens.view(2, 3, frames, -1, 64), cos, sin).view_as(tokens)
    torch.testing.assert_close(ours, vggt_rope_formula(tokens, all_positions))
    back = apply_rope(ours.view(2, 3, frames, -1, 64), cos, sin, inverse=True).view_as(tokens)
    torch.testing.assert_close(back, tokens)


@pytest.mark.parametrize("encoding", [*ENCODINGS, {"qk": "tadd+2D", "vo": "tadd+2D"}], ids=str)
def test_frame_attention_equals_per_frame_attention(encoding):
    q, k, v, kwargs = make_case(SHAPES[0])
    B, h, N, D = q.shape
    S, T = 3, 7
    ctx = PEContext(encoding, head_dim=D, **kwargs)

    def frames(x):
        return x.view(B, h, S, T, D).transpose(1, 2).reshape(B * S, h, T, D)

    out = ctx.frame_attention(frames(q), frames(k), frames(v)).view(B, S, h, T, D)
    for b in range(B):
        for s in range(S):
            one = dict(
                kwargs,
                viewmats=kwargs["viewmats"][b : b + 1, s : s + 1],
                intrinsics=kwargs["intrinsics"][b : b + 1, s : s + 1],
            )
            piece = [x[b : b + 1, :, s * T : (s + 1) * T] for x in (q, k, v)]
            expected = naive_multiview_attention(*piece, encoding=encoding, **one)
            torch.testing.assert_close(out[b, s], expected[0], rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("encoding", ["prope", "dppe_tadd", "dppe_dual", *UCPE])
def test_permuting_frames_permutes_outputs(encoding):
    q, k, v, kwargs = make_case(SHAPES[0])
    B, h, N, D = q.shape
    order = torch.tensor([2, 0, 1])

    def permute(x):
        return x.view(B, h, 3, 7, D)[:, :, order].reshape(B, h, N, D)

    permuted = dict(
        kwargs, viewmats=kwargs["viewmats"][:, order], intrinsics=kwargs["intrinsics"][:, order]
    )
    out = multiview_attention(q, k, v, encoding=encoding, **kwargs)
    out_p = multiview_attention(permute(q), permute(k), permute(v), encoding=encoding, **permuted)
    torch.testing.assert_close(out_p, permute(out), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "encoding",
    ["gta", "prope", "dppe_tadd", "dppe_dual", {"qk": "tadd+2D", "vo": "dual(Rt)"}, *UCPE],
    ids=str,
)
def test_gradcheck(encoding):
    viewmats, intrinsics = random_cameras(1, 2, (14, 28), seed=3)
    q, k, v = random_qkv((1, 1, 2 * 3, 16), seed=4)
    translation = viewmats[..., :3, 3].clone().requires_grad_(True)
    focal = intrinsics[..., :2, :2].diagonal(dim1=-2, dim2=-1).clone().requires_grad_(True)
    q, k, v = (x.requires_grad_(True) for x in (q, k, v))

    def fn(q, k, v, translation, focal):
        vm = torch.cat(
            [torch.cat([viewmats[..., :3, :3], translation[..., None]], -1), viewmats[..., 3:, :]],
            -2,
        )
        K = intrinsics.clone()
        K = (
            K
            + torch.diag_embed(torch.cat([focal, torch.ones_like(focal[..., :1])], -1))
            - torch.diag_embed(K.diagonal(dim1=-2, dim2=-1))
        )
        return multiview_attention(
            q,
            k,
            v,
            encoding=encoding,
            viewmats=vm,
            intrinsics=K,
            image_size=(14, 28),
            grid_size=(1, 2),
            num_special_tokens=1,
        )

    # fast_mode: the Jacobian checked along random directions (a wrong gradient fails with
    # probability 1), not entry by entry: a second per encoding instead of five or more.
    assert torch.autograd.gradcheck(
        fn, (q, k, v, translation, focal), eps=1e-6, atol=1e-6, fast_mode=True
    )


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_bf16_keeps_dtype_and_precision(encoding):
    q, k, v, kwargs = make_case(SHAPES[0])
    kwargs32 = dict(
        kwargs, viewmats=kwargs["viewmats"].float(), intrinsics=kwargs["intrinsics"].float()
    )
    out = multiview_attention(
        q.bfloat16(), k.bfloat16(), v.bfloat16(), encoding=encoding, **kwargs32
    )
    assert out.dtype == torch.bfloat16
    reference = naive_multiview_attention(q, k, v, encoding=encoding, **kwargs)
    error = (out.double() - reference).abs().max() / reference.abs().max()
    assert error < 3e-2, float(error)


def test_bad_inputs_name_the_argument():
    q, k, v, kwargs = make_case(SHAPES[0])

    def call(**override):
        args = dict(kwargs, encoding="prope")
        args.update(override)
        qq = args.pop("q", q)
        return multiview_attention(qq, args.pop("k", k), args.pop("v", v), **args)

    with pytest.raises(ValueError, match="head dim 36"):
        shape = (2, 2, 21, 36)
        call(
            q=torch.zeros(shape).double(),
            k=torch.zeros(shape).double(),
            v=torch.zeros(shape).double(),
        )
    with pytest.raises(ValueError, match="same shape"):
        call(k=k[:, :, :14])
    with pytest.raises(ValueError, match="tokens_per_frame"):
        call(q=q[:, :, :20], k=k[:, :, :20], v=v[:, :, :20])
    with pytest.raises(ValueError, match="cameras are"):
        call(viewmats=kwargs["viewmats"][:, :2], intrinsics=kwargs["intrinsics"][:, :2])
    with pytest.raises(ValueError, match="uses cameras"):
        call(viewmats=None)
    bad = kwargs["viewmats"].clone()
    bad[0, 0, 1, 1] = float("inf")
    with pytest.raises(ValueError, match="viewmats contains non-finite"):
        call(viewmats=bad)
    bad = kwargs["viewmats"].clone()
    bad[0, 0, :3, :3] *= 2.0
    with pytest.raises(ValueError, match="viewmats: rotation part is not orthonormal"):
        call(viewmats=bad)
    bad = kwargs["viewmats"].clone()
    bad[0, 0, 3, 2] = 1.0
    with pytest.raises(ValueError, match="viewmats must be affine"):
        call(viewmats=bad)
    bad_k = kwargs["intrinsics"].clone()
    bad_k[0, 1, 0, 0] = -5.0
    with pytest.raises(ValueError, match="intrinsics: focal lengths"):
        call(intrinsics=bad_k)
    with pytest.raises(ValueError, match="intrinsics must have shape"):
        call(intrinsics=kwargs["intrinsics"][..., :2, :])
    with pytest.raises(ValueError, match="grid_size"):
        call(grid_size=(2, 0))
    with pytest.raises(ValueError, match="image_size"):
        call(image_size=(28,))
    with pytest.raises(ValueError, match="num_special_tokens"):
        call(num_special_tokens=-1)
    with pytest.raises(ValueError, match="unknown encoding"):
        call(encoding="pope")


def per_token(kwargs, tokens_per_frame):
    """The per-frame cameras of ``kwargs`` repeated for every token of their frame."""
    out = dict(kwargs)
    out["viewmats"] = kwargs["viewmats"][:, :, None].expand(-1, -1, tokens_per_frame, -1, -1)
    out["intrinsics"] = kwargs["intrinsics"][:, :, None].expand(-1, -1, tokens_per_frame, -1, -1)
    return out


@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: f"D{s[5]}-S{s[1]}-sp{s[4]}")
@pytest.mark.parametrize("encoding", FRAME_PRESETS + ABLATIONS[-4:], ids=str)
def test_per_frame_cameras_are_per_token_cameras_broadcast(encoding, shape):
    q, k, v, kwargs = make_case(shape)
    batch, frames, _, grid, special, dim, _ = shape
    tokens = special + grid[0] * grid[1]
    common = dict(head_dim=dim, grid_size=grid, num_special_tokens=special)
    common["image_size"] = kwargs["image_size"]
    frame_ctx = PEContext(
        encoding, viewmats=kwargs["viewmats"], intrinsics=kwargs["intrinsics"], **common
    )
    expanded = per_token(kwargs, tokens)
    token_ctx = PEContext(
        encoding, viewmats=expanded["viewmats"], intrinsics=expanded["intrinsics"], **common
    )
    exact = dict(rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(token_ctx.attention(q, k, v), frame_ctx.attention(q, k, v), **exact)
    rows = (batch * frames, q.shape[1], tokens, dim)
    qf, kf, vf = (x.view(batch, -1, frames, tokens, dim).transpose(1, 2).reshape(rows)
                  for x in (q, k, v))  # fmt: skip
    torch.testing.assert_close(
        token_ctx.frame_attention(qf, kf, vf), frame_ctx.frame_attention(qf, kf, vf), **exact
    )


def test_per_token_cameras_act_inside_a_frame():
    """Different cameras for the tokens of one frame: frame attention is no longer RoPE only."""
    shape = SHAPES[0]
    q, k, v, kwargs = make_case(shape)
    batch, frames, heads, grid, special, dim, image = shape
    tokens = special + grid[0] * grid[1]
    rotations = random_rotations(batch * frames * tokens, torch.Generator().manual_seed(5))
    viewmats = make_extrinsics(
        rotations, torch.randn(batch * frames * tokens, 3, dtype=torch.float64)
    )
    viewmats = viewmats.view(batch, frames, tokens, 4, 4)
    rows = (batch * frames, heads, tokens, dim)
    qf, kf, vf = (x.view(batch, heads, frames, tokens, dim).transpose(1, 2).reshape(rows)
                  for x in (q, k, v))  # fmt: skip
    common = dict(head_dim=dim, grid_size=grid, num_special_tokens=special)
    rays = PEContext("prope", viewmats=viewmats, **common)  # no intrinsics: Kn = I
    rope = PEContext("rope", **common)
    assert (rays.frame_attention(qf, kf, vf) - rope.frame_attention(qf, kf, vf)).abs().max() > 1e-3
    with pytest.raises(ValueError, match="tokens_per_frame"):
        PEContext("prope", viewmats=viewmats[:, :, 1:], **common)
    with pytest.raises(ValueError, match="needs intrinsics"):
        PEContext("prope", viewmats=viewmats[:, :, 0], **common)


def test_ray_cameras_are_per_token_world_to_ray_frames():
    """cameras=ray is exactly the per-token path fed with UCPE's world-to-ray frames."""
    q, k, v, kwargs = make_case(SHAPES[0])
    grid, image, special = kwargs["grid_size"], kwargs["image_size"], kwargs["num_special_tokens"]
    common = dict(head_dim=q.shape[-1], grid_size=grid, num_special_tokens=special)
    directions = patch_directions(kwargs["intrinsics"], image, grid, special)
    frames = world_to_ray(kwargs["viewmats"], directions)
    for vo in ("Rt+2D", "dual(Rt)+2D", "tadd(R,t)+2D"):
        explicit = PEContext({"qk": "Rt+2D", "vo": vo}, viewmats=frames, **common)
        ray = PEContext(
            {"qk": "Rt+2D", "vo": vo, "cameras": "ray"},
            viewmats=kwargs["viewmats"],
            intrinsics=kwargs["intrinsics"],
            image_size=image,
            **common,
        )
        exact = dict(rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(ray.attention(q, k, v), explicit.attention(q, k, v), **exact)
    with pytest.raises(ValueError, match="builds token rays"):
        PEContext("ucpe", viewmats=frames, intrinsics=None, **common)


@pytest.mark.parametrize("encoding", UCPE)
def test_ray_frames_of_one_camera_share_its_centre(encoding):
    """Inside a frame all rays start at the camera centre: moving the centres leaves ucpe's and
    ucpe_dual's frame attention unchanged (relative frames are pure rotations), not tAdd's
    (b_i - b_j = -(R_i - R_j) c), and it changes global attention for all three."""
    q, k, v, kwargs = make_case(SHAPES[0])
    B, h, N, D = q.shape
    S, T = 3, 7
    moved = kwargs["viewmats"].clone()
    moved[..., :3, 3] += torch.randn(B, S, 3, generator=torch.Generator().manual_seed(3)).double()
    ctx = PEContext(encoding, head_dim=D, **kwargs)
    ctx_moved = PEContext(encoding, head_dim=D, **dict(kwargs, viewmats=moved))

    def frames(x):
        return x.view(B, h, S, T, D).transpose(1, 2).reshape(B * S, h, T, D)

    qf, kf, vf = frames(q), frames(k), frames(v)
    frame_diff = (ctx.frame_attention(qf, kf, vf) - ctx_moved.frame_attention(qf, kf, vf)).abs()
    if encoding == "ucpe_tadd":
        assert frame_diff.max() > 1e-3
    else:
        assert frame_diff.max() < 1e-12
    assert (ctx.attention(q, k, v) - ctx_moved.attention(q, k, v)).abs().max() > 1e-3


@pytest.mark.parametrize("encoding", UCPE)
def test_ray_encodings_are_unchanged_by_resizing_the_images(encoding):
    """The rays through the patch centres stay the same when the images and their intrinsics
    are resized together (pixel centres map as u' = (u + 1/2) s - 1/2)."""
    q, k, v, kwargs = make_case(SHAPES[0])
    (height, width), new = kwargs["image_size"], (14, 84)
    resized = dict(
        kwargs,
        intrinsics=resize_intrinsics(kwargs["intrinsics"], (height, width), new),
        image_size=new,
    )
    out = multiview_attention(q, k, v, encoding=encoding, **kwargs)
    torch.testing.assert_close(
        multiview_attention(q, k, v, encoding=encoding, **resized), out, rtol=1e-10, atol=1e-10
    )
    swapped = dict(kwargs, image_size=(width, height))
    assert (multiview_attention(q, k, v, encoding=encoding, **swapped) - out).abs().max() > 1e-3
