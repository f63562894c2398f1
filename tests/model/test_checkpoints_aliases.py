"""Checkpoint keys that fill one shared model tensor (the aliased class / box heads), the DDP
prefix of an in-memory state dict, and the detrex class-count guard."""

from __future__ import annotations

import pytest
import torch

from yopo.io import DataError
from yopo.model import checkpoints as ck
from yopo.model.dino import DINO

from model_builders import detrex_heads, tiny_dino

def _unshared_idea_sd(model: DINO) -> dict[str, torch.Tensor]:
    """The model's state dict as an IDEA DINO trained with unshared heads writes it: one value
    per decoder layer (both names of a layer alike)."""
    sd = {k: v.clone() for k, v in model.state_dict().items()}
    for name in ("bbox_embed.1.layers.2.bias", "class_embed.1.bias"):
        sd[name] = sd[name] + 1.0
        sd[f"transformer.decoder.{name}"] = sd[name]
    return sd


def test_unshared_heads_into_a_shared_model_are_an_error_naming_the_keys():
    model = tiny_dino()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    with pytest.raises(DataError, match=r"bbox_embed\.0\.layers\.2\.bias differs from .*bbox_embed\.1\.layers\.2\.bias.*unshared"):
        ck.load_official_into(model, _unshared_idea_sd(model))
    # nothing was loaded
    assert all(torch.equal(v, before[k]) for k, v in model.state_dict().items())
    # the same file loads into a model with per-layer heads, every value landing
    unshared = tiny_dino(share_heads=False)
    sd = _unshared_idea_sd(unshared)
    info = ck.load_official_into(unshared, sd)
    assert info["missing"] == [] and info["unexpected"] == []
    assert all(torch.equal(v, sd[k]) for k, v in unshared.state_dict().items())


def test_shared_heads_with_equal_values_still_load():
    model = tiny_dino()
    sd = {k: v.clone() for k, v in model.state_dict().items()}  # separate (equal) tensors per alias
    sd = {k: v + 0.5 for k, v in sd.items()}
    assert ck.load_official_into(model, sd)["missing"] == []
    assert torch.equal(model.bbox_embed[1].layers[2].bias, sd["transformer.decoder.bbox_embed.0.layers.2.bias"])


def test_init_from_coco_refuses_per_layer_box_heads_for_a_shared_model():
    source = _unshared_idea_sd(tiny_dino())
    target = tiny_dino(num_classes=6)
    with pytest.raises(DataError, match=r"bbox_embed\.0\.layers\.2\.bias differs from .*unshared"):
        ck.init_from_coco(target, source)


def test_detrex_into_a_shared_model_uses_the_last_layer_with_a_note_as_make_init():
    model = tiny_dino()
    info = ck.load_official_into(model, detrex_heads(), strict=False)
    assert info["note"] == "detrex per-layer heads: layer 1's box head used for all layers (shared-head model)"
    assert model.bbox_embed[0].layers[2].bias[0].item() == 1.0 and model.class_embed[0].bias[1].item() == 1.0
    assert model.transformer.enc_out_bbox_embed.layers[2].bias[0].item() == 2.0
    # a per-layer model keeps every layer, without a note
    unshared = tiny_dino(share_heads=False)
    info = ck.load_official_into(unshared, detrex_heads(), strict=False)
    assert "note" not in info
    assert [unshared.bbox_embed[k].layers[2].bias[0].item() for k in range(2)] == [0.0, 1.0]


def test_detrex_class_heads_with_another_class_count_name_the_key():
    sd = detrex_heads()
    sd["class_embed.1.weight"] = torch.zeros(10, 64)
    with pytest.raises(DataError, match=r"class_embed\.1\.weight: 10 class rows, expected 80"):
        ck.detrex_to_idea(sd, 2)


def test_a_ddp_prefix_is_removed_from_a_state_dict_mapping_too():
    model = tiny_dino()
    sd = {f"module.{k}": v + 0.25 for k, v in model.state_dict().items()}
    info = ck.load_official_into(model, sd)
    assert info["layout"] == "idea" and info["missing"] == [] and info["unexpected"] == []
    assert torch.equal(model.transformer.level_embed, sd["module.transformer.level_embed"])


def test_an_unknown_layout_names_the_marker_keys_and_the_key_count():
    with pytest.raises(DataError, match=r"transformer\.level_embed.*among its 2 keys \(first: a\.weight, b\.bias\)"):
        ck.detect_layout({"a.weight": torch.zeros(1), "b.bias": torch.zeros(1)})
