"""The one configuration path: every command composes ``mvdepth/configs/train.yaml`` with Hydra.

``mvdepth-train`` is a Hydra app over it; ``mvdepth-eval``, ``mvdepth-predict``, the study tool and
the index builder take the same overrides through :func:`compose` (Hydra's compose API), so
``pe=prope``, ``model=small``, ``experiment=demo`` and dotted keys such as ``data.val.0.items=8``
mean the same everywhere. A command that works on a trained run starts from the run's stored
config instead and changes only what the overrides name (:func:`compose` with ``base``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, OmegaConf, open_dict

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
"""The Hydra configs, shipped inside the package (an installed wheel has them too)."""

GROUPS = ("model", "pe", "data", "experiment")
"""The config groups a command line chooses from (``group=option``); ``study/`` and
``accelerate/`` beside them are the study tool's presets and launcher files, not groups."""


def _ablation_name(qk: str, vo: str, *options) -> str:
    """``pe=ablation``'s name: ``qk_<stream>__vo_<stream>``, then ``__<option>_<value>`` for each
    option (given in ``pe/ablation.yaml``'s order) that differs from that file's default, so a
    run directory says everything that was trained
    (``qk_tadd+2D__vo_tadd+2D__tadd_attention_blockwise``)."""
    defaults = _ablation_defaults()
    keys = [key for key in defaults if key not in ("name", "qk", "vo")]
    extra = [
        f"{key}_{value}"
        for key, value in zip(keys, options, strict=True)
        if str(defaults[key]) != str(value)
    ]
    return "__".join([f"qk_{qk}", f"vo_{vo}", *extra])


@functools.lru_cache(maxsize=1)
def _ablation_defaults() -> DictConfig:
    """``pe/ablation.yaml`` read once (the resolver runs at every access of ``pe.name``)."""
    return OmegaConf.load(CONFIG_DIR / "pe" / "ablation.yaml")


OmegaConf.register_new_resolver("ablation_name", _ablation_name, replace=True)


def group_options(group: str) -> list[str]:
    """The options of a config group: its YAML files' names, sorted."""
    return sorted(p.stem for p in (CONFIG_DIR / group).glob("*.yaml"))


def compose(overrides: Sequence[str] = (), base: DictConfig | None = None) -> DictConfig:
    """The training config that ``mvdepth-train <overrides>`` would run (Hydra syntax:
    ``group=option``, ``key=value``, ``+key=value``, ``~key``).

    With ``base`` (a run's stored config) the result is ``base`` changed in exactly what the
    overrides name: a group choice replaces the group's node as Hydra composes it (``pe=prope``:
    all of ``pe``), an experiment the nodes and keys its YAML sets, a dotted key that key (which
    must exist in ``base`` unless added with ``+``); everything else stays as the run was
    trained. Raises ``ValueError`` naming the override for unknown groups, options and keys."""
    if isinstance(overrides, str):
        raise TypeError("overrides must be a sequence of 'key=value' strings, not one string")
    overrides = list(overrides)
    parsed = _parse(overrides)
    _check_encoding_name(parsed)
    if base is None:
        return _hydra_compose(overrides)
    choices = [o for o in parsed if o.key_or_group in GROUPS]
    cfg = base.copy()
    if choices:
        requested = _hydra_compose([o.input_line for o in choices])
        for choice in choices:
            for key in _keys_set_by(choice.key_or_group, choice.value()):
                value = OmegaConf.select(requested, key)
                OmegaConf.update(cfg, key, value, merge=False, force_add=True)
    for override in parsed:
        key = override.key_or_group
        if key in GROUPS:
            continue
        if override.is_delete():
            _delete(cfg, key)
        elif not override.is_add() and OmegaConf.select(cfg, key, default=_ABSENT) is _ABSENT:
            raise ValueError(
                f"config override {override.input_line!r}: the run's config has no {key!r} "
                f"(add a new key with +{key}=...)"
            )
        else:
            OmegaConf.update(cfg, key, override.value(), merge=False, force_add=True)
    return cfg


_ABSENT = object()


def _check_encoding_name(parsed) -> None:
    """``pe.name`` only labels an encoding (the run folder, tables): on its own it would run,
    and record, one encoding under another's name. It is a rename inside ``pe=ablation`` only."""
    renames = [o for o in parsed if o.key_or_group == "pe.name" and not o.is_delete()]
    ablation = any(o.key_or_group == "pe" and o.value() == "ablation" for o in parsed)
    if renames and not ablation:
        value, presets = str(renames[0].value()), group_options("pe")
        hint = f"pe={value}" if value in presets else f"pe=<{'|'.join(presets)}>"
        raise ValueError(
            f"config override {renames[0].input_line!r} renames the encoding without changing "
            f"it; choose one with {hint}, or pe=ablation pe.qk=... pe.vo=... (pe.name= then "
            "renames that)"
        )


