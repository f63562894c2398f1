"""The deformable transformer's building blocks against DINO's formulas (docs: reference/dino.md 2.4-2.7).

The model-level tests see these blocks through a whole forward at initialisation, where many
mistakes cancel out (square maps, no padding, zero box heads).  Here every block is called on
small random inputs with non-square maps and padding, and compared with the formula written out
from its sub-modules:

* ``inverse_sigmoid`` clamps both terms at 1e-3;  ``MLP`` has ReLU between layers only;
* ``valid_ratio`` is (valid_W / W, valid_H / H) and the encoder reference points divide x by W;
* encoder layer: ``norm2(s + FFN(s))`` with ``s = norm1(src + MSDeformAttn(src + pos, ..., src))``;
* decoder layer: SA (q = k = tgt + pos, the attention mask applied) -> norm2, CA (tgt + pos) -> norm1,
  FFN -> norm3;  the decoder scales its reference boxes by the valid ratios and returns
  ``decoder.norm`` of each layer's output;
* the chunked no-grad FFN equals the plain one;  'gelu' is GELU and an unknown name is an error;
* the transformer adds ``level_embed[l]`` to level l's PE, returns the level start offsets,
  accepts exactly ``num_queries`` tokens and normalises the encoder output before the heads.
"""

import math

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from yopo.model import transformer as tr_mod
from yopo.model.transformer import (
    MLP,
    DeformableDecoder,
    DeformableDecoderLayer,
    DeformableEncoderLayer,
    DeformableTransformer,
    encoder_output_proposals,
    encoder_reference_points,
    feed_forward,
    inverse_sigmoid,
    valid_ratio,
)
from yopo.model.position import sine_embed_for_boxes

SHAPES = [(3, 5), (2, 3)]  # non-square levels, 21 tokens
S = sum(h * w for h, w in SHAPES)
D = 8


