"""Error analysis (yopo.evaluation.diagnostics) on hand-worked records."""

from __future__ import annotations

import numpy as np
import pytest
from eval_builders import record, roty, rotz

from yopo.evaluation import evaluate
from yopo.evaluation.diagnostics import (
    box_iou_2d,
    class_mean_size_depth,
    depth_error_sources,
    error_breakdown,
    label_detections,
    pose_errors_of_detections,
    substitute_ground_truth,
)

I3 = np.eye(3)
SIZE = (0.1, 0.2, 0.1)


def with_boxes(rec, pred_boxes, gt_boxes):
    rec["pred_boxes"] = np.asarray(pred_boxes, dtype=float).reshape(-1, 4)
    rec["gt_boxes"] = np.asarray(gt_boxes, dtype=float).reshape(-1, 4)
    return rec


def test_box_iou_closed_form():
    iou = box_iou_2d([[0, 0, 2, 2], [5, 5, 6, 6]], [[1, 1, 3, 3], [0, 0, 2, 2], [0, 0, 0, 0]])
    assert np.allclose(iou, [[1 / 7, 1, 0], [0, 0, 0]])


def scene():
    """GT A: camera (3) at [0,0,10,10]; GT B: mug (6) at [20,20,30,30]; six predictions of known kinds."""
    gt = [(3, I3, (0, 0, 1.0), SIZE), (6, I3, (0.2, 0, 1.0), SIZE)]
    pred = [(3, 0.9, I3, (0, 0, 1.0), SIZE),      # on A, right class          -> tp
            (3, 0.8, I3, (0, 0, 1.0), SIZE),      # on A again                 -> dup
            (3, 0.7, I3, (0.2, 0, 1.0), SIZE),    # on B, camera               -> wrong_class
            (6, 0.6, I3, (0.2, 0, 1.0), SIZE),    # on B (IoU 0.6), mug        -> tp
            (3, 0.5, I3, (0, 0, 1.0), SIZE),      # a sliver of A (IoU 0.3)    -> loc
            (6, 0.4, I3, (1.0, 1.0, 1.0), SIZE)]  # nowhere                    -> background
    boxes = [[0, 0, 10, 10], [0, 1, 10, 10], [20, 20, 30, 30], [20, 20, 26, 30], [0, 0, 10, 3], [50, 50, 60, 60]]
    return with_boxes(record(gt, pred), boxes, [[0, 0, 10, 10], [20, 20, 30, 30]])


def test_each_prediction_gets_its_worked_label():
    kinds = [k for _, k in label_detections(scene())]
    assert kinds == ["tp", "dup", "wrong_class", "tp", "loc", "background"]


def test_labels_follow_the_score_order_not_the_array_order():
    rec = scene()
    rec["pred_scores"] = rec["pred_scores"][::-1].copy()  # the background box now scores highest
    out = label_detections(rec)
    assert [s for s, _ in out] == sorted((s for s, _ in out), reverse=True)
    # the shifted camera box on A (0.5) now outranks the exact one (0.4): it takes A, the exact one is the dup
    assert [k for _, k in out] == ["background", "loc", "tp", "wrong_class", "tp", "dup"]


def test_breakdown_counts_the_top_k_pooled_over_images():
    empty = with_boxes(record([(1, I3, (0, 0, 1), SIZE)], []), np.zeros((0, 4)), [[0, 0, 5, 5]])
    out = error_breakdown([scene(), empty], top_factors=(1.0, 4.0))
    assert out["n_gt"] == 3 and out["n_pred"] == 6 and np.isclose(out["recall"], 2 / 3)
    top3, all6 = out["top"]
    assert top3["k"] == 3 and (top3["tp"], top3["dup"], top3["wrong_class"]) == (1, 1, 1) and top3["min_score"] == 0.7
    assert all6["k"] == 6 and (all6["tp"], all6["loc"], all6["background"]) == (2, 1, 1)


def test_missing_boxes_are_named():
    rec = scene()
    del rec["gt_boxes"]
    with pytest.raises(ValueError, match="gt_boxes"):
        label_detections(rec)


def test_substitution_replaces_only_overlapping_predictions_and_only_the_named_parts():
    gt_t = np.array([0.1, -0.05, 0.8])
    rec = record([(3, rotz(30), gt_t, SIZE)],
                 [(3, 0.9, I3, (0.2, 0.0, 1.0), (0.3, 0.3, 0.3)), (3, 0.5, I3, (0.5, 0.5, 2.0), (0.3, 0.3, 0.3))])
    rec = with_boxes(rec, [[0, 0, 10, 10], [40, 40, 50, 50]], [[0, 0, 10, 11]])
    z = substitute_ground_truth([rec], ["z"])[0]
    assert np.allclose(z["pred_t"][0], np.array([0.2, 0.0, 1.0]) * 0.8)  # along its ray to GT depth
    assert np.allclose(z["pred_t"][1], [0.5, 0.5, 2.0]) and np.allclose(z["pred_R"], rec["pred_R"])
    uv = substitute_ground_truth([rec], ["uv"])[0]
    assert np.allclose(uv["pred_t"][0], gt_t / 0.8 * 1.0)  # onto the GT ray at the predicted depth
    full = substitute_ground_truth([rec], ["z", "uv", "rot", "size"])[0]
    assert np.allclose(full["pred_t"][0], gt_t) and np.allclose(full["pred_R"][0], rotz(30))
    assert np.allclose(full["pred_size"][0], SIZE) and np.allclose(full["pred_size"][1], 0.3)
    assert np.allclose(rec["pred_t"][0], [0.2, 0.0, 1.0])  # the input is not modified
    # the top-scored prediction is now exact: every metric is 100 (the other one is below it)
    m = evaluate([full], "nocs")["mean"]
    assert m["IoU50"] == pytest.approx(100.0) and m["5deg5cm"] == pytest.approx(100.0)
    with pytest.raises(ValueError, match="unknown pose component"):
        substitute_ground_truth([rec], ["depth"])


