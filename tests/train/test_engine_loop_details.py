"""Details of the training loop pinned against worked values on the toy model: what the logs record
per step (the micro-batch mean of the losses, the gradient norm, both learning rates, the images),
the evaluation cadence, the budget stop (driven deterministically through the all-ranks clock), what
a resume carries over (clocks, lr-drop count of old checkpoints, seed check), when a finished run's
files are written again, the guard-rail messages, and the ``yopo train`` command's last line."""

from __future__ import annotations

import io
import json
import os
import shlex
import sys
from pathlib import Path

import pytest
import torch

from yopo import cli
from yopo.io import ConfigError, safe_torch_load
from yopo.train import engine
from yopo.train.checkpoint import CheckpointError, last_checkpoint, load_checkpoint
from yopo.train.engine import NonFiniteLossError, TrainingOOMError, TrainResult
from yopo.train.logging import TrainLogger, read_eval_table, read_train_table

from .toy import Interrupted, ToyStep, make_trainer, toy_settings

REPO = Path(__file__).resolve().parents[2]


class Recorder(ToyStep):
    """ToyStep that records every micro-batch's total and terms (as floats)."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.totals: list[float] = []
        self.terms: list[dict[str, float]] = []

    def __call__(self, model, batch):
        total, terms = super().__call__(model, batch)
        self.totals.append(float(total.detach()))
        self.terms.append({k: float(v.detach()) for k, v in terms.items()})
        return total, terms


def _clock(monkeypatch, values):
    """Replace the all-ranks budget clock (fraction of train.max_minutes spent) by ``values`` in turn
    (the last one repeats): the budget stop and budget_schedule without timing."""
    seq = list(values)

    def fake(value, device="cpu"):
        return seq.pop(0) if len(seq) > 1 else seq[0]

    monkeypatch.setattr(engine, "max_over_ranks", fake)


# ------------------------------------------------------------------ what each step logs


def test_the_logged_losses_are_the_mean_of_the_micro_batches(tmp_path):
    """train.tsv's loss and loss terms at step k: the mean over its 2 micro-batches (weights 1/accum)."""
    rec = Recorder()
    tr = make_trainer(tmp_path, toy_settings(epochs=1, eval_every_epochs=0), step_fn=rec, stream=io.StringIO())
    assert tr.accum == 2
    tr.fit()
    rows = read_train_table(tmp_path)
    assert [r["step"] for r in rows] == list(range(1, 7)) and len(rec.totals) == 12
    for k, row in enumerate(rows):
        a, b = 2 * k, 2 * k + 1
        assert row["loss"] == pytest.approx((rec.totals[a] + rec.totals[b]) / 2, rel=1e-5)
        for term in ("loss_reg", "loss_aux"):
            assert row[term] == pytest.approx((rec.terms[a][term] + rec.terms[b][term]) / 2, rel=1e-5)


def test_the_step_functions_log_filter_drops_terms_from_the_logs(tmp_path):
    class Filtered(ToyStep):
        log_filter = staticmethod(lambda key: key != "loss_aux")

    make_trainer(tmp_path, toy_settings(epochs=1, eval_every_epochs=0), step_fn=Filtered(), stream=io.StringIO()).fit()
    header = (tmp_path / "metrics" / "train.tsv").read_text().splitlines()[0].split("\t")
    assert "loss_reg" in header and "loss_aux" not in header


@pytest.mark.parametrize("clip", [0.0, 0.1])
def test_the_logged_grad_norm_is_the_total_norm_before_clipping(tmp_path, clip):
    """grad_norm = sqrt(sum of squared gradient entries) of the step, before clipping (with
    clip_max_norm 0 the loop computes it itself)."""
    tr = make_trainer(tmp_path, toy_settings(epochs=1, clip_max_norm=clip, eval_every_epochs=0), stream=io.StringIO())
    raw = []
    real_unscale = tr.scaler.unscale_

    def unscale(opt):  # called once per step, after the backward passes and before the clipping
        real_unscale(opt)
        grads = [p.grad for g in opt.param_groups for p in g["params"] if p.grad is not None]
        raw.append(float(torch.sqrt(sum((g.double() ** 2).sum() for g in grads))))

    tr.scaler.unscale_ = unscale
    tr.fit()
    logged = [r["grad_norm"] for r in read_train_table(tmp_path)]
    assert len(logged) == len(raw) == 6
    assert logged == pytest.approx(raw, rel=1e-4)
    if clip:
        assert max(raw) > clip  # the clipping had something to do: the logged value is the unclipped norm


