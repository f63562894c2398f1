"""The training loop on a tiny stand-in model: the run folder, learning, accumulation, loader
workers, the time budget, the evaluation hook, the EMA weights in model.pt, the pose-weight factor,
the log lines, and the CLI end to end on tiny YOPO."""

from __future__ import annotations

import io
import time

import pytest
import torch

from yopo.io import safe_torch_load
from yopo.train.logging import read_eval_table, read_summary

from .toy import (ToyStep, collate, detection_step, flat_params, killed_writer_temp, make_detection_trainer,
                  make_trainer, toy_settings)


def test_trainer_scales_the_pose_weights_until_the_lr_drop(tmp_path):
    seen = []

    class Recorder(ToyStep):
        pose_weight = 1.0

        def __call__(self, model, batch):
            seen.append(self.pose_weight)
            return super().__call__(model, batch)

    st = toy_settings(epochs=2, lr_drop_epochs=(1,), pose_loss_scale_before_drop=0.25)
    tr = make_trainer(tmp_path, st, step_fn=Recorder())
    tr.fit()
    half = tr.steps_per_epoch * tr.accum  # calls per epoch (one per micro-batch)
    assert seen == [0.25] * half + [1.0] * half

def test_fit_writes_run_folder_and_learns(tmp_path):
    calls = []

    def eval_fn(model, step, epoch):
        assert not model.training
        calls.append((step, epoch))
        return {"iou25": 10.0 * (epoch + 1), "10cm": 5.0}

    stream = io.StringIO()
    tr = make_trainer(tmp_path, toy_settings(epochs=3, log_every_steps=2), eval_fn=eval_fn, stream=stream)
    before = flat_params(tr.raw_model).clone()
    res = tr.fit()
    assert res.global_step == 18 and not res.stopped_by_budget and tr.steps_per_epoch == 6
    assert calls == [(6, 0), (12, 1), (18, 2)]
    assert not torch.equal(before, flat_params(tr.raw_model))
    # files DVC and people read
    tsv = (tmp_path / "metrics" / "train.tsv").read_text().splitlines()
    header = tsv[0].split("\t")
    assert header[:6] == ["step", "epoch", "minutes", "lr", "lr_backbone", "loss"]
    assert {"loss_reg", "loss_aux", "grad_norm", "images_per_s", "cpu_minutes"} <= set(header)
    assert [int(r.split("\t")[0]) for r in tsv[1:]] == list(range(2, 19, 2))
    lr_col = [float(r.split("\t")[3]) for r in tsv[1:]]
    assert lr_col[0] == pytest.approx(1e-2) and lr_col[-1] == pytest.approx(1e-3)  # drop after epoch 2 (0-based)
    ev = read_eval_table(tmp_path)
    assert [r["step"] for r in ev] == [6, 12, 18] and ev[-1]["iou25"] == 30.0
    summary = read_summary(tmp_path)
    assert summary["step"] == 18 and summary["eval"]["iou25"] == 30.0 and "loss" in summary["train"]
    final = safe_torch_load(tmp_path / "model.pt")  # weights_only loading works
    assert final["format"] == "yopo-model" and final["global_step"] == 18
    assert torch.equal(torch.cat([v.reshape(-1) for k, v in final["model"].items()]),
                       torch.cat([v.reshape(-1) for v in tr.raw_model.state_dict().values()]))
    text = stream.getvalue()
    assert "img/s" in text and "eta" in text and "step 18/18" in text and "[eval]" in text

def test_loss_decreases_on_a_learnable_problem(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(epochs=12, lr=3e-2, lr_backbone=3e-2, clip_max_norm=0.0,
                                            lr_drop_epochs=(), log_every_steps=6), noise=0.0)
    tr.fit()
    lines = (tmp_path / "metrics" / "train.tsv").read_text().splitlines()
    col = lines[0].split("\t").index("loss_reg")
    reg = [float(r.split("\t")[col]) for r in lines[1:]]
    assert sum(reg[-3:]) < 0.8 * sum(reg[:3])

