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


def load_tool(name: str):
    """A script of tools/ as a module (they are not a package)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    return tool


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    """The tiny golden VGGT converted by the tool, in a folder of its own (no config.yaml)."""
    folder = tmp_path_factory.mktemp("converted")
    vggt = folder / "model.pt"
    torch.save(dict(GOLDEN["state_dict"]), vggt)
    out = folder / "vggt_tiny_depth.safetensors"
    load_tool("convert_vggt_checkpoint").main([str(vggt), str(out), "--model", "tiny"])
    return out


@pytest.fixture(scope="module")
def colmap_project(tmp_path_factory):
    """A 3-view synthetic scene as a user's COLMAP project (tools/export_sample.py --colmap)."""
    from mvdepth.data.synthetic import SyntheticDataset
    from mvdepth.geometry import denormalize_extrinsics

    item = SyntheticDataset(3, (42, 56), seed=4, trajectory="orbit", length=1)[0]
    world = denormalize_extrinsics(
        item["extrinsics"].double(), item["reference_extrinsics"], item["scale"]
    )
    root = tmp_path_factory.mktemp("project")
    return load_tool("export_sample").write_colmap_project(item, world, root, points=500)


def test_converted_file_carries_its_config_and_loads_alone(converted):
    """The converter embeds the composed config (pe=rope, width 518, no weights files) in the
    file's metadata; load_model reads it when no config.yaml is beside the file: the model is
    the one built from that config with those weights, and overrides apply on top."""
    import json

    from safetensors import safe_open

    from mvdepth.runs import CONFIG_METADATA_KEY, embedded_config, load_model

    assert not (converted.parent / "config.yaml").exists()
    with safe_open(str(converted), "pt") as f:
        stored = json.loads(f.metadata()[CONFIG_METADATA_KEY])
    assert stored["pe"]["name"] == "rope" and stored["data"]["image_width"] == 518
    assert stored["data"]["aspects"] == [0.33, 1.0] and stored["data"]["views"] == [2, 24]
    assert stored["model"]["backbone"]["weights"] == "none" and stored["model"]["weights"] is None
    assert stored["model"]["aggregator"]["embed_dim"] == 32  # model=tiny
    assert embedded_config(converted).model.backbone.name == "vits14_reg4"

    model, cfg, step = load_model(converted)
    assert step is None and cfg.pe.name == "rope" and not model.training
    reference = quiet_build("tiny", "rope", f"model.weights={converted}").eval()
    images = GOLDEN["cases"][1]["images"]
    with torch.no_grad():
        ours, theirs = model(images), reference(images)
    assert torch.equal(ours["depth"], theirs["depth"])
    assert torch.equal(ours["depth_conf"], theirs["depth_conf"])
    torch.testing.assert_close(
        ours["depth"], GOLDEN["cases"][1]["depth"].squeeze(-1), rtol=1e-4, atol=1e-5
    )
    # Overrides change the embedded config; the weights are still the file's.
    model, cfg, _ = load_model(converted, ["pe=dppe_dual", "data.image_width=112"])
    assert cfg.pe.name == "dppe_dual" and cfg.data.image_width == 112
    weights = reference.state_dict()
    assert all(torch.equal(v, weights[k]) for k, v in model.state_dict().items())


def test_predict_runs_on_a_converted_file(converted, colmap_project, tmp_path):
    """mvdepth-predict OUT --images --cameras --out: no run directory needed."""
    import json

    import numpy as np

    from mvdepth.export import cli as predict_cli

    out = tmp_path / "pred"
    predict_cli.main([
        str(converted), "--images", str(colmap_project["sparse"].parents[1] / "images"),
        "--cameras", str(colmap_project["sparse"]), "--out", str(out), "--width", "56",
        "data.views=[2,3]",
    ])  # fmt: skip
    depth = np.load(out / "depth" / "view_000.png.npy")
    assert depth.shape == (42, 56) and depth.dtype == np.float32 and (depth > 0).all()
    record = json.loads((out / "prediction.json").read_text())
    assert record["weights"] == str(converted.resolve()) and record["step"] is None
    assert record["views"] == ["view_000.png", "view_001.png", "view_002.png"]
    assert record["max_views"] == 3  # the override on top of the embedded config


