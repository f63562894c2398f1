"""TrainLogger's rows, summary and resume truncation with worked values."""

from __future__ import annotations

import io
import json
import math


from yopo.train.logging import TrainLogger, defined_or_none, means_by_images_seen, read_train_table


def _logger(run, total, start=0, clock=None):
    return TrainLogger(run, total_steps=total, log_every=2, stream=io.StringIO(), use_tqdm=False,
                       start_step=start, clock=clock or (lambda: 60.0))


def test_rows_hold_window_means_epochs_from_one_and_the_last_step(tmp_path):
    lg = _logger(tmp_path, total=5)
    for step in range(1, 6):
        lg.step(step, epoch=step // 3, num_epochs=2, losses={"loss": float(step), "loss_ce": 2.0 * step},
                lr=1e-4, lr_backbone=1e-5, images=2, grad_norm=10.0 * step)
    rows = read_train_table(tmp_path)
    assert [r["step"] for r in rows] == [2, 4, 5]  # every 2nd step and the last one
    assert [r["loss"] for r in rows] == [1.5, 3.5, 5.0]  # means over each window
    assert [r["loss_ce"] for r in rows] == [3.0, 7.0, 10.0]
    assert [r["grad_norm"] for r in rows] == [15.0, 35.0, 50.0]
    assert [r["epoch"] for r in rows] == [1, 2, 2]  # 1-based
    assert rows[0]["lr_backbone"] == 1e-5 and rows[0]["lr"] == 1e-4
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert summary["step"] == 5 and summary["epoch"] == 2 and summary["train"]["loss"] == 5.0


def test_resume_keeps_the_rows_up_to_the_checkpoint_step_and_its_last_evaluation(tmp_path):
    lg = _logger(tmp_path, total=8)
    for step in range(1, 7):
        lg.step(step, 0, 1, {"loss": 1.0}, 1e-4, 1e-5, 1)
        if step in (2, 4, 6):
            lg.evaluation(step, 0, {"iou50": 10.0 * step, "10cm": float("inf")})
    again = _logger(tmp_path, total=8, start=4)  # resumed from the checkpoint of step 4
    assert [r["step"] for r in again.train_table.rows] == ["2", "4"]
    assert [r["step"] for r in again.eval_table.rows] == ["2", "4"]
    again.step(5, 0, 1, {"loss": 1.0}, 1e-4, 1e-5, 1)
    again.step(6, 0, 1, {"loss": 1.0}, 1e-4, 1e-5, 1)
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert summary["eval"]["iou50"] == 40.0  # the last evaluation before the checkpoint, not the first
    assert summary["eval"]["10cm"] is None  # an undefined metric (inf) is null
    assert [r["step"] for r in read_train_table(tmp_path)] == [2, 4, 6]  # no duplicate of step 6


def test_defined_or_none_and_image_windows():
    assert [defined_or_none(v) for v in (float("nan"), float("inf"), -math.inf, "", "x", 0.0, 3)] == [
        None, None, None, None, "x", 0.0, 3]
    rows = [{"step": s, "loss": float(s)} for s in (1, 2, 3, 4)]
    # 2 images per step: 2, 4, 6, 8 images; windows of 4 hold (0, 4] and (4, 8]
    out = means_by_images_seen(rows, images_per_step=2, window=4, columns=["loss"])
    assert [(o["images_from"], o["images_to"], o["rows"], o["loss"]) for o in out] == [
        (0, 4, 2, 1.5), (4, 8, 2, 3.5)]
