"""Schedules as pure functions of the optimizer step, so that a resumed run applies exactly the
learning rates and loss weights of an uninterrupted one.

DINO's StepLR (12 epochs, lr x 0.1 after epoch 11), a cosine, or warm-up-stable-decay (a constant lr,
then a linear cool-down from the first drop epoch to the end), each with an optional linear warm-up
(:class:`LRSchedule`); the pose-loss warm-up of the CPU-sized model (:func:`pose_loss_factor`).
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import torch

from ..io import ConfigError

__all__ = ["LR_SCHEDULES", "LRSchedule", "pose_loss_factor"]

LR_SCHEDULES = ("step", "cosine", "wsd")


def pose_loss_factor(step: int, warmup_steps: int, warmup_start: int = 0, scale_before_drop: float = 1.0,
                     lr_dropped: bool = True) -> float:
    """Factor on every pose loss weight before optimizer step ``step`` (0-based): 0 for the first
    ``warmup_start`` steps (detection only), then a linear ramp to 1 over ``warmup_steps``
    (``train.pose_loss_warmup_start`` / ``pose_loss_warmup_steps``), times ``scale_before_drop``
    (``train.pose_loss_scale_before_drop``) while the lr has not had its first drop (``lr_dropped``,
    :meth:`LRSchedule.drops_passed`). A pure function of the step and the schedule, so a resumed run
    ramps exactly as an uninterrupted one."""
    done = step + 1 - int(warmup_start)
    if done <= 0:
        return 0.0
    f = 1.0 if warmup_steps <= 0 else min(1.0, done / int(warmup_steps))
    return f if lr_dropped else f * float(scale_before_drop)


class LRSchedule:
    """Learning-rate factor as a pure function of the optimizer step (0-based, before the step).

    ``step`` kind (DINO StepLR, stepped per epoch): factor = gamma ** (number of drop epochs <= epoch),
    epoch = step // steps_per_epoch. ``cosine``: half cosine from 1 to ``min_lr_ratio`` over the run.
    ``wsd`` (warm-up-stable-decay): 1 until the first of ``drop_epochs``, then linear to
    ``min_lr_ratio`` at the end of the run; that start counts as the first drop (:meth:`drops_passed`).
    Without drop epochs both ``step`` and ``wsd`` keep the lr constant (e.g. an RFT stage with
    ``finetune.lr_drop_epochs: []``).
    All are multiplied by a linear warm-up from 1/warmup to 1 over the first ``warmup_steps``.
    """

    def __init__(self, kind: str, steps_per_epoch: int, total_steps: int, drop_epochs: Sequence[int] = (),
                 gamma: float = 0.1, warmup_steps: int = 0, min_lr_ratio: float = 0.0) -> None:
        if kind not in LR_SCHEDULES:
            raise ConfigError(f"train.lr_schedule: {kind!r} is not allowed; allowed values: "
                              + ", ".join(repr(k) for k in LR_SCHEDULES))
        self.kind = kind
        self.steps_per_epoch = max(1, int(steps_per_epoch))
        self.total_steps = max(1, int(total_steps))
        self.drop_epochs = sorted(int(e) for e in drop_epochs)
        self.gamma = float(gamma)
        self.warmup_steps = int(warmup_steps)
        self.min_lr_ratio = float(min_lr_ratio)

    def factor(self, step: int, budget_progress: float | None = None) -> float:
        """``budget_progress`` (fraction of a time budget spent, ``train.budget_schedule``): the
        schedule runs at the faster of the step count and the budget, so that a run stopped by
        its budget still reaches its drops (the drop epochs become fractions of the run)."""
        if self.kind == "step":
            f = self.gamma ** self.drops_passed(step, budget_progress)
        elif self.kind == "wsd":
            f = 1.0
            if self.drops_passed(step, budget_progress):  # the cool-down has begun (never without drop epochs)
                start = self.drop_epochs[0] * self.steps_per_epoch / self.total_steps  # as a fraction of the run
                progress = min(self._progress(step, budget_progress), 1.0)
                done = max(0.0, (progress - start) / max(1.0 - start, 1e-12))
                f = 1.0 - (1.0 - self.min_lr_ratio) * done  # done <= 1: progress is capped at 1
        else:
            progress = min(self._progress(step, budget_progress), 1.0)
            f = self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
        if self.warmup_steps > 0 and step < self.warmup_steps:
            f *= (step + 1) / self.warmup_steps
        return f

    def _progress(self, step: int, budget_progress: float | None) -> float:
        progress = step / self.total_steps
        return progress if budget_progress is None else max(progress, float(budget_progress))

    def drops_passed(self, step: int, budget_progress: float | None = None) -> int:
        """Number of lr drops before optimizer step ``step`` (always 0 for ``cosine``; at most 1 for
        ``wsd``: the start of its cool-down)."""
        if self.kind == "cosine":
            return 0
        # drops when epoch = step // steps_per_epoch reaches e, i.e. progress >= e / epochs
        epochs = self.total_steps / self.steps_per_epoch
        progress = self._progress(step, budget_progress)
        drop_epochs = self.drop_epochs[:1] if self.kind == "wsd" else self.drop_epochs
        return sum(1 for e in drop_epochs if progress * epochs >= e - 1e-9)

    def apply(self, optimizer: torch.optim.Optimizer, step: int, budget_progress: float | None = None) -> None:
        f = self.factor(step, budget_progress)
        for g in optimizer.param_groups:
            g["lr"] = g["initial_lr"] * f

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
                "drop_epochs": list(self.drop_epochs), "gamma": self.gamma, "warmup_steps": self.warmup_steps,
                "min_lr_ratio": self.min_lr_ratio}
