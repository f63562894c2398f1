"""benchmarks/bench_learning_curve.py: the targets check on the curve, and the raw weights of an EMA run
read from its last checkpoint."""

from __future__ import annotations

import pytest
import torch

from yopo.config import load_params
from yopo.model.yopo import build_model
from yopo.train.checkpoint import save_checkpoint


@pytest.fixture(scope="module")
def bench(load_benchmark):
    return load_benchmark("bench_learning_curve")


def test_raw_end_reading_evaluates_the_checkpoint_weights_not_the_ema(bench, tmp_path, monkeypatch):
    import yopo.train.held_out as held_out

    params = load_params(variant="tiny", overrides=["train.ema.enabled=true", "evaluation.nms_iou=0.5"])
    torch.manual_seed(0)
    raw = build_model(params, 6)
    ema = {k: v + 1.0 if v.is_floating_point() else v for k, v in raw.state_dict().items()}
    run = tmp_path / "run"
    save_checkpoint(run / "checkpoints" / "last.pt", {
        "model": raw.state_dict(), "ema": {"module": ema}, "extra": {"num_classes": 6},
        "progress": {"global_step": 123, "epoch": 4}})
    seen = {}

    def fake_evaluator(p, val_index, device, batch_size=4):
        seen.update(params=p, val_index=val_index, batch_size=batch_size)

        def evaluate(model, step, epoch):
            seen.update(training=model.training, step=step, epoch=epoch, grad=torch.is_grad_enabled(),
                        state={k: v.clone() for k, v in model.state_dict().items()})
            return {"iou25": 12.5, "10cm": 25.0}
        return evaluate

    monkeypatch.setattr(held_out, "held_out_evaluator", fake_evaluator)
    got = bench.raw_end_reading(params, run, "some/val_index")
    assert got == {"step": 123, "iou25": 12.5, "10cm": 25.0}
    assert seen["val_index"] == "some/val_index" and seen["params"]["evaluation"]["nms_iou"] == 0.5
    assert seen["batch_size"] == params["train"]["batch_size_per_gpu"]
    assert (seen["step"], seen["epoch"], seen["training"], seen["grad"]) == (123, 5, False, False)
    for k, v in raw.state_dict().items():
        assert torch.equal(seen["state"][k], v), k


def test_targets_read_the_last_evaluation_within_each_horizon(bench):
    rows = [{"minutes": "13.7", "step": "2000", "iou25": "17.86", "10cm": "22.96"},
            {"minutes": "20.4", "step": "3000", "iou25": "36.0", "10cm": "51.0"},  # inside the 0.5-min grace
            {"minutes": "55.0", "step": "8000", "iou25": "50.0", "10cm": "59.9"}]
    checks = bench.curve_report(rows, budget=60)
    assert checks["20min"]["step"] == 3000 and checks["20min"]["met"]
    assert checks["60min"]["reached"] == {"iou25": 50.0, "10cm": 59.9} and not checks["60min"]["met"]
    assert bench.format_check("60min", checks["60min"]) == (
        "target 60min (step 8000, 55.0 min): iou25 50.0 of 50, 10cm 59.9 of 60 -> NOT MET")
    assert list(bench.curve_report(rows, budget=20)) == ["20min"]  # no 60-minute check in a 20-minute run
    early = bench.curve_report([{"minutes": "25", "step": "10", "iou25": "1", "10cm": "1"}], budget=20)
    assert bench.format_check("20min", early["20min"]) == "target 20min: no held-out evaluation within it -> NOT MET"


@pytest.mark.parametrize("minutes, iou25, code", [(10, 1.0, 0), (20, 1.0, 1), (20, 40.0, 0)])
def test_exit_code_is_0_when_every_reached_target_is_met(bench, monkeypatch, tmp_path, capsys, minutes, iou25, code):
    # a budget short of every horizon reaches no target: 0, with a line saying so (not a failure)
    import types

    import yopo.train.logging as train_logging
    import yopo.train.stage as stage

    monkeypatch.setattr(stage, "run_training", lambda *a, **k: types.SimpleNamespace(global_step=10, epochs_done=1))
    rows = [{"minutes": str(minutes), "step": "10", "iou25": str(iou25), "iou50": "0", "10cm": "60",
             "10deg10cm": "0", "5deg5cm": "0"}]
    monkeypatch.setattr(train_logging, "read_eval_table", lambda out: rows)
    monkeypatch.setattr(bench, "raw_end_reading", lambda *a: {"step": 10})
    got = bench.main(["--train-index", "I", "--val-index", "V", "--out", str(tmp_path / "o"), "--minutes", str(minutes)])
    assert got == code
    out = capsys.readouterr().out
    assert ("no target horizon (20 min, 60 min) within the 10-minute budget" in out) == (minutes == 10)
