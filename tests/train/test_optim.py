"""DINO's parameter groups, the AdamW kernels and the EMA rule."""

from __future__ import annotations

import pytest
import torch

from yopo.io import ConfigError
from yopo.train.optim import ModelEMA, build_adamw, build_param_groups

from .toy import ToyModel, flat_params


def test_param_groups_backbone_rule():
    m = ToyModel()
    groups = build_param_groups(m, 1e-4, 1e-5, 1e-4)
    by_name = {g["name"]: g for g in groups}
    assert by_name["backbone"]["lr"] == 1e-5 and by_name["default"]["lr"] == 1e-4
    assert all(g["weight_decay"] == 1e-4 for g in groups)
    bb = {id(p) for p in m.backbone.parameters()}
    assert {id(p) for p in by_name["backbone"]["params"]} == bb
    every = [id(p) for g in groups for p in g["params"]]
    assert sorted(every) == sorted(id(p) for p in m.parameters())  # each parameter exactly once
    m.head.weight.requires_grad_(False)
    assert sum(len(g["params"]) for g in build_param_groups(m, 1, 1, 0)) == len(list(m.parameters())) - 1

def test_adamw_kernels_give_the_same_update():
    """fused, foreach and for_loop AdamW (train.optimizer_impl) agree to float rounding, over the two
    lr groups and several steps; auto picks the fused kernel on CPU; an unknown value names the key."""
    results = {}
    for impl in ("auto", "fused", "foreach", "for_loop"):
        torch.manual_seed(0)
        m = ToyModel()
        opt = build_adamw(build_param_groups(m, 1e-2, 1e-3, 1e-4), 1e-2, 1e-4, impl)
        assert bool(opt.defaults["fused"]) is (impl in ("auto", "fused"))
        for step in range(5):
            g = torch.Generator().manual_seed(step)
            for p in m.parameters():
                p.grad = torch.randn(p.shape, generator=g)
            opt.step()
        results[impl] = flat_params(m)
    start = flat_params((torch.manual_seed(0), ToyModel())[1])
    assert (results["for_loop"] - start).abs().max() > 1e-3  # the steps moved the weights
    for impl in ("auto", "fused", "foreach"):
        torch.testing.assert_close(results[impl], results["for_loop"], rtol=0, atol=1e-6)
    with pytest.raises(ConfigError, match="train.optimizer_impl: 'adam'"):
        build_adamw(build_param_groups(ToyModel(), 1, 1, 0), 1, 0, "adam")

def test_adam_betas_follow_the_closed_form():
    """train.adam_betas reaches AdamW: two steps on one weight equal Adam's update written out with
    bias correction; betas outside [0, 1) name the key."""
    lr, eps, grads = 0.1, 1e-8, (1.0, -3.0)

    def by_hand(b1: float, b2: float) -> float:
        w, m, v = 1.0, 0.0, 0.0
        for t, g in enumerate(grads, start=1):
            m, v = b1 * m + (1 - b1) * g, b2 * v + (1 - b2) * g * g
            w -= lr * (m / (1 - b1 ** t)) / ((v / (1 - b2 ** t)) ** 0.5 + eps)
        return w

    for betas in ((0.5, 0.8), (0.9, 0.999)):
        w = torch.nn.Parameter(torch.tensor([1.0], dtype=torch.float64))
        opt = build_adamw([{"params": [w], "lr": lr, "weight_decay": 0.0}], lr, 0.0, "for_loop", betas=betas)
        assert opt.param_groups[0]["betas"] == betas
        for g in grads:
            w.grad = torch.tensor([g], dtype=torch.float64)
            opt.step()
        assert w.item() == pytest.approx(by_hand(*betas), rel=1e-12)
    assert abs(by_hand(0.5, 0.8) - by_hand(0.9, 0.999)) > 0.01  # the betas matter in this worked case
    with pytest.raises(ConfigError, match="train.adam_betas"):
        build_adamw(build_param_groups(ToyModel(), 1, 1, 0), 1, 0, "auto", betas=(0.9, 1.0))


def test_adam_betas_from_params():
    from yopo.config import load_params
    from yopo.train.settings import settings_from_params

    params = load_params()
    assert settings_from_params(params).adam_betas == (0.9, 0.999)
    params["train"]["adam_betas"] = [0.9, 0.99]
    s = settings_from_params(params)
    assert s.adam_betas == (0.9, 0.99) and s.to_dict()["adam_betas"] == [0.9, 0.99]


def test_ema_update_rule():
    m = torch.nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        m.weight.fill_(0.0)
    ema = ModelEMA(m, decay=0.9)
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema.update(m)  # d = min(0.9, 2/11)
    d = 2 / 11
    assert torch.allclose(ema.module.weight, torch.full((1, 2), 1 - d))


class SharedHeads(torch.nn.Module):
    """Two references to one head, as DINO's decoder shares its box and class heads across layers
    (the state dict then lists the same tensor under several keys)."""

    def __init__(self) -> None:
        super().__init__()
        self.trunk = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.BatchNorm1d(8))
        head = torch.nn.Linear(8, 2)
        self.heads = torch.nn.ModuleList([head, head])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.heads[0](self.trunk(x))


def test_ema_update_rule_every_tensor_once_bitwise():
    """w = d w + (1 - d) s once per update on every float tensor, bitwise, buffers included, and
    once, not once per state-dict key, on a shared head; integer buffers are copied."""
    torch.manual_seed(0)
    m = SharedHeads()
    assert len(m.state_dict()) > len(list(m.parameters())) + len(list(m.buffers()))  # shared keys
    ema = ModelEMA(m, decay=0.999)
    ref = {k: v.clone() for k, v in ema.module.named_parameters()}
    ref.update({k: v.clone() for k, v in ema.module.named_buffers()})
    for n in range(1, 4):
        with torch.no_grad():
            for p in m.parameters():
                p.add_(torch.randn_like(p))
        m(torch.randn(16, 4))  # train mode: moves the BatchNorm running stats and its counter
        ema.update(m)
        d = min(0.999, (1 + n) / (10 + n))
        for k, v in [*m.named_parameters(), *m.named_buffers()]:
            if v.dtype.is_floating_point:
                ref[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                ref[k].copy_(v)
    got = ema.module.state_dict()
    assert int(got["trunk.1.num_batches_tracked"]) == 3
    assert ema.module.heads[0].weight is ema.module.heads[1].weight  # the copy keeps the sharing
    for k, v in ref.items():
        assert torch.equal(got[k], v), k
