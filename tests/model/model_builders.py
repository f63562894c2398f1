"""Small models and checkpoint contents shared by the model tests."""

from __future__ import annotations

import torch

from yopo.config import load_params
from yopo.model.dino import DINO

#: A DINO small enough for CPU tests, with the official checkpoints' 91 COCO classes by default.
TINY_DINO = dict(backbone="resnet_tiny", hidden_dim=64, nheads=4, enc_layers=1, dec_layers=2, dim_feedforward=64,
                 num_queries=20)


def tiny_dino(**kw: object) -> DINO:
    """:data:`TINY_DINO` (91 classes unless ``kw`` says otherwise), seeded."""
    torch.manual_seed(0)
    return DINO(**(TINY_DINO | {"num_classes": 91} | kw))


def detrex_heads(num_dec_layers: int = 2, dim: int = 64, level_embed: float = 0.0) -> dict[str, torch.Tensor]:
    """detrex-layout class / box heads with a distinct value per layer (index num_dec_layers = the
    encoder head), and the level embedding filled with ``level_embed``."""
    sd: dict[str, torch.Tensor] = {"transformer.level_embeds": torch.full((4, dim), level_embed)}
    for layer in range(num_dec_layers + 1):
        sd[f"class_embed.{layer}.weight"] = torch.full((80, dim), float(layer))
        sd[f"class_embed.{layer}.bias"] = torch.full((80,), float(layer))
        for i, (out, inp) in enumerate(((dim, dim), (dim, dim), (4, dim))):
            sd[f"bbox_embed.{layer}.layers.{i}.weight"] = torch.full((out, inp), float(layer))
            sd[f"bbox_embed.{layer}.layers.{i}.bias"] = torch.full((out,), float(layer))
    return sd


def tiny_yopo_params(**pose: object) -> dict:
    """``tiny``'s params at test widths (32 wide, 1 + 2 layers, 10 queries), ``pose`` into the pose head."""
    p = load_params(variant="tiny", validate_variants=False)
    p["model"].update(hidden_dim=32, nheads=2, enc_layers=1, dec_layers=2, dim_feedforward=64, num_queries=10)
    p["model"]["pose_head"].update(pose)
    return p
