"""Access to the Hydra configs in ``mvdepth/configs/`` for tools and tests (no Hydra app needed)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""The Hydra configs, shipped inside the package (an installed wheel has them too)."""


def _group_file(group: str, name: str) -> Path:
    path = Path(name)
    if path.suffix in (".yaml", ".yml") and path.is_file():
        return path
    path = CONFIG_DIR / group / f"{name}.yaml"
    if not path.is_file():
        options = sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))
        raise FileNotFoundError(
            f"no {group} config {name!r}; choose from {options} or a .yaml path"
        )
    return path


def load_config(
    model: str = "vggt_1b", pe: str = "rope", overrides: Sequence[str] = ()
) -> DictConfig:
    """``{"model": model/<model>.yaml, "pe": pe/<pe>.yaml}`` of :data:`CONFIG_DIR` plus dotlist
    overrides.

    ``model`` and ``pe`` may also be paths to yaml files; overrides look like
    ``model.aggregator.depth=2`` or ``pe.vo=KR+2D``.
    """
    cfg = OmegaConf.create(
        {
            "model": OmegaConf.load(_group_file("model", model)),
            "pe": OmegaConf.load(_group_file("pe", pe)),
        }
    )
    return apply_overrides(cfg, overrides)


def apply_overrides(cfg: DictConfig, overrides: Sequence[str]) -> DictConfig:
    """Apply ``key=value`` overrides in place (and return ``cfg``); keys may index lists
    (``data.val.0.items=8``), values parse as in an OmegaConf dotlist (numbers, lists, null)."""
    if isinstance(overrides, str):
        raise TypeError("overrides must be a sequence of 'key=value' strings, not one string")
    for override in overrides:
        key, sep, value = override.partition("=")
        if not sep:
            raise ValueError(f"config override {override!r} is not key=value")
        parsed = OmegaConf.from_dotlist([f"value={value}"])["value"]
        OmegaConf.update(cfg, key, parsed, force_add=True)
    return cfg


def options_of(entry) -> dict:
    """A config entry's ``options`` mapping as a plain dict (``{}`` when absent)."""
    options = entry.get("options")
    return {} if options is None else OmegaConf.to_container(options, resolve=True)
