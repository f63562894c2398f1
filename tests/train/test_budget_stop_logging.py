"""A run stopped by its time budget: the partial logging window reaches train.tsv and metrics.json, and
resuming it (the budget already spent) neither evaluates that step again nor rewrites its files; a
resumed logger keeps metrics.json's train section; dvclive's step axis is the optimizer step; a checkpoint
at an evaluation step records that evaluation; a resume drops dvclive's rows logged after the checkpoint."""

from __future__ import annotations

import io
import json
import sys
import time
import types

import pytest

from yopo.train.checkpoint import last_checkpoint, load_checkpoint
from yopo.train.logging import TrainLogger, read_eval_table, read_train_table, truncate_dvclive_after

from .toy import Interrupted, ToyStep, make_trainer, toy_settings


class SlowStep(ToyStep):
    """0.1 s per micro-batch: a 0.01-minute budget stops the run after a few steps."""

    def __call__(self, model, batch):
        time.sleep(0.1)
        return super().__call__(model, batch)


def _budget_run(run_dir, evals):
    def eval_fn(model, step, epoch):
        evals.append(step)
        return {"iou25": 1.0}

    # log_every and the checkpoint interval beyond any step the budget allows: only the stop writes
    s = toy_settings(epochs=50, log_every_steps=1000, checkpoint_every_steps=1000, max_minutes=0.01)
    return make_trainer(run_dir, s, SlowStep(), eval_fn=eval_fn, stream=io.StringIO())


def _stamp(path):
    st = path.stat()
    return st.st_ino, st.st_mtime_ns


def test_budget_stop_flushes_the_window_and_a_resume_does_not_evaluate_or_write_again(tmp_path):
    evals: list[int] = []
    first = _budget_run(tmp_path, evals).fit()
    assert first.stopped_by_budget and first.global_step >= 1
    n = first.global_step
    rows = read_train_table(tmp_path)
    assert [r["step"] for r in rows] == [n]  # the steps after the last log_every row (none here)
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert round(summary["train"]["loss"], 4) == round(rows[0]["loss"], 4) and "loss_reg" in summary["train"]
    assert evals == [n] and [r["step"] for r in read_eval_table(tmp_path)] == [n]

    files = [last_checkpoint(tmp_path), tmp_path / "model.pt", tmp_path / "train_summary.json"]
    before = [_stamp(f) for f in files]
    again = _budget_run(tmp_path, evals)
    again.load(last_checkpoint(tmp_path))
    second = again.fit()
    assert second.stopped_by_budget and second.global_step == n
    assert evals == [n]  # no second held-out pass at the same step
    assert [r["step"] for r in read_eval_table(tmp_path)] == [n]  # no duplicate eval.tsv row
    assert [r["step"] for r in read_train_table(tmp_path)] == [n]
    assert second.final_metrics["step"] == n and second.final_metrics["iou25"] == 1.0
    assert [_stamp(f) for f in files] == before  # nothing trained or evaluated: the files stay as they are
    assert json.loads((tmp_path / "metrics.json").read_text())["train"] == summary["train"]


def test_flush_window_writes_only_an_unlogged_step(tmp_path):
    lg = TrainLogger(tmp_path, total_steps=100, log_every=4, stream=io.StringIO(), use_tqdm=False,
                     clock=lambda: 60.0)
    lg.flush_window()  # nothing recorded yet
    assert read_train_table(tmp_path) == []
    for step in range(1, 7):
        lg.step(step, 0, 1, {"loss": float(step)}, 1e-4, None, images=2)
    lg.flush_window()
    lg.flush_window()  # step 6 has its row already
    rows = read_train_table(tmp_path)
    assert [r["step"] for r in rows] == [4, 6] and [r["loss"] for r in rows] == [2.5, 5.5]
    lg.step(7, 0, 1, {"loss": 7.0}, 1e-4, None, images=2)
    lg.step(8, 0, 1, {"loss": 8.0}, 1e-4, None, images=2)  # a log_every step: its own row
    lg.flush_window()
    assert [r["step"] for r in read_train_table(tmp_path)] == [4, 6, 8]


def test_a_resumed_logger_keeps_the_train_section_of_metrics_json(tmp_path):
    lg = TrainLogger(tmp_path, total_steps=100, log_every=2, stream=io.StringIO(), use_tqdm=False,
                     clock=lambda: 60.0)
    for step in range(1, 5):
        lg.step(step, 0, 1, {"loss": float(step), "loss_ce": 0.5}, 1e-4, None, images=2, grad_norm=3.0)
    again = TrainLogger(tmp_path, total_steps=100, log_every=2, stream=io.StringIO(), use_tqdm=False,
                        start_step=4, clock=lambda: 61.0)
    again.evaluation(4, 0, {"iou50": 12.5})  # before the resumed run's first row
    summary = json.loads((tmp_path / "metrics.json").read_text())
    train = summary["train"]
    assert (train["loss"], train["loss_ce"], train["grad_norm"], train["lr"]) == (3.5, 0.5, 3.0, 1e-4)
    assert summary["eval"]["iou50"] == 12.5


