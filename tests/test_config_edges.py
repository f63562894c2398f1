"""Mutation-testing round 4: behaviour of the params loader (yopo.config) and the category sets
(yopo.categories) that no other test pinned. Each test names the behaviour it pins."""

from __future__ import annotations

import re

import numpy as np
import pytest
import yaml

from yopo.categories import (
    CAMERA_INTRINSICS, HOUSECAT, NOCS, REAL_INTRINSICS, dataset_intrinsics, intrinsics_matrix, scaled_intrinsics,
)
from yopo.config import (
    DEFAULT_PARAMS, load_params, load_schema, parse_override, parse_yaml, validate_params, without_keys,
)
from yopo.io import ConfigError


@pytest.fixture(scope="module")
def shipped():
    """The shipped params, validated once (without the bookkeeping key), for validate_params calls."""
    p = load_params(validate_variants=False)
    p.pop("_variant")
    return p


def _validate_with(shipped, section, key, value):
    p = yaml.safe_load(yaml.safe_dump(shipped))  # a deep copy
    p[section][key] = value
    return validate_params(p, "params.yaml")


# --------------------------------------------------------------------------- YAML reading


def test_duplicate_key_inside_a_list_item_is_refused_with_its_path_and_line():
    # the duplicate-key walk goes into sequences too: YAML would silently keep x: 2
    text = "data:\n  items:\n    - {x: 1}\n    - {x: 1, x: 2}\n"
    with pytest.raises(ConfigError) as exc:
        parse_yaml(text, "f.yaml")
    assert str(exc.value).startswith("f.yaml:4: data.items.1.x: duplicate key 'x' (first on line 4)")
    assert parse_yaml("a: &n {x: 1}\nb: *n\n", "f.yaml") == {"a": {"x": 1}, "b": {"x": 1}}  # an alias is no duplicate


def test_a_bad_set_value_has_no_line_number():
    # a --set value is one line of the command, not of a file: "override '...': key: ..." without ":1"
    with pytest.raises(ConfigError) as exc:
        parse_override("train.adam_betas=[0.9, 0.99")
    assert str(exc.value).startswith("override 'train.adam_betas=[0.9, 0.99': train.adam_betas: not valid YAML (")


# --------------------------------------------------------------------------- error messages


def test_yaml11_text_number_without_exponent_sign_gets_a_spelling_yaml11_reads(shipped):
    # YAML 1.1 reads 1.0e4 as text (no exponent sign); the hint must be 1.0e+4, which it reads as a float
    with pytest.raises(ConfigError) as exc:
        _validate_with(shipped, "train", "lr", "1.0e4")
    assert "train.lr: '1.0e4' is not of type 'number' (YAML 1.1 reads 1.0e4 as text; write 1.0e+4)" in str(exc.value)
    assert yaml.safe_load("x: 1.0e+4")["x"] == 1e4 and yaml.safe_load("x: 1.0e4")["x"] == "1.0e4"


def test_a_fractional_float_for_an_integer_key_gets_no_integer_hint():
    # "write the integer 12" for 12.5 would silently change the value: the hint is only for 12.0
    with pytest.raises(ConfigError) as exc:
        load_params(overrides=["train.epochs=12.5"], validate_variants=False)
    msg = str(exc.value)
    assert msg.endswith("train.epochs: 12.5 is not of type 'integer'"), msg
    with pytest.raises(ConfigError, match=r"\(write the integer 12\)"):
        load_params(overrides=["train.epochs=12.0"], validate_variants=False)


