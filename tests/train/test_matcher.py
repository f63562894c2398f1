"""6D-aware Hungarian matcher (issue 6 item 2/6)."""

from __future__ import annotations

import numpy as np
import torch

from yopo.config import load_params
from yopo.geometry.boxes import box_cxcywh_to_xyxy, generalized_box_iou
from yopo.geometry.rotations import geodesic_angle, random_rotation, rot_y
from yopo.train.matcher import HungarianMatcher6D, build_matcher, focal_class_cost, pairwise_rotation_cost


def _targets(rng, n, num_classes=6):
    return {
        "labels": torch.as_tensor(rng.integers(0, num_classes, n)),
        "boxes": torch.as_tensor(np.concatenate([rng.uniform(0.2, 0.8, (n, 2)), rng.uniform(0.05, 0.3, (n, 2))], 1), dtype=torch.float32),
        "t": torch.as_tensor(np.concatenate([rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0.5, 1.5, (n, 1))], 1), dtype=torch.float32),
        "R": torch.as_tensor(random_rotation(rng, n), dtype=torch.float32),
        "symmetric": torch.as_tensor(rng.uniform(size=n) < 0.5),
    }


def _outputs_from(targets, perm, q, num_classes=6, noise=0.01, rng=None, class_wise=True):
    """Predictions whose query perm[j] is a noisy copy of target j; other queries random."""
    rng = rng or np.random.default_rng(0)
    n = len(targets["labels"])
    logits = torch.full((1, q, num_classes), -4.0)
    boxes = torch.rand(1, q, 4) * 0.2 + 0.4
    t = torch.rand(1, q, 3) + torch.tensor([0.0, 0.0, 0.5])
    s = num_classes if class_wise else 1
    R = torch.as_tensor(random_rotation(rng, q * s), dtype=torch.float32).view(1, q, s, 3, 3)
    for j in range(n):
        i = perm[j]
        logits[0, i, targets["labels"][j]] = 3.0
        boxes[0, i] = targets["boxes"][j] + noise * torch.randn(4)
        t[0, i] = targets["t"][j] + noise * torch.randn(3)
        R[0, i, targets["labels"][j] if class_wise else 0] = targets["R"][j]
    return {"pred_logits": logits, "pred_boxes": boxes, "pred_trans": t, "pred_rot": R}


def test_recovers_planted_permutation():
    rng = np.random.default_rng(0)
    matcher = HungarianMatcher6D()
    for trial in range(5):
        n, q = 5, 12
        tg = _targets(rng, n)
        perm = rng.permutation(q)[:n]
        out = _outputs_from(tg, perm, q, rng=rng)
        (i, j), = matcher(out, [tg])
        assert dict(zip(j.tolist(), i.tolist())) == {k: int(perm[k]) for k in range(n)}
        # also with the 3D terms dropped, the 2D terms alone suffice here
        (i2, j2), = HungarianMatcher6D(use_3d_costs=False)(out, [tg])
        assert dict(zip(j2.tolist(), i2.tolist())) == {k: int(perm[k]) for k in range(n)}


def _tie_case():
    """Two GTs with the same class and box: the 2D costs of both assignments tie exactly.

    Query 0 carries GT 1's pose and query 1 GT 0's pose, so only the 3D terms can tell.
    """
    rng = np.random.default_rng(5)
    R = torch.as_tensor(random_rotation(rng, 2), dtype=torch.float32)
    tg = {
        "labels": torch.tensor([2, 2]),
        "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.3], [0.5, 0.5, 0.2, 0.3]]),
        "t": torch.tensor([[0.0, 0.0, 0.6], [0.05, 0.0, 1.4]]),
        "R": R,
        "symmetric": torch.tensor([False, False]),
    }
    out = {
        "pred_logits": torch.full((1, 2, 6), 1.0),
        "pred_boxes": torch.tensor([[[0.52, 0.49, 0.21, 0.28], [0.52, 0.49, 0.21, 0.28]]]),
        "pred_trans": tg["t"].flip(0)[None].clone(),
        "pred_rot": R.flip(0)[None, :, None].expand(1, 2, 6, 3, 3).clone(),
    }
    return out, tg


def test_mc_prefers_pose_consistent_assignment_when_2d_costs_tie():
    out, tg = _tie_case()
    c2d = HungarianMatcher6D(use_3d_costs=False).cost_matrix(out, 0, tg)
    assert torch.allclose(c2d, c2d[0, 0].expand(2, 2))  # all four 2D costs equal
    (i, j), = HungarianMatcher6D(use_3d_costs=True)(out, [tg])
    assert dict(zip(i.tolist(), j.tolist())) == {0: 1, 1: 0}
    # the 3D terms are exactly lambda_trans * ||dt|| + lambda_rot * angle
    c3d = HungarianMatcher6D().cost_matrix(out, 0, tg)
    dt = (out["pred_trans"][0, 0] - tg["t"][0]).norm()
    ang = geodesic_angle(out["pred_rot"][0, 0, 2], tg["R"][0])
    assert torch.allclose(c3d[0, 0] - c2d[0, 0], 5.0 * dt + 2.0 * ang, atol=1e-4)
    # pose-consistent pair: no 3D cost (up to the geodesic clamp, acos(1 - 1e-7) = 4.5e-4 rad)
    assert torch.allclose(c3d[0, 1], c2d[0, 1], atol=2e-3)


