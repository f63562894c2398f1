"""YOPO model: the DINO detector (``dino``), its parts, checkpoints, and (from ``yopo.model.yopo``)
``build_model(params)`` which assembles DINO + the pose head."""

from __future__ import annotations

from typing import Any

from .dino import DINO, dino_kwargs_from_params
from .deform_attn import MSDeformAttn, ms_deform_attn_core
from .denoising import prepare_cdn, split_dn

__all__ = ["DINO", "dino_kwargs_from_params", "MSDeformAttn", "ms_deform_attn_core", "prepare_cdn", "split_dn", "build_model"]


def __getattr__(name: str) -> Any:
    # build_model lives in yopo.model.yopo (pose head + assembly); imported lazily so that the
    # detector is usable on its own and no import cycle arises
    if name == "build_model":
        from .yopo import build_model

        return build_model
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
