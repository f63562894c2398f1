"""Atomic, resumable training checkpoints.

A training checkpoint (``<run>/checkpoints/last.pt``) holds everything needed to continue a
run exactly where it stopped: model, optimizer, learning-rate schedule, gradient scaler, EMA,
the RNG states of python / numpy / torch / CUDA (per rank), the sampler position and the step
counters. It contains only tensors and builtin containers/scalars, so it loads with
``torch.load(weights_only=True)`` (:func:`yopo.io.safe_torch_load`): a checkpoint from
elsewhere cannot run code.

Writes go to a temporary file in the same folder, are fsynced and then renamed over the old
file (:func:`yopo.io.atomic_write`). A crash, a ``SIGKILL`` or a full disk during the write
leaves the previous checkpoint untouched and no partial file under the final name.
"""

from __future__ import annotations

import errno
import json
import random
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from ..config import RESUME_FREE_PARAMS
from ..io import DataError, YopoError, atomic_write, safe_torch_load

CHECKPOINT_FORMAT = "yopo-train-checkpoint"
CHECKPOINT_VERSION = 1
LAST_NAME = "last.pt"


class CheckpointError(YopoError):
    """A checkpoint could not be written or does not fit the current run."""


# --------------------------------------------------------------------------- RNG states


def capture_rng_state() -> dict[str, Any]:
    """The global RNG states of this process as tensors and builtins (weights_only-safe)."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state: dict[str, Any] = {
        "python": {"version": int(version), "internal": list(internal), "gauss": gauss},
        "numpy": {"kind": str(kind), "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
                  "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)},
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }
    return state


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state`."""
    py = state["python"]
    random.setstate((py["version"], tuple(py["internal"]), py["gauss"]))
    npst = state["numpy"]
    np.random.set_state((npst["kind"], npst["keys"].numpy().astype(np.uint32), npst["pos"],
                         npst["has_gauss"], npst["cached"]))
    torch.set_rng_state(state["torch"])
    cuda = state.get("cuda") or []
    if cuda and torch.cuda.is_available() and len(cuda) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(cuda)


# --------------------------------------------------------------------------- write / read


def save_checkpoint(path: str | Path, state: Mapping[str, Any]) -> Path:
    """Write ``state`` to ``path`` atomically (temporary file, fsync, rename).

    Raises :class:`CheckpointError` naming the path when the write fails (e.g. disk full);
    the previous file at ``path`` is then still the previous, complete checkpoint.
    """
    path = Path(path)
    payload = dict(state)
    payload.setdefault("format", CHECKPOINT_FORMAT)
    payload.setdefault("version", CHECKPOINT_VERSION)
    try:
        with atomic_write(path, "wb") as fh:
            torch.save(payload, fh)
    except OSError as exc:
        why = "disk full" if exc.errno in (errno.ENOSPC, errno.EDQUOT) else exc.strerror or str(exc)
        kept = f"the previous checkpoint {path} is intact" if path.exists() else "no earlier checkpoint exists"
        raise CheckpointError(f"{path}: could not write checkpoint ({why}); {kept}") from exc
    return path


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load a training checkpoint safely (weights_only) and check its format marker."""
    ckpt = safe_torch_load(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise DataError(f"{path}: not a YOPO training checkpoint (missing format={CHECKPOINT_FORMAT!r})")
    if int(ckpt.get("version", 0)) > CHECKPOINT_VERSION:
        raise DataError(f"{path}: checkpoint version {ckpt['version']} is newer than this code ({CHECKPOINT_VERSION})")
    return ckpt


def step_checkpoint_path(run_dir: str | Path, step: int) -> Path:
    """``<run>/checkpoints/step_<N>.pt``: the kept copy of step N's checkpoint (``train.keep_checkpoint_steps``)."""
    return Path(run_dir) / "checkpoints" / f"step_{int(step)}.pt"


def last_checkpoint(run_dir: str | Path) -> Path | None:
    """``<run>/checkpoints/last.pt`` if it exists."""
    p = Path(run_dir) / "checkpoints" / LAST_NAME
    return p if p.is_file() else None


def model_state_from_file(path: str | Path) -> dict[str, torch.Tensor]:
    """The model weights of a file that is a training checkpoint, a final ``model.pt``,
    an official DINO checkpoint (``{'model': ...}``) or a bare state dict."""
    return model_state_of(safe_torch_load(path), path)


