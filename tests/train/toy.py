"""A tiny stand-in for the YOPO model, dataset and criterion, to test the training loop fast.

The model has a ``backbone`` (its own learning rate), draws random noise in its forward pass
(like DINO's denoising queries) and the dataset augments with numpy's and python's global RNGs
(like the data pipeline), so every RNG stream that the resume test must restore is exercised.
Run as a script it trains one stage: ``python tests/train/toy.py RUN_DIR [--kill-at N] ...``.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import signal
import sys
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from yopo.train.engine import Trainer  # noqa: E402
from yopo.train.settings import TrainSettings  # noqa: E402


class ToyDataset(Dataset):
    def __init__(self, n: int = 24, size: int = 8) -> None:
        g = torch.Generator().manual_seed(123)
        self.x = torch.randn(n, 3, size, size, generator=g)
        m = self.x.mean((2, 3))  # a learnable target (flip-invariant): contrasts of channel means
        self.y = torch.stack((m[:, 0] - m[:, 1], m[:, 2] - m[:, 1]), dim=1) * 4

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int):
        x = self.x[i].clone()
        if np.random.rand() < 0.5:  # augmentation from the global numpy RNG
            x = x.flip(-1)
        x = x + 0.01 * random.random()  # and from python's
        return x, self.y[i]


def collate(items):
    xs, ys = zip(*items)
    return torch.stack(xs), torch.stack(ys)


class ToyModel(nn.Module):
    def __init__(self, noise: float = 0.01) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.GroupNorm(2, 4), nn.ReLU())
        self.head = nn.Linear(4, 2)
        self.aux = nn.Linear(4, 1)
        self.noise = noise

    def forward(self, x):
        f = self.backbone(x).mean((2, 3))
        if self.training and self.noise:
            f = f + self.noise * torch.randn_like(f)  # like DN query noise: uses the global torch RNG
        return self.head(f), self.aux(f)


class Interrupted(Exception):
    """Raised by :class:`ToyStep` after ``stop_after`` calls: an in-process stand-in for a killed run."""


class ToyStep:
    """step_fn: two loss terms with weights, optionally poisoned at one call, or interrupted after
    ``stop_after`` calls (a micro-batch each: with 2 per step, 6 calls are 3 optimizer steps)."""

    def __init__(self, kill_at: int | None = None, nan_at: int | None = None, oom_at: int | None = None,
                 stop_after: int | None = None) -> None:
        self.calls = 0
        self.kill_at, self.nan_at, self.oom_at, self.stop_after = kill_at, nan_at, oom_at, stop_after
        self.weight_dict = {"loss_reg": 5.0, "loss_aux": 1.0}

    def __call__(self, model, batch):
        if self.stop_after is not None and self.calls == self.stop_after:
            raise Interrupted
        self.calls += 1
        if self.kill_at is not None and self.calls == self.kill_at:
            os.kill(os.getpid(), signal.SIGKILL)
        if self.oom_at is not None and self.calls == self.oom_at:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        x, y = batch
        pred, aux = model(x)
        terms = {"loss_reg": (pred - y).abs().mean(), "loss_aux": (aux ** 2).mean()}
        if self.nan_at is not None and self.calls == self.nan_at:
            terms["loss_aux"] = terms["loss_aux"] * float("nan")
        total = sum(self.weight_dict[k] * v for k, v in terms.items())
        return total, terms


class ToyDetectionDataset(Dataset):
    """Images with 1-4 boxes each (the count varies, so gradient accumulation must re-weigh the
    micro-batches by their box counts), in the ``(image, mask, target)`` form of the real data."""

    num_classes = 3

    def __init__(self, n: int = 24, size: int = 8) -> None:
        g = torch.Generator().manual_seed(321)
        self.x = torch.randn(n, 3, size, size, generator=g)
        self.targets = []
        for i in range(n):
            k = 1 + (i * 7) % 4
            centres = 0.3 + 0.4 * torch.rand(k, 2, generator=g)
            self.targets.append({"labels": torch.randint(0, self.num_classes, (k,), generator=g),
                                 "boxes": torch.cat([centres, 0.1 + 0.2 * torch.rand(k, 2, generator=g)], 1),
                                 "K": torch.eye(3), "size_hw": torch.tensor([size, size])})

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int):
        return self.x[i], torch.zeros(self.x.shape[-2:], dtype=torch.bool), self.targets[i]


def detection_collate(items):
    images, masks, targets = zip(*items)
    return torch.stack(images), torch.stack(masks), list(targets)


class ToyDetector(nn.Module):
    """Query logits and boxes from pooled features: the outputs :class:`SetCriterion` reads."""

    def __init__(self, queries: int = 6, num_classes: int = ToyDetectionDataset.num_classes) -> None:
        super().__init__()
        self.backbone = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.GroupNorm(2, 4), nn.ReLU())
        self.head = nn.Linear(4, queries * (num_classes + 4))
        self.queries, self.num_classes = queries, num_classes

    def forward(self, images, masks, intrinsics, image_sizes, targets):
        out = self.head(self.backbone(images).mean((2, 3))).view(len(images), self.queries, self.num_classes + 4)
        return {"pred_logits": out[..., :self.num_classes], "pred_boxes": out[..., self.num_classes:].sigmoid()}


def detection_step():
    """The real :class:`YopoStep` over DINO's detection losses (no pose, no denoising queries)."""
    from yopo.train.losses import SetCriterion
    from yopo.train.matcher import HungarianMatcher6D
    from yopo.train.step import YopoStep

    weights = {"cls": 1.0, "bbox": 5.0, "giou": 2.0}
    crit = SetCriterion(ToyDetectionDataset.num_classes, HungarianMatcher6D(use_3d_costs=False), weights,
                        num_decoder_layers=1, pose=False, with_interm=False, with_dn=False)
    return YopoStep(crit, "cpu")


