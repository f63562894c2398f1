"""DINO assembly at small widths: output contract, CDN on CPU, 4/5 scales, PE, transformer pieces."""

import math

import pytest
import torch

from yopo.model.denoising import dn_positive_indices, num_dn_groups, prepare_cdn, split_dn
from yopo.model.dino import DINO, dino_kwargs_from_params
from yopo.model.position import PositionEmbeddingSine, sine_embed_for_boxes
from yopo.model.transformer import encoder_output_proposals, inverse_sigmoid, valid_ratio

SMALL = dict(backbone="resnet_tiny", hidden_dim=64, nheads=4, enc_layers=2, dec_layers=3, dim_feedforward=96,
             num_queries=20, num_classes=6, dn_number=10)


def _batch():
    torch.manual_seed(0)
    images = torch.randn(2, 3, 96, 128)
    masks = torch.zeros(2, 96, 128, dtype=torch.bool)
    masks[1, 80:, :] = True
    masks[1, :, 100:] = True
    images[masks[:, None].expand_as(images)] = 0.0
    targets = [
        {"labels": torch.tensor([1, 4, 2]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.3], [0.3, 0.6, 0.1, 0.1], [0.7, 0.2, 0.3, 0.2]])},
        {"labels": torch.tensor([5]), "boxes": torch.tensor([[0.4, 0.4, 0.3, 0.3]])},
    ]
    return images, masks, targets


@pytest.mark.parametrize("levels", [4, 5])
def test_eval_output_contract(levels):
    images, masks, _ = _batch()
    model = DINO(num_feature_levels=levels, **SMALL).eval()
    with torch.no_grad():
        out = model(images, masks)
    b, q, c, d, nl = 2, 20, 6, 64, 3
    assert out["pred_logits"].shape == (b, q, c) and out["pred_boxes"].shape == (b, q, 4)
    assert len(out["aux_outputs"]) == nl - 1 and out["dn_meta"] is None
    assert out["interm_outputs"]["pred_logits"].shape == (b, q, c)
    assert len(out["hs"]) == nl and out["hs"][0].shape == (b, q, d)
    assert len(out["references"]) == nl + 1 and out["hs_enc"].shape == (b, q, d)
    assert torch.equal(out["layer_boxes"][-1], out["pred_boxes"])
    assert ((out["pred_boxes"] >= 0) & (out["pred_boxes"] <= 1)).all()
    assert out["memory"]["spatial_shapes"].shape == (levels, 2)
    # the predictions are the heads applied to hs and the layer's *input* reference
    l = 1
    expect = (model.bbox_embed[l](out["hs"][l]) + inverse_sigmoid(out["references"][l])).sigmoid()
    torch.testing.assert_close(out["aux_outputs"][l]["pred_boxes"], expect)
    torch.testing.assert_close(out["interm_outputs"]["pred_logits"], model.transformer.enc_out_class_embed(out["hs_enc"]))
    strides = [h for h, _ in out["memory"]["spatial_shapes"].tolist()]
    assert strides == ([24, 12, 6, 3, 2] if levels == 5 else [12, 6, 3, 2])


def test_gather_and_grid_sample_models_agree():
    images, masks, _ = _batch()
    torch.manual_seed(1)
    a = DINO(**SMALL).double().eval()
    b = DINO(attn_impl="grid_sample", **SMALL).double().eval()
    b.load_state_dict(a.state_dict())
    with torch.no_grad():
        oa, ob = a(images.double(), masks), b(images.double(), masks)
    torch.testing.assert_close(oa["pred_logits"], ob["pred_logits"], rtol=0, atol=1e-10)
    torch.testing.assert_close(oa["pred_boxes"], ob["pred_boxes"], rtol=0, atol=1e-10)


