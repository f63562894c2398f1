"""The community's NOCS category-level pose metrics, exact and vectorised.

Three protocols are implemented, each matching one public evaluation code cell for cell
(see ``shared/reference/nocs_protocol.md`` §3):

``nocs``
    object-deformnet (SPD) ``lib/utils.py::compute_mAP``, also used by DMSR and (as
    ``compute_independent_mAP``) MonoDiff9D; the paper's headline protocol. 3D IoU over the
    8 transformed corners taken along **axis 0** (the historical "corner-axis" IoU, NOCS#47),
    predictions *and* ground truth not matched at IoU 0.1 removed before pose matching,
    arccos clipped to [-1, 1], shift sentinel 100 cm.
``strict``
    LaPose / GIVEPose ``evaluation/eval_utils_cass.py::compute_degree_cm_mAP`` with their
    defaults (``real_iou=True``, ``use_match_for_pose=True``): axis-aligned IoU (**axis 1**),
    only *predictions* filtered at IoU 0.1 (missed GTs stay in the pose denominator), arccos
    not clipped (an argument outside [-1, 1] gives NaN, which passes every degree threshold),
    shift sentinel 1e5 cm.
``housecat``
    HouseCat6D ``VI-Net/utils/evaluation_utils.py::compute_independent_mAP``: 10 classes,
    bottle/can/glass symmetric, handle visibility forced to 1, axis-0 IoU, GT and predictions
    filtered, arccos clipped only for asymmetric classes.

Common rules (all three codes):

* 3D IoU: the 8 corners ``A @ (+-scales/2) + t`` of both boxes, max/min along the protocol's
  axis, overlap product, ``inter / (vol1 + vol2 - inter)``, stored as float32. For a
  symmetric instance (class symmetric about y, or a mug whose handle is not visible) the
  prediction is turned about its own y axis in 20 steps of 18 degrees and the maximum kept.
* Matching per IoU threshold: predictions by descending score, each takes the unmatched GT
  of its class with the largest IoU if that IoU is **strictly** above the threshold
  (float32 comparison, as numpy >= 2 does in the reference code).
* Pose errors: ``R = A / cbrt(det A)``; asymmetric ``theta = arccos((tr(R1 R2^T) - 1)/2)``;
  symmetric: angle between the y axes; shift ``|t1 - t2|`` in cm. Pose matching per
  (degree, cm) cell: each prediction in score order takes the first unmatched GT in order of
  increasing ``theta + shift`` with ``theta <= deg`` and ``shift <= cm`` (non-strict).
* AP per class: VOC all-point interpolation over predictions of all images sorted by score;
  the reported mean is over the classes (in percent).
* "10deg" is the cell (10 deg, shift sentinel) and "10cm" the cell (360 deg, 10 cm).

Decisions where the references are silent or ill-defined (all documented in the output):

* A class with no GT at all gets ``null``; the mean is over the classes that have GT (the
  reference codes would put NaN or 0 into their 6-class mean). ``mean_over`` lists them.
* Exact score ties and exact IoU / error ties between two GTs are resolved by calling
  ``np.argsort`` on the same arrays as the reference code does, so even those match.
* The arithmetic of the pose errors uses the same primitives (batched ``matmul`` = BLAS dot,
  LAPACK ``det``) as the reference, so NaN-versus-1.0 at the arccos boundary agrees bit for bit.
* Not reproduced, on purpose: NOCS ``detect_eval.py`` dropping the last image
  (``[:num_eval]`` with -1), its ``trim_zeros`` assertion on all-zero ``pred_bboxes``,
  ``exit()`` on an RT whose last row is not [0, 0, 0, 1] (we raise ``DataError``), and SPD's
  30000-per-class buffer (no limit here).

Speed: IoUs of all same-class (prediction, GT) pairs at once (the 20-step sweep vectorised,
half of it from the other half by a corner permutation), greedy matching vectorised over
groups and thresholds, AP with cumsum; ``benchmarks/bench_eval.py`` measures it.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..categories import HOUSECAT, NOCS, CategorySet

# --------------------------------------------------------------------------- protocol definitions

#: IoU thresholds evaluated; 0.1 is the pose-filter threshold, the other three are reported.
IOU_THRESHOLDS: tuple[float, ...] = (0.1, 0.25, 0.5, 0.75)
IOU_METRICS: dict[str, float] = {"IoU25": 0.25, "IoU50": 0.5, "IoU75": 0.75}
#: Metric name -> (degree, cm); ``None`` stands for the protocol's sentinel (360 deg / shift sentinel).
POSE_METRICS: dict[str, tuple[float | None, float | None]] = {
    "5deg2cm": (5.0, 2.0),
    "5deg5cm": (5.0, 5.0),
    "10deg2cm": (10.0, 2.0),
    "10deg5cm": (10.0, 5.0),
    "10deg10cm": (10.0, 10.0),
    "10deg": (10.0, None),
    "10cm": (None, 10.0),
}
METRIC_NAMES: tuple[str, ...] = tuple(IOU_METRICS) + tuple(POSE_METRICS)
N_SWEEP = 20  # rotations about y tried for symmetric instances (the reference's ``n = 20``)


@dataclass(frozen=True)
class Protocol:
    """One community evaluation code, as a set of switches over the common algorithm."""

    name: str
    categories: CategorySet
    iou_axis: int  # 0: corner-axis (community) IoU, 1: axis-aligned IoU of the transformed corners
    filter_gt_for_pose: bool  # drop GTs not matched at ``iou_pose_threshold`` from pose AP
    clip_symmetric: bool  # np.clip the arccos argument for y-symmetric instances
    clip_asymmetric: bool  # ... and for the others
    use_handle_visibility: bool  # False: handle visibility forced to 1 (HouseCat6D)
    shift_sentinel: float  # cm; the "10deg" cell uses it
    degree_sentinel: float  # degrees; the "10cm" cell uses it
    degree_factor_first: bool  # True: theta * (180/pi) (LaPose, HouseCat6D); False: theta * 180 / pi (SPD)
    reference: str
    iou_pose_threshold: float = 0.1

    def cells(self) -> dict[str, tuple[float, float]]:
        """Metric name -> concrete (degree, cm) thresholds with the sentinels filled in."""
        return {
            k: (self.degree_sentinel if d is None else d, self.shift_sentinel if c is None else c)
            for k, (d, c) in POSE_METRICS.items()
        }

    def describe(self) -> dict[str, Any]:
        return {
            "reference": self.reference,
            "iou_axis": self.iou_axis,
            "gt_filtered_for_pose": self.filter_gt_for_pose,
            "arccos_clipped": {"symmetric": self.clip_symmetric, "asymmetric": self.clip_asymmetric},
            "handle_visibility": "used" if self.use_handle_visibility else "forced to 1",
            "sentinels": {"degree": self.degree_sentinel, "cm": self.shift_sentinel},
            "classes": list(self.categories.classes),
            "symmetric": sorted(self.categories.symmetric),
        }


PROTOCOLS: dict[str, Protocol] = {
    "nocs": Protocol(
        name="nocs", categories=NOCS, iou_axis=0, filter_gt_for_pose=True, clip_symmetric=True,
        clip_asymmetric=True, use_handle_visibility=True, shift_sentinel=100.0, degree_sentinel=360.0,
        degree_factor_first=False,
        reference="mentian/object-deformnet a2dcdb8 lib/utils.py::compute_mAP (SPD; DMSR, MonoDiff9D family)",
    ),
    "strict": Protocol(
        name="strict", categories=NOCS, iou_axis=1, filter_gt_for_pose=False, clip_symmetric=False,
        clip_asymmetric=False, use_handle_visibility=True, shift_sentinel=1e5, degree_sentinel=360.0,
        degree_factor_first=True,
        reference="lolrudy/LaPose c0bce1d evaluation/eval_utils_cass.py::compute_degree_cm_mAP "
        "(real_iou=True, use_match_for_pose=True; LaPose, GIVEPose)",
    ),
    "housecat": Protocol(
        name="housecat", categories=HOUSECAT, iou_axis=0, filter_gt_for_pose=True, clip_symmetric=False,
        clip_asymmetric=True, use_handle_visibility=False, shift_sentinel=100.0, degree_sentinel=360.0,
        degree_factor_first=True,
        reference="Junggy/HouseCat6D 8b62182 VI-Net/utils/evaluation_utils.py::compute_independent_mAP",
    ),
}


def get_protocol(protocol: str | Protocol) -> Protocol:
    """The :class:`Protocol` named ``protocol`` (``nocs``, ``strict`` or ``housecat``)."""
    if isinstance(protocol, Protocol):
        return protocol
    try:
        return PROTOCOLS[protocol]
    except KeyError:
        from ..io import ConfigError

        raise ConfigError(f"evaluation.protocol: unknown protocol {protocol!r}; valid: {', '.join(PROTOCOLS)}") from None


# --------------------------------------------------------------------------- geometry kernels


def _corner_extents_components(
    A: np.ndarray, t: np.ndarray, scales: np.ndarray, cos: np.ndarray, sin: np.ndarray, axis: int
) -> tuple[np.ndarray, np.ndarray]:
    """Max/min of the transformed corners for boxes turned about their own y axis.

    A (n,3,3), t (n,3), scales (n,3); cos/sin (R,) of the turn angles. Returns hi, lo of shape
    (D, n, R): D = 8 (per-corner max/min over x, y, z; ``axis=0``) or 3 (per-coordinate
    max/min over the corners; ``axis=1``).

    The corners are ``t + A @ Ry(a) @ (+-h)`` with h = s/2. With the columns b0, b1, b2 of A
    this is ``sx*h0*(c*b0 - s*b2) + sy*h1*b1 + sz*h2*(s*b0 + c*b2)``; writing p and q for the
    sums of the first and last terms with equal / opposite signs gives the 8 corners from 2 + 8
    additions per coordinate.
    """
    h = 0.5 * scales
    b0, b2 = A[:, :, 0], A[:, :, 2]
    a1 = A[:, :, 1] * h[:, 1:2]
    h0, h2 = h[:, 0:1], h[:, 2:3]
    c, s = cos[None, :], sin[None, :]
    alpha, beta = h0 * c + h2 * s, h2 * c - h0 * s  # p = alpha*b0 + beta*b2
    gamma, delta = h0 * c - h2 * s, h0 * s + h2 * c  # q = gamma*b0 - delta*b2
    corners = []  # per coordinate m: 8 arrays (n,R) in get_3d_bbox order
    for m in range(3):
        u = (t[:, m] + a1[:, m])[:, None]
        v = (t[:, m] - a1[:, m])[:, None]
        p = b0[:, m, None] * alpha + b2[:, m, None] * beta
        q = b0[:, m, None] * gamma - b2[:, m, None] * delta
        corners.append((u + p, u + q, u - q, u - p, v + p, v + q, v - q, v - p))
    if axis == 0:
        hi = np.stack([np.maximum(np.maximum(corners[0][j], corners[1][j]), corners[2][j]) for j in range(8)])
        lo = np.stack([np.minimum(np.minimum(corners[0][j], corners[1][j]), corners[2][j]) for j in range(8)])
    else:
        his, los = [], []
        for m in range(3):
            c = corners[m]
            hm, lm = c[0], c[0]
            for j in range(1, 8):
                hm = np.maximum(hm, c[j])
                lm = np.minimum(lm, c[j])
            his.append(hm)
            los.append(lm)
        hi, lo = np.stack(his), np.stack(los)
    return hi, lo


def _sweep_angles(n: int) -> tuple[np.ndarray, np.ndarray]:
    theta = np.array([2 * math.pi * i / float(n) for i in range(n)])
    return np.cos(theta), np.sin(theta)


# A turn by pi about y maps corner (sx, sy, sz) to (-sx, sy, -sz): in get_3d_bbox order the
# corner set of step i + n/2 is that of step i permuted, so only half of the steps are computed.
_HALF_TURN_PERM = np.array([3, 2, 1, 0, 7, 6, 5, 4])


def _iou_chunk(pA, pt, ps, gA, gt, gs, cs, sn, axis, full_turns):
    hi1, lo1 = _corner_extents_components(pA, pt, ps, cs, sn, axis)  # (D, m, R)
    vol1 = np.prod(hi1 - lo1, axis=0)  # a product over corners: the same for step i and i + n/2
    if full_turns:  # second half of the sweep from the first (see _HALF_TURN_PERM)
        if axis == 0:
            hi1 = np.concatenate([hi1, hi1[_HALF_TURN_PERM]], axis=-1)
            lo1 = np.concatenate([lo1, lo1[_HALF_TURN_PERM]], axis=-1)
            vol1 = np.concatenate([vol1, vol1], axis=-1)
        # axis 1: the axis-aligned box of a corner set does not depend on the order
    one = np.ones(1), np.zeros(1)
    hi2, lo2 = _corner_extents_components(gA, gt, gs, one[0], one[1], axis)  # (D, m, 1)
    ov = np.minimum(hi1, hi2)
    ov -= np.maximum(lo1, lo2)
    np.maximum(ov, 0.0, out=ov)  # any negative overlap -> intersection 0, as the reference's test
    inter = np.prod(ov, axis=0)
    vol2 = np.prod(hi2 - lo2, axis=0)
    iou = inter / ((vol1 + vol2) - inter)
    return np.maximum(iou.max(axis=1), 0.0).astype(np.float32)


def pair_iou(
    pred_A: np.ndarray, pred_t: np.ndarray, pred_scales: np.ndarray,
    gt_A: np.ndarray, gt_t: np.ndarray, gt_scales: np.ndarray,
    sweep: np.ndarray, axis: int, chunk: int = 1 << 12, threads: int | None = None,
    pred_index: np.ndarray | None = None, gt_index: np.ndarray | None = None,
) -> np.ndarray:
    """3D IoU (float32) of aligned pairs of boxes; ``sweep[i]`` turns prediction i about its y axis.

    Boxes are ``A @ (+-scales/2) + t``; A may be R (metric sizes) or sR (normalised scales).
    With ``pred_index``/``gt_index`` pair i is (pred ``pred_index[i]``, GT ``gt_index[i]``) of
    the given arrays, gathered chunk by chunk (no full copy per pair).
    The work is split into cache-sized chunks (``chunk`` elements per array; 4096 was fastest
    on a 2-core x86 box) run on ``threads`` threads (numpy releases the GIL).
    """
    pi = np.arange(len(pred_A)) if pred_index is None else np.asarray(pred_index)
    gi = np.arange(len(gt_A)) if gt_index is None else np.asarray(gt_index)
    n = len(pi)
    out = np.zeros(n, dtype=np.float32)
    if n == 0:
        return out
    sweep = np.asarray(sweep, dtype=bool)
    cs_full, sn_full = _sweep_angles(N_SWEEP)
    half = N_SWEEP // 2
    jobs = []
    for idx_all, (cs, sn), full in ((np.flatnonzero(~sweep), (np.ones(1), np.zeros(1)), False),
                                    (np.flatnonzero(sweep), (cs_full[:half], sn_full[:half]), True)):
        step = max(1, chunk // len(cs))
        jobs += [(idx_all[s0:s0 + step], cs, sn, full) for s0 in range(0, len(idx_all), step)]

    def run(job):
        idx, cs, sn, full = job
        p, g = pi[idx], gi[idx]
        out[idx] = _iou_chunk(pred_A[p], pred_t[p], pred_scales[p], gt_A[g], gt_t[g], gt_scales[g], cs, sn, axis, full)

    threads = threads if threads is not None else min(4, os.cpu_count() or 1)
    if threads > 1 and len(jobs) > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(run, jobs))
    else:
        for job in jobs:
            run(job)
    return out


def _rotation_part(A: np.ndarray) -> np.ndarray:
    """A / cbrt(det A), as the reference codes remove an isotropic scale."""
    if len(A) == 0:
        return A.reshape(0, 3, 3)
    return A / np.cbrt(np.linalg.det(A))[:, None, None]


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # batched matmul calls the same BLAS dot as the reference's ``x.dot(y)`` / ``np.linalg.norm``
    return np.matmul(a[:, None, :], b[:, :, None])[:, 0, 0]


def pose_errors(
    pred_R: np.ndarray, pred_t: np.ndarray, gt_R: np.ndarray, gt_t: np.ndarray,
    symmetric: np.ndarray, protocol: Protocol,
) -> tuple[np.ndarray, np.ndarray]:
    """Rotation error (degrees) and translation error (cm) of aligned pairs.

    ``pred_R``/``gt_R`` are rotation parts (``A / cbrt det A``); ``symmetric`` marks pairs
    whose GT is y-symmetric. May contain NaN for the unclipped protocols (see module doc).
    """
    n = len(pred_R)
    if n == 0:
        return np.zeros(0), np.zeros(0)
    symmetric = np.asarray(symmetric, dtype=bool)
    cos = np.empty(n)
    M = np.matmul(pred_R, gt_R.transpose(0, 2, 1))
    cos_asym = ((M[:, 0, 0] + M[:, 1, 1]) + M[:, 2, 2] - 1) / 2
    y1, y2 = pred_R[:, :, 1], gt_R[:, :, 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_sym = _dot3(y1, y2) / (np.sqrt(_dot3(y1, y1)) * np.sqrt(_dot3(y2, y2)))
    if protocol.clip_asymmetric:
        cos_asym = np.clip(cos_asym, -1.0, 1.0)
    if protocol.clip_symmetric:
        cos_sym = np.clip(cos_sym, -1.0, 1.0)
    cos = np.where(symmetric, cos_sym, cos_asym)
    with np.errstate(invalid="ignore"):
        theta = np.arccos(cos)
    theta = theta * (180 / np.pi) if protocol.degree_factor_first else theta * 180 / np.pi
    d = pred_t - gt_t
    shift = np.sqrt(_dot3(d, d)) * 100
    return theta, shift


# --------------------------------------------------------------------------- matching


def _greedy_iou_sequential(iou: np.ndarray, thresholds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference-order greedy IoU matching of one (image, class) group.

    iou (P, G) float32 with predictions in score order. Returns pred_matched (T, P) and
    gt_matched (T, G) booleans. Follows the reference loop literally (argsort of each row,
    skip matched, stop below the threshold, match strictly above it); used for groups with
    exact ties and as the plain-loop baseline.
    """
    P, G = iou.shape
    pm = np.zeros((len(thresholds), P), dtype=bool)
    gm = np.zeros((len(thresholds), G), dtype=bool)
    for s, thr in enumerate(thresholds):
        for i in range(P):
            for j in np.argsort(iou[i])[::-1]:
                if gm[s, j]:
                    continue
                v = iou[i, j]
                if v < thr:
                    break
                if v > thr:
                    gm[s, j] = True
                    pm[s, i] = True
                    break
    return pm, gm