def inference_state_of(obj: Any, path: str | Path) -> dict[str, torch.Tensor]:
    """The weights to predict with from an object loaded from ``path``: a training checkpoint's
    EMA weights when its run kept an EMA (the weights ``model.pt`` and the held-out evaluation
    use), else :func:`model_state_of`."""
    ema = obj.get("ema") if isinstance(obj, dict) else None
    if isinstance(ema, dict) and isinstance(ema.get("module"), dict):
        return ema["module"]
    return model_state_of(obj, path)


def model_state_of(obj: Any, path: str | Path) -> dict[str, torch.Tensor]:
    """:func:`model_state_from_file` of an object already loaded from ``path``."""
    if isinstance(obj, dict):
        for key in ("model", "state_dict"):
            if key in obj and isinstance(obj[key], dict):
                return obj[key]
        if obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
            return obj
    raise DataError(f"{path}: no model state dict found (expected a 'model' entry or a bare state dict)")


def _flatten(tree: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(tree, Mapping):
        return {prefix: tree}
    out: dict[str, Any] = {}
    for k, v in tree.items():
        out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    return out


def params_differences(saved: Mapping[str, Any], now: Mapping[str, Any], free: tuple[str, ...] = RESUME_FREE_PARAMS,
                       skip_sections: tuple[str, ...] = ()) -> list[tuple[str, Any, Any]]:
    """The params that differ between a checkpoint's run and the current one, as (dotted key, saved, now).

    Keys under a ``free`` prefix (:data:`RESUME_FREE_PARAMS`) or a ``skip_sections`` top-level section
    (``finetune`` for a joint stage, which does not read it), and private keys (``_variant``), are ignored.
    A key present on one side only counts as a difference (value ``None`` on the other).
    """
    def relevant(key: str) -> bool:
        top = key.split(".", 1)[0]
        if top.startswith("_") or top in skip_sections:
            return False
        return not any(key == f or key.startswith(f + ".") for f in free)

    a = {k: v for k, v in _flatten(saved).items() if relevant(k)}
    b = {k: v for k, v in _flatten(now).items() if relevant(k)}
    return [(k, a.get(k), b.get(k)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def resume_params_differences(saved_extra: Mapping[str, Any], now_extra: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """:func:`params_differences` of two runs' ``extra`` states (their ``params_json``; ``finetune`` says
    the stage, and a joint stage ignores ``finetune.*``).  Empty when either side records no params."""
    saved_json, now_json = saved_extra.get("params_json"), now_extra.get("params_json")
    if not saved_json or not now_json:
        return []
    skip = () if now_extra.get("finetune") else ("finetune",)
    return params_differences(json.loads(saved_json), json.loads(now_json), skip_sections=skip)


def format_params_differences(diff: list[tuple[str, Any, Any]], limit: int | None = None) -> str:
    """``key: old -> new`` for each difference (the first ``limit`` of them, then ``...``)."""
    shown = diff if limit is None else diff[:limit]
    return "; ".join(f"{k}: {a!r} -> {b!r}" for k, a, b in shown) + ("; ..." if len(diff) > len(shown) else "")


def params_changed_error(path: str | Path, diff: list[tuple[str, Any, Any]]) -> CheckpointError:
    """The error of a resume refused for changed params, naming up to 8 of them with both values."""
    shown = format_params_differences(diff, limit=8)
    return CheckpointError(
        f"{path}: the interrupted run had other params ({len(diff)} differ: {shown}); resume with its "
        "params, or pass --restart-if-changed to set the old run aside and train from the start")


def set_aside(run_dir: str | Path, stamp: str) -> Path:
    """Move everything in ``run_dir`` (checkpoints, metrics, weights) to ``run_dir/superseded/<stamp>/``.

    Used when a resumed run folder turns out to hold another configuration's run: it is kept, not
    deleted, and the new run starts from an empty folder. A stamp already taken (two set-asides
    within the stamp's one-second resolution) gets a suffix: ``<stamp>-1``, ``<stamp>-2``, ...
    """
    run_dir = Path(run_dir)
    (run_dir / "superseded").mkdir(parents=True, exist_ok=True)
    dest, n = run_dir / "superseded" / stamp, 0
    while True:
        try:
            dest.mkdir(exist_ok=False)
            break
        except FileExistsError:
            n += 1
            dest = run_dir / "superseded" / f"{stamp}-{n}"
    for entry in sorted(run_dir.iterdir()):
        if entry.name != "superseded":
            entry.rename(dest / entry.name)
    return dest


def unwrap_model(model: torch.nn.Module) -> torch.nn.Module:
    """The module inside a DistributedDataParallel / DataParallel wrapper."""
    return getattr(model, "module", model)
