"""2D box utilities in pure torch (no torchvision): format conversion, IoU, GIoU, NMS.

``cxcywh`` boxes are (centre x, centre y, width, height); ``xyxy`` are corners.
The formulas are those of DETR's ``box_ops`` (Rezatofighi et al., GIoU, CVPR 2019).
"""

from __future__ import annotations

import numpy as np
import torch


def box_cxcywh_to_xyxy(b: torch.Tensor) -> torch.Tensor:
    """(..., 4) cxcywh -> xyxy."""
    cx, cy, w, h = b.unbind(-1)
    return torch.stack((cx - 0.5 * w, cy - 0.5 * h, cx + 0.5 * w, cy + 0.5 * h), dim=-1)


def box_xyxy_to_cxcywh(b: torch.Tensor) -> torch.Tensor:
    """(..., 4) xyxy -> cxcywh."""
    x0, y0, x1, y1 = b.unbind(-1)
    return torch.stack(((x0 + x1) / 2, (y0 + y1) / 2, x1 - x0, y1 - y0), dim=-1)


def box_area(b: torch.Tensor) -> torch.Tensor:
    """Area of (..., 4) xyxy boxes."""
    return (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])


def box_iou(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pairwise IoU and union of xyxy boxes a (N, 4) and b (M, 4) -> (N, M) each."""
    area_a, area_b = box_area(a), box_area(b)
    lt = torch.max(a[:, None, :2], b[None, :, :2])
    rb = torch.min(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[..., 0] * wh[..., 1]
    union = area_a[:, None] + area_b[None, :] - inter
    return inter / union, union


def generalized_box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise generalised IoU of xyxy boxes a (N, 4), b (M, 4) -> (N, M), in [-1, 1]."""
    iou, union = box_iou(a, b)
    lt = torch.min(a[:, None, :2], b[None, :, :2])
    rb = torch.max(a[:, None, 2:], b[None, :, 2:])
    wh = (rb - lt).clamp(min=0)
    hull = wh[..., 0] * wh[..., 1]
    return iou - (hull - union) / hull


def elementwise_generalized_box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """GIoU of matched pairs a[i], b[i] of xyxy boxes (N, 4) -> (N,)."""
    lt = torch.max(a[:, :2], b[:, :2])
    rb = torch.min(a[:, 2:], b[:, 2:])
    wh = (rb - lt).clamp(min=0)
    inter = wh[:, 0] * wh[:, 1]
    union = box_area(a) + box_area(b) - inter
    iou = inter / union
    lt2 = torch.min(a[:, :2], b[:, :2])
    rb2 = torch.max(a[:, 2:], b[:, 2:])
    wh2 = (rb2 - lt2).clamp(min=0)
    hull = wh2[:, 0] * wh2[:, 1]
    return iou - (hull - union) / hull


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float,
        classes: torch.Tensor | None = None) -> torch.Tensor:
    """Greedy non-maximum suppression of xyxy ``boxes`` (N, 4) with ``scores`` (N,).

    Returns the indices of the kept boxes by descending score. A box is dropped when its IoU
    with a higher-scored kept box exceeds ``iou_threshold`` (the semantics of
    ``torchvision.ops.nms``, which IDEA DINO's ``PostProcess`` calls); with ``classes`` (N,)
    only boxes of the same class suppress each other (``torchvision.ops.batched_nms``).
    Ties in score keep the earlier box.
    """
    n = int(boxes.shape[0])
    if n == 0:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    order = torch.argsort(scores, descending=True, stable=True)
    b = boxes[order].float()
    iou = box_iou(b, b)[0].nan_to_num(0.0)  # a zero-area box overlaps nothing
    over = (iou > float(iou_threshold)).cpu().numpy()
    if classes is not None:
        c = classes[order].cpu().numpy()
        over &= c[:, None] == c[None, :]
    keep = np.ones(n, dtype=bool)
    for i in range(n):  # N is the kept top-N of one image (100 by default): a short loop
        if keep[i]:
            keep[i + 1:] &= ~over[i, i + 1:]
    return order[torch.from_numpy(np.flatnonzero(keep)).to(order.device)]


def mask_to_box(mask: np.ndarray) -> np.ndarray | None:
    """Tight xyxy box (x2, y2 exclusive, in pixels) of a boolean mask, or None if empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)
