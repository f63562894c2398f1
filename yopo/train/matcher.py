"""6D-aware Hungarian matcher (paper Eq. matching_cost; DINO's HungarianMatcher for the 2D part).

Per image, the cost of assigning prediction q to ground truth g is

    lambda_cls * C_cls + lambda_bbox * L1(b_q, b_g) + lambda_IoU * (-GIoU(b_q, b_g))
        + lambda_trans * ||t_q - t_g||_2 + lambda_rot * geodesic_sym(R_q, R_g)

with C_cls DINO's focal cost at the GT class, boxes in normalised cxcywh (L1) / xyxy (GIoU),
t in metres and the symmetry-aware geodesic in radians
(:func:`yopo.geometry.rotations.symmetric_geodesic_angle`: the angle between the y axes for
targets flagged ``symmetric`` — bottle, bowl, can, and mugs whose handle is not visible —
else the full geodesic; the rotation loss uses the same function).  Scale is not in the cost
(paper).  ``use_3d_costs=False`` (MC off, Table 4) drops the last two terms; they are also
skipped when the outputs carry no pose (plain DINO).  With class-wise rotation the R_q of a
(q, g) pair is q's slice for g's class.  The assignment is scipy's ``linear_sum_assignment``.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from torch import Tensor, nn

from ..geometry.boxes import box_cxcywh_to_xyxy, generalized_box_iou
from ..geometry.rotations import symmetric_geodesic_angle

__all__ = ["HungarianMatcher6D", "build_matcher", "focal_class_cost", "pairwise_rotation_cost", "stages_by_query_count"]


def focal_class_cost(logits: Tensor, tgt_labels: Tensor, alpha: float = 0.25, gamma: float = 2.0) -> Tensor:
    """DINO's focal classification cost (N, G): pos - neg focal terms at each target's class."""
    prob = logits.sigmoid()
    neg = (1 - alpha) * prob.pow(gamma) * (-(1 - prob + 1e-8).log())
    pos = alpha * (1 - prob).pow(gamma) * (-(prob + 1e-8).log())
    return pos[:, tgt_labels] - neg[:, tgt_labels]


def pairwise_rotation_cost(pred_rot: Tensor, tgt_R: Tensor, tgt_labels: Tensor, tgt_symmetric: Tensor) -> Tensor:
    """Symmetry-aware geodesic (N, G) between every prediction and every target.

    pred_rot (N, S, 3, 3) with S = num_classes (class-wise: the slice of the target's class is
    used) or 1; tgt_R (G, 3, 3); tgt_labels (G,) 0-based; tgt_symmetric (G,) bool.
    """
    n, s = pred_rot.shape[:2]
    g = tgt_R.shape[0]
    if s == 1:
        r = pred_rot[:, 0:1].expand(n, g, 3, 3)
    else:
        r = pred_rot[:, tgt_labels.long().clamp(0, s - 1)]  # (N, G, 3, 3)
    return symmetric_geodesic_angle(r, tgt_R[None].to(r.dtype), tgt_symmetric.to(torch.bool)[None].expand(n, g))


def stages_by_query_count(stages: Sequence[Mapping[str, Any]]) -> list[list[int]]:
    """Indices of ``stages`` grouped by query count (``pred_logits.shape[1]``), in first-seen
    order: the stages that can be stacked and computed together."""
    groups: dict[int, list[int]] = {}
    for i, st in enumerate(stages):
        groups.setdefault(int(st["pred_logits"].shape[1]), []).append(i)
    return list(groups.values())


class HungarianMatcher6D(nn.Module):
    """One-to-one assignment of predictions to targets; weights are Eq. (matching_cost)'s lambdas."""

    def __init__(
        self,
        cost_class: float = 2.0,
        cost_bbox: float = 5.0,
        cost_giou: float = 2.0,
        cost_trans: float = 5.0,
        cost_rot: float = 2.0,
        use_3d_costs: bool = True,
        focal_alpha: float = 0.25,
        focal_gamma: float = 2.0,
    ) -> None:
        super().__init__()
        self.cost_class, self.cost_bbox, self.cost_giou = float(cost_class), float(cost_bbox), float(cost_giou)
        self.cost_trans, self.cost_rot = float(cost_trans), float(cost_rot)
        self.use_3d_costs = bool(use_3d_costs)
        self.focal_alpha, self.focal_gamma = float(focal_alpha), float(focal_gamma)

    def cost_matrix(self, outputs: Mapping[str, Tensor], b: int, target: Mapping[str, Tensor]) -> Tensor:
        """The (Q, G) cost of image ``b`` (float, on the outputs' device)."""
        return self._stage_costs([outputs], b, target)[0]

    def _stage_costs(self, stages: Sequence[Mapping[str, Tensor]], b: int, target: Mapping[str, Tensor]) -> Tensor:
        """The (S, Q, G) costs of image ``b`` for S stages with the same number of queries.

        The stages' queries are stacked into one (S * Q, G) computation: the same numbers as S
        separate ones, with S times fewer operations (a CPU step is made of small operations).
        """
        def rows(key: str) -> Tensor:
            return torch.cat([st[key][b] for st in stages]).float() if len(stages) > 1 else stages[0][key][b].float()

        logits, boxes = rows("pred_logits"), rows("pred_boxes")
        labels = target["labels"].long().to(logits.device)
        tboxes = target["boxes"].float().to(logits.device)
        c = self.cost_class * focal_class_cost(logits, labels, self.focal_alpha, self.focal_gamma)
        c = c + self.cost_bbox * torch.cdist(boxes, tboxes, p=1)
        c = c - self.cost_giou * generalized_box_iou(box_cxcywh_to_xyxy(boxes), box_cxcywh_to_xyxy(tboxes))
        if self.use_3d_costs and all("pred_trans" in st and "pred_rot" in st for st in stages):
            t = rows("pred_trans")
            c = c + self.cost_trans * torch.cdist(t, target["t"].float().to(t.device), p=2)
            sym = target.get("symmetric")
            if sym is None:
                sym = torch.zeros(labels.shape, dtype=torch.bool)
            c = c + self.cost_rot * pairwise_rotation_cost(rows("pred_rot"), target["R"].float().to(t.device), labels, sym.to(t.device))
        return c.view(len(stages), -1, c.shape[-1])

    @torch.no_grad()
    def forward(self, outputs: Mapping[str, Any], targets: Sequence[Mapping[str, Tensor]]) -> list[tuple[Tensor, Tensor]]:
        """Per image (prediction indices, target indices), int64 on the CPU, sorted by prediction."""
        return self.match_stages([outputs], targets)[0]

    @torch.no_grad()
    def match_stages(self, stages: Sequence[Mapping[str, Any]], targets: Sequence[Mapping[str, Tensor]]) -> list[list[tuple[Tensor, Tensor]]]:
        """:meth:`forward` of several stages (decoder layers, proposals) at once: per stage, per
        image (prediction indices, target indices).  Stages with different query counts are
        matched in separate groups."""
        out: list[list[tuple[Tensor, Tensor] | None]] = [[None] * len(targets) for _ in stages]
        groups = stages_by_query_count(stages)
        empty = (torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long))
        for b, target in enumerate(targets):
            if int(target["labels"].numel()) == 0:
                for s in range(len(stages)):
                    out[s][b] = empty
                continue
            for members in groups:
                costs = self._stage_costs([stages[s] for s in members], b, target).cpu().numpy()
                for s, c in zip(members, costs):
                    if not np.isfinite(c).all():
                        raise FloatingPointError(f"matcher: non-finite cost for image {b} (NaN/inf in predictions)")
                    i, j = linear_sum_assignment(c)
                    out[s][b] = (torch.as_tensor(i, dtype=torch.long), torch.as_tensor(j, dtype=torch.long))
        return out  # type: ignore[return-value]


def build_matcher(params: Mapping[str, Any]) -> HungarianMatcher6D:
    """The matcher from ``params['matcher']`` (full params dict) and the focal gamma of ``params['loss']``."""
    m = params["matcher"]
    return HungarianMatcher6D(
        cost_class=m["cost_class"],
        cost_bbox=m["cost_bbox"],
        cost_giou=m["cost_giou"],
        cost_trans=m["cost_trans"],
        cost_rot=m["cost_rot"],
        use_3d_costs=m["use_3d_costs"],
        focal_alpha=m["focal_alpha"],
        focal_gamma=params.get("loss", {}).get("focal_gamma", 2.0),
    )
