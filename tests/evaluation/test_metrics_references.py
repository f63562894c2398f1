"""The 3D IoU against a literal transcription of the community code (object-deformnet
get_3d_bbox / asymmetric_3d_iou), a VOC case where the precision envelope matters, and the depth
component of the translation error."""

from __future__ import annotations

import math

import numpy as np
import pytest

from yopo.evaluation.nocs_metrics import pair_iou, voc_ap
from yopo.geometry.rotations import random_rotation

from eval_builders import roty


def _get_3d_bbox(size):  # object-deformnet lib/utils.py::get_3d_bbox (3 x 8)
    h = np.asarray(size) / 2
    return np.array([[+h[0], +h[1], +h[2]], [+h[0], +h[1], -h[2]], [-h[0], +h[1], +h[2]], [-h[0], +h[1], -h[2]],
                     [+h[0], -h[1], +h[2]], [+h[0], -h[1], -h[2]], [-h[0], -h[1], +h[2]], [-h[0], -h[1], -h[2]]]).T


def _asym_iou(A1, t1, s1, A2, t2, s2, axis):
    b1 = A1 @ _get_3d_bbox(s1) + np.asarray(t1)[:, None]
    b2 = A2 @ _get_3d_bbox(s2) + np.asarray(t2)[:, None]
    mx1, mn1, mx2, mn2 = b1.max(axis), b1.min(axis), b2.max(axis), b2.min(axis)
    lo, hi = np.maximum(mn1, mn2), np.minimum(mx1, mx2)
    inter = 0.0 if np.amin(hi - lo) < 0 else np.prod(hi - lo)
    return inter / (np.prod(mx1 - mn1) + np.prod(mx2 - mn2) - inter)


def _ref_iou(A1, t1, s1, A2, t2, s2, sym, axis):
    if not sym:
        return _asym_iou(A1, t1, s1, A2, t2, s2, axis)
    ys = [roty(math.degrees(2 * math.pi * i / 20)) for i in range(20)]
    return max(_asym_iou(A1 @ Y, t1, s1, A2, t2, s2, axis) for Y in ys)


@pytest.mark.parametrize("axis", [0, 1])
def test_pair_iou_equals_the_literal_reference(axis):
    rng = np.random.default_rng(0)
    n = 40
    gA = random_rotation(rng, n)
    gt = np.column_stack([rng.uniform(-.2, .2, n), rng.uniform(-.2, .2, n), rng.uniform(.6, 1.2, n)])
    gs = rng.uniform(.05, .3, (n, 3))
    # predictions near the GT: small tilts, and turns about y by arbitrary angles (both halves of the sweep)
    turn = rng.uniform(0, 360, n)
    pA = np.stack([gA[i] @ roty(turn[i]) for i in range(n)])
    pA = np.stack([p @ roty(rng.normal(0, 3)) for p in pA])
    pt = gt + rng.normal(0, .01, (n, 3))
    ps = gs * rng.uniform(.9, 1.1, (n, 3))
    sym = rng.uniform(size=n) < 0.7
    got = pair_iou(pA, pt, ps, gA, gt, gs, sym, axis)
    ref = np.array([_ref_iou(pA[i], pt[i], ps[i], gA[i], gt[i], gs[i], sym[i], axis) for i in range(n)])
    assert np.allclose(got, ref.astype(np.float32), atol=1e-6)


def test_sweep_step_in_the_second_half_gives_iou_one():
    gA, gt, gs = np.eye(3), np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.3, 0.2])
    pA = roty(-216)  # the sweep's step 12 (216 deg) turns it back onto the GT, corner for corner
    got = pair_iou(pA[None], gt[None], gs[None], gA[None], gt[None], gs[None], np.array([True]), 0)[0]
    assert got == pytest.approx(1.0, abs=1e-6)


def test_voc_ap_envelope():
    # F T T, 2 GT: P = 0, 1/2, 2/3; R = 0, 1/2, 1; the envelope lifts the first step to 2/3: AP = 2/3
    ap = voc_ap(np.array([[False, True, True]]), np.array([0.9, 0.8, 0.7]), 2)
    assert ap[0] == pytest.approx(2 / 3, abs=1e-7)


def test_shift_counts_the_depth_error():
    from yopo.evaluation.nocs_metrics import PROTOCOLS, pose_errors

    _, sh = pose_errors(np.eye(3)[None], np.array([[0.0, 0.03, 1.04]]), np.eye(3)[None], np.array([[0.0, 0.0, 1.0]]),
                        np.array([False]), PROTOCOLS["nocs"])
    assert sh[0] == pytest.approx(5.0, abs=1e-9)  # 3-4-5 with the 4 cm along z
