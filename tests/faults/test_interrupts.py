"""Interrupted work resumes, and nothing partial passes as complete (issue 9, item 3).

Each stage runs as a CLI command in a subprocess (see ``_RUN_ONE``) and is killed with SIGKILL, either
at a random time or at the worst moment: just before its k-th ``os.replace`` (every output
is then fully written to a temporary but not yet renamed). After the kill no output may
exist in a half-written state; re-running the same command completes, and its outputs equal
those of an uninterrupted run (bytes, or array-for-array for ``.npz`` whose zip headers hold
timestamps; JSON minus wall-clock fields). Temporaries left by the kill are all recognisable
by :func:`yopo.io.clean_stale_temps`.

The default selection runs the cheap stages (download, extraction, evaluation); preparation,
prediction, training and the Snakemake chain are ``@pytest.mark.slow``.
"""

from __future__ import annotations

import hashlib
import http.server
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from yopo import io as yio

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
TIMEOUT = 300

# One command of the CLI, dispatched as yopo.cli does (YopoError -> "error: ..." and exit 2) but
# importing only that command's module: `python -m yopo` imports torch for every command
# (through yopo.geometry.rotations), ~2 s of CPU per start, which would dominate these tests.
_RUN_ONE = r"""
import argparse, importlib, os, signal, sys
k = int(os.environ.get("YOPO_KILL_AT_REPLACE", "0"))
_replace, calls = os.replace, [0]
def replace(src, dst, *a, **kw):
    calls[0] += 1
    if calls[0] == k:
        os.kill(os.getpid(), signal.SIGKILL)  # the worst moment: output written, not yet renamed
    return _replace(src, dst, *a, **kw)
os.replace = replace
if os.environ.get("YOPO_COUNT_REPLACES"):
    import atexit
    atexit.register(lambda: print(f"YOPO_REPLACES={calls[0]}", file=sys.stderr))
from yopo.io import YopoError
module = importlib.import_module(f"yopo.commands.{sys.argv[1]}")
parser = argparse.ArgumentParser(prog=f"python -m yopo {sys.argv[1]}")
module.add_arguments(parser)
try:
    rc = int(module.run(parser.parse_args(sys.argv[2:])) or 0)
except YopoError as exc:
    print(f"error: {exc}", file=sys.stderr)
    rc = 2
sys.exit(rc)
"""


class _Exit(int):
    """A return code that shows the stderr tail in assertion messages."""

    def __new__(cls, rc: int, stderr: str):
        obj = super().__new__(cls, rc)
        obj.stderr = stderr
        return obj

    def __repr__(self) -> str:
        return f"exit {int(self)} (stderr: ...{self.stderr[-1500:]})"


def _run(args: list, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", _RUN_ONE, *map(str, args)], cwd=REPO, env={**ENV, **env},
                          capture_output=True, text=True, timeout=TIMEOUT)


def yopo(args: list, check: bool = True) -> subprocess.CompletedProcess:
    res = _run(args)
    if check:
        assert res.returncode == 0, f"yopo {args} failed ({res.returncode}):\n{res.stderr[-3000:]}"
    return res


def count_replaces(args: list) -> int:
    """Run ``args`` uninterrupted (the reference run) and return how many renames it made."""
    res = _run(args, YOPO_COUNT_REPLACES="1")
    assert res.returncode == 0, res.stderr[-3000:]
    return int(res.stderr.rsplit("YOPO_REPLACES=", 1)[1].split()[0])


def kill_at_replace(args: list, k: int) -> int:
    res = _run(args, YOPO_KILL_AT_REPLACE=str(k))
    return _Exit(res.returncode, res.stderr)


