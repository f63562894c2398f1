"""Kill-and-resume: a run killed with SIGKILL at a random step and resumed ends with parameters
*bitwise* equal to an uninterrupted run's (CPU); checkpoint writes are atomic."""

from __future__ import annotations

import errno
import os
import random
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from yopo.io import safe_torch_load
from yopo.train import checkpoint as ckpt_mod
from yopo.train.checkpoint import CheckpointError, last_checkpoint, load_checkpoint

from .toy import Interrupted, ToyStep, flat_params, killed_writer_temp, live_writer_temp, make_trainer, toy_settings

TOY = Path(__file__).with_name("toy.py")
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(TOY.parents[2])}


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(TOY), *args], env=ENV, capture_output=True, text=True, timeout=240)


@pytest.mark.parametrize("workers", [0, pytest.param(2, marks=pytest.mark.slow)])
def test_sigkill_at_random_step_then_resume_is_bitwise_equal(tmp_path, workers):
    # 3 epochs x 6 optimizer steps x 2 micro-batches = 36 step_fn calls; checkpoints every 2 steps + epoch ends,
    # so the first one is written after call 4: kill at call 5 or later (a kill before it leaves nothing to resume)
    kill_at = random.Random(os.getpid() + workers).randint(5, 34)
    ref = _run(str(tmp_path / "ref"), "--workers", str(workers), "--out", str(tmp_path / "ref.pt"))
    assert ref.returncode == 0, ref.stderr
    killed = _run(str(tmp_path / "run"), "--workers", str(workers), "--kill-at", str(kill_at))
    assert killed.returncode == -9, f"expected SIGKILL, got {killed.returncode}: {killed.stderr[-2000:]}"
    ck = last_checkpoint(tmp_path / "run")
    assert ck is not None, f"no checkpoint before the kill at call {kill_at}"
    done_before = load_checkpoint(ck)["progress"]["global_step"]
    resumed = _run(str(tmp_path / "run"), "--workers", str(workers), "--resume", "--out", str(tmp_path / "run.pt"))
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming at step {done_before}" in resumed.stdout
    a, b = torch.load(tmp_path / "ref.pt"), torch.load(tmp_path / "run.pt")
    assert torch.equal(a, b), f"kill at call {kill_at}: max |diff| {(a - b).abs().max().item()}"
    # the resumed run's table continues without duplicated or missing steps
    steps = [int(r.split("\t")[0]) for r in (tmp_path / "run" / "metrics" / "train.tsv").read_text().splitlines()[1:]]
    assert steps == list(range(1, 19))


def test_in_process_resume_and_checkpoint_content(tmp_path):
    s = toy_settings(epochs=2, checkpoint_every_steps=3)
    ref = make_trainer(tmp_path / "ref", s)
    ref.fit()
    with pytest.raises(Interrupted):  # at the first step of epoch 2 (6 steps x 2 micro-batches)
        make_trainer(tmp_path / "run", s, step_fn=ToyStep(stop_after=12)).fit()
    ck = load_checkpoint(last_checkpoint(tmp_path / "run"))
    assert set(ck) >= {"model", "optimizer", "scheduler", "scaler", "rng", "progress", "batch", "settings"}
    assert ck["progress"]["global_step"] == 6 and ck["progress"]["epoch"] == 1
    assert {"python", "numpy", "torch", "cuda"} <= set(ck["rng"][0])
    safe_torch_load(last_checkpoint(tmp_path / "run"))  # only tensors and builtins: weights_only works
    # resumed from that epoch-end checkpoint, the run ends where the uninterrupted one did, bitwise
    resumed = make_trainer(tmp_path / "run", s)
    resumed.load(last_checkpoint(tmp_path / "run"))
    assert resumed.fit().global_step == ref.global_step == 12
    assert torch.equal(flat_params(resumed.raw_model), flat_params(ref.raw_model))


