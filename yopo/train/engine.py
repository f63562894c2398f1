"""The training loop: AdamW with a backbone learning rate, step schedule, clipping, gradient
accumulation, AMP, EMA, DDP, periodic checkpoints and held-out evaluation, guard rails.

Paper (Implementation Details / Experimental Settings) and DINO (``config/DINO/DINO_4scale.py``):
AdamW, lr 1e-4 (backbone 1e-5: parameters whose name contains ``backbone``), weight decay 1e-4
on all parameters, gradient-norm clipping at 0.1, 12 epochs with the lr multiplied by 0.1 after
epoch 11, global batch 16. HouseCat6D uses lr 2e-4 (the ``housecat6d`` variant); RFT fine-tunes
the joint model on REAL275 for 12 more epochs (``finetune.*``).

Global batch = ``batch_size_per_gpu`` x world size x accumulation steps; the accumulation is
derived (:func:`derive_accumulation`) and a global batch that is not a multiple of
``batch_size_per_gpu x world size`` is an error. The schedule is a pure function of the
optimizer-step counter (:class:`LRSchedule`), so a resumed run applies exactly the same
learning rates.

The model-specific part of a step is a callable ``step_fn(model, batch) -> (total, terms)``
(:class:`YopoStep` for the real model: move the batch, forward, ``SetCriterion``, weighted sum);
the loop itself does not know about poses, which keeps it testable with tiny stand-ins.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from ..io import ConfigError, YopoError, write_json_atomic
from ..postprocess import PostprocessOptions
from . import checkpoint as ckpt_mod
from .checkpoint import CheckpointError, capture_rng_state, restore_rng_state, unwrap_model
from .distributed import (DistInfo, ResumableDistributedSampler, SeededSampleDataset, all_reduce_sum, any_rank, max_over_ranks,
                          barrier, is_dist)
from .logging import TrainLogger

__all__ = [
    "TrainSettings", "derive_accumulation", "build_param_groups", "build_adamw", "OPTIMIZER_IMPLS", "LRSchedule",
    "ModelEMA", "Trainer", "pose_loss_factor",
    "TrainResult", "NonFiniteLossError", "TrainingOOMError", "YopoStep", "settings_from_params",
]

StepFn = Callable[[nn.Module, Any], "tuple[torch.Tensor, dict[str, torch.Tensor]]"]
EvalFn = Callable[[nn.Module, int, int], Mapping[str, float]]


class NonFiniteLossError(YopoError):
    """A loss term (or the gradient norm) became NaN/inf; the last good checkpoint is kept."""


class TrainingOOMError(YopoError):
    """The accelerator ran out of memory; the message says how to fit the batch."""


# --------------------------------------------------------------------------- settings


@dataclass
class TrainSettings:
    """The knobs of one training stage (from ``params['train']``, ``finetune.*`` applied for RFT)."""

    epochs: int = 12
    lr: float = 1e-4
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    clip_max_norm: float = 0.1
    optimizer_impl: str = "auto"            # AdamW kernel: auto | fused | foreach | for_loop (see build_adamw)
    lr_schedule: str = "step"               # step (DINO) | cosine
    lr_drop_epochs: Sequence[int] = (11,)
    lr_gamma: float = 0.1
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0               # cosine floor as a fraction of the base lr
    global_batch_size: int = 16
    batch_size_per_gpu: int = 4
    amp: bool = True
    amp_dtype: str = "bfloat16"
    seed: int = 42
    num_workers: int = 2
    ema_enabled: bool = False
    ema_decay: float = 0.9997
    checkpoint_every_steps: int = 500
    log_every_steps: int = 20
    eval_every_epochs: int = 1              # 0: only after the last epoch
    eval_every_steps: int = 0               # also every N optimizer steps (0: off); for learning curves
    max_minutes: float | None = None        # training wall-clock budget (CPU demo; evaluation excluded); None: no limit
    budget_schedule: bool = False           # the lr schedule also advances with the time budget (see LRSchedule.factor)
    pose_loss_warmup_steps: int = 0         # pose loss weights ramp linearly from 0 to 1 over these steps (0: off)
    pose_loss_warmup_start: int = 0         # ... after this many detection-only steps (pose weights 0 until then)
    pose_loss_scale_before_drop: float = 1.0  # pose weights x this until the first lr drop (step schedule)
    find_unused_parameters: bool = False
    dvclive: bool = False

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lr_drop_epochs"] = list(self.lr_drop_epochs)
        return d


def settings_from_params(params: Mapping[str, Any], finetune: bool = False) -> TrainSettings:
    """Build :class:`TrainSettings` from validated params; ``finetune`` applies ``finetune.*`` (RFT)."""
    tr = params["train"]
    ema = tr.get("ema", {}) or {}
    s = TrainSettings(
        epochs=tr["epochs"], lr=tr["lr"], lr_backbone=tr["lr_backbone"], weight_decay=tr["weight_decay"],
        clip_max_norm=tr["clip_max_norm"], optimizer_impl=tr.get("optimizer_impl", "auto"),
        lr_schedule=tr.get("lr_schedule", "step"),
        lr_drop_epochs=tuple(tr["lr_drop_epochs"]), lr_gamma=tr["lr_gamma"], warmup_steps=tr.get("warmup_steps", 0),
        min_lr_ratio=tr.get("min_lr_ratio", 0.0),
        global_batch_size=tr["global_batch_size"], batch_size_per_gpu=tr["batch_size_per_gpu"], amp=tr["amp"],
        amp_dtype=tr.get("amp_dtype", "bfloat16"), seed=int(params.get("seed", 42)),
        num_workers=int(params.get("data", {}).get("loader", {}).get("num_workers", 2)),
        ema_enabled=bool(ema.get("enabled", False)), ema_decay=float(ema.get("decay", 0.9997)),
        checkpoint_every_steps=tr["checkpoint_every_steps"], log_every_steps=tr["log_every_steps"],
        eval_every_epochs=tr.get("eval_every_epochs", 1), eval_every_steps=tr.get("eval_every_steps", 0),
        max_minutes=tr.get("max_minutes"), budget_schedule=bool(tr.get("budget_schedule", False)),
        pose_loss_warmup_steps=int(tr.get("pose_loss_warmup_steps", 0)),
        pose_loss_warmup_start=int(tr.get("pose_loss_warmup_start", 0)),
        pose_loss_scale_before_drop=float(tr.get("pose_loss_scale_before_drop", 1.0)),
        find_unused_parameters=bool(params.get("distributed", {}).get("find_unused_parameters", False)),
        dvclive=bool(tr.get("dvclive", False)),
    )
    if finetune:
        ft = params["finetune"]
        s.epochs = ft["epochs"]
        s.lr = ft["lr"]
        s.lr_backbone = ft.get("lr_backbone", s.lr_backbone)
        s.lr_drop_epochs = tuple(ft["lr_drop_epochs"])
        s.warmup_steps = ft.get("warmup_steps", 0)
        s.pose_loss_warmup_steps = 0  # RFT starts from a model that already has its pose heads
        s.pose_loss_warmup_start = 0
        s.pose_loss_scale_before_drop = 1.0
    if s.pose_loss_scale_before_drop != 1.0 and s.lr_schedule != "step":
        raise ConfigError(f"train.pose_loss_scale_before_drop={s.pose_loss_scale_before_drop}: it applies until the "
                          f"first lr drop, which train.lr_schedule={s.lr_schedule!r} does not have; use "
                          "lr_schedule: step or set it to 1.0")
    return s


def derive_accumulation(global_batch: int, per_gpu: int, world_size: int) -> int:
    """Accumulation steps so that ``per_gpu x world_size x steps == global_batch``.

    Raises :class:`ConfigError` naming the three numbers when they do not divide.
    """
    per_step = per_gpu * world_size
    if global_batch < per_step or global_batch % per_step:
        raise ConfigError(
            f"train.global_batch_size={global_batch} is not a multiple of train.batch_size_per_gpu={per_gpu} "
            f"x {world_size} process(es) = {per_step}; choose a global batch that is, or change the per-GPU batch")
    return global_batch // per_step


# --------------------------------------------------------------------------- optimizer and schedule


def build_param_groups(model: nn.Module, lr: float, lr_backbone: float, weight_decay: float) -> list[dict[str, Any]]:
    """DINO's two groups ('default' param_dict_type): names containing ``backbone`` get ``lr_backbone``;
    weight decay on every parameter. Frozen parameters (requires_grad False) are left out."""
    main, backbone = [], []
    for name, p in unwrap_model(model).named_parameters():
        if not p.requires_grad:
            continue
        (backbone if "backbone" in name else main).append(p)
    groups = [{"params": main, "lr": lr, "initial_lr": lr, "weight_decay": weight_decay, "name": "default"}]
    if backbone:
        groups.append({"params": backbone, "lr": lr_backbone, "initial_lr": lr_backbone,
                       "weight_decay": weight_decay, "name": "backbone"})
    return groups


OPTIMIZER_IMPLS = ("auto", "fused", "foreach", "for_loop")


def build_adamw(groups: list[dict[str, Any]], lr: float, weight_decay: float, impl: str = "auto") -> torch.optim.AdamW:
    """AdamW over ``groups`` with the kernel ``impl`` (``train.optimizer_impl``).

    All kernels compute the same update and differ only in rounding. ``fused`` (one kernel for
    every tensor) takes about 2.5 ms against 18 ms for PyTorch's CPU default (``for_loop``) on the
    tiny model's 227 tensors: its training step at batch 2 drops from about 215 to 191-197 ms
    (``benchmarks/bench_train.py --batch 2 --set train.optimizer_impl=...``).
    ``auto`` takes ``fused`` where this torch build and the parameters' device and dtype allow
    it (CPU and CUDA in torch >= 2.4) and PyTorch's own default otherwise.
    """
    if impl not in OPTIMIZER_IMPLS:
        raise ConfigError(f"train.optimizer_impl: {impl!r} is not allowed; allowed values: {', '.join(OPTIMIZER_IMPLS)}")
    kwargs: dict[str, Any] = {"lr": lr, "weight_decay": weight_decay}
    if impl == "foreach":
        return torch.optim.AdamW(groups, foreach=True, **kwargs)
    if impl == "for_loop":
        return torch.optim.AdamW(groups, foreach=False, **kwargs)
    try:
        return torch.optim.AdamW(groups, fused=True, **kwargs)
    except (RuntimeError, ValueError) as err:  # torch refuses fused for this device or dtype
        if impl == "fused":
            raise ConfigError(f"train.optimizer_impl: fused AdamW is not available here ({err}); "
                              "use auto, foreach or for_loop") from err
        return torch.optim.AdamW(groups, **kwargs)


def pose_loss_factor(step: int, warmup_steps: int, warmup_start: int = 0, scale_before_drop: float = 1.0,
                     lr_dropped: bool = True) -> float:
    """Factor on every pose loss weight before optimizer step ``step`` (0-based): 0 for the first
    ``warmup_start`` steps (detection only), then a linear ramp to 1 over ``warmup_steps``
    (``train.pose_loss_warmup_start`` / ``pose_loss_warmup_steps``), times ``scale_before_drop``
    (``train.pose_loss_scale_before_drop``) while the lr has not had its first drop (``lr_dropped``,
    :meth:`LRSchedule.drops_passed`). A pure function of the step and the schedule, so a resumed run
    ramps exactly as an uninterrupted one."""
    done = step + 1 - int(warmup_start)
    if done <= 0:
        return 0.0
    f = 1.0 if warmup_steps <= 0 else min(1.0, done / int(warmup_steps))
    return f if lr_dropped else f * float(scale_before_drop)


class LRSchedule:
    """Learning-rate factor as a pure function of the optimizer step (0-based, before the step).

    ``step`` kind (DINO StepLR, stepped per epoch): factor = gamma ** (number of drop epochs <= epoch),
    epoch = step // steps_per_epoch. ``cosine``: half cosine from 1 to ``min_lr_ratio`` over the run.
    Both are multiplied by a linear warm-up from 1/warmup to 1 over the first ``warmup_steps``.
    """

    def __init__(self, kind: str, steps_per_epoch: int, total_steps: int, drop_epochs: Sequence[int] = (),
                 gamma: float = 0.1, warmup_steps: int = 0, min_lr_ratio: float = 0.0) -> None:
        if kind not in ("step", "cosine"):
            raise ConfigError(f"train.lr_schedule: {kind!r} is not allowed; allowed values: 'step', 'cosine'")
        self.kind = kind
        self.steps_per_epoch = max(1, int(steps_per_epoch))
        self.total_steps = max(1, int(total_steps))
        self.drop_epochs = sorted(int(e) for e in drop_epochs)
        self.gamma = float(gamma)
        self.warmup_steps = int(warmup_steps)
        self.min_lr_ratio = float(min_lr_ratio)

    def factor(self, step: int, budget_progress: float | None = None) -> float:
        """``budget_progress`` (fraction of a time budget spent, ``train.budget_schedule``): the
        schedule runs at the faster of the step count and the budget, so that a run stopped by
        its budget still reaches its drops (the drop epochs become fractions of the run)."""
        if self.kind == "step":
            f = self.gamma ** self.drops_passed(step, budget_progress)
        else:
            progress = min(self._progress(step, budget_progress), 1.0)
            f = self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * progress))
        if self.warmup_steps > 0 and step < self.warmup_steps:
            f *= (step + 1) / self.warmup_steps
        return f

    def _progress(self, step: int, budget_progress: float | None) -> float:
        progress = step / self.total_steps
        return progress if budget_progress is None else max(progress, float(budget_progress))

    def drops_passed(self, step: int, budget_progress: float | None = None) -> int:
        """Number of lr drops before optimizer step ``step`` (always 0 for ``cosine``)."""
        if self.kind != "step":
            return 0
        # drops when epoch = step // steps_per_epoch reaches e, i.e. progress >= e / epochs
        epochs = self.total_steps / self.steps_per_epoch
        progress = self._progress(step, budget_progress)
        return sum(1 for e in self.drop_epochs if progress * epochs >= e - 1e-9)

    def apply(self, optimizer: torch.optim.Optimizer, step: int, budget_progress: float | None = None) -> None:
        f = self.factor(step, budget_progress)
        for g in optimizer.param_groups:
            g["lr"] = g["initial_lr"] * f

    def state_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "steps_per_epoch": self.steps_per_epoch, "total_steps": self.total_steps,
                "drop_epochs": list(self.drop_epochs), "gamma": self.gamma, "warmup_steps": self.warmup_steps,
                "min_lr_ratio": self.min_lr_ratio}


class ModelEMA:
    """Exponential moving average of the weights (DINO's ``use_ema``, decay 0.9997).

    The effective decay ramps as ``min(decay, (1 + n) / (10 + n))`` over the first updates so that
    the average of a short run is not dominated by the random initialisation. Buffers are copied.
    """

    def __init__(self, model: nn.Module, decay: float = 0.9997) -> None:
        self.decay = float(decay)
        self.module = copy.deepcopy(unwrap_model(model)).eval()
        for p in self.module.parameters():
            p.requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        src = unwrap_model(model).state_dict()
        for k, v in self.module.state_dict().items():
            s = src[k].detach()
            if v.dtype.is_floating_point:
                v.mul_(d).add_(s.to(v.dtype), alpha=1 - d)
            else:
                v.copy_(s)

    def state_dict(self) -> dict[str, Any]:
        return {"decay": self.decay, "updates": self.updates, "module": self.module.state_dict()}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.decay = float(state["decay"])
        self.updates = int(state["updates"])
        self.module.load_state_dict(state["module"])


# --------------------------------------------------------------------------- the YOPO step


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's (CPU and CUDA) global RNGs."""
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _to_float32(obj: Any) -> Any:
    """Floating tensors in a nested output structure as float32 (others unchanged)."""
    if isinstance(obj, torch.Tensor):
        return obj.float() if obj.is_floating_point() and obj.dtype != torch.float32 else obj
    if isinstance(obj, dict):
        return {k: _to_float32(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_float32(v) for v in obj)
    return obj


def _to_device(obj: Any, device: torch.device) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.to(device, non_blocking=True)
    if isinstance(obj, dict):
        return {k: _to_device(v, device) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_device(v, device) for v in obj)
    return obj


class YopoStep:
    """``step_fn`` of the YOPO model: batch ``(images, masks, targets)`` from
    ``yopo.data.dataset.collate_fn`` -> ``model(images, masks, K, image_sizes, targets)`` ->
    ``SetCriterion`` -> Eq. (L_total) summed over stages (``yopo.train.losses.total_loss``).

    Returns ``(total, terms)``: every weighted, unweighted loss term of the criterion (final layer,
    auxiliary layers ``_i``, proposals ``_interm``, denoising ``_dn*``), all checked for finiteness;
    :meth:`log_filter` keeps the final-layer terms for the logs (the other stages would add ~40
    columns; ``yopo.train.losses.split_by_stage`` regroups them when needed).
    """

    def __init__(self, criterion: nn.Module, device: torch.device | str) -> None:
        self.criterion = criterion
        self.device = torch.device(device)
        # factor on every pose term's weight (pose_loss_factor of train.pose_loss_warmup_*; the Trainer sets it per step)
        self.pose_weight = 1.0

    @staticmethod
    def log_filter(key: str) -> bool:
        from .losses import DETECTION_TERMS, POSE_TERMS

        return key in DETECTION_TERMS or key in POSE_TERMS

    def __call__(self, model: nn.Module, batch: Any) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        from .losses import total_loss

        images, masks, targets = batch
        images = images.to(self.device, non_blocking=True)
        masks = masks.to(self.device, non_blocking=True)
        targets = [_to_device(t, self.device) for t in targets]
        intrinsics = torch.stack([t["K"] for t in targets]).to(images.dtype)
        image_sizes = torch.stack([t["size_hw"] for t in targets])
        outputs = model(images, masks, intrinsics, image_sizes, targets)
        # The losses run in float32 outside autocast: the Hungarian matcher hands its cost matrix to
        # scipy (no bfloat16 in numpy) and arccos / focal terms are fragile in 16-bit.
        with torch.autocast(self.device.type, enabled=False):
            loss_dict = self.criterion(_to_float32(outputs), targets)
        weight_dict = self.criterion.weight_dict
        if self.pose_weight != 1.0:
            from .losses import is_pose_term

            weight_dict = {k: w * self.pose_weight if is_pose_term(k) else w for k, w in weight_dict.items()}
        total = total_loss(loss_dict, weight_dict)
        # pose terms are logged while their warm-up weight is still 0
        terms = {k: v for k, v in loss_dict.items() if self.criterion.weight_dict.get(k, 0) != 0}
        return total, terms


class HeldOutEvaluator:
    """``eval_fn`` for :class:`Trainer`: predictions on a held-out dataset -> the evaluation metrics.

    Runs the model in eval mode on the first ``max_images`` images (all when None) of ``dataset``
    (a ``YopoDataset`` with ``train=False``), post-processes with ``yopo.postprocess`` (``options``:
    ``top_n``, ``score_threshold``, selection and NMS of ``params['evaluation']``, see
    :class:`yopo.postprocess.PostprocessOptions`), and evaluates with ``yopo.evaluation.evaluate``
    under ``protocol``. Returns the mean metrics in percent with lower-case keys (``iou25``,
    ``iou50``, ``iou75``, ``5deg2cm``, ..., ``10deg10cm``, ``10deg``, ``10cm``) and ``eval_images``.
    If ``predictions_dir`` is given, the records are also written there (``step_XXXXXXX.npz``).
    """

    def __init__(self, dataset: Dataset, collate_fn: Callable, device: torch.device | str, protocol: str = "nocs",
                 options: PostprocessOptions | None = None, max_images: int | None = None,
                 batch_size: int = 4, predictions_dir: str | Path | None = None) -> None:
        self.dataset = dataset
        self.collate_fn = collate_fn
        self.device = torch.device(device)
        self.protocol = protocol
        self.options = options if options is not None else PostprocessOptions()
        n = len(dataset)  # type: ignore[arg-type]
        self.indices = list(range(n if max_images is None else min(n, int(max_images))))
        self.batch_size = batch_size
        self.predictions_dir = Path(predictions_dir) if predictions_dir else None

    def predict_records(self, model: nn.Module) -> list[dict[str, Any]]:
        from ..postprocess import postprocess, to_prediction_records

        records: list[dict[str, Any]] = []
        for i in range(0, len(self.indices), self.batch_size):
            images, masks, targets = self.collate_fn([self.dataset[j] for j in self.indices[i:i + self.batch_size]])
            images, masks = images.to(self.device), masks.to(self.device)
            intrinsics = torch.stack([t["K"] for t in targets]).to(self.device, images.dtype)
            sizes = torch.stack([t["size_hw"] for t in targets]).to(self.device)
            outputs = model(images, masks, intrinsics, sizes)
            dets = postprocess(outputs, sizes.cpu(), **self.options.kwargs())
            records.extend(to_prediction_records(dets, targets))
        return records

    def __call__(self, model: nn.Module, step: int, epoch: int) -> dict[str, float]:
        from ..evaluation import evaluate, write_predictions

        records = self.predict_records(model)
        if self.predictions_dir is not None:
            from ..evaluation import get_protocol

            write_predictions(self.predictions_dir / f"step_{step:07d}.npz", records, get_protocol(self.protocol).categories)
        result = evaluate(records, self.protocol)
        out = {k.lower(): (float(v) if v is not None else float("nan")) for k, v in result["mean"].items()}
        out["eval_images"] = len(records)
        return out


# --------------------------------------------------------------------------- the loop


@dataclass
class TrainResult:
    """What a finished (or budget-stopped) stage leaves behind."""

    run_dir: Path
    global_step: int
    epochs_done: float
    minutes: float
    stopped_by_budget: bool
    final_metrics: dict[str, Any] = field(default_factory=dict)
    model_path: Path | None = None


def _autocast(device: torch.device, enabled: bool, dtype: str) -> contextlib.AbstractContextManager:
    if device.type == "cuda" and enabled:
        return torch.autocast("cuda", dtype=getattr(torch, dtype))
    return contextlib.nullcontext()


@contextlib.contextmanager
def _preserve_rng() -> Any:
    """Run a block (evaluation) without changing the training RNG streams."""
    state = capture_rng_state()
    try:
        yield
    finally:
        restore_rng_state(state)


def _is_oom(exc: BaseException) -> bool:
    oom_type = getattr(torch, "OutOfMemoryError", None) or getattr(torch.cuda, "OutOfMemoryError", None)
    text = str(exc).lower()
    return ((oom_type is not None and isinstance(exc, oom_type)) or "out of memory" in text
            or "can't allocate memory" in text)  # the CPU allocator's wording


class Trainer:
    """One training stage (joint training, RFT or a HouseCat6D run) in ``run_dir``.

    Args:
        model: the network (already on ``device``); wrapped in DDP here when the world is > 1.
        step_fn: ``(model, batch) -> (total_loss, {term: unweighted loss})``.
        train_set: a map-style dataset; ``collate_fn`` builds a batch from a list of its items.
        settings: :class:`TrainSettings`.
        run_dir: output folder (``checkpoints/last.pt``, ``model.pt``, ``metrics/``, ``metrics.json``).
        device: where the model lives.
        dist_info: from :func:`yopo.train.distributed.init_distributed`.
        eval_fn: ``(model, step, epoch) -> {metric: value}`` run on rank 0 after every
            ``eval_every_epochs`` epochs and after the last one (optional).
        extra_state: builtins stored in every checkpoint and ``model.pt`` (params, variant, ...).
    """

    def __init__(self, model: nn.Module, step_fn: StepFn, train_set: Dataset, collate_fn: Callable | None,
                 settings: TrainSettings, run_dir: str | Path, device: torch.device | str = "cpu",
                 dist_info: DistInfo | None = None, eval_fn: EvalFn | None = None,
                 extra_state: Mapping[str, Any] | None = None, log_stream: Any = None) -> None:
        self.s = settings
        self.run_dir = Path(run_dir)
        self.device = torch.device(device)
        self.dist = dist_info or DistInfo()
        self.step_fn = step_fn
        self.eval_fn = eval_fn
        self.collate_fn = collate_fn
        self.extra_state = dict(extra_state or {})
        self.log_stream = log_stream
        self.accum = derive_accumulation(settings.global_batch_size, settings.batch_size_per_gpu, self.dist.world_size)
        if settings.amp_dtype not in ("bfloat16", "float16"):
            raise ConfigError(f"train.amp_dtype: {settings.amp_dtype!r} is not allowed; allowed values: 'bfloat16', 'float16'")
        self.use_amp = bool(settings.amp and self.device.type == "cuda")
        self.raw_model = model
        # Seed the global RNGs per rank (the model's random draws, e.g. DN noise, then differ between
        # ranks as they would between the images of one big batch); the model weights are already
        # built, and DDP broadcasts rank 0's weights anyway.
        seed_everything(settings.seed + self.dist.rank)
        if self.dist.enabled:
            ddp_kwargs: dict[str, Any] = {"find_unused_parameters": settings.find_unused_parameters}
            if self.device.type == "cuda":
                ddp_kwargs["device_ids"] = [self.device.index if self.device.index is not None else self.dist.local_rank]
            self.model: nn.Module = nn.parallel.DistributedDataParallel(model, **ddp_kwargs)
        else:
            self.model = model
        self.optimizer = build_adamw(build_param_groups(model, settings.lr, settings.lr_backbone, settings.weight_decay),
                                     settings.lr, settings.weight_decay, settings.optimizer_impl)
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.use_amp and settings.amp_dtype == "float16")
        self.ema = ModelEMA(model, settings.ema_decay) if settings.ema_enabled else None
        self.dataset = SeededSampleDataset(train_set, settings.seed)
        self.sampler = ResumableDistributedSampler(len(train_set), self.dist.world_size, self.dist.rank, shuffle=True,
                                                   seed=settings.seed, drop_last=True)
        self.micro_batch = settings.batch_size_per_gpu
        self.steps_per_epoch = len(self.sampler) // (self.micro_batch * self.accum)
        if self.steps_per_epoch == 0:
            raise ConfigError(
                f"the training set has {len(train_set)} images, fewer than one global batch "
                f"(train.global_batch_size={settings.global_batch_size}); lower the batch or add data")
        self.total_steps = self.steps_per_epoch * settings.epochs
        self.schedule = LRSchedule(settings.lr_schedule, self.steps_per_epoch, self.total_steps,
                                   settings.lr_drop_epochs, settings.lr_gamma, settings.warmup_steps,
                                   settings.min_lr_ratio)
        self.global_step = 0
        self.epoch = 0
        self.step_in_epoch = 0
        self.elapsed_before = 0.0
        self.last_eval: dict[str, Any] = {}
        self._evaluated_at = -1
        self.eval_seconds = self.eval_cpu_seconds = self.cpu_before = 0.0
        self._resume_rng: dict[str, Any] | None = None
        self.schedule.apply(self.optimizer, 0)

    # ------------------------------------------------------------------ checkpoints
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoints" / ckpt_mod.LAST_NAME

    def _gather_rng(self) -> list[dict[str, Any]]:
        mine = capture_rng_state()
        if not is_dist():
            return [mine]
        import torch.distributed as dist

        out: list[Any] = [None] * dist.get_world_size()
        dist.all_gather_object(out, mine)
        return out

    def state_dict(self, elapsed: float) -> dict[str, Any]:
        return {
            "model": unwrap_model(self.model).state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.schedule.state_dict(),
            "scaler": self.scaler.state_dict(),
            "ema": self.ema.state_dict() if self.ema is not None else None,
            "rng": self._gather_rng(),
            "progress": {"global_step": self.global_step, "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
                         # samples of the epoch's permutation already consumed by all ranks together
                         "sampler_global_position": self.step_in_epoch * self.s.global_batch_size,
                         "elapsed_seconds": elapsed, "cpu_seconds": self._cpu_now()},
            "batch": {"global": self.s.global_batch_size, "per_gpu": self.s.batch_size_per_gpu,
                      "world_size": self.dist.world_size, "accumulation": self.accum},
            "settings": self.s.to_dict(),
            "last_eval": dict(self.last_eval),
            "extra": self.extra_state,
        }

    def _cpu_now(self) -> float:
        clock = getattr(self, "_cpu_clock", None)
        return float(clock()) if clock is not None else self.cpu_before

    def save(self, elapsed: float) -> None:
        """Write ``checkpoints/last.pt`` (rank 0; every rank contributes its RNG state)."""
        state = self.state_dict(elapsed)  # collective (RNG gather): every rank calls it
        if self.dist.is_main:
            ckpt_mod.save_checkpoint(self.checkpoint_path, state)
        barrier()

    def load(self, path: str | Path, checkpoint: Mapping[str, Any] | None = None) -> None:
        """Restore a checkpoint written by :meth:`save` (call before :meth:`fit`); ``checkpoint`` is
        its content when the caller has already loaded it."""
        ckpt_mod.remove_stale_temporaries(Path(path).parent)
        ck = checkpoint if checkpoint is not None else ckpt_mod.load_checkpoint(path)
        b = ck["batch"]
        if b["global"] != self.s.global_batch_size:
            raise CheckpointError(
                f"{path}: written with train.global_batch_size={b['global']}, now {self.s.global_batch_size}; "
                "resume needs the same global batch (the schedule and the sampler position depend on it)")
        saved = ck["settings"]
        for key in ("epochs", "lr", "lr_backbone", "lr_schedule", "lr_drop_epochs", "seed"):
            now = self.s.to_dict()[key]
            if saved.get(key) != now:
                raise CheckpointError(f"{path}: written with train.{key}={saved.get(key)!r}, now {now!r}; "
                                      "resume with the settings of the interrupted run (or start a new run folder)")
        diff = ckpt_mod.resume_params_differences(ck.get("extra") or {}, self.extra_state)
        if diff:
            raise ckpt_mod.params_changed_error(path, diff)
        unwrap_model(self.model).load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.scaler.load_state_dict(ck["scaler"])
        if self.ema is not None and ck.get("ema") is not None:
            self.ema.load_state_dict(ck["ema"])
        prog = ck["progress"]
        self.global_step = int(prog["global_step"])
        self.epoch = int(prog["epoch"])
        self.step_in_epoch = int(prog["step_in_epoch"])
        self.elapsed_before = float(prog.get("elapsed_seconds", 0.0))
        self.cpu_before = float(prog.get("cpu_seconds", 0.0))
        self.last_eval = dict(ck.get("last_eval") or {})
        rngs = ck["rng"]
        if len(rngs) == self.dist.world_size:
            self._resume_rng = rngs[self.dist.rank]
        else:  # a different world size: data order is still exact (global positions), model RNG is not
            self._resume_rng = None
            torch.manual_seed(self.s.seed + 1000003 * self.global_step + self.dist.rank)
        self.schedule.apply(self.optimizer, self.global_step)

    # ------------------------------------------------------------------ the loop
    def _loader(self, epoch: int, start_step: int) -> DataLoader:
        self.sampler.set_epoch(epoch)
        self.sampler.set_start(start_step * self.micro_batch * self.accum)
        g = torch.Generator()
        g.manual_seed(self.s.seed + epoch)  # an explicit generator: loader creation draws nothing from the global RNG
        return DataLoader(self.dataset, batch_size=self.micro_batch, sampler=self.sampler, collate_fn=self.collate_fn,
                          num_workers=self.s.num_workers, drop_last=True, generator=g,
                          pin_memory=self.device.type == "cuda", persistent_workers=False)

    def _check_finite(self, total: torch.Tensor, terms: Mapping[str, torch.Tensor], epoch: int) -> None:
        bad = None
        if not bool(torch.isfinite(total.detach()).all()):
            bad = next((k for k, v in terms.items() if not bool(torch.isfinite(v.detach()).all())),
                       "loss (weighted total)")
        if any_rank(bad is not None, self.device):
            where = f"rank {self.dist.rank}: " if self.dist.enabled else ""
            name = bad or "a loss term on another rank"
            val = terms[bad].detach().float().mean().item() if bad in terms else total.detach().float().item()
            raise NonFiniteLossError(
                f"{where}non-finite loss at step {self.global_step + 1} (epoch {epoch + 1}): {name} = {val}; "
                f"stopped before the optimizer step; the last good checkpoint is {self._last_good()}")

    def _last_good(self) -> str:
        return str(self.checkpoint_path) if self.checkpoint_path.is_file() else "none (no checkpoint written yet)"

    def _oom_message(self) -> str:
        b, w, a = self.s.batch_size_per_gpu, self.dist.world_size, self.accum
        half = max(1, b // 2)
        where = "GPU" if self.device.type == "cuda" else self.device.type.upper()
        return (f"out of {where} memory at step {self.global_step + 1} with train.batch_size_per_gpu={b} "
                f"(global batch {self.s.global_batch_size} = {b} x {w} GPU(s) x {a} accumulation step(s)). "
                f"Lower train.batch_size_per_gpu (e.g. to {half}) and keep train.global_batch_size="
                f"{self.s.global_batch_size}: gradient accumulation is derived and grows to "
                f"{self.s.global_batch_size // (half * w) if self.s.global_batch_size % (half * w) == 0 else '?'} steps, "
                "so the optimisation is unchanged; or lower train.input_size / use a smaller backbone.")

    def _train_step(self, it: Iterable, epoch: int, lr_dropped: bool) -> tuple[dict[str, float], float | None]:
        """One optimizer step; ``lr_dropped``: the schedule has had its first drop (pose_loss_scale_before_drop)."""
        self.model.train()
        if hasattr(self.step_fn, "pose_weight"):  # 1.0 at every step with the paper's settings (knobs 0, 0, 1)
            self.step_fn.pose_weight = pose_loss_factor(self.global_step, self.s.pose_loss_warmup_steps,
                                                        self.s.pose_loss_warmup_start,
                                                        self.s.pose_loss_scale_before_drop, lr_dropped)
        sums: dict[str, float] = {}
        for micro in range(self.accum):
            batch = next(it)  # type: ignore[call-overload]
            sync = (micro == self.accum - 1) or not self.dist.enabled
            ctx = contextlib.nullcontext() if sync else self.model.no_sync()  # type: ignore[operator]
            with ctx:
                with _autocast(self.device, self.use_amp, self.s.amp_dtype):
                    total, terms = self.step_fn(self.model, batch)
                self._check_finite(total, terms, epoch)
                self.scaler.scale(total / self.accum).backward()
            sums["loss"] = sums.get("loss", 0.0) + float(total.detach()) / self.accum
            keep = getattr(self.step_fn, "log_filter", None)
            for k, v in terms.items():
                if keep is None or keep(k):
                    sums[k] = sums.get(k, 0.0) + float(v.detach()) / self.accum
        self.scaler.unscale_(self.optimizer)
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        if self.s.clip_max_norm > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(params, self.s.clip_max_norm)
        else:
            grads = [p.grad.detach().norm() for p in params if p.grad is not None]
            grad_norm = torch.stack(grads).norm() if grads else torch.zeros(())
        gn = float(grad_norm)
        if not math.isfinite(gn) and not self.scaler.is_enabled():
            raise NonFiniteLossError(
                f"non-finite gradient norm at step {self.global_step + 1} (epoch {epoch + 1}) although every loss "
                f"term was finite; stopped before the optimizer step; the last good checkpoint is {self._last_good()}")
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        if self.ema is not None:
            self.ema.update(self.model)
        return sums, gn

    def eval_model(self) -> nn.Module:
        """The weights used for evaluation and in ``model.pt``: the EMA when enabled."""
        return self.ema.module if self.ema is not None else unwrap_model(self.model)

    def _evaluate(self, logger: TrainLogger, epoch: int) -> None:
        """Held-out evaluation of :meth:`eval_model` on rank 0 (RNG streams untouched)."""
        if self.eval_fn is None or self._evaluated_at == self.global_step:
            return
        self._evaluated_at = self.global_step
        t0, c0 = time.perf_counter(), time.process_time()
        if self.dist.is_main:
            model = self.eval_model()
            was_training = model.training
            model.eval()
            with _preserve_rng(), torch.no_grad():
                metrics = dict(self.eval_fn(model, self.global_step, epoch))
            model.train(was_training)
            # the time budget and the logged minutes count training only
            self.eval_seconds += time.perf_counter() - t0
            self.eval_cpu_seconds += time.process_time() - c0
            self.last_eval = {"step": self.global_step, "epoch": epoch + 1, **metrics}
            logger.evaluation(self.global_step, epoch, metrics)
        t1 = time.perf_counter()
        barrier()
        self.eval_seconds += time.perf_counter() - t1  # other ranks wait for rank 0's evaluation here

    def fit(self) -> TrainResult:
        """Train from the current state (fresh or after :meth:`load`) to the end or the time budget."""
        s = self.s
        t_start = time.perf_counter()
        cpu_start = time.process_time()
        self.eval_seconds = 0.0
        self.eval_cpu_seconds = 0.0

        def elapsed() -> float:
            """Training seconds of the run (before a resume included, held-out evaluation excluded)."""
            return self.elapsed_before + time.perf_counter() - t_start - self.eval_seconds

        self._cpu_clock = lambda: self.cpu_before + time.process_time() - cpu_start - self.eval_cpu_seconds
        logger = TrainLogger(self.run_dir, self.total_steps, s.log_every_steps, enabled=self.dist.is_main,
                             stream=self.log_stream, dvclive=s.dvclive, start_step=self.global_step,
                             elapsed_before=self.elapsed_before, clock=elapsed,
                             cpu_clock=self._cpu_clock,
                             budget_seconds=60.0 * s.max_minutes if s.max_minutes is not None else None)
        if self.dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            logger.info(
                f"training {self.total_steps} steps ({s.epochs} epochs x {self.steps_per_epoch} steps), global batch "
                f"{s.global_batch_size} = {s.batch_size_per_gpu} per process x {self.dist.world_size} process(es) x "
                f"{self.accum} accumulation; device {self.device}"
                + (f", AMP {s.amp_dtype}" if self.use_amp else "")
                + (f"; time budget {s.max_minutes} min" if s.max_minutes is not None else "")
                + (f"; resuming at step {self.global_step} (epoch {self.epoch + 1}, step {self.step_in_epoch})"
                   if self.global_step else ""))
        if self._resume_rng is not None:
            restore_rng_state(self._resume_rng)
            self._resume_rng = None
        self._evaluated_at = -1
        stopped = False
        try:
            while self.epoch < s.epochs and not stopped:
                epoch = self.epoch
                it = iter(self._loader(epoch, self.step_in_epoch))
                while self.step_in_epoch < self.steps_per_epoch:
                    # the budget is checked before a step, so a resumed budget-stopped run stops at once;
                    # every rank takes the slowest clock (one all-reduce), so all stop together and
                    # (budget_schedule) use the same lr
                    budget_progress = None
                    if s.max_minutes is not None:
                        spent = max_over_ranks(elapsed() / (60.0 * s.max_minutes), self.device)
                        if spent > 1.0:
                            stopped = True
                            break
                        budget_progress = spent if s.budget_schedule else None
                    self.schedule.apply(self.optimizer, self.global_step, budget_progress)
                    lr_dropped = self.schedule.drops_passed(self.global_step, budget_progress) > 0
                    try:
                        losses, gn = self._train_step(it, epoch, lr_dropped)
                    except RuntimeError as exc:  # torch.OutOfMemoryError is a RuntimeError
                        if _is_oom(exc):
                            raise TrainingOOMError(self._oom_message()) from exc
                        raise
                    if self.dist.enabled:  # log the mean over ranks (one small all-reduce)
                        keys = sorted(losses)
                        vals = all_reduce_sum(torch.tensor([losses[k] for k in keys], dtype=torch.float64,
                                                           device=self.device)) / self.dist.world_size
                        losses = dict(zip(keys, vals.tolist()))
                    self.global_step += 1
                    self.step_in_epoch += 1
                    lrs = [g["lr"] for g in self.optimizer.param_groups]
                    logger.step(self.global_step, epoch, s.epochs, losses, lrs[0], lrs[1] if len(lrs) > 1 else None,
                                images=s.global_batch_size, grad_norm=gn)
                    if self.step_in_epoch < self.steps_per_epoch and self.global_step % s.checkpoint_every_steps == 0:
                        self.save(elapsed())
                    if s.eval_every_steps and self.global_step % s.eval_every_steps == 0:
                        self._evaluate(logger, epoch)
                del it
                if stopped:
                    logger.info(f"time budget train.max_minutes={s.max_minutes} reached at step {self.global_step} "
                                f"of {self.total_steps} (epoch {epoch + 1}); finishing with an evaluation")
                    self._evaluate(logger, epoch)
                    self.save(elapsed())
                    break
                self.epoch += 1
                self.step_in_epoch = 0
                if self.epoch == s.epochs or (s.eval_every_epochs and self.epoch % s.eval_every_epochs == 0):
                    self._evaluate(logger, epoch)
                self.save(elapsed())
            model_path = self._write_final(elapsed())
        finally:
            logger.close()
        epochs_done = self.epoch + self.step_in_epoch / self.steps_per_epoch
        return TrainResult(self.run_dir, self.global_step, epochs_done, elapsed() / 60.0, stopped,
                           dict(self.last_eval), model_path)

    def _write_final(self, elapsed: float) -> Path | None:
        """``model.pt``: the inference weights (EMA when enabled) with the run's summary."""
        path = self.run_dir / "model.pt"
        if self.dist.is_main:
            payload = {"format": "yopo-model", "version": 1, "model": self.eval_model().state_dict(),
                       "ema": self.ema is not None, "global_step": self.global_step,
                       "epochs_done": self.epoch + self.step_in_epoch / self.steps_per_epoch,
                       "minutes": elapsed / 60.0, "last_eval": dict(self.last_eval), "extra": self.extra_state}
            ckpt_mod.save_checkpoint(path, payload)
            write_json_atomic(self.run_dir / "train_summary.json", {
                "global_step": self.global_step, "total_steps": self.total_steps,
                "epochs_done": payload["epochs_done"], "minutes": round(elapsed / 60.0, 3),
                "stopped_by_time_budget": self.global_step < self.total_steps,
                "batch": {"global": self.s.global_batch_size, "per_gpu": self.s.batch_size_per_gpu,
                          "world_size": self.dist.world_size, "accumulation": self.accum},
                "settings": self.s.to_dict(), "last_eval": self.last_eval})
        barrier()
        return path


# --------------------------------------------------------------------------- one stage from params


def pick_device(requested: str | None, dist_info: DistInfo) -> torch.device:
    """``cuda:LOCAL_RANK`` when CUDA is available (or requested), else CPU."""
    if requested in (None, "auto"):
        requested = "cuda" if torch.cuda.is_available() else "cpu"
    if requested.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {requested}: CUDA is not available on this machine")
        return torch.device("cuda", dist_info.local_rank if requested == "cuda" else torch.device(requested).index)
    return torch.device(requested)


def load_init_weights(model: nn.Module, path: str | Path) -> None:
    """Load an init file (``yopo init`` output, a joint ``model.pt``, a training checkpoint) strictly;
    a mismatch raises :class:`CheckpointError` listing the first missing / unexpected / reshaped keys."""
    sd = ckpt_mod.model_state_from_file(path)
    own = model.state_dict()
    missing = [k for k in own if k not in sd]
    unexpected = [k for k in sd if k not in own]
    reshaped = [f"{k} {tuple(sd[k].shape)} vs {tuple(v.shape)}" for k, v in own.items() if k in sd and sd[k].shape != v.shape]
    if missing or unexpected or reshaped:
        def head(xs: list[str]) -> str:
            return ", ".join(xs[:5]) + (f" (+{len(xs) - 5} more)" if len(xs) > 5 else "")
        raise CheckpointError(
            f"{path}: does not fit the model built from params (missing {len(missing)}: {head(missing)}; "
            f"unexpected {len(unexpected)}: {head(unexpected)}; shape mismatch {len(reshaped)}: {head(reshaped)}). "
            "Build the init file with `python -m yopo init` for the same variant")
    model.load_state_dict(sd)


def run_training(params: Mapping[str, Any], train_index: Sequence[str], out: str | Path,
                 val_index: str | None = None, init: str | Path | None = None, resume: bool = False,
                 finetune: bool = False, device: str | None = None, log_stream: Any = None,
                 restart_if_changed: bool = False) -> TrainResult:
    """Train one stage from validated params (the body of ``python -m yopo train``).

    Args:
        params: from :func:`yopo.config.load_params` (variant applied).
        train_index: index folders (or dataset names under ``results/index``) joined for training.
        out: the run folder.
        val_index: held-out index folder evaluated every ``train.eval_every_epochs`` epochs.
        init: initial weights (``yopo init`` output or, for RFT, the joint stage's ``model.pt``).
        resume: continue from ``<out>/checkpoints/last.pt`` when it exists (else start fresh).
            Without it an existing checkpoint is an error, so a run is never overwritten by accident.
            A checkpoint written with other params (:func:`yopo.train.checkpoint.params_differences`)
            is refused, naming the keys, unless ``restart_if_changed``.
        restart_if_changed: with ``resume``, move a checkpoint of other params (and the rest of the
            folder) to ``<out>/superseded/<UTC time>/`` and train from the start (the Snakemake rules
            pass it: a params.yaml edit re-runs the job, which must then train the edited configuration).
        finetune: use ``finetune.*`` (epochs, lr, lr_drop_epochs) instead of ``train.*`` (RFT).
    """
    from ..categories import CATEGORY_SETS
    from ..data.dataset import build_dataset, collate_fn
    from ..model.yopo import build_model
    from .distributed import init_distributed
    from .losses import build_criterion

    out = Path(out)
    dist_info = init_distributed("cuda" if (device or "auto").startswith("cuda") or
                                 (device in (None, "auto") and torch.cuda.is_available()) else "cpu")
    dev = pick_device(device, dist_info)
    settings = settings_from_params(params, finetune=finetune)
    last = ckpt_mod.last_checkpoint(out)
    if last is not None and not resume:
        raise CheckpointError(f"{out}: holds a checkpoint ({last}); pass --resume to continue it, "
                              "or choose another --out")
    params_json = json.dumps({k: v for k, v in params.items() if not k.startswith("_")}, default=str)
    last_ck = None
    if last is not None:
        # read once here (the params check must come before the init weights are loaded) and handed to load()
        last_ck = ckpt_mod.load_checkpoint(last)
        diff = ckpt_mod.resume_params_differences(last_ck.get("extra") or {},
                                                  {"params_json": params_json, "finetune": finetune})
        if diff and restart_if_changed:
            barrier()  # every rank has read the checkpoint before it moves
            if dist_info.is_main:
                stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
                moved = ckpt_mod.set_aside(out, stamp)
                print(f"{out}: its run had other params ({', '.join(k for k, _, _ in diff[:8])}"
                      f"{', ...' if len(diff) > 8 else ''}); moved it to {moved} and training from the start",
                      file=log_stream, flush=True)
            barrier()
            last, last_ck = None, None
        elif diff:
            raise ckpt_mod.params_changed_error(last, diff)
    if finetune and init is None and last is None:
        raise ConfigError("--finetune needs --init (the joint stage's model.pt)")
    train_set = build_dataset(list(train_index), dict(params), train=True)
    cats = CATEGORY_SETS[train_set.category_set]
    seed_everything(settings.seed)  # identical initial weights on every rank
    model = build_model(params, cats.num_classes).to(dev)
    if init is not None and last is None:
        load_init_weights(model, init)
    criterion = build_criterion(params, cats.num_classes).to(dev)
    eval_fn = None
    if val_index:
        ev = params.get("evaluation", {})
        val_set = build_dataset(val_index, dict(params), train=False)
        eval_fn = HeldOutEvaluator(val_set, collate_fn, dev, protocol=ev.get("protocol", "nocs"),
                                   options=PostprocessOptions.from_params(ev),
                                   max_images=params["train"].get("eval_max_images"),
                                   batch_size=settings.batch_size_per_gpu)
    extra = {"variant": params.get("_variant", "base"), "finetune": bool(finetune),
             "train_index": [str(p) for p in train_index], "val_index": str(val_index) if val_index else None,
             "init": str(init) if init else None, "num_classes": cats.num_classes, "category_set": cats.name,
             "params_json": params_json}
    trainer = Trainer(model, YopoStep(criterion, dev), train_set, collate_fn, settings, out, dev, dist_info,
                      eval_fn=eval_fn, extra_state=extra, log_stream=log_stream)
    if last is not None:
        trainer.load(last, checkpoint=last_ck)
    if dist_info.is_main:
        n_params = sum(p.numel() for p in model.parameters())
        trainer_log = log_stream
        print(f"model: {params['model']['backbone']} backbone, {n_params / 1e6:.2f} M parameters, "
              f"{cats.num_classes} classes; {len(train_set)} training images from {', '.join(map(str, train_index))}",
              file=trainer_log, flush=True)
    return trainer.fit()