def kill_after(args: list, seconds: float, ready=None) -> int:
    """Start ``yopo args``; SIGKILL it ``seconds`` after ``ready()`` is true (or after start)."""
    proc = subprocess.Popen([sys.executable, "-c", _RUN_ONE, *map(str, args)], cwd=REPO, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    if ready is not None:
        while not ready() and proc.poll() is None and time.time() - t0 < TIMEOUT:
            time.sleep(0.01)
    time.sleep(seconds)
    if proc.poll() is None:
        proc.send_signal(signal.SIGKILL)
    return proc.wait(timeout=TIMEOUT)


# --------------------------------------------------------------------------- comparing outputs

VOLATILE = {"seconds", "minutes", "elapsed", "elapsed_s", "wall_s", "timestamp", "created", "date", "time",
            "duration_s", "images_per_second", "rate", "host", "hostname", "pid"}


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in VOLATILE}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


def file_fingerprint(p: Path):
    if p.is_symlink():
        return ("link", os.readlink(p))
    if p.suffix == ".npz":
        with np.load(p, allow_pickle=False) as z:
            return ("npz", {k: hashlib.sha256(np.ascontiguousarray(z[k]).tobytes()).hexdigest() + str(z[k].dtype)
                            + str(z[k].shape) for k in sorted(z.files)})
    if p.suffix == ".json":
        return ("json", _strip(json.loads(p.read_text(encoding="utf-8"))))
    return ("bytes", hashlib.sha256(p.read_bytes()).hexdigest())


def tree(root: Path) -> dict[str, object]:
    """Every file (hidden ones too) under ``root`` -> fingerprint; a single file -> {name: fp}."""
    if root.is_file():
        return {root.name: file_fingerprint(root)}
    return {p.relative_to(root).as_posix(): file_fingerprint(p) for p in sorted(root.rglob("*"))
            if p.is_file() or p.is_symlink()}


def without_snakemake_marker(files: dict[str, object]) -> dict[str, object]:
    """``tree`` output without Snakemake's ``.snakemake_timestamp`` markers of directory outputs."""
    return {k: v for k, v in files.items() if Path(k).name != ".snakemake_timestamp"}


def finished_files(files: dict[str, object]) -> dict[str, object]:
    """``tree`` output without Snakemake's markers and without the temporaries of writers in
    progress (``*.tmp*``, ``*.part``), which a resumed writer cleans up."""
    return {k: v for k, v in without_snakemake_marker(files).items()
            if not any(".tmp" in part or part.endswith(".part") for part in Path(k).parts)}


def temps_under(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if ".tmp" in p.name or p.name.endswith(".part")]


def assert_resumed_equal(reference: dict, out: Path, what: str) -> None:
    got = tree(out)
    assert sorted(got) == sorted(reference), f"{what}: files differ from the uninterrupted run: " \
        f"extra {sorted(set(got) - set(reference))}, missing {sorted(set(reference) - set(got))}"
    for k in reference:
        assert got[k] == reference[k], f"{what}: {k} differs from the uninterrupted run"


# --------------------------------------------------------------------------- download


class _SlowRangeHandler(http.server.BaseHTTPRequestHandler):
    payload = b""
    delay = 0.004  # seconds per 16 KiB: ~4 MB/s

    def log_message(self, *a):  # quiet
        pass

    def do_GET(self):
        data, start = self.payload, 0
        rng = self.headers.get("Range")
        if rng and rng.startswith("bytes="):
            start = int(rng[6:].split("-")[0])
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(data) - start))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        try:
            for i in range(start, len(data), 1 << 14):
                self.wfile.write(data[i:i + (1 << 14)])
                time.sleep(self.delay)
        except (BrokenPipeError, ConnectionResetError):
            pass


@pytest.fixture
def slow_server():
    payload = np.random.default_rng(1).integers(0, 256, 6 << 20, dtype=np.uint8).tobytes()
    handler = type("H", (_SlowRangeHandler,), {"payload": payload})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}/real_test.zip", payload
    server.shutdown()
    server.server_close()


