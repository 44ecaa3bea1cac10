"""The one configuration path: every command composes ``mvdepth/configs/train.yaml`` with Hydra.

``mvdepth-train`` is a Hydra app over it; ``mvdepth-eval``, ``mvdepth-predict``, the study tool and
the index builder take the same overrides through :func:`compose` (Hydra's compose API), so
``pe=prope``, ``model=small``, ``experiment=demo`` and dotted keys such as ``data.val.0.items=8``
mean the same everywhere. A command that works on a trained run starts from the run's stored
config instead and changes only what the overrides name (:func:`compose` with ``base``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from pathlib import Path

from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from mvdepth.errors import ConfigError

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
    trained. Raises :class:`~mvdepth.errors.ConfigError` (a ``ValueError``) naming the override
    for unknown groups, options and keys."""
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
            raise ConfigError(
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
        raise ConfigError(
            f"config override {renames[0].input_line!r} renames the encoding without changing "
            f"it; choose one with {hint}, or pe=ablation pe.qk=... pe.vo=... (pe.name= then "
            "renames that)"
        )


def check_overrides(overrides: Sequence[str]) -> None:
    """Refuse, before Hydra runs, the ``mvdepth-train`` overrides that :func:`compose` refuses
    too: overrides that do not parse, and ``pe.name=...`` without ``pe=ablation`` (it would train
    one encoding under another's name). ``mvdepth-train`` is a ``@hydra.main`` app that never
    goes through :func:`compose`, so its ``main`` calls this on
    ``command_line_overrides(sys.argv[1:])``. Raises :class:`~mvdepth.errors.ConfigError`."""
    if isinstance(overrides, str):
        raise TypeError("overrides must be a sequence of 'key=value' strings, not one string")
    _check_encoding_name(_parse(list(overrides)))


_HYDRA_VALUED_FLAGS = frozenset(
    {"--cfg", "-c", "--package", "-p", "--config-path", "-cp", "--config-name", "-cn",
     "--config-dir", "-cd", "--experimental-rerun"}
)  # fmt: skip
"""Hydra's command-line flags that take the next argument as their value."""

_HYDRA_INFO_CHOICES = frozenset(
    {"all", "config", "defaults", "defaults-tree", "plugins", "searchpath"}
)
"""The optional value of Hydra's ``--info``/``-i``."""


def command_line_overrides(argv: Sequence[str]) -> list[str]:
    """The overrides in a Hydra app's arguments (``sys.argv[1:]``): everything but Hydra's own
    flags (``--cfg job``, ``-m``, ``--info [what]``, ``--config-name=x``, ...) and their values."""
    overrides, args = [], list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        i += 1
        if not arg.startswith("-"):
            overrides.append(arg)  # overrides never start with '-' (``~key`` deletes)
        elif arg in _HYDRA_VALUED_FLAGS:
            i += 1
        elif arg in ("--info", "-i") and i < len(args) and args[i] in _HYDRA_INFO_CHOICES:
            i += 1
    return overrides


def _one_line(text: str) -> str:
    """A Hydra message on one line: its search-path trailer and caret markers dropped, an
    indented listing (``Available options in 'pe':`` then one per line) joined with commas."""
    text = text.split("\nConfig search path:")[0]
    parts: list[str] = []
    listing = False
    for line in text.splitlines():
        item = line.strip()
        if not item or set(item) == {"^"}:
            continue
        if line[0].isspace() and parts:
            parts[-1] += f", {item}" if listing else f" {item}"
            listing = True
        else:
            parts.append(item)
            listing = False
    return "; ".join(parts)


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
        raise ConfigError(f"config overrides {overrides}: {_one_line(str(error))}") from None


def _parse(overrides: list[str]):
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import HydraException

    try:
        return OverridesParser.create().parse_overrides(overrides)
    except HydraException as error:
        raise ConfigError(f"config overrides {overrides}: {_one_line(str(error))}") from None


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
        raise ConfigError(f"config override ~{key}: no such key")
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
            raise ConfigError(f"config override {override!r} is not key=value")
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
    listed = cfg.data.get(split) or []
    if not isinstance(listed, ListConfig | list):
        raise ConfigError(
            f"data.{split} must be a list of entries (mappings with {sorted(defaults)}), "
            f"got {_shown(listed)}"
        )
    entries = []
    for i, entry in enumerate(listed):
        if not isinstance(entry, DictConfig | dict):
            raise ConfigError(
                f"data.{split}.{i} must be a mapping with {sorted(defaults)}, got {_shown(entry)}"
            )
        unknown = sorted(set(entry) - set(defaults))
        if unknown:
            raise ConfigError(
                f"data.{split}.{i}: unknown keys {unknown}; an entry has {sorted(defaults)}"
            )
        full = OmegaConf.merge(defaults, entry)
        required = ["name", "num_views"] if split == "val" else ["name"]
        lacking = [key for key in required if full[key] is None]
        if lacking:
            raise ConfigError(f"data.{split}.{i}: needs {lacking}")
        entries.append(full)
    return entries


def options_of(entry) -> dict:
    """A config entry's ``options`` mapping as a plain dict (``{}`` when absent)."""
    options = entry.get("options")
    return {} if options is None else OmegaConf.to_container(options, resolve=True)


# --- checking a training config ----------------------------------------------------------------

PRECISIONS = ("auto", "no", "bf16", "fp16")
"""``train.precision``: ``auto`` is bf16 autocast on a GPU and fp32 on a CPU."""

MIN_ASPECT, MAX_ASPECT = 0.01, 4.0
"""``data.aspects`` bounds: batches round the drawn aspect to 2 decimals (below 0.01 it rounds
to 0) and :func:`mvdepth.data.transforms.target_shape` takes heights up to 4 widths."""


def check_train_config(cfg: DictConfig) -> None:
    """Refuse a composed training config that cannot train, before anything is built.

    Raises :class:`~mvdepth.errors.ConfigError` (a ``ValueError``) with one line naming the
    key, its value and what is allowed: the step counts and intervals of ``train`` are integers
    >= 1, ``train.lr`` and ``train.clip_norm`` positive, ``data.views`` a ``[min, max]`` pair
    with ``2 <= min <= max <= data.max_images``, ``data.image_width`` and every
    ``data.val.<i>.image_size`` multiples of the patch size, and so on (the checks below).
    Every shipped experiment passes (``tests/test_config_checks.py``)."""
    from mvdepth.data import DATASETS
    from mvdepth.geometry import CENTRE_READINGS, PATCH_SIZE
    from mvdepth.train.schedule import SCHEDULES

    _integer(cfg, "seed", 0)  # numpy's generators take no negative seed
    for key in ("steps", "accumulation", "log_every", "val_every", "save_every"):
        _integer(cfg, f"train.{key}", 1)
    # keep=0 would keep every checkpoint (save_checkpoint prunes only when keep > 0), unbounded.
    _integer(
        cfg,
        "train.keep",
        1,
        hint="(how many of the newest checkpoints stay; train.keep_every keeps more)",
    )
    _integer(cfg, "train.keep_every", 1, nullable=True)
    _integer(cfg, "train.warmup_steps", 0)
    _integer(cfg, "train.batches_per_epoch", 1)  # 0: the data stream never yields a batch
    _integer(cfg, "train.max_nonfinite", 1)  # 0 would stop at the first step, finite or not
    _integer(cfg, "train.val_items", 1, nullable=True, hint="(null: every sample)")
    _number(cfg, "train.lr", "positive (a number > 0)", lambda x: x > 0)
    _number(cfg, "train.min_lr", "a number >= 0", lambda x: x >= 0)
    _number(cfg, "train.weight_decay", "a number >= 0", lambda x: x >= 0)
    # Clipping to a negative norm flips the gradients' sign, to 0 zeroes them.
    _number(cfg, "train.clip_norm", "positive (a number > 0; 1.0 is VGGT's)", lambda x: x > 0)
    _number(cfg, "train.decay_fraction", "a number in [0, 1]", lambda x: 0 <= x <= 1)
    _choice(cfg, "train.schedule", SCHEDULES)
    _choice(cfg, "train.precision", PRECISIONS)

    width = _value(cfg, "data.image_width")
    if not _is_int(width) or width <= 0 or width % PATCH_SIZE:
        raise ConfigError(
            f"data.image_width must be a positive multiple of the patch size {PATCH_SIZE}, "
            f"got {_shown(width)}{_nearest_multiples(width, PATCH_SIZE)}"
        )
    views = _value(cfg, "data.views")
    if not (_is_pair(views, _is_int) and 2 <= views[0] <= views[1]):
        hint = f"; data.views=[{views},{views}] for exactly {views}" if _is_int(views) else ""
        raise ConfigError(
            "data.views must be a [min, max] pair of integers with 2 <= min <= max (views per "
            f"sample), got {_shown(views)}{hint}"
        )
    max_images = _integer(cfg, "data.max_images", 1)
    if max_images < views[1]:
        raise ConfigError(
            f"data.max_images must be at least the most views a sample has (data.views' max, "
            f"{views[1]}): one sample must fit a batch, got {max_images}"
        )
    aspects = _value(cfg, "data.aspects")
    if not (_is_pair(aspects, _is_number) and MIN_ASPECT <= aspects[0] <= aspects[1] <= MAX_ASPECT):
        raise ConfigError(
            "data.aspects must be a [low, high] pair of height / width ratios with "
            f"{MIN_ASPECT} <= low <= high <= {MAX_ASPECT:g}, got {_shown(aspects)}"
        )
    _choice(cfg, "data.centres", CENTRE_READINGS)
    _integer(cfg, "data.num_workers", 0)

    entries = {split: data_entries(cfg, split) for split in ("train", "val")}
    for split, listed in entries.items():
        for i, entry in enumerate(listed):
            if entry.name not in DATASETS:
                raise ConfigError(
                    f"data.{split}.{i}.name must be one of {', '.join(DATASETS)}, "
                    f"got {_shown(entry.name)}"
                )
    if not entries["train"]:
        raise ConfigError("data.train must list at least one dataset, got []")
    weights = [_plain(entry.weight) for entry in entries["train"]]
    for i, weight in enumerate(weights):
        if not _is_number(weight) or weight < 0:
            raise ConfigError(f"data.train.{i}.weight must be a number >= 0, got {_shown(weight)}")
    if sum(weights) <= 0:
        raise ConfigError(f"data.train's weights must not all be 0, got {weights}")
    for i, entry in enumerate(entries["val"]):
        where = f"data.val.{i}"
        for key, minimum in (("num_views", 1), ("items", 1), ("seed", 0)):
            value = entry[key]
            if not (value is None and key == "items") and not (_is_int(value) and value >= minimum):
                raise ConfigError(
                    f"{where}.{key} must be an integer >= {minimum}"
                    f"{' or null (every sample)' if key == 'items' else ''}, got {_shown(value)}"
                )
        size = _plain(entry.image_size)
        if size is not None and not (
            _is_pair(size, _is_int) and all(s > 0 and s % PATCH_SIZE == 0 for s in size)
        ):
            raise ConfigError(
                f"{where}.image_size must be null (square at data.image_width) or [H, W], "
                f"positive multiples of the patch size {PATCH_SIZE}, got {_shown(size)}"
            )


def _value(cfg: DictConfig, key: str):
    """``cfg``'s value at the dotted ``key``, resolved (a list as a plain list)."""
    try:
        value = OmegaConf.select(cfg, key, default=_ABSENT)
    except Exception as error:  # an interpolation that does not resolve
        raise ConfigError(f"{key}: {_one_line(str(error))}") from None
    if value is _ABSENT:
        raise ConfigError(f"{key} is missing from the config (mvdepth/configs/train.yaml has it)")
    return _plain(value)


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def _is_pair(value, kind) -> bool:
    return isinstance(value, list) and len(value) == 2 and all(kind(v) for v in value)


def _plain(value):
    """A config node as plain data (lists, dicts); any other value as it is."""
    if isinstance(value, ListConfig | DictConfig):
        return OmegaConf.to_container(value, resolve=True)
    return value


def _shown(value) -> str:
    """A config value as the message shows it (a string quoted, a node as plain data)."""
    return repr(_plain(value))


def _integer(
    cfg: DictConfig, key: str, minimum: int, *, nullable: bool = False, hint: str = ""
) -> int | None:
    """The integer at ``key`` (``>= minimum``; ``None`` allowed when ``nullable``)."""
    value = _value(cfg, key)
    if value is None and nullable:
        return None
    if not _is_int(value) or value < minimum:
        allowed = f">= {minimum} (an integer{' or null' if nullable else ''})"
        raise ConfigError(
            f"{key} must be {allowed}, got {_shown(value)}" + (f" {hint}" if hint else "")
        )
    return value


def _number(cfg: DictConfig, key: str, allowed: str, ok) -> float:
    """The finite number at ``key`` for which ``ok`` holds."""
    value = _value(cfg, key)
    if not _is_number(value) or not ok(value):
        raise ConfigError(f"{key} must be {allowed}, got {_shown(value)}")
    return float(value)


def _choice(cfg: DictConfig, key: str, options: Sequence[str]) -> str:
    """The value at ``key``, one of ``options``."""
    value = _value(cfg, key)
    if value not in options:
        raise ConfigError(f"{key} must be one of {', '.join(options)}, got {_shown(value)}")
    return value


def _nearest_multiples(value, step: int) -> str:
    """``" (nearest: 98 or 112)"`` for a number that is not a positive multiple of ``step``."""
    if not _is_number(value):
        return ""
    below = int(value // step) * step
    nearest = [n for n in (below, below + step) if n > 0 and n != value] or [step]
    return f" (nearest: {' or '.join(map(str, nearest))})"
