"""VGGT weight import: the official names and shapes, and parity with VGGT's own outputs."""

import ast
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch
from conftest import random_cameras
from safetensors.torch import save_file

from mvdepth.config import compose
from mvdepth.model import DinoBackbone, build_model
from mvdepth.model.convert import convert_vggt_state_dict
from mvdepth.pe import PEContext

DATA = Path(__file__).parent / "data"
GOLDEN = torch.load(DATA / "vggt_tiny_golden.pt", weights_only=True)
ROOT = Path(__file__).parents[1]


def quiet_build(model, pe, *overrides, meta=False):
    with warnings.catch_warnings(), torch.device("meta" if meta else "cpu"):
        warnings.simplefilter("ignore")
        return build_model(compose([f"model={model}", f"pe={pe}", *overrides]))


def official_names_and_shapes() -> dict[str, tuple[int, ...]]:
    rows = (line.split("\t") for line in (DATA / "vggt_1b_state_dict.tsv").read_text().splitlines())
    return {name: ast.literal_eval(shape) for name, shape in rows}


def test_official_vggt_1b_names_and_shapes_map_strictly():
    """Every kept tensor of the released checkpoint lands on vggt_1b with the right shape."""
    state = {n: torch.empty(s, device="meta") for n, s in official_names_and_shapes().items()}
    state["camera_head.trunk.0.attn.qkv.weight"] = torch.empty(6144, 2048, device="meta")
    state["point_head.norm.weight"] = torch.empty(2048, device="meta")
    state["track_head.feature_extractor.norm.weight"] = torch.empty(2048, device="meta")
    model = quiet_build("vggt_1b", "rope", meta=True)
    mapped, report = convert_vggt_state_dict({"model": state}, model)
    assert set(mapped) == set(model.state_dict())
    assert report.dropped == {"camera_head": 1, "point_head": 1, "track_head": 1}
    assert report.mapped["aggregator.frame_blocks"] == report.mapped["aggregator.global_blocks"]
    # A missing or mis-shaped kept tensor is an error, not a silent partial load.
    del state["depth_head.scratch.refinenet1.out_conv.weight"]
    with pytest.raises(ValueError, match="missing"):
        convert_vggt_state_dict(state, model)
    state["depth_head.scratch.refinenet1.out_conv.weight"] = torch.empty(1, 1, device="meta")
    with pytest.raises(ValueError, match="wrong shape"):
        convert_vggt_state_dict(state, model)
    state["depth_head.scratch.refinenet1.out_conv.weight"] = torch.empty(256, 256, 1, 1)
    state["mystery.weight"] = torch.empty(1)
    with pytest.raises(ValueError, match="unknown VGGT keys"):
        convert_vggt_state_dict(state, model)


def tiny_from_golden(pe="rope"):
    model = quiet_build("tiny", pe)
    mapped, _ = convert_vggt_state_dict(dict(GOLDEN["state_dict"]), model)
    model.load_state_dict(mapped, strict=True)
    return model.eval()


@pytest.mark.parametrize("case", range(len(GOLDEN["cases"])))
def test_converted_model_matches_vggt_outputs(case):
    model = tiny_from_golden()
    images = GOLDEN["cases"][case]["images"]
    with torch.no_grad():
        out = model(images)
    expected_depth = GOLDEN["cases"][case]["depth"].squeeze(-1)
    expected_conf = GOLDEN["cases"][case]["depth_conf"]
    for ours, theirs in ((out["depth"], expected_depth), (out["depth_conf"], expected_conf)):
        error = (ours - theirs).abs().max() / theirs.abs().max()
        assert error < 1e-4, float(error)


def test_converted_plucker_model_starts_as_vggt():
    """The ray embedding VGGT lacks is filled with zeros: the model predicts what VGGT does."""
    model = quiet_build("tiny", "plucker")
    mapped, report = convert_vggt_state_dict(dict(GOLDEN["state_dict"]), model)
    assert report.added == {"ray_embedding": 2} and "added 2 zero tensors" in str(report)
    model.load_state_dict(mapped, strict=True)
    case = GOLDEN["cases"][0]
    frames, size = case["images"].shape[1], case["images"].shape[-2:]
    extrinsics, intrinsics = random_cameras(1, frames, tuple(size), dtype=torch.float32)
    with torch.no_grad():
        depth = model.eval()(case["images"], extrinsics, intrinsics)["depth"]
    error = (depth - case["depth"].squeeze(-1)).abs().max() / case["depth"].abs().max()
    assert error < 1e-4, float(error)


