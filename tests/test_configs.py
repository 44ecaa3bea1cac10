from omegaconf import OmegaConf

from mvdepth.config import CONFIG_DIR
from mvdepth.pe import ENCODINGS, resolve_encoding

PE_CONFIGS = CONFIG_DIR / "pe"


def test_the_presets_are_the_pe_configs():
    """Defined once: every file of configs/pe but the free ablation point is a preset, with the
    streams the papers give (PRoPE's P on both, the authors' tAdd on v/o, VGGT's RoPE on q/k)."""
    assert set(ENCODINGS) == {p.stem for p in PE_CONFIGS.glob("*.yaml")} - {"ablation"}
    streams = {name: (str(resolve_encoding(name).qk), str(resolve_encoding(name).vo))
               for name in ("rope", "gta", "prope", "dppe_tadd", "dppe_dual")}  # fmt: skip
    assert streams == {
        "rope": ("2D", "none"), "gta": ("Rt+2D", "Rt+2D"), "prope": ("KRt+2D", "KRt+2D"),
        "dppe_tadd": ("KRt+2D", "tadd(KR,Kt)+2D"), "dppe_dual": ("dual(KRt)+2D", "dual(KRt)+2D"),
    }  # fmt: skip
    assert resolve_encoding("ucpe_tadd").cameras == "ray"
    assert resolve_encoding("plucker").ray_map == "plucker"


def test_ablation_config_takes_command_line_overrides():
    config = OmegaConf.merge(
        OmegaConf.load(PE_CONFIGS / "ablation.yaml"),
        OmegaConf.from_dotlist(["qk=P+2D", "vo=KR+2D"]),
    )
    spec = resolve_encoding(OmegaConf.to_container(config))
    assert str(spec.qk) == "KRt+2D" and str(spec.vo) == "KR+2D"


def test_ablation_config_takes_the_ray_options():
    config = OmegaConf.merge(
        OmegaConf.load(PE_CONFIGS / "ablation.yaml"),
        OmegaConf.from_dotlist(
            ["qk=Rt+2D", "vo=Rt+2D", "cameras=ray", "rope_positions=angles", "angle_scale=2"]
        ),
    )
    spec = resolve_encoding(OmegaConf.to_container(config))
    assert (spec.cameras, spec.rope_positions, spec.angle_scale) == ("ray", "angles", 2.0)
    default = OmegaConf.to_container(OmegaConf.load(PE_CONFIGS / "ablation.yaml"), resolve=True)
    # Named from its streams, so a run directory says what was trained.
    assert default["name"] == "qk_P+2D__vo_P+2D"
    # Any option off its default is in the name too: runs of different encodings never share
    # a folder.
    from mvdepth.config import compose

    blockwise = compose(
        ["pe=ablation", "pe.qk=tadd+2D", "pe.vo=tadd+2D", "pe.tadd_attention=blockwise"]
    )
    assert blockwise.pe.name == "qk_tadd+2D__vo_tadd+2D__tadd_attention_blockwise"
    ray = compose(
        ["pe=ablation", "pe.qk=Rt+2D", "pe.vo=Rt+2D", "pe.cameras=ray", "pe.angle_scale=2"]
    )
    assert ray.pe.name == "qk_Rt+2D__vo_Rt+2D__cameras_ray__angle_scale_2"
    assert resolve_encoding(default) == resolve_encoding(
        {"name": "qk_P+2D__vo_P+2D", "qk": "P+2D", "vo": "P+2D"}
    )


def test_compose_is_mvdepth_trains_config_and_changes_a_run_only_where_asked():
    import pytest

    from mvdepth.config import compose

    run = compose(["experiment=study_small", "pe=prope", "train.steps=7"])
    assert (run.name, run.pe.name, run.train.steps, run.data.image_width) == (
        "study_small", "prope", 7, 112
    )  # fmt: skip
    # On a stored run config: a group choice replaces that node; dotted keys change that key.
    changed = compose(["pe=rope", "data.val.0.items=3"], base=run)
    assert changed.pe == compose(["pe=rope"]).pe and changed.data.val[0]["items"] == 3
    assert (changed.train.steps, changed.name, changed.data.image_width) == (7, "study_small", 112)
    # An experiment sets the nodes and keys its YAML names, nothing else.
    demo = compose(["experiment=demo"], base=run)
    assert (demo.name, demo.pe.name, demo.train.steps, demo.model.aggregator.num_heads) == (
        "demo", "dppe_dual", 3000, 4
    )  # fmt: skip
    assert demo.seed == run.seed and demo.loss == run.loss
    assert "weight" not in compose(["~data.train.0.weight"], base=run).data.train[0]
    for bad, message in (
        ("data.val.3.items=1", "has no 'data.val.3.items'"),
        ("pe=bogus", "pe/bogus"),
        ("~train.nothing", "no such key"),
        ("steps", "steps"),
    ):
        with pytest.raises(ValueError, match=message):
            compose([bad], base=run)
    with pytest.raises(ValueError, match="train.stepz"):
        compose(["train.stepz=1"])
    # pe.name only labels an encoding: alone it would run prope under another name.
    for base in (None, run):
        with pytest.raises(ValueError, match="'pe.name=rope' renames .* with pe=rope"):
            compose(["pe.name=rope"], base=base)
        with pytest.raises(ValueError, match="'pe.name=bogus' renames .* with pe=<ablation"):
            compose(["pe.name=bogus"], base=base)
    renamed = compose(["pe=ablation", "pe.qk=2D", "pe.vo=P", "pe.name=mine"])
    assert (renamed.pe.name, renamed.pe.qk, renamed.pe.vo) == ("mine", "2D", "P")


def test_train_help_names_itself_and_lists_the_choosable_groups():
    import subprocess
    import sys

    text = subprocess.run(
        [sys.executable, "-m", "mvdepth.train.cli", "--help"],
        capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    assert text.startswith("usage: mvdepth-train")
    groups = text.split("Config groups")[1].split("PE presets")[0]
    assert "experiment: demo, paper_depth" in groups and "pe: ablation, dppe_dual" in groups
    assert "  study:" not in groups and "accelerate" not in groups
    assert "prope      qk=KRt+2D        vo=KRt+2D" in text


def test_every_switch_in_the_paper_fidelity_page_composes():
    """docs/paper-fidelity.md's "how to switch" overrides are keys of experiment=paper_depth."""
    import re
    from pathlib import Path

    from mvdepth.config import compose

    page = (Path(__file__).parents[1] / "docs" / "paper-fidelity.md").read_text()
    switches = [
        row.split("|")[-2] for row in page.splitlines() if row.startswith("| ") and "---" not in row
    ][1:]
    overrides = [
        o
        for cell in switches
        for o in re.findall(r"`(\+?(?:data|model|train|loss)\.[^`\s]+=[^`\s]+)`", cell)
    ]
    assert len(overrides) >= 10
    for override in overrides:
        if "<" in override:  # a placeholder value (a weights path)
            override = override.split("=")[0] + "=none"
        compose(["experiment=paper_depth", override])
    # Keys named without a value exist in the composed config.
    from omegaconf import OmegaConf

    paper = compose(["experiment=paper_depth"])
    keys = [k for cell in switches for k in re.findall(r"`((?:data|train|loss)\.[\w.<>]+)`", cell)]
    assert len(keys) >= 8
    for key in keys:
        assert OmegaConf.select(paper, key.replace("<i>", "0"), default="absent") != "absent", key
