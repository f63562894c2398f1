"""yopo.train.distributed, round 4 of mutation testing: the torchrun environment contract, the
process-group set-up (backend, device, LOCAL_RANK default, no group for a world of 1), the
collectives over two real Gloo processes, the sampler without drop_last and at its edges, and
the RNG isolation of SeededSampleDataset."""

from __future__ import annotations

import datetime
import json
import multiprocessing
import random

import numpy as np
import pytest
import torch
import torch.distributed as dist

from yopo.train import distributed as D
from yopo.train.distributed import ResumableDistributedSampler, SeededSampleDataset
from yopo.train.losses import accumulation_weights


@pytest.fixture
def torchrun_env(monkeypatch):
    """A clean torchrun environment (``set(**vars)``), with ``init_process_group`` and
    ``torch.cuda.set_device`` recorded instead of run."""
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    calls = {"init": [], "device": []}
    monkeypatch.setattr(dist, "is_initialized", lambda: False)
    monkeypatch.setattr(dist, "init_process_group", lambda **kw: calls["init"].append(kw))
    monkeypatch.setattr(torch.cuda, "set_device", lambda d: calls["device"].append(d))

    def set_env(**env):
        for k, v in env.items():
            monkeypatch.setenv(k, str(v))
        return calls

    return set_env


def test_torchrun_is_recognised_by_rank_and_world_size_together(torchrun_env):
    assert not D.launched_by_torchrun()
    torchrun_env(RANK=0)  # a stray RANK (e.g. of another tool) is no torchrun launch
    assert not D.launched_by_torchrun()
    assert D.init_distributed("cpu") == D.DistInfo()
    torchrun_env(WORLD_SIZE=2)
    assert D.launched_by_torchrun()


def test_init_distributed_joins_with_gloo_on_cpu_and_local_rank_defaults_to_rank(torchrun_env):
    calls = torchrun_env(RANK=3, WORLD_SIZE=4)  # no LOCAL_RANK: one process per node
    info = D.init_distributed("cpu", timeout_minutes=5)
    assert info == D.DistInfo(rank=3, world_size=4, local_rank=3, backend="gloo")
    assert calls["init"] == [{"backend": "gloo", "timeout": datetime.timedelta(minutes=5)}] and calls["device"] == []
    assert info.enabled and not info.is_main


def test_init_distributed_binds_cuda_to_the_local_rank_with_nccl(torchrun_env):
    calls = torchrun_env(RANK=5, WORLD_SIZE=8, LOCAL_RANK=1)
    info = D.init_distributed("cuda")
    assert (info.rank, info.local_rank, info.backend) == (5, 1, "nccl")
    assert calls["device"] == [1] and calls["init"][0]["backend"] == "nccl"


def test_a_world_of_one_joins_no_process_group(torchrun_env):
    """torchrun --nproc_per_node=1 sets RANK=0 WORLD_SIZE=1: a single process, no group, no backend."""
    calls = torchrun_env(RANK=0, WORLD_SIZE=1)
    info = D.init_distributed("cpu")
    assert info == D.DistInfo(rank=0, world_size=1, local_rank=0, backend=None) and not info.enabled
    assert calls["init"] == []


def test_collectives_are_identities_in_one_process():
    x = torch.tensor([1.0, 2.0])
    s = D.all_reduce_sum(x)
    assert torch.equal(s, x) and s is not x  # a new tensor: the caller's stays as it was
    assert torch.equal(D.all_reduce_mean(x), x)
    assert D.max_over_ranks(2.5) == 2.5
    assert D.any_rank(True) is True and D.any_rank(False) is False
    obj = {"a": 1}
    assert D.broadcast_object(obj) is obj


def _collectives_worker(rank: int, store: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    try:
        boxes = [{"labels": torch.zeros(n, dtype=torch.long)} for n in ((1, 3) if rank == 0 else (3, 0))]
        res = {
            "is_dist": D.is_dist(),
            "sum": D.all_reduce_sum(torch.tensor([rank + 1.0])).tolist(),
            "mean": D.all_reduce_mean(torch.tensor([rank + 1.0, 10.0 * rank])).tolist(),
            "max": D.max_over_ranks(10.0 * rank + 1.0),
            "max_negative": D.max_over_ranks(-1.0 - rank),
            "any_one": D.any_rank(rank == 1),
            "any_none": D.any_rank(False),
            "broadcast": D.broadcast_object({"from": rank}, src=1),
            # micro-batch box counts over the ranks: (1 + 3) / 2 and (3 + 0) / 2 of a step of 3.5
            "accumulation": accumulation_weights([[boxes[0]], [boxes[1]]], "cpu"),
        }
        with open(f"{out}.{rank}.json", "w") as fh:
            json.dump(res, fh)
        dist.barrier()
    finally:
        dist.destroy_process_group()


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods() or not dist.is_gloo_available(),
                    reason="needs fork and the Gloo backend")
