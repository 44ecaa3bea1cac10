from pathlib import Path

import pytest
from omegaconf import OmegaConf

from mvdepth.pe import ENCODINGS, resolve_encoding

PE_CONFIGS = Path(__file__).parents[1] / "configs" / "pe"


@pytest.mark.parametrize("name", ENCODINGS)
def test_every_preset_has_a_config_that_matches_it(name):
    config = OmegaConf.to_container(OmegaConf.load(PE_CONFIGS / f"{name}.yaml"))
    spec, preset = resolve_encoding(config), resolve_encoding(name)
    assert (spec.qk, spec.vo, spec.name) == (preset.qk, preset.vo, name)


def test_ablation_config_takes_command_line_overrides():
    config = OmegaConf.merge(
        OmegaConf.load(PE_CONFIGS / "ablation.yaml"),
        OmegaConf.from_dotlist(["qk=P+2D", "vo=KR+2D"]),
    )
    spec = resolve_encoding(OmegaConf.to_container(config))
    assert str(spec.qk) == "KRt+2D" and str(spec.vo) == "KR+2D"
