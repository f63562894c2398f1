"""Error analysis (yopo.evaluation.diagnostics) at its edges, on hand-worked records: degenerate
boxes, images without ground truth or without predictions, overlaps exactly at a threshold,
pooling over images, the handle rule and class of the measured detection, and the fits' guards.

Boxes 10 px high share their height with the GT, so an IoU is that of the x intervals; a box
[0, 0, 10, 10] on a GT [0, 0, 10, 5] has IoU 50 / 100 = 0.5 exactly.
"""

from __future__ import annotations

import numpy as np
import pytest
from eval_builders import record, roty

from yopo.evaluation.diagnostics import (
    box_iou_2d,
    depth_error_sources,
    error_breakdown,
    label_detections,
    pose_errors_of_detections,
    substitute_ground_truth,
)

I3 = np.eye(3)
SIZE = (0.1, 0.2, 0.1)
BOX = [0, 0, 10, 10]
HALF = [0, 0, 10, 5]  # IoU with BOX: exactly 0.5


def with_boxes(rec, pred_boxes, gt_boxes):
    rec["pred_boxes"] = np.asarray(pred_boxes, dtype=float).reshape(-1, 4)
    rec["gt_boxes"] = np.asarray(gt_boxes, dtype=float).reshape(-1, 4)
    return rec


def test_two_empty_boxes_have_iou_0_not_nan():
    iou = box_iou_2d([[3, 3, 3, 3], [0, 0, 2, 2]], [[3, 3, 3, 3], [5, 5, 5, 9]])
    assert np.array_equal(iou, [[0.0, 0.0], [0.0, 0.0]])


def test_an_image_without_ground_truth_labels_every_prediction_background():
    rec = with_boxes(record([], [(1, 0.9, I3, (0, 0, 1), SIZE), (2, 0.4, I3, (0, 0, 1), SIZE)]),
                     [BOX, [20, 0, 30, 10]], np.zeros((0, 4)))
    assert label_detections(rec) == [(0.9, "background"), (0.4, "background")]
    out = error_breakdown([rec], top_factors=(1.0,))
    # no GT: the recall is undefined, and the top-K row still counts at least one prediction
    assert out["n_gt"] == 0 and np.isnan(out["recall"])
    assert out["top"][0]["k"] == 1 and out["top"][0]["background"] == 1 and out["top"][0]["min_score"] == 0.9


def test_an_overlap_of_exactly_the_threshold_with_another_class_is_wrong_class():
    rec = with_boxes(record([(3, I3, (0, 0, 1), SIZE)], [(6, 0.9, I3, (0, 0, 1), SIZE)]), [BOX], [HALF])
    assert np.isclose(box_iou_2d(rec["pred_boxes"], rec["gt_boxes"])[0, 0], 0.5)
    assert label_detections(rec, iou_threshold=0.5) == [(0.9, "wrong_class")]


def test_the_top_k_are_pooled_by_score_across_images():
    # image a: one background prediction at 0.4; image b: a true positive at 0.9 on its only GT
    a = with_boxes(record([], [(1, 0.4, I3, (0, 0, 1), SIZE)], image_id="a"), [BOX], np.zeros((0, 4)))
    b = with_boxes(record([(1, I3, (0, 0, 1), SIZE)], [(1, 0.9, I3, (0, 0, 1), SIZE)], image_id="b"), [BOX], [BOX])
    out = error_breakdown([a, b], top_factors=(1.0, 2.0))
    top1, top2 = out["top"]
    assert (top1["k"], top1["tp"], top1["background"], top1["min_score"]) == (1, 1, 0, 0.9)
    assert (top2["k"], top2["tp"], top2["background"], top2["min_score"]) == (2, 1, 1, 0.4)


def test_substitution_on_an_image_without_ground_truth_changes_nothing():
    rec = with_boxes(record([], [(1, 0.9, I3, (0.1, 0, 1), SIZE)]), [BOX], np.zeros((0, 4)))
    out = substitute_ground_truth([rec], ["z", "uv", "rot", "size"])[0]
    for key in ("pred_t", "pred_R", "pred_size", "pred_scores"):
        assert np.array_equal(out[key], rec[key]), key


