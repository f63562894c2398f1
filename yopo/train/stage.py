"""One training stage from params (the body of ``python -m yopo train``): the device, the data, the
model and its init weights, the criterion, the held-out evaluator, resume or restart, then
:meth:`yopo.train.engine.Trainer.fit`.

Paper (Experimental Settings): joint training on CAMERA25 + REAL275 for 12 epochs; RFT fine-tunes
the joint model on REAL275 for 12 more epochs (``finetune.*``, ``--finetune``); HouseCat6D uses lr
2e-4 (the ``housecat6d`` variant).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch
from torch import nn

from ..io import ConfigError, copy_file_atomic, resolve_device, safe_torch_load
from . import checkpoint as ckpt_mod
from .checkpoint import CheckpointError
from .distributed import DistInfo, barrier
from .engine import Trainer, TrainResult, seed_everything
from .held_out import held_out_evaluator
from .settings import settings_from_params
from .step import YopoStep

__all__ = ["pick_device", "load_init_weights", "init_fit", "run_training"]


def pick_device(requested: str | None, dist_info: DistInfo) -> torch.device:
    """``cuda:LOCAL_RANK`` when CUDA is available (or requested), else CPU (:func:`yopo.io.resolve_device`).

    An explicit ``cuda:N`` is a single process's choice: in a job of several processes every rank
    would take GPU N (NCCL then fails or hangs), so it is a :class:`ConfigError` there."""
    dev = resolve_device(requested)
    if dev.type == "cuda" and dev.index is not None and dist_info.enabled:
        raise ConfigError(f"--device {requested}: a job of {dist_info.world_size} processes would put every "
                          f"rank on GPU {dev.index}; use --device cuda (rank r takes cuda:LOCAL_RANK) and "
                          "CUDA_VISIBLE_DEVICES to choose the GPUs")
    if dev.type == "cuda":
        return torch.device("cuda", dist_info.local_rank if dev.index is None else dev.index)
    return dev


# YOPO's own heads: no COCO-DINO checkpoint holds them, so a `yopo init` file carries them at
# a random initialisation. An ablation of their inputs or outputs (box conditioning, class-wise
# rotation and size) changes their shapes, not what the init file holds for the detector.
POSE_HEAD_MODULES = ("pose_head", "interm_pose_head")


def load_init_weights(model: nn.Module, path: str | Path) -> list[str]:
    """Load an init file (``yopo init`` output, a joint ``model.pt``, a training checkpoint) strictly,
    except that the pose-head tensors of a ``yopo init`` file that do not fit (or that it lacks)
    keep the model's own seeded initialisation: one init file per backbone serves every ablation
    of the pose head. Returns those keys. Any other mismatch raises :class:`CheckpointError`
    listing the first missing / unexpected / reshaped keys."""
    obj = safe_torch_load(path)
    sd = ckpt_mod.model_state_of(obj, path)
    meta = obj.get("meta") if isinstance(obj, dict) else None
    is_init_file = isinstance(meta, dict) and "source" in meta
    own = model.state_dict()
    kept, missing, unexpected, reshaped = init_fit({k: tuple(v.shape) for k, v in own.items()},
                                                   {k: tuple(v.shape) for k, v in sd.items()}, is_init_file)
    if missing or unexpected or reshaped:
        def head(xs: list[str]) -> str:
            return ", ".join(xs[:5]) + (f" (+{len(xs) - 5} more)" if len(xs) > 5 else "")
        raise CheckpointError(
            f"{path}: does not fit the model built from params (missing {len(missing)}: {head(missing)}; "
            f"unexpected {len(unexpected)}: {head(unexpected)}; shape mismatch {len(reshaped)}: {head(reshaped)}). "
            "Build the init file with `python -m yopo init` for the same variant")
    model.load_state_dict({k: v for k, v in sd.items() if k in own and k not in kept}, strict=False)
    return kept


def init_fit(own: Mapping[str, tuple[int, ...]], init: Mapping[str, tuple[int, ...]],
             is_init_file: bool) -> tuple[list[str], list[str], list[str], list[str]]:
    """How a model's tensors (``own``: key -> shape) meet an init file's (``init``), as lists of
    keys: (kept at the model's own initialisation, missing, unexpected, reshaped as
    ``"key (init shape) vs (own shape)"``). Only a ``yopo init`` file's pose-head tensors
    (:data:`POSE_HEAD_MODULES`) may be kept; the other three lists must be empty for a load."""
    def own_init_allowed(key: str) -> bool:
        return is_init_file and key.split(".", 1)[0] in POSE_HEAD_MODULES

    kept = [k for k, shape in own.items() if own_init_allowed(k) and init.get(k) != shape]
    missing = [k for k in own if k not in init and k not in kept]
    unexpected = [k for k in init if k not in own and not own_init_allowed(k)]
    reshaped = [f"{k} {init[k]} vs {shape}" for k, shape in own.items() if k in init and init[k] != shape and k not in kept]
    return kept, missing, unexpected, reshaped


def run_training(params: Mapping[str, Any], train_index: Sequence[str], out: str | Path,
                 val_index: str | None = None, init: str | Path | None = None, resume: bool = False,
                 finetune: bool = False, device: str | None = None, log_stream: Any = None,
                 restart_if_changed: bool = False, branch_from: str | Path | None = None) -> TrainResult:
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
        branch_from: start from another run's checkpoint (e.g. its ``checkpoints/step_<N>.pt``,
            ``train.keep_checkpoint_steps``) with these params, which may differ from that run's
            (the lr schedule's settings and the global batch may not): a paired ablation, both runs
            sharing every step up to the checkpoint. The source run's metrics up to that step are
            copied into ``out``. Ignored once ``out`` holds its own checkpoint (``resume`` continues it).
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
    branch_ck = None
    if branch_from is not None and last is None:
        branch_ck = ckpt_mod.load_checkpoint(branch_from)
        if dist_info.is_main:
            _copy_metrics(Path(branch_from).parent.parent, out)
            diff = ckpt_mod.resume_params_differences(branch_ck.get("extra") or {},
                                                      {"params_json": params_json, "finetune": finetune})
            shown = ckpt_mod.format_params_differences(diff) or "none"
            print(f"branching from {branch_from} at step {branch_ck['progress']['global_step']}; params changed: {shown}",
                  file=log_stream, flush=True)
        barrier()
    if finetune and init is None and last is None and branch_ck is None:
        raise ConfigError("--finetune needs --init (the joint stage's model.pt)")
    # a one-epoch stage (the demo's RFT) reads each image once: a decoded-image cache would only fill
    train_set = build_dataset(list(train_index), dict(params), train=True, cache=settings.epochs > 1)
    cats = CATEGORY_SETS[train_set.category_set]
    seed_everything(settings.seed)  # identical initial weights on every rank
    model = build_model(params, cats.num_classes).to(dev)
    if init is not None and last is None and branch_ck is None:
        kept = load_init_weights(model, init)
        if kept and dist_info.is_main:
            print(f"{init}: {len(kept)} pose-head tensors of other shapes in this variant keep their own "
                  f"initialisation ({', '.join(kept[:4])}{', ...' if len(kept) > 4 else ''})",
                  file=log_stream, flush=True)
    criterion = build_criterion(params, cats.num_classes).to(dev)
    eval_fn = held_out_evaluator(params, val_index, dev, settings.batch_size_per_gpu) if val_index else None
    extra = {"variant": params.get("_variant", "base"), "finetune": bool(finetune),
             "train_index": [str(p) for p in train_index], "val_index": str(val_index) if val_index else None,
             "init": str(init) if init else None, "num_classes": cats.num_classes, "category_set": cats.name,
             "params_json": params_json}
    trainer = Trainer(model, YopoStep(criterion, dev), train_set, collate_fn, settings, out, dev, dist_info,
                      eval_fn=eval_fn, extra_state=extra, log_stream=log_stream)
    if last is not None:
        trainer.load(last, checkpoint=last_ck)
    elif branch_ck is not None:
        trainer.load(branch_from, checkpoint=branch_ck, branch=True)  # type: ignore[arg-type]
    if dist_info.is_main:
        n_params = sum(p.numel() for p in model.parameters())
        trainer_log = log_stream
        print(f"model: {params['model']['backbone']} backbone, {n_params / 1e6:.2f} M parameters, "
              f"{cats.num_classes} classes; {len(train_set)} training images from {', '.join(map(str, train_index))}",
              file=trainer_log, flush=True)
    return trainer.fit()


def _copy_metrics(src_run: Path, out: Path) -> None:
    """The source run's metric tables, for a branched run (its logger drops the rows after the branch step)."""
    for name in ("train.tsv", "eval.tsv"):
        src = src_run / "metrics" / name
        if src.is_file():
            (out / "metrics").mkdir(parents=True, exist_ok=True)
            copy_file_atomic(src, out / "metrics" / name)
