"""Protocol details the other evaluation tests leave open (mutation testing, round 4): the
sentinel cells, the 3D IoU of separated boxes, the y-axis error of an arbitrarily oriented
symmetric GT, HouseCat6D's one-sided arccos clip, the reference loop used for exact ties,
the pose filter at IoU 0.1, AP with tied scores, and the score/top-N selection."""

from __future__ import annotations

import numpy as np
import pytest

from yopo.evaluation.nocs_metrics import (
    POSE_METRICS, PROTOCOLS, _greedy_iou_sequential, _greedy_pose_sequential, evaluate, pair_iou, pose_errors, voc_ap,
)
from yopo.geometry.rotations import random_rotation

from eval_builders import record, roty, rotz

CAMERA, BOTTLE = 3, 1


def rotx(deg: float) -> np.ndarray:
    a = np.deg2rad(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _iou(pt, gt, size, axis):
    R = np.eye(3)
    return float(pair_iou(R[None], np.asarray(pt, float)[None], np.asarray(size, float)[None], R[None],
                          np.asarray(gt, float)[None], np.asarray(size, float)[None], np.array([False]), axis)[0])


# ---------------------------------------------------------------- metric table and sentinel cells


def test_pose_cells_are_the_papers_table_with_the_sentinels_filled_in():
    assert POSE_METRICS == {"5deg2cm": (5.0, 2.0), "5deg5cm": (5.0, 5.0), "10deg2cm": (10.0, 2.0),
                            "10deg5cm": (10.0, 5.0), "10deg10cm": (10.0, 10.0), "10deg": (10.0, None),
                            "10cm": (None, 10.0)}
    # "10deg" = (10 deg, shift sentinel), "10cm" = (degree sentinel = 360, 10 cm); never the other sentinel
    assert PROTOCOLS["nocs"].cells()["10deg"] == (10.0, 100.0)
    assert PROTOCOLS["nocs"].cells()["10cm"] == (360.0, 10.0)
    assert PROTOCOLS["strict"].cells()["10deg"] == (10.0, 1e5)
    assert PROTOCOLS["strict"].cells()["10cm"] == (360.0, 10.0)


def test_10cm_ignores_even_a_half_turn_and_10deg2cm_needs_2cm(box):
    R, t, s = box
    # a cube turned by 180 degrees about z, 3 cm off: the same box (corner-axis IoU 0.48, as the
    # corners are permuted) with a 180-degree error: only the 360-degree sentinel lets "10cm" pass
    m = evaluate([record([(CAMERA, R, t, s)], [(CAMERA, 0.9, rotz(180), t + [0.03, 0, 0], s)])], "nocs")
    pc = m["per_class"]["camera"]
    assert pc["IoU25"] == 100.0
    assert pc["10cm"] == 100.0 and pc["10deg"] == 0.0
    # 3 cm off, no rotation error: every 5 cm / 10 cm cell passes, both 2 cm cells fail
    m = evaluate([record([(CAMERA, R, t, s)], [(CAMERA, 0.9, R, t + [0.03, 0, 0], s)])], "nocs")
    pc = m["per_class"]["camera"]
    assert pc["5deg2cm"] == pc["10deg2cm"] == 0.0
    assert pc["5deg5cm"] == pc["10deg5cm"] == pc["10deg10cm"] == 100.0


# ---------------------------------------------------------------- 3D IoU


def test_boxes_separated_along_two_axes_have_zero_axis_aligned_iou():
    # 20 cm cubes 30 cm apart in x and in y: the x and y overlaps are both -10 cm; their product is
    # positive, but the boxes do not intersect (the reference tests every overlap for < 0)
    t = [0.0, 0.0, 1.0]
    s = [0.2, 0.2, 0.2]
    assert _iou([0.3, 0.3, 1.0], t, s, axis=1) == 0.0
    assert _iou([0.3, -0.3, 1.3], t, s, axis=1) == 0.0  # three negative overlaps
    assert _iou([0.3, 0.0, 1.0], t, s, axis=1) == 0.0


# ---------------------------------------------------------------- pose errors


def test_symmetric_error_is_between_the_y_axes_of_any_oriented_gt():
    # GT y axis = second column of R; a turn about the object's own y axis is free, a tilt about its
    # x axis costs exactly the tilt, whatever the GT's orientation in the camera frame
    rng = np.random.default_rng(4)
    G = random_rotation(rng, 5)
    P_spin = np.stack([g @ roty(70) for g in G])
    P_tilt = np.stack([g @ rotx(25) @ roty(40) for g in G])
    z = np.zeros((5, 3))
    sym = np.ones(5, dtype=bool)
    th, _ = pose_errors(P_spin, z, G, z, sym, PROTOCOLS["nocs"])
    assert np.allclose(th, 0.0, atol=1e-5)
    th, _ = pose_errors(P_tilt, z, G, z, sym, PROTOCOLS["nocs"])
    assert np.allclose(th, 25.0, atol=1e-6)
    # asymmetric: the full geodesic of the relative turn
    th, _ = pose_errors(P_spin, z, G, z, ~sym, PROTOCOLS["nocs"])
    assert np.allclose(th, 70.0, atol=1e-6)


_NEAR_IDENTITY = [rotz(a) @ roty(b) for a in np.arange(0.7, 30, 0.7) for b in np.arange(0.0, 30, 1.3)]


def test_housecat_clips_the_arccos_only_for_asymmetric_instances():
    # asymmetric: a rotation part a hair above unit scale puts (tr(R1 R2^T) - 1)/2 at 1 + 1.5e-9
    R = rotz(33.3) @ roty(71.7)
    P, z, asym = (R * (1 + 1e-9))[None], np.zeros((1, 3)), np.array([False])
    assert np.isnan(pose_errors(P, z, R[None], z, asym, PROTOCOLS["strict"])[0][0])  # unclipped
    assert pose_errors(P, z, R[None], z, asym, PROTOCOLS["housecat"])[0][0] == 0.0  # clipped
    assert pose_errors(P, z, R[None], z, asym, PROTOCOLS["nocs"])[0][0] == 0.0
    # symmetric: identical rotations, y1.y2 / (|y1| |y2|) may round above 1; housecat does not clip
    # it (NaN exactly where the unclipped strict code has NaN), nocs does
    Rs = np.stack(_NEAR_IDENTITY)
    zs, sym = np.zeros((len(Rs), 3)), np.ones(len(Rs), dtype=bool)
    strict_sym, _ = pose_errors(Rs, zs, Rs, zs, sym, PROTOCOLS["strict"])
    hc_sym, _ = pose_errors(Rs, zs, Rs, zs, sym, PROTOCOLS["housecat"])
    np.testing.assert_array_equal(np.isnan(hc_sym), np.isnan(strict_sym))
    nocs_sym, _ = pose_errors(Rs, zs, Rs, zs, sym, PROTOCOLS["nocs"])
    assert not np.isnan(nocs_sym).any() and np.all(nocs_sym[np.isnan(strict_sym)] == 0.0)


# ---------------------------------------------------------------- the reference loop (exact ties)


def test_sequential_iou_matching_is_strictly_above_the_threshold():
    iou = np.array([[0.5, 0.25]], dtype=np.float32)
    pm, gm = _greedy_iou_sequential(iou, np.array([0.25, 0.5], dtype=np.float32))
    assert pm.tolist() == [[True], [False]]  # 0.5 > 0.25 matches GT 0; nothing is above 0.5
    assert gm.tolist() == [[True, False], [False, False]]


def test_sequential_pose_matching_takes_the_smallest_theta_plus_shift():
    # GT 0: 2 deg, 4 cm (total 6); GT 1: 4 deg, 1 cm (total 5): the prediction takes GT 1, and
    # the second prediction, which passes only with GT 1, finds it taken
    theta = np.array([[2.0, 4.0], [1.0, 1.0]])
    shift = np.array([[4.0, 1.0], [9.0, 1.0]])
    pm, gm = _greedy_pose_sequential(theta, shift, np.array([[10.0, 5.0]]))
    assert gm.tolist() == [[False, True]] and pm.tolist() == [[True, False]]
    # thresholds are non-strict: exactly 5 deg and exactly 2 cm pass
    pm, _ = _greedy_pose_sequential(np.array([[5.0]]), np.array([[2.0]]), np.array([[5.0, 2.0], [4.9, 2.0], [5.0, 1.9]]))
    assert pm[:, 0].tolist() == [True, False, False]


def test_tie_groups_keep_the_strict_iou_and_non_strict_pose_thresholds(box):
    # an exact duplicate GT makes the IoUs tie, so the group takes the literal reference loop
    R, t, s = box
    gt = [(CAMERA, R, t, s), (CAMERA, R, t, s)]
    half = np.array([0.2, 0.2, 0.1])  # axis-aligned IoU exactly 0.5
    assert _iou(t, t, s, 1) == 1.0 and float(pair_iou(R[None], t[None], half[None], R[None], t[None], s[None],
                                                      np.array([False]), 1)[0]) == 0.5
    m = evaluate([record(gt, [(CAMERA, 0.9, R, t, half)])], "strict")["per_class"]["camera"]
    assert m["IoU25"] == 50.0 and m["IoU50"] == 0.0  # one of two GTs found at 0.25; 0.5 is not above 0.5
    m = evaluate([record(gt, [(CAMERA, 0.9, R, t + [0.02, 0, 0], s)])], "strict")["per_class"]["camera"]
    assert m["5deg2cm"] == 50.0  # exactly 2 cm passes (one TP, two GTs in the strict denominator)


# ---------------------------------------------------------------- pose filter, AP ties


def test_pose_metrics_take_every_prediction_matched_at_iou_0_1(box):
    # exact pose but half the size in every dimension: axis-aligned IoU 1/8, matched only at 0.1;
    # the pose metrics ignore the size error
    R, t, s = box
    m = evaluate([record([(CAMERA, R, t, s)], [(CAMERA, 0.9, R, t, s / 2)])], "strict")["per_class"]["camera"]
    assert m["IoU25"] == 0.0
    assert all(m[k] == 100.0 for k in POSE_METRICS), m


def test_voc_ap_breaks_score_ties_as_the_reference_argsort():
    # equal scores: np.argsort(scores)[::-1] puts the later prediction first, so the miss comes
    # before the hit: P = 0, 1/2 at R = 0, 1 -> AP 1/2 (a stable descending sort would give 1)
    assert voc_ap(np.array([[True, False]]), np.array([0.5, 0.5]), 1)[0] == pytest.approx(0.5)
    assert voc_ap(np.array([[False, True]]), np.array([0.5, 0.5]), 1)[0] == pytest.approx(1.0)


def test_tied_scores_in_two_images_follow_the_reference_order(box):
    # two images, one camera each; image a's prediction is a hit, image b's a miss, equal scores:
    # the per-class AP sorts the concatenation [a, b] with argsort()[::-1], i.e. b first -> AP 50
    R, t, s = box
    far = t + [0.5, 0.0, 0.0]
    recs = [record([(CAMERA, R, t, s)], [(CAMERA, 0.5, R, t, s)], "a"),
            record([(CAMERA, R, t, s)], [(CAMERA, 0.5, R, far, s)], "b")]
    m = evaluate(recs, "strict")["per_class"]["camera"]
    # recall 1/2 reached at the second prediction with precision 1/2
    assert m["IoU50"] == pytest.approx(25.0)


# ---------------------------------------------------------------- selection before evaluation


def test_score_threshold_keeps_an_equal_score_and_top_n_keeps_the_best(box):
    R, t, s = box
    far = t + [0.5, 0.0, 0.0]
    rec = record([(CAMERA, R, t, s)], [(CAMERA, 0.4, R, t, s), (CAMERA, 0.9, R, far, s), (CAMERA, 0.2, R, far, s)])
    m = evaluate([rec], "strict", score_threshold=0.4)
    assert m["per_class"]["camera"]["IoU50"] == pytest.approx(50.0)  # the 0.4 hit is kept, after one miss
    m = evaluate([rec], "strict", top_n=2)  # 0.9 miss and 0.4 hit kept, 0.2 dropped
    assert m["per_class"]["camera"]["IoU50"] == pytest.approx(50.0)
    assert m["num_predictions"] == 2
    m = evaluate([rec], "strict", top_n=1)  # only the 0.9 miss
    assert m["per_class"]["camera"]["IoU50"] == 0.0