def test_download_killed_midway_resumes(tmp_path, slow_server):
    url, payload = slow_server
    sha = hashlib.sha256(payload).hexdigest()
    out = tmp_path / "raw" / "real_test.zip"
    part = out.with_name(out.name + ".part")
    args = ["download", "--url", url, "--sha256", sha, "--out", out, "--no-progress"]
    delay = random.uniform(0.0, 0.6)
    rc = kill_after(args, delay, ready=lambda: part.exists() and part.stat().st_size > 0)
    assert rc == -signal.SIGKILL, f"the download finished before the kill ({delay:.2f} s)"
    assert not out.exists(), "a half-downloaded archive is visible under its final name"
    assert 0 < part.stat().st_size < len(payload)
    yopo(args)
    assert out.read_bytes() == payload and not part.exists()
    # Killed just before the final rename: the verified .part is completed on the next run.
    out.unlink()
    assert kill_at_replace(args, 1) == -signal.SIGKILL and not out.exists()
    yopo(args)
    assert out.read_bytes() == payload and temps_under(tmp_path) == []


# --------------------------------------------------------------------------- extraction


def _make_archive(folder: Path) -> Path:
    rng = np.random.default_rng(2)
    p = folder / "camera_val.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as zf:
        for i in range(40):
            zf.writestr(f"val/{i // 10:05d}/{i % 10:04d}_color.png", rng.integers(0, 256, 60_000, dtype=np.uint8).tobytes())
            zf.writestr(f"val/{i // 10:05d}/{i % 10:04d}_meta.txt", f"1 {1 + i % 6} model_{i}\n")
    return p


