"""DINO details the contract test does not pin: the default backbone levels, the level-count
checks, the reference initialisation of the projections and heads, the input checks, when
denoising queries are made, the two encoder-box outputs, and the params.yaml translation."""

from __future__ import annotations

import math

import pytest
import torch

from yopo.model.dino import DINO, default_interm_indices, dino_kwargs_from_params
from yopo.model.position import PositionEmbeddingSine

TINY = dict(backbone="resnet_tiny", hidden_dim=32, nheads=4, enc_layers=1, dec_layers=2, dim_feedforward=32,
            num_queries=10, num_classes=5, dn_number=4)


def _model(**kw: object) -> DINO:
    torch.manual_seed(0)
    return DINO(**(TINY | kw))


def _inputs():
    torch.manual_seed(0)
    images = torch.randn(2, 3, 64, 64)
    masks = torch.zeros(2, 64, 64, dtype=torch.bool)
    masks[1, :, 48:] = True
    targets = [{"labels": torch.tensor([1, 3]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.3], [0.3, 0.6, 0.1, 0.1]])},
               {"labels": torch.tensor([4]), "boxes": torch.tensor([[0.4, 0.4, 0.3, 0.3]])}]
    return images, masks, targets


def test_default_levels_are_the_last_backbone_stages():
    # 4-scale DINO: C3..C5 (+ one extra conv); 5-scale: C2..C5; 2 levels: C5 only
    assert default_interm_indices(4) == [1, 2, 3]
    assert default_interm_indices(5) == [0, 1, 2, 3]
    assert default_interm_indices(2) == [3]
    assert _model(num_feature_levels=4).backbone[0].strides == [8, 16, 32]


def test_level_counts_are_checked():
    # two-stage DINO needs at least two levels
    with pytest.raises(ValueError, match="num_feature_levels must be >= 2"):
        _model(num_feature_levels=1)
    # as many backbone stages as levels is allowed (all four 1x1 projections, no extra conv) ...
    model = _model(num_feature_levels=4, return_interm_indices=[0, 1, 2, 3])
    assert [p[0].kernel_size for p in model.input_proj] == [(1, 1)] * 4
    # ... more is not
    with pytest.raises(ValueError, match="3 backbone levels for num_feature_levels=2"):
        _model(num_feature_levels=2, return_interm_indices=[1, 2, 3])


def test_projections_and_heads_follow_the_reference_init():
    model = _model()
    for proj in model.input_proj:
        conv = proj[0]
        assert torch.equal(conv.bias, torch.zeros_like(conv.bias))
        # xavier-uniform(gain 1): std sqrt(2 / (fan_in + fan_out)); torch's default would be 1 / sqrt(3 fan_in)
        rf = conv.kernel_size[0] * conv.kernel_size[1]
        std = math.sqrt(2.0 / (conv.in_channels * rf + conv.out_channels * rf))
        assert abs(conv.weight.std().item() / std - 1) < 0.15, conv
    prior = -math.log((1 - 0.01) / 0.01)  # -4.595: sigmoid = 0.01
    for head in (model.class_embed[0], model.transformer.enc_out_class_embed):
        torch.testing.assert_close(head.bias, torch.full_like(head.bias, prior))
    for head in (model.bbox_embed[0], model.transformer.enc_out_bbox_embed):
        last = head.layers[-1]
        assert last.weight.abs().sum() == 0 and last.bias.abs().sum() == 0
    # so a fresh model predicts its references: every layer's box is its input reference box
    images, masks, _ = _inputs()
    with torch.no_grad():
        out = model.eval()(images, masks)
    for boxes, ref in zip(out["layer_boxes"], out["references"]):
        torch.testing.assert_close(boxes, ref, rtol=0, atol=1e-5)
    torch.testing.assert_close(out["ref_enc"], out["interm_outputs_for_matching_pre"]["pred_boxes"], rtol=0, atol=1e-6)


def test_the_image_pe_uses_the_configured_temperature_and_offset():
    # detrex layout: T = 10000, offset -0.5
    model = _model(pe_temperature=10000.0, pe_offset=-0.5)
    mask = torch.zeros(1, 3, 5, dtype=torch.bool)
    mask[0, :, 4] = True
    expect = PositionEmbeddingSine(16, 10000.0, 10000.0, offset=-0.5)(mask)
    torch.testing.assert_close(model.position(mask), expect, rtol=0, atol=0)
    assert not torch.allclose(expect, PositionEmbeddingSine(16, 10000.0, 10000.0)(mask))