def test_cost_matrix_matches_formula_and_weights():
    rng = np.random.default_rng(1)
    tg = _targets(rng, 3)
    out = _outputs_from(tg, [0, 1, 2], 4, noise=0.1, rng=rng)
    m = HungarianMatcher6D(cost_class=1.5, cost_bbox=4.0, cost_giou=3.0, cost_trans=7.0, cost_rot=0.5)
    c = m.cost_matrix(out, 0, tg)
    prob = out["pred_logits"][0].sigmoid()
    lab = tg["labels"]
    a, g = 0.25, 2.0
    focal = a * (1 - prob[:, lab]) ** g * -(prob[:, lab] + 1e-8).log() - (1 - a) * prob[:, lab] ** g * -(1 - prob[:, lab] + 1e-8).log()
    l1 = (out["pred_boxes"][0][:, None] - tg["boxes"][None]).abs().sum(-1)
    giou = generalized_box_iou(box_cxcywh_to_xyxy(out["pred_boxes"][0]), box_cxcywh_to_xyxy(tg["boxes"]))
    dt = (out["pred_trans"][0][:, None] - tg["t"][None]).norm(dim=-1)
    rot = pairwise_rotation_cost(out["pred_rot"][0], tg["R"], lab, tg["symmetric"])
    expect = 1.5 * focal + 4.0 * l1 - 3.0 * giou + 7.0 * dt + 0.5 * rot
    assert torch.allclose(c, expect, atol=1e-4)
    assert torch.allclose(focal_class_cost(out["pred_logits"][0], lab), focal, atol=1e-6)


def test_rotation_cost_is_symmetry_aware_and_class_wise():
    rng = np.random.default_rng(2)
    R_gt = torch.as_tensor(random_rotation(rng, 2), dtype=torch.float32)
    spin = torch.as_tensor(rot_y(1.1), dtype=torch.float32)
    pred = torch.as_tensor(random_rotation(rng, 6), dtype=torch.float32).view(1, 6, 3, 3).repeat(2, 1, 1, 1)
    pred[0, 4] = R_gt[0] @ spin  # class 4 slice of query 0 = GT 0 turned about its y axis
    pred[1, 1] = R_gt[1]         # class 1 slice of query 1 = GT 1
    labels = torch.tensor([4, 1])
    c_sym = pairwise_rotation_cost(pred, R_gt, labels, torch.tensor([True, False]))
    assert float(c_sym[0, 0]) < 1e-3 and float(c_sym[1, 1]) < 1e-3
    c_asym = pairwise_rotation_cost(pred, R_gt, labels, torch.tensor([False, False]))
    assert abs(float(c_asym[0, 0]) - 1.1) < 1e-3
    # a slice of another class is not used
    labels_wrong = torch.tensor([3, 1])
    assert float(pairwise_rotation_cost(pred, R_gt, labels_wrong, torch.tensor([True, False]))[0, 0]) > 1e-2


def test_empty_targets_and_plain_dino_outputs():
    matcher = HungarianMatcher6D()
    out = {"pred_logits": torch.randn(2, 5, 6), "pred_boxes": torch.rand(2, 5, 4)}
    tg_empty = {"labels": torch.zeros(0, dtype=torch.long), "boxes": torch.zeros(0, 4)}
    tg = {"labels": torch.tensor([1]), "boxes": torch.tensor([[0.5, 0.5, 0.2, 0.2]])}
    res = matcher(out, [tg_empty, tg])  # no pose keys: 2D cost only, no t/R needed
    assert res[0][0].numel() == 0 and res[1][0].numel() == 1


def test_build_matcher_from_params():
    p = load_params(validate_variants=False)
    m = build_matcher(p)
    assert (m.cost_class, m.cost_bbox, m.cost_giou, m.cost_trans, m.cost_rot) == (2.0, 5.0, 2.0, 5.0, 2.0)
    assert m.use_3d_costs
    assert not build_matcher(load_params(variant="t4_r50_mc_off_rot5_depth5_scale5", validate_variants=False)).use_3d_costs


def test_stages_matched_together_equal_each_stage_alone():
    """match_stages stacks the stages of one query count per image; the assignment of every stage
    must be the one it gets alone, whatever the grouping."""
    rng = np.random.default_rng(5)
    m = HungarianMatcher6D()
    targets = []
    for n in (3, 0, 4):
        targets.append({
            "labels": torch.as_tensor(rng.integers(0, 6, n)),
            "boxes": torch.rand(n, 4) * 0.3 + 0.2,
            "t": torch.rand(n, 3) + torch.tensor([0.0, 0.0, 0.5]),
            "R": torch.as_tensor(random_rotation(rng, n), dtype=torch.float32) if n else torch.zeros(0, 3, 3),
            "symmetric": torch.as_tensor(rng.uniform(size=n) < 0.5),
        })

    def stage(q):
        return {"pred_logits": torch.randn(3, q, 6), "pred_boxes": torch.rand(3, q, 4) * 0.3 + 0.2,
                "pred_trans": torch.rand(3, q, 3) + torch.tensor([0.0, 0.0, 0.5]),
                "pred_rot": torch.as_tensor(random_rotation(rng, 3 * q * 6), dtype=torch.float32).view(3, q, 6, 3, 3)}

    stages = [stage(7), stage(7), stage(9), stage(7)]
    together = m.match_stages(stages, targets)
    for st, got in zip(stages, together):
        alone = m(st, targets)
        for (i1, j1), (i2, j2) in zip(got, alone):
            assert torch.equal(i1, i2) and torch.equal(j1, j2)
    assert [len(i) for i, _ in together[0]] == [3, 0, 4]
