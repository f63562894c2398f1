"""Hand-worked cases, one per metric family, with answers derived on paper."""

from __future__ import annotations

import numpy as np
import pytest

from yopo.evaluation.nocs_metrics import PROTOCOLS, evaluate, pair_iou, pose_errors, voc_ap

from eval_builders import record, roty, rotz

CAMERA, BOTTLE, MUG = 3, 1, 6


def iou(pR, pt, ps, gR, gt, gs, sweep=False, axis=0):
    return float(pair_iou(pR[None], np.asarray(pt, float)[None], np.asarray(ps, float)[None], gR[None],
                          np.asarray(gt, float)[None], np.asarray(gs, float)[None], np.array([sweep]), axis)[0])


def test_voc_ap_all_point_interpolation():
    # matches T F T (scores descending), 2 GT: P = 1, 1/2, 2/3; R = 1/2, 1/2, 1.
    # envelope at the recall steps: 1 (0 -> 1/2) and 2/3 (1/2 -> 1): AP = 1/2 + 1/3 = 5/6.
    ap = voc_ap(np.array([[True, False, True]]), np.array([0.9, 0.8, 0.7]), 2)
    assert ap[0] == pytest.approx(5 / 6, abs=1e-7)
    # order comes from the scores, not from the input order
    ap = voc_ap(np.array([[True, True, False]]), np.array([0.7, 0.9, 0.8]), 2)
    assert ap[0] == pytest.approx(5 / 6, abs=1e-7)
    # the reference returns 0 when there is neither GT nor a prediction
    assert voc_ap(np.zeros((1, 0), bool), np.zeros(0), 0)[0] == 0.0


def test_iou_axis_aligned_and_corner_axis(box):
    R, t, s = box
    # axis-aligned: 10 cm shift of a 20 cm cube: inter 0.1*0.2*0.2, union 2*0.008 - 0.004 -> 1/3
    assert iou(R, t + [0.1, 0, 0], s, R, t, s, axis=1) == pytest.approx(1 / 3, abs=1e-6)
    # corner-axis IoU (community): per corner max = z (1.1 / 0.9), min = min(x, y); the shifted
    # box's 8-dim "box" lies inside the GT's: IoU = 1.0*1.2*1.1*1.2*0.8*1.0*0.9*1.0 / (1.2^3*0.8) = 0.825
    assert iou(R, t + [0.1, 0, 0], s, R, t, s, axis=0) == pytest.approx(0.825, abs=1e-6)
    assert iou(R, t, s, R, t, s, axis=0) == pytest.approx(1.0, abs=1e-6)


def test_symmetric_sweep_recovers_a_turn_about_y():
    gR, gt, gs = np.eye(3), [0.0, 0.0, 1.0], [0.1, 0.3, 0.2]
    pR = roty(90)  # x and z extents swap: AABB 0.2 x 0.3 x 0.1
    # without the sweep: inter 0.1*0.3*0.1 = 0.003, union 0.006 + 0.006 - 0.003 -> 1/3
    assert iou(pR, gt, gs, gR, gt, gs, sweep=False, axis=1) == pytest.approx(1 / 3, abs=1e-6)
    # the 18-degree sweep contains 90 degrees (step 5): the boxes coincide
    assert iou(pR, gt, gs, gR, gt, gs, sweep=True, axis=1) == pytest.approx(1.0, abs=1e-6)
    assert iou(pR, gt, gs, gR, gt, gs, sweep=True, axis=0) == pytest.approx(1.0, abs=1e-6)
    # a 9-degree turn is half-way between two steps: the sweep cannot remove it
    assert iou(roty(9), gt, gs, gR, gt, gs, sweep=True, axis=1) < 0.999


