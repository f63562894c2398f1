"""``yopo train --nproc-per-node N`` starts torchrun itself (what the Snakemake rules call), and
its workers train one DDP run: the real model, data and criterion in 2 Gloo processes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from yopo import cli
from yopo.io import ConfigError, safe_torch_load
from yopo.train.distributed import torchrun_command

REPO = Path(__file__).resolve().parents[2]


class Launched(Exception):
    pass


@pytest.fixture
def execv(monkeypatch):
    """Captures the command ``os.execv`` would become, and stops there."""
    calls = []

    def fake(path, argv):
        calls.append((path, list(argv)))
        raise Launched

    monkeypatch.setattr(os, "execv", fake)
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(key, raising=False)
    return calls


def test_torchrun_command_runs_the_same_interpreter_on_one_node():
    assert torchrun_command(4, ["train", "--out", "r"], python="/py") == [
        "/py", "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=4", "-m", "yopo", "train", "--out", "r"]
    with pytest.raises(ConfigError, match="--nproc-per-node: 0"):
        torchrun_command(0, ["train"])


def test_nproc_per_node_becomes_torchrun_with_the_same_arguments(execv):
    argv = ["train", "--nproc-per-node", "2", "--params", str(REPO / "params.yaml"), "--train-index", "idx",
            "--out", "run", "--resume"]
    with pytest.raises(Launched):
        cli.main(argv)
    (path, cmd), = execv
    assert path == sys.executable and cmd == torchrun_command(2, argv)


def test_one_process_and_torchrun_workers_train_here(execv, monkeypatch):
    from yopo.train import stage

    trained = []

    def fake_training(*args, **kwargs):
        trained.append(args)
        raise Launched  # stands for the training itself

    monkeypatch.setattr(stage, "run_training", fake_training)
    with pytest.raises(Launched):
        cli.main(["train", "--params", str(REPO / "params.yaml"), "--train-index", "idx", "--out", "run"])  # 1
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(Launched):  # a worker started by torchrun with the same arguments
        cli.main(["train", "--nproc-per-node", "2", "--params", str(REPO / "params.yaml"), "--train-index", "idx",
                  "--out", "run"])
    assert execv == [] and len(trained) == 2


def test_a_zero_process_count_is_refused_with_the_option(execv, capsys):
    argv = ["train", "--params", str(REPO / "params.yaml"), "--train-index", "idx", "--out", "run"]
    assert cli.main([*argv, "--nproc-per-node", "0"]) == 2
    assert "--nproc-per-node: 0" in capsys.readouterr().err and execv == []


def test_a_params_error_stops_before_any_worker_starts(execv, tmp_path, capsys):
    bad = tmp_path / "params.yaml"
    bad.write_text((REPO / "params.yaml").read_text(encoding="utf-8").replace("lr_drop_epochs:", "lr_drp_epochs:", 1),
                   encoding="utf-8")
    assert cli.main(["train", "--nproc-per-node", "2", "--params", str(bad), "--train-index", "idx", "--out", "r"]) == 2
    assert "lr_drp_epochs" in capsys.readouterr().err and execv == []


def test_two_gloo_workers_train_the_real_model(tmp_path):
    from yopo.data.synthetic import generate_dataset

    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        env.pop(key, None)
    params = yaml.safe_load((REPO / "params.yaml").read_text(encoding="utf-8"))
    params["model"].update(backbone="resnet_tiny", hidden_dim=32, nheads=4, enc_layers=1, dec_layers=1,
                           dim_feedforward=64, num_queries=10)
    params["train"].update(epochs=1, input_size=[160, 120], batch_size_per_gpu=1, global_batch_size=2)
    params["data"]["loader"]["num_workers"] = 0
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False), encoding="utf-8")
    generate_dataset(tmp_path / "syn", "real", "train", 4, seed=0, width=160, height=120)

    def yopo(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "yopo", *args, "--params", "params.yaml"], cwd=tmp_path, env=env,
                              text=True, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=300)

    r = yopo("prepare", "--dataset", "synthetic_real", "--split", "train", "--root", "syn", "--out", "idx",
             "--no-progress")
    assert r.returncode == 0, r.stdout[-3000:]
    r = yopo("init", "--from-scratch", "--out", "init.pt")
    assert r.returncode == 0, r.stdout[-3000:]
    r = yopo("train", "--nproc-per-node", "2", "--train-index", "idx", "--out", "run", "--init", "init.pt",
             "--device", "cpu")
    assert r.returncode == 0, r.stdout[-5000:]
    assert "launching: " in r.stdout and "torch.distributed.run --standalone --nproc_per_node=2" in r.stdout
    assert "1 per process x 2 process(es) x 1 accumulation" in r.stdout, r.stdout[-3000:]
    final = safe_torch_load(tmp_path / "run" / "model.pt")
    assert final["global_step"] == 2  # 4 images, global batch 2
