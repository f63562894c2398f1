"""The knobs of one training stage: :class:`TrainSettings` from ``params['train']`` (``finetune.*``
applied for RFT), and the gradient accumulation that makes the global batch.

Global batch = ``batch_size_per_gpu`` x world size x accumulation steps; the accumulation is
derived (:func:`derive_accumulation`) and a global batch that is not a multiple of
``batch_size_per_gpu x world size`` is an error.
"""

from __future__ import annotations

import warnings

from dataclasses import asdict, dataclass
from typing import Any, Mapping, Sequence

from ..io import ConfigError

__all__ = ["TrainSettings", "settings_from_params", "derive_accumulation"]


@dataclass
class TrainSettings:
    """The knobs of one training stage (from ``params['train']``, ``finetune.*`` applied for RFT)."""

    epochs: int = 12
    lr: float = 1e-4
    lr_backbone: float = 1e-5
    weight_decay: float = 1e-4
    clip_max_norm: float = 0.1
    optimizer_impl: str = "auto"            # AdamW kernel: auto | fused | foreach | for_loop (see build_adamw)
    adam_betas: tuple[float, float] = (0.9, 0.999)  # AdamW's moment decays (PyTorch's and DINO's default)
    lr_schedule: str = "step"               # step (DINO) | cosine | wsd
    lr_drop_epochs: Sequence[int] = (11,)
    lr_gamma: float = 0.1
    warmup_steps: int = 0
    min_lr_ratio: float = 0.0               # cosine / wsd final lr as a fraction of the base lr
    global_batch_size: int = 16
    batch_size_per_gpu: int = 4
    amp: bool = True
    amp_dtype: str = "bfloat16"
    amp_cpu: bool | str = False             # bf16 autocast on CPU too: false | true | "auto" (where the CPU has native bf16)
    seed: int = 42
    num_workers: int = 2
    ema_enabled: bool = False
    ema_decay: float = 0.9997
    ema_load_at_drop: bool = False          # copy the EMA weights into the trained model at each lr drop
    checkpoint_every_steps: int = 500
    keep_checkpoint_steps: Sequence[int] = ()  # also keep these steps' checkpoints as checkpoints/step_<N>.pt
    log_every_steps: int = 20
    eval_every_epochs: int = 1              # 0: only after the last epoch
    eval_every_steps: int = 0               # also every N optimizer steps (0: off); for learning curves
    max_minutes: float | None = None        # training wall-clock budget (CPU demo; evaluation excluded); None: no limit
    budget_schedule: bool = False           # the lr schedule also advances with the time budget (see LRSchedule.factor)
    pose_loss_warmup_steps: int = 0         # pose loss weights ramp linearly from 0 to 1 over these steps (0: off)
    pose_loss_warmup_start: int = 0         # ... after this many detection-only steps (pose weights 0 until then)
    pose_loss_scale_before_drop: float = 1.0  # pose weights x this until the first lr drop (step / wsd, a drop epoch < epochs)
    find_unused_parameters: bool = False
    dvclive: bool = False

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["lr_drop_epochs"] = list(self.lr_drop_epochs)
        d["adam_betas"] = list(self.adam_betas)
        d["keep_checkpoint_steps"] = list(self.keep_checkpoint_steps)
        return d


def settings_from_params(params: Mapping[str, Any], finetune: bool = False) -> TrainSettings:
    """Build :class:`TrainSettings` from validated params; ``finetune`` applies ``finetune.*`` (RFT)."""
    tr = params["train"]
    ema = tr.get("ema", {}) or {}
    s = TrainSettings(
        epochs=tr["epochs"], lr=tr["lr"], lr_backbone=tr["lr_backbone"], weight_decay=tr["weight_decay"],
        clip_max_norm=tr["clip_max_norm"], optimizer_impl=tr.get("optimizer_impl", "auto"),
        adam_betas=tuple(float(b) for b in tr.get("adam_betas", (0.9, 0.999))),
        lr_schedule=tr.get("lr_schedule", "step"),
        lr_drop_epochs=tuple(tr["lr_drop_epochs"]), lr_gamma=tr["lr_gamma"], warmup_steps=tr.get("warmup_steps", 0),
        min_lr_ratio=tr.get("min_lr_ratio", 0.0),
        global_batch_size=tr["global_batch_size"], batch_size_per_gpu=tr["batch_size_per_gpu"], amp=tr["amp"],
        amp_dtype=tr.get("amp_dtype", "bfloat16"), amp_cpu=tr.get("amp_cpu", False), seed=int(params.get("seed", 42)),
        num_workers=int(params.get("data", {}).get("loader", {}).get("num_workers", 2)),
        ema_enabled=bool(ema.get("enabled", False)), ema_decay=float(ema.get("decay", 0.9997)),
        ema_load_at_drop=bool(ema.get("load_at_drop", False)),
        checkpoint_every_steps=tr["checkpoint_every_steps"], log_every_steps=tr["log_every_steps"],
        keep_checkpoint_steps=tuple(int(k) for k in tr.get("keep_checkpoint_steps", ())),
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
    cache_gb = float(params.get("data", {}).get("loader", {}).get("cache_gb", 0.0))
    if cache_gb > 0 and s.num_workers > 0:
        raise ConfigError(f"data.loader.cache_gb={cache_gb} needs data.loader.num_workers: 0 (it is "
                          f"{s.num_workers}): each loader worker would fill its own copy and lose it at the end of "
                          "every epoch")
    if s.ema_load_at_drop and not s.ema_enabled:
        raise ConfigError("train.ema.load_at_drop: true needs train.ema.enabled: true (there is no average to load)")
    if s.pose_loss_scale_before_drop != 1.0 and s.lr_schedule == "cosine":
        raise ConfigError(f"train.pose_loss_scale_before_drop={s.pose_loss_scale_before_drop}: it applies until the "
                          f"first lr drop, which train.lr_schedule={s.lr_schedule!r} does not have; use "
                          "lr_schedule: step or wsd, or set it to 1.0")
    if s.pose_loss_scale_before_drop != 1.0 and not any(int(e) < s.epochs for e in s.lr_drop_epochs):
        # Well defined (the scale then holds for the whole run) and handy for short trial runs of a
        # variant, so a warning, not an error: but it is rarely what a variant with a scale meant.
        warnings.warn(f"train.pose_loss_scale_before_drop={s.pose_loss_scale_before_drop} applies until the first "
                      f"lr drop, and train.lr_drop_epochs={list(s.lr_drop_epochs)} has none below "
                      f"train.epochs={s.epochs} (train.lr_schedule={s.lr_schedule!r}): the pose loss weights stay "
                      f"x{s.pose_loss_scale_before_drop} for the whole run (set it to 1.0 for full weight)",
                      UserWarning, stacklevel=2)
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
