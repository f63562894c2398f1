"""The training loop on a tiny stand-in model: optimiser groups, schedule, accumulation, EMA,
logging files, time budget, evaluation hook, and the params -> settings mapping."""

from __future__ import annotations

import io
import time

import pytest
import torch

from yopo.config import load_params
from yopo.io import ConfigError, safe_torch_load
from yopo.train.optim import ModelEMA, build_adamw, build_param_groups
from yopo.train.schedule import LRSchedule
from yopo.train.settings import derive_accumulation, settings_from_params
from yopo.train.logging import read_eval_table, read_summary

from .toy import ToyModel, ToyStep, flat_params, make_trainer, toy_settings


def test_derive_accumulation():
    assert derive_accumulation(16, 4, 4) == 1   # the paper: 4 GPUs x 4
    assert derive_accumulation(16, 2, 4) == 2
    assert derive_accumulation(16, 4, 1) == 4
    with pytest.raises(ConfigError, match=r"global_batch_size=16 .*batch_size_per_gpu=3 x 2"):
        derive_accumulation(16, 3, 2)
    with pytest.raises(ConfigError):
        derive_accumulation(4, 4, 2)  # fewer images than one step of all processes


def test_param_groups_backbone_rule():
    m = ToyModel()
    groups = build_param_groups(m, 1e-4, 1e-5, 1e-4)
    by_name = {g["name"]: g for g in groups}
    assert by_name["backbone"]["lr"] == 1e-5 and by_name["default"]["lr"] == 1e-4
    assert all(g["weight_decay"] == 1e-4 for g in groups)
    bb = {id(p) for p in m.backbone.parameters()}
    assert {id(p) for p in by_name["backbone"]["params"]} == bb
    every = [id(p) for g in groups for p in g["params"]]
    assert sorted(every) == sorted(id(p) for p in m.parameters())  # each parameter exactly once
    m.head.weight.requires_grad_(False)
    assert sum(len(g["params"]) for g in build_param_groups(m, 1, 1, 0)) == len(list(m.parameters())) - 1


def test_adamw_kernels_give_the_same_update():
    """fused, foreach and for_loop AdamW (train.optimizer_impl) agree to float rounding, over the two
    lr groups and several steps; auto picks the fused kernel on CPU; an unknown value names the key."""
    results = {}
    for impl in ("auto", "fused", "foreach", "for_loop"):
        torch.manual_seed(0)
        m = ToyModel()
        opt = build_adamw(build_param_groups(m, 1e-2, 1e-3, 1e-4), 1e-2, 1e-4, impl)
        assert bool(opt.defaults["fused"]) is (impl in ("auto", "fused"))
        for step in range(5):
            g = torch.Generator().manual_seed(step)
            for p in m.parameters():
                p.grad = torch.randn(p.shape, generator=g)
            opt.step()
        results[impl] = flat_params(m)
    start = flat_params((torch.manual_seed(0), ToyModel())[1])
    assert (results["for_loop"] - start).abs().max() > 1e-3  # the steps moved the weights
    for impl in ("auto", "fused", "foreach"):
        torch.testing.assert_close(results[impl], results["for_loop"], rtol=0, atol=1e-6)
    with pytest.raises(ConfigError, match="train.optimizer_impl: 'adam'"):
        build_adamw(build_param_groups(ToyModel(), 1, 1, 0), 1, 0, "adam")


def test_step_schedule_drops_at_epoch_11_of_12():
    s = LRSchedule("step", steps_per_epoch=10, total_steps=120, drop_epochs=[11], gamma=0.1)
    assert s.factor(0) == 1.0 and s.factor(109) == 1.0
    assert s.factor(110) == pytest.approx(0.1) and s.factor(119) == pytest.approx(0.1)
    two = LRSchedule("step", 10, 120, drop_epochs=[4, 8], gamma=0.5)
    assert [two.factor(k) for k in (39, 40, 79, 80)] == [1.0, 0.5, 0.5, 0.25]


def test_budget_progress_moves_the_schedule_forward_never_back():
    s = LRSchedule("step", steps_per_epoch=10, total_steps=60, drop_epochs=[5], gamma=0.1)
    # the drop sits at 5/6 of the run: step 50 by count, or 5/6 of the time budget, whichever comes first
    assert s.factor(10, budget_progress=0.8) == 1.0
    assert s.factor(10, budget_progress=5 / 6) == pytest.approx(0.1)
    assert s.factor(50, budget_progress=0.1) == pytest.approx(0.1)
    assert s.factor(49, budget_progress=None) == 1.0
    c = LRSchedule("cosine", 10, 100)
    assert c.factor(10, budget_progress=0.5) == pytest.approx(0.5)
    assert c.factor(90, budget_progress=0.5) == pytest.approx(c.factor(90))
    assert c.factor(0, budget_progress=2.0) == pytest.approx(0.0)


