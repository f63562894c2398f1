"""YOPO set criterion: DINO's detection losses plus the pose losses of Eq. (L_total).

Terms (all *unweighted* in the returned dict; the weights are in ``weight_dict``):

========================  ==========================================================  ==========
key                        definition (sum over matched pairs / num_boxes)             weight
========================  ==========================================================  ==========
``loss_ce``                sigmoid focal loss (alpha, gamma), one-hot over classes,    ``cls``
                           unmatched queries = background; summed over (query, class)
``loss_bbox``              L1 of normalised cxcywh boxes                               ``bbox``
``loss_giou``              1 - GIoU                                                    ``giou``
``loss_center2d``          L1 of c_norm vs the projected centre (u/W, v/H)            ``center2d``
``loss_depth``             squared error of z (metres)                                 ``depth``
``loss_rot``               symmetry-aware geodesic angle (radians), the matcher's      ``rot``
                           definition (:func:`symmetric_geodesic_angle`)
``loss_scale``             squared L2 norm of the metric size error (metres)           ``scale``
========================  ==========================================================  ==========

"L2" of the paper is read as the squared error (``nn.MSELoss`` semantics, summed over the
three size components).  With class-wise heads the rotation and size slice of the matched
GT's class is supervised (in training the GT class selects the slice, so a query is not
penalised through another class's slice while its classification is still wrong).

Stages, with DINO's key suffixes: final layer (no suffix), every auxiliary decoder layer
``_{i}`` (i = 0..L-2, each re-matched), the proposal stage ``_interm`` (encoder top-K,
re-matched; weights times ``interm_coef``) and the denoising queries ``_dn`` / ``_dn_{i}``
with DINO's fixed assignment (positive query of group g for GT j), normalised by
num_boxes x groups; DN classification runs over all DN queries (negatives and padding are
background) and DN box losses over the positives.  The DN queries also get the pose losses
when ``dn_pose_loss`` is true (default: their GT is known, and it supervises the pose head on
well-localised boxes from the first step; ``model.pose_head.dn_pose_loss``).

The stages that share a query count and a normaliser (final, aux and interm; the DN stages) are
stacked and computed together (:meth:`SetCriterion.group_losses`), as the matcher does
(:meth:`~yopo.train.matcher.HungarianMatcher6D.match_stages`): the same numbers as one stage at a
time, with a third of the operations, which made a tiny CPU step 1.11x faster.

num_boxes is the batch's GT count, all-reduced and divided by the world size when
``torch.distributed`` is initialised, at least 1 (as DINO); with gradient accumulation,
:func:`accumulation_weights` re-weighs the micro-batches to the step's box count.  Keys in
``weight_dict`` a batch does not produce (no DN queries, no GT) are filled with zeros so logs keep
their columns.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..geometry.boxes import box_cxcywh_to_xyxy, elementwise_generalized_box_iou
from ..geometry.rotations import symmetric_geodesic_angle
from ..model.denoising import dn_positive_indices
from ..model.pose_head import select_class_slice
from .matcher import HungarianMatcher6D, build_matcher, stages_by_query_count

__all__ = [
    "DETECTION_TERMS",
    "POSE_TERMS",
    "is_pose_term",
    "SetCriterion",
    "accumulation_weights",
    "sigmoid_focal_loss",
    "total_loss",
    "split_by_stage",
    "build_criterion",
]

# loss key -> params['loss'] weight name
DETECTION_TERMS = {"loss_ce": "cls", "loss_bbox": "bbox", "loss_giou": "giou"}
POSE_TERMS = {"loss_center2d": "center2d", "loss_depth": "depth", "loss_rot": "rot", "loss_scale": "scale"}


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, num_boxes: float, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """Focal loss (Lin et al.) summed over every (query, class) entry, divided by ``num_boxes``.

    Equal to DINO's ``sigmoid_focal_loss(...).mean(1).sum() / num_boxes * num_queries``.
    """
    return _focal_terms(logits, targets, alpha, gamma).sum() / num_boxes


def _focal_terms(logits: Tensor, targets: Tensor, alpha: float, gamma: float) -> Tensor:
    """The focal loss of every entry (same shape as ``logits``)."""
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss


def _mean_over_ranks(counts: Sequence[float], device: torch.device) -> list[float]:
    """``counts`` summed over the ``torch.distributed`` ranks and divided by the world size (as
    float32, the arithmetic of DINO's ``num_boxes``); unchanged when not distributed."""
    n = torch.as_tensor([float(c) for c in counts], dtype=torch.float32, device=device)
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.all_reduce(n)
        n = n / torch.distributed.get_world_size()
    return [float(v) for v in n.tolist()]


def _box_count(targets: Sequence[Mapping[str, Tensor]]) -> int:
    return sum(int(t["labels"].numel()) for t in targets)


def _num_boxes(targets: Sequence[Mapping[str, Tensor]], device: torch.device) -> float:
    return max(_mean_over_ranks([_box_count(targets)], device)[0], 1.0)


def accumulation_weights(micro_targets: Sequence[Sequence[Mapping[str, Tensor]]], device: torch.device | str) -> list[float]:
    """The factor on each micro-batch's total loss of one optimizer step with gradient accumulation.

    :class:`SetCriterion` divides a batch's losses by its own ``num_boxes``.  One big batch divides
    the sum over all its images by the box count of all of them, so averaging the micro-batches'
    losses (``1 / accumulation``) would weigh a box of a micro-batch with few boxes more than one
    of a crowded micro-batch.  With micro-batch m's ``num_boxes`` n_m (over the ranks, at least 1,
    as the criterion computes it) and the step's N = max(sum of the n_m before the clamp, 1), the
    factor n_m / N makes the accumulated gradient the big batch's (exactly so without denoising
    queries, whose group count depends on the batch).  Every rank gets the same factors.
    """
    device = torch.device(device)
    counts = _mean_over_ranks([_box_count(t) for t in micro_targets], device)
    step = max(sum(counts), 1.0)
    return [max(c, 1.0) / step for c in counts]


def _batch_targets(targets: Sequence[Mapping[str, Tensor]], device: torch.device, pose: bool) -> dict[str, Tensor]:
    """The batch's targets concatenated over images (one tensor per key, on ``device``), with
    ``offset`` (B,): the index of each image's first target."""
    counts = [int(t["labels"].numel()) for t in targets]
    offsets = torch.zeros(len(targets), dtype=torch.long)
    if len(counts) > 1:
        offsets[1:] = torch.cumsum(torch.as_tensor(counts[:-1], dtype=torch.long), 0)

    def cat(key: str) -> Tensor:
        return torch.cat([t[key].to(device) for t in targets])

    out = {"offset": offsets, "labels": cat("labels").long(), "boxes": cat("boxes").float()}
    if pose:
        out["center2d"] = cat("center2d").float()
        out["depth"] = cat("depth").float() if all("depth" in t for t in targets) else cat("t").float()[:, 2]
        out["R"] = cat("R").float()
        out["size"] = cat("size").float()
        if all("symmetric" in t for t in targets):
            out["symmetric"] = cat("symmetric").bool()
        else:
            out["symmetric"] = torch.zeros_like(out["labels"], dtype=torch.bool)
    return out


def _pair_index(stage_indices: Sequence[Sequence[tuple[Tensor, Tensor]]], offsets: Tensor, device: torch.device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Flat (stage, image, query, target) indices of every matched pair of several stages; the
    target index is into :func:`_batch_targets`' concatenation."""
    s, b, q, t = [], [], [], []
    for si, indices in enumerate(stage_indices):
        for bi, (src, tgt) in enumerate(indices):
            s.append(torch.full_like(src, si))
            b.append(torch.full_like(src, bi))
            q.append(src)
            t.append(tgt + offsets[bi])
    if not q:
        z = torch.zeros(0, dtype=torch.long, device=device)
        return z, z, z, z
    return tuple(torch.cat(x).to(device) for x in (s, b, q, t))  # type: ignore[return-value]


class SetCriterion(nn.Module):
    """Losses of one YOPO (or plain DINO) forward; see the module docstring.

    Args:
        num_classes: logits per query.
        matcher: the Hungarian matcher (used for the final, aux and interm stages).
        weights: ``params['loss']``-style mapping with cls, bbox, giou, center2d, depth, rot, scale.
        num_decoder_layers: L; the aux stages are layers 0..L-2.
        pose: compute the pose terms (false for plain DINO).
        dn_pose_loss: also apply the pose terms to the DN queries.
        with_interm / with_dn: the model has a proposal stage / DN queries (sets ``weight_dict``).
        interm_coef: multiplies every weight of the proposal stage (DINO's interm_loss_coef).
    """

    def __init__(
        self,
        num_classes: int,
        matcher: HungarianMatcher6D,
        weights: Mapping[str, float],
        num_decoder_layers: int = 6,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
        pose: bool = True,
        dn_pose_loss: bool = True,
        with_interm: bool = True,
        with_dn: bool = True,
        interm_coef: float = 1.0,
    ) -> None:
        super().__init__()
        self.num_classes = int(num_classes)
        self.matcher = matcher
        self.focal_alpha, self.focal_gamma = float(focal_alpha), float(focal_gamma)
        self.pose = bool(pose)
        self.dn_pose_loss = bool(dn_pose_loss) and self.pose
        self.num_decoder_layers = int(num_decoder_layers)
        terms = dict(DETECTION_TERMS, **(POSE_TERMS if self.pose else {}))
        base = {k: float(weights[w]) for k, w in terms.items()}
        wd: dict[str, float] = dict(base)
        for i in range(self.num_decoder_layers - 1):
            wd.update({f"{k}_{i}": v for k, v in base.items()})
        if with_interm:
            wd.update({f"{k}_interm": v * float(interm_coef) for k, v in base.items()})
        if with_dn:
            dn_terms = base if self.dn_pose_loss else {k: base[k] for k in DETECTION_TERMS}
            wd.update({f"{k}_dn": v for k, v in dn_terms.items()})
            for i in range(self.num_decoder_layers - 1):
                wd.update({f"{k}_dn_{i}": v for k, v in dn_terms.items()})
        self.weight_dict = wd

    # ------------------------------------------------------------------ stage groups
    def group_losses(
        self,
        stages: Sequence[Mapping[str, Any]],
        targets: Sequence[Mapping[str, Tensor]],
        stage_indices: Sequence[Sequence[tuple[Tensor, Tensor]]],
        num_boxes: float,
        pose: bool,
        batch_targets: Mapping[str, Tensor] | None = None,
    ) -> list[dict[str, Tensor]]:
        """All terms (no suffix) of several stages with the same query count and normaliser.

        The stages' predictions are stacked, (S, B, Q, ...), and every term is computed once over
        all their matched pairs, then summed per stage: the same numbers as one computation per
        stage, with S times fewer (small) operations.
        """
        n_stages = len(stages)
        logits = torch.stack([st["pred_logits"].float() for st in stages])
        dev = logits.device
        pose = pose and all("pred_center" in st for st in stages)
        tg = batch_targets if batch_targets is not None else _batch_targets(targets, dev, pose)
        s, b, q, t = _pair_index(stage_indices, tg["offset"], dev)
        labels = tg["labels"][t]
        onehot = torch.zeros_like(logits)
        onehot[s, b, q, labels] = 1.0
        terms = {"loss_ce": _focal_terms(logits, onehot, self.focal_alpha, self.focal_gamma).flatten(1).sum(1) / num_boxes}

        def per_stage(pair_values: Tensor, *stacked: Tensor) -> Tensor:
            if s.numel() == 0:  # no GT in the batch: zeros that keep the heads in the graph
                return sum(x.sum() for x in stacked) * torch.zeros(n_stages, device=dev)
            return torch.zeros(n_stages, device=dev, dtype=pair_values.dtype).index_add(0, s, pair_values) / num_boxes

        def pairs(key: str) -> tuple[Tensor, Tensor]:
            stacked = torch.stack([st[key].float() for st in stages])
            return stacked[s, b, q], stacked

        boxes, boxes_all = pairs("pred_boxes")
        tboxes = tg["boxes"][t]
        terms["loss_bbox"] = per_stage((boxes - tboxes).abs().sum(-1), boxes_all)
        giou = elementwise_generalized_box_iou(box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(tboxes))
        terms["loss_giou"] = per_stage(1 - giou, boxes_all)
        if pose:
            centre, centre_all = pairs("pred_center")
            depth, depth_all = pairs("pred_depth")
            rot, rot_all = pairs("pred_rot")
            size, size_all = pairs("pred_size")
            R = select_class_slice(rot, labels)
            sz = select_class_slice(size, labels)
            terms["loss_center2d"] = per_stage((centre - tg["center2d"][t]).abs().sum(-1), centre_all)
            terms["loss_depth"] = per_stage((depth - tg["depth"][t]) ** 2, depth_all)
            terms["loss_rot"] = per_stage(symmetric_geodesic_angle(R, tg["R"][t], tg["symmetric"][t]), rot_all)
            terms["loss_scale"] = per_stage(((sz - tg["size"][t]) ** 2).sum(-1), size_all)
        return [{k: v[i] for k, v in terms.items()} for i in range(n_stages)]

    # ------------------------------------------------------------------ all stages
    def forward(self, outputs: Mapping[str, Any], targets: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        """Unweighted loss terms of every stage (keys with DINO's suffixes); weights in ``self.weight_dict``."""
        device = outputs["pred_logits"].device
        num_boxes = _num_boxes(targets, device)
        tg = _batch_targets(targets, device, self.pose and "pred_center" in outputs)
        losses: dict[str, Tensor] = {}

        def add(stages: Sequence[Mapping[str, Any]], suffixes: Sequence[str], stage_indices, norm: float, pose: bool) -> None:
            # stages that share a query count are computed together (the matcher does the same)
            for members in stages_by_query_count(stages):
                group = self.group_losses([stages[i] for i in members], targets, [stage_indices[i] for i in members],
                                          norm, pose, tg)
                for i, stage_terms in zip(members, group):
                    losses.update({k + suffixes[i]: v for k, v in stage_terms.items()})

        # matched stages: final layer, auxiliary layers, proposals; each re-matched
        stages = [outputs, *(outputs.get("aux_outputs") or [])]
        suffixes = ["", *(f"_{i}" for i in range(len(stages) - 1))]
        if outputs.get("interm_outputs") is not None:
            stages.append(outputs["interm_outputs"])
            suffixes.append("_interm")
        add(stages, suffixes, self.matcher.match_stages(stages, targets), num_boxes, self.pose)
        dn_meta = outputs.get("dn_meta")
        if dn_meta and dn_meta.get("output_known_lbs_bboxes") is not None and int(dn_meta.get("pad_size", 0)) > 0:
            dn_out = dn_meta["output_known_lbs_bboxes"]
            dn_idx = dn_positive_indices([int(t["labels"].numel()) for t in targets], dn_meta)
            dn_stages = [dn_out, *(dn_out.get("aux_outputs") or [])]
            dn_suffixes = ["_dn", *(f"_dn_{i}" for i in range(len(dn_stages) - 1))]
            add(dn_stages, dn_suffixes, [dn_idx] * len(dn_stages), num_boxes * int(dn_meta["num_dn_group"]), self.dn_pose_loss)
        zero = outputs["pred_logits"].sum() * 0.0
        for k in self.weight_dict:
            losses.setdefault(k, zero)
        return losses


def is_pose_term(key: str) -> bool:
    """True for a pose loss key of any stage (``loss_rot``, ``loss_rot_0``, ``loss_depth_dn_interm`` ...)."""
    return any(key == n or key.startswith(n + "_") for n in POSE_TERMS)


def total_loss(loss_dict: Mapping[str, Tensor], weight_dict: Mapping[str, float]) -> Tensor:
    """Eq. (L_total) summed over stages: sum of weight_dict[k] * loss_dict[k] over the weighted keys."""
    keys = [k for k in weight_dict if k in loss_dict]
    if not keys:
        raise KeyError("total_loss: no key of weight_dict is in loss_dict")
    return sum(loss_dict[k] * weight_dict[k] for k in keys)


def split_by_stage(loss_dict: Mapping[str, Tensor]) -> dict[str, dict[str, float]]:
    """Regroup a flat loss dict by stage for logging: {'final', 'aux_0', ..., 'interm', 'dn', 'dn_0', ...}."""
    names = sorted(set(DETECTION_TERMS) | set(POSE_TERMS), key=len, reverse=True)
    out: dict[str, dict[str, float]] = {}
    for key, value in loss_dict.items():
        term = next((n for n in names if key == n or key.startswith(n + "_")), None)
        if term is None:
            continue
        suffix = key[len(term):].lstrip("_")
        stage = "final" if suffix == "" else ("aux_" + suffix if suffix.isdigit() else suffix)
        out.setdefault(stage, {})[term] = float(value.detach()) if isinstance(value, Tensor) else float(value)
    return out


def build_criterion(params: Mapping[str, Any], num_classes: int) -> SetCriterion:
    """The criterion of a params dict (full params: ``model``, ``matcher``, ``loss``)."""
    model, loss, head = params["model"], params["loss"], params["model"]["pose_head"]
    return SetCriterion(
        num_classes=num_classes,
        matcher=build_matcher(params),
        weights=loss,
        num_decoder_layers=model["dec_layers"],
        focal_alpha=loss["focal_alpha"],
        focal_gamma=loss["focal_gamma"],
        pose=head["enabled"],
        dn_pose_loss=head["dn_pose_loss"],
        with_interm=True,
        with_dn=model["dn"]["enabled"],
        interm_coef=loss.get("interm_coef", 1.0),
    )
