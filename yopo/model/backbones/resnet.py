"""ResNet backbones in torchvision's parameter layout (V1.5: stride in the 3x3 conv).

``resnet50`` matches the keys of torchvision's ``resnet50`` up to ``layer4`` (no ``fc``), which is
what IDEA-Research/DINO checkpoints hold under ``backbone.0.body.*``, with FrozenBatchNorm2d.
``resnet_tiny`` (alias ``tiny``) is a small BasicBlock ResNet with configurable widths (GroupNorm, trainable from
scratch on CPU) that goes through the same code path.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["FrozenBatchNorm2d", "conv_norm", "ResNet", "ResNetBackbone", "Bottleneck", "BasicBlock", "make_norm", "interpolate_mask"]


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters (buffers, not parameters).

    y = x * scale + shift with scale = weight * rsqrt(running_var + eps) and
    shift = bias - running_mean * scale; eps = 1e-5 (as the reference).  A
    ``num_batches_tracked`` entry in a loaded state dict is ignored.
    """

    def __init__(self, num_features: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(num_features))
        self.register_buffer("bias", torch.zeros(num_features))
        self.register_buffer("running_mean", torch.zeros(num_features))
        self.register_buffer("running_var", torch.ones(num_features))

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs):  # type: ignore[override]
        state_dict.pop(prefix + "num_batches_tracked", None)
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys, error_msgs)

    def scale_shift(self) -> tuple[Tensor, Tensor]:
        scale = self.weight * (self.running_var + self.eps).rsqrt()
        return scale, self.bias - self.running_mean * scale

    def forward(self, x: Tensor) -> Tensor:
        scale, shift = self.scale_shift()
        return x * scale.reshape(1, -1, 1, 1) + shift.reshape(1, -1, 1, 1)


def conv_norm(conv: nn.Conv2d, norm: nn.Module, x: Tensor) -> Tensor:
    """norm(conv(x)); a FrozenBatchNorm2d is folded into the convolution (W * scale, bias =
    shift): the same affine map without two extra passes over the activations."""
    if isinstance(norm, FrozenBatchNorm2d) and conv.bias is None:
        scale, shift = norm.scale_shift()
        return F.conv2d(x, conv.weight * scale.view(-1, 1, 1, 1), shift, conv.stride, conv.padding, conv.dilation, conv.groups)
    return norm(conv(x))


def make_norm(kind: str) -> Callable[[int], nn.Module]:
    """Normalisation layer factory: 'frozen_bn' | 'bn' | 'gn' (GroupNorm, 8 groups or fewer)."""
    if kind == "frozen_bn":
        return FrozenBatchNorm2d
    if kind == "bn":
        return nn.BatchNorm2d
    if kind == "gn":
        return lambda c: nn.GroupNorm(min(8, c), c)
    raise ValueError(f"unknown backbone norm {kind!r}; expected 'frozen_bn', 'bn' or 'gn'")


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, cin: int, width: int, stride: int, norm: Callable[[int], nn.Module]) -> None:
        super().__init__()
        cout = width * self.expansion
        self.conv1 = nn.Conv2d(cin, width, 1, bias=False)
        self.bn1 = norm(width)
        self.conv2 = _conv3x3(width, width, stride)
        self.bn2 = norm(width)
        self.conv3 = nn.Conv2d(width, cout, 1, bias=False)
        self.bn3 = norm(cout)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), norm(cout))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else conv_norm(self.downsample[0], self.downsample[1], x)
        out = self.relu(conv_norm(self.conv1, self.bn1, x))
        out = self.relu(conv_norm(self.conv2, self.bn2, out))
        out = conv_norm(self.conv3, self.bn3, out)
        return self.relu(out + identity)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, cin: int, width: int, stride: int, norm: Callable[[int], nn.Module]) -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, width, stride)
        self.bn1 = norm(width)
        self.conv2 = _conv3x3(width, width)
        self.bn2 = norm(width)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or cin != width:
            self.downsample = nn.Sequential(nn.Conv2d(cin, width, 1, stride=stride, bias=False), norm(width))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else conv_norm(self.downsample[0], self.downsample[1], x)
        out = self.relu(conv_norm(self.conv1, self.bn1, x))
        out = conv_norm(self.conv2, self.bn2, out)
        return self.relu(out + identity)