def _greedy_pose_sequential(theta: np.ndarray, shift: np.ndarray, cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Reference-order greedy pose matching of one group; cells (C, 2) of (degree, cm)."""
    P, G = theta.shape
    pm = np.zeros((len(cells), P), dtype=bool)
    gm = np.zeros((len(cells), G), dtype=bool)
    if P == 0 or G == 0:
        return pm, gm
    total = theta + shift
    for c, (deg, cm) in enumerate(cells):
        for i in range(P):
            for j in np.argsort(total[i]):
                if gm[c, j]:
                    continue
                if theta[i, j] > deg or shift[i, j] > cm:
                    continue
                gm[c, j] = True
                pm[c, i] = True
                break
    return pm, gm


def _rows_have_ties(values: np.ndarray, relevant: np.ndarray) -> np.ndarray:
    """Per row (last axis), whether two relevant entries are exactly equal (two NaNs count as equal)."""
    out = np.zeros(values.shape[0], dtype=bool)
    rows = np.flatnonzero(relevant.sum(axis=1) >= 2)  # only these can hold a tie
    if len(rows) == 0:
        return out
    v, r = values[rows], relevant[rows]
    n_nan = np.sum(r & np.isnan(v), axis=1)
    s = np.sort(np.where(r & ~np.isnan(v), v, np.inf), axis=1)
    eq = (s[:, 1:] == s[:, :-1]) & np.isfinite(s[:, 1:])
    out[rows] = eq.any(axis=1) | (n_nan > 1)
    return out


@dataclass
class _Groups:
    """Predictions and GTs grouped by (image, class); predictions in reference score order."""

    pred_order: np.ndarray  # indices into the flat prediction arrays, grouped, score-sorted
    pred_group: np.ndarray  # group id per sorted prediction
    gt_order: np.ndarray  # indices into the flat GT arrays, grouped, original order
    gt_group: np.ndarray
    n_groups: int


def _group(
    pred_key: np.ndarray, pred_scores: np.ndarray, gt_key: np.ndarray
) -> _Groups:
    keys, inv = np.unique(np.concatenate([pred_key, gt_key]), return_inverse=True)
    pg = inv[: len(pred_key)]
    gg = inv[len(pred_key):]
    # within a group: descending score; exact ties resolved below as the reference does
    order = np.lexsort((-pred_scores.astype(np.float64), pg))
    s_sorted = pred_scores[order]
    g_sorted = pg[order]
    tie = (g_sorted[1:] == g_sorted[:-1]) & (s_sorted[1:] == s_sorted[:-1])
    if tie.any():
        by_group = np.argsort(pg, kind="stable")  # group members in original order
        starts = np.searchsorted(pg[by_group], np.arange(len(keys)))
        ends = np.searchsorted(pg[by_group], np.arange(len(keys)), side="right")
        for g in np.unique(g_sorted[1:][tie]):
            members = by_group[starts[g]:ends[g]]
            ref = members[np.argsort(pred_scores[members])[::-1]]
            pos = np.searchsorted(g_sorted, g)
            order[pos:pos + len(members)] = ref
    gt_order = np.argsort(gg, kind="stable")
    return _Groups(order, pg[order], gt_order, gg[gt_order], len(keys))


def _pairs(pred_group: np.ndarray, gt_group: np.ndarray, n_groups: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """All (pred, gt) pairs within groups; inputs are group ids of *sorted* preds and GTs.

    Returns pair_pred, pair_gt (positions in the sorted arrays), gt_start (per group) and
    gt_count (per group). Pairs are pred-major, GTs in their order.
    """
    gt_count = np.bincount(gt_group, minlength=n_groups)
    gt_start = np.concatenate([[0], np.cumsum(gt_count)[:-1]])
    per_pred = gt_count[pred_group]
    pair_pred = np.repeat(np.arange(len(pred_group)), per_pred)
    offs = np.arange(len(pair_pred)) - np.repeat(np.cumsum(per_pred) - per_pred, per_pred)
    pair_gt = gt_start[pred_group][pair_pred] + offs
    return pair_pred, pair_gt, gt_start, gt_count


def _match_groups(
    sel_pred: np.ndarray, sel_group: np.ndarray, gt_group: np.ndarray, n_groups: int,
    pair_pred: np.ndarray, pair_gt: np.ndarray, gt_start: np.ndarray,
    pair_values: Sequence[np.ndarray], kind: str, thresholds: np.ndarray,
    n_pred_total: int, n_gt_total: int, block_slots: int = 4096,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy matching of all groups at once (vectorised over groups and thresholds).

    ``sel_pred`` are positions (grouped, score order within groups) of the predictions taking
    part, ``sel_group`` their groups; pairs refer to those positions and to GT positions
    (``gt_start``: first GT position per group). ``kind`` is "iou" (values = [iou], thresholds
    (T,)) or "pose" (values = [theta, shift], thresholds (T, 2) of (degree, cm)).
    Step k handles the k-th prediction of every group at once; groups are processed in blocks
    of ``block_slots`` (largest first) to bound memory. Groups with exact ties take the literal
    reference loop. Returns pred_matched (T, n_pred_total) and gt_matched (T, n_gt_total).
    """
    T = len(thresholds)
    pm_all = np.zeros((T, n_pred_total), dtype=bool)
    gm_all = np.zeros((T, n_gt_total), dtype=bool)
    if len(sel_pred) == 0 or len(pair_pred) == 0:
        return pm_all, gm_all
    gt_count = np.bincount(gt_group, minlength=n_groups)
    groups, inverse, counts = np.unique(sel_group, return_inverse=True, return_counts=True)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(sel_pred)) - first[inverse]
    slot_order = np.argsort(-counts, kind="stable")  # slots by descending number of predictions
    slot_of_group = np.empty(len(groups), dtype=np.int64)
    slot_of_group[slot_order] = np.arange(len(groups))
    slot = slot_of_group[inverse]  # per selected prediction
    counts_sorted = counts[slot_order]
    ngt_sorted = gt_count[groups[slot_order]]
    gstart_sorted = gt_start[groups[slot_order]]
    pos_of_sel = np.full(n_pred_total, -1, dtype=np.int64)
    pos_of_sel[sel_pred] = np.arange(len(sel_pred))
    ps = pos_of_sel[pair_pred]
    pair_slot = slot[ps]
    porder = np.argsort(pair_slot, kind="stable")
    pair_slot_sorted = pair_slot[porder]
    if kind == "iou":
        thr = thresholds.reshape(T, 1)
    else:
        deg = thresholds[:, 0].reshape(T, 1, 1)
        cm = thresholds[:, 1].reshape(T, 1, 1)
    pm_slot = np.zeros((T, len(sel_pred)), dtype=bool)  # by selected prediction
    for b0 in range(0, len(groups), block_slots):
        b1 = min(b0 + block_slots, len(groups))
        B, Kmax, Gmax = b1 - b0, int(counts_sorted[b0]), int(ngt_sorted[b0:b1].max())
        lo, hi = np.searchsorted(pair_slot_sorted, [b0, b1])
        pidx = porder[lo:hi]
        psel = ps[pidx]
        row = (slot[psel] - b0) * Kmax + rank[psel]
        col = pair_gt[pidx] - gstart_sorted[slot[psel]]
        valid = np.zeros((B * Kmax, Gmax), dtype=bool)
        valid[row, col] = True
        if kind == "iou":
            val = np.full((B * Kmax, Gmax), -np.inf, dtype=np.float32)
            val[row, col] = pair_values[0][pidx]
            tie_rows = _rows_have_ties(val, valid & (val > thresholds.min()))
        else:
            theta = np.full((B * Kmax, Gmax), np.inf)
            shift = np.full((B * Kmax, Gmax), np.inf)
            theta[row, col], shift[row, col] = pair_values[0][pidx], pair_values[1][pidx]
            total = theta + shift
            tie_rows = _rows_have_ties(total, valid)
            # rank of each GT in the reference's ascending argsort (NaN last); padding ranks last
            key = np.where(valid, np.where(np.isnan(total), np.inf, total), np.inf)
            order = np.argsort(key, axis=1, kind="stable")
            col_rank = np.empty_like(order)
            np.put_along_axis(col_rank, order, np.arange(Gmax)[None, :], axis=1)
            col_rank = np.where(valid, col_rank, Gmax)
        tie_slots = np.unique(np.flatnonzero(tie_rows) // Kmax)
        gm = np.zeros((T, B, Gmax), dtype=bool)
        pm = np.zeros((T, B, Kmax), dtype=bool)
        cnt = counts_sorted[b0:b1]
        for k in range(Kmax):
            n = int(np.count_nonzero(cnt > k))  # slots with more than k predictions: a prefix
            if n == 0:
                break
            rows = np.arange(n) * Kmax + k
            if kind == "iou":
                v = np.where(gm[:, :n, :], np.float32(-np.inf), val[rows][None])  # (T, n, G)
                j = v.argmax(axis=-1)
                ok = np.take_along_axis(v, j[..., None], axis=-1)[..., 0] > thr
            else:
                passing = ~(theta[rows][None] > deg) & ~(shift[rows][None] > cm) & ~gm[:, :n, :] & valid[rows][None]
                r = np.where(passing, col_rank[rows][None], Gmax + 1)
                j = r.argmin(axis=-1)
                ok = np.take_along_axis(r, j[..., None], axis=-1)[..., 0] <= Gmax
            tt, bb = np.nonzero(ok)
            gm[tt, bb, j[tt, bb]] = True
            pm[tt, bb, k] = True
        for sb in tie_slots:  # exact ties: redo the group with the literal reference loop
            nk, ng = int(cnt[sb]), int(ngt_sorted[b0 + sb])
            rows = sb * Kmax + np.arange(nk)
            if kind == "iou":
                pmb, gmb = _greedy_iou_sequential(val[rows, :ng], thresholds)
            else:
                pmb, gmb = _greedy_pose_sequential(theta[rows, :ng], shift[rows, :ng], thresholds)
            pm[:, sb, :] = False
            pm[:, sb, :nk] = pmb
            gm[:, sb, :] = False
            gm[:, sb, :ng] = gmb
        # scatter back: predictions of these slots, and their GTs
        in_block = (slot >= b0) & (slot < b1)
        sp = np.flatnonzero(in_block)
        pm_slot[:, sp] = pm.reshape(T, B * Kmax)[:, (slot[sp] - b0) * Kmax + rank[sp]]
        for_slots = np.arange(B)
        g_rep = np.repeat(for_slots, ngt_sorted[b0:b1])
        g_col = np.arange(len(g_rep)) - np.repeat(np.cumsum(ngt_sorted[b0:b1]) - ngt_sorted[b0:b1], ngt_sorted[b0:b1])
        gm_all[:, gstart_sorted[b0:b1][g_rep] + g_col] = gm[:, g_rep, g_col]
    pm_all[:, sel_pred] = pm_slot
    return pm_all, gm_all


# --------------------------------------------------------------------------- AP


def voc_ap(matched: np.ndarray, scores: np.ndarray, n_gt: int) -> np.ndarray:
    """VOC all-point AP for each row of ``matched`` (T, n) given float64 ``scores`` (n,).

    Arithmetic as in the reference ``compute_ap_and_acc``: predictions sorted by
    ``np.argsort(scores)[::-1]``, precision float64, recall float32, precision envelope from
    the right, sum of recall steps times precision. With no GT and no predictions the
    reference returns 0; with no GT and predictions it is undefined (NaN here).
    """
    matched = np.atleast_2d(np.asarray(matched, dtype=bool))
    T, n = matched.shape
    out = np.zeros(T)
    order = np.argsort(np.asarray(scores, dtype=np.float64))[::-1]
    m = matched[:, order]
    tp = np.cumsum(m, axis=1)
    precision = tp / (np.arange(n) + 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        recall = tp.astype(np.float32) / n_gt
    for s in range(T):
        p = np.concatenate([[0], precision[s], [0]])
        r = np.concatenate([[0], recall[s], [1]])
        p = np.maximum.accumulate(p[::-1])[::-1]
        idx = np.where(r[:-1] != r[1:])[0] + 1
        out[s] = np.sum((r[idx] - r[idx - 1]) * p[idx])
    return out


# --------------------------------------------------------------------------- driver


@dataclass
class FlatResults:
    """All images' GT and predictions concatenated (the evaluator's working form)."""

    num_images: int
    gt_image: np.ndarray
    gt_class: np.ndarray
    gt_A: np.ndarray
    gt_t: np.ndarray
    gt_scales: np.ndarray
    gt_handle: np.ndarray
    pred_image: np.ndarray
    pred_class: np.ndarray
    pred_score: np.ndarray
    pred_A: np.ndarray
    pred_t: np.ndarray
    pred_scales: np.ndarray


def flatten_records(records: Sequence[Mapping[str, Any]]) -> FlatResults:
    """Concatenate validated records (see :mod:`yopo.evaluation.io`) into flat arrays."""
    def cat(key: str, shape: tuple[int, ...], dtype=np.float64) -> np.ndarray:
        parts = [np.asarray(r[key], dtype=dtype).reshape((-1,) + shape) for r in records]
        return np.concatenate(parts) if parts else np.zeros((0,) + shape, dtype=dtype)

    n_gt = [len(r["gt_class_ids"]) for r in records]
    n_pred = [len(r["pred_class_ids"]) for r in records]
    scores = [np.asarray(r["pred_scores"]) for r in records]
    score_dtype = np.result_type(*[s.dtype for s in scores]) if scores else np.float64
    return FlatResults(
        num_images=len(records),
        gt_image=np.repeat(np.arange(len(records)), n_gt),
        gt_class=cat("gt_class_ids", (), np.int64),
        gt_A=cat("gt_R", (3, 3)),
        gt_t=cat("gt_t", (3,)),
        gt_scales=cat("gt_size", (3,)),
        gt_handle=cat("gt_handle_visibility", (), np.int64),
        pred_image=np.repeat(np.arange(len(records)), n_pred),
        pred_class=cat("pred_class_ids", (), np.int64),
        pred_score=np.concatenate(scores).astype(score_dtype) if scores else np.zeros(0),
        pred_A=cat("pred_R", (3, 3)),
        pred_t=cat("pred_t", (3,)),
        pred_scales=cat("pred_size", (3,)),
    )


def _select_predictions(flat: FlatResults, score_threshold: float | None, top_n: int | None) -> np.ndarray:
    """Indices of the predictions kept: score >= threshold, then the top_n per image by score."""
    keep = np.ones(len(flat.pred_class), dtype=bool)
    if score_threshold is not None and score_threshold > 0:
        keep &= flat.pred_score >= score_threshold
    idx = np.flatnonzero(keep)
    if top_n is not None and top_n > 0 and len(idx):
        order = idx[np.lexsort((-flat.pred_score[idx].astype(np.float64), flat.pred_image[idx]))]
        img = flat.pred_image[order]
        start = np.searchsorted(img, img)  # first position of each image in ``order``
        rank = np.arange(len(order)) - start
        idx = np.sort(order[rank < top_n])
    return idx


@dataclass
class Matches:
    """What the greedy matching decided, per prediction and per GT: everything AP needs.

    Matching never crosses images (it runs per image and class), so these flags stay valid for
    any multiset of the images, which is what :func:`class_average_precisions` with ``counts``
    and the bootstrap (:mod:`yopo.evaluation.bootstrap`) use. Predictions and GTs are in the
    evaluator's group order; ``pose_pred`` / ``pose_gt`` index the predictions and GTs that take
    part in pose matching (the protocol's IoU filter).
    """

    num_images: int
    pred_image: np.ndarray    # (P,) image of each prediction
    pred_class: np.ndarray    # (P,)
    pred_score: np.ndarray    # (P,) float64
    iou_matched: np.ndarray   # (len(IOU_METRICS), P) bool
    pose_pred: np.ndarray     # (Q,) positions in the P predictions
    pose_matched: np.ndarray  # (len(POSE_METRICS), Q) bool
    gt_image: np.ndarray      # (G,)
    gt_class: np.ndarray      # (G,)
    pose_gt: np.ndarray       # positions in the G GTs counted in the pose APs' denominators


def _repeated(image_of: np.ndarray, counts: np.ndarray | None) -> np.ndarray | slice:
    """Positions of the items whose image is drawn ``counts[image]`` times, each that often."""
    if counts is None:
        return slice(None)
    return np.repeat(np.arange(len(image_of)), counts[image_of])


def class_average_precisions(m: Matches, categories: CategorySet,
                             counts: np.ndarray | None = None) -> dict[str, dict[str, float | None]]:
    """AP (percent) of every metric per class; ``None`` for a class without GT.

    ``counts`` (one non-negative int per image) evaluates the multiset in which image ``i``
    appears ``counts[i]`` times, as if its predictions and GTs were repeated that often.
    """
    pi, gi = _repeated(m.pred_image, counts), _repeated(m.gt_image, counts)
    pred_cls, scores, iou_pm = m.pred_class[pi], m.pred_score[pi], m.iou_matched[:, pi]
    gt_cls = m.gt_class[gi]
    qi = _repeated(m.pred_image[m.pose_pred], counts)
    pose_cls, pose_scores = m.pred_class[m.pose_pred][qi], m.pred_score[m.pose_pred][qi]
    pose_pm = m.pose_matched[:, qi]
    pose_gt_cls = m.gt_class[m.pose_gt][_repeated(m.gt_image[m.pose_gt], counts)]
    per_class: dict[str, dict[str, float | None]] = {}
    for c in range(1, categories.num_classes + 1):
        name = categories.class_name(c)
        ngt = int(np.sum(gt_cls == c))
        if ngt == 0:
            per_class[name] = {k: None for k in METRIC_NAMES}
            continue
        sel, psel = pred_cls == c, pose_cls == c
        vals = list(voc_ap(iou_pm[:, sel], scores[sel], ngt))
        vals += list(voc_ap(pose_pm[:, psel], pose_scores[psel], int(np.sum(pose_gt_cls == c))))
        per_class[name] = {k: float(v) * 100.0 for k, v in zip(METRIC_NAMES, vals)}
    return per_class


def class_mean(per_class: Mapping[str, Mapping[str, float | None]]) -> tuple[dict[str, float | None], list[str]]:
    """The reported mean of each metric over the classes that have GT, and those classes."""
    with_gt = [n for n, v in per_class.items() if v["IoU50"] is not None]
    mean = {k: (float(np.mean([per_class[n][k] for n in with_gt])) if with_gt else None) for k in METRIC_NAMES}
    return mean, with_gt


def match_flat(flat: FlatResults, protocol: str | Protocol = "nocs") -> Matches:
    """The protocol's matching of concatenated results (its per-image part; AP is computed from it)."""
    proto = get_protocol(protocol)
    cats = proto.categories
    K = cats.num_classes
    handle = flat.gt_handle if proto.use_handle_visibility else np.ones_like(flat.gt_handle)
    always = np.array([c in cats.symmetric for c in cats.classes])
    by_handle = np.array([c in cats.handle_symmetric for c in cats.classes])
    gt_sym = always[flat.gt_class - 1] | (by_handle[flat.gt_class - 1] & (handle == 0))

    groups = _group(flat.pred_image * (K + 1) + flat.pred_class, flat.pred_score,
                    flat.gt_image * (K + 1) + flat.gt_class)
    po, go = groups.pred_order, groups.gt_order
    n_pred, n_gt = len(po), len(go)
    pair_pred, pair_gt, gt_start, _ = _pairs(groups.pred_group, groups.gt_group, groups.n_groups)

    # ---- 3D IoU and IoU matching
    P_, G_ = po[pair_pred], go[pair_gt]
    iou = pair_iou(flat.pred_A, flat.pred_t, flat.pred_scales, flat.gt_A, flat.gt_t, flat.gt_scales,
                   gt_sym[G_], proto.iou_axis, pred_index=P_, gt_index=G_)
    iou_thr = np.array(IOU_THRESHOLDS, dtype=np.float32)
    best = np.full(n_pred, -np.inf, dtype=np.float32)
    if len(pair_pred):  # pairs are pred-major, so each prediction's pairs are contiguous
        starts = np.flatnonzero(np.r_[True, pair_pred[1:] != pair_pred[:-1]])
        best[pair_pred[starts]] = np.maximum.reduceat(iou, starts)
    cand = np.flatnonzero(best > iou_thr.min())  # others can match at no threshold
    keep_pair = np.isin(pair_pred, cand)
    iou_pm, iou_gm = _match_groups(
        cand, groups.pred_group[cand], groups.gt_group, groups.n_groups,
        pair_pred[keep_pair], pair_gt[keep_pair], gt_start, [iou[keep_pair]], "iou", iou_thr, n_pred, n_gt)

    # ---- pose errors and pose matching
    ti = IOU_THRESHOLDS.index(proto.iou_pose_threshold)
    pose_pred = np.flatnonzero(iou_pm[ti])
    gt_keep = iou_gm[ti] if proto.filter_gt_for_pose else np.ones(n_gt, dtype=bool)
    pose_gt = np.flatnonzero(gt_keep)
    # pairs between pose predictions and kept GTs of their group
    pp_g = groups.pred_group[pose_pred]
    kg = groups.gt_group[pose_gt]
    q_pair_pred, q_pair_gt, q_gt_start, _ = _pairs(pp_g, kg, groups.n_groups)
    qP, qG = po[pose_pred[q_pair_pred]], go[pose_gt[q_pair_gt]]
    theta, shift = pose_errors(_rotation_part(flat.pred_A[qP]), flat.pred_t[qP],
                               _rotation_part(flat.gt_A[qG]), flat.gt_t[qG], gt_sym[qG], proto)
    cell_arr = np.array(list(proto.cells().values()), dtype=np.float64)  # POSE_METRICS' order
    pose_pm, _ = _match_groups(
        np.arange(len(pose_pred)), pp_g, kg, groups.n_groups, q_pair_pred, q_pair_gt, q_gt_start,
        [theta, shift], "pose", cell_arr, len(pose_pred), len(pose_gt))

    return Matches(
        num_images=int(flat.num_images), pred_image=flat.pred_image[po], pred_class=flat.pred_class[po],
        pred_score=flat.pred_score[po].astype(np.float64),
        iou_matched=iou_pm[[IOU_THRESHOLDS.index(v) for v in IOU_METRICS.values()]],
        pose_pred=pose_pred, pose_matched=pose_pm, gt_image=flat.gt_image[go], gt_class=flat.gt_class[go],
        pose_gt=pose_gt)


def evaluate_flat(flat: FlatResults, protocol: str | Protocol = "nocs") -> dict[str, Any]:
    """Evaluate concatenated results; see :func:`evaluate`."""
    proto = get_protocol(protocol)
    return _report(match_flat(flat, proto), proto)


def _report(matches: Matches, proto: Protocol) -> dict[str, Any]:
    """The metrics dict of a matching (see :func:`evaluate`)."""
    per_class = class_average_precisions(matches, proto.categories)
    mean, with_gt = class_mean(per_class)
    return {
        "protocol": proto.name,
        "num_images": int(matches.num_images),
        "mean": mean,
        "per_class": per_class,
        "mean_over": with_gt,
        "iou_axis": proto.iou_axis,
        "num_predictions": int(len(matches.pred_class)),
        "num_gt": int(len(matches.gt_class)),
        "protocol_details": proto.describe(),
    }


def evaluate(
    records: Iterable[Mapping[str, Any]], protocol: str | Protocol = "nocs", *,
    score_threshold: float | None = None, top_n: int | None = None,
    bootstrap_resamples: int = 0, bootstrap_level: float = 0.9, bootstrap_seed: int = 0,
) -> dict[str, Any]:
    """Metrics of per-image records (format: :mod:`yopo.evaluation.io`) under ``protocol``.

    Records are validated first (a :class:`yopo.io.DataError` names the image and field).
    ``score_threshold`` drops predictions scored below it and ``top_n`` keeps the best
    ``top_n`` per image, before evaluation (both change pose mAP under the community rules).
    Returns the metrics dict: ``protocol``, ``num_images``, ``mean`` and ``per_class`` with
    IoU25/50/75, 5deg2cm, 5deg5cm, 10deg2cm, 10deg5cm, 10deg10cm, 10deg, 10cm in percent
    (``None`` for a class without GT), plus descriptive extra keys. With ``bootstrap_resamples``
    it also holds ``bootstrap``: the spread, bias and intervals of the means over sets of
    resampled scenes (:func:`yopo.evaluation.bootstrap.bootstrap_intervals`, at ``bootstrap_level``,
    seeded by ``bootstrap_seed``), from the same matching.
    """
    from .bootstrap import bootstrap_intervals, check_bootstrap, scene_groups
    from .io import validate_records

    proto = get_protocol(protocol)
    if bootstrap_resamples:
        check_bootstrap(bootstrap_resamples, bootstrap_level)  # before the work, not after it
    recs = validate_records(records, proto.categories)
    flat = flatten_records(recs)
    idx = _select_predictions(flat, score_threshold, top_n)
    if len(idx) != len(flat.pred_class):
        for f in ("pred_image", "pred_class", "pred_score", "pred_A", "pred_t", "pred_scales"):
            setattr(flat, f, getattr(flat, f)[idx])
    matches = match_flat(flat, proto)
    out = _report(matches, proto)
    out["score_threshold"] = score_threshold
    out["top_n"] = top_n
    if bootstrap_resamples:
        out["bootstrap"] = bootstrap_intervals(matches, proto.categories, bootstrap_resamples, bootstrap_level,
                                               bootstrap_seed, scene_groups([r.get("image_id") for r in recs]))
    return out


__all__ = [
    "IOU_THRESHOLDS", "METRIC_NAMES", "POSE_METRICS", "PROTOCOLS", "Protocol", "get_protocol",
    "pair_iou", "pose_errors", "voc_ap", "evaluate", "evaluate_flat", "flatten_records", "FlatResults",
    "Matches", "match_flat", "class_average_precisions", "class_mean",
    "evaluate_files", "write_metrics",
]


def evaluate_files(paths: Iterable[str], protocol: str | Protocol = "nocs", *, convention: str = "auto",
                   score_threshold: float | None = None, top_n: int | None = None) -> dict[str, Any]:
    """Evaluate our predictions files and/or community result pickles (files or folders)."""
    from .io import load_results, result_files

    proto = get_protocol(protocol)
    paths = list(paths)
    records = load_results(paths, convention=convention, categories=proto.categories)
    out = evaluate(records, proto, score_threshold=score_threshold, top_n=top_n)
    out["source_files"] = [str(p) for p in result_files(paths)]
    if len(out["source_files"]) > 20:
        out["source_files"] = out["source_files"][:3] + [f"... {len(out['source_files'])} files in all"]
    return out


def write_metrics(metrics: Mapping[str, Any], path: str) -> None:
    """Write a metrics dict as JSON atomically (NaN is not allowed; classes without GT are null)."""
    from ..io import write_json_atomic

    write_json_atomic(path, dict(metrics))