def test_accumulation_equals_the_big_batch(tmp_path):
    a = make_trainer(tmp_path / "a", toy_settings(batch_size_per_gpu=2, global_batch_size=4), noise=0.0)
    b = make_trainer(tmp_path / "b", toy_settings(batch_size_per_gpu=4, global_batch_size=4), noise=0.0)
    assert a.accum == 2 and b.accum == 1
    a.fit(), b.fit()
    assert torch.allclose(flat_params(a.raw_model), flat_params(b.raw_model), atol=1e-6)

def test_accumulation_equals_the_big_batch_with_box_normalised_losses(tmp_path):
    # the criterion divides by the batch's box count, and the micro-batches hold 2-8 boxes: only
    # re-weighing them by their counts (YopoStep.accumulation_weights) gives the big batch's steps
    def train(name, per_gpu, step_fn=None):
        tr = make_detection_trainer(tmp_path / name, toy_settings(batch_size_per_gpu=per_gpu, global_batch_size=4,
                                                                  eval_every_epochs=0),
                                    step_fn=step_fn, stream=io.StringIO())
        tr.fit()
        return tr.accum, flat_params(tr.raw_model)

    class MeanOfMicroBatches(type(detection_step())):
        accumulation_weights = None

    (accum_big, big), (accum, weighed) = train("big", 4), train("weighed", 2)
    _, mean = train("mean", 2, MeanOfMicroBatches(detection_step().criterion, "cpu"))
    assert (accum_big, accum) == (1, 2)
    assert torch.allclose(weighed, big, rtol=0, atol=1e-6), (weighed - big).abs().max()
    assert not torch.allclose(mean, big, rtol=0, atol=1e-4)


def test_images_per_second_and_eta_leave_out_the_evaluation(tmp_path, monkeypatch):
    # the training's clock jumps 1,000 s in each evaluation (after every second step), with no real
    # sleeping: counted, the evaluations would put the next log lines near 0.01 images/s, while the
    # toy steps take milliseconds (the bound holds on a loaded machine too)
    from types import SimpleNamespace

    from yopo.train import engine, logging as train_logging

    offset = [0.0]
    shifted = SimpleNamespace(perf_counter=lambda: time.perf_counter() + offset[0], process_time=time.process_time)
    monkeypatch.setattr(engine, "time", shifted)
    monkeypatch.setattr(train_logging, "time", shifted)

    def evaluate(model, step, epoch):
        offset[0] += 1000.0
        return {"iou25": 1.0}

    tr = make_trainer(tmp_path, toy_settings(epochs=1, eval_every_steps=2, eval_every_epochs=0), eval_fn=evaluate,
                      stream=io.StringIO())
    tr.fit()
    lines = (tmp_path / "metrics" / "train.tsv").read_text().splitlines()
    col = lines[0].split("\t").index("images_per_s")
    speeds = [float(r.split("\t")[col]) for r in lines[1:]]
    assert offset[0] >= 2000.0 and len(speeds) == 6 and min(speeds) > 1.0, speeds


def test_an_undefined_metric_is_null_in_the_summary_and_training_goes_on(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(epochs=2), eval_fn=lambda m, s, e: {"iou25": float("nan"), "10cm": 5.0},
                      stream=io.StringIO())
    assert tr.fit().global_step == 12
    summary = read_summary(tmp_path)
    assert summary["eval"]["iou25"] is None and summary["eval"]["10cm"] == 5.0


def test_loader_workers_change_nothing_but_speed(tmp_path):
    # tiny loads in the training process (num_workers 0) and the paper's configs in workers: both
    # must train on the same batches (per-sample seeded augmentation), so the parameters are equal
    runs = []
    for workers in (0, 2):  # each trainer seeds the global RNGs when built: build, then fit, one at a time
        tr = make_trainer(tmp_path / f"w{workers}", toy_settings(num_workers=workers), stream=io.StringIO())
        tr.fit()
        runs.append(flat_params(tr.raw_model))
    assert torch.equal(*runs)

