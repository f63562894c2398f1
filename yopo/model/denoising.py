"""Contrastive DeNoising (CDN) queries of DINO, on any device.

For a batch whose largest image has G ground-truth boxes, ``groups`` CDN groups are built;
group g occupies queries [2gG, 2(g+1)G): G positives (small box noise) then G negatives
(larger noise), image-wise GT j at offset j (slots beyond an image's GT count are padding:
zero label embedding, box logit 0).  pad_size P = 2 * G * groups.

Number of groups (reference rule): with n = 2 * dn_number, groups = n // (2G) if n >= 100,
else n; at least 1 (also when no image has a GT).

Noise (box_noise_scale s, label_noise_ratio r):
* label: each DN query's label is replaced, with probability r / 2, by a uniform random class
  in [0, num_classes);
* box: xyxy corners move by sign * u * (w/2, h/2, w/2, h/2) * s with u ~ U[0, 1) for
  positives, U[1, 2) for negatives, random sign per coordinate; clamped to [0, 1]; back to
  cxcywh; fed to the decoder as inverse_sigmoid (eps 1e-3).
Attention mask (True = blocked), (P + Q)^2: matching queries cannot see DN queries; a DN
group cannot see the other groups.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import Tensor, nn

from .transformer import inverse_sigmoid

__all__ = ["num_dn_groups", "prepare_cdn", "split_dn", "dn_post_process", "dn_positive_indices"]


def num_dn_groups(dn_number: int, max_gt: int) -> int:
    """Groups of CDN queries for a batch whose largest image has ``max_gt`` boxes."""
    n = 2 * int(dn_number)
    if max_gt == 0:
        return 1
    if n >= 100:
        n = n // (2 * max_gt)
    return max(n, 1)


def _cxcywh_to_xyxy(b: Tensor) -> Tensor:
    return torch.cat([b[..., :2] - b[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2], -1)


def _xyxy_to_cxcywh(b: Tensor) -> Tensor:
    return torch.cat([(b[..., :2] + b[..., 2:]) / 2, b[..., 2:] - b[..., :2]], -1)


def prepare_cdn(
    targets: Sequence[dict[str, Tensor]],
    dn_number: int,
    label_noise_ratio: float,
    box_noise_scale: float,
    num_queries: int,
    num_classes: int,
    label_enc: nn.Embedding,
    generator: torch.Generator | None = None,
) -> tuple[Tensor, Tensor, Tensor, dict[str, Any]]:
    """Build the CDN queries.

    targets: per image ``labels`` (n,) int64 and ``boxes`` (n, 4) cxcywh in [0, 1].
    Returns (dn_query_label (B, P, D), dn_query_bbox (B, P, 4) logits, attn_mask (P+Q, P+Q) bool,
    dn_meta {pad_size, num_dn_group, single_pad}).  All tensors on ``label_enc``'s device.
    """
    dev = label_enc.weight.device
    dtype = label_enc.weight.dtype
    d = label_enc.weight.shape[1]
    bsz = len(targets)
    counts = [int(t["labels"].numel()) for t in targets]
    g_max = max(counts) if counts else 0
    groups = num_dn_groups(dn_number, g_max)
    pad = 2 * g_max * groups
    labels = torch.cat([t["labels"].to(dev).long().view(-1) for t in targets]) if bsz else torch.zeros(0, dtype=torch.long, device=dev)
    boxes = torch.cat([t["boxes"].to(dev, dtype).view(-1, 4) for t in targets]) if bsz else torch.zeros(0, 4, device=dev, dtype=dtype)
    batch_idx = torch.cat([torch.full((c,), i, dtype=torch.long, device=dev) for i, c in enumerate(counts)]) if bsz else labels
    within = torch.cat([torch.arange(c, device=dev) for c in counts]) if bsz else labels
    n_gt = labels.numel()

    # one block per (group, polarity): index k = 2g + polarity, rows of all GT of the batch
    nblk = 2 * groups
    lab = labels.repeat(nblk)
    box = boxes.repeat(nblk, 1)
    negative = torch.zeros(nblk, n_gt, dtype=torch.bool, device=dev)
    negative[1::2] = True
    negative = negative.view(-1)
    if label_noise_ratio > 0 and lab.numel():
        p = torch.rand(lab.shape, device=dev, generator=generator)
        flip = p < label_noise_ratio * 0.5
        lab = torch.where(flip, torch.randint(0, num_classes, lab.shape, device=dev, generator=generator), lab)
    if box_noise_scale > 0 and box.numel():
        xyxy = _cxcywh_to_xyxy(box)
        half = box[:, 2:].repeat(1, 2) / 2
        sign = torch.randint(0, 2, box.shape, device=dev, generator=generator).to(dtype) * 2.0 - 1.0
        part = torch.rand(box.shape, device=dev, generator=generator, dtype=dtype)
        part = (part + negative[:, None].to(dtype)) * sign
        xyxy = (xyxy + part * half * box_noise_scale).clamp(min=0.0, max=1.0)
        box = _xyxy_to_cxcywh(xyxy)

    query_label = torch.zeros(bsz, pad, d, device=dev, dtype=dtype)
    query_bbox = torch.zeros(bsz, pad, 4, device=dev, dtype=dtype)
    if n_gt:
        blk = torch.arange(nblk, device=dev).repeat_interleave(n_gt)
        slot = blk * g_max + within.repeat(nblk)
        bid = batch_idx.repeat(nblk)
        query_label[bid, slot] = label_enc(lab)
        query_bbox[bid, slot] = inverse_sigmoid(box)

    size = pad + num_queries
    attn_mask = torch.zeros(size, size, dtype=torch.bool, device=dev)
    attn_mask[pad:, :pad] = True
    step = 2 * g_max
    for g in range(groups):
        lo, hi = g * step, (g + 1) * step
        attn_mask[lo:hi, :lo] = True
        attn_mask[lo:hi, hi:pad] = True
    dn_meta = {"pad_size": pad, "num_dn_group": groups, "single_pad": g_max}
    return query_label, query_bbox, attn_mask, dn_meta


def split_dn(tensor: Tensor, dn_meta: dict[str, Any] | None, dim: int = 1) -> tuple[Tensor | None, Tensor]:
    """Split a per-query tensor (DN queries first along ``dim``) into (DN part, matching part)."""
    pad = int(dn_meta["pad_size"]) if dn_meta else 0
    if pad == 0:
        return None, tensor
    n = tensor.shape[dim]
    return tensor.narrow(dim, 0, pad), tensor.narrow(dim, pad, n - pad)


def dn_post_process(layer_logits: Sequence[Tensor], layer_boxes: Sequence[Tensor], dn_meta: dict[str, Any] | None) -> tuple[list[Tensor], list[Tensor]]:
    """Split per-layer predictions; stores the DN part in ``dn_meta['output_known_lbs_bboxes']``
    ({pred_logits, pred_boxes, aux_outputs}, last layer + earlier layers) and returns the
    matching parts."""
    logits, boxes, dn_logits, dn_boxes = [], [], [], []
    for lg, bx in zip(layer_logits, layer_boxes):
        dl, ml = split_dn(lg, dn_meta)
        db, mb = split_dn(bx, dn_meta)
        logits.append(ml)
        boxes.append(mb)
        if dl is not None:
            dn_logits.append(dl)
            dn_boxes.append(db)
    if dn_meta is not None and dn_logits:
        dn_meta["output_known_lbs_bboxes"] = {
            "pred_logits": dn_logits[-1],
            "pred_boxes": dn_boxes[-1],
            "aux_outputs": [{"pred_logits": a, "pred_boxes": b} for a, b in zip(dn_logits[:-1], dn_boxes[:-1])],
        }
    return logits, boxes


def dn_positive_indices(num_gt: Sequence[int], dn_meta: dict[str, Any]) -> list[tuple[Tensor, Tensor]]:
    """Fixed DN assignment: per image (query indices within the DN part, GT indices), the
    positive query of group g for GT j being g * 2G + j (the reference criterion's rule)."""
    groups, g_max = int(dn_meta["num_dn_group"]), int(dn_meta["single_pad"])
    out = []
    for n in num_gt:
        if n == 0 or g_max == 0:
            out.append((torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)))
            continue
        t = torch.arange(n)
        q = (torch.arange(groups) * 2 * g_max).unsqueeze(1) + t
        out.append((q.flatten(), t.repeat(groups)))
    return out
