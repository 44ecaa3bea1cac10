"""What a training config and command line must refuse before anything is built: one line
naming the key, the value and what is allowed (:func:`mvdepth.config.check_train_config`,
:func:`mvdepth.config.check_overrides`), and a backbone file that is no state dict."""

import functools
import re
from pathlib import Path

import pytest
import torch
from omegaconf import DictConfig

from mvdepth.config import (
    apply_overrides,
    check_overrides,
    check_train_config,
    command_line_overrides,
    compose,
    data_entries,
    group_options,
)
from mvdepth.errors import ConfigError, UserError


@functools.cache
def composed(*overrides: str) -> DictConfig:
    """``compose(overrides)``, composed once per test session (Hydra takes ~1 s here)."""
    return compose(list(overrides))


def changed(*overrides: str, base: tuple[str, ...] = ()) -> DictConfig:
    """A copy of ``composed(*base)`` with the dotted ``key=value`` overrides applied."""
    return apply_overrides(composed(*base).copy(), list(overrides))


def refusal(*overrides: str) -> str:
    """The message :func:`check_train_config` refuses the default config changed by
    ``overrides`` with (it must be one line)."""
    with pytest.raises(ConfigError) as caught:
        check_train_config(changed(*overrides))
    message = str(caught.value)
    assert "\n" not in message
    return message


@pytest.mark.parametrize("name", group_options("experiment"))
def test_every_shipped_experiment_passes_the_checks(name):
    check_train_config(composed(f"experiment={name}"))
    check_train_config(composed())  # train.yaml's defaults


def test_every_study_run_passes_the_checks(tmp_path):
    """The study presets launch mvdepth-train with their overrides: every run's command line
    passes check_overrides (``pe=ablation pe.name=...`` renames are allowed) and its config
    passes check_train_config (its experiment with the run's dotted keys; seeds and encodings
    aside, which no check reads)."""
    from mvdepth.eval.study import Study

    configs = set()
    for name in group_options("study"):
        for run in Study.load(name).runs(tmp_path):
            check_overrides(run.overrides)
            (experiment,) = (o for o in run.overrides if o.startswith("experiment="))
            dotted = (
                o for o in run.overrides if o.split("=")[0].split(".")[0] in ("train", "data")
            )
            configs.add((experiment, *dotted))
    assert len(configs) >= 5
    for experiment, *dotted in configs:
        check_train_config(changed(*dotted, base=(experiment,)))


