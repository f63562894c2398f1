"""YOPO's training step: the weighted total and the logged terms under the pose-loss factor."""

from __future__ import annotations

import pytest
import torch

from yopo.config import load_params
from yopo.train.settings import settings_from_params
from yopo.train.step import YopoStep


def test_pose_loss_warmup_scales_only_the_pose_terms():

    class Criterion(torch.nn.Module):
        weight_dict = {"loss_ce": 1.0, "loss_bbox_0": 5.0, "loss_rot": 5.0, "loss_depth_dn_1": 50.0}

        def forward(self, outputs, targets):
            return {k: torch.tensor(1.0) for k in self.weight_dict}

    step = YopoStep(Criterion(), "cpu")
    target = {"K": torch.eye(3), "size_hw": torch.tensor([8, 8])}
    batch = (torch.zeros(1, 3, 8, 8), torch.zeros(1, 8, 8, dtype=torch.bool), [target])
    model = lambda *args: {}  # noqa: E731
    assert float(step(model, batch)[0]) == pytest.approx(61.0)
    step.pose_weight = 0.5
    total, terms = step(model, batch)
    assert float(total) == pytest.approx(6.0 + 0.5 * 55.0) and set(terms) == set(Criterion.weight_dict)
    params = load_params()
    params["train"]["pose_loss_warmup_steps"] = 40
    assert settings_from_params(params).pose_loss_warmup_steps == 40
    assert settings_from_params(params, finetune=True).pose_loss_warmup_steps == 0
    step.pose_weight = 0.0  # a delayed ramp: the pose terms are still computed and logged
    total, terms = step(model, batch)
    assert float(total) == pytest.approx(6.0) and set(terms) == set(Criterion.weight_dict)
