"""TrainLogger and format_duration at their edges (mutation-testing round, yopo/train/logging.py):
a zero ETA, a log interval of 0, and a step without a finite loss."""

from __future__ import annotations

import io
import json
import math

from yopo.train.logging import TrainLogger, format_duration, read_train_table


def test_format_duration_closed_form():
    # the ETA at the last step is 0 s, shown as 0:00 (only an unknown or negative time is "?")
    assert format_duration(0) == "0:00"
    assert format_duration(0.4) == "0:00"
    assert format_duration(59.6) == "1:00"
    assert format_duration(3599) == "59:59"
    assert format_duration(3725) == "1:02:05"
    assert [format_duration(v) for v in (-1.0, math.nan, math.inf)] == ["?", "?", "?"]


def test_log_every_zero_logs_every_step(tmp_path):
    """train.log_every_steps 0 is taken as 1 (a row per step), not a ZeroDivisionError at step 1."""
    lg = TrainLogger(tmp_path, total_steps=3, log_every=0, stream=io.StringIO(), use_tqdm=False, clock=lambda: 60.0)
    assert lg.log_every == 1
    for step in (1, 2, 3):
        lg.step(step, 0, 1, {"loss": float(step)}, 1e-4, None, images=1)
    assert [r["step"] for r in read_train_table(tmp_path)] == [1, 2, 3]


def test_a_row_without_a_finite_loss_keeps_metrics_json_strict(tmp_path):
    """A step function that returns no total ``loss`` (or a NaN one) leaves the train.tsv cell as nan;
    metrics.json, which must stay strict JSON for DVC, leaves the value out instead of stopping the run."""
    lg = TrainLogger(tmp_path, total_steps=2, log_every=1, stream=io.StringIO(), use_tqdm=False, clock=lambda: 60.0)
    lg.step(1, 0, 1, {"loss_ce": 0.5}, 1e-4, None, images=1)
    lg.step(2, 0, 1, {"loss": float("nan"), "loss_ce": 0.25}, 1e-4, None, images=1)
    rows = read_train_table(tmp_path)
    assert [r["step"] for r in rows] == [1, 2] and all(math.isnan(r["loss"]) for r in rows)
    summary = json.loads((tmp_path / "metrics.json").read_text(),
                         parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))
    assert summary["step"] == 2 and "loss" not in summary["train"] and summary["train"]["loss_ce"] == 0.25
