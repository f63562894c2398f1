"""SetCriterion (issue 6 item 3/6): terms, stages, normalisation, weights, DN."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from yopo.config import load_params
from yopo.geometry.rotations import random_rotation, rot_y
from yopo.model.denoising import dn_positive_indices
from yopo.train.losses import (
    SetCriterion,
    accumulation_weights,
    build_criterion,
    sigmoid_focal_loss,
    split_by_stage,
    total_loss,
)
from yopo.train.matcher import HungarianMatcher6D

W = {"cls": 1.0, "bbox": 5.0, "giou": 2.0, "center2d": 5.0, "depth": 50.0, "rot": 5.0, "scale": 5.0}
C = 6


def _targets(rng, n):
    return {
        "labels": torch.as_tensor(rng.integers(0, C, n)),
        "boxes": torch.as_tensor(np.concatenate([rng.uniform(0.3, 0.7, (n, 2)), rng.uniform(0.1, 0.3, (n, 2))], 1), dtype=torch.float32),
        "t": torch.as_tensor(np.concatenate([rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.5, (n, 1))], 1), dtype=torch.float32),
        "R": torch.as_tensor(random_rotation(rng, n), dtype=torch.float32),
        "size": torch.as_tensor(rng.uniform(0.05, 0.3, (n, 3)), dtype=torch.float32),
        "center2d": torch.as_tensor(rng.uniform(0.3, 0.7, (n, 2)), dtype=torch.float32),
        "depth": torch.as_tensor(rng.uniform(0.5, 1.5, n), dtype=torch.float32),
        "symmetric": torch.as_tensor(rng.uniform(size=n) < 0.5),
    }


def _perfect_stage(targets, q, rng, s=C):
    """Outputs in which query j of image b is exactly target j (pose slices of its class)."""
    b = len(targets)
    out = {
        "pred_logits": torch.full((b, q, C), -9.0),
        "pred_boxes": torch.rand(b, q, 4) * 0.1 + 0.45,
        "pred_center": torch.rand(b, q, 2),
        "pred_depth": torch.rand(b, q),
        "pred_trans": torch.rand(b, q, 3),
        "pred_rot": torch.as_tensor(random_rotation(rng, b * q * s), dtype=torch.float32).view(b, q, s, 3, 3),
        "pred_size": torch.rand(b, q, s, 3),
    }
    for i, tg in enumerate(targets):
        for j in range(len(tg["labels"])):
            c = int(tg["labels"][j])
            sl = c if s > 1 else 0
            out["pred_logits"][i, j, c] = 9.0
            out["pred_boxes"][i, j] = tg["boxes"][j]
            out["pred_center"][i, j] = tg["center2d"][j]
            out["pred_depth"][i, j] = tg["depth"][j]
            out["pred_trans"][i, j] = tg["t"][j]
            out["pred_rot"][i, j, sl] = tg["R"][j]
            out["pred_size"][i, j, sl] = tg["size"][j]
    return out


def _crit(**kw):
    return SetCriterion(C, HungarianMatcher6D(), W, num_decoder_layers=kw.pop("layers", 1), with_interm=kw.pop("interm", False),
                        with_dn=kw.pop("dn", False), **kw)


def test_perfect_predictions_give_zero_regression_losses():
    rng = np.random.default_rng(0)
    tg = [_targets(rng, 3), _targets(rng, 2)]
    out = _perfect_stage(tg, 8, rng)
    ld = _crit()(out, tg)
    for k in ("loss_bbox", "loss_giou", "loss_center2d", "loss_depth", "loss_scale"):
        assert float(ld[k]) < 1e-5, k
    assert float(ld["loss_rot"]) < 1e-3  # geodesic clamp: acos(1 - 1e-7)
    assert float(ld["loss_ce"]) < 1e-4


def test_pose_terms_match_definitions_and_cw_uses_gt_slice():
    rng = np.random.default_rng(1)
    tg = [_targets(rng, 2)]
    tg[0]["symmetric"] = torch.tensor([False, True])
    out = _perfect_stage(tg, 4, rng)
    spin = torch.as_tensor(rot_y(0.5), dtype=torch.float32)
    c0, c1 = int(tg[0]["labels"][0]), int(tg[0]["labels"][1])
    out["pred_rot"][0, 0, c0] = tg[0]["R"][0] @ spin   # asymmetric: costs 0.5 rad
    out["pred_rot"][0, 1, c1] = tg[0]["R"][1] @ spin   # symmetric about y: costs nothing
    out["pred_depth"][0, 0] += 0.1
    out["pred_size"][0, 1, c1] += torch.tensor([0.1, 0.0, -0.2])
    out["pred_center"][0, 0] += torch.tensor([0.01, -0.02])
    # other classes' slices are arbitrary: they must not matter
    for c in range(C):
        if c != c0:
            out["pred_size"][0, 0, c] += 5.0
    # the matcher must still match query j to GT j: use a 2D-only matcher
    crit = SetCriterion(C, HungarianMatcher6D(use_3d_costs=False), W, num_decoder_layers=1, with_interm=False, with_dn=False)
    ld = crit(out, tg)
    nb = 2.0
    assert math.isclose(float(ld["loss_rot"]), (0.5 + 4.5e-4) / nb, rel_tol=0, abs_tol=2e-3)
    assert math.isclose(float(ld["loss_depth"]), 0.01 / nb, rel_tol=1e-3)
    assert math.isclose(float(ld["loss_scale"]), 0.05 / nb, rel_tol=1e-3)
    assert math.isclose(float(ld["loss_center2d"]), 0.03 / nb, rel_tol=1e-3)
    # class-agnostic head: a single slice
    out_ca = _perfect_stage(tg, 4, rng, s=1)
    ld_ca = crit(out_ca, tg)
    assert float(ld_ca["loss_scale"]) < 1e-6


def test_accumulation_weights_turn_micro_batches_into_the_big_batch():
    rng = np.random.default_rng(3)
    tg = [_targets(rng, 1), _targets(rng, 5)]
    out = _perfect_stage(tg, 8, rng)
    out["pred_boxes"] = out["pred_boxes"] + 0.02 * torch.rand_like(out["pred_boxes"])
    out["pred_depth"] = out["pred_depth"] + 0.1 * torch.rand_like(out["pred_depth"])
    out["pred_logits"] = out["pred_logits"] + torch.randn_like(out["pred_logits"])
    leaves = {k: v.clone().requires_grad_(True) for k, v in out.items()}
    crit = _crit()

    def grads(*micro_batches_and_weights):
        total = sum(w * total_loss(crit({k: v[idx] for k, v in leaves.items()}, [tg[i] for i in idx]), crit.weight_dict)
                    for idx, w in micro_batches_and_weights)
        return torch.cat([g.reshape(-1) for g in torch.autograd.grad(total, list(leaves.values()), allow_unused=True)
                          if g is not None])

    big = grads(([0, 1], 1.0))
    weights = accumulation_weights([[tg[0]], [tg[1]]], "cpu")
    assert weights == pytest.approx([1 / 6, 5 / 6], abs=1e-12)
    assert torch.allclose(grads(([0], weights[0]), ([1], weights[1])), big, rtol=1e-5, atol=1e-6)
    # the mean of the two micro-batches weighs the lone box of image 0 five times as much
    assert not torch.allclose(grads(([0], 0.5), ([1], 0.5)), big, rtol=1e-3, atol=1e-4)
    # num_boxes is at least 1 per batch, as DINO's: images without boxes keep their classification loss
    empty = {k: v[:0] for k, v in tg[0].items()}
    assert accumulation_weights([[empty], [empty]], "cpu") == [1.0, 1.0]
    assert accumulation_weights([[empty], [tg[1]]], "cpu") == pytest.approx([1 / 5, 1.0])
    assert accumulation_weights([[tg[0], tg[1]]], "cpu") == [1.0]


def test_normalised_by_num_boxes():
    rng = np.random.default_rng(2)
    tg = [_targets(rng, 3)]
    out = _perfect_stage(tg, 6, rng)
    out["pred_boxes"][0, :3] += 0.02
    out["pred_depth"][0, :3] += 0.1
    ld1 = _crit()(out, tg)
    out2 = {k: torch.cat([v, v]) for k, v in out.items()}
    ld2 = _crit()(out2, tg + tg)  # twice the same image: per-box normalisation keeps every term
    for k in ld1:
        assert torch.allclose(ld1[k], ld2[k], rtol=1e-5, atol=1e-7), k


def test_focal_loss_matches_dino_normalisation():
    logits = torch.randn(2, 7, 5)
    tgt = torch.zeros_like(logits)
    tgt[0, 1, 2] = tgt[1, 3, 0] = 1.0
    prob = logits.sigmoid()
    ce = torch.nn.functional.binary_cross_entropy_with_logits(logits, tgt, reduction="none")
    p_t = prob * tgt + (1 - prob) * (1 - tgt)
    loss = (0.25 * tgt + 0.75 * (1 - tgt)) * ce * (1 - p_t) ** 2
    dino = loss.mean(1).sum() / 2.0 * 7  # DINO: .mean(1).sum() / num_boxes * num_queries
    assert torch.allclose(sigmoid_focal_loss(logits, tgt, 2.0), dino)


def test_weight_dict_stages_and_total_loss():
    p = load_params(variant="tiny", validate_variants=False)
    crit = build_criterion(p, C)
    L = p["model"]["dec_layers"]
    wd = crit.weight_dict
    terms = ["loss_ce", "loss_bbox", "loss_giou", "loss_center2d", "loss_depth", "loss_rot", "loss_scale"]
    for t in terms:
        assert t in wd and f"{t}_interm" in wd and f"{t}_dn" in wd
        for i in range(L - 1):
            assert f"{t}_{i}" in wd and f"{t}_dn_{i}" in wd
    assert f"loss_ce_{L - 1}" not in wd
    assert wd["loss_depth"] == 50.0 and wd["loss_scale"] == 5.0 and wd["loss_rot"] == 5.0 and wd["loss_center2d"] == 5.0
    assert wd["loss_ce"] == 1.0 and wd["loss_bbox"] == 5.0 and wd["loss_giou"] == 2.0
    p2 = load_params(variant="tiny", validate_variants=False)
    p2["model"]["pose_head"]["dn_pose_loss"] = False
    wd2 = build_criterion(p2, C).weight_dict
    assert "loss_rot_dn" not in wd2 and "loss_ce_dn" in wd2 and "loss_rot_interm" in wd2
    p3 = load_params(variant="tiny", validate_variants=False)
    p3["model"]["pose_head"]["enabled"] = False
    assert not any("rot" in k for k in build_criterion(p3, C).weight_dict)
    ld = {k: torch.tensor(float(i)) for i, k in enumerate(wd)}
    ld["not_weighted"] = torch.tensor(100.0)
    assert torch.isclose(total_loss(ld, wd), torch.tensor(sum(float(i) * wd[k] for i, k in enumerate(wd))))
    with pytest.raises(KeyError):
        total_loss({"x": torch.tensor(1.0)}, wd)


def test_all_stages_and_dn_fixed_assignment():
    rng = np.random.default_rng(3)
    tg = [_targets(rng, 2), _targets(rng, 1)]
    q = 5
    main = _perfect_stage(tg, q, rng)
    aux = _perfect_stage(tg, q, rng)
    interm = _perfect_stage(tg, q, rng)
    groups, g_max = 3, 2
    dn_meta = {"pad_size": 2 * g_max * groups, "num_dn_group": groups, "single_pad": g_max}
    # DN part: positive query g*2G + j is GT j, perfect; negatives/padding are background
    dn = _perfect_stage(tg, dn_meta["pad_size"], rng)
    dn["pred_logits"].fill_(-9.0)
    idx = dn_positive_indices([2, 1], dn_meta)
    for b, (qi, gj) in enumerate(idx):
        for a, j in zip(qi.tolist(), gj.tolist()):
            c = int(tg[b]["labels"][j])
            dn["pred_logits"][b, a, c] = 9.0
            for key, src in (("pred_boxes", "boxes"), ("pred_center", "center2d"), ("pred_depth", "depth"), ("pred_trans", "t")):
                dn[key][b, a] = tg[b][src][j]
            dn["pred_rot"][b, a, c] = tg[b]["R"][j]
            dn["pred_size"][b, a, c] = tg[b]["size"][j]
    dn_aux = {k: v.clone() for k, v in dn.items()}
    dn_aux["pred_depth"] = dn_aux["pred_depth"] + 0.2  # every query off by 0.2 m
    dn["aux_outputs"] = [dn_aux]
    dn_meta["output_known_lbs_bboxes"] = dn
    out = dict(main, aux_outputs=[aux], interm_outputs=interm, dn_meta=dn_meta)
    crit = SetCriterion(C, HungarianMatcher6D(), W, num_decoder_layers=2, with_interm=True, with_dn=True)
    ld = crit(out, tg)
    assert set(crit.weight_dict) <= set(ld)
    for suffix in ("", "_0", "_interm", "_dn"):
        assert float(ld["loss_depth" + suffix]) < 1e-8, suffix
        assert float(ld["loss_ce" + suffix]) < 1e-3, suffix
    # DN normaliser = num_boxes * groups: 3 GT x 3 groups positives, each 0.04 -> 9 * 0.04 / (3 * 3)
    assert math.isclose(float(ld["loss_depth_dn_0"]), 0.04, rel_tol=1e-4)
    stages = split_by_stage(ld)
    assert set(stages) == {"final", "aux_0", "interm", "dn", "dn_0"}
    assert set(stages["final"]) == {"loss_ce", "loss_bbox", "loss_giou", "loss_center2d", "loss_depth", "loss_rot", "loss_scale"}
    # dn_pose_loss off: DN queries get detection terms only
    crit2 = SetCriterion(C, HungarianMatcher6D(), W, num_decoder_layers=2, dn_pose_loss=False)
    ld2 = crit2(out, tg)
    assert float(ld2["loss_ce_dn"]) < 1e-3 and "loss_depth_dn_0" not in crit2.weight_dict


def test_no_dn_in_batch_fills_zeros_and_empty_images():
    rng = np.random.default_rng(4)
    tg = [_targets(rng, 0), _targets(rng, 2)]
    out = _perfect_stage(tg, 4, rng)
    out["dn_meta"] = None
    crit = SetCriterion(C, HungarianMatcher6D(), W, num_decoder_layers=1, with_interm=False, with_dn=True)
    ld = crit(out, tg)
    assert float(ld["loss_rot_dn"]) == 0.0 and float(ld["loss_bbox"]) < 1e-5
    tg_none = [_targets(rng, 0)]
    out_none = _perfect_stage(tg_none, 4, rng)
    ld0 = crit(out_none, tg_none)
    assert all(torch.isfinite(v) for v in ld0.values())


def _reference_stage_terms(stage, targets, indices, norm, alpha=0.25, gamma=2.0):
    """One stage's terms written out pair by pair, independently of SetCriterion's batching."""
    from yopo.geometry.boxes import box_cxcywh_to_xyxy, elementwise_generalized_box_iou
    from yopo.geometry.rotations import symmetric_geodesic_angle

    onehot = torch.zeros_like(stage["pred_logits"])
    sums = dict.fromkeys(["loss_bbox", "loss_giou", "loss_center2d", "loss_depth", "loss_rot", "loss_scale"], 0.0)
    for b, (src, tgt) in enumerate(indices):
        tg = targets[b]
        for q, j in zip(src.tolist(), tgt.tolist()):
            c = int(tg["labels"][j])
            onehot[b, q, c] = 1.0
            pb, gb = stage["pred_boxes"][b, q], tg["boxes"][j]
            sums["loss_bbox"] += float((pb - gb).abs().sum())
            sums["loss_giou"] += 1 - float(elementwise_generalized_box_iou(box_cxcywh_to_xyxy(pb[None]), box_cxcywh_to_xyxy(gb[None]))[0])
            sums["loss_center2d"] += float((stage["pred_center"][b, q] - tg["center2d"][j]).abs().sum())
            sums["loss_depth"] += float((stage["pred_depth"][b, q] - tg["depth"][j]) ** 2)
            R = stage["pred_rot"][b, q, c]
            sums["loss_rot"] += float(symmetric_geodesic_angle(R[None], tg["R"][j][None], tg["symmetric"][j][None])[0])
            sums["loss_scale"] += float(((stage["pred_size"][b, q, c] - tg["size"][j]) ** 2).sum())
    out = {k: v / norm for k, v in sums.items()}
    out["loss_ce"] = float(sigmoid_focal_loss(stage["pred_logits"], onehot, norm, alpha, gamma))
    return out


def test_stages_computed_together_equal_each_stage_alone():
    """SetCriterion stacks the stages that share a query count and computes every term once over
    all their matched pairs; each stage's terms must equal a pair-by-pair computation of that
    stage alone, with its own matching (final, aux, interm) or the fixed DN assignment."""
    rng = np.random.default_rng(7)
    tg = [_targets(rng, 3), _targets(rng, 0), _targets(rng, 2)]

    def noisy(q):
        st = _perfect_stage(tg, q, rng)
        for k in ("pred_boxes", "pred_center", "pred_depth", "pred_size"):
            st[k] = st[k] + 0.05 * torch.rand_like(st[k])
        st["pred_logits"] = st["pred_logits"] + torch.randn_like(st["pred_logits"])
        st["pred_rot"] = torch.as_tensor(random_rotation(rng, st["pred_rot"][..., 0, 0].numel()), dtype=torch.float32).view_as(st["pred_rot"])
        return st

    q = 6
    main, aux0, aux1, interm = noisy(q), noisy(q), noisy(q), noisy(q + 2)  # interm: another query count
    groups, g_max = 2, 3
    dn_meta = {"pad_size": 2 * g_max * groups, "num_dn_group": groups, "single_pad": g_max}
    dn, dn_aux0, dn_aux1 = noisy(dn_meta["pad_size"]), noisy(dn_meta["pad_size"]), noisy(dn_meta["pad_size"])
    dn_meta["output_known_lbs_bboxes"] = dict(dn, aux_outputs=[dn_aux0, dn_aux1])
    out = dict(main, aux_outputs=[aux0, aux1], interm_outputs=interm, dn_meta=dn_meta)
    crit = SetCriterion(C, HungarianMatcher6D(), W, num_decoder_layers=3, with_interm=True, with_dn=True)
    ld = crit(out, tg)
    nb = 5.0
    dn_idx = dn_positive_indices([3, 0, 2], dn_meta)
    cases = [(main, "", None), (aux0, "_0", None), (aux1, "_1", None), (interm, "_interm", None),
             (dn, "_dn", dn_idx), (dn_aux0, "_dn_0", dn_idx), (dn_aux1, "_dn_1", dn_idx)]
    for stage, suffix, idx in cases:
        indices = idx if idx is not None else crit.matcher(stage, tg)
        ref = _reference_stage_terms(stage, tg, indices, nb * (groups if idx is not None else 1))
        for k, v in ref.items():
            assert math.isclose(float(ld[k + suffix]), v, rel_tol=1e-5, abs_tol=1e-6), k + suffix
