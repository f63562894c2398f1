"""Error analysis of a detector's predictions: what keeps its mAP low.

Three questions a user asks when a model scores low, answered on evaluation records that carry
2D boxes (``pred_boxes`` and ``gt_boxes``, xyxy pixels, as
:func:`yopo.postprocess.to_prediction_records` writes them when the targets have boxes):

* **Where are the false positives?** :func:`error_breakdown` walks each image's predictions
  in descending score and labels every one by its best 2D overlap (a TIDE-like taxonomy):
  ``tp`` (first prediction of the right class on a GT), ``dup`` (right class, on a GT that an
  earlier prediction already took), ``wrong_class`` (on a GT of another class), ``loc``
  (overlaps a GT, below the threshold) and ``background``. Counted among the top K predictions
  pooled over all images (K = a multiple of the GT count), this shows which kind of error
  outranks the true positives, and so costs AP.
* **Which pose component costs the most?** :func:`substitute_ground_truth` replaces one or
  more predicted components (depth ``z``, image centre ``uv``, rotation ``rot``, ``size``) of
  every prediction that overlaps a GT by that GT's value; re-scoring the records with
  :func:`yopo.evaluation.evaluate` then bounds what a perfect component would give.
  :func:`pose_errors_of_detections` gives the raw errors (depth in metres, centre in pixels,
  rotation in degrees by the protocol's symmetry rule, relative size error) of each GT's best
  detection.
* **Where does the depth error come from?** A monocular network can read depth from the
  apparent size of an object and a belief about its metric size. :func:`depth_error_sources`
  measures how much of the relative depth error of those detections a linear fit on their 2D
  box-scale error (and their size error) explains, and :func:`class_mean_size_depth` the depth
  that a perfect reader of apparent size would get with only the class-mean size: the
  monocular ambiguity of unseen instances.

All are measurements, not metrics of the paper: they use 2D overlaps (so they separate
detection from pose) and never change how :func:`~yopo.evaluation.evaluate` scores.
"""

from __future__ import annotations

import copy
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch

from ..geometry.boxes import box_area, box_iou
from .nocs_metrics import Protocol, get_protocol, pose_errors

__all__ = ["ERROR_KINDS", "POSE_COMPONENTS", "box_iou_2d", "label_detections", "error_breakdown",
           "substitute_ground_truth", "pose_errors_of_detections", "depth_error_sources", "class_mean_size_depth"]

ERROR_KINDS = ("tp", "dup", "wrong_class", "loc", "background")
POSE_COMPONENTS = ("z", "uv", "rot", "size")


