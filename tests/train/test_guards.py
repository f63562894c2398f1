"""Guard rails: a non-finite loss stops with the step and the loss term, keeping the last good
checkpoint; an out-of-memory error names the batch size and suggests gradient accumulation."""

from __future__ import annotations

import pytest
import torch

from yopo.train.checkpoint import last_checkpoint, load_checkpoint
from yopo.train.engine import NonFiniteLossError, TrainingOOMError

from .toy import ToyStep, make_trainer, toy_settings


def test_nan_loss_names_step_and_term_and_keeps_last_good_checkpoint(tmp_path):
    # 2 micro-batches per step; call 15 is the first micro-batch of optimizer step 8
    tr = make_trainer(tmp_path, toy_settings(checkpoint_every_steps=2), step_fn=ToyStep(nan_at=15))
    with pytest.raises(NonFiniteLossError, match=r"step 8 \(epoch 2\): loss_aux = nan") as err:
        tr.fit()
    assert "last good checkpoint is" in str(err.value) and "last.pt" in str(err.value)
    ck = load_checkpoint(last_checkpoint(tmp_path))
    assert ck["progress"]["global_step"] == 6  # the epoch-1 checkpoint; step 7 had no checkpoint
    assert all(torch.isfinite(v).all() for v in ck["model"].values())
    assert all(torch.isfinite(p).all() for p in tr.raw_model.parameters())  # no step was applied


def test_nan_before_any_checkpoint(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(), step_fn=ToyStep(nan_at=1))
    with pytest.raises(NonFiniteLossError, match="step 1 .*none \\(no checkpoint written yet\\)"):
        tr.fit()


def test_out_of_memory_names_batch_and_suggests_accumulation(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(batch_size_per_gpu=2, global_batch_size=4), step_fn=ToyStep(oom_at=3))
    with pytest.raises(TrainingOOMError) as err:
        tr.fit()
    msg = str(err.value)
    assert "step 2" in msg and "train.batch_size_per_gpu=2" in msg and "accumulation" in msg
    assert "train.global_batch_size=4" in msg


def test_non_finite_gradient_is_caught(tmp_path):
    class InfGrad(ToyStep):
        def __call__(self, model, batch):
            total, terms = super().__call__(model, batch)
            w = model.head.weight
            bad = (w.sum() * 0 + 0.0).clamp_min(0).sqrt()  # finite value (0), infinite gradient
            return total + bad, terms

    tr = make_trainer(tmp_path, toy_settings(), step_fn=InfGrad())
    with pytest.raises(NonFiniteLossError, match="non-finite gradient norm at step 1"):
        tr.fit()