def test_time_budget_stops_with_evaluation(tmp_path):
    class Slow(ToyStep):
        def __call__(self, model, batch):
            time.sleep(0.03)
            return super().__call__(model, batch)

    evals = []
    tr = make_trainer(tmp_path, toy_settings(epochs=50, max_minutes=0.25 / 60, eval_every_epochs=0),
                      step_fn=Slow(), eval_fn=lambda m, s, e: evals.append(s) or {"iou25": 1.0})
    res = tr.fit()
    assert res.stopped_by_budget and 0 < res.global_step < 50 * 6
    assert evals == [res.global_step]  # the final evaluation happens even when stopped early
    summary = safe_torch_load(tmp_path / "model.pt")
    assert summary["global_step"] == res.global_step

def test_ema_weights_go_to_model_pt(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(ema_enabled=True, ema_decay=0.9))
    tr.fit()
    final = safe_torch_load(tmp_path / "model.pt")
    assert final["ema"] is True
    ema_w = final["model"]["head.weight"]
    assert torch.equal(ema_w, tr.ema.module.head.weight) and not torch.equal(ema_w, tr.raw_model.head.weight)

def test_ema_load_at_drop_starts_the_low_lr_phase_from_the_average(tmp_path):
    # lr_gamma 1e-30: after the drop the steps no longer move any weight (the update rounds away), so the
    # final trained weights are the weights the low-lr phase started from
    ema = dict(ema_enabled=True, ema_decay=0.9, lr_drop_epochs=(1,))
    first = make_trainer(tmp_path / "first", toy_settings(epochs=1, **ema))
    first.fit()  # the first epoch alone: the average at the drop
    at_drop_avg, at_drop_raw = flat_params(first.ema.module), flat_params(first.raw_model)
    assert not torch.equal(at_drop_avg, at_drop_raw)
    runs = {}
    for load in (True, False):
        stream = io.StringIO()
        tr = make_trainer(tmp_path / f"load{load}", toy_settings(epochs=2, lr_gamma=1e-30, ema_load_at_drop=load,
                                                                 **ema), stream=stream)
        tr.fit()
        runs[load] = flat_params(tr.raw_model)
        assert ("the trained weights are now the EMA's" in stream.getvalue()) is load
    assert torch.equal(runs[True], at_drop_avg)
    assert torch.equal(runs[False], at_drop_raw)
    # a run interrupted right after the drop's epoch-end checkpoint and resumed from it loads the average
    # once, as the uninterrupted run does
    class Interrupted(Exception):
        pass

    class StopAtSecondEpoch(ToyStep):
        def __call__(self, model, batch):
            if self.calls == 2 * 6:  # 6 steps x 2 micro-batches: the first call of epoch 2
                raise Interrupted
            return super().__call__(model, batch)

    s = toy_settings(epochs=2, ema_load_at_drop=True, **ema)
    ref = make_trainer(tmp_path / "ref", s)
    ref.fit()
    with pytest.raises(Interrupted):
        make_trainer(tmp_path / "part", s, step_fn=StopAtSecondEpoch()).fit()
    ck = safe_torch_load(tmp_path / "part" / "checkpoints" / "last.pt")
    assert ck["progress"]["global_step"] == 6 and ck["progress"]["drops_applied"] == 0
    resumed = make_trainer(tmp_path / "part", s)
    resumed.load(tmp_path / "part" / "checkpoints" / "last.pt")
    resumed.fit()
    assert torch.equal(flat_params(resumed.raw_model), flat_params(ref.raw_model))
    assert torch.equal(flat_params(resumed.ema.module), flat_params(ref.ema.module))
    assert safe_torch_load(tmp_path / "part" / "checkpoints" / "last.pt")["progress"]["drops_applied"] == 1
    # the paired ablation of docs/tiny_model.md: a run without it keeps its checkpoint at the drop, and a
    # run branched from there with it ends as the uninterrupted run with it
    control = make_trainer(tmp_path / "control", toy_settings(epochs=2, keep_checkpoint_steps=(3, 6), **ema))
    control.fit()
    kept = safe_torch_load(tmp_path / "control" / "checkpoints" / "step_6.pt")
    assert kept["progress"]["global_step"] == 6 and kept["progress"]["drops_applied"] == 0
    assert safe_torch_load(tmp_path / "control" / "checkpoints" / "step_3.pt")["progress"]["global_step"] == 3
    # a leftover in the source run's folder: this run's load must not clean another run's folder
    leftover = killed_writer_temp(tmp_path / "control" / "checkpoints", "last.pt")
    branched = make_trainer(tmp_path / "branched", s)
    branched.load(tmp_path / "control" / "checkpoints" / "step_6.pt", branch=True)
    assert leftover.exists()  # a branch leaves the source run's files alone
    branched.fit()
    assert torch.equal(flat_params(branched.raw_model), flat_params(ref.raw_model))

