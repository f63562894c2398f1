"""SetCriterion and its helpers, round 4 of mutation testing: the focal loss's alpha switch and
its numerics, the fallbacks for targets without ``depth`` / ``symmetric``, a batch without GT
boxes, build_criterion's wiring of params['loss'] and params['model'], and
num_boxes as the mean over the ranks."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from yopo.config import load_params
from yopo.geometry.rotations import random_rotation, rot_y
from yopo.train.losses import SetCriterion, build_criterion, sigmoid_focal_loss
from yopo.train.matcher import HungarianMatcher6D

W = {"cls": 1.0, "bbox": 5.0, "giou": 2.0, "center2d": 5.0, "depth": 50.0, "rot": 5.0, "scale": 5.0}
C = 4
POSE_KEYS = ("loss_center2d", "loss_depth", "loss_rot", "loss_scale")


def _target(rng, n, with_depth=True, with_symmetric=True):
    t = {
        "labels": torch.as_tensor(rng.integers(0, C, n)),
        "boxes": torch.as_tensor(np.concatenate([rng.uniform(0.3, 0.7, (n, 2)), rng.uniform(0.1, 0.3, (n, 2))], 1),
                                 dtype=torch.float32),
        "t": torch.as_tensor(np.concatenate([rng.uniform(-0.2, 0.2, (n, 2)), rng.uniform(0.5, 1.5, (n, 1))], 1),
                             dtype=torch.float32),
        "R": torch.as_tensor(random_rotation(rng, n), dtype=torch.float32).view(n, 3, 3),
        "size": torch.as_tensor(rng.uniform(0.05, 0.3, (n, 3)), dtype=torch.float32),
        "center2d": torch.as_tensor(rng.uniform(0.3, 0.7, (n, 2)), dtype=torch.float32),
    }
    if with_depth:
        t["depth"] = t["t"][:, 2].clone()
    if with_symmetric:
        t["symmetric"] = torch.zeros(n, dtype=torch.bool)
    return t


def _perfect(targets, q):
    """Outputs in which query j of image b is exactly GT j (its class's pose slice); other queries background."""
    b = len(targets)
    out = {
        "pred_logits": torch.full((b, q, C), -9.0),
        "pred_boxes": torch.full((b, q, 4), 0.5),
        "pred_center": torch.full((b, q, 2), 0.5),
        "pred_depth": torch.ones(b, q),
        "pred_trans": torch.zeros(b, q, 3),
        "pred_rot": torch.eye(3).repeat(b, q, C, 1, 1),
        "pred_size": torch.full((b, q, C, 3), 0.1),
    }
    for i, tg in enumerate(targets):
        for j in range(len(tg["labels"])):
            c = int(tg["labels"][j])
            out["pred_logits"][i, j, c] = 9.0
            out["pred_boxes"][i, j] = tg["boxes"][j]
            out["pred_center"][i, j] = tg["center2d"][j]
            out["pred_depth"][i, j] = tg["t"][j, 2]
            out["pred_trans"][i, j] = tg["t"][j]
            out["pred_rot"][i, j, c] = tg["R"][j]
            out["pred_size"][i, j, c] = tg["size"][j]
    return out


def _crit(**kw):
    # 2D-only matcher: query j stays matched to GT j whatever the pose errors
    return SetCriterion(C, HungarianMatcher6D(use_3d_costs=False), W, num_decoder_layers=kw.pop("layers", 1),
                        with_interm=kw.pop("interm", False), with_dn=kw.pop("dn", False), **kw)


def test_focal_alpha_zero_weighs_only_the_background_and_a_negative_alpha_turns_the_weighting_off():
    """alpha >= 0 weighs positives by alpha and negatives by 1 - alpha (alpha = 0 included: the
    positives then weigh nothing); alpha < 0 is no weighting at all (DINO's convention)."""
    logits = torch.randn(2, 5, 3, generator=torch.Generator().manual_seed(0))
    tgt = torch.zeros_like(logits)
    tgt[0, 1, 2] = tgt[1, 4, 0] = 1.0
    p = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, tgt, reduction="none")
    modulated = ce * (1 - (p * tgt + (1 - p) * (1 - tgt))) ** 2
    nb = 2.0
    assert torch.allclose(sigmoid_focal_loss(logits, tgt, nb, alpha=0.0), (modulated * (1 - tgt)).sum() / nb)
    assert torch.allclose(sigmoid_focal_loss(logits, tgt, nb, alpha=-1.0), modulated.sum() / nb)
    assert torch.allclose(sigmoid_focal_loss(logits, tgt, nb, alpha=1.0), (modulated * tgt).sum() / nb)