@pytest.mark.parametrize(
    "override, expected",
    [
        # The trainer's own checks, kept (the old messages still match).
        ("train.steps=0", r"train.steps must be >= 1 \(an integer\), got 0"),
        ("train.accumulation=0", "train.accumulation must be >= 1"),
        ("train.log_every=0", "train.log_every must be >= 1"),
        ("train.val_every=-2", "train.val_every must be >= 1"),
        ("train.save_every=0", "train.save_every must be >= 1"),
        ("train.lr=0", "train.lr must be positive"),
        ("train.precision=fp32", "train.precision must be one of auto, no, bf16, fp16, got 'fp32'"),
        # A non-integer where an integer is needed names the key, not a Python error.
        ("train.steps=abc", r"train.steps must be >= 1 \(an integer\), got 'abc'$"),
        ("train.steps=2.5", r"train.steps must be >= 1 \(an integer\), got 2.5$"),
        # -1 would flip the gradients' sign, 0 zero them.
        ("train.clip_norm=-1", "train.clip_norm must be positive .*got -1$"),
        ("train.clip_norm=0", "train.clip_norm must be positive .*got 0$"),
        ("train.clip_norm=null", "train.clip_norm must be positive .*got None$"),
        ("train.batches_per_epoch=0", "train.batches_per_epoch must be >= 1 .*got 0"),
        ("train.keep=0", "train.keep must be >= 1 .*got 0"),
        ("train.max_nonfinite=0", "train.max_nonfinite must be >= 1 .*got 0"),
        ("train.warmup_steps=-1", "train.warmup_steps must be >= 0 .*got -1"),
        ("train.schedule=linear", "train.schedule must be one of warmup_stable, cosine"),
        ("train.decay_fraction=1.5", r"train.decay_fraction must be a number in \[0, 1\]"),
        ("seed=-1", "seed must be >= 0 .*got -1"),
        ("seed=one", "seed must be >= 0 .*got 'one'"),
        ("data.views=4", r"data.views must be a \[min, max\] pair .*got 4; data.views=\[4,4\]"),
        ("data.views=[1,4]", r"data.views .*2 <= min <= max .*got \[1, 4\]"),
        ("data.views=[5,4]", r"data.views .*got \[5, 4\]"),
        ("data.image_width=100", "data.image_width must be a positive multiple of the patch "
         r"size 14, got 100 \(nearest: 98 or 112\)"),
        ("data.image_width=0", r"data.image_width .*got 0 \(nearest: 14\)"),
        ("data.max_images=20", r"data.max_images must be at least .*\(data.views' max, 24\)"),
        ("data.aspects=0.5", r"data.aspects must be a \[low, high\] pair .*got 0.5"),
        ("data.aspects=[1.0,0.5]", r"data.aspects .*got \[1.0, 0.5\]"),
        ("data.aspects=[0,1]", r"data.aspects .*0.01 <= low"),
        ("data.centres=some", "data.centres must be one of others, all, got 'some'"),
        ("data.train.0.name=co3dd", "data.train.0.name must be one of co3d, .*got 'co3dd'"),
        ("data.train.0.weight=0", "data.train's weights must not all be 0"),
        ("data.val.0.items=0", "data.val.0.items must be an integer >= 1 or null"),
        ("data.val.0.image_size=[390,518]", r"data.val.0.image_size .*got \[390, 518\]"),
        ("data.train=[]", "data.train must list at least one dataset"),
    ],
)  # fmt: skip
def test_a_bad_value_is_refused_in_one_line_naming_the_key(override, expected):
    message = refusal(override)
    assert re.search(expected, message), message


def test_width_and_views_refused_before_the_model_sees_them():
    """Before check_train_config, data.image_width=100 got as far as the model ("got 70 x 100")
    and data.views=4 to a TypeError; now both name their key, and the nearest valid widths."""
    assert refusal("data.image_width=100").startswith("data.image_width ")
    assert refusal("data.image_width=5").endswith("(nearest: 14)")
    assert refusal("data.views=4").startswith("data.views ")
    # The valid neighbours pass.
    for width in (98, 112):
        check_train_config(changed(f"data.image_width={width}"))
    check_train_config(changed("data.views=[4,4]", "data.max_images=4"))
    check_train_config(changed("train.clip_norm=0.5", "train.keep_every=null", "seed=3"))


def test_compose_errors_are_one_line_config_errors():
    """compose's refusals are ConfigErrors (still ValueErrors), each on one line; Hydra's
    option listing is joined with commas and its search-path trailer dropped."""
    for bad, expected in (
        ("pe=bogus", "Available options in 'pe': ablation, dppe_dual, "),
        ("a b=c=d", "config overrides ['a b=c=d']: "),
        ("train.stepz=1", "train.stepz"),
    ):
        with pytest.raises(ConfigError) as caught:
            compose([bad])
        message = str(caught.value)
        assert isinstance(caught.value, ValueError) and isinstance(caught.value, UserError)
        assert "\n" not in message and expected in message, message
        assert "Config search path" not in message
    with pytest.raises(ConfigError, match=r"data.train.0: unknown keys \['wieght'\]"):
        data_entries(changed("data.train.0.wieght=2"), "train")
    with pytest.raises(ConfigError, match="data.val.0 must be a mapping"):
        data_entries(changed("data.val=[synthetic]"), "val")
    with pytest.raises(ConfigError, match=r"data.val.0: needs \['num_views'\]"):
        data_entries(changed("data.val.0.num_views=null"), "val")