def _randomise(module: nn.Module, seed: int = 0) -> nn.Module:
    """Non-trivial weights everywhere (the reference init zeroes offsets and attention weights)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return module


def test_inverse_sigmoid_clamps_both_terms_at_1e_3():
    x = torch.tensor([0.0, 1.0, 0.5, 2e-4, 1 - 2e-4, -0.5, 1.5, 0.25], dtype=torch.float64)
    got = inverse_sigmoid(x)
    big = math.log(1 / 1e-3)
    expect = torch.tensor([-big, big, 0.0, math.log(1e-3 / (1 - 2e-4)), math.log((1 - 2e-4) / 1e-3), -big, big,
                           math.log(0.25 / 0.75)], dtype=torch.float64)
    torch.testing.assert_close(got, expect, rtol=0, atol=1e-12)


def test_mlp_has_relu_between_layers_but_not_after_the_last():
    torch.manual_seed(0)
    mlp = _randomise(MLP(3, 5, 4, 3), seed=1)
    x = torch.randn(7, 3)
    l0, l1, l2 = mlp.layers
    torch.testing.assert_close(mlp(x), l2(F.relu(l1(F.relu(l0(x))))), rtol=0, atol=0)
    assert (mlp(x) < 0).any()  # the output is not rectified


def test_valid_ratio_and_encoder_reference_points_on_a_non_square_map():
    # 4 x 6 map whose valid part is 3 rows x 2 columns
    mask = torch.ones(1, 4, 6, dtype=torch.bool)
    mask[0, :3, :2] = False
    vr = valid_ratio(mask)
    torch.testing.assert_close(vr, torch.tensor([[2 / 6, 3 / 4]]), rtol=0, atol=0)
    # one 2 x 3 level with valid ratios (w 0.5, h 1.0): x = (0.5, 1.5, 2.5) / (0.5 * 3), y = (0.5, 1.5) / 2,
    # then times the ratios (0.5, 1.0)
    ref = encoder_reference_points([(2, 3)], torch.tensor([[[0.5, 1.0]]]))
    xs = [0.5 / 1.5 * 0.5, 1.5 / 1.5 * 0.5, 2.5 / 1.5 * 0.5]
    expect = torch.tensor([[x, y] for y in (0.25, 0.75) for x in xs])
    torch.testing.assert_close(ref[0, :, 0], expect, rtol=0, atol=1e-7)


def test_activations_gelu_is_gelu_and_unknown_names_are_an_error():
    x = torch.linspace(-3, 3, 13)
    torch.testing.assert_close(tr_mod._activation("gelu")(x), F.gelu(x), rtol=0, atol=0)
    torch.testing.assert_close(tr_mod._activation("relu")(x.clone()), F.relu(x), rtol=0, atol=0)
    with pytest.raises(ValueError, match="activation 'silu'"):
        DeformableEncoderLayer(D, 16, activation="silu", n_levels=2, n_heads=2, n_points=2)


def test_chunked_no_grad_feed_forward_equals_the_plain_one(monkeypatch):
    torch.manual_seed(0)
    l1, l2 = nn.Linear(D, 12), nn.Linear(12, D)
    x = torch.randn(2, 11, D)
    act = tr_mod._activation("relu")
    plain = feed_forward(l1, l2, act, nn.Identity(), x)
    monkeypatch.setattr(tr_mod, "FFN_CHUNK_TOKENS", 4)  # 11 tokens -> chunks of 4, 4, 3
    with torch.no_grad():
        chunked = feed_forward(l1, l2, act, nn.Identity(), x)
    assert chunked.shape == plain.shape == (2, 11, D)
    torch.testing.assert_close(chunked, plain, rtol=0, atol=1e-6)


def _padding_mask():
    mask = torch.zeros(2, S, dtype=torch.bool)
    mask[1, [4, 9, 14]] = True  # last column of level 0 padded in image 1
    mask[1, 15 + 2] = True
    return mask


@pytest.mark.parametrize("activation", ["relu", "gelu"])
def test_encoder_layer_is_dino_post_norm_layer(activation):
    torch.manual_seed(0)
    layer = _randomise(DeformableEncoderLayer(D, 16, activation=activation, n_levels=2, n_heads=2, n_points=2)).double()
    src, pos = torch.randn(2, S, D, dtype=torch.float64), torch.randn(2, S, D, dtype=torch.float64)
    ref = torch.rand(2, S, 2, 2, dtype=torch.float64)
    mask = _padding_mask()
    got = layer(src, pos, ref, SHAPES, None, mask)
    act = F.relu if activation == "relu" else F.gelu
    s = layer.norm1(src + layer.self_attn(src + pos, ref, src, SHAPES, None, mask))
    expect = layer.norm2(s + layer.linear2(act(layer.linear1(s))))
    torch.testing.assert_close(got, expect, rtol=0, atol=1e-12)


def test_decoder_layer_is_sa_ca_ffn_with_query_pos_and_the_attention_mask():
    torch.manual_seed(0)
    layer = _randomise(DeformableDecoderLayer(D, 16, n_levels=2, n_heads=2, n_points=2)).double().eval()
    q = 5
    tgt, pos = torch.randn(2, q, D, dtype=torch.float64), torch.randn(2, q, D, dtype=torch.float64)
    ref = torch.rand(2, q, 2, 4, dtype=torch.float64) * 0.5 + 0.25
    memory = torch.randn(2, S, D, dtype=torch.float64)
    mask = _padding_mask()
    attn_mask = torch.zeros(q, q, dtype=torch.bool)
    attn_mask[:2, 2:] = True  # queries 0, 1 (a DN group) do not see queries 2..4
    attn_mask[2:, :2] = True
    got = layer(tgt, pos, ref, memory, mask, SHAPES, None, attn_mask)
    sa = layer.self_attn(tgt + pos, tgt + pos, tgt, attn_mask=attn_mask, need_weights=False)[0]
    t = layer.norm2(tgt + sa)
    t = layer.norm1(t + layer.cross_attn(t + pos, ref, memory, SHAPES, None, mask))
    expect = layer.norm3(t + layer.linear2(F.relu(layer.linear1(t))))
    torch.testing.assert_close(got, expect, rtol=0, atol=1e-12)
    # the mask matters: queries 0, 1 do not change when queries 2..4 do
    tgt2 = tgt.clone()
    tgt2[:, 2:] += 1.0
    got2 = layer(tgt2, pos, ref, memory, mask, SHAPES, None, attn_mask)
    torch.testing.assert_close(got2[:, :2], got[:, :2], rtol=0, atol=1e-12)
    assert (got2[:, 2:] - got[:, 2:]).abs().max() > 1e-3


def test_decoder_scales_references_by_valid_ratios_and_returns_normalised_states():
    torch.manual_seed(0)
    layer = DeformableDecoderLayer(D, 16, n_levels=2, n_heads=2, n_points=2)
    dec = _randomise(DeformableDecoder(layer, 2, D)).double().eval()
    dec.bbox_embed = nn.ModuleList(_randomise(MLP(D, D, 4, 2), seed=i + 3).double() for i in range(2))
    q = 4
    tgt = torch.randn(2, q, D, dtype=torch.float64)
    memory = torch.randn(2, S, D, dtype=torch.float64)
    mask = _padding_mask()
    vr = torch.tensor([[[1.0, 1.0], [1.0, 1.0]], [[0.8, 1.0], [0.6, 0.5]]], dtype=torch.float64)
    ref_unsig = torch.randn(2, q, 4, dtype=torch.float64)
    with torch.no_grad():
        hs, refs = dec(tgt, memory, mask, ref_unsig, SHAPES, None, vr)
        # the loop written out
        out, ref = tgt, ref_unsig.sigmoid()
        vr4 = torch.cat([vr, vr], -1)[:, None]
        for l, lay in enumerate(dec.layers):
            ref_in = ref[:, :, None] * vr4
            query_pos = dec.ref_point_head(sine_embed_for_boxes(ref_in[:, :, 0], D // 2))
            out = lay(out, query_pos, ref_in, memory, mask, SHAPES, None)
            ref = (dec.bbox_embed[l](out) + inverse_sigmoid(ref)).sigmoid()
            torch.testing.assert_close(hs[l], dec.norm(out), rtol=0, atol=1e-12)
            torch.testing.assert_close(refs[l + 1], ref, rtol=0, atol=1e-12)
    # decoder.norm starts as a plain LayerNorm: zero mean, unit variance per query
    dec.norm.reset_parameters()
    with torch.no_grad():
        hs, _ = dec(tgt, memory, mask, ref_unsig, SHAPES, None, vr)
    torch.testing.assert_close(hs[-1].mean(-1), torch.zeros(2, q, dtype=torch.float64), rtol=0, atol=1e-9)


def _transformer(num_queries: int, levels: int = 2) -> DeformableTransformer:
    torch.manual_seed(0)
    tr = DeformableTransformer(d_model=D, nhead=2, num_encoder_layers=1, num_decoder_layers=1, dim_feedforward=16,
                               num_feature_levels=levels, num_queries=num_queries).double().eval()
    tr.enc_out_class_embed = nn.Linear(D, 3).double()
    tr.enc_out_bbox_embed = MLP(D, D, 4, 2).double()
    tr.decoder.bbox_embed = nn.ModuleList([MLP(D, D, 4, 2).double()])
    return tr


def _inputs(shapes=SHAPES):
    g = torch.Generator().manual_seed(1)
    srcs = [torch.randn(1, D, h, w, generator=g, dtype=torch.float64) for h, w in shapes]
    pos = [torch.randn(1, D, h, w, generator=g, dtype=torch.float64) for h, w in shapes]
    masks = [torch.zeros(1, h, w, dtype=torch.bool) for h, w in shapes]
    return srcs, masks, pos


def test_transformer_level_embedding_start_index_and_normalised_encoder_output():
    tr = _transformer(num_queries=6)
    srcs, masks, pos = _inputs()
    with torch.no_grad():
        out = tr(srcs, masks, pos)
    assert out.level_start_index.tolist() == [0, 15]
    assert out.spatial_shapes.tolist() == [[3, 5], [2, 3]]
    expect_pos = torch.cat([p.flatten(2).transpose(1, 2) + tr.level_embed[l] for l, p in enumerate(pos)], 1)
    torch.testing.assert_close(out.pos, expect_pos, rtol=0, atol=0)
    # hs_enc: the top-Q rows of enc_output_norm(enc_output(memory with invalid tokens zeroed))
    with torch.no_grad():
        zeroed, _ = encoder_output_proposals(out.memory, out.mask_flatten, SHAPES)
        normed = tr.enc_output_norm(tr.enc_output(zeroed))
    torch.testing.assert_close(out.hs_enc[0], normed[0, out.topk_index[0]], rtol=0, atol=1e-12)


def test_exactly_num_queries_encoder_tokens_are_enough():
    tr = _transformer(num_queries=S)
    srcs, masks, pos = _inputs()
    with torch.no_grad():
        out = tr(srcs, masks, pos)
    assert sorted(out.topk_index[0].tolist()) == list(range(S))
    tr = _transformer(num_queries=S + 1)
    with pytest.raises(ValueError, match="fewer than num_queries"):
        with torch.no_grad():
            tr(srcs, masks, pos)


def test_denoising_queries_are_prepended_to_the_selected_anchors():
    tr = _transformer(num_queries=6)
    srcs, masks, pos = _inputs()
    g = torch.Generator().manual_seed(2)
    dn_box = torch.randn(1, 4, 4, generator=g, dtype=torch.float64)
    dn_label = torch.randn(1, 4, D, generator=g, dtype=torch.float64)
    with torch.no_grad():
        plain = tr(srcs, masks, pos)
        out = tr(srcs, masks, pos, dn_query_bbox=dn_box, dn_query_label=dn_label)
    ref0 = out.references[0]
    assert ref0.shape == (1, 4 + 6, 4) and out.hs[0].shape == (1, 4 + 6, D)
    torch.testing.assert_close(ref0[:, :4], dn_box.sigmoid(), rtol=0, atol=0)  # DN first
    torch.testing.assert_close(ref0[:, 4:], out.ref_enc, rtol=0, atol=1e-12)  # then the top-Q anchors
    # without an attention mask the matching queries see the DN ones; with the DINO mask they do not
    mask = torch.zeros(10, 10, dtype=torch.bool)
    mask[4:, :4] = True
    with torch.no_grad():
        masked = tr(srcs, masks, pos, dn_query_bbox=dn_box, dn_query_label=dn_label, attn_mask=mask)
    torch.testing.assert_close(masked.hs[0][:, 4:], plain.hs[0], rtol=0, atol=1e-12)