def test_dvclive_steps_are_the_optimizer_steps_after_a_resume(tmp_path, monkeypatch):
    calls: list[tuple[str, int]] = []

    class Live:  # dvclive.Live's step API: a settable ``step``, next_step() adds one
        def __init__(self, **kwargs):
            self.step = 0  # with resume=True dvclive goes on from its own last step, not the run's

        def log_metric(self, name, value, **kwargs):
            calls.append((name, self.step))

        def next_step(self):
            self.step += 1

        def end(self):
            pass

    monkeypatch.setitem(sys.modules, "dvclive", types.SimpleNamespace(Live=Live))
    lg = TrainLogger(tmp_path, total_steps=100, log_every=10, stream=io.StringIO(), use_tqdm=False, dvclive=True,
                     start_step=40, clock=lambda: 60.0)
    for step in range(41, 61):
        lg.step(step, 0, 1, {"loss": 1.0}, 1e-4, 1e-5, images=2)
        if step == 50:
            lg.evaluation(step, 0, {"iou50": 10.0})
    lg.close()
    assert [s for name, s in calls if name == "train/loss"] == [50, 60]
    assert [s for name, s in calls if name == "eval/iou50"] == [50]


def test_a_step_checkpoint_records_its_evaluation_so_a_resume_does_not_log_it_twice(tmp_path):
    evals: list[int] = []

    def eval_fn(model, step, epoch):
        evals.append(step)
        return {"iou25": float(step)}

    # 6 steps per epoch of 2 micro-batches; a checkpoint and an evaluation every 2 steps
    s = toy_settings(epochs=2, checkpoint_every_steps=2, eval_every_steps=2, eval_every_epochs=0)
    with pytest.raises(Interrupted):  # at the first micro-batch of step 5: after step 4's checkpoint and evaluation
        make_trainer(tmp_path, s, ToyStep(stop_after=8), eval_fn=eval_fn, stream=io.StringIO()).fit()
    assert evals == [2, 4]
    ck = load_checkpoint(last_checkpoint(tmp_path))
    assert ck["progress"]["global_step"] == 4 and ck["last_eval"]["step"] == 4
    # resumed with the budget already spent, it stops at once: step 4 has its evaluation and its row
    again = make_trainer(tmp_path, toy_settings(epochs=2, checkpoint_every_steps=2, eval_every_steps=2,
                                                eval_every_epochs=0, max_minutes=1e-9),
                         eval_fn=eval_fn, stream=io.StringIO())
    again.load(last_checkpoint(tmp_path))
    result = again.fit()
    assert result.stopped_by_budget and result.global_step == 4
    assert evals == [2, 4] and [r["step"] for r in read_eval_table(tmp_path)] == [2, 4]
    assert result.final_metrics["iou25"] == 4.0


def _dvclive_table(path, rows, header=("step", "loss")):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\t".join(header) + "\n" + "".join("\t".join(map(str, r)) + "\n" for r in rows))


def test_truncate_dvclive_after_drops_the_steps_logged_after_the_checkpoint(tmp_path):
    live = tmp_path / "dvclive"
    loss = live / "plots" / "metrics" / "train" / "loss.tsv"
    iou = live / "plots" / "metrics" / "eval" / "iou50.tsv"
    other = live / "plots" / "metrics" / "notes.tsv"
    # dvclive 3.x's layout: "step\t<name>", with a timestamp column when timestamps are on
    _dvclive_table(loss, [(s, 1.0 / s) for s in range(1, 7)])
    _dvclive_table(iou, [(1700000000, 2, 5.0), (1700000001, 4, 7.5), (1700000002, 6, 9.0)],
                   header=("timestamp", "step", "iou50"))
    other.write_text("name\tvalue\nx\t1\n")
    done = truncate_dvclive_after(live, 4)
    assert sorted(done) == sorted([loss, iou])
    assert [ln.split("\t")[0] for ln in loss.read_text().splitlines()] == ["step", "1", "2", "3", "4"]
    assert [ln.split("\t")[1] for ln in iou.read_text().splitlines()] == ["step", "2", "4"]
    assert other.read_text() == "name\tvalue\nx\t1\n"
    assert truncate_dvclive_after(live, 4) == []  # nothing left to drop: no rewrite
    assert truncate_dvclive_after(tmp_path / "absent", 4) == []


def test_a_resumed_logger_truncates_dvclive_tables_before_dvclive_reads_them(tmp_path, monkeypatch):
    table = tmp_path / "dvclive" / "plots" / "metrics" / "train" / "loss.tsv"
    _dvclive_table(table, [(s, 1.0) for s in (10, 20, 30, 40, 50)])  # a killed run got to step 50
    seen: list[str] = []

    class Live:
        def __init__(self, **kwargs):
            seen.append(table.read_text())
            self.step = 0

        def end(self):
            pass

    monkeypatch.setitem(sys.modules, "dvclive", types.SimpleNamespace(Live=Live))
    TrainLogger(tmp_path, total_steps=100, log_every=10, stream=io.StringIO(), use_tqdm=False, dvclive=True,
                start_step=30, clock=lambda: 60.0).close()
    assert seen == ["step\tloss\n10\t1.0\n20\t1.0\n30\t1.0\n"]