def test_eval_runs_on_a_converted_file(converted, tmp_path):
    """mvdepth-eval OUT: the embedded config's validation set, overrides on top."""
    from mvdepth.eval.evaluate import evaluate_checkpoints

    rows = evaluate_checkpoints(
        [converted], tmp_path / "eval", units=("normalised",),
        overrides=("data.val.0.items=1", "data.val.0.image_size=[28,56]"),
    )  # fmt: skip
    assert len(rows) == 1 and rows[0]["samples"] == 1 and rows[0]["pe"] == "rope"
    assert rows[0]["step"] is None and rows[0]["checkpoint"] == str(converted)


def test_weights_without_a_config_are_one_line_naming_the_fix(
    converted, colmap_project, tmp_path, capsys
):
    from safetensors.torch import load_file

    from mvdepth.errors import UserError
    from mvdepth.export import cli as predict_cli
    from mvdepth.runs import MissingConfigError, load_model

    bare = tmp_path / "bare.safetensors"
    save_file(load_file(converted), bare)  # the same weights, no metadata
    with pytest.raises(MissingConfigError) as caught:
        load_model(bare)
    message = str(caught.value)
    assert isinstance(caught.value, UserError) and "\n" not in message
    assert message.startswith(f"{bare}: no config") and "convert_vggt_checkpoint.py" in message
    assert "run directory" in message
    with pytest.raises(SystemExit) as stop:
        predict_cli.main([
            str(bare), "--images", str(colmap_project["sparse"].parents[1] / "images"),
            "--cameras", str(colmap_project["sparse"]), "--out", str(tmp_path / "pred"),
        ])  # fmt: skip
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1
    assert err[0].startswith(f"mvdepth-predict: {bare}: no config"), err


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("model: {pe: rope", "is not JSON"),
        ('["model", "pe"]', "not a mapping"),
        ('{"model": {}, "pe": {}}', "has no data section"),
        ('{"model": {}, "pe": {}, "data": {"root": "${oc.env:HOME}"}}', "interpolation"),
        ('{"model": {}, "pe": {}, "data": {}}', "does not build a model"),
    ],
)
def test_garbage_embedded_config_is_one_line_naming_the_file(converted, tmp_path, text, why):
    """The metadata is parsed as JSON data, never run; what is not a config is refused."""
    from safetensors.torch import load_file

    from mvdepth.runs import CONFIG_METADATA_KEY, EmbeddedConfigError, load_model

    path = tmp_path / "garbage.safetensors"
    save_file(load_file(converted), path, metadata={CONFIG_METADATA_KEY: text})
    with pytest.raises(EmbeddedConfigError) as caught:
        load_model(path)
    message = str(caught.value)
    assert message.startswith(f"{path}: its embedded config") and why in message, message
    assert "\n" not in message


def test_a_runs_model_file_carries_its_config(finished_run, tmp_path):
    """The trainer's model.safetensors embeds the run's config too: moved out of its run, it
    loads as the same model."""
    from omegaconf import OmegaConf

    from mvdepth.runs import RunDir, embedded_config, load_model

    run = RunDir(finished_run)
    assert OmegaConf.to_container(embedded_config(run.model)) == OmegaConf.to_container(
        OmegaConf.load(run.config)
    )
    moved = tmp_path / "moved.safetensors"
    moved.write_bytes(run.model.read_bytes())
    (in_run, cfg, _), (alone, moved_cfg, step) = load_model(run.model), load_model(moved)
    assert step is None and moved_cfg == cfg
    weights = in_run.state_dict()
    assert all(torch.equal(v, weights[k]) for k, v in alone.state_dict().items())


def test_a_files_own_config_wins_over_a_config_yaml_beside_it(converted, finished_run, tmp_path):
    """A converted file dropped into another run's folder is still the model it records; a
    weights file without an embedded config (written before configs were embedded) takes the
    config.yaml beside it."""
    import shutil

    from safetensors.torch import load_file, save_file

    from mvdepth.runs import RunDir, embedded_config, load_model

    run = RunDir(finished_run)
    other = tmp_path / "other-run"
    other.mkdir()
    shutil.copy(run.config, other / "config.yaml")
    dropped = other / converted.name
    shutil.copy(converted, dropped)
    _, cfg, _ = load_model(dropped)
    assert cfg.pe.name == "rope" and cfg.data.image_width == 518
    assert cfg.model == embedded_config(converted).model

    old = tmp_path / "old-run"
    old.mkdir()
    shutil.copy(run.config, old / "config.yaml")
    save_file(load_file(run.model), str(old / "model.safetensors"))  # no metadata
    assert embedded_config(old / "model.safetensors") is None
    _, old_cfg, _ = load_model(old / "model.safetensors")
    assert old_cfg.pe.name == embedded_config(run.model).pe.name
    assert old_cfg.model == embedded_config(run.model).model
