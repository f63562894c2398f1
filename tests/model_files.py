"""``model.pt`` files as ``yopo train`` writes them, with random weights, for the tests of the
predictor and of the commands that read a model (nothing is trained or downloaded)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from yopo.config import load_params

# a very small YOPO: one encoder and one decoder layer, 32 channels, 10 queries
SMALL_MODEL = ("model.enc_layers=1", "model.dec_layers=1", "model.hidden_dim=32", "model.nheads=2",
               "model.dim_feedforward=64", "model.num_queries=10")


def tiny_params(*overrides: str) -> dict[str, Any]:
    """The ``tiny`` variant's params with ``overrides``, without the private keys (as a run records them)."""
    params = load_params(variant="tiny", overrides=list(overrides))
    return {k: v for k, v in params.items() if not k.startswith("_")}


def write_model_file(path: str | Path, params: dict[str, Any], num_classes: int = 6,
                     category_set: str | None = "nocs") -> Path:
    """A model.pt of a model built from ``params`` after ``torch.manual_seed(0)``: the weights, the params
    and the category set (left out when None, as in files from before it was recorded)."""
    from yopo.model import build_model

    torch.manual_seed(0)
    extra = {"params_json": json.dumps(params)} | ({"category_set": category_set} if category_set else {})
    torch.save({"format": "yopo-model", "version": 1, "model": build_model(params, num_classes=num_classes).state_dict(),
                "extra": extra}, path)
    return Path(path)