def test_plain_lines_and_tqdm(tmp_path):
    from yopo.train.logging import TrainLogger

    buf = io.StringIO()
    lg = TrainLogger(tmp_path, total_steps=4, log_every=2, stream=buf, use_tqdm=False)
    for k in range(1, 5):
        lg.step(k, 0, 1, {"loss": 1.0 / k, "loss_ce": 0.5}, 1e-4, 1e-5, images=4)
    lg.close()
    lines = buf.getvalue().splitlines()
    assert len(lines) == 2 and "step 4/4" in lines[-1] and "loss_ce=0.5" in lines[-1] and "img/s" in lines[-1]
    buf2 = io.StringIO()
    lg2 = TrainLogger(tmp_path / "b", total_steps=2, log_every=1, stream=buf2, use_tqdm=True)
    lg2.step(1, 0, 1, {"loss": 1.0}, 1e-4, None, images=4)
    lg2.close()
    assert "step/s" in buf2.getvalue() or "it/s" in buf2.getvalue() or "1/2" in buf2.getvalue()

@pytest.fixture(scope="module")
def tiny_index(tmp_path_factory):
    """A 4-image REAL-like synthetic training index and a 2-image held-out index (160x120)."""
    from yopo.data.nocs import prepare_nocs
    from yopo.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    out = {}
    for split, n in (("train", 4), ("test", 2)):
        generate_dataset(root, "real", split, n, seed=3, width=160, height=120, frames_per_scene=2)
        prepare_nocs("synthetic_real", split, root, root / f"index_{split}", progress=False)
        out[split] = root / f"index_{split}"
    return out


