"""Training-checkpoint format checks and resume params comparison at their edges (mutation-testing round,
yopo/train/checkpoint.py)."""

from __future__ import annotations

import pytest
import torch

from yopo.io import DataError
from yopo.train import checkpoint as ckpt_mod


def test_load_checkpoint_checks_format_and_version(tmp_path):
    ok = ckpt_mod.save_checkpoint(tmp_path / "ok.pt", {"model": {"w": torch.ones(1)}, "step": 3})
    got = ckpt_mod.load_checkpoint(ok)
    assert got["step"] == 3 and got["format"] == ckpt_mod.CHECKPOINT_FORMAT
    assert got["version"] == ckpt_mod.CHECKPOINT_VERSION
    newer = ckpt_mod.save_checkpoint(tmp_path / "newer.pt", {"step": 3, "version": ckpt_mod.CHECKPOINT_VERSION + 1})
    with pytest.raises(DataError, match=r"newer.pt: checkpoint version 2 is newer than this code \(1\)"):
        ckpt_mod.load_checkpoint(newer)
    torch.save({"model": {"w": torch.ones(1)}, "format": "something-else"}, tmp_path / "other.pt")
    torch.save({"w": torch.ones(1)}, tmp_path / "bare.pt")  # a bare state dict is weights, not a training checkpoint
    for name in ("other.pt", "bare.pt"):
        with pytest.raises(DataError, match=rf"{name}: not a YOPO training checkpoint"):
            ckpt_mod.load_checkpoint(tmp_path / name)


def test_an_empty_file_has_no_model_state():
    with pytest.raises(DataError, match="x.pt: no model state dict found"):
        ckpt_mod.model_state_of({}, "x.pt")


def test_a_free_key_frees_whole_dotted_components_only():
    """A free key frees itself and the keys below it, not a key that merely starts with its name:
    train.lr free does not free train.lr_backbone (the existing test_resume.py test covers private and
    one-sided keys)."""
    saved = {"train": {"lr": 1e-4, "lr_backbone": 1e-5}, "paths": {"a": {"b": 1}}}
    now = {"train": {"lr": 2e-4, "lr_backbone": 2e-5}, "paths": {"a": {"b": 2}}}
    assert ckpt_mod.params_differences(saved, now, free=("train.lr", "paths")) == [("train.lr_backbone", 1e-5, 2e-5)]
    assert ckpt_mod.params_differences(saved, now, free=("train.l", "paths")) == [
        ("train.lr", 1e-4, 2e-4), ("train.lr_backbone", 1e-5, 2e-5)]


def test_format_params_differences_marks_only_a_cut_list():
    diff = [("a", 1, 2), ("b", 3, 4)]
    assert ckpt_mod.format_params_differences(diff) == "a: 1 -> 2; b: 3 -> 4"
    assert ckpt_mod.format_params_differences(diff, limit=2) == "a: 1 -> 2; b: 3 -> 4"
    assert ckpt_mod.format_params_differences(diff, limit=1) == "a: 1 -> 2; ..."


def test_set_aside_twice_keeps_both_earlier_runs(tmp_path):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.pt").write_bytes(b"1")
    first = ckpt_mod.set_aside(run, "t1")
    (run / "metrics.json").write_text("{}")
    second = ckpt_mod.set_aside(run, "t2")
    assert (first / "checkpoints" / "last.pt").read_bytes() == b"1"
    assert (second / "metrics.json").is_file() and not (second / "superseded").exists()
    assert sorted(p.name for p in run.iterdir()) == ["superseded"]
    assert sorted(p.name for p in (run / "superseded").iterdir()) == ["t1", "t2"]
