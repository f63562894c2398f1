"""Branching from another run's checkpoint may change schedule settings (a paired ablation), and says
which ones in one warning line; the settings load() checks are still refused."""

from __future__ import annotations

import io

import pytest

from yopo.train.checkpoint import CheckpointError, last_checkpoint

from .toy import make_trainer, toy_settings


def test_a_branch_warns_of_every_changed_schedule_setting(tmp_path):
    make_trainer(tmp_path / "source", toy_settings(epochs=1), stream=io.StringIO()).fit()
    ckpt = last_checkpoint(tmp_path / "source")

    out = io.StringIO()
    changed = toy_settings(epochs=1, lr_gamma=0.5, warmup_steps=100, min_lr_ratio=0.3, budget_schedule=True,
                           pose_loss_scale_before_drop=0.5)
    make_trainer(tmp_path / "branch", changed, stream=out).load(ckpt, branch=True)
    warnings = [line for line in out.getvalue().splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1
    for name, saved, now in (("train.lr_gamma", 0.1, 0.5), ("train.warmup_steps", 0, 100),
                             ("train.min_lr_ratio", 0.0, 0.3), ("train.budget_schedule", False, True),
                             ("train.pose_loss_scale_before_drop", 1.0, 0.5)):
        assert f"{name} {saved!r} -> {now!r}" in warnings[0]
    assert "train.lr_drop_epochs" not in warnings[0] and "steps_per_epoch" not in warnings[0]

    same = io.StringIO()
    make_trainer(tmp_path / "same", toy_settings(epochs=1), stream=same).load(ckpt, branch=True)
    assert "warning:" not in same.getvalue()
    with pytest.raises(CheckpointError, match=r"train\.epochs=1, now 2"):  # still checked for a branch
        make_trainer(tmp_path / "other", toy_settings(epochs=2), stream=io.StringIO()).load(ckpt, branch=True)
