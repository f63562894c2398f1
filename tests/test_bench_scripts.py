"""benchmarks/*.py: clean refusals of bad counts, figures that match what was timed, atomic JSON
writes, the loader rebuilt per epoch as in training, and the shared synthetic render path.

The scripts are loaded as modules (``load_benchmark``); their expensive parts (DINO runs,
training runs) are replaced by fakes, so every test here takes about a second or less.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- bench_eval


def test_bench_eval_times_the_loop_on_at_most_all_images(load_benchmark, capsys):
    mod = load_benchmark("bench_eval")
    mod.main(["--images", "4", "--loop-images", "10", "--preds", "10", "--repeat", "1"])
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("plain per-image loop"))
    assert " for 4 images -> " in line and "extrapolated" not in line, line


@pytest.mark.parametrize("argv, option", [(["--repeat", "0"], "--repeat"), (["--preds", "5"], "--preds"),
                                          (["--images", "0"], "--images"), (["--loop-images", "0"], "--loop-images")])
def test_bench_eval_refuses_counts_it_cannot_use(load_benchmark, capsys, argv, option):
    mod = load_benchmark("bench_eval")
    with pytest.raises(SystemExit) as exc:
        mod.main(argv)
    assert exc.value.code == 2 and option in capsys.readouterr().err


# --------------------------------------------------------------------------- bench_train, bench_loader


@pytest.mark.parametrize("argv, option", [(["--steps", "0"], "--steps"), (["--batch", "0"], "--batch"),
                                          (["--device", "gpu"], "--device gpu")])
def test_bench_train_refuses_bad_values_before_building_anything(load_benchmark, capsys, argv, option):
    mod = load_benchmark("bench_train")
    with pytest.raises(SystemExit) as exc:
        mod.main(argv)
    assert exc.value.code == 2 and option in capsys.readouterr().err


def test_bench_loader_refuses_zero_epochs(load_benchmark, monkeypatch, capsys):
    mod = load_benchmark("bench_loader")
    monkeypatch.setattr(sys, "argv", ["bench_loader.py", "--epochs", "0"])
    with pytest.raises(SystemExit) as exc:
        mod.main()
    assert exc.value.code == 2 and "--epochs" in capsys.readouterr().err


class _EpochEcho:
    """Items are the epoch the (worker's copy of the) dataset was set to."""

    epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return 2

    def __getitem__(self, i: int) -> int:
        return self.epoch


def test_bench_loader_workers_see_each_epoch_as_in_training(load_benchmark):
    mod = load_benchmark("bench_loader")
    ds = _EpochEcho()
    for epoch in range(3):
        dl = mod.epoch_loader(ds, epoch, batch_size=2, workers=1, collate=list)
        assert not dl.persistent_workers
        assert [x for batch in dl for x in batch] == [epoch, epoch]


# --------------------------------------------------------------------------- bench_dino


def _dino_args(**changes) -> argparse.Namespace:
    setup = dict(device="cpu", backbone="r50", height=480, width=640, batch=1, threads=2, levels=4, dtype="fp32",
                 reference_s=4.59)
    setup.update(changes)
    return argparse.Namespace(**setup)


def test_bench_dino_ratio_only_for_gather_at_the_reference_setup(load_benchmark):
    mod = load_benchmark("bench_dino")
    gather, grid = {"impl": "gather", "median_s": 2.295}, {"impl": "grid_sample", "median_s": 9.0}
    assert "0.50" in mod.reference_ratio([gather, grid], _dino_args())
    assert "0.50" in mod.reference_ratio([grid, gather], _dino_args())  # the gather run, wherever it is
    only_grid = mod.reference_ratio([grid], _dino_args())
    assert only_grid.startswith("no ratio") and "gather" in only_grid
    for change, option in (({"threads": 1}, "--threads"), ({"levels": 5}, "--levels"), ({"dtype": "bf16"}, "--dtype"),
                           ({"height": 240}, "--height")):
        line = mod.reference_ratio([gather], _dino_args(**change))
        assert line.startswith("no ratio") and option in line, line


def _child_result(impl: str) -> dict:
    return {"impl": impl, "backbone": "r50", "levels": 4, "size": [480, 640], "batch": 1, "device": "cpu",
            "dtype": "float32", "threads": 2, "runs_s": [1.0], "median_s": 1.0, "min_s": 1.0, "cpu_median_s": 1.0,
            "stages_median_s": {"backbone": 0.2}, "peak_rss_mb": 100.0, "torch": "x"}


def _fake_run(returncode: int, stderr: str = ""):
    def run(cmd, check=False, capture_output=False, text=False, env=None, **kw):
        impl = cmd[cmd.index("--impl") + 1]
        proc = subprocess.CompletedProcess(cmd, returncode, json.dumps(_child_result(impl)) + "\n", stderr)
        if check and returncode:
            raise subprocess.CalledProcessError(returncode, cmd, proc.stdout, stderr)
        return proc

    return run


def test_bench_dino_shows_the_failing_child_s_error(load_benchmark, monkeypatch):
    mod = load_benchmark("bench_dino")
    monkeypatch.setattr(mod.subprocess, "run", _fake_run(1, "Traceback ...\nValueError: 426 encoder tokens"))
    monkeypatch.setattr(sys, "argv", ["bench_dino.py", "--impl", "gather"])
    with pytest.raises(SystemExit) as exc:
        mod.main()
    assert "gather run failed" in str(exc.value.code) and "426 encoder tokens" in str(exc.value.code)


def test_bench_dino_writes_its_json_atomically_into_new_folders(load_benchmark, monkeypatch, tmp_path, capsys):
    mod = load_benchmark("bench_dino")
    monkeypatch.setattr(mod.subprocess, "run", _fake_run(0))
    out = tmp_path / "new" / "dino.json"
    monkeypatch.setattr(sys, "argv", ["bench_dino.py", "--impl", "grid_sample", "--json", str(out)])
    assert mod.main() == 0
    assert [r["impl"] for r in json.loads(out.read_text())] == ["grid_sample"]
    assert "no ratio to the official reference" in capsys.readouterr().out


@pytest.mark.parametrize("option", ["--runs", "--batch", "--threads"])
def test_bench_dino_refuses_zero_counts(load_benchmark, monkeypatch, capsys, option):
    mod = load_benchmark("bench_dino")
    monkeypatch.setattr(sys, "argv", ["bench_dino.py", option, "0"])
    with pytest.raises(SystemExit) as exc:
        mod.main()
    assert exc.value.code == 2 and option in capsys.readouterr().err


# --------------------------------------------------------------------------- bench_loader_contention


def test_contention_runs_a_repeated_setting_in_its_own_folder(load_benchmark, monkeypatch, tmp_path):
    mod = load_benchmark("bench_loader_contention")
    outs = []

    def one_run(train_index, workers, seconds, variant, threads, out, overrides):
        assert out not in outs, f"{out} reused"
        outs.append(out)
        return {"workers": workers, "steps": 10, "train_seconds": 1.0, "ms_per_step": 100.0}

    monkeypatch.setattr(mod, "one_run", one_run)
    summary = tmp_path / "new" / "contention.json"
    monkeypatch.setattr(sys, "argv", ["bench_loader_contention.py", "--train-index", str(tmp_path), "--workers", "0",
                                      "0", "--rounds", "2", "--json", str(summary)])
    assert mod.main() == 0
    assert len(set(outs)) == 4
    assert len(json.loads(summary.read_text())["runs"]) == 4


# --------------------------------------------------------------------------- bench_synth's render path


def test_render_frames_gives_the_frames_generate_dataset_writes(tmp_path):
    """The helper bench_synth times is the generator's own per-frame path, depth noise included."""
    from yopo.data import synthetic as S

    seed, w, h = 3, 96, 80
    options = {"frames_per_scene": 2, "depth_noise_mm": 3.0}
    S.generate_dataset(tmp_path, "real", "train", 2, seed=seed, width=w, height=h, **options)
    opts = S.SceneOptions.from_mapping(options)
    pool = S.ModelPool(seed, "real", "train", opts.models_per_class)
    K = S.flavour_intrinsics("real", w, h)
    rng = S.scene_rng(seed, "real", "train", 0)
    layout = S.sample_layout(rng, pool, opts, 2, K, w, h)
    frames = list(S.render_frames(layout, rng, K, w, h, opts, seed, 0, 2))
    assert len(frames) == 2
    folder = tmp_path / "Real" / "train" / "scene_1"
    for f, frame in enumerate(frames):
        depth = cv2.imread(str(folder / f"{f:04d}_depth.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(depth, S.encode_depth_real(frame.depth))
        color = cv2.imread(str(folder / f"{f:04d}_color.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(color, S.encode_color(frame.color))
    # frames from `start` on take the same draws as when all frames are rendered
    rng = S.scene_rng(seed, "real", "train", 0)
    layout = S.sample_layout(rng, pool, opts, 2, K, w, h)
    (second,) = S.render_frames(layout, rng, K, w, h, opts, seed, 0, 2, start=1)
    np.testing.assert_array_equal(second.depth, frames[1].depth)


# --------------------------------------------------------------------------- Makefile, dvc.yaml


def test_every_phony_make_target_exists():
    text = (REPO / "Makefile").read_text(encoding="utf-8")
    phony = next(line for line in text.splitlines() if line.startswith(".PHONY:")).split(":", 1)[1].split()
    targets = {line.split(":", 1)[0] for line in text.splitlines() if line and not line[0].isspace() and ":" in line
               and not line.startswith((".", "#")) and "=" not in line.split(":", 1)[0]}
    assert set(phony) <= targets, sorted(set(phony) - targets)


def test_dvc_inference_time_stage_tracks_what_the_bench_rule_reads():
    """bench_config (workflow/rules/common.smk) re-times on any change of model or evaluation; the
    rule also reads workflow.bench and each backbone's variant."""
    params = yaml.safe_load((REPO / "dvc.yaml").read_text(encoding="utf-8"))["stages"]["inference_time"]["params"]
    assert {"model", "evaluation", "workflow.bench", "workflow.backbones.r50.variant",
            "workflow.backbones.swinl.variant", "variants.swinl"} <= set(params), params
