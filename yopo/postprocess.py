"""Inference post-processing: network outputs -> per-image 9D detections -> evaluation records.

Selection (``mode``):

* ``"pairs"`` (default, DINO's ``PostProcess``): scores = sigmoid(logits) over all
  (query, class) pairs; the ``top_n`` best pairs per image are kept, so one query may appear
  with several classes (each with that class's rotation/size slice when class-wise).
* ``"argmax"``: one detection per query, with its best class; the ``top_n`` best queries.

Then detections scored below ``score_threshold`` are dropped and, if ``nms_iou`` is set,
non-maximum suppression removes boxes overlapping a higher-scored kept box by more than that 2D
IoU (IDEA DINO's ``PostProcess(nms_iou_threshold)``: class-agnostic, off by default; with
``nms_class_wise`` only boxes of the same class suppress each other). The paper evaluates
without it (end-to-end set prediction); it is there for models whose one-to-one matching has
not yet learnt to suppress duplicates, such as a short CPU run.  How many are kept matters:
under the community (``nocs``) protocol every kept detection enters the per-class AP, and a
low-scored duplicate of a true positive in another class is a false positive of that class,
while more detections can also raise recall; ``evaluation.top_n`` / ``score_threshold`` in
params.yaml set N and the threshold (DINO keeps 300 of 900 x 91; our default is 100), and
``evaluation.selection`` / ``nms_iou`` / ``nms_class_wise`` the rest (:class:`PostprocessOptions`).

For each detection: the class id (**1-based**, the datasets' ids), its score, the 2D box in
pixels (xyxy, scaled by the unpadded input size or by ``box_sizes``), R (3, 3), t (3,) metres
from Eq. (back-projection), and the metric size (3,) — R and size from the slice of the
detection's class when the heads are class-wise. The size head regresses in linear space
without a bound, and a low-scored pair can read a slice that its class never trained, so each
extent is clamped to at least :data:`MIN_SIZE_M`: a metric box must have a volume, and the
evaluator rejects a non-positive extent as invalid input.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from .geometry.boxes import box_cxcywh_to_xyxy, nms

__all__ = ["postprocess", "to_prediction_records", "PostprocessOptions", "check_selection", "SELECT_MODES", "MIN_SIZE_M"]

MIN_SIZE_M = 1e-3  # the smallest predicted extent (1 mm): far below any object of the datasets

SELECT_MODES = ("pairs", "argmax")


def check_selection(
    mode: str = "pairs",
    nms_iou: float | None = None,
    top_n: int | None = None,
    score_threshold: float | None = None,
    names: Mapping[str, str] | None = None,
) -> None:
    """Range checks of the selection settings, the rules of params.schema.yaml's ``evaluation``:
    ``mode`` in :data:`SELECT_MODES`, ``nms_iou`` None or a 2D IoU in (0, 1), ``top_n`` an
    integer >= 1, ``score_threshold`` a finite score in [0, 1] (None: not checked).

    ``ValueError`` naming the setting as ``names`` spells it (``{'top_n': '--top-n'}``; default
    the argument's name). Used by :func:`postprocess` and :class:`PostprocessOptions`.
    """
    names = dict(names or {})

    def name(key: str) -> str:
        return names.get(key, key)

    if mode not in SELECT_MODES:
        raise ValueError(f"{name('mode')} {mode!r} not in {SELECT_MODES}")
    if nms_iou is not None and not 0.0 < float(nms_iou) < 1.0:  # NaN fails too
        raise ValueError(f"{name('nms_iou')} {nms_iou}: a 2D IoU in (0, 1), or null for no NMS")
    if top_n is not None and not (_is_integral(top_n) and top_n >= 1):
        # top_n = 0 would silently keep no detection, and 2.5 is not a count
        raise ValueError(f"{name('top_n')} {top_n}: must be an integer, at least 1 (detections kept per image)")
    if score_threshold is not None and not (
        isinstance(score_threshold, numbers.Real) and math.isfinite(score_threshold) and 0.0 <= score_threshold <= 1.0
    ):
        raise ValueError(f"{name('score_threshold')} {score_threshold}: must be a score in [0, 1]")


def _is_integral(value: Any) -> bool:
    """Whether ``value`` is a whole number (an int, or a float such as 100.0; not a bool)."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and float(value).is_integer()


@dataclass(frozen=True)
class PostprocessOptions:
    """How raw outputs become detections: the keyword arguments of :func:`postprocess` that
    params.yaml's ``evaluation`` section sets (``top_n``, ``score_threshold``, ``selection``,
    ``nms_iou``, ``nms_class_wise``), so inference, the in-training evaluator and the benchmarks
    read them in one place. Construction range-checks them (:func:`check_selection`; a
    ``ValueError`` names ``evaluation.<field>``)."""

    top_n: int = 100
    score_threshold: float = 0.0
    mode: str = "pairs"
    nms_iou: float | None = None
    nms_class_wise: bool = False

    def __post_init__(self) -> None:
        check_selection(self.mode, self.nms_iou, self.top_n, self.score_threshold,
                        {k: f"evaluation.{k}" for k in ("nms_iou", "top_n", "score_threshold")}
                        | {"mode": "evaluation.selection"})

    @classmethod
    def from_params(cls, evaluation: Mapping[str, Any] | None, **overrides: Any) -> "PostprocessOptions":
        """The options of a params ``evaluation`` section; ``overrides`` that are not None win."""
        ev = dict(evaluation or {})
        nms_iou = ev.get("nms_iou")
        top_n = ev.get("top_n", 100)
        values = {
            # a whole number as an int; anything else as given, for __post_init__ to name it (int() would truncate)
            "top_n": int(top_n) if _is_integral(top_n) else top_n,
            "score_threshold": float(ev.get("score_threshold", 0.0)),
            "mode": str(ev.get("selection", "pairs")),
            "nms_iou": None if nms_iou is None else float(nms_iou),
            "nms_class_wise": bool(ev.get("nms_class_wise", False)),
        }
        values.update({k: v for k, v in overrides.items() if v is not None})
        if values["nms_iou"] is not None and float(values["nms_iou"]) <= 0.0:
            values["nms_iou"] = None  # an override of 0 (or DINO's -1) turns a configured NMS off
        return cls(**values)

    def kwargs(self) -> dict[str, Any]:
        """Keyword arguments for :func:`postprocess`."""
        return asdict(self)


def _wh(sizes: Tensor) -> Tensor:
    s = torch.as_tensor(sizes, dtype=torch.float32)
    return torch.stack((s[:, 1], s[:, 0], s[:, 1], s[:, 0]), dim=-1)  # (B, 4) as W, H, W, H


@torch.no_grad()
def postprocess(
    outputs: Mapping[str, Any],
    image_sizes: Tensor | Sequence[Sequence[int]],
    top_n: int = 100,
    score_threshold: float = 0.0,
    mode: str = "pairs",
    box_sizes: Tensor | Sequence[Sequence[int]] | None = None,
    nms_iou: float | None = None,
    nms_class_wise: bool = False,
) -> list[dict[str, np.ndarray]]:
    """Per-image detections from the final-layer outputs of :class:`yopo.model.yopo.YOPO`.

    Args:
        outputs: the model's dict (``pred_logits``, ``pred_boxes`` and, with the pose head,
            ``pred_rot``, ``pred_trans``, ``pred_size``).
        image_sizes: (B, 2) unpadded input (H, W) the boxes are normalised by.
        top_n: detections kept per image (at most queries x classes, or queries).
        score_threshold: minimum score kept: a score equal to it is kept (``score >=
            threshold``, as the module docstring and the evaluator's selection have it).
        mode: ``"pairs"`` or ``"argmax"`` (see the module docstring).
        box_sizes: (B, 2) (H, W) to scale the 2D boxes to instead (e.g. the original image).
        nms_iou: None (default, as the paper) or a 2D IoU in (0, 1): greedy NMS over the
            selected detections (:func:`yopo.geometry.boxes.nms`).
        nms_class_wise: NMS only between detections of the same class.

    Returns per image a dict of numpy arrays (n detections, sorted by descending score):
    ``class_ids`` (n,) int64 1-based, ``scores`` (n,), ``boxes`` (n, 4) xyxy pixels and, with
    the pose head, ``R`` (n, 3, 3), ``t`` (n, 3) metres, ``size`` (n, 3) metres.
    """
    check_selection(mode, nms_iou, top_n, score_threshold,
                    {k: f"postprocess: {k}" for k in ("mode", "nms_iou", "top_n", "score_threshold")})
    logits = outputs["pred_logits"].float()
    bsz, nq, nc = logits.shape
    prob = logits.sigmoid()
    scale = _wh(box_sizes if box_sizes is not None else image_sizes).to(logits.device)
    boxes = box_cxcywh_to_xyxy(outputs["pred_boxes"].float()) * scale[:, None, :]
    has_pose = "pred_rot" in outputs
    results = []
    for b in range(bsz):
        if mode == "pairs":
            k = min(int(top_n), nq * nc)
            scores, idx = prob[b].flatten().topk(k)
            q, c = idx // nc, idx % nc
        else:
            best, cls = prob[b].max(dim=-1)
            k = min(int(top_n), nq)
            scores, q = best.topk(k)
            c = cls[q]
        keep = scores >= score_threshold
        scores, q, c = scores[keep], q[keep], c[keep]
        if nms_iou is not None:
            kept = nms(boxes[b, q], scores, nms_iou, c if nms_class_wise else None)
            scores, q, c = scores[kept], q[kept], c[kept]
        res = {
            "class_ids": (c + 1).cpu().numpy().astype(np.int64),
            "scores": scores.cpu().numpy().astype(np.float64),
            "boxes": boxes[b, q].cpu().numpy().astype(np.float64),
        }
        if has_pose:
            rot, size = outputs["pred_rot"][b, q].float(), outputs["pred_size"][b, q].float()
            s = rot.shape[1]
            sl = c if s > 1 else torch.zeros_like(c)
            ar = torch.arange(len(q), device=rot.device)
            res["R"] = rot[ar, sl].cpu().numpy().astype(np.float64)
            res["size"] = np.maximum(size[ar, sl].cpu().numpy().astype(np.float64), MIN_SIZE_M)
            res["t"] = outputs["pred_trans"][b, q].float().cpu().numpy().astype(np.float64)
        results.append(res)
    return results


def _np(x: Any, dtype=np.float64) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=dtype)