def test_focal_loss_stays_exact_for_saturated_logits():
    """The cross-entropy is taken from the logits (log-sum-exp), not from sigmoid(logits): a
    confidently wrong query at logit +-30, where sigmoid rounds to exactly 1 or 0 in float32, costs
    its true ~30 nats (softplus(30)), not the 100 of a clamped log(0)."""
    logits = torch.tensor([[[30.0, -30.0]]], requires_grad=True)
    tgt = torch.tensor([[[0.0, 1.0]]])  # both entries wrong with full confidence
    loss = sigmoid_focal_loss(logits, tgt, 1.0)
    # (1 - p_t)^2 = (1 - sigmoid(-30))^2 = 1 to float32 precision; alpha terms 0.75 + 0.25
    expected = 0.75 * F.softplus(torch.tensor(30.0)) + 0.25 * F.softplus(torch.tensor(30.0))
    assert math.isclose(float(loss.detach()), float(expected), rel_tol=1e-5)
    (g,) = torch.autograd.grad(loss, logits)
    assert torch.isfinite(g).all() and float(g.abs().max()) > 0.1  # a wrong confident logit is still pushed back


def test_targets_without_depth_or_symmetric_use_t_z_and_count_as_asymmetric():
    """Targets without a ``depth`` key are supervised with the z of ``t``; without ``symmetric``
    every object is asymmetric (a y-axis spin costs its angle)."""
    rng = np.random.default_rng(0)
    tg = [_target(rng, 2, with_depth=False, with_symmetric=False)]
    out = _perfect(tg, 4)
    out["pred_depth"][0, 0] = tg[0]["t"][0, 2] + 0.1  # 0.1 m too far
    out["pred_rot"][0, 1, int(tg[0]["labels"][1])] = tg[0]["R"][1] @ torch.as_tensor(rot_y(0.5), dtype=torch.float32)
    ld = _crit()(out, tg)
    nb = 2.0
    assert math.isclose(float(ld["loss_depth"]), 0.01 / nb, rel_tol=1e-3)
    assert math.isclose(float(ld["loss_rot"]), 0.5 / nb, abs_tol=2e-3)
    # the same targets with an explicit symmetric flag: the spin about y costs nothing
    tg_sym = [dict(tg[0], symmetric=torch.tensor([False, True]))]
    assert float(_crit()(out, tg_sym)["loss_rot"]) < 2e-3


def test_a_batch_without_boxes_gives_zero_terms_that_still_reach_every_head():
    """With no GT in the batch every box and pose term is 0 and still depends on its head's output
    (a zero gradient, not none): DDP without find_unused_parameters needs every parameter to get a
    gradient on every rank, and a rank whose images hold no objects must not drop out of the graph."""
    rng = np.random.default_rng(1)
    tg = [_target(rng, 0), _target(rng, 0)]
    leaves = {k: v.clone().requires_grad_(True) for k, v in _perfect(tg, 3).items()}
    ld = _crit()(leaves, tg)
    used = {"loss_bbox": "pred_boxes", "loss_giou": "pred_boxes", "loss_center2d": "pred_center",
            "loss_depth": "pred_depth", "loss_rot": "pred_rot", "loss_scale": "pred_size"}
    for key, leaf in used.items():
        assert float(ld[key].detach()) == 0.0, key
        (g,) = torch.autograd.grad(ld[key], [leaves[leaf]], retain_graph=True)
        assert torch.equal(g, torch.zeros_like(g)), key
    # the classification loss has every query as background, divided by num_boxes clamped to 1
    assert float(ld["loss_ce"].detach()) > 0 and math.isclose(
        float(ld["loss_ce"].detach()), float(sigmoid_focal_loss(leaves["pred_logits"].detach(), torch.zeros(2, 3, C), 1.0)), rel_tol=1e-6)


def test_build_criterion_reads_the_focal_parameters_interm_coef_and_the_dn_switch():
    params = load_params(variant="tiny", validate_variants=False,
                         overrides=["loss.focal_gamma=1.5", "loss.focal_alpha=0.3", "loss.interm_coef=0.5",
                                    "model.dn.enabled=false"])
    crit = build_criterion(params, C)
    assert (crit.focal_alpha, crit.focal_gamma) == (0.3, 1.5)
    wd = crit.weight_dict
    assert wd["loss_ce_interm"] == 0.5 and wd["loss_depth_interm"] == 25.0 and wd["loss_depth"] == 50.0
    assert not any("_dn" in k for k in wd)  # no DN queries: no DN stage, no zero-filled DN columns


def test_num_boxes_is_the_box_count_summed_over_the_ranks_and_divided_by_the_world_size(monkeypatch):
    """As DINO: every rank normalises by the mean box count over the ranks. Stand-in for a second
    rank holding 3 boxes while this one holds 1: num_boxes = (1 + 3) / 2 = 2."""
    import torch.distributed as dist

    reduced = []

    def all_reduce(t, *args, **kwargs):
        reduced.append(t.clone())
        t.add_(torch.full_like(t, 3.0))

    monkeypatch.setattr(dist, "is_available", lambda: True)
    monkeypatch.setattr(dist, "is_initialized", lambda: True)
    monkeypatch.setattr(dist, "all_reduce", all_reduce)
    monkeypatch.setattr(dist, "get_world_size", lambda *a, **k: 2)
    rng = np.random.default_rng(2)
    tg = [_target(rng, 1)]
    out = _perfect(tg, 3)
    out["pred_depth"][0, 0] += 0.1
    ld = _crit()(out, tg)
    assert [float(x) for x in reduced[0]] == [1.0]
    assert math.isclose(float(ld["loss_depth"]), 0.01 / 2.0, rel_tol=1e-3)