def test_bad_image_channels_and_mask_dtype_are_named():
    model = _model().eval()
    with pytest.raises(ValueError, match=r"images must be \(B, 3, H, W\), got \(1, 1, 64, 64\)"):
        model(torch.zeros(1, 1, 64, 64))
    with pytest.raises(ValueError, match="masks must be bool .* got torch.float32"):
        model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 64, 64))


def test_no_denoising_queries_in_eval_or_with_dn_number_zero():
    images, masks, targets = _inputs()
    model = _model().eval()
    with torch.no_grad():
        plain = model(images, masks)
        with_targets = model(images, masks, targets)
    assert with_targets["dn_meta"] is None and with_targets["hs"][0].shape[1] == 10
    assert torch.equal(with_targets["pred_boxes"], plain["pred_boxes"])
    off = _model(dn_number=0).train()
    out = off(images, masks, targets)
    assert out["dn_meta"] is None and all(h.shape[1] == 10 for h in out["hs"])
    # with denoising on, the DN queries come first
    on = _model().train()(images, masks, targets)
    assert on["dn_meta"]["pad_size"] > 0 and on["hs"][0].shape[1] == 10 + on["dn_meta"]["pad_size"]


def test_label_enc_gets_a_zero_gradient_without_targets():
    # a training step on images without GT still reaches label_enc (DDP needs every parameter used)
    images, masks, _ = _inputs()
    model = _model().train()
    out = model(images, masks)
    assert out["dn_meta"] is None
    out["pred_logits"].sum().backward()
    grad = model.label_enc.weight.grad
    assert grad is not None and torch.equal(grad, torch.zeros_like(grad))


def test_matching_pre_boxes_are_the_unrefined_proposals():
    """interm_outputs: the encoder head's refined boxes; interm_outputs_for_matching_pre: the
    proposals before refinement (wh = 0.05 * 2**level)."""
    model = _model()
    with torch.no_grad():
        model.transformer.enc_out_bbox_embed.layers[-1].bias.fill_(0.3)  # every box logit + 0.3
        out = model.eval()(*_inputs()[:2])
    pre = out["interm_outputs_for_matching_pre"]["pred_boxes"]
    refined = out["interm_outputs"]["pred_boxes"]
    wh = pre[..., 2:]
    assert torch.equal(wh[..., 0], wh[..., 1])
    levels = torch.log2(wh[..., 0] / 0.05)
    torch.testing.assert_close(levels, levels.round(), rtol=0, atol=1e-4)
    torch.testing.assert_close(refined, torch.sigmoid(torch.logit(pre) + 0.3), rtol=0, atol=1e-5)
    assert torch.equal(refined, out["ref_enc"])


def test_params_dn_section_and_flat_keys():
    # a dn section without 'enabled' (or no section) keeps denoising on, at the default number
    assert dino_kwargs_from_params({}) == {}
    assert dino_kwargs_from_params({"dn": {"label_noise_ratio": 0.3}}) == {"dn_label_noise_ratio": 0.3}
    assert dino_kwargs_from_params({"dn": {"number": 50, "box_noise_scale": 0.4}}) == {
        "dn_number": 50, "dn_box_noise_scale": 0.4}
    assert dino_kwargs_from_params({"dn": {"enabled": True, "number": 50}})["dn_number"] == 50
    # flat dn_* keys are accepted and win over the section
    kw = dino_kwargs_from_params({"dn": {"number": 5}, "dn_number": 7, "dn_label_noise_ratio": 0.2})
    assert kw == {"dn_number": 7, "dn_label_noise_ratio": 0.2}


def test_params_resnet_tiny_section_with_the_alias_and_explicit_options():
    kw = dino_kwargs_from_params({"backbone": "tiny", "resnet_tiny": {"widths": [8, 16, 32, 48], "layers": None}})
    assert kw["backbone_options"] == {"widths": (8, 16, 32, 48)}
    # explicit backbone_options win over the resnet_tiny section
    kw = dino_kwargs_from_params({"backbone": "resnet_tiny", "resnet_tiny": {"stem_width": 8, "widths": [8, 16, 32, 48]},
                                  "backbone_options": {"stem_width": 16}})
    assert kw["backbone_options"] == {"stem_width": 16, "widths": (8, 16, 32, 48)}