def test_cli_trains_tiny_yopo_end_to_end(tmp_path, tiny_index, capsys):
    from yopo.cli import main

    run = tmp_path / "run"
    args = ["train", "--variant", "tiny", "--train-index", str(tiny_index["train"]), "--val-index",
            str(tiny_index["test"]), "--out", str(run), "--set", "train.epochs=1", "--set", "train.input_size=[160, 120]",
            "--set", "train.batch_size_per_gpu=2", "--set", "train.global_batch_size=2", "--set", "train.log_every_steps=1",
            "--set", "data.loader.num_workers=0", "--set", "train.warmup_steps=0",
            "--set", "train.pose_loss_scale_before_drop=1.0"]  # one epoch: tiny's lr drop is never reached
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "2 steps" in out and "[eval]" in out
    header = (run / "metrics" / "train.tsv").read_text().splitlines()[0].split("\t")
    assert {"loss_ce", "loss_bbox", "loss_giou", "loss_center2d", "loss_depth", "loss_rot", "loss_scale"} <= set(header)
    ev = read_eval_table(run)
    assert len(ev) == 1 and {"iou25", "iou50", "10cm", "10deg10cm"} <= set(ev[0])
    final = safe_torch_load(run / "model.pt")
    assert any("pose_head" in k for k in final["model"])
    # an existing run is not overwritten without --resume; with it, a finished run is a no-op
    assert main(args) == 2
    assert "--resume" in capsys.readouterr().err
    assert main(args + ["--resume"]) == 0
    # a resume with params that change the computation is refused, naming the key ...
    changed = args + ["--resume", "--set", "loss.depth=5.0"]
    assert main(changed) == 2
    assert "loss.depth: 50.0 -> 5.0" in capsys.readouterr().err
    # ... or, with --restart-if-changed (the Snakemake rules), the old run is set aside and a new one trained
    assert main(changed + ["--restart-if-changed"]) == 0
    assert "training from the start" in capsys.readouterr().out
    old = list((run / "superseded").iterdir())
    assert len(old) == 1 and (old[0] / "model.pt").is_file() and (old[0] / "checkpoints" / "last.pt").is_file()
    assert (run / "model.pt").is_file() and len((run / "metrics" / "train.tsv").read_text().splitlines()) == 3
    # a kept step checkpoint branches a paired run with other params (a resume would refuse them);
    # the folder holds the loss.depth=5.0 run, so this retrains the first configuration, keeping step 1
    kept = args + ["--resume", "--set", "train.keep_checkpoint_steps=[1]"]
    assert main(kept + ["--restart-if-changed"]) == 0 and (run / "checkpoints" / "step_1.pt").is_file()
    capsys.readouterr()
    branch = tmp_path / "branch"
    b_args = [a if a != str(run) else str(branch) for a in args] + ["--set", "loss.depth=5.0"]
    assert main(b_args + ["--branch-from", str(run / "checkpoints" / "step_1.pt")]) == 0
    out = capsys.readouterr().out
    assert "at step 1; params changed: loss.depth: 50.0 -> 5.0" in out and "continuing the branch at step 1" in out
    rows = (branch / "metrics" / "train.tsv").read_text().splitlines()
    first = (run / "metrics" / "train.tsv").read_text().splitlines()
    assert rows[:2] == first[:2] and [int(r.split("\t")[0]) for r in rows[1:]] == [1, 2]
    ck = safe_torch_load(branch / "checkpoints" / "last.pt")
    assert ck["progress"]["global_step"] == 2 and '"depth": 5.0' in ck["extra"]["params_json"]
    # RFT from the joint model.pt with the finetune schedule
    ft = ["train", "--variant", "tiny", "--finetune", "--init", str(run / "model.pt"), "--train-index",
          str(tiny_index["train"]), "--out", str(tmp_path / "rft"), "--set", "finetune.epochs=1",
          "--set", "train.input_size=[160, 120]", "--set", "train.batch_size_per_gpu=2",
          "--set", "train.global_batch_size=2", "--set", "data.loader.num_workers=0", "--set", "finetune.lr=1e-5"]
    assert main(ft) == 0
    lr = [float(r.split("\t")[3]) for r in (tmp_path / "rft" / "metrics" / "train.tsv").read_text().splitlines()[1:]]
    assert lr and all(v == pytest.approx(1e-5) for v in lr)

def test_a_step_the_grad_scaler_skips_leaves_the_ema_alone(tmp_path):
    # fp16's scaler skips the update of a step whose gradients overflowed; the average must skip it
    # too (it would otherwise count the step and decay towards the unchanged weights)
    tr = make_trainer(tmp_path, toy_settings(ema_enabled=True, ema_decay=0.9))
    tr.scaler = torch.amp.GradScaler("cpu", init_scale=2.0 ** 10)  # the trainer's own is CUDA's (fp16 only)
    items = [tr.dataset.dataset[i] for i in range(8)]
    batches = iter([collate(items[i:i + 2]) for i in range(0, 8, 2)])  # two steps of 2 x 2 micro-batches
    tr._train_step(batches, epoch=0, lr_dropped=False)  # a finite step: the average now lags the weights
    raw1, avg1 = flat_params(tr.raw_model).clone(), flat_params(tr.ema.module).clone()
    assert tr.ema.updates == 1 and not torch.equal(raw1, avg1)
    hook = tr.raw_model.head.weight.register_hook(lambda g: torch.full_like(g, float("inf")))
    tr._train_step(batches, epoch=0, lr_dropped=False)
    hook.remove()
    assert tr.scaler.get_scale() == 2.0 ** 9  # the scaler saw the overflow and skipped the update
    assert torch.equal(flat_params(tr.raw_model), raw1)
    assert torch.equal(flat_params(tr.ema.module), avg1) and tr.ema.updates == 1
