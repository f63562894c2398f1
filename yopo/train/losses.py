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

num_boxes is the batch's GT count, all-reduced and divided by the world size when
``torch.distributed`` is initialised, at least 1 (as DINO).  Keys in ``weight_dict`` a batch
does not produce (no DN queries, no GT) are filled with zeros so logs keep their columns.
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
from .matcher import HungarianMatcher6D, build_matcher

__all__ = [
    "DETECTION_TERMS",
    "POSE_TERMS",
    "is_pose_term",
    "SetCriterion",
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
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    loss = ce * (1 - p_t) ** gamma
    if alpha >= 0:
        loss = (alpha * targets + (1 - alpha) * (1 - targets)) * loss
    return loss.sum() / num_boxes


def _num_boxes(targets: Sequence[Mapping[str, Tensor]], device: torch.device) -> float:
    n = torch.as_tensor([float(sum(int(t["labels"].numel()) for t in targets))], device=device)
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        torch.distributed.all_reduce(n)
        n = n / torch.distributed.get_world_size()
    return max(float(n.item()), 1.0)


def _flat_index(indices: Sequence[tuple[Tensor, Tensor]], device: torch.device) -> tuple[Tensor, Tensor]:
    batch = torch.cat([torch.full_like(src, i) for i, (src, _) in enumerate(indices)]).to(device)
    src = torch.cat([src for src, _ in indices]).to(device)
    return batch, src


def _gather_targets(targets: Sequence[Mapping[str, Tensor]], indices: Sequence[tuple[Tensor, Tensor]], key: str, device: torch.device) -> Tensor:
    return torch.cat([t[key][j.to(t[key].device)] for t, (_, j) in zip(targets, indices)]).to(device)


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

    # ------------------------------------------------------------------ single terms
    def loss_labels(self, outputs, targets, indices, num_boxes) -> dict[str, Tensor]:
        logits = outputs["pred_logits"].float()
        onehot = torch.zeros_like(logits)
        b, q = _flat_index(indices, logits.device)
        if b.numel():
            labels = _gather_targets(targets, indices, "labels", logits.device).long()
            onehot[b, q, labels] = 1.0
        return {"loss_ce": sigmoid_focal_loss(logits, onehot, num_boxes, self.focal_alpha, self.focal_gamma)}

    def loss_boxes(self, outputs, targets, indices, num_boxes) -> dict[str, Tensor]:
        boxes = outputs["pred_boxes"].float()
        b, q = _flat_index(indices, boxes.device)
        if b.numel() == 0:
            z = boxes.sum() * 0.0
            return {"loss_bbox": z, "loss_giou": z}
        src = boxes[b, q]
        tgt = _gather_targets(targets, indices, "boxes", boxes.device).float()
        l1 = F.l1_loss(src, tgt, reduction="none").sum() / num_boxes
        giou = (1 - elementwise_generalized_box_iou(box_cxcywh_to_xyxy(src), box_cxcywh_to_xyxy(tgt))).sum() / num_boxes
        return {"loss_bbox": l1, "loss_giou": giou}

    def loss_pose(self, outputs, targets, indices, num_boxes) -> dict[str, Tensor]:
        centre = outputs["pred_center"].float()
        dev = centre.device
        b, q = _flat_index(indices, dev)
        if b.numel() == 0:
            z = sum(outputs[k].float().sum() for k in ("pred_center", "pred_depth", "pred_rot", "pred_size")) * 0.0
            return {k: z for k in POSE_TERMS}
        labels = _gather_targets(targets, indices, "labels", dev).long()
        tgt_c = _gather_targets(targets, indices, "center2d", dev).float()
        if all("depth" in t for t in targets):
            tgt_z = _gather_targets(targets, indices, "depth", dev).float()
        else:
            tgt_z = _gather_targets(targets, indices, "t", dev).float()[:, 2]
        tgt_R = _gather_targets(targets, indices, "R", dev).float()
        tgt_s = _gather_targets(targets, indices, "size", dev).float()
        if all("symmetric" in t for t in targets):
            sym = _gather_targets(targets, indices, "symmetric", dev).bool()
        else:
            sym = torch.zeros_like(labels, dtype=torch.bool)
        R = select_class_slice(outputs["pred_rot"][b, q].float(), labels)
        s = select_class_slice(outputs["pred_size"][b, q].float(), labels)
        return {
            "loss_center2d": F.l1_loss(centre[b, q], tgt_c, reduction="none").sum() / num_boxes,
            "loss_depth": ((outputs["pred_depth"][b, q].float() - tgt_z) ** 2).sum() / num_boxes,
            "loss_rot": symmetric_geodesic_angle(R, tgt_R, sym).sum() / num_boxes,
            "loss_scale": ((s - tgt_s) ** 2).sum() / num_boxes,
        }

    def stage_losses(self, outputs, targets, indices, num_boxes, pose: bool) -> dict[str, Tensor]:
        """All terms of one stage (no suffix)."""
        out = self.loss_labels(outputs, targets, indices, num_boxes)
        out.update(self.loss_boxes(outputs, targets, indices, num_boxes))
        if pose and "pred_center" in outputs:
            out.update(self.loss_pose(outputs, targets, indices, num_boxes))
        return out

    # ------------------------------------------------------------------ all stages
    def forward(self, outputs: Mapping[str, Any], targets: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        """Unweighted loss terms of every stage (keys with DINO's suffixes); weights in ``self.weight_dict``."""
        device = outputs["pred_logits"].device
        num_boxes = _num_boxes(targets, device)
        losses: dict[str, Tensor] = {}

        def add(stage_out: Mapping[str, Any], suffix: str, indices=None, norm: float = num_boxes, pose: bool = self.pose) -> None:
            if indices is None:
                indices = self.matcher(stage_out, targets)
            for k, v in self.stage_losses(stage_out, targets, indices, norm, pose).items():
                losses[k + suffix] = v

        add(outputs, "")
        for i, aux in enumerate(outputs.get("aux_outputs") or []):
            add(aux, f"_{i}")
        if outputs.get("interm_outputs") is not None:
            add(outputs["interm_outputs"], "_interm")
        dn_meta = outputs.get("dn_meta")
        if dn_meta and dn_meta.get("output_known_lbs_bboxes") is not None and int(dn_meta.get("pad_size", 0)) > 0:
            dn_out = dn_meta["output_known_lbs_bboxes"]
            dn_idx = dn_positive_indices([int(t["labels"].numel()) for t in targets], dn_meta)
            norm = num_boxes * int(dn_meta["num_dn_group"])
            add(dn_out, "_dn", dn_idx, norm, self.dn_pose_loss)
            for i, aux in enumerate(dn_out.get("aux_outputs") or []):
                add(aux, f"_dn_{i}", dn_idx, norm, self.dn_pose_loss)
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
