"""Details of the deformable transformer and the DINO heads that a wrong index would break silently.

At initialisation the last layer of every box head is zero, so a box head adds nothing to its
reference box and the reference boxes of all decoder layers coincide.  A detector that refines
each layer's prediction from the wrong reference box, or returns the un-refined encoder
proposals as the intermediate boxes, then gives the same numbers as the right one, and shape
checks cannot tell them apart.  These tests give the heads non-zero weights, or work small inputs
by hand, so that each of these mistakes changes a number:

* the encoder's query selection ranks tokens by their best class score, not by class 0's score;
* the encoder's reference points divide y by the valid height ratio, not the valid width ratio;
* a padded token gets an infinite proposal even where its centre would be a valid box (the range
  check hides this for right and bottom padding, not for a mask with padding elsewhere);
* layer l's box is ``sigmoid(bbox_embed[l](hs[l]) + inverse_sigmoid(references[l]))``, the
  reference box *input* to layer l, with shared and with per-layer heads;
* the intermediate (encoder) boxes are the refined boxes of the selected tokens, not the raw
  proposals.
"""

import math

import pytest
import torch
from torch import nn

from yopo.model.dino import DINO
from yopo.model.transformer import (
    MLP,
    DeformableTransformer,
    encoder_output_proposals,
    encoder_reference_points,
    inverse_sigmoid,
)

SMALL = dict(backbone="resnet_tiny", hidden_dim=32, nheads=2, enc_layers=1, dec_layers=3, dim_feedforward=32,
             num_queries=10, num_classes=4, dn_number=0)


def test_encoder_reference_points_worked_values():
    # level 0: 2 x 2 tokens, valid ratios (w 1.0, h 0.5); level 1: one token, ratios (1, 1)
    vr = torch.tensor([[[1.0, 0.5], [1.0, 1.0]]])
    ref = encoder_reference_points([(2, 2), (1, 1)], vr)
    assert ref.shape == (1, 5, 2, 2)
    # token centres over the valid size: x = (0.5, 1.5) / (1.0 * 2), y = (0.5, 1.5) / (0.5 * 2);
    # then times each level's ratios: level 0 (1.0, 0.5), level 1 (1, 1)
    expect = torch.tensor([
        [[0.25, 0.25], [0.25, 0.5]],
        [[0.75, 0.25], [0.75, 0.5]],
        [[0.25, 0.75], [0.25, 1.5]],
        [[0.75, 0.75], [0.75, 1.5]],
        [[0.5, 0.25], [0.5, 0.5]],
    ])
    torch.testing.assert_close(ref[0], expect, rtol=0, atol=1e-7)


def test_padded_tokens_have_infinite_proposals_even_inside_the_valid_range():
    # one 1 x 8 level whose column 3 is padding: valid_w = 7 (first row), so column 3's centre
    # (3.5 / 7 = 0.5, 0.5) is a valid box by the range check; only the mask makes it +inf
    mask = torch.zeros(1, 8, dtype=torch.bool)
    mask[0, 3] = True
    memory = torch.ones(1, 8, 4)
    out, props = encoder_output_proposals(memory, mask, [(1, 8)], base_wh=0.05)
    inf = torch.isinf(props).all(-1)[0]
    assert inf.tolist() == [False, False, False, True, False, False, False, True]  # 7: x = 7.5 / 7 > 0.99
    assert (out[0, 3] == 0).all() and (out[0, 7] == 0).all() and (out[0, 0] == 1).all()
    x0 = 0.5 / 7
    expect = torch.tensor([math.log(x0 / (1 - x0)), 0.0, math.log(0.05 / 0.95), math.log(0.05 / 0.95)])
    torch.testing.assert_close(props[0, 0], expect, rtol=0, atol=1e-5)


class _FixedClassScores(nn.Module):
    """A class head that ignores its input and returns fixed (1, S, C) scores."""

    def __init__(self, scores: torch.Tensor) -> None:
        super().__init__()
        self.scores = scores

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assert x.shape[:2] == self.scores.shape[:2]
        return self.scores


def test_query_selection_ranks_tokens_by_their_best_class():
    torch.manual_seed(0)
    d, s, q = 16, 20, 3
    tr = DeformableTransformer(d_model=d, nhead=2, num_encoder_layers=1, num_decoder_layers=1, dim_feedforward=16,
                               num_feature_levels=1, num_queries=q).eval()
    # class 0 ranks tokens 0, 1, 2 first, but every token's best score is class 2's,
    # which ranks tokens 17, 5, 11 first
    scores = torch.full((1, s, 3), -20.0)
    scores[0, :, 0] = -10.0 - torch.arange(s, dtype=torch.float32) * 0.01
    scores[0, :, 2] = torch.linspace(-5.0, -1.0, s)[torch.randperm(s)]
    scores[0, 17, 2], scores[0, 5, 2], scores[0, 11, 2] = 3.0, 2.0, 1.0
    tr.enc_out_class_embed = _FixedClassScores(scores)
    tr.enc_out_bbox_embed = MLP(d, d, 4, 2)
    tr.decoder.bbox_embed = nn.ModuleList([MLP(d, d, 4, 2)])
    src = torch.randn(1, d, 4, 5)
    with torch.no_grad():
        out = tr([src], [torch.zeros(1, 4, 5, dtype=torch.bool)], [torch.zeros_like(src)])
    assert out.topk_index.tolist() == [[17, 5, 11]]


def _randomise_box_heads(model: DINO) -> None:
    heads = list(model.bbox_embed) + [model.transformer.enc_out_bbox_embed]
    for head in heads:
        nn.init.normal_(head.layers[-1].weight, std=0.5)
        nn.init.normal_(head.layers[-1].bias, std=0.5)


def _forward(share_heads: bool) -> tuple[DINO, dict]:
    torch.manual_seed(0)
    model = DINO(share_heads=share_heads, **SMALL).double().eval()
    _randomise_box_heads(model)
    images = torch.randn(1, 3, 96, 96, dtype=torch.float64)
    with torch.no_grad():
        return model, model(images)


@pytest.mark.parametrize("share_heads", [True, False])
def test_each_layer_refines_its_input_reference(share_heads):
    model, out = _forward(share_heads)
    refs, hs = out["references"], out["hs"]
    assert len(refs) == len(hs) + 1 == 4
    for l in range(len(hs)):
        # the test can fail: the layer's input and output references differ
        assert (refs[l] - refs[l + 1]).abs().max() > 1e-2
        expect = (model.bbox_embed[l](hs[l]) + inverse_sigmoid(refs[l])).sigmoid()
        torch.testing.assert_close(out["layer_boxes"][l], expect, rtol=0, atol=1e-12)
    torch.testing.assert_close(out["pred_boxes"], out["layer_boxes"][-1], rtol=0, atol=0)
    torch.testing.assert_close(out["aux_outputs"][0]["pred_boxes"], out["layer_boxes"][0], rtol=0, atol=0)


def test_intermediate_boxes_are_the_refined_encoder_boxes():
    model, out = _forward(True)
    proposals = out["interm_outputs_for_matching_pre"]["pred_boxes"]  # sigmoid of the raw proposals
    interm = out["interm_outputs"]["pred_boxes"]
    refined = (model.transformer.enc_out_bbox_embed(out["hs_enc"]) + torch.logit(proposals)).sigmoid()
    assert (refined - proposals).abs().max() > 1e-2  # the box head moves the proposals
    torch.testing.assert_close(interm, refined, rtol=0, atol=1e-6)  # proposals are float32
    torch.testing.assert_close(interm, out["ref_enc"], rtol=0, atol=0)