def to_prediction_records(
    detections: Sequence[Mapping[str, np.ndarray]],
    targets: Sequence[Mapping[str, Any]],
    image_ids: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """Evaluation records (``yopo.evaluation.io.write_predictions``) from detections + targets.

    The GT fields come from each target: ``labels`` (0-based, written 1-based as
    ``gt_class_ids``), ``R``, ``t`` (metres), ``size`` (metres), ``handle_visible`` (default 1),
    ``boxes`` (cxcywh normalised -> xyxy pixels by ``size_hw``, when present); the image id is
    ``image_ids[i]`` or the target's ``image_id``.
    """
    if len(detections) != len(targets):
        raise ValueError(f"to_prediction_records: {len(detections)} detections for {len(targets)} targets")
    records = []
    for i, (det, tgt) in enumerate(zip(detections, targets)):
        image_id = image_ids[i] if image_ids is not None else tgt.get("image_id")
        if image_id is None:  # str(None) would give every such image the same id 'None'
            raise ValueError(f"to_prediction_records: no image id for image {i} (pass image_ids or targets[i]['image_id'])")
        if isinstance(image_id, Tensor):
            image_id = image_id.item()
        n = len(_np(tgt["labels"], np.int64))
        rec = {
            "image_id": str(image_id),
            "gt_class_ids": _np(tgt["labels"], np.int64).reshape(n) + 1,
            "gt_R": _np(tgt["R"]).reshape(n, 3, 3),
            "gt_t": _np(tgt["t"]).reshape(n, 3),
            "gt_size": _np(tgt["size"]).reshape(n, 3),
            "gt_handle_visibility": _np(tgt.get("handle_visible", np.ones(n)), np.int64).reshape(n),
            "pred_class_ids": det["class_ids"],
            "pred_scores": det["scores"],
            "pred_R": det.get("R", np.zeros((len(det["class_ids"]), 3, 3))),
            "pred_t": det.get("t", np.zeros((len(det["class_ids"]), 3))),
            "pred_size": det.get("size", np.zeros((len(det["class_ids"]), 3))),
            "pred_boxes": det["boxes"],
        }
        if "boxes" in tgt and "size_hw" in tgt:
            hw = _np(tgt["size_hw"]).reshape(2)
            gb = box_cxcywh_to_xyxy(torch.as_tensor(_np(tgt["boxes"]).reshape(n, 4)))
            rec["gt_boxes"] = gb.numpy() * np.array([hw[1], hw[0], hw[1], hw[0]])
        records.append(rec)
    return records