def toy_settings(**kw) -> TrainSettings:
    base = dict(epochs=3, lr=1e-2, lr_backbone=1e-3, weight_decay=1e-4, clip_max_norm=0.1, lr_drop_epochs=(2,),
                global_batch_size=4, batch_size_per_gpu=2, amp=False, seed=7, num_workers=0,
                checkpoint_every_steps=2, log_every_steps=1, eval_every_epochs=1)
    base.update(kw)
    return TrainSettings(**base)


def make_trainer(run_dir, settings=None, step_fn=None, eval_fn=None, dist_info=None, n=24, stream=None, noise=0.01):
    torch.manual_seed(0)
    model = ToyModel(noise)
    return Trainer(model, step_fn or ToyStep(), ToyDataset(n), collate, settings or toy_settings(), run_dir,
                   eval_fn=eval_fn, dist_info=dist_info, log_stream=stream)


def make_detection_trainer(run_dir, settings, step_fn=None, dist_info=None, n=24, stream=None):
    """A trainer of :class:`ToyDetector` with the real step function and criterion."""
    torch.manual_seed(0)
    return Trainer(ToyDetector(), step_fn or detection_step(), ToyDetectionDataset(n), detection_collate, settings,
                   run_dir, dist_info=dist_info, log_stream=stream)


_KILLED_WRITER = """
import os, signal, sys
from yopo.io import atomic_write
with atomic_write(sys.argv[1]) as fh:
    fh.write(b"partial")
    fh.flush()
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _new_temp(folder: Path, before: set[Path]) -> Path:
    from yopo.io import is_temp_name

    (left,) = [p for p in set(folder.iterdir()) - before if is_temp_name(p.name)]
    return left


def killed_writer_temp(folder, name: str) -> Path:
    """The temporary of ``yopo.io.atomic_write`` for ``folder/name`` that a child process left when it
    was SIGKILLed mid-write."""
    import subprocess

    folder = Path(folder)
    before = set(folder.iterdir())
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(folder / name)], cwd=ROOT)
    assert proc.returncode == -signal.SIGKILL
    return _new_temp(folder, before)


@contextlib.contextmanager
def live_writer_temp(folder, name: str) -> Iterator[Path]:
    """The temporary of a ``yopo.io.atomic_write`` of ``folder/name`` that this (live) process is still
    writing, for the ``with`` block (renamed into place at its end)."""
    from yopo.io import atomic_write

    folder = Path(folder)
    before = set(folder.iterdir())
    with atomic_write(folder / name) as fh:
        fh.write(b"partial")
        fh.flush()
        yield _new_temp(folder, before)


def flat_params(model) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir")
    ap.add_argument("--kill-at", type=int, default=None, help="SIGKILL ourselves at this step_fn call")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--ddp", action="store_true", help="join the torchrun process group (gloo)")
    ap.add_argument("--per-gpu", type=int, default=2)
    ap.add_argument("--global-batch", type=int, default=4)
    ap.add_argument("--noise", type=float, default=0.01)
    ap.add_argument("--detection", action="store_true",
                    help="train ToyDetector with the real step function and criterion (box-count normalised)")
    ap.add_argument("--out", default=None, help="write the final flat parameters here (torch.save)")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    from yopo.train.distributed import cleanup_distributed, init_distributed
    from yopo.train.checkpoint import last_checkpoint
    info = init_distributed("cpu") if a.ddp else None
    s = toy_settings(epochs=a.epochs, num_workers=a.workers, batch_size_per_gpu=a.per_gpu,
                     global_batch_size=a.global_batch)
    if a.detection:
        tr = make_detection_trainer(a.run_dir, s, dist_info=info)
    else:
        tr = make_trainer(a.run_dir, s, ToyStep(kill_at=a.kill_at), dist_info=info, noise=a.noise)
    if a.resume and last_checkpoint(a.run_dir):
        tr.load(last_checkpoint(a.run_dir))
    tr.fit()
    if a.out and (info is None or info.rank == 0):
        torch.save(flat_params(tr.raw_model), a.out)
    cleanup_distributed()
    return 0


if __name__ == "__main__":
    sys.exit(main())
