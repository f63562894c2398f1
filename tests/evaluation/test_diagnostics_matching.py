"""How the error analysis matches predictions to ground truths and how many it counts, on worked cases.

* When a prediction qualifies for several free ground truths of its class, it takes the one it
  overlaps best.  Taking another one can leave a later prediction, which overlaps only that
  other ground truth, without a free one: a true positive then reads as a duplicate and the
  recall drops.
* The "top K" rows count ``K = round(factor x n_gt)`` predictions (at least 1, at most all).  With
  3 ground truths, factor 0.9 is K = 3 and factor 1.3 is K = 4; rounding down would count one
  prediction fewer in each.
"""

import numpy as np

from yopo.evaluation.diagnostics import box_iou_2d, error_breakdown, label_detections


def _record(pred_boxes, scores, gt_boxes, pred_cls=None, gt_cls=None):
    return {
        "image_id": "img",
        "pred_boxes": np.asarray(pred_boxes, dtype=np.float64),
        "pred_scores": np.asarray(scores, dtype=np.float64),
        "pred_class_ids": np.asarray(pred_cls if pred_cls is not None else [1] * len(scores)),
        "gt_boxes": np.asarray(gt_boxes, dtype=np.float64),
        "gt_class_ids": np.asarray(gt_cls if gt_cls is not None else [1] * len(gt_boxes)),
    }


def test_a_prediction_takes_its_best_overlapping_free_ground_truth():
    # boxes 10 px high, so the IoUs are those of the x intervals
    gt = [[5, 0, 15, 10], [7, 0, 17, 10]]  # A, B
    preds = [[7, 0, 17, 10], [2, 0, 12, 10]]  # p1 = B; p2 to the left of A
    iou = box_iou_2d(np.array(preds, float), np.array(gt, float))
    np.testing.assert_allclose(iou, [[8 / 12, 1.0], [7 / 13, 5 / 15]])
    rec = _record(preds, [0.9, 0.8], gt)
    # p1 qualifies for A (0.67) and B (1.0) and takes B; p2 qualifies for A only, which is still free
    assert label_detections(rec) == [(0.9, "tp"), (0.8, "tp")]
    assert error_breakdown([rec], top_factors=(1.0,))["recall"] == 1.0


def test_top_k_rows_round_the_factor_times_the_gt_count():
    gt = [[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]]
    preds = [
        [0, 0, 10, 10],      # 0.9 tp on GT 0
        [100, 0, 110, 10],   # 0.8 background
        [20, 0, 30, 10],     # 0.7 tp on GT 1
        [0, 0, 10, 10],      # 0.6 dup on GT 0
        [44, 0, 54, 10],     # 0.5 loc on GT 2 (IoU 6 / 14)
    ]
    rec = _record(preds, [0.9, 0.8, 0.7, 0.6, 0.5], gt)
    assert [k for _, k in label_detections(rec)] == ["tp", "background", "tp", "dup", "loc"]
    out = error_breakdown([rec], top_factors=(0.1, 0.9, 1.3, 4.0))
    assert out["n_gt"] == 3 and out["n_pred"] == 5
    rows = out["top"]
    # 0.3 -> at least 1; 2.7 -> 3; 3.9 -> 4; 12 -> all 5
    assert [r["k"] for r in rows] == [1, 3, 4, 5]
    assert [r["min_score"] for r in rows] == [0.9, 0.7, 0.6, 0.5]
    assert [(r["tp"], r["background"], r["dup"], r["loc"]) for r in rows] == [
        (1, 0, 0, 0), (2, 1, 0, 0), (2, 1, 1, 0), (2, 1, 1, 1)]
