"""LRSchedule on inputs the config can produce but tests/train/test_schedule.py does not cover: drop epochs
given out of order, and an epoch shorter than one optimizer step (mutation-testing round, yopo/train/schedule.py)."""

from __future__ import annotations

import pytest

from yopo.train.schedule import LRSchedule


def test_drop_epochs_in_any_order_give_the_same_schedule():
    """train.lr_drop_epochs written as [8, 6] is the schedule of [6, 8]: wsd's cool-down starts at
    the earliest drop (epoch 6), not at the first one listed."""
    listed = LRSchedule("wsd", steps_per_epoch=10, total_steps=100, drop_epochs=[8, 6], min_lr_ratio=0.2)
    ordered = LRSchedule("wsd", steps_per_epoch=10, total_steps=100, drop_epochs=[6, 8], min_lr_ratio=0.2)
    assert listed.state_dict()["drop_epochs"] == [6, 8]
    # cool-down from step 60 (1.0) to step 100 (0.2): step 70 is a quarter of the way, 1 - 0.8 x 0.25
    assert listed.factor(70) == pytest.approx(0.8)
    assert listed.drops_passed(60) == 1 and listed.drops_passed(59) == 0
    assert [listed.factor(k) for k in range(0, 101, 5)] == [ordered.factor(k) for k in range(0, 101, 5)]
    step = LRSchedule("step", steps_per_epoch=10, total_steps=100, drop_epochs=[8, 6], gamma=0.5)
    assert [step.factor(k) for k in (59, 60, 79, 80)] == [1.0, 0.5, 0.5, 0.25]


def test_an_epoch_of_zero_steps_counts_as_one_step():
    """steps_per_epoch 0 (a split smaller than one batch with drop_last) is taken as 1: the schedule is
    defined and equals that of one step per epoch, instead of a ZeroDivisionError at the first step."""
    zero = LRSchedule("step", steps_per_epoch=0, total_steps=10, drop_epochs=[5], gamma=0.1)
    one = LRSchedule("step", steps_per_epoch=1, total_steps=10, drop_epochs=[5], gamma=0.1)
    assert zero.steps_per_epoch == 1
    assert [zero.factor(k) for k in range(10)] == [one.factor(k) for k in range(10)]
    assert zero.factor(4) == 1.0 and zero.factor(5) == pytest.approx(0.1)
    wsd = LRSchedule("wsd", steps_per_epoch=0, total_steps=10, drop_epochs=[5])
    assert wsd.drops_passed(5) == 1 and wsd.factor(0) == 1.0


def test_step_drops_follow_the_epoch_count_when_the_run_is_not_whole_epochs():
    """The documented rule, epoch = step // steps_per_epoch, also for a total that is not a whole number
    of epochs (105 steps of 10 per epoch): the drop at epoch 5 comes at step 50, not later."""
    s = LRSchedule("step", steps_per_epoch=10, total_steps=105, drop_epochs=[5, 10], gamma=0.1)
    assert [s.drops_passed(k) for k in (49, 50, 99, 100, 104)] == [0, 1, 1, 2, 2]
    assert s.factor(49) == 1.0 and s.factor(50) == pytest.approx(0.1)


def test_a_drop_lands_on_its_epoch_despite_float_rounding():
    """step / total x epochs rounds to just below the drop epoch for some run lengths (2 steps per epoch,
    23 epochs, a drop at epoch 13: 26/46 x 23 < 13 in floating point); the drop still comes at step 26 =
    13 x 2, the first step of epoch 13, and so does wsd's cool-down start."""
    assert (26 / 46) * (46 / 2) < 13  # the rounding this test is about
    s = LRSchedule("step", steps_per_epoch=2, total_steps=46, drop_epochs=[13], gamma=0.1)
    assert [s.drops_passed(k) for k in (25, 26, 27)] == [0, 1, 1]
    assert s.factor(25) == 1.0 and s.factor(26) == pytest.approx(0.1)
    w = LRSchedule("wsd", steps_per_epoch=2, total_steps=46, drop_epochs=[13])
    assert w.drops_passed(25) == 0 and w.drops_passed(26) == 1
