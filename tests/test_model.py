"""The depth model at the tiny size: shapes, freezing, checkpointing, symmetries, precision."""

import warnings

import pytest
import torch
from conftest import random_cameras, random_rotations

from mvdepth.config import compose
from mvdepth.geometry import make_extrinsics
from mvdepth.model import build_model
from mvdepth.model.summary import parameter_counts


def tiny(pe="rope", *overrides):
    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = build_model(compose(["model=tiny", f"pe={pe}", *overrides]))
    # Non-trivial special tokens and layer scales so that every part of the model matters.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith(("camera_token", "register_token")):
                p.normal_(0, 0.5)
            elif name.endswith("gamma"):
                p.uniform_(0.1, 0.5)
    return model.eval()


def inputs(batch, frames, size, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(batch, frames, 3, *size, generator=g)
    extrinsics, intrinsics = random_cameras(batch, frames, size, seed=seed, dtype=torch.float32)
    return images, extrinsics, intrinsics


@pytest.mark.parametrize("frames", [1, 2, 5])
@pytest.mark.parametrize("size", [(28, 42), (42, 28)])
@pytest.mark.parametrize("pe", ["rope", "prope", "ucpe_tadd"])
def test_output_shapes(frames, size, pe):
    model = tiny(pe)
    images, extrinsics, intrinsics = inputs(2, frames, size)
    with torch.no_grad():
        out = model(images, extrinsics, intrinsics)
    assert out["depth"].shape == out["depth_conf"].shape == (2, frames, *size)
    assert (out["depth"] > 0).all() and (out["depth_conf"] > 1).all()


def test_backbone_is_frozen():
    model = tiny("prope").train()
    backbone = model.aggregator.patch_embed
    assert not backbone.training and model.aggregator.training
    assert all(not p.requires_grad for p in backbone.parameters())
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    images, extrinsics, intrinsics = inputs(1, 2, (28, 28))
    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=1e-2)
    model(images, extrinsics, intrinsics)["depth"].mean().backward()
    assert all(p.grad is None for p in backbone.parameters())
    assert model.aggregator.frame_blocks[0].attn.qkv.weight.grad is not None
    optimizer.step()
    for key, value in backbone.state_dict().items():
        assert torch.equal(value, before[key]), key
    patches = backbone(images.flatten(0, 1))
    assert not patches.requires_grad  # no graph is built through the backbone


@pytest.mark.parametrize("trainable", ["patch_embed", "all"])
def test_cpu_proxy_may_train_the_backbone(trainable):
    """``model.backbone.trainable`` (CPU proxies only): the chosen part takes gradients and
    changes under the optimiser, the rest stays exactly as it was."""
    model = tiny("prope", f"model.backbone.trainable={trainable}").train()
    backbone = model.aggregator.patch_embed
    assert not backbone.training  # DINOv2 has no dropout; eval mode either way
    patch = backbone.vit.patch_embed.proj.weight
    block = backbone.vit.blocks[0].attn.qkv.weight
    assert patch.requires_grad and block.requires_grad == (trainable == "all")
    assert any(p is patch for p in model.trainable_parameters())
    before = {k: v.clone() for k, v in backbone.state_dict().items()}
    images, extrinsics, intrinsics = inputs(1, 2, (28, 28))
    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=1e-2)
    model(images, extrinsics, intrinsics)["depth"].mean().backward()
    assert patch.grad is not None and patch.grad.abs().sum() > 0
    optimizer.step()
    after = backbone.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert "vit.patch_embed.proj.weight" in changed
    assert ("vit.blocks.0.attn.qkv.weight" in changed) == (trainable == "all")
    with pytest.raises(ValueError, match="trainable"):
        tiny("prope", "model.backbone.trainable=some")