def test_an_unknown_top_level_key_is_named_without_a_prefix(tmp_path):
    p = tmp_path / "params.yaml"
    p.write_text(DEFAULT_PARAMS.read_text(encoding="utf-8") + "\ntraim: {}\n", encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load_params(p)
    assert str(exc.value).startswith(f"{p}: traim: unknown key (did you mean 'train'?); allowed keys: data, ")


def test_one_message_for_a_value_that_is_both_infinite_and_out_of_range():
    # -inf fails the minimum and the finiteness check: one line for the key, not two
    with pytest.raises(ConfigError) as exc:
        load_params(overrides=["train.lr=-.inf"], validate_variants=False)
    assert str(exc.value).splitlines() == [f"{DEFAULT_PARAMS}: train.lr: -inf is less than or equal to the minimum of 0"]


def test_a_set_through_a_key_that_is_not_a_section_suggests_nothing():
    # train.lr exists but is a number: "did you mean 'train.lr'?" would suggest the key the user wrote
    with pytest.raises(ConfigError) as exc:
        load_params(overrides=["train.lr.x=1"], validate_variants=False)
    assert str(exc.value).endswith("train.lr.x: 'lr' is not a section")


# --------------------------------------------------------------------------- validation


def test_a_one_of_without_a_null_alternative_does_not_say_may_be_null():
    # the best-fitting alternative's reason is reported; "may also be null" only where null is allowed
    schema = {"type": "object", "properties": {
        "x": {"anyOf": [{"type": "integer", "minimum": 5}, {"type": "integer", "minimum": 7}]},
        "y": {"oneOf": [{"type": "null"}, {"type": "integer", "minimum": 5}]}}}
    with pytest.raises(ConfigError) as exc:
        validate_params({"x": 1, "y": 2}, "s.yaml", schema)
    x, y = str(exc.value).splitlines()
    assert re.fullmatch(r"s\.yaml: x: 1 is less than the minimum of [57]", x), x
    assert y == "s.yaml: y: 2 is less than the minimum of 5 (y may also be null)"


def test_a_bool_is_not_an_integer():
    # JSON Schema's integer check in Python accepts True (bool is an int): train.epochs=true is refused
    with pytest.raises(ConfigError, match=r"train\.epochs: True is not of type 'integer'"):
        load_params(overrides=["train.epochs=true"], validate_variants=False)
    with pytest.raises(ConfigError, match=r"model\.num_queries: False is not of type 'integer'"):
        load_params(overrides=["model.num_queries=false"], validate_variants=False)


def test_sections_missing_from_the_file_are_filled_with_the_schema_defaults(tmp_path):
    # a section without a default of its own is created and filled key by key, recursively
    schema = load_schema()
    p = tmp_path / "params.yaml"
    p.write_text("variants: {}\n")
    params = load_params(p)
    props = schema["properties"]
    assert params["train"]["lr"] == props["train"]["properties"]["lr"]["default"]
    assert params["loss"]["depth"] == props["loss"]["properties"]["depth"]["default"]
    head = props["model"]["properties"]["pose_head"]["properties"]
    assert params["model"]["pose_head"]["box_conditioning"] == head["box_conditioning"]["default"]
    assert set(params) - {"_variant"} == set(props)


# --------------------------------------------------------------------------- --set values and variants


def test_a_quoted_signed_integer_in_set_is_an_int():
    key, value = parse_override("train.epochs='+12'")
    assert (key, value, type(value)) == ("train.epochs", 12, int)
    assert type(parse_override("x='-3'")[1]) is int and type(parse_override("x='-3.5'")[1]) is float
    assert load_params(overrides=["train.epochs='+12'"], validate_variants=False)["train"]["epochs"] == 12


def test_variant_base_is_the_unmodified_params():
    base, none = load_params(variant="base", validate_variants=False), load_params(validate_variants=False)
    assert base == none and none["_variant"] == "base"


def test_a_set_of_the_whole_variants_section_is_refused():
    # like variants.<name>..., a replacement of the whole section would be ignored (the variant is applied)
    with pytest.raises(ConfigError, match=r"override 'variants': overrides apply after the variant"):
        load_params(overrides=["variants={}"], validate_variants=False)


def test_without_keys_drops_nested_paths_only():
    tree = {"data": {"loader": {"num_workers": 4, "batch": 2}, "num_workers": 1}, "train": {"lr": 1.0}}
    out = without_keys(tree, ["data.loader.num_workers", "train.nope", "absent.key", "train"])
    assert out == {"data": {"loader": {"batch": 2}, "num_workers": 1}}
    assert tree["data"]["loader"]["num_workers"] == 4  # a copy


# --------------------------------------------------------------------------- categories


def test_class_name_refuses_ids_outside_one_to_n():
    # id 0 is background: NOCS.classes[-1] ("mug") must not come back for it
    for cats in (NOCS, HOUSECAT):
        with pytest.raises(KeyError, match="out of range"):
            cats.class_name(0)
        with pytest.raises(KeyError, match="out of range"):
            cats.class_name(cats.num_classes + 1)
        assert cats.class_name(1) == cats.classes[0] and cats.class_name(cats.num_classes) == cats.classes[-1]


def test_symmetric_mask_without_visibility_treats_handles_as_visible():
    # no handle_visibility = handles visible: a mug is then not symmetric (like is_symmetric's default)
    ids = np.arange(1, 7)
    assert NOCS.symmetric_mask(ids).tolist() == [True, True, False, True, False, False]
    assert NOCS.symmetric_mask(ids).tolist() == [NOCS.is_symmetric(int(i)) for i in ids]


@pytest.mark.parametrize("params", [REAL_INTRINSICS, CAMERA_INTRINSICS])
def test_scaled_intrinsics_closed_form(params):
    # a pixel-edge stretch: fx' = sx fx, cx' = sx (cx + 0.5) - 0.5 (likewise y); identity at 640 x 480
    fx, fy, cx, cy = params
    assert np.array_equal(scaled_intrinsics(params, 640, 480), intrinsics_matrix(*params))
    K = scaled_intrinsics(params, 320, 240)
    np.testing.assert_allclose(K, intrinsics_matrix(fx / 2, fy / 2, (cx + 0.5) / 2 - 0.5, (cy + 0.5) / 2 - 0.5))
    K = scaled_intrinsics(params, 640, 240)  # anisotropic: only y changes
    np.testing.assert_allclose(K, intrinsics_matrix(fx, fy / 2, cx, (cy + 0.5) / 2 - 0.5))
    # the image corners (pixel edges -0.5 and W - 0.5) map to the corners of the scaled image
    np.testing.assert_allclose(K[0, 0] / fx * (np.array([-0.5, 639.5]) - cx) + K[0, 2], [-0.5, 639.5])
    np.testing.assert_allclose(K[1, 1] / fy * (np.array([-0.5, 479.5]) - cy) + K[1, 2], [-0.5, 239.5])


def test_dataset_intrinsics_picks_the_flavour():
    assert np.array_equal(dataset_intrinsics("real"), intrinsics_matrix(*REAL_INTRINSICS))
    assert np.array_equal(dataset_intrinsics("camera"), intrinsics_matrix(*CAMERA_INTRINSICS))
    np.testing.assert_allclose(dataset_intrinsics("camera", 160, 120), scaled_intrinsics(CAMERA_INTRINSICS, 160, 120))
