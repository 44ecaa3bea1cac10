import pytest
from omegaconf import OmegaConf

from mvdepth.config import CONFIG_DIR
from mvdepth.pe import ENCODINGS, resolve_encoding

PE_CONFIGS = CONFIG_DIR / "pe"


@pytest.mark.parametrize("name", ENCODINGS)
def test_every_preset_has_a_config_that_matches_it(name):
    config = OmegaConf.to_container(OmegaConf.load(PE_CONFIGS / f"{name}.yaml"))
    assert resolve_encoding(config) == resolve_encoding(name)
    assert resolve_encoding(config).name == name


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
    assert resolve_encoding(default) == resolve_encoding(
        {"name": "qk_P+2D__vo_P+2D", "qk": "P+2D", "vo": "P+2D"}
    )