def test_both_learning_rates_are_logged_per_step(tmp_path):
    # toy: lr 1e-2, backbone 1e-3, a x0.1 drop after epoch 2 of 3 (6 steps per epoch)
    make_trainer(tmp_path, toy_settings(eval_every_epochs=0), stream=io.StringIO()).fit()
    rows = read_train_table(tmp_path)
    assert [r["lr"] for r in rows] == pytest.approx([1e-2] * 12 + [1e-3] * 6)
    assert [r["lr_backbone"] for r in rows] == pytest.approx([1e-3] * 12 + [1e-4] * 6)


def test_every_step_counts_the_global_batch_of_images(tmp_path, monkeypatch):
    seen = []
    real_step = TrainLogger.step

    def spy(self, *args, **kwargs):
        seen.append(kwargs["images"])
        return real_step(self, *args, **kwargs)

    monkeypatch.setattr(TrainLogger, "step", spy)
    tr = make_trainer(tmp_path, toy_settings(epochs=1, batch_size_per_gpu=2, global_batch_size=4, eval_every_epochs=0),
                      stream=io.StringIO())
    tr.fit()
    assert seen == [4] * 6  # 2 per micro-batch x 2 accumulation steps


# ------------------------------------------------------------------ evaluation cadence


def test_eval_every_steps_evaluates_at_every_multiple(tmp_path):
    steps = []
    make_trainer(tmp_path, toy_settings(epochs=1, eval_every_steps=2, eval_every_epochs=0),
                 eval_fn=lambda m, s, e: steps.append(s) or {"iou25": 1.0}, stream=io.StringIO()).fit()
    assert steps == [2, 4, 6]  # the last one is also the end of training: evaluated once


@pytest.mark.parametrize("every, expected", [(2, [12, 18]), (0, [18])])
def test_the_last_epoch_is_evaluated_whatever_the_epoch_cadence(tmp_path, every, expected):
    steps = []
    tr = make_trainer(tmp_path, toy_settings(epochs=3, eval_every_epochs=every),
                      eval_fn=lambda m, s, e: steps.append(s) or {"iou25": float(s)}, stream=io.StringIO())
    res = tr.fit()
    assert steps == expected
    # the summary's last evaluation names its 1-based epoch, as eval.tsv does
    assert res.final_metrics["step"] == 18 and res.final_metrics["epoch"] == 3
    assert read_eval_table(tmp_path)[-1]["epoch"] == 3
    assert json.loads((tmp_path / "train_summary.json").read_text())["last_eval"]["epoch"] == 3


# ------------------------------------------------------------------ the time budget


def test_a_budget_stop_inside_an_epoch_reports_the_fraction_of_epochs(tmp_path, monkeypatch):
    _clock(monkeypatch, [0.5] * 8 + [1.5])  # the clock passes the budget before step 9
    tr = make_trainer(tmp_path, toy_settings(epochs=3, max_minutes=10.0, eval_every_epochs=0), stream=io.StringIO())
    res = tr.fit()
    assert res.stopped_by_budget and res.global_step == 8
    assert res.epochs_done == pytest.approx(8 / 6)  # epoch 2, step 2 of 6
    final = safe_torch_load(tmp_path / "model.pt")
    assert final["global_step"] == 8 and final["epochs_done"] == pytest.approx(8 / 6)
    summary = json.loads((tmp_path / "train_summary.json").read_text())
    assert summary["stopped_by_time_budget"] is True and summary["epochs_done"] == pytest.approx(8 / 6)
    assert summary["global_step"] == 8 and summary["total_steps"] == 18


def test_a_finished_run_is_not_reported_as_stopped_by_the_budget(tmp_path, monkeypatch):
    _clock(monkeypatch, [0.5])
    res = make_trainer(tmp_path, toy_settings(epochs=1, max_minutes=10.0), stream=io.StringIO()).fit()
    assert not res.stopped_by_budget and res.global_step == 6 and res.epochs_done == 1.0
    summary = json.loads((tmp_path / "train_summary.json").read_text())
    assert summary["stopped_by_time_budget"] is False and summary["epochs_done"] == 1.0