def test_pose_loss_warmup_scales_only_the_pose_terms():
    from yopo.train.step import YopoStep

    class Criterion(torch.nn.Module):
        weight_dict = {"loss_ce": 1.0, "loss_bbox_0": 5.0, "loss_rot": 5.0, "loss_depth_dn_1": 50.0}

        def forward(self, outputs, targets):
            return {k: torch.tensor(1.0) for k in self.weight_dict}

    step = YopoStep(Criterion(), "cpu")
    target = {"K": torch.eye(3), "size_hw": torch.tensor([8, 8])}
    batch = (torch.zeros(1, 3, 8, 8), torch.zeros(1, 8, 8, dtype=torch.bool), [target])
    model = lambda *args: {}  # noqa: E731
    assert float(step(model, batch)[0]) == pytest.approx(61.0)
    step.pose_weight = 0.5
    total, terms = step(model, batch)
    assert float(total) == pytest.approx(6.0 + 0.5 * 55.0) and set(terms) == set(Criterion.weight_dict)
    params = load_params()
    params["train"]["pose_loss_warmup_steps"] = 40
    assert settings_from_params(params).pose_loss_warmup_steps == 40
    assert settings_from_params(params, finetune=True).pose_loss_warmup_steps == 0
    step.pose_weight = 0.0  # a delayed ramp: the pose terms are still computed and logged
    total, terms = step(model, batch)
    assert float(total) == pytest.approx(6.0) and set(terms) == set(Criterion.weight_dict)


def test_pose_loss_factor_delays_then_ramps():
    from yopo.train.schedule import pose_loss_factor

    assert [pose_loss_factor(k, 4) for k in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    assert [pose_loss_factor(k, 4, warmup_start=3) for k in range(9)] == [0, 0, 0, 0.25, 0.5, 0.75, 1.0, 1.0, 1.0]
    assert [pose_loss_factor(k, 0, warmup_start=2) for k in range(4)] == [0, 0, 1.0, 1.0]
    assert pose_loss_factor(0, 0) == 1.0
    params = load_params()
    params["train"]["pose_loss_warmup_start"] = 30
    assert settings_from_params(params).pose_loss_warmup_start == 30
    assert settings_from_params(params, finetune=True).pose_loss_warmup_start == 0


def test_pose_loss_scale_before_the_first_lr_drop():
    from yopo.train.schedule import pose_loss_factor

    # the scale multiplies the ramp until the first drop, then the weights are the paper's
    assert [pose_loss_factor(k, 2, 1, 0.5, lr_dropped=False) for k in range(4)] == [0, 0.25, 0.5, 0.5]
    assert [pose_loss_factor(k, 2, 1, 0.5, lr_dropped=True) for k in range(4)] == [0, 0.5, 1.0, 1.0]
    assert pose_loss_factor(5, 0, 0, 0.5) == 1.0  # lr_dropped defaults to True: no scaling unless asked
    s = LRSchedule("step", steps_per_epoch=10, total_steps=60, drop_epochs=[4, 5], gamma=0.1)
    assert [s.drops_passed(k) for k in (0, 39, 40, 49, 50, 59)] == [0, 0, 1, 1, 2, 2]
    assert s.drops_passed(0, budget_progress=0.7) == 1  # the budget schedule's drop counts too
    assert LRSchedule("cosine", 10, 60).drops_passed(59) == 0
    params = load_params()
    params["train"]["pose_loss_scale_before_drop"] = 0.5
    assert settings_from_params(params).pose_loss_scale_before_drop == 0.5
    assert settings_from_params(params, finetune=True).pose_loss_scale_before_drop == 1.0
    params["train"]["lr_schedule"] = "cosine"
    with pytest.raises(ConfigError, match=r"train.pose_loss_scale_before_drop=0.5.*'cosine'"):
        settings_from_params(params)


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


def test_warmup_and_cosine():
    w = LRSchedule("step", 10, 100, drop_epochs=[], warmup_steps=4)
    assert [w.factor(k) for k in range(5)] == [0.25, 0.5, 0.75, 1.0, 1.0]
    c = LRSchedule("cosine", 10, 100, min_lr_ratio=0.1)
    assert c.factor(0) == pytest.approx(1.0)
    assert c.factor(50) == pytest.approx(0.55)
    assert c.factor(100) == pytest.approx(0.1)
    assert all(c.factor(k) >= c.factor(k + 1) for k in range(100))
    with pytest.raises(ConfigError, match="lr_schedule"):
        LRSchedule("poly", 1, 1)


def test_ema_update_rule():
    m = torch.nn.Linear(2, 1, bias=False)
    with torch.no_grad():
        m.weight.fill_(0.0)
    ema = ModelEMA(m, decay=0.9)
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema.update(m)  # d = min(0.9, 2/11)
    d = 2 / 11
    assert torch.allclose(ema.module.weight, torch.full((1, 2), 1 - d))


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


def test_settings_from_params_and_tiny_variant():
    p = load_params()
    s = settings_from_params(p)
    assert (s.lr, s.lr_backbone, s.weight_decay, s.clip_max_norm, s.epochs, list(s.lr_drop_epochs),
            s.global_batch_size) == (1e-4, 1e-5, 1e-4, 0.1, 12, [11], 16)
    ft = settings_from_params(load_params(overrides=["finetune.lr=5e-5", "finetune.epochs=3"]), finetune=True)
    assert ft.lr == 5e-5 and ft.epochs == 3
    hc = settings_from_params(load_params(variant="housecat6d"))
    assert hc.lr == 2e-4  # paper: twice the NOCS learning rate
    tiny = load_params(variant="tiny")
    st = settings_from_params(tiny)
    assert tiny["train"]["input_size"] == [320, 240] and st.max_minutes is not None and st.max_minutes <= 20
    assert st.num_workers == 0 and s.num_workers == 2  # 2 CPU cores: no loader workers beside the compute threads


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
            "--set", "data.loader.num_workers=0", "--set", "train.warmup_steps=0"]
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
    # RFT from the joint model.pt with the finetune schedule
    ft = ["train", "--variant", "tiny", "--finetune", "--init", str(run / "model.pt"), "--train-index",
          str(tiny_index["train"]), "--out", str(tmp_path / "rft"), "--set", "finetune.epochs=1",
          "--set", "train.input_size=[160, 120]", "--set", "train.batch_size_per_gpu=2",
          "--set", "train.global_batch_size=2", "--set", "data.loader.num_workers=0", "--set", "finetune.lr=1e-5"]
    assert main(ft) == 0
    lr = [float(r.split("\t")[3]) for r in (tmp_path / "rft" / "metrics" / "train.tsv").read_text().splitlines()[1:]]
    assert lr and all(v == pytest.approx(1e-5) for v in lr)