def test_resume_refuses_other_global_batch(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(epochs=1))
    tr.fit()
    other = make_trainer(tmp_path, toy_settings(epochs=1, global_batch_size=8, batch_size_per_gpu=2))
    with pytest.raises(CheckpointError, match="global_batch_size=4, now 8"):
        other.load(last_checkpoint(tmp_path))


def test_disk_full_during_checkpoint_keeps_previous(tmp_path, monkeypatch):
    path = tmp_path / "checkpoints" / "last.pt"
    ckpt_mod.save_checkpoint(path, {"model": {"w": torch.ones(3)}, "progress": {"global_step": 1}})
    good = path.read_bytes()

    def full_disk(obj, fh, *a, **k):
        fh.write(b"\x00" * 1000)  # a partial write, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ckpt_mod.torch, "save", full_disk)
    with pytest.raises(CheckpointError, match=r"disk full.*previous checkpoint .*last.pt is intact"):
        ckpt_mod.save_checkpoint(path, {"model": {"w": torch.zeros(3)}})
    assert path.read_bytes() == good
    assert not [p for p in path.parent.iterdir() if p.name != "last.pt"]  # no temporary left
    assert load_checkpoint(path)["progress"]["global_step"] == 1


def test_killed_writer_leaves_previous_checkpoint_and_stale_temp_is_cleaned(tmp_path):
    tr = make_trainer(tmp_path, toy_settings(epochs=1))
    tr.fit()
    last = last_checkpoint(tmp_path)
    stale = killed_writer_temp(last.parent, "last.pt")  # what a SIGKILL during atomic_write leaves
    again = make_trainer(tmp_path, toy_settings(epochs=2))
    again.s.epochs = 1
    with live_writer_temp(last.parent, "metrics.json") as live:  # a writer still running: not a leftover
        again.load(last)
        assert not stale.exists() and live.exists() and again.global_step == 6


def test_params_differences_names_changed_keys_and_ignores_free_ones():
    saved = {"seed": 1, "loss": {"depth": 50.0, "rot": 5.0}, "train": {"lr": 1e-4, "log_every_steps": 20},
             "finetune": {"lr": 1e-4}, "evaluation": {"top_n": 100}, "_variant": "tiny"}
    now = {"seed": 1, "loss": {"depth": 5.0, "rot": 5.0}, "train": {"lr": 1e-4, "log_every_steps": 5},
           "finetune": {"lr": 2e-5}, "evaluation": {"top_n": 10}, "_variant": "other", "matcher": {"cost_rot": 2.0}}
    diff = ckpt_mod.params_differences(saved, now)
    assert diff == [("finetune.lr", 1e-4, 2e-5), ("loss.depth", 50.0, 5.0), ("matcher.cost_rot", None, 2.0)]
    # a joint stage does not read finetune.*
    assert [k for k, _, _ in ckpt_mod.params_differences(saved, now, skip_sections=("finetune",))] == [
        "loss.depth", "matcher.cost_rot"]
    assert ckpt_mod.params_differences(saved, dict(saved, evaluation={"top_n": 1})) == []


def test_resume_refuses_changed_params_and_names_them(tmp_path):
    import json

    params = {"seed": 7, "loss": {"depth": 50.0}, "train": {"log_every_steps": 1}}
    tr = make_trainer(tmp_path, toy_settings(epochs=1))
    tr.extra_state = {"params_json": json.dumps(params), "finetune": False}
    tr.fit()
    same_but_logging = make_trainer(tmp_path, toy_settings(epochs=1))
    same_but_logging.extra_state = {"params_json": json.dumps(dict(params, train={"log_every_steps": 50})),
                                    "finetune": False}
    same_but_logging.load(last_checkpoint(tmp_path))  # logging cadence may change
    other = make_trainer(tmp_path, toy_settings(epochs=1))
    other.extra_state = {"params_json": json.dumps(dict(params, loss={"depth": 5.0})), "finetune": False}
    with pytest.raises(CheckpointError, match=r"loss\.depth: 50\.0 -> 5\.0.*--restart-if-changed"):
        other.load(last_checkpoint(tmp_path))
