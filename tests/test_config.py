"""params.yaml validation: errors name the key path and what is allowed."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import yaml

from yopo.cli import main
from yopo.config import DEFAULT_PARAMS, apply_variant, deep_merge, load_params, load_yaml, parse_override
from yopo.io import ConfigError


def _write(tmp_path: Path, mutate) -> Path:
    params = yaml.safe_load(DEFAULT_PARAMS.read_text())
    mutate(params)
    p = tmp_path / "params.yaml"
    p.write_text(yaml.safe_dump(params))
    return p


def test_shipped_params_are_valid_with_every_variant():
    params = load_params()
    assert params["model"]["num_queries"] == 100
    assert params["matcher"]["cost_trans"] == 5.0 and params["loss"]["depth"] == 50.0
    for name in params["variants"]:
        load_params(variant=name)


def test_misspelt_key_names_path_and_suggests(tmp_path):
    p = _write(tmp_path, lambda d: d["train"].__setitem__("lrr", 1e-3))
    with pytest.raises(ConfigError) as exc:
        load_params(p)
    msg = str(exc.value)
    assert "train.lrr" in msg and "did you mean 'lr'" in msg and "allowed keys" in msg


def test_wrong_type_and_out_of_range(tmp_path):
    p = _write(tmp_path, lambda d: d["train"].__setitem__("epochs", "twelve"))
    with pytest.raises(ConfigError, match=r"train\.epochs: 'twelve' is not of type 'integer'"):
        load_params(p)
    p = _write(tmp_path, lambda d: d["matcher"].__setitem__("cost_rot", -2))
    with pytest.raises(ConfigError, match=r"matcher\.cost_rot: -2 is less than the minimum of 0"):
        load_params(p)


def test_enum_lists_allowed_values(tmp_path):
    p = _write(tmp_path, lambda d: d["model"].__setitem__("backbone", "vgg16"))
    with pytest.raises(ConfigError, match=r"model\.backbone: 'vgg16' is not allowed; allowed values: 'r50'"):
        load_params(p)


def test_nms_iou_must_be_an_iou_or_null(tmp_path):
    p = _write(tmp_path, lambda d: d["evaluation"].__setitem__("nms_iou", 1.5))
    with pytest.raises(ConfigError, match=r"evaluation\.nms_iou"):
        load_params(p)
    p = _write(tmp_path, lambda d: d["evaluation"].__setitem__("nms_iou", 0.5))
    assert load_params(p)["evaluation"]["nms_iou"] == 0.5
    p = _write(tmp_path, lambda d: d["evaluation"].pop("selection"))
    assert load_params(p)["evaluation"]["selection"] == "pairs"


def test_missing_key_gets_schema_default(tmp_path):
    p = _write(tmp_path, lambda d: d["loss"].pop("depth"))
    assert load_params(p)["loss"]["depth"] == 50.0


def test_bad_variant_key_fails_at_load(tmp_path):
    def mutate(d):
        d["variants"]["broken"] = {"overrides": {"model": {"hiden_dim": 3}}}

    with pytest.raises(ConfigError, match=r"variant broken.*model\.hiden_dim: unknown key"):
        load_params(_write(tmp_path, mutate))


def test_unknown_variant_lists_valid_ones():
    with pytest.raises(ConfigError, match=r"unknown variant 'tny' \(did you mean 'tiny'\?\); valid variants:"):
        load_params(variant="tny")


def test_overrides_and_variant_merge():
    params = load_params(variant="tiny", overrides=["train.lr=2e-4", "model.pose_head.class_wise=false"])
    assert params["train"]["lr"] == 2e-4
    assert params["model"]["pose_head"]["class_wise"] is False
    assert params["model"]["backbone"] == "resnet_tiny"
    assert params["_variant"] == "tiny"


def test_an_override_of_a_variants_definition_is_refused():
    # overrides apply after the variant: an edit of its definition would be silently ignored
    with pytest.raises(ConfigError, match=r"override 'variants.tiny.overrides.train.lr'.*apply after the variant"):
        load_params(variant="tiny", overrides=["variants.tiny.overrides.train.lr=1e-3"])


def test_tiny_batch4_keeps_tinys_schedule_in_images():
    # batch 4 is tiny at twice the batch: the warm-ups count the same images and Adam's square-root
    # rule scales the lr, so an edit of tiny's schedule that is not carried over fails here
    tiny, b4 = load_params(variant="tiny")["train"], load_params(variant="tiny+tiny_batch4")["train"]
    ratio = b4["global_batch_size"] / tiny["global_batch_size"]
    assert ratio == 2 and b4["batch_size_per_gpu"] == b4["global_batch_size"]
    for key in ("warmup_steps", "pose_loss_warmup_start", "pose_loss_warmup_steps"):
        assert b4[key] * ratio == tiny[key], key
    for key in ("lr", "lr_backbone"):
        assert b4[key] == pytest.approx(tiny[key] * ratio ** 0.5, rel=0.02), key  # sqrt(2) rounded to 1.4
    changed = {k for k in tiny if tiny[k] != b4[k]}
    assert changed == {"global_batch_size", "batch_size_per_gpu", "warmup_steps", "pose_loss_warmup_start",
                       "pose_loss_warmup_steps", "lr", "lr_backbone"}


def test_deep_merge_does_not_mutate_base():
    base = {"a": {"b": 1, "c": 2}}
    out = deep_merge(base, {"a": {"b": 5}})
    assert out == {"a": {"b": 5, "c": 2}} and base == {"a": {"b": 1, "c": 2}}
    assert apply_variant(base, None) is base


def test_validate_cli_exit_codes(tmp_path, capsys):
    assert main(["validate"]) == 0
    p = _write(tmp_path, lambda d: d["evaluation"].__setitem__("protocol", "coco"))
    assert main(["validate", str(p)]) == 2
    err = capsys.readouterr().err
    assert "evaluation.protocol" in err and "'nocs'" in err


def test_snakemake_validate_agrees():
    """The Snakefile validates with the same schema; it must accept the shipped params."""
    from snakemake.utils import validate

    config = yaml.safe_load(DEFAULT_PARAMS.read_text())
    validate(config, str(Path(DEFAULT_PARAMS).parent / "workflow" / "schemas" / "params.schema.yaml"))


@pytest.mark.parametrize("argv", [["--help"], ["validate", "--variant", "tiny"], ["synth", "--help"]])
def test_cli_starts_without_importing_torch(argv):
    # the help, validation and the generator's options need no torch (2 s of start-up per call)
    import subprocess
    import sys

    code = ("import runpy, sys; sys.argv = ['yopo'] + sys.argv[1:]\n"
            "try:\n    runpy.run_module('yopo', run_name='__main__')\nexcept SystemExit as e:\n    code = e.code\n"
            "print('TORCH', 'torch' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=60,
                       cwd=Path(DEFAULT_PARAMS).parent)
    assert "TORCH False" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]


# --------------------------------------------------------------------------- review of the params loader


def _params_text_with(tmp_path: Path, edit) -> Path:
    """A copy of the shipped params.yaml, its text changed by ``edit`` (YAML-level mistakes)."""
    p = tmp_path / "params.yaml"
    p.write_text(edit(DEFAULT_PARAMS.read_text(encoding="utf-8")), encoding="utf-8")
    return p


@pytest.mark.parametrize("override, key", [
    ("train.lr=.nan", r"train\.lr"), ("train.lr=.inf", r"train\.lr"), ("loss.depth=.NaN", r"loss\.depth"),
    ("train.adam_betas=[.nan, 0.99]", r"train\.adam_betas\.0"), ("train.lr=nan", r"train\.lr"),
    ("train.max_minutes=inf", r"train\.max_minutes"),
])
def test_nan_and_infinity_are_refused_naming_the_key(override, key):
    # NaN passes every JSON Schema minimum/maximum; "nan"/"inf" used to become floats in --set
    with pytest.raises(ConfigError, match=key):
        load_params(variant="tiny", overrides=[override])


def test_nan_in_the_params_file_is_refused(tmp_path):
    p = _write(tmp_path, lambda d: d["loss"].__setitem__("depth", float("nan")))
    assert ".nan" in p.read_text()
    with pytest.raises(ConfigError, match=r"params\.yaml: loss\.depth: nan is not allowed"):
        load_params(p)


def test_set_takes_yaml11_text_numbers_but_not_nan_or_words():
    assert parse_override("train.lr=2e-4") == ("train.lr", 2e-4)
    assert parse_override("train.lr=1.0e4") == ("train.lr", 1e4)
    assert parse_override("train.epochs='12'") == ("train.epochs", 12) and parse_override("x='-1'")[1] == -1
    for word in ("nan", "inf", "-Infinity", "1e", "e5", "0x10p1"):
        assert parse_override(f"train.lr={word}")[1] == word


@pytest.mark.parametrize("override, key, hint", [
    ("model.num_queries=5e1", "model.num_queries", "write the integer 50"),
    ("train.warmup_steps=1e3", "train.warmup_steps", "write the integer 1000"),
    ("model.hidden_dim=128.0", "model.hidden_dim", "write the integer 128"),
])
def test_integer_keys_refuse_floats(override, key, hint):
    # JSON Schema calls 128.0 an integer; torch then fails with a raw TypeError far from the cause
    with pytest.raises(ConfigError) as exc:
        load_params(overrides=[override])
    assert f"{key}: " in str(exc.value) and "is not of type 'integer'" in str(exc.value) and hint in str(exc.value)


def test_integer_key_as_float_in_the_file_is_refused(tmp_path):
    p = _write(tmp_path, lambda d: d["train"].__setitem__("epochs", 12.0))
    with pytest.raises(ConfigError, match=r"train\.epochs: 12\.0 is not of type 'integer'"):
        load_params(p)


def test_set_of_a_mapping_merges_like_a_variant():
    tiny = load_params(variant="tiny")["train"]
    merged = load_params(variant="tiny", overrides=["train={epochs: 1}"])["train"]
    assert merged == dict(tiny, epochs=1)  # not the schema defaults for every other train key
    assert merged == load_params(variant="tiny", overrides=["train.epochs=1"])["train"]


def test_duplicate_key_in_a_section_is_refused_with_line(tmp_path):
    lines = DEFAULT_PARAMS.read_text(encoding="utf-8").splitlines()
    train = lines.index("train:")
    first_lr = next(i for i in range(train, len(lines)) if lines[i].startswith("  lr:"))
    doubled = lines[:first_lr + 1] + ["  lr: 5.0"] + lines[first_lr + 1:]
    p = _params_text_with(tmp_path, lambda t: "\n".join(doubled) + "\n")
    with pytest.raises(ConfigError) as exc:
        load_params(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}:{first_lr + 2}: train.lr: duplicate key 'lr' (first on line {first_lr + 1})"), msg
    assert "\n" not in msg


def test_second_section_block_is_refused(tmp_path):
    p = _params_text_with(tmp_path, lambda t: t + "\ntrain:\n  epochs: 1\n")
    n = len(p.read_text().splitlines()) - 1
    with pytest.raises(ConfigError, match=rf"params\.yaml:{n}: train: duplicate key 'train'"):
        load_params(p)
    with pytest.raises(ConfigError, match=r"override 'train=\{lr: 1, lr: 2\}': train\.lr: duplicate key 'lr'"):
        load_params(overrides=["train={lr: 1, lr: 2}"])


def test_every_shipped_yaml_file_loads_with_the_strict_loader():
    root = DEFAULT_PARAMS.parent
    files = [root / "params.yaml", root / "dvc.yaml", *sorted((root / "workflow").rglob("*.yaml"))]
    assert len(files) >= 7
    for f in files:
        load_yaml(f)


@pytest.mark.parametrize("value", ["[0.9, 0.99", "@2e-4", "`1`", "{a: 1"])
def test_malformed_set_value_is_a_one_line_error(capsys, value):
    assert main(["validate", "--set", f"train.adam_betas={value}"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: override") and "train.adam_betas: not valid YAML" in err
    assert len(err.strip().splitlines()) == 1


def test_params_path_that_is_not_a_readable_utf8_file(tmp_path, capsys):
    assert main(["validate", str(tmp_path)]) == 2
    assert f"{tmp_path}: is a folder, expected a params file" in capsys.readouterr().err
    p = tmp_path / "latin1.yaml"
    p.write_bytes("seed: 1  # caf\xe9\n".encode("latin-1"))
    assert main(["validate", str(p)]) == 2
    assert f"{p}: not UTF-8 text" in capsys.readouterr().err
    assert main(["validate", str(p / "params.yaml")]) == 2  # a file used as a folder
    assert f"{p / 'params.yaml'}: cannot read the params file" in capsys.readouterr().err
    if os.geteuid() != 0:  # root reads it anyway
        q = tmp_path / "locked.yaml"
        q.write_text("seed: 1\n")
        q.chmod(0)
        assert main(["validate", str(q)]) == 2
        assert f"{q}: permission denied" in capsys.readouterr().err


def test_synthetic_counts_have_defaults(tmp_path):
    # `yopo synth --flavour real` indexes data.synthetic.real.<split>: it must always be there
    def drop(d):
        del d["data"]["synthetic"]["real"], d["data"]["synthetic"]["camera"]

    p = _write(tmp_path, drop)
    syn = load_params(p)["data"]["synthetic"]
    assert syn["real"] == {"train": 600, "test": 96} and syn["camera"] == {"train": 200, "test": 0}
    assert load_params(p, overrides=["data.synthetic.real.train=5"])["data"]["synthetic"]["real"]["train"] == 5
    shipped = load_params()["data"]["synthetic"]
    assert (shipped["real"], shipped["camera"]) == (syn["real"], syn["camera"])  # the defaults are params.yaml's


@pytest.mark.parametrize("override, expect", [
    ("train.input_size=[10, 320]",
     "train.input_size.0: 10 is less than the minimum of 16 (train.input_size may also be null)"),
    ("model.num_classes=0", "model.num_classes: 0 is less than the minimum of 1"),
    ("train.max_minutes=0", "train.max_minutes: 0 is less than or equal to the minimum of 0"),
    ("model.return_interm_indices=[1, 1]", "model.return_interm_indices: [1, 1] has non-unique elements"),
    ("trian.lr=1", "trian.lr: 'trian' is not a section (did you mean 'train'?)"),
    ("train.=5", "KEY.PATH 'train.' has an empty part"),
])
def test_errors_say_what_is_allowed(override, expect):
    # oneOf errors used to say only "is not valid under any of the given schemas"
    with pytest.raises(ConfigError) as exc:
        load_params(overrides=[override])
    assert expect in str(exc.value)


def test_yaml11_text_number_in_the_file_says_how_to_write_it(tmp_path):
    p = _params_text_with(tmp_path, lambda t: t.replace("\ntrain:\n", "\ntrain:\n  lr: 2e-4\n", 1).replace(
        "\n  lr: 1.0e-4", "\n  # lr", 1))
    with pytest.raises(ConfigError, match=r"train\.lr: '2e-4' is not of type 'number' \(YAML 1\.1 reads 2e-4 as text; "
                                          r"write 2\.0e-4\)"):
        load_params(p)
    assert yaml.safe_load("x: 2.0e-4")["x"] == 2e-4  # the spelling it suggests is a YAML 1.1 number


def test_a_variant_named_base_is_refused(tmp_path):
    # --variant base means the unmodified params: a variant of that name would be ignored
    p = _write(tmp_path, lambda d: d["variants"].__setitem__("base", {"overrides": {"train": {"epochs": 3}}}))
    with pytest.raises(ConfigError, match=r"variants: the name 'base' is reserved"):
        load_params(p)


def test_defaults_agree_with_snakemake_everywhere():
    """Defaults of entries under additionalProperties (workflow.backbones.*, variants.*) too."""
    from snakemake.utils import validate

    config = yaml.safe_load(DEFAULT_PARAMS.read_text())
    validate(config, str(Path(DEFAULT_PARAMS).parent / "workflow" / "schemas" / "params.schema.yaml"))
    ours = load_params(validate_variants=False)
    ours.pop("_variant")
    assert ours["workflow"]["backbones"]["tiny"]["cpu_processes"] == 1
    assert ours == config
