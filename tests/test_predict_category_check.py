"""`--categories` must match the class count of the weights: `yopo predict --categories housecat` with a
NOCS model (6 classes) named its detections box, bottle, can, ... and let `--index` on a HouseCat6D
index pass the category-set check, so the evaluation scored NOCS classes as HouseCat6D ones.
"""

import pytest

from yopo.io import ConfigError
from yopo.predict import Predictor

from model_files import SMALL_MODEL, tiny_params, write_model_file


def test_a_category_set_of_another_class_count_than_the_weights_is_refused(tmp_path):
    write_model_file(tmp_path / "model.pt", tiny_params(*SMALL_MODEL))
    assert Predictor.from_checkpoint(tmp_path / "model.pt", device="cpu", categories="nocs").categories.name == "nocs"
    with pytest.raises(ConfigError, match=r"weights predict 6 classes but category set 'housecat' has 10"):
        Predictor.from_checkpoint(tmp_path / "model.pt", device="cpu", categories="housecat")
