"""Golden outputs from the authors' reference code (see tests/data/README.md for provenance)."""

from pathlib import Path

import pytest
import torch

from mvdepth.pe import PRESETS, PEContext, grid_positions, multiview_attention
from mvdepth.pe.rays import patch_directions, ray_angles, world_to_ray

GOLDEN = torch.load(Path(__file__).parent / "data" / "pe_golden.pt", weights_only=True)


@pytest.mark.parametrize(
    "case", GOLDEN["dppe"], ids=lambda c: f"{c['qk_pe']}-{c['vo_pe']}-D{c['head_dim']}"
)
def test_matches_dppe_reference_code(case):
    out = multiview_attention(
        case["q"],
        case["k"],
        case["v"],
        encoding={"qk": case["ours_qk"], "vo": case["ours_vo"]},
        viewmats=case["viewmats"],
        intrinsics=case["intrinsics"],
        image_size=tuple(case["image_size"]),
        grid_size=tuple(case["grid_size"]),
        num_special_tokens=case["num_special_tokens"],
    )
    dims = case["compare_dims"]
    torch.testing.assert_close(out[..., :dims], case["out"][..., :dims], rtol=1e-10, atol=1e-10)


def test_rope_matches_vggt_reference_code():
    case = GOLDEN["vggt_rope"]
    grid, special, frames = tuple(case["grid_size"]), case["num_special_tokens"], case["num_frames"]
    positions = grid_positions(grid, special).repeat(frames, 1)
    assert torch.equal(positions, case["positions"][0])
    context = PEContext(
        "rope", head_dim=case["head_dim"], grid_size=grid, num_special_tokens=special
    )
    q, k, v = case["q"], case["k"], case["v"]
    rotated_q, rotated_k, same_v = context.encode(q, k, v)
    # VGGT builds its angles in float32, hence the 1e-6 tolerance.
    torch.testing.assert_close(rotated_q, case["rotated_q"], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(rotated_k, case["rotated_k"], rtol=1e-6, atol=1e-6)
    assert same_v is v  # VGGT does not rotate values
    torch.testing.assert_close(
        context.attention(q, k, v), case["attention_out"], rtol=1e-6, atol=1e-6
    )


def test_ray_frames_and_angles_match_ucpe_reference_code():
    case = GOLDEN["ucpe"]
    (h, w), S = case["grid_size"], case["viewmats"].shape[1]
    directions = patch_directions(case["intrinsics"], tuple(case["image_size"]), (h, w))
    torch.testing.assert_close(directions, case["directions"].reshape(1, S, h * w, 3))
    frames = world_to_ray(case["viewmats"], directions)
    torch.testing.assert_close(frames, case["raymats"].reshape(1, S, h * w, 4, 4))
    torch.testing.assert_close(ray_angles(directions), case["angles"].reshape(1, S, h * w, 2))


@pytest.mark.parametrize("index", range(3))
def test_ucpe_matches_ucpe_reference_code(index):
    """UCPE's per-token PRoPE (no K) on its world-to-ray frames with angle RoPE coefficients,
    every output dim (the RoPE sign and axis order are mapped in the generator, see README)."""
    case, run = GOLDEN["ucpe"], GOLDEN["ucpe"]["cases"][index]
    context = PEContext(
        {**PRESETS["ucpe"], "angle_scale": run["angle_scale"]},
        head_dim=run["head_dim"],
        grid_size=tuple(case["grid_size"]),
        viewmats=case["viewmats"],
        intrinsics=case["intrinsics"],
        image_size=tuple(case["image_size"]),
    )
    out = context.attention(run["q"], run["k"], run["v"])
    torch.testing.assert_close(out, run["out"], rtol=1e-10, atol=1e-10)
