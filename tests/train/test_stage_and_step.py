"""Round 4 of mutation testing for the stage around the loop: YopoStep (float32 losses outside
autocast, the logged and weighted terms, accumulation weights), the held-out evaluator (image
cap, batching, file names, metric keys, the params wiring), the stage (device per local rank,
init-file fit, the guards before any data is read, the branched run's metrics) and the
settings read from params."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from yopo.config import load_params
from yopo.io import ConfigError
from yopo.postprocess import PostprocessOptions
from yopo.train.checkpoint import CheckpointError
from yopo.train.distributed import DistInfo
from yopo.train.held_out import HeldOutEvaluator, held_out_evaluator
from yopo.train.settings import settings_from_params
from yopo.train.stage import _copy_metrics, load_init_weights, pick_device, run_training
from yopo.train.step import YopoStep


def _batch(*label_counts: int):
    targets = [{"K": torch.eye(3), "size_hw": torch.tensor([8, 8]), "labels": torch.zeros(n, dtype=torch.long)}
               for n in label_counts]
    n = len(targets)
    return torch.zeros(n, 3, 8, 8), torch.zeros(n, 8, 8, dtype=torch.bool), targets


# --------------------------------------------------------------------------- YopoStep


def test_the_criterion_gets_float32_outputs_outside_autocast():
    """Under bf16 autocast the model's 16-bit (and 64-bit) float outputs reach the criterion as float32,
    inside lists and tuples too (the aux stages), integer tensors unchanged, with autocast off."""
    seen = {}

    class Criterion(nn.Module):
        weight_dict = {"loss_ce": 1.0}

        def forward(self, outputs, targets):
            seen["dtypes"] = (outputs["pred_logits"].dtype, outputs["aux_outputs"][0]["pred_boxes"].dtype,
                              outputs["pair"][0].dtype, outputs["idx"].dtype)
            seen["containers"] = (type(outputs["aux_outputs"]), type(outputs["pair"]))
            x = outputs["pred_logits"]
            seen["autocast"] = torch.is_autocast_enabled("cpu")
            seen["matmul"] = (x @ x.T).dtype  # a bf16 matmul under autocast
            return {"loss_ce": x.sum()}

    def model(images, masks, K, sizes, targets):
        return {"pred_logits": torch.ones(2, 2, dtype=torch.bfloat16),
                "aux_outputs": [{"pred_boxes": torch.ones(2, 4, dtype=torch.float16)}],
                "pair": (torch.ones(1, dtype=torch.float64), 3), "idx": torch.arange(3)}

    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, terms = YopoStep(Criterion(), "cpu")(model, _batch(1, 1))
    assert seen["dtypes"] == (torch.float32, torch.float32, torch.float32, torch.int64)
    assert seen["containers"] == (list, tuple)
    assert seen["autocast"] is False and seen["matmul"] == torch.float32
    assert float(total) == 4.0 and total.dtype == torch.float32


def test_terms_are_the_weighted_ones_and_the_logs_keep_the_final_layer():
    """A term with weight 0 (a switched-off loss) or without a weight is neither in the total nor in
    the returned terms; log_filter keeps the final layer's detection and pose terms only."""

    class Criterion(nn.Module):
        weight_dict = {"loss_ce": 2.0, "loss_rot": 0.0, "loss_bbox_0": 1.0}

        def forward(self, outputs, targets):
            return {"loss_ce": torch.tensor(1.0), "loss_rot": torch.tensor(5.0), "loss_bbox_0": torch.tensor(3.0),
                    "loss_unweighted": torch.tensor(7.0)}

    total, terms = YopoStep(Criterion(), "cpu")(lambda *a: {}, _batch(1))
    assert float(total) == 5.0 and set(terms) == {"loss_ce", "loss_bbox_0"}
    f = YopoStep.log_filter
    assert all(f(k) for k in ("loss_ce", "loss_bbox", "loss_giou", "loss_center2d", "loss_depth", "loss_rot", "loss_scale"))
    assert not any(f(k) for k in ("loss_rot_0", "loss_ce_dn", "loss_depth_interm", "loss_bbox_dn_1", "lr"))


def test_accumulation_weights_follow_the_box_counts_of_the_micro_batches():
    step = YopoStep(nn.Module(), "cpu")
    assert step.accumulation_weights([_batch(1), _batch(3, 0)]) == pytest.approx([0.25, 0.75])
    assert step.accumulation_weights([_batch(0), _batch(0)]) == [1.0, 1.0]  # num_boxes is at least 1


# --------------------------------------------------------------------------- held-out evaluation


class OneBox(nn.Module):
    """One confident box of class 3 (label 2) per image at the GT of :func:`_target`; records its batch sizes."""

    def __init__(self) -> None:
        super().__init__()
        self.batches: list[int] = []

    def forward(self, images, masks, intrinsics, sizes):
        b = images.shape[0]
        self.batches.append(b)
        logits = torch.tensor([-9.0, -9.0, 9.0]).view(1, 1, 3).repeat(b, 1, 1)
        return {"pred_logits": logits, "pred_boxes": torch.tensor([0.5, 0.5, 0.2, 0.4]).repeat(b, 1, 1),
                "pred_rot": torch.eye(3).repeat(b, 1, 3, 1, 1), "pred_size": torch.full((b, 1, 3, 3), 0.1),
                "pred_trans": torch.tensor([0.0, 0.0, 1.0]).repeat(b, 1, 1)}