def test_training_forward_with_cdn_on_cpu_and_backward():
    images, masks, targets = _batch()
    model = DINO(**SMALL).train()
    out = model(images, masks, targets)
    meta = out["dn_meta"]
    g = max(len(t["labels"]) for t in targets)
    assert meta["single_pad"] == g and meta["num_dn_group"] == num_dn_groups(10, g) == 20
    pad = meta["pad_size"]
    assert pad == 2 * g * meta["num_dn_group"]
    assert out["hs"][0].shape == (2, pad + 20, 64) and out["pred_logits"].shape == (2, 20, 6)
    known = meta["output_known_lbs_bboxes"]
    assert known["pred_logits"].shape == (2, pad, 6) and len(known["aux_outputs"]) == 2
    dn_part, match_part = split_dn(out["layer_boxes"][-1], meta)
    assert torch.equal(dn_part, known["pred_boxes"]) and torch.equal(match_part, out["pred_boxes"])
    loss = out["pred_logits"].sum() + known["pred_boxes"].sum() + out["interm_outputs"]["pred_boxes"].sum()
    loss.backward()
    assert model.label_enc.weight.grad is not None
    assert model.transformer.tgt_embed.weight.grad.abs().sum() > 0
    assert model.bbox_embed[0].layers[2].weight.grad.abs().sum() > 0
    # anchors are detached; the refined references returned (used by the next layer's
    # prediction = look-forward-twice) keep their graph
    assert not out["references"][0].requires_grad
    assert all(r.requires_grad for r in out["references"][1:])


def test_cdn_label_noise_draws_real_classes_with_a_larger_label_book(monkeypatch):
    # DINO: dn_labelbook_size only sizes label_enc; the flipped labels come from the num_classes
    import yopo.model.dino as dino_module

    seen = []
    monkeypatch.setattr(dino_module, "prepare_cdn", lambda *a, **kw: seen.append(a[5]) or prepare_cdn(*a, **kw))
    images, masks, targets = _batch()
    model = DINO(**{**SMALL, "dn_labelbook_size": 91}).train()
    assert model.label_enc.num_embeddings == 92
    model(images, masks, targets)
    assert seen == [6]