def test_converted_model_matches_vggt_intermediates():
    model = tiny_from_golden()
    images = GOLDEN["cases"][0]["images"]
    debug = GOLDEN["debug"]
    with torch.no_grad():
        patches = model.aggregator.patch_embed(images.flatten(0, 1))
        torch.testing.assert_close(patches, debug["patch_tokens"], rtol=1e-5, atol=1e-5)
        grid = (images.shape[-2] // 14, images.shape[-1] // 14)
        ctx = PEContext("rope", head_dim=16, grid_size=grid, num_special_tokens=5)
        layers = model.aggregator(images, {"frame": ctx, "global": ctx})
    for index, expected in enumerate(debug["tokens_list"]):
        torch.testing.assert_close(layers[index], expected, rtol=1e-5, atol=1e-5)


def test_meta_dinov2_checkpoint_loads_into_the_backbone(tmp_path):
    """The golden's patch_embed is a Meta-format DINOv2 state dict (register_tokens, mask_token)."""
    prefix = "aggregator.patch_embed."
    meta_format = {
        k[len(prefix) :]: v for k, v in GOLDEN["state_dict"].items() if k.startswith(prefix)
    }
    assert "register_tokens" in meta_format and "mask_token" in meta_format
    path = tmp_path / "dinov2_tiny_reg4_pretrain.pth"
    torch.save(meta_format, path)
    backbone = DinoBackbone("vits14_reg4", weights=path, embed_dim=32, depth=2, num_heads=2)
    images = GOLDEN["cases"][0]["images"].flatten(0, 1)
    torch.testing.assert_close(
        backbone(images), GOLDEN["debug"]["patch_tokens"], rtol=1e-5, atol=1e-5
    )
    # The same weights in timm naming, as safetensors, load too.
    from safetensors.torch import save_file

    save_file(backbone.vit.state_dict(), tmp_path / "tiny.safetensors")
    again = DinoBackbone(
        "vits14_reg4", weights=tmp_path / "tiny.safetensors", embed_dim=32, depth=2, num_heads=2
    )
    torch.testing.assert_close(again(images), backbone(images))
    with pytest.raises(FileNotFoundError, match="weights file not found"):
        DinoBackbone(
            "vits14_reg4", weights=tmp_path / "missing.pth", embed_dim=32, depth=2, num_heads=2
        )
    with pytest.raises(ValueError, match="does not match backbone"):
        DinoBackbone("vits14_reg4", weights=path, embed_dim=64, depth=2, num_heads=2)
    with pytest.warns(UserWarning, match="randomly initialised"):
        DinoBackbone("vits14_reg4", weights="none", embed_dim=32, depth=1, num_heads=2)


def test_convert_tool_takes_config_overrides(tmp_path, capsys):
    """The converter builds its target model from overrides as every command does: model=tiny
    as an override gives the file --model tiny gives; a bad override is one line naming it."""
    import importlib.util

    from safetensors.torch import load_file

    spec = importlib.util.spec_from_file_location(
        "convert_tool", ROOT / "tools" / "convert_vggt_checkpoint.py"
    )
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    vggt = tmp_path / "model.pt"
    torch.save(dict(GOLDEN["state_dict"]), vggt)
    tool.main([str(vggt), str(tmp_path / "a.safetensors"), "--model", "tiny"])
    tool.main([str(vggt), str(tmp_path / "b.safetensors"), "model=tiny", "pe=prope"])
    a, b = (load_file(tmp_path / name) for name in ("a.safetensors", "b.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    capsys.readouterr()
    bad_override = [str(vggt), str(tmp_path / "c.safetensors"), "model=tiny", "model.nosuch=1"]
    for argv, expected in ((bad_override, "nosuch"), ([str(vggt), str(vggt)], "is the input")):
        with pytest.raises(SystemExit) as stop:
            tool.main(argv)
        last = capsys.readouterr().err.strip().splitlines()[-1]  # argparse: usage, then error
        assert stop.value.code == 2 and expected in last, last
    assert not (tmp_path / "c.safetensors").exists()


def test_convert_tool_round_trip(tmp_path):
    vggt = tmp_path / "model.pt"
    torch.save(dict(GOLDEN["state_dict"]), vggt)
    out = tmp_path / "tiny.safetensors"
    result = subprocess.run(
        [
            sys.executable,
            str(ROOT / "tools" / "convert_vggt_checkpoint.py"),
            str(vggt),
            str(out),
            "--model",
            "tiny",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert "mapped" in result.stdout and out.is_file()
    model = quiet_build("tiny", "rope", f"model.weights={out}")
    images = GOLDEN["cases"][1]["images"]
    with torch.no_grad():
        depth = model.eval()(images)["depth"]
    torch.testing.assert_close(depth, GOLDEN["cases"][1]["depth"].squeeze(-1), rtol=1e-4, atol=1e-5)
    # The same file initialises a plucker model (its ray embedding stays at zero)...
    plucker = quiet_build("tiny", "plucker", f"model.weights={out}")
    assert plucker.ray_embedding.proj.proj.weight.abs().max() == 0
    # ...but a file that has a ray embedding must have all of it.
    partial = tmp_path / "partial.safetensors"
    state = plucker.state_dict()
    del state["ray_embedding.proj.proj.bias"]
    save_file(state, partial)
    with pytest.raises(ValueError, match="1 missing keys"):
        quiet_build("tiny", "plucker", f"model.weights={partial}")


def test_count_params_tool_prints_vggt_1b_sizes():
    result = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "count_params.py"), "--model", "vggt_1b"],
        capture_output=True,
        text=True,
        check=True,
    )
    counts = dict(line.split(":", 1) for line in result.stdout.strip().splitlines())
    counts = {name.strip(): value for name, value in counts.items()}
    assert "(0.942 B)" in counts["total"] and "(0.304 B)" in counts["backbone"]
