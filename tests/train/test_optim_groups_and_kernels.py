"""Parameter groups and AdamW settings at their edges (mutation-testing round, yopo/train/optim.py)."""

from __future__ import annotations

import pytest
import torch

from yopo.io import ConfigError
from yopo.train.optim import build_adamw, build_param_groups


def test_a_model_without_a_backbone_gets_one_group():
    """No parameter named *backbone* (or a frozen backbone): only the 'default' group, no empty one
    (an empty group would still be scheduled, checkpointed and compared on resume)."""
    m = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.Linear(3, 1))
    groups = build_param_groups(m, 1e-4, 1e-5, 1e-4)
    assert [g["name"] for g in groups] == ["default"]
    assert len(build_adamw(groups, 1e-4, 1e-4, "for_loop").param_groups) == 1


@pytest.mark.parametrize("betas", [(1.0, 0.999), (-0.1, 0.999), (0.9, -0.5)])
def test_adam_betas_outside_zero_one_are_refused(betas):
    """train.adam_betas must lie in [0, 1) for both moments: beta1 = 1 never updates the first moment
    (and divides by 1 - beta1**t = 0), a negative beta flips its sign each step."""
    params = [torch.nn.Parameter(torch.zeros(1))]
    with pytest.raises(ConfigError, match="train.adam_betas"):
        build_adamw([{"params": params}], 1e-3, 0.0, "for_loop", betas=betas)


def test_adam_betas_accept_the_closed_lower_bound():
    params = [torch.nn.Parameter(torch.zeros(1))]
    opt = build_adamw([{"params": params}], 1e-3, 0.0, "for_loop", betas=(0.0, 0.0))
    assert opt.param_groups[0]["betas"] == (0.0, 0.0)


def test_each_impl_selects_its_kernel():
    """train.optimizer_impl reaches torch: foreach -> foreach=True, for_loop -> foreach=False (the test of
    test_optim.py compares only the updates, which all kernels compute alike)."""
    params = [torch.nn.Parameter(torch.zeros(3))]
    assert build_adamw([{"params": params}], 1e-3, 0.0, "foreach").defaults["foreach"] is True
    assert build_adamw([{"params": params}], 1e-3, 0.0, "for_loop").defaults["foreach"] is False


def test_fused_where_torch_refuses_it(monkeypatch):
    """A torch build or device without fused AdamW: 'fused' is a ConfigError naming the key, 'auto'
    falls back to PyTorch's default kernel."""

    class NoFused(torch.optim.AdamW):
        def __init__(self, *args, fused=None, **kwargs):
            if fused:
                raise RuntimeError("fused=True requires all the params to be on a supported device")
            super().__init__(*args, fused=fused, **kwargs)

    monkeypatch.setattr(torch.optim, "AdamW", NoFused)
    params = [torch.nn.Parameter(torch.zeros(3))]
    with pytest.raises(ConfigError, match="train.optimizer_impl: fused AdamW is not available"):
        build_adamw([{"params": params}], 1e-3, 0.0, "fused")
    opt = build_adamw([{"params": params}], 1e-3, 0.0, "auto")
    assert isinstance(opt, NoFused) and not opt.defaults["fused"]


def test_ema_state_dict_round_trip_restores_decay_and_ramp():
    """load_state_dict restores the decay and the update count (the ramp min(decay, (1+n)/(10+n))
    continues where it stopped), whatever the EMA was built with."""
    from yopo.train.optim import ModelEMA

    m = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        m.weight.fill_(0.0)
    saved = ModelEMA(m, decay=0.5)
    for _ in range(3):
        saved.update(m)
    other = ModelEMA(m, decay=0.9997)
    other.load_state_dict(saved.state_dict())
    assert other.decay == 0.5 and other.updates == 3
    with torch.no_grad():
        m.weight.fill_(1.0)
    other.update(m)  # update 4: d = min(0.5, 5/14) = 5/14
    assert other.module.weight.item() == pytest.approx(1 - 5 / 14)