def test_held_out_evaluator_post_processes_with_the_evaluation_options():
    from yopo.postprocess import PostprocessOptions
    from yopo.train.held_out import HeldOutEvaluator

    class SameBox(torch.nn.Module):  # 4 queries x 3 classes, all on one box: 12 pairs, 1 object
        def forward(self, images, masks, intrinsics, sizes):
            b = images.shape[0]
            logits = torch.linspace(-2.0, 2.0, 12).view(1, 4, 3).repeat(b, 1, 1)
            return {"pred_logits": logits, "pred_boxes": torch.tensor([0.5, 0.5, 0.2, 0.4]).repeat(b, 4, 1),
                    "pred_rot": torch.eye(3).repeat(b, 4, 3, 1, 1), "pred_size": torch.full((b, 4, 3, 3), 0.1),
                    "pred_trans": torch.tensor([0.0, 0.0, 1.0]).repeat(b, 4, 1)}

    target = {"image_id": "img0", "labels": torch.tensor([2]), "R": torch.eye(3)[None], "t": torch.tensor([[0.0, 0.0, 1.0]]),
              "size": torch.full((1, 3), 0.1), "K": torch.eye(3), "size_hw": torch.tensor([48, 64])}

    def collate(items):
        return torch.zeros(len(items), 3, 48, 64), torch.zeros(len(items), 48, 64, dtype=torch.bool), list(items)

    default = HeldOutEvaluator([target], collate, "cpu").predict_records(SameBox())
    assert len(default[0]["pred_scores"]) == 12  # top_n 100 capped at the 12 pairs, no NMS
    opts = PostprocessOptions.from_params({"top_n": 100, "nms_iou": 0.5})
    kept = HeldOutEvaluator([target], collate, "cpu", options=opts).predict_records(SameBox())
    assert len(kept[0]["pred_scores"]) == 1 and kept[0]["pred_class_ids"].tolist() == [3]  # the best pair
    per_class = HeldOutEvaluator([target], collate, "cpu", options=PostprocessOptions(nms_iou=0.5, nms_class_wise=True))
    assert sorted(per_class.predict_records(SameBox())[0]["pred_class_ids"].tolist()) == [1, 2, 3]