@pytest.mark.parametrize("budget_schedule, first_lr", [(False, 1e-2), (True, 1e-3)])
def test_only_budget_schedule_lets_the_spent_budget_advance_the_lr(tmp_path, monkeypatch, budget_schedule, first_lr):
    # 90 % of the budget spent from the start: as progress 0.9 of 2 epochs it is past the drop at epoch 1,
    # which the step count reaches only at step 7
    _clock(monkeypatch, [0.9])
    make_trainer(tmp_path, toy_settings(epochs=2, lr_drop_epochs=(1,), max_minutes=10.0,
                                        budget_schedule=budget_schedule, eval_every_epochs=0),
                 stream=io.StringIO()).fit()
    rows = read_train_table(tmp_path)
    assert [r["lr"] for r in rows] == pytest.approx([first_lr] * 6 + [1e-3] * 6)


# ------------------------------------------------------------------ resume


def _interrupted(run_dir, settings, stop_after=6):
    """A run interrupted in step 4 (2 micro-batches per step), after the checkpoint of step 2."""
    with pytest.raises(Interrupted):
        make_trainer(run_dir, settings, step_fn=ToyStep(stop_after=stop_after), stream=io.StringIO()).fit()
    return load_checkpoint(last_checkpoint(run_dir))


def test_a_checkpoint_records_the_samples_consumed_by_all_ranks(tmp_path):
    ck = _interrupted(tmp_path, toy_settings(epochs=1, checkpoint_every_steps=2))
    p = ck["progress"]
    assert (p["global_step"], p["step_in_epoch"]) == (2, 2)
    assert p["sampler_global_position"] == 2 * 4  # 2 steps x global batch 4 (2 per GPU x 2 accumulation)


def test_a_resume_continues_the_wall_and_cpu_clocks_of_the_checkpoint(tmp_path):
    s = toy_settings(epochs=1, checkpoint_every_steps=2, eval_every_epochs=0)
    ck = _interrupted(tmp_path, s)
    ck["progress"]["elapsed_seconds"] = 7200.0  # as if the first process had trained for 2 h (1 h of CPU)
    ck["progress"]["cpu_seconds"] = 3600.0
    resumed = make_trainer(tmp_path, s, stream=io.StringIO())
    resumed.load(last_checkpoint(tmp_path), checkpoint=ck)
    res = resumed.fit()
    assert res.minutes >= 120.0
    later = [r for r in read_train_table(tmp_path) if r["step"] > 2]
    assert [r["step"] for r in later] == [3, 4, 5, 6]
    assert all(r["minutes"] >= 120.0 and r["cpu_minutes"] >= 60.0 for r in later)
    assert load_checkpoint(last_checkpoint(tmp_path))["progress"]["cpu_seconds"] >= 3600.0


def test_a_checkpoint_without_drops_applied_still_loads_the_ema_at_the_coming_drop(tmp_path):
    # an older checkpoint at the end of epoch 1 (no "drops_applied"): its last step was at the high lr,
    # so the drop before step 7 is still to come and must load the EMA weights once
    s = toy_settings(epochs=2, lr_drop_epochs=(1,), ema_enabled=True, ema_decay=0.9, ema_load_at_drop=True,
                     eval_every_epochs=0)
    ck = _interrupted(tmp_path, s, stop_after=12)
    assert ck["progress"]["global_step"] == 6
    del ck["progress"]["drops_applied"]
    stream = io.StringIO()
    resumed = make_trainer(tmp_path, s, stream=stream)
    resumed.load(last_checkpoint(tmp_path), checkpoint=ck)
    resumed.fit()
    assert stream.getvalue().count("lr drop 1 before step 7: the trained weights are now the EMA's") == 1


def test_a_resume_with_another_seed_is_refused(tmp_path):
    make_trainer(tmp_path, toy_settings(epochs=1), stream=io.StringIO()).fit()
    other = make_trainer(tmp_path, toy_settings(epochs=1, seed=8), stream=io.StringIO())
    with pytest.raises(CheckpointError, match=r"train\.seed=7, now 8"):
        other.load(last_checkpoint(tmp_path))


