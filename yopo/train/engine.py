"""The training loop (:class:`Trainer`): gradient accumulation, clipping, AMP, EMA, DDP, the
schedules, periodic checkpoints and held-out evaluation, the time budget, and the guard rails.

Paper (Implementation Details) and DINO (``config/DINO/DINO_4scale.py``): gradient-norm clipping
at 0.1, 12 epochs, global batch 16. The knobs are :class:`yopo.train.settings.TrainSettings`; the
optimizer and EMA come from :mod:`yopo.train.optim`, the learning-rate and pose-loss schedules
from :mod:`yopo.train.schedule`. A stage built from params is :func:`yopo.train.stage.run_training`.

The model-specific part of a step is a callable ``step_fn(model, batch) -> (total, terms)``
(:class:`yopo.train.step.YopoStep` for the real model); the loop itself does not know about
poses, which keeps it testable with tiny stand-ins.
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import torch
from torch import nn
from torch.utils.data import DataLoader, Dataset

from ..io import ConfigError, DataError, YopoError, clean_stale_temps, copy_file_atomic, read_json, write_json_atomic
from . import checkpoint as ckpt_mod
from .checkpoint import CheckpointError, capture_rng_state, restore_rng_state, unwrap_model
from .distributed import (DistInfo, ResumableDistributedSampler, SeededSampleDataset, all_reduce_sum, any_rank, max_over_ranks,
                          barrier, is_dist)
from .logging import TrainLogger, defined_or_none
from .optim import ModelEMA, build_adamw, build_param_groups
from .schedule import LRSchedule, pose_loss_factor
from .settings import TrainSettings, derive_accumulation

__all__ = ["Trainer", "TrainResult", "NonFiniteLossError", "TrainingOOMError", "seed_everything"]

StepFn = Callable[[nn.Module, Any], "tuple[torch.Tensor, dict[str, torch.Tensor]]"]
EvalFn = Callable[[nn.Module, int, int], Mapping[str, float]]


class NonFiniteLossError(YopoError):
    """A loss term (or the gradient norm) became NaN/inf; the last good checkpoint is kept."""


class TrainingOOMError(YopoError):
    """The accelerator ran out of memory; the message says how to fit the batch."""


def seed_everything(seed: int) -> None:
    """Seed python's, numpy's and torch's (CPU and CUDA) global RNGs."""
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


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


def cpu_has_native_bf16() -> bool:
    """Whether this CPU multiplies bf16 matrices natively (AVX512-BF16 or AMX tiles).

    Elsewhere oneDNN emulates bf16, and a bf16 autocast step of ``tiny`` took 7x the float32 step
    (oneDNN held to AVX2 on a Zen 5 host, ``ONEDNN_MAX_CPU_ISA=AVX2``)."""
    checks = [getattr(torch.cpu, name, None) for name in ("_is_avx512_bf16_supported", "_is_amx_tile_supported")]
    return any(bool(check()) for check in checks if check is not None)


