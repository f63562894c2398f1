"""train.pose_loss_scale_before_drop applies until the first lr drop: a step or wsd schedule without a
drop epoch below train.epochs keeps the scale for the whole run, which is warned about (a cosine
schedule, which has no drop at all, is refused)."""

from __future__ import annotations

import pytest

from yopo.config import load_params
from yopo.train.settings import settings_from_params


@pytest.mark.parametrize("schedule", ["step", "wsd"])
@pytest.mark.parametrize("drops", ["[]", "[12]", "[20]"])
def test_a_scale_without_a_reached_drop_is_warned_about(schedule, drops):
    params = load_params(variant="tiny", overrides=[f"train.lr_schedule={schedule}", f"train.lr_drop_epochs={drops}"])
    with pytest.warns(UserWarning, match=rf"train\.pose_loss_scale_before_drop=0\.5 .*train\.lr_drop_epochs="
                                         rf"\[[0-9]*\] has none below train\.epochs=12 .*'{schedule}'.*whole run"):
        assert settings_from_params(params).pose_loss_scale_before_drop == 0.5
    assert settings_from_params(params, finetune=True).pose_loss_scale_before_drop == 1.0  # RFT: no scale


@pytest.mark.filterwarnings("error")
def test_a_reached_drop_or_no_scale_is_accepted_silently():
    assert settings_from_params(load_params(variant="tiny")).pose_loss_scale_before_drop == 0.5  # drop at 10 of 12
    assert settings_from_params(load_params(variant="tiny", overrides=["train.lr_drop_epochs=[20, 11]"])).lr_drop_epochs
    no_scale = load_params(variant="tiny", overrides=["train.lr_drop_epochs=[]", "train.pose_loss_scale_before_drop=1.0"])
    assert settings_from_params(no_scale).pose_loss_scale_before_drop == 1.0


def test_the_learning_curve_default_trains_at_full_pose_weight(load_benchmark, monkeypatch, tmp_path):
    """bench_learning_curve without --keep-epochs (1000 epochs, no drop) sets the scale to 1."""
    bench = load_benchmark("bench_learning_curve")
    seen = {}

    def fake_run_training(params, *args, **kwargs):
        seen["settings"] = settings_from_params(params)
        raise SystemExit(0)

    monkeypatch.setattr("yopo.train.stage.run_training", fake_run_training)
    with pytest.raises(SystemExit):
        bench.main(["--train-index", "I", "--val-index", "V", "--out", str(tmp_path / "out")])
    s = seen["settings"]
    assert (s.epochs, list(s.lr_drop_epochs), s.pose_loss_scale_before_drop) == (1000, [], 1.0)