def test_gradient_checkpointing_gives_the_same_gradients():
    images, extrinsics, intrinsics = inputs(1, 3, (28, 42))
    grads = []
    for checkpointing in (False, True):
        model = tiny("dppe_tadd", f"model.aggregator.gradient_checkpointing={checkpointing}")
        model.train()
        model(images, extrinsics, intrinsics)["depth"].square().mean().backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and len(grads[0]) > 50
    for name in grads[0]:
        torch.testing.assert_close(grads[1][name], grads[0][name], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("pe", ["rope", "prope", "dppe_dual"])
def test_permuting_frames_after_the_first_permutes_outputs(pe):
    model = tiny(pe)
    images, extrinsics, intrinsics = inputs(1, 4, (28, 42))
    order = torch.tensor([0, 3, 1, 2])
    with torch.no_grad():
        out = model(images, extrinsics, intrinsics)
        permuted = model(images[:, order], extrinsics[:, order], intrinsics[:, order])
    torch.testing.assert_close(permuted["depth"], out["depth"][:, order], rtol=1e-5, atol=1e-6)
    # Frame 0 is the reference: swapping it with another frame changes the prediction.
    swap = torch.tensor([1, 0, 2, 3])
    with torch.no_grad():
        swapped = model(images[:, swap], extrinsics[:, swap], intrinsics[:, swap])
    assert (swapped["depth"] - out["depth"][:, swap]).abs().max() > 1e-4


@pytest.mark.parametrize("pe", ["gta", "prope", "dppe_dual", "dppe_tadd", "ucpe", "ucpe_tadd"])
def test_depth_is_invariant_to_a_global_rigid_change_of_world(pe):
    model = tiny(pe)
    images, extrinsics, intrinsics = inputs(1, 3, (28, 42))
    g = torch.Generator().manual_seed(3)
    rotation = random_rotations(1, g, dtype=torch.float32)[0]
    # tAdd's additive translation term is invariant to rotations only (see the PE notes).
    tadd = pe.endswith("_tadd")
    translation = torch.zeros(3) if tadd else torch.tensor([0.4, -1.0, 0.7])
    world = make_extrinsics(rotation, translation)
    with torch.no_grad():
        out = model(images, extrinsics, intrinsics)["depth"]
        moved = model(images, extrinsics @ world, intrinsics)["depth"]
        other = model(images, extrinsics.flip(1), intrinsics)["depth"]
    torch.testing.assert_close(moved, out, rtol=1e-4, atol=1e-5)
    assert (other - out).abs().max() > 1e-4  # the cameras do matter


def test_plucker_embedding_starts_at_zero_and_learns():
    """A plucker model with rope's weights predicts what rope does; one step later the rays
    (and so the cameras) matter."""
    rope, plucker = tiny("rope"), tiny("plucker")
    missing, unexpected = plucker.load_state_dict(rope.state_dict(), strict=False)
    assert not unexpected and missing == [
        "ray_embedding.proj.proj.weight",
        "ray_embedding.proj.proj.bias",
    ]
    images, extrinsics, intrinsics = inputs(1, 3, (28, 42))
    with torch.no_grad():
        expected = rope(images, extrinsics, intrinsics)["depth"]
        torch.testing.assert_close(plucker(images, extrinsics, intrinsics)["depth"], expected)
    assert not plucker.encoding.uses_cameras and plucker.needs_cameras and not rope.needs_cameras
    with pytest.raises(ValueError, match="embeds rays: pass the cameras"):
        plucker(images)
    weight = plucker.ray_embedding.proj.proj.weight
    assert weight.requires_grad and any(p is weight for p in plucker.trainable_parameters())
    optimizer = torch.optim.SGD(plucker.trainable_parameters(), lr=1e-2)
    plucker.train()
    plucker(images, extrinsics, intrinsics)["depth"].mean().backward()
    assert weight.grad.abs().max() > 0
    optimizer.step()
    plucker.eval()
    with torch.no_grad():
        out = plucker(images, extrinsics, intrinsics)["depth"]
        other = plucker(images, extrinsics.flip(1), intrinsics.flip(1))["depth"]
    assert (other - out).abs().max() > 1e-6


def test_bf16_autocast_forward():
    model = tiny("dppe_dual")
    images, extrinsics, intrinsics = inputs(1, 2, (28, 28))
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(images, extrinsics, intrinsics)
    with torch.no_grad():
        reference = model(images, extrinsics, intrinsics)
    assert out["depth"].dtype == torch.float32  # the head runs in float32
    assert torch.isfinite(out["depth"]).all()
    torch.testing.assert_close(out["depth"], reference["depth"], rtol=0.05, atol=0.05)


def test_camera_and_image_validation():
    model = tiny("prope")
    images, extrinsics, intrinsics = inputs(1, 2, (28, 28))
    with pytest.raises(ValueError, match="uses cameras"):
        model(images)
    with pytest.raises(ValueError, match="multiples of 14"):
        model(images[..., :27], extrinsics, intrinsics)
    bad = extrinsics.clone()
    bad[0, 1, :3, :3] *= 3
    with pytest.raises(ValueError, match="extrinsics: rotation part is not orthonormal"):
        model(images, bad, intrinsics)
    with pytest.raises(ValueError, match=r"extrinsics must be \(1, 2, 4, 4\)"):
        model(images, extrinsics[:, :1], intrinsics[:, :1])
    with torch.no_grad():  # rope needs no cameras
        tiny("rope")(images)


def test_pe_blocks_selects_where_the_encoding_applies():
    images, extrinsics, intrinsics = inputs(1, 3, (28, 42))
    with torch.no_grad():
        both = tiny("prope")(images, extrinsics, intrinsics)["depth"]
        frame_only = tiny("prope", "model.aggregator.pe_blocks=[frame]")(
            images, extrinsics, intrinsics
        )
        nowhere = tiny("none")(images)["depth"]
        no_blocks = tiny("prope", "model.aggregator.pe_blocks=[]")(images, extrinsics, intrinsics)
    torch.testing.assert_close(no_blocks["depth"], nowhere)
    assert (frame_only["depth"] - both).abs().max() > 1e-4
    assert (frame_only["depth"] - nowhere).abs().max() > 1e-4


def test_frame_blocks_may_keep_vggts_full_head_rope():
    """model.aggregator.frame_encoding=rope: the frame blocks compute exactly what rope's do
    (full-head RoPE), the global blocks keep the camera encoding."""
    images, extrinsics, intrinsics = inputs(1, 3, (28, 42))
    option = "model.aggregator.frame_encoding=rope"
    with torch.no_grad():
        frames_rope = tiny("prope", option, "model.aggregator.pe_blocks=[frame]")(
            images, extrinsics, intrinsics
        )["depth"]
        rope = tiny("rope", "model.aggregator.pe_blocks=[frame]")(images)["depth"]
        mixed = tiny("prope", option)(images, extrinsics, intrinsics)["depth"]
        prope = tiny("prope")(images, extrinsics, intrinsics)["depth"]
        global_only = tiny("prope", "model.aggregator.pe_blocks=[global]")(
            images, extrinsics, intrinsics
        )["depth"]
    torch.testing.assert_close(frames_rope, rope)
    assert (mixed - prope).abs().max() > 1e-4 and (mixed - global_only).abs().max() > 1e-4


def test_vggt_1b_parameter_counts():
    with warnings.catch_warnings(), torch.device("meta"):
        warnings.simplefilter("ignore")
        model = build_model(compose(["model=vggt_1b", "pe=dppe_tadd"]))
    counts = parameter_counts(model)
    assert 0.935e9 < counts["total"] < 0.945e9, counts
    assert 0.300e9 < counts["backbone"] < 0.310e9, counts
    assert counts["trainable"] == counts["total"] - counts["backbone"]


@pytest.mark.parametrize(
    ("name", "width"),
    [("vits14", 384), ("vits14_reg4", 384), ("vitb14_reg4", 768), ("vitl14", 1024),
     ("vitl14_reg4", 1024), ("vitg14_reg4", 1536)],
)  # fmt: skip
def test_dinov2_variants_build(name, width):
    from mvdepth.model import DinoBackbone

    with warnings.catch_warnings(), torch.device("meta"):
        warnings.simplefilter("ignore")
        backbone = DinoBackbone(name, weights="none")
    assert backbone.embed_dim == width
    assert backbone.num_prefix_tokens == (5 if name.endswith("reg4") else 1)


def test_timm_weights_offline_give_a_clear_error(monkeypatch):
    import huggingface_hub.constants

    from mvdepth.model import DinoBackbone

    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setenv("HF_HUB_CACHE", "/nonexistent-mvdepth-test")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", "/nonexistent-mvdepth-test")
    with pytest.raises(RuntimeError, match="pass a local DINOv2 checkpoint"):
        DinoBackbone("vits14_reg4", weights="timm", embed_dim=32, depth=1, num_heads=2)
