"""Which params a resume compares, and which weights a checkpoint
predicts with. """

from __future__ import annotations

import json

import pytest
import torch

from yopo.io import DataError
from yopo.train import checkpoint as ckpt_mod


def _extra(params, finetune):
    return {"params_json": json.dumps(params), "finetune": finetune}


def test_resume_compares_finetune_keys_only_in_a_finetune_stage():
    saved = {"train": {"lr": 1e-4}, "finetune": {"lr": 1e-4}}
    ft_changed = {"train": {"lr": 1e-4}, "finetune": {"lr": 2e-5}}
    train_changed = {"train": {"lr": 2e-4}, "finetune": {"lr": 1e-4}}
    # a joint stage does not read finetune.*: its change is no reason to refuse the resume
    assert ckpt_mod.resume_params_differences(_extra(saved, False), _extra(ft_changed, False)) == []
    # an RFT stage does: the same edit is a difference, named with both values
    assert ckpt_mod.resume_params_differences(_extra(saved, True), _extra(ft_changed, True)) == [
        ("finetune.lr", 1e-4, 2e-5)]
    # train.* counts in both stages
    for ft in (False, True):
        assert ckpt_mod.resume_params_differences(_extra(saved, ft), _extra(train_changed, ft)) == [
            ("train.lr", 1e-4, 2e-4)]
    # no recorded params on either side: nothing to compare
    assert ckpt_mod.resume_params_differences({}, _extra(ft_changed, True)) == []
    assert ckpt_mod.resume_params_differences(_extra(saved, True), {"finetune": True}) == []


def test_inference_state_prefers_the_ema_weights_of_a_training_checkpoint():
    model = {"w": torch.zeros(2)}
    ema = {"w": torch.ones(2)}
    with_ema = {"model": model, "ema": {"decay": 0.9, "updates": 3, "module": ema}}
    assert ckpt_mod.inference_state_of(with_ema, "x.pt") is ema
    assert ckpt_mod.model_state_of(with_ema, "x.pt") is model  # resume / init read the raw weights
    assert ckpt_mod.inference_state_of({"model": model, "ema": None}, "x.pt") is model
    assert ckpt_mod.inference_state_of({"state_dict": model}, "x.pt") is model
    assert ckpt_mod.inference_state_of(model, "x.pt") is model  # a bare state dict
    with pytest.raises(DataError, match="x.pt: no model state dict"):
        ckpt_mod.inference_state_of({"optimizer": {}, "step": 3}, "x.pt")