@pytest.mark.parametrize("handle,expected", [(1, 1 / 3), (0, 1.0)])
def test_mug_sweep_depends_on_handle(handle, expected):
    gt = [(MUG, np.eye(3), [0, 0, 1], [0.1, 0.3, 0.2], handle)]
    pred = [(MUG, 0.9, roty(90), [0, 0, 1], [0.1, 0.3, 0.2])]
    m = evaluate([record(gt, pred)], "strict")
    # IoU 1/3 (visible handle) matches at 0.25 but not at 0.5; an invisible handle makes it symmetric
    assert m["per_class"]["mug"]["IoU25"] == 100.0
    assert m["per_class"]["mug"]["IoU50"] == (100.0 if expected == 1.0 else 0.0)
    # rotation error: 90 deg (asymmetric) or 0 (angle between y axes)
    assert m["per_class"]["mug"]["10deg"] == (100.0 if handle == 0 else 0.0)


def test_rotation_and_translation_errors():
    R1 = rotz(30)
    th, sh = pose_errors(R1[None], np.array([[0.03, 0.04, 1.0]]), np.eye(3)[None], np.array([[0, 0, 1.0]]),
                         np.array([False]), PROTOCOLS["nocs"])
    assert th[0] == pytest.approx(30.0, abs=1e-9)
    assert sh[0] == pytest.approx(5.0, abs=1e-9)  # 3-4-5 triangle, in cm
    # symmetric: only the y axes count; a turn about y is free, a tilt is not
    th, _ = pose_errors(np.stack([roty(70), rotz(20) @ roty(70)]), np.zeros((2, 3)), np.stack([np.eye(3)] * 2),
                        np.zeros((2, 3)), np.array([True, True]), PROTOCOLS["nocs"])
    assert th[0] == pytest.approx(0.0, abs=1e-6) and th[1] == pytest.approx(20.0, abs=1e-6)


def test_arccos_clip_versus_nan():
    # identical rotations: (tr - 1)/2 may round above 1; clipped -> 0 degrees, unclipped -> NaN or 0
    R = rotz(33.3) @ roty(71.7)
    for name in ("nocs", "strict"):
        th, _ = pose_errors(R[None], np.zeros((1, 3)), R[None], np.zeros((1, 3)), np.array([False]), PROTOCOLS[name])
        assert (th[0] == 0.0) if name == "nocs" else (np.isnan(th[0]) or th[0] < 1e-5)


def test_sentinels_10deg_and_10cm(box):
    R, t, s = box
    # 3 degrees and 12 cm off: the corner-axis IoU still matches at 0.1 (it is lenient with depth)
    pred = [(CAMERA, 0.9, rotz(3), t + [0.12, 0, 0], s)]
    m = evaluate([record([(CAMERA, R, t, s)], pred)], "nocs")["per_class"]["camera"]
    assert m["10deg"] == 100.0  # (10 deg, 100 cm sentinel)
    assert m["10cm"] == 0.0  # (360 deg sentinel, 10 cm)
    assert m["10deg10cm"] == 0.0 and m["5deg5cm"] == 0.0
    # 20 degrees off, 3 cm: "10cm" passes with the 360-degree sentinel, "10deg" does not
    pred = [(CAMERA, 0.9, rotz(20), t + [0.03, 0, 0], s)]
    m = evaluate([record([(CAMERA, R, t, s)], pred)], "nocs")["per_class"]["camera"]
    assert m["10cm"] == 100.0 and m["10deg"] == 0.0 and m["10deg5cm"] == 0.0


def test_ties_at_thresholds(box):
    R, t, s = box
    # pose thresholds are non-strict: exactly 2 cm / 5 cm / 10 cm count
    for off, ok in (([0.02, 0, 0], "5deg2cm"), ([0, 0.05, 0], "5deg5cm"), ([0.1, 0, 0], "10deg10cm")):
        m = evaluate([record([(CAMERA, R, t, s)], [(CAMERA, 0.9, R, t + off, s)])], "strict")["per_class"]["camera"]
        assert m[ok] == 100.0, off
    # IoU thresholds are strict: an axis-aligned IoU of exactly 0.5 does not pass IoU50
    half = np.array([0.2, 0.2, 0.1])
    assert iou(R, t, half, R, t, s, axis=1) == 0.5
    m = evaluate([record([(CAMERA, R, t, s)], [(CAMERA, 0.9, R, t, half)])], "strict")["per_class"]["camera"]
    assert m["IoU25"] == 100.0 and m["IoU50"] == 0.0


