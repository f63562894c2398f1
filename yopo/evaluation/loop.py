"""A plain per-image, per-pair loop implementation of the same metrics.

It follows the reference codes' structure literally (one image and one class at a time, one
pair at a time) and shares only the scalar kernels with the vectorised evaluator. It exists
as a cross-check in the tests and as the baseline of ``benchmarks/bench_eval.py``; use
:func:`yopo.evaluation.evaluate` for real work.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .nocs_metrics import (
    IOU_METRICS, IOU_THRESHOLDS, METRIC_NAMES, FlatResults, Protocol, _greedy_iou_sequential,
    _greedy_pose_sequential, _rotation_part, get_protocol, pair_iou, pose_errors, voc_ap,
)


def evaluate_loop(flat: FlatResults, protocol: str | Protocol = "nocs") -> dict[str, Any]:
    """Same output (``mean``/``per_class``) as :func:`yopo.evaluation.nocs_metrics.evaluate_flat`."""
    proto = get_protocol(protocol)
    cats = proto.categories
    K = cats.num_classes
    cells = np.array(list(proto.cells().values()))
    thr = np.array(IOU_THRESHOLDS, dtype=np.float32)
    ti = IOU_THRESHOLDS.index(proto.iou_pose_threshold)
    iou_m = {c: [] for c in range(1, K + 1)}
    iou_s = {c: [] for c in range(1, K + 1)}
    pose_m = {c: [] for c in range(1, K + 1)}
    pose_s = {c: [] for c in range(1, K + 1)}
    n_gt = dict.fromkeys(range(1, K + 1), 0)
    n_gt_pose = dict.fromkeys(range(1, K + 1), 0)
    for img in range(flat.num_images):
        gsel = np.flatnonzero(flat.gt_image == img)
        psel = np.flatnonzero(flat.pred_image == img)
        for c in range(1, K + 1):
            g = gsel[flat.gt_class[gsel] == c]
            p = psel[flat.pred_class[psel] == c]
            p = p[np.argsort(flat.pred_score[p])[::-1]]
            hv = flat.gt_handle[g] if proto.use_handle_visibility else np.ones(len(g), dtype=np.int64)
            sym = np.array([cats.is_symmetric(c, h) for h in hv], dtype=bool)
            iou = np.zeros((len(p), len(g)), dtype=np.float32)
            for i in range(len(p)):
                for j in range(len(g)):
                    iou[i, j] = pair_iou(flat.pred_A[p[i]][None], flat.pred_t[p[i]][None], flat.pred_scales[p[i]][None],
                                         flat.gt_A[g[j]][None], flat.gt_t[g[j]][None], flat.gt_scales[g[j]][None],
                                         sym[j:j + 1], proto.iou_axis)[0]
            pm, gm = _greedy_iou_sequential(iou, thr)
            iou_m[c].append(pm)
            iou_s[c].append(flat.pred_score[p].astype(np.float64))
            n_gt[c] += len(g)
            pp = p[pm[ti]]
            gg_mask = gm[ti] if proto.filter_gt_for_pose else np.ones(len(g), dtype=bool)
            gg, gsym = g[gg_mask], sym[gg_mask]
            theta = np.zeros((len(pp), len(gg)))
            shift = np.zeros((len(pp), len(gg)))
            for i in range(len(pp)):
                for j in range(len(gg)):
                    th, sh = pose_errors(_rotation_part(flat.pred_A[pp[i]][None]), flat.pred_t[pp[i]][None],
                                         _rotation_part(flat.gt_A[gg[j]][None]), flat.gt_t[gg[j]][None],
                                         gsym[j:j + 1], proto)
                    theta[i, j], shift[i, j] = th[0], sh[0]
            ppm, _ = _greedy_pose_sequential(theta, shift, cells)
            pose_m[c].append(ppm)
            pose_s[c].append(flat.pred_score[pp].astype(np.float64))
            n_gt_pose[c] += len(gg)
    per_class: dict[str, dict[str, float | None]] = {}
    cols = [IOU_THRESHOLDS.index(v) for v in IOU_METRICS.values()]
    for c in range(1, K + 1):
        name = cats.class_name(c)
        if n_gt[c] == 0:
            per_class[name] = {m: None for m in METRIC_NAMES}
            continue
        a = voc_ap(np.concatenate(iou_m[c], axis=1)[cols], np.concatenate(iou_s[c]), n_gt[c])
        b = voc_ap(np.concatenate(pose_m[c], axis=1), np.concatenate(pose_s[c]), n_gt_pose[c])
        per_class[name] = {m: float(v) * 100 for m, v in zip(METRIC_NAMES, list(a) + list(b))}
    with_gt = [n for n, v in per_class.items() if v["IoU50"] is not None]
    mean = {m: (float(np.mean([per_class[n][m] for n in with_gt])) if with_gt else None) for m in METRIC_NAMES}
    return {"protocol": proto.name, "num_images": flat.num_images, "mean": mean, "per_class": per_class}
