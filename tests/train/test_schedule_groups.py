"""The lr schedule applied to DINO's two parameter groups."""

from __future__ import annotations

import pytest

from yopo.train.optim import build_adamw, build_param_groups
from yopo.train.schedule import LRSchedule

from .toy import ToyModel


def test_schedule_keeps_the_backbone_at_its_own_lr_through_warmup_and_drop():
    """apply() scales each group's *own* initial lr: the backbone (1e-5) stays a tenth of the rest
    (1e-4) through the warm-up and after the drop, and applying twice does not compound."""
    m = ToyModel()
    opt = build_adamw(build_param_groups(m, 1e-4, 1e-5, 1e-4), 1e-4, 1e-4, "for_loop")
    s = LRSchedule("step", steps_per_epoch=10, total_steps=30, drop_epochs=[2], gamma=0.1, warmup_steps=4)
    expected = {0: 0.25, 3: 1.0, 10: 1.0, 20: 0.1, 29: 0.1}
    for step, f in expected.items():
        s.apply(opt, step)
        s.apply(opt, step)  # idempotent
        lrs = {g["name"]: g["lr"] for g in opt.param_groups}
        assert lrs["default"] == pytest.approx(1e-4 * f, rel=1e-12)
        assert lrs["backbone"] == pytest.approx(1e-5 * f, rel=1e-12), step
