"""`--categories` must match the class count of the weights: `yopo predict --categories housecat` with a
NOCS model (6 classes) named its detections box, bottle, can, ... and let `--index` on a HouseCat6D
index pass the category-set check, so the evaluation scored NOCS classes as HouseCat6D ones.
"""

import json

import pytest
import torch

from yopo.config import load_params
from yopo.io import ConfigError
from yopo.model import build_model
from yopo.predict import Predictor


def test_a_category_set_of_another_class_count_than_the_weights_is_refused(tmp_path):
    params = load_params(variant="tiny", overrides=["model.enc_layers=1", "model.dec_layers=1", "model.hidden_dim=32",
                                                    "model.nheads=2", "model.dim_feedforward=64", "model.num_queries=10"])
    params = {k: v for k, v in params.items() if not k.startswith("_")}
    torch.manual_seed(0)
    torch.save({"format": "yopo-model", "version": 1, "model": build_model(params, num_classes=6).state_dict(),
                "extra": {"params_json": json.dumps(params), "category_set": "nocs"}}, tmp_path / "model.pt")
    assert Predictor.from_checkpoint(tmp_path / "model.pt", device="cpu", categories="nocs").categories.name == "nocs"
    with pytest.raises(ConfigError, match=r"weights predict 6 classes but category set 'housecat' has 10"):
        Predictor.from_checkpoint(tmp_path / "model.pt", device="cpu", categories="housecat")