def test_gt_filter_nocs_versus_strict(box):
    R, t, s = box
    far = t + [0.25, 0.0, 0.0]
    gt = [(CAMERA, R, t, s), (CAMERA, R, far, s)]
    pred = [(CAMERA, 0.9, R, t, s)]  # the second camera is missed
    nocs = evaluate([record(gt, pred)], "nocs")["per_class"]["camera"]
    strict = evaluate([record(gt, pred)], "strict")["per_class"]["camera"]
    assert nocs["IoU25"] == strict["IoU25"] == 50.0  # recall 1/2 at precision 1
    assert nocs["5deg2cm"] == 100.0  # the missed GT leaves the pose denominator (object-deformnet)
    assert strict["5deg2cm"] == 50.0  # ... but not in LaPose/GIVEPose


def test_greedy_matching_takes_best_unmatched(box):
    R, t, s = box
    g2 = t + [0.08, 0, 0]
    gt = [(CAMERA, R, t, s), (CAMERA, R, g2, s)]
    # the high-score prediction sits on GT 1; the low-score one between both, nearer GT 1
    pred = [(CAMERA, 0.9, R, t, s), (CAMERA, 0.5, R, t + [0.03, 0, 0], s)]
    m = evaluate([record(gt, pred)], "strict")["per_class"]["camera"]
    # IoU(pred 2, GT 2) = 0.15/0.25 = 0.6 (axis-aligned): both match at 0.5 -> AP 100
    assert m["IoU50"] == 100.0
    # IoU 0.6 < 0.75: only the first prediction matches at 0.75 -> recall 1/2 at precision 1
    assert m["IoU75"] == 50.0


def test_image_without_predictions_and_class_without_gt(box):
    R, t, s = box
    recs = [record([(CAMERA, R, t, s)], [(CAMERA, 0.9, R, t, s), (BOTTLE, 0.2, R, t, s)], "a"),
            record([(CAMERA, R, t, s)], [], "b")]
    m = evaluate(recs, "nocs")
    assert m["num_images"] == 2
    assert m["per_class"]["camera"]["IoU50"] == 50.0
    assert m["per_class"]["bottle"]["IoU50"] is None  # no GT bottle: null, and not in the mean
    assert m["mean_over"] == ["camera"]
    assert m["mean"]["IoU50"] == 50.0


def test_perfect_predictions_score_100_everywhere():
    from eval_builders import random_records

    recs = random_records(3, 30, ties=False)
    for r in recs:
        for k in ("class_ids", "R", "t", "size"):
            r[f"pred_{k}"] = r[f"gt_{k}"].copy()
        r["pred_scores"] = np.linspace(1, 0.5, len(r["gt_class_ids"]))
    for name in ("nocs", "strict"):
        m = evaluate(recs, name)
        assert all(v == pytest.approx(100.0) for v in m["mean"].values()), (name, m["mean"])


def test_metrics_json_shape():
    from eval_builders import random_records

    m = evaluate(random_records(0, 5), "nocs")
    assert set(["protocol", "num_images", "mean", "per_class"]) <= set(m)
    keys = ["IoU25", "IoU50", "IoU75", "5deg2cm", "5deg5cm", "10deg2cm", "10deg5cm", "10deg10cm", "10deg", "10cm"]
    assert list(m["mean"]) == keys
    assert list(m["per_class"]) == ["bottle", "bowl", "camera", "can", "laptop", "mug"]
    assert all(list(v) == keys for v in m["per_class"].values())
