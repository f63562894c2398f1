"""The lr schedule and the pose-loss factor: pure functions of the step (and of the time budget)."""

from __future__ import annotations

import pytest

from yopo.config import load_params
from yopo.io import ConfigError
from yopo.train.schedule import LRSchedule, pose_loss_factor
from yopo.train.settings import settings_from_params


def test_step_schedule_drops_at_epoch_11_of_12():
    s = LRSchedule("step", steps_per_epoch=10, total_steps=120, drop_epochs=[11], gamma=0.1)
    assert s.factor(0) == 1.0 and s.factor(109) == 1.0
    assert s.factor(110) == pytest.approx(0.1) and s.factor(119) == pytest.approx(0.1)
    two = LRSchedule("step", 10, 120, drop_epochs=[4, 8], gamma=0.5)
    assert [two.factor(k) for k in (39, 40, 79, 80)] == [1.0, 0.5, 0.5, 0.25]

def test_budget_progress_moves_the_schedule_forward_never_back():
    s = LRSchedule("step", steps_per_epoch=10, total_steps=60, drop_epochs=[5], gamma=0.1)
    # the drop sits at 5/6 of the run: step 50 by count, or 5/6 of the time budget, whichever comes first
    assert s.factor(10, budget_progress=0.8) == 1.0
    assert s.factor(10, budget_progress=5 / 6) == pytest.approx(0.1)
    assert s.factor(50, budget_progress=0.1) == pytest.approx(0.1)
    assert s.factor(49, budget_progress=None) == 1.0
    c = LRSchedule("cosine", 10, 100)
    assert c.factor(10, budget_progress=0.5) == pytest.approx(0.5)
    assert c.factor(90, budget_progress=0.5) == pytest.approx(c.factor(90))
    assert c.factor(0, budget_progress=2.0) == pytest.approx(0.0)

def test_pose_loss_factor_delays_then_ramps():

    assert [pose_loss_factor(k, 4) for k in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert [pose_loss_factor(k, 4, warmup_start=3) for k in range(9)] == [0, 0, 0, 0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    assert [pose_loss_factor(k, 0, warmup_start=2) for k in range(4)] == [0, 0, 1.0, 1.0]
    assert pose_loss_factor(0, 0) == 1.0
    params = load_params()
    params["train"]["pose_loss_warmup_start"] = 30
    assert settings_from_params(params).pose_loss_warmup_start == 30
    assert settings_from_params(params, finetune=True).pose_loss_warmup_start == 0

def test_pose_loss_scale_before_the_first_lr_drop():

    # the scale multiplies the ramp until the first drop, then the weights are the paper's
    assert [pose_loss_factor(k, 2, 1, 0.5, lr_dropped=False) for k in range(4)] == [0, 0.25, 0.5, 0.5]
    assert [pose_loss_factor(k, 2, 1, 0.5, lr_dropped=True) for k in range(4)] == [0, 0.5, 1.0, 1.0]
    assert pose_loss_factor(5, 0, 0, 0.5) == 1.0  # lr_dropped defaults to True: no scaling unless asked
    s = LRSchedule("step", steps_per_epoch=10, total_steps=60, drop_epochs=[4, 5], gamma=0.1)
    assert [s.drops_passed(k) for k in (0, 39, 40, 49, 50, 59)] == [0, 0, 1, 1, 2, 2]
    assert s.drops_passed(0, budget_progress=0.7) == 1  # the budget schedule's drop counts too
    assert LRSchedule("cosine", 10, 60).drops_passed(59) == 0
    params = load_params()
    params["train"]["pose_loss_scale_before_drop"] = 0.5
    assert settings_from_params(params).pose_loss_scale_before_drop == 0.5
    assert settings_from_params(params, finetune=True).pose_loss_scale_before_drop == 1.0
    params["train"]["lr_schedule"] = "cosine"
    with pytest.raises(ConfigError, match=r"train.pose_loss_scale_before_drop=0.5.*'cosine'"):
        settings_from_params(params)

def test_warmup_and_cosine():
    w = LRSchedule("step", 10, 100, drop_epochs=[], warmup_steps=4)
    assert [w.factor(k) for k in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    c = LRSchedule("cosine", 10, 100, min_lr_ratio=0.1)
    assert c.factor(0) == pytest.approx(1.0)
    assert c.factor(50) == pytest.approx(0.55)
    assert c.factor(100) == pytest.approx(0.1)
    assert all(c.factor(k) >= c.factor(k + 1) for k in range(100))
    with pytest.raises(ConfigError, match="lr_schedule"):
        LRSchedule("poly", 1, 1)


def test_wsd_constant_then_linear_cooldown():
    """wsd: the lr is constant until the first drop epoch, then falls linearly to min_lr_ratio at the
    end; the cool-down's start is the first (and only) drop, also when a time budget drives it."""
    s = LRSchedule("wsd", steps_per_epoch=10, total_steps=100, drop_epochs=[6, 8], min_lr_ratio=0.2, warmup_steps=2)
    assert [s.factor(k) for k in (0, 1, 30, 59)] == [0.5, 1.0, 1.0, 1.0]
    assert s.factor(60) == pytest.approx(1.0)
    assert s.factor(80) == pytest.approx(0.6)  # half-way through the cool-down: 1 - 0.8 x 0.5
    assert s.factor(100) == pytest.approx(0.2) and s.factor(150) == pytest.approx(0.2)
    assert all(s.factor(k) >= s.factor(k + 1) for k in range(2, 100))
    assert [s.drops_passed(k) for k in (59, 60, 99)] == [0, 1, 1]
    assert s.factor(5, budget_progress=0.8) == pytest.approx(0.6)
    assert s.drops_passed(0, budget_progress=0.7) == 1
    constant = LRSchedule("wsd", 10, 100, drop_epochs=[])  # as step without drops (an RFT stage's [])
    assert [constant.factor(k) for k in (0, 50, 99)] == [1.0, 1.0, 1.0] and constant.drops_passed(99) == 0
    params = load_params()
    params["train"].update(lr_schedule="wsd", pose_loss_scale_before_drop=0.5)
    assert settings_from_params(params).lr_schedule == "wsd"  # its cool-down start is a drop