def test_substitution_takes_a_ground_truth_overlapping_exactly_min_iou():
    rec = with_boxes(record([(1, I3, (0, 0, 0.8), SIZE)], [(1, 0.9, I3, (0.1, 0, 1.0), SIZE)]), [BOX], [HALF])
    out = substitute_ground_truth([rec], ["z"], min_iou=0.5)[0]
    assert np.allclose(out["pred_t"][0], [0.08, 0, 0.8])  # along its ray to the GT depth


def test_a_mug_without_handle_visibility_field_counts_its_handle_as_visible():
    # a mug (6) turned 30 deg about y: with its handle visible it is not symmetric, so 30 deg
    rec = with_boxes(record([(6, I3, (0, 0, 1), SIZE)], [(6, 0.9, roty(30), (0, 0, 1), SIZE)]), [BOX], [BOX])
    del rec["gt_handle_visibility"]
    assert np.allclose(pose_errors_of_detections([rec])["rot_deg"], [30.0], atol=1e-4)
    rec["gt_handle_visibility"] = np.array([0])  # hidden handle: symmetric about y, no error
    assert np.allclose(pose_errors_of_detections([rec])["rot_deg"], [0.0], atol=1e-4)


def test_a_detection_overlapping_exactly_the_threshold_is_measured():
    rec = with_boxes(record([(4, I3, (0, 0, 1.0), SIZE)], [(4, 0.9, I3, (0, 0, 1.2), SIZE)]), [BOX], [HALF])
    e = pose_errors_of_detections([rec], iou_threshold=0.5)
    assert int(e["found"]) == 1 and np.allclose(e["z"], [0.2])


def test_pose_errors_measure_the_best_detection_of_the_gts_own_class():
    # a higher-scored bottle (1) on the camera's (3) box is not the camera's detection
    gt = [(3, I3, (0, 0, 1.0), SIZE)]
    pred = [(1, 0.9, I3, (0, 0, 1.5), SIZE), (3, 0.5, I3, (0, 0, 1.1), SIZE)]
    e = pose_errors_of_detections([with_boxes(record(gt, pred), [BOX, BOX], [BOX])])
    assert int(e["found"]) == 1 and list(e["class_id"]) == [3] and np.allclose(e["z"], [0.1])


def _errs(z, box, size=None, z_gt=None):
    z = np.asarray(z, dtype=float)
    return {"z": z, "z_gt": np.ones_like(z) if z_gt is None else np.asarray(z_gt, float),
            "box_scale": np.asarray(box, float), "size_scale": np.zeros_like(z) if size is None else np.asarray(size, float)}


def test_a_fit_needs_more_detections_than_parameters():
    # 2 detections: a line through 2 points explains everything, which says nothing: None
    two = depth_error_sources(_errs([0.1, -0.1], [-0.1, 0.1]))
    assert two["n"] == 2 and two["r2_box"] is None and two["r2_box_size"] is None
    # 3 detections: the box fit (2 parameters) is defined, the box + size fit (3) is not
    three = depth_error_sources(_errs([0.1, -0.1, 0.0], [-0.1, 0.1, 0.0], [0.0, 0.1, 0.2]))
    assert three["r2_box"] == pytest.approx(1.0) and three["r2_box_size"] is None


def test_a_constant_depth_error_has_no_variance_to_explain():
    d = depth_error_sources(_errs([0.05] * 4, [0.1, -0.1, 0.2, 0.0]))
    assert d["r2_box"] is None and d["r2_box_size"] is None and d["rel_z"] == pytest.approx(0.05)


def test_within_counts_errors_strictly_below_the_threshold():
    d = depth_error_sources(_errs([0.25, 0.0, -0.1, 0.3], [0.0, 0.1, 0.2, 0.3]), threshold_m=0.25)
    assert d["within"] == pytest.approx(0.5)  # 0.0 and -0.1; 0.25 is not below 0.25