def box_iou_2d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, M) IoU of xyxy boxes ``a`` (N, 4) and ``b`` (M, 4); 0 where the union is empty."""
    a = torch.as_tensor(np.asarray(a, dtype=np.float64).reshape(-1, 4))
    b = torch.as_tensor(np.asarray(b, dtype=np.float64).reshape(-1, 4))
    iou, union = box_iou(a, b)
    return torch.where(union > 0, iou, torch.zeros_like(iou)).numpy()


def _boxes(rec: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    where = f"image {rec.get('image_id')!r}"
    for key in ("pred_boxes", "gt_boxes"):
        if rec.get(key) is None:
            raise ValueError(f"error analysis needs 2D boxes: record of {where} has no {key!r} "
                             "(records from yopo.postprocess.to_prediction_records with dataset targets have both)")
    return np.asarray(rec["pred_boxes"], dtype=np.float64), np.asarray(rec["gt_boxes"], dtype=np.float64)


def label_detections(rec: Mapping[str, Any], iou_threshold: float = 0.5,
                     loc_threshold: float = 0.1) -> list[tuple[float, str]]:
    """``(score, kind)`` of every prediction of one record, in descending score (see module doc).

    A GT is taken by the first (highest-scored) prediction of its class with IoU >= ``iou_threshold``
    (the best-overlapping free GT when several qualify); ``loc`` means max IoU with any GT in
    [``loc_threshold``, ``iou_threshold``) and no better label.
    """
    pred_boxes, gt_boxes = _boxes(rec)
    scores = np.asarray(rec["pred_scores"], dtype=np.float64).reshape(-1)
    pcls = np.asarray(rec["pred_class_ids"]).reshape(-1)
    gcls = np.asarray(rec["gt_class_ids"]).reshape(-1)
    iou = box_iou_2d(pred_boxes, gt_boxes)
    taken = np.zeros(len(gcls), dtype=bool)
    out: list[tuple[float, str]] = []
    for i in np.argsort(-scores, kind="stable"):
        same = (gcls == pcls[i]) & (iou[i] >= iou_threshold)
        free = same & ~taken
        if free.any():
            j = int(np.flatnonzero(free)[np.argmax(iou[i, free])])
            taken[j] = True
            kind = "tp"
        elif same.any():
            kind = "dup"
        elif len(gcls) and iou[i].max() >= iou_threshold:
            kind = "wrong_class"
        elif len(gcls) and iou[i].max() >= loc_threshold:
            kind = "loc"
        else:
            kind = "background"
        out.append((float(scores[i]), kind))
    return out


def error_breakdown(records: Sequence[Mapping[str, Any]], iou_threshold: float = 0.5,
                    loc_threshold: float = 0.1, top_factors: Iterable[float] = (0.5, 1.0, 2.0, 4.0)) -> dict[str, Any]:
    """Counts of each error kind among the top ``f x n_gt`` predictions pooled over all images.

    Returns ``{"n_gt", "n_pred", "iou_threshold", "recall" (fraction of GTs taken by some
    prediction at any score), "top": [{"factor", "k", "min_score", <kind>: count, ...}, ...]}``.
    """
    labelled: list[tuple[float, str]] = []
    n_gt = 0
    for rec in records:
        n_gt += len(np.asarray(rec["gt_class_ids"]).reshape(-1))
        labelled += label_detections(rec, iou_threshold, loc_threshold)
    labelled.sort(key=lambda sk: -sk[0])
    kinds = [k for _, k in labelled]
    top = []
    for f in top_factors:
        k = min(len(kinds), max(1, int(round(f * n_gt))))
        head = kinds[:k]
        row: dict[str, Any] = {"factor": float(f), "k": k, "min_score": labelled[k - 1][0] if k else None}
        row.update({kind: head.count(kind) for kind in ERROR_KINDS})
        top.append(row)
    return {"n_gt": n_gt, "n_pred": len(kinds), "iou_threshold": iou_threshold,
            "recall": kinds.count("tp") / n_gt if n_gt else float("nan"), "top": top}


def _best_gt(rec: Mapping[str, Any], min_iou: float) -> np.ndarray:
    """Index of the best-overlapping GT of each prediction (-1 below ``min_iou``)."""
    pred_boxes, gt_boxes = _boxes(rec)
    if len(gt_boxes) == 0 or len(pred_boxes) == 0:
        return np.full(len(pred_boxes), -1)
    iou = box_iou_2d(pred_boxes, gt_boxes)
    j = iou.argmax(axis=1)
    return np.where(iou[np.arange(len(j)), j] >= min_iou, j, -1)


def substitute_ground_truth(records: Sequence[Mapping[str, Any]], components: Iterable[str],
                            min_iou: float = 0.3) -> list[dict[str, Any]]:
    """Copies of ``records`` whose predictions take the given components from their best-overlapping GT.

    ``z``: the prediction's translation is rescaled along its ray to the GT depth (its image
    centre kept); ``uv``: the translation moves onto the GT's ray at the predicted depth;
    ``rot``: R = GT R; ``size``: size = GT size. Predictions overlapping no GT with 2D IoU >=
    ``min_iou`` keep their values (they are false positives whatever their pose). The class and
    score are never changed, so the detection ranking is the model's.
    """
    comps = list(components)
    bad = [c for c in comps if c not in POSE_COMPONENTS]
    if bad:
        raise ValueError(f"unknown pose component(s) {bad}; valid: {', '.join(POSE_COMPONENTS)}")
    out = []
    for rec in records:
        r = copy.deepcopy(dict(rec))
        match = _best_gt(r, min_iou)
        sel = np.flatnonzero(match >= 0)
        if len(sel):
            j = match[sel]
            t = np.array(r["pred_t"], dtype=np.float64).reshape(-1, 3)
            gt_t = np.asarray(r["gt_t"], dtype=np.float64).reshape(-1, 3)
            if "z" in comps:
                t[sel] *= (gt_t[j, 2] / t[sel, 2])[:, None]
            if "uv" in comps:
                t[sel] = gt_t[j] / gt_t[j, 2:3] * t[sel, 2:3]
            r["pred_t"] = t
            for comp, key in (("rot", "R"), ("size", "size")):
                if comp in comps:
                    v = np.array(r[f"pred_{key}"], dtype=np.float64)
                    v[sel] = np.asarray(r[f"gt_{key}"], dtype=np.float64)[j]
                    r[f"pred_{key}"] = v
        out.append(r)
    return out


def pose_errors_of_detections(records: Sequence[Mapping[str, Any]], protocol: str | Protocol = "nocs",
                              iou_threshold: float = 0.5, focal_px: float | None = None) -> dict[str, np.ndarray]:
    """Errors of each GT's highest-scored detection of its class with 2D IoU >= ``iou_threshold``.

    Returns arrays over the found GTs: ``class_id``, ``z`` (signed predicted - GT depth, m),
    ``uv`` (image-plane centre error: normalised camera coordinates, times ``focal_px`` when
    given), ``rot_deg`` (the protocol's rotation error,
    :func:`yopo.evaluation.nocs_metrics.pose_errors`: the y-axis angle for symmetric instances),
    ``size_rel`` (mean |pred / GT - 1| over the three extents); ``z_gt`` (GT depth, m),
    ``box_scale`` (signed sqrt(pred / GT 2D box area) - 1) and ``size_scale`` (signed
    ||pred size|| / ||GT size|| - 1); and ``found`` / ``n_gt`` counts.
    """
    proto = get_protocol(protocol)
    keys = ("class_id", "symmetric", "pred_R", "pred_t", "pred_size", "gt_R", "gt_t", "gt_size")
    acc: dict[str, list] = {k: [] for k in keys + ("box_scale",)}  # one entry per found GT
    n_gt = 0
    for rec in records:
        pred_boxes, gt_boxes = _boxes(rec)
        gcls = np.asarray(rec["gt_class_ids"]).reshape(-1)
        n_gt += len(gcls)
        if len(pred_boxes) == 0 or len(gcls) == 0:
            continue
        pcls = np.asarray(rec["pred_class_ids"]).reshape(-1)
        scores = np.asarray(rec["pred_scores"], dtype=np.float64).reshape(-1)
        iou = box_iou_2d(pred_boxes, gt_boxes)
        pred_area, gt_area = (box_area(torch.as_tensor(b)).numpy() for b in (pred_boxes, gt_boxes))
        handle = np.asarray(rec.get("gt_handle_visibility", np.ones(len(gcls)))).reshape(-1)
        sym = proto.categories.symmetric_mask(gcls, handle if proto.use_handle_visibility else None)
        for j in range(len(gcls)):
            ok = (pcls == gcls[j]) & (iou[:, j] >= iou_threshold)
            if not ok.any():
                continue
            i = int(np.flatnonzero(ok)[np.argmax(scores[ok])])
            acc["class_id"].append(int(gcls[j]))
            acc["symmetric"].append(bool(sym[j]))
            # a pair matched at IoU >= threshold has positive areas (box_iou gives inverted boxes no overlap)
            acc["box_scale"].append(float(np.sqrt(pred_area[i] / max(gt_area[j], 1e-12))) - 1.0)
            for key in ("R", "t", "size"):
                acc[f"pred_{key}"].append(np.asarray(rec[f"pred_{key}"][i], dtype=np.float64))
                acc[f"gt_{key}"].append(np.asarray(rec[f"gt_{key}"][j], dtype=np.float64))
    R = {k: np.array(acc[k], dtype=np.float64).reshape(-1, 3, 3) for k in ("pred_R", "gt_R")}
    v = {k: np.array(acc[k], dtype=np.float64).reshape(-1, 3) for k in ("pred_t", "gt_t", "pred_size", "gt_size")}
    pt, gt = v["pred_t"], v["gt_t"]
    rot, _ = pose_errors(R["pred_R"], pt, R["gt_R"], gt, np.array(acc["symmetric"], dtype=bool), proto)
    return {
        "class_id": np.array(acc["class_id"], dtype=np.int64), "z": pt[:, 2] - gt[:, 2],
        "uv": np.linalg.norm(pt[:, :2] / pt[:, 2:3] - gt[:, :2] / gt[:, 2:3], axis=1) * (focal_px or 1.0),
        "rot_deg": rot, "size_rel": np.mean(np.abs(v["pred_size"] / v["gt_size"] - 1.0), axis=1),
        "z_gt": gt[:, 2], "box_scale": np.array(acc["box_scale"], dtype=np.float64),
        "size_scale": np.linalg.norm(v["pred_size"], axis=1) / np.linalg.norm(v["gt_size"], axis=1) - 1.0,
        "found": np.asarray(len(acc["class_id"])), "n_gt": np.asarray(n_gt),
    }


def _r2(y: np.ndarray, *xs: np.ndarray) -> float | None:
    """Fraction of the variance of ``y`` explained by a least-squares fit on ``xs`` and a constant."""
    if len(y) <= len(xs) + 1 or float(np.var(y)) == 0.0:
        return None
    X = np.stack([*xs, np.ones_like(y)], axis=1)
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    return float(1.0 - np.var(y - X @ coef) / np.var(y))


def depth_error_sources(errs: Mapping[str, np.ndarray], threshold_m: float = 0.10) -> dict[str, Any]:
    """How far the depth error of :func:`pose_errors_of_detections`' detections follows their 2D box.

    A depth read from apparent size makes the relative depth error about minus the relative
    box-scale error; a depth read with a wrong belief of metric size follows the size error.
    Returns medians of |relative depth error| (``rel_z``), |``box_scale``| and |``size_scale``|;
    ``r2_box`` / ``r2_box_size``: the variance of the relative depth error explained by a linear
    fit on the box-scale error (and the size-scale error); ``within``: the fraction of the
    detections with |depth error| < ``threshold_m``. None where there are too few detections.
    """
    n = len(errs["z"])
    if n == 0:
        return {"n": 0, "rel_z": None, "box_scale": None, "size_scale": None, "r2_box": None,
                "r2_box_size": None, "within": None, "threshold_m": threshold_m}
    rel_z = np.asarray(errs["z"], dtype=np.float64) / np.asarray(errs["z_gt"], dtype=np.float64)
    box, size = np.asarray(errs["box_scale"], dtype=np.float64), np.asarray(errs["size_scale"], dtype=np.float64)
    return {"n": n, "rel_z": float(np.median(np.abs(rel_z))), "box_scale": float(np.median(np.abs(box))),
            "size_scale": float(np.median(np.abs(size))), "r2_box": _r2(rel_z, box),
            "r2_box_size": _r2(rel_z, box, size),
            "within": float(np.mean(np.abs(errs["z"]) < threshold_m)), "threshold_m": threshold_m}


def class_mean_size_depth(records: Sequence[Mapping[str, Any]], threshold_m: float = 0.10) -> dict[str, Any]:
    """The depth error of a perfect reader of apparent size that knows only the class-mean size.

    Apparent size fixes size / depth, so with the mean size s_c of the class (over these records'
    GTs) in place of the instance's s, the depth read is z s_c / s (s = ||size||). Returns the
    median |error| (m) and the fraction within ``threshold_m`` over every GT: what a depth from
    apparent size alone would still miss on instances not seen in training (a network may do
    better where shape tells it the instance's size).
    """
    cls, z, s = [], [], []
    for rec in records:
        for c, t, size in zip(np.asarray(rec["gt_class_ids"]).reshape(-1), np.asarray(rec["gt_t"]).reshape(-1, 3),
                              np.asarray(rec["gt_size"]).reshape(-1, 3)):
            cls.append(int(c))
            z.append(float(t[2]))
            s.append(float(np.linalg.norm(size)))
    if not cls:
        return {"n": 0, "median_m": None, "within": None, "threshold_m": threshold_m}
    cls_a, z_a, s_a = np.array(cls), np.array(z), np.array(s)
    mean = {c: float(s_a[cls_a == c].mean()) for c in set(cls)}
    err = z_a * (np.array([mean[c] for c in cls]) / s_a - 1.0)
    return {"n": len(cls), "median_m": float(np.median(np.abs(err))),
            "within": float(np.mean(np.abs(err) < threshold_m)), "threshold_m": threshold_m}