def _hydra_compose(overrides: list[str]) -> DictConfig:
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from hydra.errors import HydraException

    if GlobalHydra.instance().is_initialized():
        GlobalHydra.instance().clear()  # another composition (a test, an app) left it set
    try:
        with initialize_config_dir(str(CONFIG_DIR), version_base="1.3", job_name="mvdepth"):
            return hydra_compose("train", overrides=overrides)
    except HydraException as error:
        raise ValueError(f"config overrides {overrides}: {error}") from None


def _parse(overrides: list[str]):
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        return OverridesParser.create().parse_overrides(overrides)
    except HydraException as error:
        raise ValueError(f"config overrides {overrides}: {error}") from None


def _keys_set_by(key: str, value) -> list[str]:
    """The config keys an override writes: a group's node, an experiment's keys, or ``key``."""
    if key != "experiment":
        return [key]  # a group's node (``pe``) or a dotted key
    if value is None:
        return []
    experiment = OmegaConf.load(CONFIG_DIR / "experiment" / f"{value}.yaml")  # composed: exists
    keys = []
    for entry in experiment.get("defaults") or []:
        if isinstance(entry, str):
            continue
        for name in entry:
            group = str(name).removeprefix("override ").strip("/")
            if group in GROUPS:
                keys.append(group)
    return keys + [k for k in _leaf_keys(experiment) if k.split(".")[0] not in {"defaults", *keys}]


def _leaf_keys(node, prefix: str = "") -> list[str]:
    """Dotted keys of the mappings' leaves (a list counts as one leaf)."""
    if not isinstance(node, DictConfig):
        return [prefix]
    keys = []
    for name in node:
        keys += _leaf_keys(
            node._get_node(name), f"{prefix}{name}" if not prefix else f"{prefix}.{name}"
        )
    return keys


def _delete(cfg: DictConfig, key: str) -> None:
    parent, _, leaf = key.rpartition(".")
    node = OmegaConf.select(cfg, parent) if parent else cfg
    if node is None or leaf not in node:
        raise ValueError(f"config override ~{key}: no such key")
    with open_dict(node):
        del node[leaf]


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


DATA_ENTRY_DEFAULTS = {
    "train": {"name": None, "root": None, "weight": 1.0, "options": {}},
    "val": {
        "name": None, "root": None, "num_views": None, "items": None, "image_size": None,
        "seed": 0, "label": None, "options": {},
    },
}  # fmt: skip
"""The keys of a ``data.train`` / ``data.val`` entry and their defaults (the one table of them:
list entries have no YAML defaults). ``root``: the dataset folder (none for ``synthetic``);
``weight``: its share of the training mixture; ``items``: at most this many validation samples
(all when null); ``image_size``: ``[H, W]`` (square at ``data.image_width`` when null); ``seed``:
the validation samples' seed, the same for every run; ``label``: the set's name in tables (the
dataset's name when null); ``options``: the dataset class's keyword arguments."""


def data_entries(cfg: DictConfig, split: str) -> list[DictConfig]:
    """``cfg.data.<split>`` (``train`` or ``val``) with every entry completed from
    :data:`DATA_ENTRY_DEFAULTS`; raises naming the entry for an unknown or missing key."""
    defaults = DATA_ENTRY_DEFAULTS[split]
    entries = []
    for i, entry in enumerate(cfg.data.get(split) or []):
        unknown = sorted(set(entry) - set(defaults))
        if unknown:
            raise ValueError(
                f"data.{split}.{i}: unknown keys {unknown}; an entry has {sorted(defaults)}"
            )
        full = OmegaConf.merge(defaults, entry)
        required = ["name", "num_views"] if split == "val" else ["name"]
        lacking = [key for key in required if full[key] is None]
        if lacking:
            raise ValueError(f"data.{split}.{i}: needs {lacking}")
        entries.append(full)
    return entries


def options_of(entry) -> dict:
    """A config entry's ``options`` mapping as a plain dict (``{}`` when absent)."""
    options = entry.get("options")
    return {} if options is None else OmegaConf.to_container(options, resolve=True)