class ResNet(nn.Module):
    """Stem (7x7/2 conv, norm, ReLU, 3x3/2 max-pool) + 4 stages; returns the stage outputs."""

    def __init__(
        self,
        block: str = "bottleneck",
        layers: Sequence[int] = (3, 4, 6, 3),
        widths: Sequence[int] = (64, 128, 256, 512),
        stem_width: int = 64,
        norm: str = "frozen_bn",
    ) -> None:
        super().__init__()
        blk = {"bottleneck": Bottleneck, "basic": BasicBlock}.get(block)
        if blk is None:
            raise ValueError(f"unknown ResNet block {block!r}")
        if len(layers) != 4 or len(widths) != 4:
            raise ValueError("ResNet needs 4 stages (layers and widths of length 4)")
        norm_layer = make_norm(norm)
        self.conv1 = nn.Conv2d(3, stem_width, 7, stride=2, padding=3, bias=False)
        self.bn1 = norm_layer(stem_width)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = stem_width
        self.stage_channels: list[int] = []
        for i, (n, w) in enumerate(zip(layers, widths)):
            stride = 1 if i == 0 else 2
            blocks = []
            for j in range(n):
                blocks.append(blk(cin, w, stride if j == 0 else 1, norm_layer))
                cin = w * blk.expansion
            self.add_module(f"layer{i + 1}", nn.Sequential(*blocks))
            self.stage_channels.append(cin)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor, stages: Sequence[int] = (1, 2, 3)) -> list[Tensor]:
        x = self.maxpool(self.relu(conv_norm(self.conv1, self.bn1, x)))
        outs = []
        last = max(stages)
        for i in range(last + 1):
            x = getattr(self, f"layer{i + 1}")(x)
            if i in stages:
                outs.append(x)
        return outs


def interpolate_mask(mask: Tensor, size: Sequence[int]) -> Tensor:
    """Nearest-neighbour resize of a (B, H, W) bool padding mask (as the reference)."""
    return F.interpolate(mask[None].float(), size=tuple(size)).to(torch.bool)[0]


# name -> ResNet kwargs
RESNET_CONFIGS: dict[str, dict] = {
    "r50": dict(block="bottleneck", layers=(3, 4, 6, 3), widths=(64, 128, 256, 512), stem_width=64, norm="frozen_bn"),
    "resnet_tiny": dict(block="basic", layers=(1, 1, 1, 1), widths=(16, 32, 64, 128), stem_width=16, norm="gn"),
}
RESNET_CONFIGS["tiny"] = RESNET_CONFIGS["resnet_tiny"]  # short alias


class ResNetBackbone(nn.Module):
    """ResNet trunk under ``body`` (keys ``body.conv1.weight`` ...) returning the requested
    stages (0 = C2 ... 3 = C5) and their padding masks.

    ``freeze_stem_and_layer1`` reproduces the reference: parameters outside layer2-4 do not train.
    """

    def __init__(self, return_interm_indices: Sequence[int] = (1, 2, 3), freeze_stem_and_layer1: bool = True, **resnet_kwargs) -> None:
        super().__init__()
        self.body = ResNet(**resnet_kwargs)
        self.return_interm_indices = tuple(int(i) for i in return_interm_indices)
        self.num_channels = [self.body.stage_channels[i] for i in self.return_interm_indices]
        self.strides = [4 * 2**i for i in self.return_interm_indices]
        if freeze_stem_and_layer1:
            for name, p in self.body.named_parameters():
                if not any(k in name for k in ("layer2", "layer3", "layer4")):
                    p.requires_grad_(False)

    def forward(self, images: Tensor, mask: Tensor) -> list[tuple[Tensor, Tensor]]:
        feats = self.body(images, self.return_interm_indices)
        return [(f, interpolate_mask(mask, f.shape[-2:])) for f in feats]
