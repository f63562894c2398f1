"""Matcher details the other tests leave open (mutation testing, round 4): the focal gamma
reaching the cost, targets without a ``symmetric`` flag, and the non-finite cost guard."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from yopo.config import load_params
from yopo.geometry.rotations import random_rotation, rot_y
from yopo.train.matcher import HungarianMatcher6D, build_matcher


def _one_pair(sym=None):
    """One query, one target: query = target turned by 1.1 rad about its own y axis, 3-4-0 cm off."""
    rng = np.random.default_rng(3)
    R = torch.as_tensor(random_rotation(rng, 1), dtype=torch.float32)
    spin = torch.as_tensor(rot_y(1.1), dtype=torch.float32)
    tg = {"labels": torch.tensor([2]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.3]]),
          "t": torch.tensor([[0.0, 0.0, 1.0]]), "R": R}
    if sym is not None:
        tg["symmetric"] = torch.tensor([sym])
    out = {"pred_logits": torch.full((1, 1, 6), 0.5), "pred_boxes": tg["boxes"][None].clone(),
           "pred_trans": torch.tensor([[[0.03, 0.04, 1.0]]]),
           "pred_rot": (R[0] @ spin).expand(1, 1, 6, 3, 3).clone()}
    return out, tg


def test_a_target_without_symmetric_flag_is_asymmetric():
    def cost(matcher, sym):
        out, tg = _one_pair(sym)
        return matcher.cost_matrix(out, 0, tg)

    m = HungarianMatcher6D()
    c2d = cost(HungarianMatcher6D(use_3d_costs=False), None)
    none, asym, sym = cost(m, None), cost(m, False), cost(m, True)
    assert torch.allclose(none, asym)
    # 3D part: lambda_trans * 0.05 m + lambda_rot * 1.1 rad (full geodesic: the turn about y counts)
    assert float(none[0, 0] - c2d[0, 0]) == pytest.approx(5.0 * 0.05 + 2.0 * 1.1, abs=1e-3)
    assert float(sym[0, 0] - c2d[0, 0]) == pytest.approx(5.0 * 0.05, abs=2e-3)  # symmetric: the y axes agree


def test_focal_gamma_reaches_the_class_cost():
    logits = torch.tensor([[[-1.0, 0.3, 2.0], [0.5, -2.0, 1.0]]])
    tg = {"labels": torch.tensor([2, 0]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.2]] * 2)}
    out = {"pred_logits": logits, "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.2]] * 2])}
    a, g = 0.3, 1.0
    m = HungarianMatcher6D(cost_class=1.0, cost_bbox=0.0, cost_giou=0.0, focal_alpha=a, focal_gamma=g)
    p = logits[0].sigmoid()[:, [2, 0]]
    expect = a * (1 - p) ** g * -(p + 1e-8).log() - (1 - a) * p ** g * -(1 - p + 1e-8).log()
    assert torch.allclose(m.cost_matrix(out, 0, tg), expect, atol=1e-6)


def test_build_matcher_takes_the_focal_gamma_of_the_loss_section():
    p = load_params(validate_variants=False)
    p["loss"]["focal_gamma"] = 1.5
    assert build_matcher(p).focal_gamma == 1.5
    p.pop("loss")
    assert build_matcher(p).focal_gamma == 2.0


def test_non_finite_predictions_stop_with_the_image_index():
    out = {"pred_logits": torch.randn(2, 4, 6), "pred_boxes": torch.rand(2, 4, 4) * 0.3 + 0.2}
    out["pred_boxes"][1, 2, 0] = float("nan")
    tg = {"labels": torch.tensor([1]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.2]])}
    with pytest.raises(FloatingPointError, match="non-finite cost for image 1"):
        HungarianMatcher6D()(out, [tg, tg])
    out["pred_boxes"][1, 2, 0] = 0.4
    out["pred_boxes"][0, 0, 2] = float("inf")
    with pytest.raises(FloatingPointError, match="non-finite cost for image 0"):
        HungarianMatcher6D()(out, [tg, tg])


def test_indices_come_sorted_by_prediction_with_the_planted_pairs():
    # forward's contract: (prediction indices, target indices) sorted by prediction
    rng = np.random.default_rng(7)
    n, q = 4, 9
    perm = [7, 2, 5, 0]  # target j is planted at query perm[j]
    tg = {"labels": torch.tensor([0, 3, 1, 5]),
          "boxes": torch.tensor([[0.2, 0.3, 0.1, 0.1], [0.7, 0.3, 0.2, 0.1], [0.4, 0.7, 0.1, 0.2], [0.8, 0.8, 0.1, 0.1]]),
          "t": torch.tensor([[0.0, 0.0, 0.7], [0.1, 0.0, 0.9], [-0.1, 0.1, 1.1], [0.2, -0.1, 1.3]]),
          "R": torch.as_tensor(random_rotation(rng, n), dtype=torch.float32), "symmetric": torch.zeros(n, dtype=torch.bool)}
    logits = torch.full((1, q, 6), -4.0)
    boxes = torch.full((1, q, 4), 0.5)
    t = torch.zeros(1, q, 3) + torch.tensor([0.0, 0.0, 3.0])
    R = torch.eye(3).expand(1, q, 6, 3, 3).clone()
    for j, i in enumerate(perm):
        logits[0, i, tg["labels"][j]] = 3.0
        boxes[0, i], t[0, i], R[0, i, tg["labels"][j]] = tg["boxes"][j], tg["t"][j], tg["R"][j]
    (i, j), = HungarianMatcher6D()({"pred_logits": logits, "pred_boxes": boxes, "pred_trans": t, "pred_rot": R}, [tg])
    assert i.tolist() == [0, 2, 5, 7] and j.tolist() == [3, 1, 2, 0]
    assert i.dtype == j.dtype == torch.int64