def _autocast(device: torch.device, enabled: bool, dtype: str) -> contextlib.AbstractContextManager:
    if enabled:
        return torch.autocast(device.type, dtype=getattr(torch, dtype))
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
        self.use_amp = bool(settings.amp and self.device.type == "cuda") or self._cpu_autocast(settings)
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
                                     settings.lr, settings.weight_decay, settings.optimizer_impl, settings.adam_betas)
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
        self.drops_applied = 0  # lr drops the run has passed (train.ema.load_at_drop acts once per drop)
        self.epoch = 0
        self.step_in_epoch = 0
        self.elapsed_before = 0.0
        self.last_eval: dict[str, Any] = {}
        self._evaluated_at = -1  # the global step of the last held-out evaluation (-1: none yet)
        # (global_step, _evaluated_at) of the checkpoint load() read from this run's folder under the
        # same params (None: fresh, a branch, or other free params): while the state is still that one
        # (nothing trained or evaluated since), last.pt and model.pt need not be written again
        self._loaded_state: tuple[int, int] | None = None
        self.eval_seconds = self.eval_cpu_seconds = self.cpu_before = 0.0
        self._resume_rng: dict[str, Any] | None = None
        self._start_word = "resuming"  # the first log line's word for a loaded run ("continuing the branch")
        self.schedule.apply(self.optimizer, 0)

    def _cpu_autocast(self, settings: TrainSettings) -> bool:
        """Whether the CPU step runs in bf16 autocast (``train.amp_cpu``: false | true | auto)."""
        if self.device.type != "cpu" or settings.amp_cpu is False:
            return False
        if settings.amp_cpu not in (True, "auto"):
            raise ConfigError(f"train.amp_cpu: {settings.amp_cpu!r} is not allowed; allowed values: false, true, 'auto'")
        if settings.amp_dtype != "bfloat16":
            # CPU autocast runs without a gradient scaler here, which float16's narrow range needs
            raise ConfigError(f"train.amp_cpu: {settings.amp_cpu!r} needs train.amp_dtype: bfloat16, "
                              f"got {settings.amp_dtype!r}")
        native = cpu_has_native_bf16()
        if settings.amp_cpu == "auto":
            return native
        if not native and self.dist.is_main:
            print("warning: train.amp_cpu: true on a CPU without native bf16 (AVX512-BF16 or AMX): the bf16 "
                  "matrix products are emulated, and a step can be several times slower than in float32 "
                  "(train.amp_cpu: auto turns it on only where it pays)", file=self.log_stream or sys.stdout, flush=True)
        return True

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
                         "drops_applied": self.drops_applied,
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
            if self.global_step in self.s.keep_checkpoint_steps:
                copy_file_atomic(self.checkpoint_path, ckpt_mod.step_checkpoint_path(self.run_dir, self.global_step))
        barrier()

    def load(self, path: str | Path, checkpoint: Mapping[str, Any] | None = None, branch: bool = False) -> None:
        """Restore a checkpoint written by :meth:`save` (call before :meth:`fit`); ``checkpoint`` is
        its content when the caller has already loaded it. ``branch``: the checkpoint is another run's
        and this run may have other params (a paired ablation from that step).

        Refused (:class:`CheckpointError`), for a branch too: another ``train.global_batch_size``,
        ``epochs``, ``lr``, ``lr_backbone``, ``lr_schedule``, ``lr_drop_epochs`` or ``seed``; without
        ``branch`` also any other change of the run's params. A branch may change the other schedule
        settings on purpose (e.g. ``train.lr_gamma`` at the drop as a paired ablation), and also
        ``warmup_steps``, ``min_lr_ratio``, ``budget_schedule``, the pose-loss schedule
        (``pose_loss_*``) or, with another training set, the steps per epoch: each of these whose
        value differs from the checkpoint's is named in one warning line."""
        # this run's leftovers only, and only those of dead writers: a branch's checkpoint lies in
        # another run's folder, and a second process writing here would lose its unfinished file
        clean_stale_temps(self.checkpoint_path.parent, recursive=False)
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
        if not branch:  # a branch's changed params are its point (run_training prints them)
            diff = ckpt_mod.resume_params_differences(ck.get("extra") or {}, self.extra_state)
            if diff:
                raise ckpt_mod.params_changed_error(path, diff)
        changed = self._schedule_differences(ck)
        if changed and self.dist.is_main:
            print(f"warning: {path}: schedule settings differ from the checkpoint's (saved -> now): "
                  + ", ".join(f"{k} {a!r} -> {b!r}" for k, a, b in changed), file=self.log_stream or sys.stdout,
                  flush=True)
        unwrap_model(self.model).load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.scaler.load_state_dict(ck["scaler"])
        if self.ema is not None and ck.get("ema") is not None:
            self.ema.load_state_dict(ck["ema"])
        prog = ck["progress"]
        self.global_step = int(prog["global_step"])
        self.epoch = int(prog["epoch"])
        self.step_in_epoch = int(prog["step_in_epoch"])
        # checkpoints from before the key: the drops of the last step taken (exact for the step schedule)
        self.drops_applied = int(prog.get("drops_applied", self.schedule.drops_passed(self.global_step - 1)
                                          if self.global_step else 0))
        self.elapsed_before = float(prog.get("elapsed_seconds", 0.0))
        self.cpu_before = float(prog.get("cpu_seconds", 0.0))
        self.last_eval = dict(ck.get("last_eval") or {})
        # a resumed budget-stopped run stops before its first step: it must not evaluate that step again
        self._evaluated_at = int(self.last_eval.get("step", -1))
        # a branch's checkpoint lies in another run's folder, so this run still writes its own files;
        # so does a resume under other free params (RESUME_FREE_PARAMS), whose files record them
        same = not branch and ck.get("extra") == self.extra_state and ck.get("settings") == self.s.to_dict()
        self._loaded_state = (self.global_step, self._evaluated_at) if same else None
        rngs = ck["rng"]
        if len(rngs) == self.dist.world_size:
            self._resume_rng = rngs[self.dist.rank]
        else:  # a different world size: data order is still exact (global positions), model RNG is not
            self._resume_rng = None
            torch.manual_seed(self.s.seed + 1000003 * self.global_step + self.dist.rank)
        self.schedule.apply(self.optimizer, self.global_step)
        self._start_word = "continuing the branch" if branch else "resuming"

    # scheduler state key -> the setting it comes from (for the warning of load())
    _SCHEDULER_KEYS = {"kind": "train.lr_schedule", "steps_per_epoch": "steps_per_epoch (training set / global batch)",
                       "total_steps": "total_steps", "drop_epochs": "train.lr_drop_epochs", "gamma": "train.lr_gamma",
                       "warmup_steps": "train.warmup_steps", "min_lr_ratio": "train.min_lr_ratio"}
    _SCHEDULE_SETTINGS = ("budget_schedule", "pose_loss_warmup_steps", "pose_loss_warmup_start",
                          "pose_loss_scale_before_drop")

    def _schedule_differences(self, ck: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
        """``(setting, saved, now)`` for each lr-schedule (the saved scheduler state against this
        run's) and budget / pose-loss schedule setting whose value differs from the checkpoint's."""
        out = []
        saved, now = ck.get("scheduler") or {}, self.schedule.state_dict()
        for key, name in self._SCHEDULER_KEYS.items():
            if key in saved and saved[key] != now[key]:
                out.append((name, saved[key], now[key]))
        saved_settings, now_settings = ck.get("settings") or {}, self.s.to_dict()
        for key in self._SCHEDULE_SETTINGS:
            if key in saved_settings and saved_settings[key] != now_settings[key]:
                out.append((f"train.{key}", saved_settings[key], now_settings[key]))
        return out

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
        where = "GPU" if self.device.type == "cuda" else self.device.type.upper()
        head = (f"out of {where} memory at step {self.global_step + 1} with train.batch_size_per_gpu={b} "
                f"(global batch {self.s.global_batch_size} = {b} x {w} GPU(s) x {a} accumulation step(s)). ")
        if b == 1:  # nothing left to move into accumulation
            return head + "train.batch_size_per_gpu is already 1: lower train.input_size or use a smaller backbone."
        half = b // 2
        return (head +
                f"Lower train.batch_size_per_gpu (e.g. to {half}) and keep train.global_batch_size="
                f"{self.s.global_batch_size}: gradient accumulation is derived and grows to "
                f"{self.s.global_batch_size // (half * w) if self.s.global_batch_size % (half * w) == 0 else '?'} steps, "
                "so each step still sees the same global batch; or lower train.input_size / use a smaller backbone.")

    def _micro_batch_weights(self, batches: list[Any]) -> list[float]:
        """The factor on each micro-batch's loss: ``step_fn.accumulation_weights`` where the step
        function normalises by something that varies between batches (YOPO's box count), else the
        mean (``1 / accumulation``). All micro-batches of the step are loaded first for it."""
        weigh = getattr(self.step_fn, "accumulation_weights", None)
        if self.accum == 1 or weigh is None:
            return [1.0 / self.accum] * self.accum
        return list(weigh(batches))

    def _train_step(self, it: Iterable, epoch: int, lr_dropped: bool) -> tuple[dict[str, float], float | None]:
        """One optimizer step; ``lr_dropped``: the schedule has had its first drop (pose_loss_scale_before_drop)."""
        self.model.train()
        if hasattr(self.step_fn, "pose_weight"):  # 1.0 at every step with the paper's settings (knobs 0, 0, 1)
            self.step_fn.pose_weight = pose_loss_factor(self.global_step, self.s.pose_loss_warmup_steps,
                                                        self.s.pose_loss_warmup_start,
                                                        self.s.pose_loss_scale_before_drop, lr_dropped)
        sums: dict[str, float] = {}
        batches = [next(it) for _ in range(self.accum)]  # type: ignore[call-overload]
        weights = self._micro_batch_weights(batches)
        for micro, (batch, weight) in enumerate(zip(batches, weights)):
            sync = (micro == self.accum - 1) or not self.dist.enabled
            ctx = contextlib.nullcontext() if sync else self.model.no_sync()  # type: ignore[operator]
            with ctx:
                with _autocast(self.device, self.use_amp, self.s.amp_dtype):
                    total, terms = self.step_fn(self.model, batch)
                self._check_finite(total, terms, epoch)
                self.scaler.scale(total * weight).backward()
            sums["loss"] = sums.get("loss", 0.0) + float(total.detach()) * weight
            keep = getattr(self.step_fn, "log_filter", None)
            for k, v in terms.items():
                if keep is None or keep(k):
                    sums[k] = sums.get(k, 0.0) + float(v.detach()) * weight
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
        scale = self.scaler.get_scale() if self.scaler.is_enabled() else None
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        # fp16's scaler skips the update of a step whose gradients overflowed and lowers its scale
        # (it only lowers it then); the EMA skips that step too, or it would count it and decay
        # towards weights the step never changed
        skipped = scale is not None and self.scaler.get_scale() < scale
        if self.ema is not None and not skipped:
            self.ema.update(self.model)
        return sums, gn

    def _at_lr_drop(self, logger: TrainLogger, drops: int) -> None:
        """Before the first step at a lower lr: with ``train.ema.load_at_drop`` the trained weights
        become the EMA's, so that the low-lr phase starts from the average (every rank holds the
        same average, so DDP replicas stay equal)."""
        self.drops_applied = drops
        if self.ema is not None and self.s.ema_load_at_drop:
            self.ema.copy_to(self.model)
            logger.info(f"lr drop {drops} before step {self.global_step + 1}: the trained weights are now the EMA's "
                        "(train.ema.load_at_drop)")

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
                # an undefined metric (NaN: no ground truth of a kind in the split) is None, which
                # the JSON summaries can hold, instead of an error that would stop the training
                metrics = {k: defined_or_none(v) for k, v in self.eval_fn(model, self.global_step, epoch).items()}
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
                + (f"; {self._start_word} at step {self.global_step} (epoch {self.epoch + 1}, step {self.step_in_epoch})"
                   if self.global_step else ""))
        if self._resume_rng is not None:
            restore_rng_state(self._resume_rng)
            self._resume_rng = None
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
                    drops = self.schedule.drops_passed(self.global_step, budget_progress)
                    if drops > self.drops_applied:
                        self._at_lr_drop(logger, drops)
                    lr_dropped = drops > 0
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
                    # evaluate before saving, so that a checkpoint at this step records its evaluation: a run
                    # killed after it and resumed then neither evaluates the step again nor logs it twice
                    if s.eval_every_steps and self.global_step % s.eval_every_steps == 0:
                        self._evaluate(logger, epoch)
                    if self.step_in_epoch < self.steps_per_epoch and (self.global_step % s.checkpoint_every_steps == 0
                                                                      or self.global_step in s.keep_checkpoint_steps):
                        self.save(elapsed())
                del it
                if stopped:
                    logger.info(f"time budget train.max_minutes={s.max_minutes} reached at step {self.global_step} "
                                f"of {self.total_steps} (epoch {epoch + 1}); finishing with an evaluation")
                    logger.flush_window()  # the steps since the last train.tsv row
                    self._evaluate(logger, epoch)  # not again when the step has its evaluation
                    # a resumed run that stopped at once keeps its checkpoint if that already records the
                    # budget as spent (a resume of it stops at once again); the values are the same on every rank
                    if ((self.global_step, self._evaluated_at) != self._loaded_state
                            or self.elapsed_before <= 60.0 * s.max_minutes):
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

    def _final_is_current(self) -> bool:
        """A resumed run that neither trained nor evaluated, whose ``model.pt`` an earlier process
        already wrote at this step (``train_summary.json``, written after it, says so)."""
        if (self.global_step, self._evaluated_at) != self._loaded_state or not (self.run_dir / "model.pt").is_file():
            return False
        try:
            summary = read_json(self.run_dir / "train_summary.json")
        except DataError:  # missing or torn by hand: write it again
            return False
        return (summary.get("global_step") == self.global_step
                and (summary.get("last_eval") or {}).get("step") == self.last_eval.get("step"))

    def _write_final(self, elapsed: float) -> Path | None:
        """``model.pt``: the inference weights (EMA when enabled) with the run's summary (kept as it is
        when :meth:`_final_is_current`)."""
        path = self.run_dir / "model.pt"
        if self.dist.is_main and not self._final_is_current():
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
