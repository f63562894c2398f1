"""Backbones selectable by name: 'r50' (ResNet-50, FrozenBN), 'swinl' (Swin-L 384, window 12),
'resnet_tiny' / 'tiny' (small BasicBlock ResNet with GroupNorm, for CPU training from scratch)."""

from __future__ import annotations

from typing import Any, Sequence

from torch import nn

from .resnet import RESNET_CONFIGS, FrozenBatchNorm2d, ResNetBackbone
from .swin import SWIN_CONFIGS, SwinBackbone

__all__ = ["build_backbone", "BACKBONES", "FrozenBatchNorm2d", "ResNetBackbone", "SwinBackbone"]

BACKBONES = tuple(RESNET_CONFIGS) + tuple(SWIN_CONFIGS)


def build_backbone(name: str, return_interm_indices: Sequence[int] = (1, 2, 3), **overrides: Any) -> nn.Module:
    """Build a backbone whose ``forward(images, mask)`` returns [(feature, mask), ...] for the
    stages in ``return_interm_indices`` (0 = stride 4 ... 3 = stride 32) and which exposes
    ``num_channels`` and ``strides``.  ``overrides`` replace entries of the named config
    (e.g. ``widths`` for 'tiny', ``drop_path_rate`` for 'swinl')."""
    if name in RESNET_CONFIGS:
        cfg = dict(RESNET_CONFIGS[name])
        freeze = overrides.pop("freeze_stem_and_layer1", name == "r50")
        cfg.update(overrides)
        return ResNetBackbone(return_interm_indices, freeze_stem_and_layer1=freeze, **cfg)
    if name in SWIN_CONFIGS:
        cfg = dict(SWIN_CONFIGS[name])
        cfg.update(overrides)
        return SwinBackbone(return_interm_indices, **cfg)
    raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)}")