def test_the_train_command_line_refuses_renaming_an_encoding():
    """mvdepth-train is a Hydra app that never goes through compose: check_overrides is what
    refuses pe.name=prope on the default pe or on another preset, as compose does."""
    for overrides in (["pe.name=prope"], ["pe=dppe_dual", "pe.name=prope"]):
        with pytest.raises(ConfigError, match="'pe.name=prope' renames the encoding .*pe=prope"):
            check_overrides(overrides)
    check_overrides(["pe=ablation", "pe.qk=2D", "pe.vo=P", "pe.name=mine"])
    check_overrides(["experiment=demo", "pe=prope", "train.steps=3", "~pe.name"])
    with pytest.raises(ConfigError, match="config overrides"):
        check_overrides(["a b=c=d"])
    with pytest.raises(TypeError):
        check_overrides("pe.name=prope")
    # From sys.argv[1:]: Hydra's flags and their values are not overrides.
    argv = ["--cfg", "job", "--resolve", "pe.name=prope", "-m", "seed=0,1", "--info",
            "defaults", "-cn=train", "-i", "x=1", "--config-dir", "/tmp/c"]  # fmt: skip
    assert command_line_overrides(argv) == ["pe.name=prope", "seed=0,1", "x=1"]
    with pytest.raises(ConfigError, match="renames the encoding"):
        check_overrides(command_line_overrides(argv))
    # A sweep over presets renames under each of them; sweeps and hydra.* keys otherwise pass.
    with pytest.raises(ConfigError, match="renames the encoding"):
        check_overrides(command_line_overrides(["-m", "pe=prope,rope", "pe.name=prope"]))
    check_overrides(command_line_overrides(["-m", "pe=ablation", "pe.name=a,b", "hydra.run.dir=x"]))


def test_a_backbone_file_that_is_no_state_dict_is_named(tmp_path):
    """A text file, a Git LFS pointer, an empty file or a pickled object as the backbone .pth:
    a ConfigError naming the file and model.backbone.weights, never torch's advice to load it
    with weights_only=False."""
    from mvdepth.model.backbone import DinoBackbone, load_state_dict_file

    text = tmp_path / "notes.pth"
    text.write_text("hello, these are not weights\n")
    lfs = tmp_path / "lfs.pth"
    lfs.write_text("version https://git-lfs.github.com/spec/v1\noid sha256:ab\nsize 12\n")
    empty = tmp_path / "empty.pth"
    empty.write_bytes(b"")
    pickled = tmp_path / "object.pth"
    torch.save({"model": Path("x")}, pickled)  # a Python object: torch would run code for it
    tensors = tmp_path / "list.pth"
    torch.save([torch.zeros(1)], tensors)
    safetensors = tmp_path / "bad.safetensors"
    safetensors.write_text("not safetensors")
    reasons = {
        text: "torch.load", lfs: "Git LFS pointer", empty: "empty", pickled: "PosixPath",
        tensors: "holds a list", safetensors: "safetensors",
    }  # fmt: skip
    with pytest.raises(ConfigError, match=f"{text} \\(given as model.backbone.weights\\)"):
        DinoBackbone("vits14_reg4", weights=text, embed_dim=32, depth=1, num_heads=2)
    for path, reason in reasons.items():
        with pytest.raises(ConfigError) as caught:
            load_state_dict_file(path, key="model.backbone.weights")  # as DinoBackbone calls it
        message = str(caught.value)
        assert str(path) in message and "(given as model.backbone.weights)" in message
        assert "is not a PyTorch state dict" in message and reason in message, message
        assert "weights_only" not in message and "\n" not in message
    with pytest.raises(ConfigError, match=f"{text} is not a PyTorch state dict .*Error\\)$"):
        load_state_dict_file(text)  # without a key (model.weights, tools): the file alone
    state = {"a": torch.ones(2)}
    torch.save({"model": state}, tmp_path / "good.pth")
    assert torch.equal(load_state_dict_file(tmp_path / "good.pth")["a"], state["a"])
