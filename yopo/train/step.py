"""The model-specific part of a training step, ``step_fn(model, batch) -> (total, terms)``, for YOPO:
move the batch, forward, ``SetCriterion``, Eq. (L_total). The loop (:mod:`yopo.train.engine`)
does not know about poses, which keeps it testable with tiny stand-ins.
"""

from __future__ import annotations

from typing import Any, Sequence

import torch
from torch import nn

__all__ = ["YopoStep"]


def _to_float32(obj: Any) -> Any:
    """Floating tensors in a nested output structure as float32 (others unchanged)."""
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.is_floating_point() and obj.dtype != torch.float32 else obj
    if isinstance(obj, dict):
        return {k: _to_float32(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_float32(v) for v in obj)
    return obj


def _to_device(obj: Any, device: torch.device) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, dict):
        return {k: _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_device(v, device) for v in obj)
    return obj


class YopoStep:
    """``step_fn`` of the YOPO model: batch ``(images, masks, targets)`` from
    ``yopo.data.dataset.collate_fn`` -> ``model(images, masks, K, image_sizes, targets)`` ->
    ``SetCriterion`` -> Eq. (L_total) summed over stages (``yopo.train.losses.total_loss``).

    Returns ``(total, terms)``: every loss term of the criterion whose weight is not 0, unweighted
    (final layer, auxiliary layers ``_i``, proposals ``_interm``, denoising ``_dn*``), all checked for
    finiteness; :meth:`log_filter` keeps the final-layer terms for the logs (the other stages would add ~40
    columns; ``yopo.train.losses.split_by_stage`` regroups them when needed).
    """

    def __init__(self, criterion: nn.Module, device: torch.device | str) -> None:
        self.criterion = criterion
        self.device = torch.device(device)
        # factor on every pose term's weight (pose_loss_factor of train.pose_loss_warmup_*; the Trainer sets it per step)
        self.pose_weight = 1.0

    @staticmethod
    def log_filter(key: str) -> bool:
        from .losses import DETECTION_TERMS, POSE_TERMS

        return key in DETECTION_TERMS or key in POSE_TERMS

    def accumulation_weights(self, batches: Sequence[Any]) -> list[float]:
        """The factor on each micro-batch's total of one optimizer step: its box count over the
        step's (:func:`yopo.train.losses.accumulation_weights`), so that accumulation gives the big
        batch's gradient where ``1 / accumulation`` would over-weigh the boxes of sparse images."""
        from .losses import accumulation_weights

        return accumulation_weights([targets for _, _, targets in batches], self.device)

    def __call__(self, model: nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        from .losses import total_loss

        images, masks, targets = batch
        images = images.to(self.device, non_blocking=True)
        masks = masks.to(self.device, non_blocking=True)
        targets = [_to_device(t, self.device) for t in targets]
        intrinsics = torch.stack([t["K"] for t in targets]).to(images.dtype)
        image_sizes = torch.stack([t["size_hw"] for t in targets])
        outputs = model(images, masks, intrinsics, image_sizes, targets)
        # The losses run in float32 outside autocast: the Hungarian matcher hands its cost matrix to
        # scipy (no bfloat16 in numpy) and arccos / focal terms are fragile in 16-bit.
        with torch.autocast(self.device.type, enabled=False):
            loss_dict = self.criterion(_to_float32(outputs), targets)
        weight_dict = self.criterion.weight_dict
        if self.pose_weight != 1.0:
            from .losses import is_pose_term

            weight_dict = {k: w * self.pose_weight if is_pose_term(k) else w for k, w in weight_dict.items()}
        total = total_loss(loss_dict, weight_dict)
        # pose terms are logged while their warm-up weight is still 0
        terms = {k: v for k, v in loss_dict.items() if self.criterion.weight_dict.get(k, 0) != 0}
        return total, terms