def _extraction_runs(tmp_path: Path, archive: Path) -> tuple[dict, list[tuple[int, dict]]]:
    dest = tmp_path / "data" / "camera25"
    args = ["download", "--extract", archive, "--dest", dest, "--subdir", "CAMERA", "--marker", dest / "done.json"]
    n = count_replaces(args)  # also the uninterrupted reference run
    reference = tree(dest)
    assert n >= 80 and "done.json" in reference
    runs = []
    for k in (n // 2, n):
        shutil.rmtree(dest)
        assert kill_at_replace(args, k) == -signal.SIGKILL
        assert not (dest / "done.json").exists(), f"kill at rename {k}/{n}: the marker says complete"
        yopo(args)
        yio.clean_stale_temps(dest)
        runs.append((k, tree(dest)))
    return reference, runs


@pytest.fixture(scope="module")
def extraction_runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("extraction")
    return _extraction_runs(tmp, _make_archive(tmp))


def test_extraction_killed_is_never_marked_complete_and_reruns(extraction_runs):
    reference, runs = extraction_runs
    for k, got in runs:
        for name, fp in reference.items():
            assert got.get(name) == fp, f"extraction killed at rename {k}: {name} differs after the re-run"


def test_extraction_rerun_leaves_no_staging_folder(extraction_runs):
    reference, runs = extraction_runs
    for k, got in runs:
        extra = sorted({name.split("/")[0] for name in set(got) - set(reference)})
        assert not extra, f"extraction killed at rename {k}: left {extra} in the dataset folder"


# --------------------------------------------------------------------------- evaluation


def _result_pickles(folder: Path, n: int = 6) -> Path:
    """Community-format result pickles (predictions = perturbed GT) for ``n`` images."""
    import pickle

    from yopo.geometry.rotations import random_rotation

    rng = np.random.default_rng(3)
    folder.mkdir(parents=True)
    for i in range(n):
        k = 3
        R = np.stack([random_rotation(rng) for _ in range(k)])
        size = rng.uniform(0.05, 0.3, (k, 3))
        s = np.linalg.norm(size, axis=1)
        RT = np.tile(np.eye(4), (k, 1, 1))
        RT[:, :3, :3] = R * s[:, None, None]
        RT[:, :3, 3] = rng.uniform(-0.2, 0.2, (k, 3)) + [0, 0, 0.8]
        pred = RT.copy()
        pred[:, :3, 3] += rng.normal(0, 0.01, (k, 3))
        cls = rng.integers(1, 7, k)
        d = {"image_path": f"Real/test/scene_1/{i:04d}", "gt_class_ids": cls, "gt_RTs": RT,
             "gt_scales": size / s[:, None], "gt_handle_visibility": np.ones(k, np.int64),
             "pred_class_ids": cls, "pred_scores": rng.uniform(0.2, 1.0, k), "pred_RTs": pred,
             "pred_scales": size / s[:, None]}
        (folder / f"results_test_scene_1_{i:04d}.pkl").write_bytes(pickle.dumps(d))
    return folder


def test_evaluation_killed_resumes(tmp_path):
    pkls = _result_pickles(tmp_path / "pkls")
    out = tmp_path / "results" / "metrics.json"
    args = ["evaluate", pkls, "--out", out]
    n = count_replaces(args)  # also the uninterrupted reference run
    reference = tree(out)
    out.unlink()
    k = random.randint(1, n)
    assert kill_at_replace(args, k) == -signal.SIGKILL
    assert not out.exists(), f"kill at rename {k}/{n}: metrics.json exists"
    yopo(args)
    assert_resumed_equal(reference, out, "evaluation")
    leftovers = temps_under(out.parent)
    assert leftovers and sorted(yio.clean_stale_temps(out.parent)) == sorted(leftovers)


def test_table_writing_killed_resumes(tmp_path):
    """Every table file is either absent or complete after a kill; the re-run writes all of them."""
    from .test_bad_input import run_cli

    metrics = tmp_path / "results"
    rc, _, err = run_cli(["evaluate", _result_pickles(tmp_path / "pkls", 3), "--out", metrics / "real275_r50.json"])
    assert rc == 0, err
    out = tmp_path / "tables"
    args = ["tables", "--metrics-dir", metrics, "--out", out]
    n = count_replaces(args)
    reference = tree(out)
    assert n >= 3 and len(reference) >= 3
    shutil.rmtree(out)
    k = random.randint(2, n)
    assert kill_at_replace(args, k) == -signal.SIGKILL
    partial = {k: v for k, v in (tree(out) if out.exists() else {}).items()
               if not yio.is_temp_name(k.rsplit("/", 1)[-1])}  # temporaries are recognisably unfinished
    assert len(partial) < len(reference)
    for name, fp in partial.items():
        assert reference.get(name) == fp, f"kill at rename {k}/{n}: {name} is incomplete or differs"
    yopo(args)
    yio.clean_stale_temps(out)
    assert_resumed_equal(reference, out, f"tables killed at rename {k}/{n}")


# --------------------------------------------------------------------------- slow: data, model stages


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    """A tiny synthetic dataset, its indices, a tiny params file and an init checkpoint."""
    import yaml

    from yopo.data.synthetic import generate_dataset

    from .test_bad_input import TINY, deep_merge

    root = tmp_path_factory.mktemp("interrupts")
    params = root / "params.yaml"
    base = yaml.safe_load((REPO / "params.yaml").read_text(encoding="utf-8"))
    small = deep_merge(TINY, {"train": {"epochs": 2, "batch_size_per_gpu": 1, "global_batch_size": 1,
                                        "checkpoint_every_steps": 2}})
    params.write_text(yaml.safe_dump(deep_merge(base, small), sort_keys=False), encoding="utf-8")
    data = root / "syn"
    generate_dataset(data, "real", "train", 12, seed=0, width=160, height=120)
    generate_dataset(data, "real", "test", 4, seed=0, width=160, height=120)
    yopo(["prepare", "--dataset", "synthetic_real", "--split", "test", "--root", data, "--out", root / "idx_test",
          "--params", params, "--no-progress"])
    yopo(["prepare", "--dataset", "synthetic_real", "--split", "train", "--root", data, "--out",
          root / "idx_train", "--params", params, "--no-progress"])
    yopo(["init", "--from-scratch", "--params", params, "--out", root / "init.pt"])
    return {"root": root, "params": params, "data": data, "idx_test": root / "idx_test",
            "idx_train": root / "idx_train", "init": root / "init.pt"}


def _synth_runs(tmp_path: Path) -> tuple[dict, list[tuple[int, dict]]]:
    out = tmp_path / "data" / "synthetic_src" / "real_test"
    args = ["synth", "--out", out, "--flavour", "real", "--split", "test", "--num", 6, "--width", 96,
            "--height", 72, "--quiet"]
    n = count_replaces(args)
    reference = tree(out)
    runs = []
    for k in sorted({n // 2, n - 1}):
        shutil.rmtree(out)
        assert kill_at_replace(args, k) == -signal.SIGKILL
        yopo(args)
        runs.append((k, tree(out)))
    return reference, runs


@pytest.fixture(scope="module")
def synth_runs(tmp_path_factory):
    return _synth_runs(tmp_path_factory.mktemp("synth"))


@pytest.mark.slow
def test_synthetic_generation_killed_resumes(synth_runs):
    reference, runs = synth_runs
    for k, got in runs:
        for name, fp in reference.items():
            if name.endswith(".json") and name.startswith("synthetic_"):
                continue  # the run summary counts skipped scenes: it legitimately differs after a resume
            assert got.get(name) == fp, f"synth killed at rename {k}: {name} differs after the re-run"


@pytest.mark.slow
def test_synthetic_rerun_leaves_no_temporary_scene(synth_runs):
    reference, runs = synth_runs
    for k, got in runs:
        extra = sorted(name for name in set(got) - set(reference) if "/." in "/" + name)
        assert not extra, f"synth killed at rename {k}: left {extra[:3]}"


@pytest.mark.slow
def test_preparation_killed_resumes(tmp_path, pipeline):
    out = tmp_path / "index" / "synthetic_real_train"
    args = ["prepare", "--dataset", "synthetic_real", "--split", "train", "--root", pipeline["data"],
            "--out", out, "--params", pipeline["params"], "--no-progress"]
    n = count_replaces(args)
    reference = tree(out)
    for k in sorted({1, n // 2, n}):
        shutil.rmtree(out)
        assert kill_at_replace(args, k) == -signal.SIGKILL
        assert not out.exists() or tree(out) == reference, f"kill at rename {k}: a partial index is visible"
        yopo(args)
        assert_resumed_equal(reference, out, f"preparation killed at rename {k}/{n}")
    shutil.rmtree(out)
    delay = random.uniform(0.5, 3.0)
    rc = kill_after(args, delay)
    assert not out.exists() or tree(out) == reference, f"killed after {delay:.2f} s: a partial index is visible"
    yopo(args)
    assert_resumed_equal(reference, out, f"preparation killed after {delay:.2f} s (rc {rc})")


@pytest.mark.slow
def test_training_killed_resumes(tmp_path, pipeline):
    """Kill at a random checkpoint/log write; --resume gives the uninterrupted run's weights bitwise."""
    import torch

    run = tmp_path / "runs" / "tiny"
    args = ["train", "--params", pipeline["params"], "--train-index", pipeline["idx_train"], "--out", run,
            "--init", pipeline["init"], "--device", "cpu", "--resume"]
    n = count_replaces(args)
    a = yio.safe_torch_load(run / "model.pt")["model"]
    shutil.rmtree(run)
    k = random.randint(2, n - 1)
    assert kill_at_replace(args, k) == -signal.SIGKILL
    assert not (run / "model.pt").exists(), f"kill at rename {k}/{n}: a final model.pt exists"
    yopo(args)
    b = yio.safe_torch_load(run / "model.pt")["model"]
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), f"kill at rename {k}/{n}: {key} differs after resume"


@pytest.mark.slow
def test_prediction_killed_resumes(tmp_path, pipeline):
    out = tmp_path / "results" / "preds.npz"
    args = ["predict", "--checkpoint", pipeline["init"], "--index", pipeline["idx_test"], "--out", out,
            "--params", pipeline["params"], "--device", "cpu"]
    n = count_replaces(args)
    reference = tree(out)
    out.unlink()
    for k in range(1, n + 1):
        assert kill_at_replace(args, k) == -signal.SIGKILL
        assert not out.exists(), f"kill at rename {k}/{n}: predictions exist"
    yopo(args)
    assert_resumed_equal(reference, out, "prediction")


# --------------------------------------------------------------------------- slow: the Snakemake chain

SNAKE_TARGET = "results/index/synthetic_real_test"


def _snake_workdir(root: Path) -> Path:
    """A copy of the workflow (Snakefile, rules, schema, params) with a tiny synthetic dataset."""
    import yaml

    root.mkdir(parents=True)
    shutil.copy(REPO / "Snakefile", root / "Snakefile")
    shutil.copytree(REPO / "workflow", root / "workflow")
    params = yaml.safe_load((REPO / "params.yaml").read_text(encoding="utf-8"))
    syn = params["data"]["synthetic"]
    syn.update(width=160, height=120, real={"train": 4, "test": 4}, camera={"train": 4, "test": 0})
    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False), encoding="utf-8")
    return root


def _snakemake(workdir: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).parent / "snakemake"), SNAKE_TARGET, "-j1", "--nolock", *extra],
                          cwd=workdir, env=ENV, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_snakemake_chain_killed_and_rerun(tmp_path):
    """SIGKILL the whole Snakemake process group at a random time during synth -> pack -> download ->
    extract -> prepare; re-running the same target completes with the uninterrupted run's index."""
    ref = _snake_workdir(tmp_path / "ref")
    t0 = time.time()
    res = _snakemake(ref)
    wall = time.time() - t0
    assert res.returncode == 0, res.stderr[-3000:]
    reference = tree(ref / SNAKE_TARGET)
    run = _snake_workdir(tmp_path / "run")
    delay = random.uniform(0.2, 0.9) * wall
    proc = subprocess.Popen([str(Path(sys.executable).parent / "snakemake"), SNAKE_TARGET, "-j1"], cwd=run, env=ENV,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    time.sleep(delay)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    assert not (run / SNAKE_TARGET).exists() or tree(run / SNAKE_TARGET) == reference
    res = _snakemake(run)
    if res.returncode != 0 and "IncompleteFilesException" in res.stderr:
        # The kill fell while a job ran, or between its end and Snakemake's bookkeeping: Snakemake
        # flags the outputs and asks for --rerun-incomplete. A directory output is then complete (only
        # Snakemake's `.snakemake_timestamp` marker, written after the job, may be missing) or a
        # resumable prefix (synth writes scene by scene, each atomically): every finished file in it
        # must equal the reference's, and the re-run below must complete it.
        flagged = res.stderr.split("Incomplete files:", 1)[1].strip().split("\n\n", 1)[0].split()
        for rel in flagged:
            p = run / rel
            if p.exists():
                expected = tree(ref / rel)
                for k, fp in finished_files(tree(p)).items():
                    assert expected.get(k) == fp, f"{rel}: {k} is flagged incomplete and differs from the reference"
        res = _snakemake(run, "--rerun-incomplete")
    assert res.returncode == 0, f"killed after {delay:.1f} s: re-run failed:\n{res.stderr[-3000:]}"
    assert_resumed_equal(reference, run / SNAKE_TARGET, f"Snakemake chain killed after {delay:.1f} s of {wall:.1f} s")


@pytest.mark.slow
def test_predict_uses_the_params_recorded_by_training(tmp_path, pipeline):
    run = tmp_path / "run"
    yopo(["train", "--params", pipeline["params"], "--train-index", pipeline["idx_test"], "--out", run,
          "--init", pipeline["init"], "--device", "cpu", "--set", "train.epochs=1"])
    res = yopo(["predict", "--checkpoint", run / "model.pt", "--index", pipeline["idx_test"],
                "--out", tmp_path / "preds.npz", "--device", "cpu"], check=False)
    assert res.returncode == 0, res.stderr[-2000:]