def _target(i: int, n_gt: int = 1):
    return {"image_id": f"img{i}", "labels": torch.full((n_gt,), 2), "R": torch.eye(3).repeat(n_gt, 1, 1),
            "t": torch.tensor([[0.0, 0.0, 1.0]]).repeat(n_gt, 1), "size": torch.full((n_gt, 3), 0.1),
            "K": torch.tensor([[60.0, 0, 32], [0, 60, 24], [0, 0, 1]]), "size_hw": torch.tensor([48, 64])}


def _collate(items):
    return torch.zeros(len(items), 3, 48, 64), torch.zeros(len(items), 48, 64, dtype=torch.bool), list(items)


def test_held_out_images_are_capped_and_batched_without_losing_any():
    data = [_target(i) for i in range(5)]
    model = OneBox()
    records = HeldOutEvaluator(data, _collate, "cpu", batch_size=2).predict_records(model)
    assert [r["image_id"] for r in records] == [f"img{i}" for i in range(5)] and model.batches == [2, 2, 1]
    capped = HeldOutEvaluator(data, _collate, "cpu", max_images=3, batch_size=2)
    assert [r["image_id"] for r in capped.predict_records(OneBox())] == ["img0", "img1", "img2"]
    assert HeldOutEvaluator(data, _collate, "cpu", max_images=50).indices == [0, 1, 2, 3, 4]  # a cap above the set


def test_held_out_metrics_are_lower_case_and_predictions_are_named_by_step(tmp_path):
    ev = HeldOutEvaluator([_target(0), _target(1)], _collate, "cpu", predictions_dir=tmp_path / "pred")
    metrics = ev(OneBox(), step=12, epoch=1)
    assert {"iou25", "iou50", "iou75", "5deg2cm", "10deg10cm", "10deg", "10cm", "eval_images"} <= set(metrics)
    assert all(k == k.lower() for k in metrics) and metrics["eval_images"] == 2
    assert metrics["iou25"] == pytest.approx(100.0)  # the box and pose are exact
    assert [p.name for p in (tmp_path / "pred").iterdir()] == ["step_0000012.npz"]


def test_a_held_out_set_without_objects_gives_undefined_metrics():
    """No class has GT: every metric is undefined (NaN, shown as null), not a perfect or zero score."""
    metrics = HeldOutEvaluator([_target(0, n_gt=0)], _collate, "cpu")(OneBox(), step=1, epoch=0)
    assert metrics["eval_images"] == 1
    assert all(math.isnan(v) for k, v in metrics.items() if k != "eval_images")


def test_held_out_evaluator_takes_the_options_and_image_cap_from_params(monkeypatch, tmp_path):
    import yopo.data.dataset as dataset_mod

    seen = {}

    def build(index, params, train):
        seen.update(index=index, train=train)
        return [_target(i) for i in range(4)]

    monkeypatch.setattr(dataset_mod, "build_dataset", build)
    params = {"evaluation": {"protocol": "nocs", "top_n": 7, "nms_iou": 0.5, "nms_class_wise": True},
              "train": {"eval_max_images": 3}}
    ev = held_out_evaluator(params, tmp_path / "val", "cpu", batch_size=2)
    assert seen == {"index": str(tmp_path / "val"), "train": False}
    assert ev.options == PostprocessOptions(top_n=7, nms_iou=0.5, nms_class_wise=True)
    assert ev.indices == [0, 1, 2] and ev.batch_size == 2 and ev.protocol == "nocs"
    params["train"]["eval_max_images"] = None
    assert held_out_evaluator(params, tmp_path / "val", "cpu").indices == [0, 1, 2, 3]


# --------------------------------------------------------------------------- the stage


