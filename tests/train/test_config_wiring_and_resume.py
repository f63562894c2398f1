"""Config values that reach the objects (``loss.interm_coef``, ``matcher.focal_alpha``), gradient
clipping before the optimizer step, and a resume from a checkpoint inside an epoch (deterministic,
unlike the SIGKILL test, whose kill step may fall on an epoch end)."""

from __future__ import annotations

import pytest
import torch

from yopo.config import load_params
from yopo.train.losses import build_criterion
from yopo.train.matcher import build_matcher

from .toy import Interrupted, ToyStep, flat_params, make_trainer, toy_settings


def test_interm_coef_and_matcher_focal_alpha_reach_the_objects():
    p = load_params(variant="tiny", validate_variants=False)
    p["loss"]["interm_coef"] = 0.5
    p["matcher"]["focal_alpha"] = 0.4
    wd = build_criterion(p, 6).weight_dict
    assert wd["loss_ce_interm"] == 0.5 * wd["loss_ce"] and wd["loss_depth_interm"] == 0.5 * wd["loss_depth"]
    assert wd["loss_ce_0"] == wd["loss_ce"]  # aux stages keep the base weights
    assert build_matcher(p).focal_alpha == 0.4


def test_gradients_are_clipped_before_the_optimizer_step(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(epochs=1, clip_max_norm=0.1))
    norms = []
    real_step = tr.optimizer.step

    def step(*a, **k):
        grads = [p.grad for g in tr.optimizer.param_groups for p in g["params"] if p.grad is not None]
        norms.append(float(torch.stack([g.norm() for g in grads]).norm()))
        return real_step(*a, **k)

    tr.optimizer.step = step
    tr.fit()
    assert norms and max(norms) <= 0.1 * (1 + 1e-5)


def test_resume_from_a_mid_epoch_checkpoint_is_bitwise_equal(tmp_path):
    s = toy_settings(epochs=2, checkpoint_every_steps=2)
    ref = make_trainer(tmp_path / "ref", s)
    ref.fit()
    with pytest.raises(Interrupted):  # in step 4 of epoch 1, after the checkpoint of step 2
        make_trainer(tmp_path / "run", s, step_fn=ToyStep(stop_after=6)).fit()
    ck = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)
    assert ck["progress"]["step_in_epoch"] == 2  # a checkpoint inside the epoch
    resumed = make_trainer(tmp_path / "run", s)
    resumed.load(tmp_path / "run" / "checkpoints" / "last.pt")
    res = resumed.fit()
    assert res.global_step == ref.global_step
    assert torch.equal(flat_params(resumed.raw_model), flat_params(ref.raw_model))