def test_the_resume_line_names_the_epoch_and_the_step_in_it(tmp_path):
    s = toy_settings(epochs=2, checkpoint_every_steps=2)
    _interrupted(tmp_path, s, stop_after=18)  # in step 10 (epoch 2), after the checkpoint of step 8
    stream = io.StringIO()
    resumed = make_trainer(tmp_path, s, stream=stream)
    resumed.load(last_checkpoint(tmp_path))
    resumed.fit()
    assert "resuming at step 8 (epoch 2, step 2)" in stream.getvalue()


# ------------------------------------------------------------------ a finished run's files


def _finished(run_dir, **kw):
    make_trainer(run_dir, toy_settings(epochs=1, **kw), eval_fn=lambda m, s, e: {"iou25": 1.0},
                 stream=io.StringIO()).fit()


def test_resuming_a_finished_run_under_other_free_settings_rewrites_its_summary(tmp_path):
    _finished(tmp_path, log_every_steps=1)
    again = make_trainer(tmp_path, toy_settings(epochs=1, log_every_steps=3), eval_fn=lambda m, s, e: {"iou25": 1.0},
                         stream=io.StringIO())
    again.load(last_checkpoint(tmp_path))
    again.fit()
    assert json.loads((tmp_path / "train_summary.json").read_text())["settings"]["log_every_steps"] == 3


def test_resuming_a_finished_run_whose_model_pt_is_gone_writes_it_again(tmp_path):
    _finished(tmp_path)
    (tmp_path / "model.pt").unlink()
    again = make_trainer(tmp_path, toy_settings(epochs=1), eval_fn=lambda m, s, e: {"iou25": 1.0}, stream=io.StringIO())
    again.load(last_checkpoint(tmp_path))
    again.fit()
    assert safe_torch_load(tmp_path / "model.pt")["global_step"] == 6


def test_a_summary_with_another_last_evaluation_is_written_again(tmp_path):
    # model.pt and a train_summary.json at the same step, but the summary's evaluation is not the
    # checkpoint's (an older writer's): the resume writes both again
    _finished(tmp_path)
    path = tmp_path / "train_summary.json"
    summary = json.loads(path.read_text())
    assert summary["last_eval"]["step"] == 6
    summary["last_eval"] = {"step": 3, "iou25": 0.5}
    path.write_text(json.dumps(summary))
    again = make_trainer(tmp_path, toy_settings(epochs=1), eval_fn=lambda m, s, e: {"iou25": 1.0}, stream=io.StringIO())
    again.load(last_checkpoint(tmp_path))
    again.fit()
    assert json.loads(path.read_text())["last_eval"]["step"] == 6


# ------------------------------------------------------------------ guard rails


def test_too_few_images_for_one_global_batch_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"3 images, fewer than one global batch \(train.global_batch_size=4\)"):
        make_trainer(tmp_path, toy_settings(), n=3)


def test_a_non_finite_weighted_total_with_finite_terms_is_named(tmp_path):
    class InfTotal(ToyStep):
        def __call__(self, model, batch):
            total, terms = super().__call__(model, batch)
            return total + float("inf"), terms  # every term finite; the gradients stay finite too

    tr = make_trainer(tmp_path, toy_settings(), step_fn=InfTotal(), stream=io.StringIO())
    with pytest.raises(NonFiniteLossError, match=r"step 1 \(epoch 1\): loss \(weighted total\) = inf"):
        tr.fit()


@pytest.mark.parametrize("per_gpu, global_batch, half, grows_to", [(2, 4, 1, 4), (4, 8, 2, 4)])
def test_the_oom_message_suggests_a_batch_and_the_accumulation_it_gives(tmp_path, per_gpu, global_batch, half,
                                                                         grows_to):
    tr = make_trainer(tmp_path, toy_settings(batch_size_per_gpu=per_gpu, global_batch_size=global_batch),
                      step_fn=ToyStep(oom_at=1), stream=io.StringIO())
    with pytest.raises(TrainingOOMError) as err:
        tr.fit()
    msg = str(err.value)
    assert f"(e.g. to {half})" in msg and f"grows to {grows_to} steps" in msg
    assert f"{per_gpu} x 1 GPU(s) x {global_batch // per_gpu} accumulation step(s)" in msg