def test_collectives_over_two_gloo_processes(tmp_path):
    """Sum, mean, max, any, broadcast and the all-reduced accumulation weights, as every rank sees them."""
    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_collectives_worker, args=(r, str(tmp_path / "store"), str(tmp_path / "res")))
             for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0, 0]
    for rank in range(2):
        res = json.loads((tmp_path / f"res.{rank}.json").read_text())
        assert res["is_dist"] is True
        assert res["sum"] == [3.0]
        assert res["mean"] == [1.5, 5.0]
        assert res["max"] == 11.0 and res["max_negative"] == -1.0
        assert res["any_one"] is True and res["any_none"] is False
        assert res["broadcast"] == {"from": 1}
        assert res["accumulation"] == pytest.approx([2.0 / 3.5, 1.5 / 3.5])


def test_a_rank_outside_the_world_is_refused():
    with pytest.raises(ValueError, match="rank -1 outside 0..1"):
        ResumableDistributedSampler(10, num_replicas=2, rank=-1)
    with pytest.raises(ValueError, match="rank 2 outside 0..1"):
        ResumableDistributedSampler(10, num_replicas=2, rank=2)


def test_more_processes_than_samples_is_refused():
    with pytest.raises(ValueError, match="1 samples cannot be split over 2 processes"):
        ResumableDistributedSampler(1, num_replicas=2, rank=1)
    with pytest.raises(ValueError, match="empty"):
        ResumableDistributedSampler(0)


@pytest.mark.parametrize("n, world", [(5, 2), (3, 4), (7, 3)])
def test_without_drop_last_every_sample_is_seen_and_the_ranks_are_padded_to_equal_shares(n, world):
    """drop_last=False (DistributedSampler's padding): each rank gets ceil(n / world) samples, the
    shares together hold every sample, and the padding repeats the permutation from its start."""
    order = [i for _, i in ResumableDistributedSampler(n, 1, 0, seed=3, drop_last=False)]
    shares = []
    for r in range(world):
        s = ResumableDistributedSampler(n, world, r, seed=3, drop_last=False)
        shares.append([i for _, i in s])
        assert len(shares[-1]) == len(s) == -(-n // world)
    padded = (order * 2)[:world * -(-n // world)]
    assert sorted(sum(shares, [])) == sorted(padded)
    assert set(sum(shares, [])) == set(range(n))
    for r in range(world):
        assert shares[r] == padded[r::world]


def test_a_start_at_the_end_of_the_share_yields_nothing():
    s = ResumableDistributedSampler(8, 2, 1, seed=0)
    s.set_epoch(2)
    s.set_start(len(s))  # a checkpoint after the last sample of this rank's share
    assert list(s) == []
    with pytest.raises(ValueError, match="sampler start 5 outside 0..4"):
        s.set_start(5)
    with pytest.raises(ValueError):
        s.set_start(-1)


def test_seeded_dataset_restores_the_python_and_numpy_streams():
    class Draw(torch.utils.data.Dataset):
        def __len__(self):
            return 3

        def __getitem__(self, i):
            return random.random(), float(np.random.rand())

    ds = SeededSampleDataset(Draw(), base_seed=4)
    random.seed(11)
    np.random.seed(11)
    expected_py, expected_np = random.Random(11).random(), float(np.random.RandomState(11).rand())
    item = ds[(0, 2)]
    assert random.random() == expected_py and float(np.random.rand()) == expected_np
    assert item != (expected_py, expected_np) and ds[(0, 2)] == item


def test_seeded_dataset_hands_the_epoch_to_a_dataset_that_seeds_itself():
    """Datasets with their own per-(seed, epoch, item) generator (YopoDataset) are told the epoch
    of the sample they load, once per epoch change."""

    class Epochs(torch.utils.data.Dataset):
        def __init__(self):
            self.epoch, self.calls = 0, []

        def set_epoch(self, epoch):
            self.epoch = epoch
            self.calls.append(epoch)

        def __len__(self):
            return 4

        def __getitem__(self, i):
            return self.epoch, i

    inner = Epochs()
    ds = SeededSampleDataset(inner, base_seed=0)
    assert ds[(3, 1)] == (3, 1) and ds[(3, 2)] == (3, 2) and ds[(0, 1)] == (0, 1)
    assert inner.calls == [3, 0]
    assert ds[2] == (0, 2)  # a plain index is epoch 0