def test_each_process_trains_on_the_gpu_of_its_local_rank(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # device objects only: nothing runs on them
    assert pick_device(None, DistInfo(rank=5, world_size=8, local_rank=1)) == torch.device("cuda", 1)
    assert pick_device("cuda", DistInfo(rank=3, world_size=4, local_rank=3)) == torch.device("cuda", 3)
    assert pick_device("cuda:2", DistInfo()) == torch.device("cuda", 2)  # an explicit GPU of a single process
    assert pick_device("cpu", DistInfo(local_rank=3)) == torch.device("cpu")


def test_an_explicit_gpu_index_is_refused_in_a_job_of_several_processes(monkeypatch):
    # every rank would bind to the same GPU (NCCL: "Duplicate GPU detected" or a hang)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    with pytest.raises(ConfigError, match=r"--device cuda:1: a job of 2 processes .* GPU 1; use --device cuda"):
        pick_device("cuda:1", DistInfo(rank=1, world_size=2, local_rank=1))


class Net(nn.Module):
    def __init__(self, width: int = 3) -> None:
        super().__init__()
        self.backbone = nn.Linear(2, 2)
        self.pose_head = nn.Linear(2, width)


def test_an_init_file_with_tensors_the_model_lacks_is_refused(tmp_path):
    """Only a `yopo init` file's pose-head tensors may be left over; an unknown detector tensor means
    the file is for another model."""
    sd = dict(Net().state_dict(), **{"transformer.extra": torch.zeros(2)})
    torch.save({"meta": {"source": "scratch"}, "model": sd}, tmp_path / "init.pt")
    with pytest.raises(CheckpointError, match=r"unexpected 1: transformer\.extra"):
        load_init_weights(Net(), tmp_path / "init.pt")


def test_a_pose_head_tensor_the_init_file_lacks_keeps_its_own_initialisation(tmp_path):
    torch.manual_seed(0)
    source = Net()
    sd = {k: v for k, v in source.state_dict().items() if k != "pose_head.bias"}
    torch.save({"meta": {"source": "scratch"}, "model": sd}, tmp_path / "init.pt")
    torch.manual_seed(1)
    model = Net()
    own_bias = model.pose_head.bias.detach().clone()
    assert load_init_weights(model, tmp_path / "init.pt") == ["pose_head.bias"]
    assert torch.equal(model.pose_head.bias, own_bias) and torch.equal(model.backbone.weight, source.backbone.weight)
    # a training file (no `yopo init` meta) must hold it
    torch.save({"model": sd}, tmp_path / "model.pt")
    with pytest.raises(CheckpointError, match=r"missing 1: pose_head\.bias"):
        load_init_weights(Net(), tmp_path / "model.pt")


def test_a_misfit_error_names_five_keys_and_counts_the_rest(tmp_path):
    class Wide(nn.Module):
        def __init__(self):
            super().__init__()
            self.blocks = nn.ModuleList(nn.Linear(1, 1, bias=False) for _ in range(7))

    torch.save({"model": {}}, tmp_path / "empty.pt")
    with pytest.raises(CheckpointError, match=r"missing 7: blocks\.0\.weight, .*blocks\.4\.weight \(\+2 more\);"):
        load_init_weights(Wide(), tmp_path / "empty.pt")


def test_finetuning_without_init_and_an_existing_run_without_resume_stop_before_any_data(tmp_path, monkeypatch):
    import yopo.data.dataset as dataset_mod

    def no_data(*args, **kwargs):
        raise AssertionError("the dataset must not be built")

    monkeypatch.setattr(dataset_mod, "build_dataset", no_data)
    p = load_params(variant="tiny")
    with pytest.raises(ConfigError, match="--finetune needs --init"):
        run_training(p, ["idx"], tmp_path / "rft", finetune=True, device="cpu")
    (tmp_path / "run" / "checkpoints").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last.pt").write_bytes(b"not read")
    with pytest.raises(CheckpointError, match="holds a checkpoint .*pass --resume"):
        run_training(p, ["idx"], tmp_path / "run", device="cpu")


def test_a_branched_run_starts_with_both_metric_tables_of_its_source(tmp_path):
    src = tmp_path / "src"
    (src / "metrics").mkdir(parents=True)
    (src / "metrics" / "train.tsv").write_text("step\tloss\n1\t0.5\n")
    (src / "metrics" / "eval.tsv").write_text("step\tiou50\n1\t3.0\n")
    _copy_metrics(src, tmp_path / "out")
    assert sorted(p.name for p in (tmp_path / "out" / "metrics").iterdir()) == ["eval.tsv", "train.tsv"]
    assert (tmp_path / "out" / "metrics" / "eval.tsv").read_text() == "step\tiou50\n1\t3.0\n"
    (src / "metrics" / "eval.tsv").unlink()  # a run without evaluations: only its train table
    _copy_metrics(src, tmp_path / "out2")
    assert [p.name for p in (tmp_path / "out2" / "metrics").iterdir()] == ["train.tsv"]


# --------------------------------------------------------------------------- settings


def test_settings_read_ema_seed_checkpoints_evaluation_and_ddp_keys():
    s = settings_from_params(load_params(overrides=[
        "train.ema.enabled=true", "train.ema.decay=0.99", "seed=7", "train.eval_every_steps=25",
        "train.keep_checkpoint_steps=[100, 200]", "distributed.find_unused_parameters=true"]))
    assert (s.ema_enabled, s.ema_decay, s.seed, s.eval_every_steps) == (True, 0.99, 7, 25)
    assert tuple(s.keep_checkpoint_steps) == (100, 200) and s.find_unused_parameters is True
    d = settings_from_params(load_params())
    assert (d.ema_decay, d.seed, d.eval_every_steps, tuple(d.keep_checkpoint_steps), d.find_unused_parameters) == (
        0.9997, 42, 0, (), False)


def test_a_cache_with_a_single_loader_worker_is_refused():
    """Any loader worker (one too) fills a cache copy of its own and loses it at the end of the epoch."""
    with pytest.raises(ConfigError, match=r"cache_gb=2\.0 needs data\.loader\.num_workers: 0 \(it is 1\)"):
        settings_from_params(load_params(overrides=["data.loader.cache_gb=2", "data.loader.num_workers=1"]))