def test_cdn_queries_masks_and_noise():
    _, _, targets = _batch()
    label_enc = torch.nn.Embedding(7, 8)
    gen = torch.Generator().manual_seed(0)
    qlab, qbox, mask, meta = prepare_cdn(targets, 100, 0.5, 1.0, num_queries=5, num_classes=6, label_enc=label_enc, generator=gen)
    g, groups = 3, 200 // 6
    assert meta == {"pad_size": 2 * g * groups, "num_dn_group": groups, "single_pad": g}
    pad = meta["pad_size"]
    assert qlab.shape == (2, pad, 8) and qbox.shape == (2, pad, 4) and mask.shape == (pad + 5, pad + 5)
    # matching queries never see DN queries; DN queries see their own group only
    assert mask[pad:, :pad].all() and not mask[pad:, pad:].any() and not mask[:pad, pad:].any()
    grp = torch.arange(pad) // (2 * g)
    assert torch.equal(mask[:pad, :pad], grp[:, None] != grp[None, :])
    # image 1 has one GT: slots 1, 2 of every block are padding (zero label, box logit 0)
    blocks = qbox[1].view(2 * groups, g, 4)
    assert blocks[:, 1:].abs().sum() == 0 and qlab[1].view(2 * groups, g, 8)[:, 1:].abs().sum() == 0
    # positives stay within half a box side per corner, negatives move by [1, 2) half sides
    gt = targets[0]["boxes"]
    b0 = qbox[0].view(2 * groups, g, 4).sigmoid()

    def xyxy(b):
        return torch.cat([b[..., :2] - b[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2], -1)

    half = gt[:, 2:].repeat(1, 2) / 2
    dev = (xyxy(b0) - xyxy(gt)).abs() / half
    clamped = (xyxy(b0) <= 1e-3) | (xyxy(b0) >= 1 - 1e-3)
    assert (dev[0::2] < 1 + 1e-4).all()
    # (a negative corner can cross the opposite one; the degenerate box is clamped by
    # inverse_sigmoid as in the reference, so only most negatives are checked)
    proper = (b0[..., 2:] > 2e-3).all(-1, keepdim=True).expand_as(dev)
    neg_ok = (dev[1::2] >= 1 - 1e-4) | clamped[1::2] | ~proper[1::2]
    assert neg_ok.all() and proper[1::2].float().mean() > 0.3
    assert dev[1::2].mean() > 1.2 and dev[0::2].mean() < 0.7
    # label noise: about r/2 = 25 % of the labels are replaced
    idx = torch.cat([torch.arange(3)])
    lab_rows = label_enc.weight
    flat = qlab[0].view(2 * groups, g, 8)[:, idx]
    same = (flat - lab_rows[targets[0]["labels"]][None]).abs().sum(-1) < 1e-6
    assert 0.6 < same.float().mean() < 0.9
    # fixed DN assignment: positive of group k for GT j at k*2G + j
    q_idx, t_idx = dn_positive_indices([3, 1], meta)[1]
    assert q_idx.tolist() == [k * 6 for k in range(groups)] and t_idx.tolist() == [0] * groups


def test_cdn_without_boxes_uses_one_group():
    label_enc = torch.nn.Embedding(7, 8)
    t = [{"labels": torch.zeros(0, dtype=torch.long), "boxes": torch.zeros(0, 4)}]
    qlab, qbox, mask, meta = prepare_cdn(t, 100, 0.5, 1.0, 5, 6, label_enc)
    assert meta["pad_size"] == 0 and meta["num_dn_group"] == 1 and mask.shape == (5, 5) and not mask.any()


def test_image_pe_closed_form_idea_and_detrex():
    mask = torch.zeros(1, 3, 4, dtype=torch.bool)
    mask[0, :, 3] = True  # last column padded
    pe = PositionEmbeddingSine(4, 20.0, 20.0)(mask)
    assert pe.shape == (1, 8, 3, 4)
    y, x = 1, 2  # pixel (row 1, col 2): cumulative counts 2 and 3, valid extents 3 and 3
    yn, xn = 2 / (3 + 1e-6) * 2 * math.pi, 3 / (3 + 1e-6) * 2 * math.pi
    exp_y = [math.sin(yn), math.cos(yn), math.sin(yn / 20 ** 0.5), math.cos(yn / 20 ** 0.5)]
    exp_x = [math.sin(xn), math.cos(xn), math.sin(xn / 20 ** 0.5), math.cos(xn / 20 ** 0.5)]
    torch.testing.assert_close(pe[0, :, y, x], torch.tensor(exp_y + exp_x), rtol=0, atol=1e-5)
    det = PositionEmbeddingSine(4, 10000.0, 10000.0, offset=-0.5)(mask)
    yn = (2 - 0.5) / (3 + 1e-6) * 2 * math.pi
    torch.testing.assert_close(det[0, 2, y, x], torch.tensor(math.sin(yn / 100.0)), rtol=0, atol=1e-5)


def test_query_sine_embedding_order():
    box = torch.tensor([[0.1, 0.2, 0.3, 0.4]])
    emb = sine_embed_for_boxes(box, num_pos_feats=2)
    # (y, x, w, h), each (sin, cos) at frequency 1
    exp = [f(2 * math.pi * v) for v in (0.2, 0.1, 0.3, 0.4) for f in (math.sin, math.cos)]
    torch.testing.assert_close(emb[0], torch.tensor(exp), rtol=0, atol=1e-5)


def test_proposals_validity_and_padding():
    shapes = [(4, 4), (2, 2)]
    mask = torch.zeros(1, 20, dtype=torch.bool)
    mask[0, [3, 7, 11, 15]] = True  # last column of level 0 padded
    memory = torch.ones(1, 20, 3)
    out, props = encoder_output_proposals(memory, mask, shapes)
    assert torch.isinf(props[0, 3]).all() and out[0, 3].abs().sum() == 0
    # level 0, token (0, 0): centre (0.5/3, 0.5/4), wh 0.05 -> valid logits
    torch.testing.assert_close(props[0, 0].sigmoid(), torch.tensor([0.5 / 3, 0.5 / 4, 0.05, 0.05]))
    # level 1: wh = 0.1, token (1, 1) centre 0.75 -> valid
    assert torch.isfinite(props[0, 16 + 3]).all()
    torch.testing.assert_close(valid_ratio(mask[:, :16].view(1, 4, 4)), torch.tensor([[0.75, 1.0]]))


def test_from_params_and_no_cuda_in_sources():
    kw = dino_kwargs_from_params({"backbone": "resnet_tiny", "hidden_dim": 64, "num_queries": 30,
                                  "dn": {"enabled": False, "number": 100}, "pose_head": {"enabled": True}}, 6)
    assert kw["dn_number"] == 0 and kw["num_classes"] == 6 and "pose_head" not in kw
    assert DINO.from_params({"backbone": "resnet_tiny", "hidden_dim": 64, "nheads": 4, "dim_feedforward": 64,
                             "enc_layers": 1, "dec_layers": 1, "num_queries": 10}, num_classes=3).num_classes == 3
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[2] / "yopo" / "model"
    for name in ("dino.py", "denoising.py", "transformer.py", "deform_attn.py", "position.py"):
        text = (root / name).read_text()
        assert ".cuda(" not in text and "'cuda'" not in text and '"cuda"' not in text, name


def test_params_size_the_tiny_backbone_and_pick_its_levels():
    small = {"backbone": "resnet_tiny", "hidden_dim": 32, "nheads": 4, "dim_feedforward": 32, "enc_layers": 1,
             "dec_layers": 1, "num_queries": 10, "dn": {"enabled": False}}
    wide = DINO.from_params({**small, "resnet_tiny": {"layers": [2, 1, 1, 1], "widths": [8, 16, 32, 48], "stem_width": 8},
                             "return_interm_indices": [2, 3]}, num_classes=3)
    body = wide.backbone[0].body
    assert len(body.layer1) == 2 and body.layer4[0].conv1.out_channels == 48
    # 4 levels from 2 backbone stages: stride 16 and 32, then two stride-2 convolutions (64, 128)
    assert wide.backbone[0].strides == [16, 32] and len(wide.input_proj) == 4
    assert wide.input_proj[2][0].stride == (2, 2) and wide.input_proj[3][0].in_channels == 32
    out = wide.eval()(torch.rand(1, 3, 192, 256), torch.zeros(1, 192, 256, dtype=torch.bool))
    assert out["pred_boxes"].shape == (1, 10, 4)
    # without the section the shipped resnet_tiny sizes apply, and r50 ignores it
    plain = DINO.from_params(small, num_classes=3).backbone[0].body
    assert plain.layer4[0].conv1.out_channels == 128
    assert "backbone_options" not in dino_kwargs_from_params({"backbone": "r50", "resnet_tiny": {"layers": [1, 1, 1, 1]}})


def test_bad_inputs_are_named():
    model = DINO(**SMALL).eval()
    with pytest.raises(ValueError, match="masks"):
        model(torch.zeros(1, 3, 64, 64), torch.zeros(1, 32, 32, dtype=torch.bool))
    with pytest.raises(ValueError, match="num_queries"):
        model(torch.zeros(1, 3, 16, 16))


def test_bf16_autocast_forward_and_backward():
    images, masks, targets = _batch()
    torch.manual_seed(0)
    model = DINO(**SMALL).eval()
    with torch.no_grad():
        ref = model(images, masks)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = model(images, masks)
    mem, mem_ref = low["memory"]["memory"].float(), ref["memory"]["memory"]
    assert ((mem - mem_ref).abs().max() / mem_ref.abs().max()).item() < 0.05
    model.train()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(images, masks, targets)
    loss = out["pred_logits"].float().sum() + out["dn_meta"]["output_known_lbs_bboxes"]["pred_boxes"].float().sum()
    loss.backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
