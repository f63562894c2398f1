"""DDP: 2 CPU processes (torchrun, Gloo) give the same parameters as one process at the same
global batch; the resumable sampler shards an epoch exactly like one big batch."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from yopo.train.distributed import ResumableDistributedSampler, SeededSampleDataset, sample_seed

TOY = Path(__file__).with_name("toy.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(TOY.parents[2])}


def test_two_gloo_processes_match_one_process(tmp_path):
    common = ["--noise", "0", "--per-gpu", "2", "--global-batch", "4", "--epochs", "2"]
    ddp = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(TOY),
         str(tmp_path / "ddp"), "--ddp", *common, "--out", str(tmp_path / "ddp.pt")],
        env=ENV, capture_output=True, text=True, timeout=300)
    assert ddp.returncode == 0, ddp.stdout[-2000:] + ddp.stderr[-4000:]
    assert "2 per process x 2 process(es) x 1 accumulation" in ddp.stdout
    single = subprocess.run([sys.executable, str(TOY), str(tmp_path / "one"), *common, "--out", str(tmp_path / "one.pt")],
                            env=ENV, capture_output=True, text=True, timeout=300)
    assert single.returncode == 0, single.stderr
    assert "2 per process x 1 process(es) x 2 accumulation" in single.stdout
    a, b = torch.load(tmp_path / "ddp.pt"), torch.load(tmp_path / "one.pt")
    assert torch.allclose(a, b, rtol=0, atol=1e-6), (a - b).abs().max()
    assert not torch.equal(a, torch.zeros_like(a))
    # only rank 0 wrote the run folder
    assert (tmp_path / "ddp" / "checkpoints" / "last.pt").is_file()


def test_two_gloo_processes_with_accumulation_match_one_big_batch(tmp_path):
    # box-count normalised losses (the real step function and criterion) over 2 processes x 2
    # accumulation steps of 1 image: the step's box count is all-reduced over the processes
    common = ["--detection", "--global-batch", "4", "--epochs", "1"]
    ddp = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(TOY),
         str(tmp_path / "ddp"), "--ddp", *common, "--per-gpu", "1", "--out", str(tmp_path / "ddp.pt")],
        env=ENV, capture_output=True, text=True, timeout=300)
    assert ddp.returncode == 0, ddp.stdout[-2000:] + ddp.stderr[-4000:]
    assert "1 per process x 2 process(es) x 2 accumulation" in ddp.stdout
    single = subprocess.run([sys.executable, str(TOY), str(tmp_path / "one"), *common, "--per-gpu", "4",
                             "--out", str(tmp_path / "one.pt")], env=ENV, capture_output=True, text=True, timeout=300)
    assert single.returncode == 0, single.stderr
    assert "4 per process x 1 process(es) x 1 accumulation" in single.stdout
    a, b = torch.load(tmp_path / "ddp.pt"), torch.load(tmp_path / "one.pt")
    assert torch.allclose(a, b, rtol=0, atol=1e-6), (a - b).abs().max()


def test_sampler_shards_equal_one_big_batch():
    n, world, per = 22, 2, 3
    one = ResumableDistributedSampler(n, 1, 0, seed=5)
    ranks = [ResumableDistributedSampler(n, world, r, seed=5) for r in range(world)]
    for s in [one, *ranks]:
        s.set_epoch(3)
    full = [i for _, i in one]
    shards = [[i for _, i in s] for s in ranks]
    assert len(shards[0]) == len(shards[1]) == n // world
    for step in range(len(shards[0]) // per):  # global batch = per x world
        union = sorted(shards[0][step * per:(step + 1) * per] + shards[1][step * per:(step + 1) * per])
        assert union == sorted(full[step * per * world:(step + 1) * per * world])
    # epochs differ, are reproducible, and set_start skips exactly
    a = ResumableDistributedSampler(n, 1, 0, seed=5)
    a.set_epoch(4)
    assert [i for _, i in a] != full
    one.set_epoch(3)
    one.set_start(7)
    assert [i for _, i in one] == full[7:]
    assert all(e == 3 for e, _ in one)
    with pytest.raises(ValueError):
        one.set_start(n + 1)


def test_seeded_dataset_is_per_sample_and_restores_rngs():
    import random

    import numpy as np

    class Draw(torch.utils.data.Dataset):
        def __len__(self):
            return 5

        def __getitem__(self, i):
            return (random.random(), float(np.random.rand()), float(torch.rand(())))

    ds = SeededSampleDataset(Draw(), base_seed=1)
    torch.manual_seed(0)
    before = torch.get_rng_state()
    x = ds[(2, 3)]
    assert torch.equal(torch.get_rng_state(), before)  # the caller's stream is untouched
    assert ds[(2, 3)] == x and ds[(2, 4)] != x and ds[(3, 3)] != x
    assert sample_seed(1, 2, 3) == sample_seed(1, 2, 3) != sample_seed(1, 3, 2)
