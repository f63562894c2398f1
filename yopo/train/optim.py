"""What updates the weights: DINO's two parameter groups, AdamW and its kernel, and the EMA.

Paper (Implementation Details) and DINO (``config/DINO/DINO_4scale.py``): AdamW, lr 1e-4, backbone
1e-5 (parameters whose name contains ``backbone``), weight decay 1e-4 on all parameters.
"""

from __future__ import annotations

import copy
import itertools
from typing import Any, Iterator, Mapping

import torch
from torch import nn

from ..io import ConfigError
from .checkpoint import unwrap_model

__all__ = ["build_param_groups", "OPTIMIZER_IMPLS", "build_adamw", "ModelEMA"]


def build_param_groups(model: nn.Module, lr: float, lr_backbone: float, weight_decay: float) -> list[dict[str, Any]]:
    """DINO's two groups ('default' param_dict_type): names containing ``backbone`` get ``lr_backbone``;
    weight decay on every parameter. Frozen parameters (requires_grad False) are left out."""
    main, backbone = [], []
    for name, p in unwrap_model(model).named_parameters():
        if not p.requires_grad:
            continue
        (backbone if "backbone" in name else main).append(p)
    groups = [{"params": main, "lr": lr, "initial_lr": lr, "weight_decay": weight_decay, "name": "default"}]
    if backbone:
        groups.append({"params": backbone, "lr": lr_backbone, "initial_lr": lr_backbone,
                       "weight_decay": weight_decay, "name": "backbone"})
    return groups


OPTIMIZER_IMPLS = ("auto", "fused", "foreach", "for_loop")


def build_adamw(groups: list[dict[str, Any]], lr: float, weight_decay: float, impl: str = "auto",
                betas: tuple[float, float] = (0.9, 0.999)) -> torch.optim.AdamW:
    """AdamW over ``groups`` with the kernel ``impl`` (``train.optimizer_impl``) and Adam's moment
    decays ``betas`` (``train.adam_betas``; DINO keeps PyTorch's default 0.9, 0.999).

    All kernels compute the same update and differ only in rounding. ``fused`` (one kernel for
    every tensor) takes about 2.5 ms against 18 ms for PyTorch's CPU default (``for_loop``) on the
    tiny model's 227 tensors: its training step at batch 2 drops from about 215 to 191-197 ms
    (``benchmarks/bench_train.py --batch 2 --set train.optimizer_impl=...``).
    ``auto`` takes ``fused`` where this torch build and the parameters' device and dtype allow
    it (CPU and CUDA in torch >= 2.4) and PyTorch's own default otherwise.
    """
    if impl not in OPTIMIZER_IMPLS:
        raise ConfigError(f"train.optimizer_impl: {impl!r} is not allowed; allowed values: {', '.join(OPTIMIZER_IMPLS)}")
    beta1, beta2 = (float(b) for b in betas)
    if not (0.0 <= beta1 < 1.0 and 0.0 <= beta2 < 1.0):
        raise ConfigError(f"train.adam_betas: {list(betas)} must be two numbers in [0, 1)")
    kwargs: dict[str, Any] = {"lr": lr, "weight_decay": weight_decay, "betas": (beta1, beta2)}
    if impl == "foreach":
        return torch.optim.AdamW(groups, foreach=True, **kwargs)
    if impl == "for_loop":
        return torch.optim.AdamW(groups, foreach=False, **kwargs)
    try:
        return torch.optim.AdamW(groups, fused=True, **kwargs)
    except (RuntimeError, ValueError) as err:  # torch refuses fused for this device or dtype
        if impl == "fused":
            raise ConfigError(f"train.optimizer_impl: fused AdamW is not available here ({err}); "
                              "use auto, foreach or for_loop") from err
        return torch.optim.AdamW(groups, **kwargs)


class ModelEMA:
    """Exponential moving average of the weights (DINO's ``use_ema``, decay 0.9997).

    The effective decay ramps as ``min(decay, (1 + n) / (10 + n))`` over the first updates so that
    the average of a short run is not dominated by the random initialisation. Floating-point
    buffers (BatchNorm statistics) are averaged like the weights, integer ones copied. Every tensor
    is updated once per step, also one that the state dict lists under several keys (DINO's box and
    class heads, shared by all decoder layers and listed by the model and by its decoder).
    """

    def __init__(self, model: nn.Module, decay: float = 0.9997) -> None:
        self.decay = float(decay)
        self.module = copy.deepcopy(unwrap_model(model)).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        avg, new = [], []
        for v, s in self._pairs(model):
            s = s.detach()
            if v.dtype.is_floating_point:
                avg.append(v)
                new.append(s.to(v.dtype))
            else:
                v.copy_(s)
        # one foreach call per op instead of two per tensor: the same arithmetic (w = d w + (1 - d) s,
        # bitwise as the per-tensor ops), without ~2 x 230 small-op dispatches per step on CPU (tiny)
        if avg:
            torch._foreach_mul_(avg, d)
            torch._foreach_add_(avg, new, alpha=1 - d)

    @torch.no_grad()
    def copy_to(self, model: nn.Module) -> None:
        """Overwrite ``model``'s weights and buffers with the average (``train.ema.load_at_drop``);
        the optimizer state and the average itself are left as they are."""
        for v, m in self._pairs(model):
            m.copy_(v)

    def _pairs(self, model: nn.Module) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """(average, model) tensor pairs, each tensor once: parameters() and buffers() yield a shared
        tensor once, where the state dict lists it under every key that reaches it (DINO's shared
        heads: twice per decoder layer, which would apply the decay that many times per step); the
        EMA module is a deep copy, so the orders pair up."""
        src = unwrap_model(model)
        return itertools.chain(zip(self.module.parameters(), src.parameters(), strict=True),
                               zip(self.module.buffers(), src.buffers(), strict=True))

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "updates": self.updates, "module": self.module.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.decay = float(state["decay"])
        self.updates = int(state["updates"])
        self.module.load_state_dict(state["module"])