def test_pose_errors_use_the_symmetry_rule_and_the_best_scored_detection():
    # bottle (1, symmetric) turned 40 deg about y: no rotation error; camera (3) 30 deg about z: 30 deg
    gt = [(1, I3, (0, 0, 1.0), SIZE), (3, I3, (0.3, 0, 1.0), SIZE)]
    pred = [(1, 0.9, roty(40), (0, 0, 1.1), SIZE),
            (3, 0.8, rotz(30), (0.3, 0, 0.95), (0.12, 0.2, 0.1)),
            (3, 0.3, I3, (0.3, 0, 1.0), SIZE)]  # lower-scored exact copy: not the one measured
    rec = with_boxes(record(gt, pred), [[0, 0, 10, 10], [20, 0, 30, 10], [20, 0, 30, 10]],
                     [[0, 0, 10, 10], [20, 0, 30, 10]])
    e = pose_errors_of_detections([rec], focal_px=100.0)
    assert int(e["found"]) == 2 and int(e["n_gt"]) == 2 and list(e["class_id"]) == [1, 3]
    assert np.allclose(e["rot_deg"], [0.0, 30.0], atol=1e-5)
    assert np.allclose(e["z"], [0.1, -0.05])
    assert np.allclose(e["uv"], [0.0, 100 * abs(0.3 / 0.95 - 0.3)])
    assert np.allclose(e["size_rel"], [0.0, 0.2 / 3])
    assert np.allclose(e["z_gt"], [1.0, 1.0]) and np.allclose(e["box_scale"], [0.0, 0.0])
    assert np.allclose(e["size_scale"], [0.0, np.linalg.norm([0.12, 0.2, 0.1]) / np.linalg.norm(SIZE) - 1])


def test_depth_that_follows_the_box_is_fully_explained_by_the_box_error():
    # four cans (4) at 1 m whose predicted boxes are k x the GT's side and whose depth is 1 / k:
    # apparent size read exactly
    ks = (0.8, 0.9, 1.1, 1.25)
    gt = [(4, I3, (0.3 * i, 0, 1.0), SIZE) for i in range(4)]
    pred = [(4, 0.9, I3, (0.3 * i / k, 0, 1.0 / k), SIZE) for i, k in enumerate(ks)]
    gt_boxes = [[40 * i, 0, 40 * i + 20, 20] for i in range(4)]
    pred_boxes = [[40 * i, 0, 40 * i + 20 * k, 20 * k] for i, k in enumerate(ks)]  # 2D IoU k^2 or 1/k^2 >= 0.5
    e = pose_errors_of_detections([with_boxes(record(gt, pred), pred_boxes, gt_boxes)])
    assert np.allclose(e["box_scale"], np.array(ks) - 1) and np.allclose(e["size_scale"], 0)
    d = depth_error_sources(e)
    assert d["n"] == 4 and d["r2_box"] == pytest.approx(1.0, abs=0.02)  # 1/k - 1 is almost linear in k - 1
    assert d["rel_z"] == pytest.approx(np.median(np.abs(1 / np.array(ks) - 1)))
    assert d["box_scale"] == pytest.approx(0.15) and d["size_scale"] == pytest.approx(0)
    assert d["within"] == pytest.approx(0.25)  # |1/k - 1| < 0.1 m only for k = 1.1 (0.091)
    # the same depth errors with exact boxes: the box explains none of it
    e2 = pose_errors_of_detections([with_boxes(record(gt, pred), gt_boxes, gt_boxes)])
    assert depth_error_sources(e2)["r2_box"] == pytest.approx(0.0, abs=1e-9)
    assert depth_error_sources({k: np.zeros(0) for k in ("z", "z_gt", "box_scale", "size_scale")})["n"] == 0


def test_class_mean_size_depth_worked_case():
    # two bottles of diagonal 0.2 and 0.3 (class mean 0.25), one can alone (its own mean: exact)
    size = lambda d: (d, 0, 0)  # noqa: E731  (diagonal = d)
    near = record([(1, I3, (0, 0, 0.2), size(0.2)), (1, I3, (0, 0, 0.2), size(0.3)),
                   (4, I3, (0, 0, 2.0), size(0.1))], [])
    c = class_mean_size_depth([near])
    # z s_c / s - z: 0.2 x (0.25 / 0.2 - 1) = 0.05, 0.2 x (0.25 / 0.3 - 1) = -0.033, can 0
    assert c["n"] == 3 and c["within"] == pytest.approx(1.0) and c["median_m"] == pytest.approx(0.2 / 6)
    far = record([(1, I3, (0, 0, 1.0), size(0.2)), (1, I3, (0, 0, 1.0), size(0.3))], [])
    c = class_mean_size_depth([far])  # 0.25 and -0.167 m
    assert c["within"] == pytest.approx(0.0) and c["median_m"] == pytest.approx((0.25 + 1 / 6) / 2)
    assert class_mean_size_depth([])["n"] == 0
