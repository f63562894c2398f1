"""Data-parallel training helpers: process-group set-up from ``torchrun`` and a resumable sampler.

``torchrun --nproc_per_node=G [--nnodes=N ...] -m yopo train ...`` sets ``RANK``,
``WORLD_SIZE``, ``LOCAL_RANK`` and ``MASTER_ADDR/PORT``; :func:`init_distributed` reads them
and joins the group with NCCL on CUDA and Gloo on CPU. A plain ``python -m yopo train`` is
a world of size 1 and needs no process group; ``python -m yopo train --nproc-per-node G ...``
starts torchrun itself (:func:`torchrun_command`), which is how the Snakemake rules launch it.

The sampler (:class:`ResumableDistributedSampler`) is ``torch.utils.data.DistributedSampler``
re-thought for exact resumption: the permutation of an epoch is a pure function of
``(seed, epoch)``, rank ``r`` takes positions ``r, r + W, r + 2W, ...`` of it (so the union over
ranks of each global batch is the same set of images a single process with the same global
batch would see), and :meth:`~ResumableDistributedSampler.set_start` skips the samples already
consumed before a checkpoint. It yields ``(epoch, index)`` pairs so that
:class:`SeededSampleDataset` can draw each sample's augmentation from a seed of its own, which
makes a sample's augmentation independent of the worker that loads it and of where a run resumed.
"""

from __future__ import annotations

import datetime
import os
import random
import sys
from dataclasses import dataclass
from typing import Any, Iterator, Sequence

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Dataset, Sampler

from ..io import ConfigError


@dataclass(frozen=True)
class DistInfo:
    """Where this process stands in the job."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    backend: str | None = None

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def launched_by_torchrun() -> bool:
    """True when ``torchrun`` (or another launcher following its env contract) started us."""
    return "RANK" in os.environ and "WORLD_SIZE" in os.environ


def torchrun_command(nproc_per_node: int, yopo_args: Sequence[str], python: str = sys.executable) -> list[str]:
    """The command that runs ``python -m yopo <yopo_args>`` as ``nproc_per_node`` torchrun workers on
    this machine (``--standalone``: one node, a free rendezvous port), with the same interpreter."""
    if int(nproc_per_node) < 1:
        raise ConfigError(f"--nproc-per-node: {nproc_per_node} must be at least 1")
    return [python, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={int(nproc_per_node)}",
            "-m", "yopo", *yopo_args]


def init_distributed(device_type: str | None = None, timeout_minutes: float = 30.0) -> DistInfo:
    """Join the process group described by the torchrun environment (no-op without it).

    Backend: NCCL when CUDA is used, Gloo otherwise (the CPU path, also used by the tests).
    On CUDA the process binds to ``cuda:LOCAL_RANK``.
    """
    if not launched_by_torchrun():
        return DistInfo()
    rank = int(os.environ["RANK"])
    world = int(os.environ["WORLD_SIZE"])
    local = int(os.environ.get("LOCAL_RANK", rank))
    if device_type is None:
        device_type = "cuda" if torch.cuda.is_available() else "cpu"
    backend = "nccl" if device_type == "cuda" else "gloo"
    if device_type == "cuda":
        torch.cuda.set_device(local)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend=backend, timeout=datetime.timedelta(minutes=timeout_minutes))
    return DistInfo(rank=rank, world_size=world, local_rank=local, backend=backend if world > 1 else None)


def cleanup_distributed() -> None:
    """Leave the process group if one was joined."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def is_dist() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def all_reduce_sum(value: torch.Tensor) -> torch.Tensor:
    """Sum of ``value`` over ranks (identity in a single process); returns a new tensor."""
    out = value.clone()
    if is_dist():
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out


def all_reduce_mean(value: torch.Tensor) -> torch.Tensor:
    """Mean of ``value`` over ranks (identity in a single process)."""
    out = all_reduce_sum(value)
    if is_dist():
        out /= dist.get_world_size()
    return out


def any_rank(flag: bool, device: torch.device | str = "cpu") -> bool:
    """True if ``flag`` is true on any rank (so that every rank takes the same branch)."""
    return max_over_ranks(1.0 if flag else 0.0, device) > 0


def max_over_ranks(value: float, device: torch.device | str = "cpu") -> float:
    """The largest ``value`` over all ranks (the value itself without torch.distributed)."""
    if not is_dist():
        return float(value)
    t = torch.tensor([float(value)], dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return float(t.item())


def barrier() -> None:
    if is_dist():
        dist.barrier()


def broadcast_object(obj: Any, src: int = 0) -> Any:
    """Send a picklable object from ``src`` to every rank (identity in a single process)."""
    if not is_dist():
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=src)
    return box[0]


