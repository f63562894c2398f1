"""params.yaml validation: errors name the key path and what is allowed."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from yopo.cli import main
from yopo.config import DEFAULT_PARAMS, apply_variant, deep_merge, load_params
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