def test_the_oom_message_at_one_image_per_gpu_is_still_an_oom_error(tmp_path):
    # nothing to halve: the error is still the OOM error naming the batch and the other ways out
    tr = make_trainer(tmp_path, toy_settings(batch_size_per_gpu=1, global_batch_size=2),
                      step_fn=ToyStep(oom_at=1), stream=io.StringIO())
    with pytest.raises(TrainingOOMError) as err:
        tr.fit()
    msg = str(err.value)
    assert "train.batch_size_per_gpu=1" in msg and "train.input_size" in msg


def test_the_cpu_allocators_out_of_memory_is_recognised(tmp_path):
    class CpuOOM(ToyStep):
        def __call__(self, model, batch):
            raise RuntimeError("[enforce fail at alloc_cpu.cpp:114] data. DefaultCPUAllocator: "
                               "can't allocate memory: you tried to allocate 8589934592 bytes.")

    tr = make_trainer(tmp_path, toy_settings(), step_fn=CpuOOM(), stream=io.StringIO())
    with pytest.raises(TrainingOOMError, match="out of CPU memory at step 1"):
        tr.fit()


# ------------------------------------------------------------------ python -m yopo train


@pytest.fixture
def fake_training(monkeypatch):
    """``run_training`` replaced by a recorder returning ``result`` (set by the test)."""
    from yopo.train import stage

    calls = []
    box = {"result": None}

    def fake(*args, **kwargs):
        calls.append(kwargs)
        return box["result"]

    monkeypatch.setattr(stage, "run_training", fake)
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    return calls, box


ARGS = ["train", "--params", str(REPO / "params.yaml"), "--train-index", "idx", "--out", "run"]


@pytest.mark.parametrize("stopped", [True, False])
def test_the_train_command_says_whether_the_budget_stopped_the_run(fake_training, capsys, stopped):
    calls, box = fake_training
    box["result"] = TrainResult(Path("run"), 8, 1.3333, 2.4, stopped, {}, Path("run/model.pt"))
    assert cli.main(ARGS) == 0
    out = capsys.readouterr().out
    note = " (stopped by train.max_minutes)" if stopped else ""
    assert f"done: 8 steps, 1.33 epochs in 2.4 min{note}; weights run/model.pt" in out
    assert ("stopped by train.max_minutes" in out) is stopped


def test_the_train_command_picks_the_device_automatically_by_default(fake_training):
    calls, box = fake_training
    box["result"] = TrainResult(Path("run"), 1, 1.0, 0.1, False, {}, None)
    assert cli.main(ARGS) == 0
    assert calls[-1]["device"] == "auto" and calls[-1]["finetune"] is False and calls[-1]["resume"] is False
    assert cli.main(ARGS + ["--device", "cuda:1", "--finetune", "--resume"]) == 0
    assert calls[-1]["device"] == "cuda:1" and calls[-1]["finetune"] is True and calls[-1]["resume"] is True


def test_the_train_command_prints_the_torchrun_command_it_becomes(monkeypatch, capsys):
    from yopo.train.distributed import torchrun_command

    class Launched(Exception):
        pass

    execs = []

    def fake_execv(path, argv):
        execs.append(list(argv))
        raise Launched

    monkeypatch.setattr(os, "execv", fake_execv)
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    argv = ARGS + ["--nproc-per-node", "2"]
    with pytest.raises(Launched):
        cli.main(argv)
    assert execs == [torchrun_command(2, argv)]
    assert f"launching: {shlex.join(torchrun_command(2, argv))}" in capsys.readouterr().out
    assert sys.executable == torchrun_command(2, argv)[0]


# at one image per GPU there is no batch left to move into accumulation
def test_the_oom_message_at_one_image_per_gpu_does_not_advise_lowering_the_batch(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(batch_size_per_gpu=1, global_batch_size=2), step_fn=ToyStep(oom_at=1),
                      stream=io.StringIO())
    with pytest.raises(TrainingOOMError) as err:
        tr.fit()
    msg = str(err.value)
    assert "(e.g. to 1)" not in msg and "grows to" not in msg
    assert "already 1" in msg and "train.input_size" in msg
