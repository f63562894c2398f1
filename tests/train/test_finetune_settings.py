"""The RFT stage takes its schedule from finetune.*, never from train.*."""

from __future__ import annotations

from yopo.config import load_params
from yopo.train.settings import settings_from_params


def test_finetune_stage_takes_every_schedule_key_from_the_finetune_section():
    """tiny+synthetic_demo: train has lr_backbone 2e-4, warmup_steps 50, lr_drop_epochs [10];
    finetune has lr_backbone 2e-5, no warmup_steps (0), lr_drop_epochs [] (constant lr)."""
    p = load_params(variant="tiny+synthetic_demo")
    joint = settings_from_params(p)
    assert (joint.lr_backbone, joint.warmup_steps, list(joint.lr_drop_epochs)) == (2e-4, 50, [10])
    ft = settings_from_params(p, finetune=True)
    assert (ft.epochs, ft.lr, ft.lr_backbone) == (1, 2e-5, 2e-5)
    assert ft.warmup_steps == 0  # an absent finetune.warmup_steps is 0, not train's 50
    assert list(ft.lr_drop_epochs) == []
    # and an explicit key of the section wins
    p2 = load_params(variant="tiny", overrides=["finetune.warmup_steps=7", "finetune.lr_drop_epochs=[3]",
                                                 "finetune.lr_backbone=3.0e-6"])
    ft2 = settings_from_params(p2, finetune=True)
    assert (ft2.warmup_steps, list(ft2.lr_drop_epochs), ft2.lr_backbone) == (7, [3], 3e-6)