# --------------------------------------------------------------------------- sampling


class ResumableDistributedSampler(Sampler):
    """Shuffled, rank-sharded, epoch-seeded sampler that can start mid-epoch.

    Args:
        num_samples: dataset length.
        num_replicas, rank: the data-parallel world (defaults: single process).
        shuffle: permute each epoch with ``torch.Generator().manual_seed(seed + epoch)``.
        seed: base seed (the same on every rank).
        drop_last: drop the tail that does not fill every rank equally (default True:
            every step then has the full global batch); False pads by wrapping around,
            as ``DistributedSampler`` does.

    Iteration yields ``(epoch, dataset_index)`` pairs; ``len()`` is the number of samples
    this rank yields in a *full* epoch (independent of :meth:`set_start`).
    """

    def __init__(self, num_samples: int, num_replicas: int = 1, rank: int = 0, shuffle: bool = True,
                 seed: int = 0, drop_last: bool = True) -> None:
        if num_samples <= 0:
            raise ValueError("the training set is empty (0 samples)")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} outside 0..{num_replicas - 1}")
        self.num_samples_total = int(num_samples)
        self.num_replicas = int(num_replicas)
        self.rank = int(rank)
        self.shuffle = shuffle
        self.seed = int(seed)
        self.drop_last = drop_last
        if drop_last:
            self.per_rank = self.num_samples_total // self.num_replicas
        else:
            self.per_rank = -(-self.num_samples_total // self.num_replicas)
        if self.per_rank == 0:
            raise ValueError(f"{num_samples} samples cannot be split over {num_replicas} processes")
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch (its permutation); resets the start position to 0."""
        self.epoch = int(epoch)
        self.start = 0

    def set_start(self, position: int) -> None:
        """Skip the first ``position`` samples of this rank's share of the current epoch."""
        if not 0 <= position <= self.per_rank:
            raise ValueError(f"sampler start {position} outside 0..{self.per_rank}")
        self.start = int(position)

    def epoch_indices(self, epoch: int) -> list[int]:
        """This rank's full list of dataset indices for ``epoch``."""
        if self.shuffle:
            g = torch.Generator()
            g.manual_seed(self.seed + epoch)
            order = torch.randperm(self.num_samples_total, generator=g).tolist()
        else:
            order = list(range(self.num_samples_total))
        total = self.per_rank * self.num_replicas
        if total > len(order):  # pad (drop_last=False) by wrapping around
            order = (order * (total // len(order) + 1))[:total]
        else:
            order = order[:total]
        return order[self.rank:total:self.num_replicas]

    def __iter__(self) -> Iterator[tuple[int, int]]:
        for idx in self.epoch_indices(self.epoch)[self.start:]:
            yield (self.epoch, idx)

    def __len__(self) -> int:
        return self.per_rank


def sample_seed(base_seed: int, epoch: int, index: int) -> int:
    """A 32-bit seed that is a pure function of (base seed, epoch, dataset index)."""
    ss = np.random.SeedSequence([int(base_seed) & 0xFFFFFFFF, int(epoch), int(index)])
    return int(ss.generate_state(1)[0])


class SeededSampleDataset(Dataset):
    """Wraps a map-style dataset so that item ``(epoch, i)`` is drawn with RNGs seeded from
    :func:`sample_seed` (python ``random``, numpy's global RNG and torch's global RNG).

    The caller's RNG states are restored afterwards, so loading in the main process
    (``num_workers=0``) does not disturb the model's random stream (DN noise, dropout).
    Augmentations that use those global RNGs are therefore reproducible per sample, whatever
    worker loads the sample and wherever a run was resumed.
    """

    def __init__(self, dataset: Dataset, base_seed: int) -> None:
        self.dataset = dataset
        self.base_seed = int(base_seed)

    def __len__(self) -> int:
        return len(self.dataset)  # type: ignore[arg-type]

    def __getitem__(self, key: tuple[int, int] | int) -> Any:
        epoch, index = key if isinstance(key, tuple) else (0, key)
        seed = sample_seed(self.base_seed, epoch, index)
        py_state, np_state, torch_state = random.getstate(), np.random.get_state(), torch.get_rng_state()
        try:
            random.seed(seed)
            np.random.seed(seed)
            torch.default_generator.manual_seed(seed)  # CPU only: the CUDA stream is not ours to touch
            if hasattr(self.dataset, "set_epoch") and getattr(self.dataset, "epoch", None) != epoch:
                self.dataset.set_epoch(epoch)  # datasets that seed their own generator per (seed, epoch, item)
            return self.dataset[index]
        finally:
            random.setstate(py_state)
            np.random.set_state(np_state)
            torch.set_rng_state(torch_state)
