"""The bad-input catalogue (issue 9, item 4): each kind of bad input, through the real CLI.

The cases come from ONE table, :data:`catalogue.CATALOGUE` (also rendered into the README).
For every row a builder below makes the bad file from a valid synthetic workspace and
returns the ``python -m yopo`` command line; the test runs it in-process through
``yopo.cli.main`` and asserts: exit code 2, a one-line message naming the file (or option)
and the field, and no partial output (no output file, no temporary left behind).
Controls check that the same commands succeed on the unmodified inputs.
"""

from __future__ import annotations

import contextlib
import copy
import io
import os
import pickle
import shutil
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import yaml

from yopo.cli import main

from .catalogue import CATALOGUE, README, readme_section, render_section

REPO = Path(__file__).resolve().parents[2]

# A CPU-sized model: same architecture as the tiny variant, smaller widths (seconds per command).
TINY = {
    "model": {"backbone": "resnet_tiny", "hidden_dim": 32, "nheads": 4, "enc_layers": 1, "dec_layers": 1,
              "dim_feedforward": 64, "num_queries": 10},
    "train": {"epochs": 1, "input_size": [160, 120], "batch_size_per_gpu": 4, "global_batch_size": 4},
    "data": {"loader": {"num_workers": 0}},
}


def deep_merge(a: dict, b: dict) -> dict:
    out = copy.deepcopy(a)
    for k, v in b.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def run_cli(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as exc:  # argparse errors
            rc = exc.code if isinstance(exc.code, int) else 1
    return rc, out.getvalue(), err.getvalue()


@dataclass
class Workspace:
    root: Path
    params: Path
    data: Path  # synthetic NOCS-format root (Real/train, Real/test, results/, obj_models/)
    idx_test: Path
    init: Path  # tiny init checkpoint (from scratch)
    result_pkl: Path  # a valid community-format result pickle (predictions = GT)
    preds: Path  # a valid predictions .npz


@pytest.fixture(scope="session")
def ws(tmp_path_factory) -> Workspace:
    from yopo.data.synthetic import generate_dataset
    from yopo.evaluation.io import load_results, write_predictions

    root = tmp_path_factory.mktemp("faults_ws")
    params = root / "params.yaml"
    base = yaml.safe_load((REPO / "params.yaml").read_text(encoding="utf-8"))
    params.write_text(yaml.safe_dump(deep_merge(base, TINY), sort_keys=False), encoding="utf-8")
    data = root / "syn"
    for split in ("train", "test"):
        generate_dataset(data, "real", split, 4, seed=0, width=160, height=120)
    idx_test = root / "idx_test"
    rc, _, err = run_cli(["prepare", "--dataset", "synthetic_real", "--split", "test", "--root", data,
                          "--out", idx_test, "--params", params, "--no-progress"])
    assert rc == 0, err
    init = root / "init.pt"
    rc, _, err = run_cli(["init", "--from-scratch", "--params", params, "--out", init])
    assert rc == 0, err
    src = sorted((data / "results").rglob("*.pkl"))[0]
    d = pickle.loads(src.read_bytes())
    d.update(pred_class_ids=d["gt_class_ids"].copy(), pred_scores=np.ones(len(d["gt_class_ids"]), np.float32),
             pred_RTs=d["gt_RTs"].copy(), pred_scales=d["gt_scales"].copy(), pred_bboxes=d["gt_bboxes"].copy())
    result_pkl = root / "result.pkl"
    result_pkl.write_bytes(pickle.dumps(d))
    preds = root / "preds.npz"
    write_predictions(preds, load_results([result_pkl]))
    return Workspace(root, params, data, idx_test, init, result_pkl, preds)


@dataclass
class Case:
    argv: list
    names: list  # file/option strings the message must contain
    outputs: list = field(default_factory=list)  # must not exist afterwards (folders: no files inside)


BUILDERS: dict[str, Callable[[Workspace, Path], Case]] = {}


def builder(case_id: str):
    def deco(fn):
        BUILDERS[case_id] = fn
        return fn

    return deco


# --------------------------------------------------------------------------- params


def _train_argv(ws: Workspace, tmp: Path, params: Path, *extra) -> list:
    return ["train", "--params", params, "--train-index", ws.idx_test, "--out", tmp / "run", "--init", ws.init,
            "--device", "cpu", *extra]


def _bad_params(ws: Workspace, tmp: Path, change: dict) -> Path:
    p = tmp / "params.yaml"
    p.write_text(yaml.safe_dump(deep_merge(yaml.safe_load(ws.params.read_text()), change)), encoding="utf-8")
    return p


@builder("params_misspelt_key")
def _(ws, tmp):
    p = _bad_params(ws, tmp, {"train": {"lr_drp_epochs": [11]}})
    return Case(_train_argv(ws, tmp, p), [str(p)], [tmp / "run"])


@builder("params_wrong_type")
def _(ws, tmp):
    p = _bad_params(ws, tmp, {"train": {"lr": "fast"}})
    return Case(_train_argv(ws, tmp, p), [str(p)], [tmp / "run"])


@builder("params_out_of_range")
def _(ws, tmp):
    p = _bad_params(ws, tmp, {"train": {"epochs": -1}})
    return Case(_train_argv(ws, tmp, p), [str(p)], [tmp / "run"])


@builder("params_unknown_variant")
def _(ws, tmp):
    return Case(_train_argv(ws, tmp, ws.params, "--variant", "tinny"), [str(ws.params)], [tmp / "run"])


@builder("params_misspelt_override")
def _(ws, tmp):
    return Case(_train_argv(ws, tmp, ws.params, "--set", "model.backbon=r50"), [str(ws.params)], [tmp / "run"])


@builder("params_missing_file")
def _(ws, tmp):
    p = tmp / "nope.yaml"
    return Case(_train_argv(ws, tmp, p), [str(p)], [tmp / "run"])


@builder("params_nan")
def _(ws, tmp):
    p = _bad_params(ws, tmp, {"train": {"lr": float("nan")}})
    return Case(_train_argv(ws, tmp, p), [str(p)], [tmp / "run"])


@builder("params_float_for_integer")
def _(ws, tmp):
    p = _bad_params(ws, tmp, {"train": {"warmup_steps": 1000.0}})
    return Case(_train_argv(ws, tmp, p), [str(p)], [tmp / "run"])


@builder("params_duplicate_key")
def _(ws, tmp):
    p = tmp / "params.yaml"
    text = ws.params.read_text(encoding="utf-8")
    assert "\n  lr_drop_epochs:" in text
    p.write_text(text.replace("\n  lr_drop_epochs:", "\n  lr_drop_epochs: [10]\n  lr_drop_epochs:", 1), encoding="utf-8")
    return Case(_train_argv(ws, tmp, p), [str(p)], [tmp / "run"])


@builder("params_malformed_override")
def _(ws, tmp):
    return Case(_train_argv(ws, tmp, ws.params, "--set", "train.adam_betas=[0.9, 0.99"),
                ["train.adam_betas=[0.9, 0.99"], [tmp / "run"])


# --------------------------------------------------------------------------- data (prepare)


def _data_copy(ws: Workspace, tmp: Path) -> Path:
    root = tmp / "syn"
    shutil.copytree(ws.data, root, symlinks=True)
    return root


def _prepare_argv(ws: Workspace, root: Path, tmp: Path, split: str = "test") -> list:
    return ["prepare", "--dataset", "synthetic_real", "--split", split, "--root", root, "--out", tmp / "idx",
            "--params", ws.params, "--no-progress"]


def _frame(root: Path, split: str = "test", frame: str = "0000", suffix: str = "color.png") -> Path:
    return root / "Real" / split / "scene_1" / f"{frame}_{suffix}"


@builder("data_missing_root")
def _(ws, tmp):
    root = tmp / "no_such_dataset"
    return Case(_prepare_argv(ws, root, tmp), [str(root)], [tmp / "idx"])


@builder("data_empty_split")
def _(ws, tmp):
    root = tmp / "syn"
    (root / "Real" / "test" / "scene_1").mkdir(parents=True)
    return Case(_prepare_argv(ws, root, tmp), [str(root / "Real" / "test")], [tmp / "idx"])


@builder("data_truncated_png")
def _(ws, tmp):
    root = _data_copy(ws, tmp)
    p = _frame(root)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    return Case(_prepare_argv(ws, root, tmp), [str(p)], [tmp / "idx"])


@builder("data_image_size_mismatch")
def _(ws, tmp):
    import cv2

    root = _data_copy(ws, tmp)
    p = _frame(root, suffix="mask.png")
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p), cv2.IMREAD_UNCHANGED), (80, 60), interpolation=cv2.INTER_NEAREST))
    return Case(_prepare_argv(ws, root, tmp), [str(p)], [tmp / "idx"])


@builder("data_unknown_class_id")
def _(ws, tmp):
    root = _data_copy(ws, tmp)
    p = _frame(root, suffix="meta.txt")
    lines = p.read_text().splitlines()
    parts = lines[0].split()
    lines[0] = " ".join([parts[0], "9", *parts[2:]])
    p.write_text("\n".join(lines) + "\n")
    return Case(_prepare_argv(ws, root, tmp), [str(p)], [tmp / "idx"])


@builder("data_malformed_meta")
def _(ws, tmp):
    root = _data_copy(ws, tmp)
    p = _frame(root, suffix="meta.txt")
    p.write_text("one can x\n")
    return Case(_prepare_argv(ws, root, tmp), [str(p)], [tmp / "idx"])


@builder("data_mask_meta_disagree")
def _(ws, tmp):
    root = _data_copy(ws, tmp)
    for meta in sorted((root / "Real" / "test").rglob("*_meta.txt")):
        lines = [ln.split() for ln in meta.read_text().splitlines() if ln.strip()]
        meta.write_text("".join(f"{int(a[0]) + 50} {' '.join(a[1:])}\n" for a in lines))
    return Case(_prepare_argv(ws, root, tmp), [str(root / "Real" / "test")], [tmp / "idx"])


def _gt_pickles(root: Path) -> list[Path]:
    return sorted((root / "results").rglob("*.pkl"))


@builder("data_nonrotation_pose")
def _(ws, tmp):
    root = _data_copy(ws, tmp)
    p = _gt_pickles(root)[0]
    d = pickle.loads(p.read_bytes())
    shear = np.eye(4)
    shear[0, 1] = 0.5
    d["gt_RTs"] = d["gt_RTs"] @ shear
    p.write_bytes(pickle.dumps(d))
    return Case(_prepare_argv(ws, root, tmp), [str(p)], [tmp / "idx"])


@builder("data_nan_pose")
def _(ws, tmp):
    root = _data_copy(ws, tmp)
    p = _gt_pickles(root)[0]
    d = pickle.loads(p.read_bytes())
    d["gt_RTs"][:, :3, :3] = np.nan
    p.write_bytes(pickle.dumps(d))
    return Case(_prepare_argv(ws, root, tmp), [str(p)], [tmp / "idx"])


@builder("data_negative_model_size")
def _(ws, tmp):
    root = _data_copy(ws, tmp)
    meta = _frame(root, split="train", suffix="meta.txt").read_text().split()
    p = root / "obj_models" / "real_train" / f"{meta[2]}.txt"
    p.write_text("-0.1 0.2 0.3\n")
    return Case(_prepare_argv(ws, root, tmp, split="train"), [str(p)], [tmp / "idx"])


@builder("data_image_wrong_size_for_K")
def _(ws, tmp):
    import cv2

    root = _data_copy(ws, tmp)
    idx = tmp / "idx_ok"
    rc, _, err = run_cli(["prepare", "--dataset", "synthetic_real", "--split", "test", "--root", root, "--out", idx,
                          "--params", ws.params, "--no-progress"])
    assert rc == 0, err
    for p in sorted((root / "Real" / "test").rglob("*_color.png")):
        cv2.imwrite(str(p), np.zeros((60, 80, 3), np.uint8))
    argv = ["train", "--params", ws.params, "--train-index", idx, "--out", tmp / "run", "--init", ws.init,
            "--device", "cpu"]
    return Case(argv, ["_color.png"], [tmp / "run" / "model.pt", tmp / "run" / "checkpoints"])


@builder("data_not_an_index")
def _(ws, tmp):
    d = tmp / "not_an_index"
    d.mkdir()
    (d / "images.jsonl").write_text("")
    argv = ["train", "--params", ws.params, "--train-index", d, "--out", tmp / "run", "--init", ws.init,
            "--device", "cpu"]
    return Case(argv, [str(d)], [tmp / "run" / "model.pt", tmp / "run" / "checkpoints"])


# --------------------------------------------------------------------------- checkpoints


@builder("ckpt_mismatched_shapes")
def _(ws, tmp):
    other = tmp / "init_wide.pt"
    rc, _, err = run_cli(["init", "--from-scratch", "--params", ws.params, "--set", "model.hidden_dim=64",
                          "--out", other])
    assert rc == 0, err
    argv = ["train", "--params", ws.params, "--train-index", ws.idx_test, "--out", tmp / "run", "--init", other,
            "--device", "cpu"]
    return Case(argv, [str(other)], [tmp / "run" / "model.pt", tmp / "run" / "checkpoints"])


def _predict_index_argv(ws: Workspace, tmp: Path, ckpt: Path) -> list:
    return ["predict", "--checkpoint", ckpt, "--index", ws.idx_test, "--out", tmp / "preds.npz",
            "--params", ws.params, "--device", "cpu"]


@builder("ckpt_other_architecture")
def _(ws, tmp):
    import torch

    p = tmp / "mlp.pth"
    torch.save({"model": torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Linear(8, 2)).state_dict()}, p)
    return Case(_predict_index_argv(ws, tmp, p), [str(p)], [tmp / "preds.npz"])


@builder("ckpt_truncated")
def _(ws, tmp):
    p = tmp / "init_cut.pt"
    p.write_bytes(ws.init.read_bytes()[:5000])
    return Case(_predict_index_argv(ws, tmp, p), [str(p)], [tmp / "preds.npz"])


class _Evil:
    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@builder("ckpt_code_execution")
def _(ws, tmp):
    import torch

    p = tmp / "checkpoint0011_4scale.pth"
    torch.save({"model": {}, "args": _Evil(tmp / "PWNED")}, p)
    return Case(_predict_index_argv(ws, tmp, p), [str(p)], [tmp / "preds.npz", tmp / "PWNED"])


# --------------------------------------------------------------------------- result pickles


def _bad_result(ws: Workspace, tmp: Path, edit: Callable[[dict], None], name: str = "results_bad.pkl") -> Case:
    d = pickle.loads(ws.result_pkl.read_bytes())
    edit(d)
    p = tmp / name
    p.write_bytes(pickle.dumps(d))
    return Case(["evaluate", p, "--out", tmp / "metrics.json", "--params", ws.params], [str(p)],
                [tmp / "metrics.json"])


@builder("results_mismatched_lengths")
def _(ws, tmp):
    return _bad_result(ws, tmp, lambda d: d.update(pred_scores=d["pred_scores"][:1]))


@builder("results_top_n_below_one")
def _(ws, tmp):
    return Case(["evaluate", ws.result_pkl, "--out", tmp / "metrics.json", "--params", ws.params, "--top-n", "-3"],
                ["--top-n -3"], [tmp / "metrics.json"])


@builder("results_nan_pose")
def _(ws, tmp):
    def edit(d):
        d["pred_RTs"][0, 0, 0] = np.nan

    return _bad_result(ws, tmp, edit)


@builder("results_nonrotation_pose")
def _(ws, tmp):
    def edit(d):
        d["pred_RTs"][0, :3, 0] *= -1  # a reflection: det < 0

    return _bad_result(ws, tmp, edit)


@builder("results_unknown_class")
def _(ws, tmp):
    def edit(d):
        d["pred_class_ids"][0] = 7

    return _bad_result(ws, tmp, edit)


@builder("results_negative_size")
def _(ws, tmp):
    def edit(d):
        d["gt_scales"][0] = -d["gt_scales"][0]

    return _bad_result(ws, tmp, edit)


@builder("results_missing_field")
def _(ws, tmp):
    return _bad_result(ws, tmp, lambda d: d.pop("pred_RTs"))


@builder("results_duplicate_image")
def _(ws, tmp):
    a, b = tmp / "results_a.pkl", tmp / "results_b.pkl"
    a.write_bytes(ws.result_pkl.read_bytes())
    b.write_bytes(ws.result_pkl.read_bytes())
    return Case(["evaluate", a, b, "--out", tmp / "metrics.json", "--params", ws.params], [str(b)],
                [tmp / "metrics.json"])


@builder("results_code_execution")
def _(ws, tmp):
    p = tmp / "results_evil.pkl"
    p.write_bytes(pickle.dumps({"gt_class_ids": _Evil(tmp / "PWNED")}))
    return Case(["evaluate", p, "--out", tmp / "metrics.json", "--params", ws.params], [str(p)],
                [tmp / "metrics.json", tmp / "PWNED"])


@builder("results_truncated")
def _(ws, tmp):
    p = tmp / "results_cut.pkl"
    raw = ws.result_pkl.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    return Case(["evaluate", p, "--out", tmp / "metrics.json", "--params", ws.params], [str(p)],
                [tmp / "metrics.json"])


@builder("predictions_unknown_image")
def _(ws, tmp):
    argv = ["viz", ws.preds, "--image-root", ws.data, "--out", tmp / "viz", "--image-id", "Real/test/scene_9/0000"]
    return Case(argv, [], [tmp / "viz"])


# --------------------------------------------------------------------------- download / archives


@builder("download_checksum_mismatch")
def _(ws, tmp):
    src = tmp / "real_test.zip"
    with zipfile.ZipFile(src, "w") as zf:
        zf.writestr("test/a.txt", "payload")
    out = tmp / "raw" / "real_test.zip"
    argv = ["download", "--url", src.as_uri(), "--sha256", "0" * 64, "--out", out, "--no-progress", "--retries", "0"]
    return Case(argv, [src.as_uri()], [out, out.with_name(out.name + ".part")])


@builder("download_corrupt_archive")
def _(ws, tmp):
    p = tmp / "camera_val.zip"
    with zipfile.ZipFile(p, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("val/0000_color.png", b"first member is fine")
        zf.writestr("val/0000_meta.txt", b"1 1 bottle PAYLOAD")
    p.write_bytes(p.read_bytes().replace(b"bottle PAYLOAD", b"bottle PAYLOAX"))
    dest = tmp / "dest"
    return Case(["download", "--extract", p, "--dest", dest, "--marker", tmp / "done.json"], [str(p)],
                [dest, tmp / "done.json"])


@builder("download_unsafe_archive")
def _(ws, tmp):
    p = tmp / "evil.zip"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("data/ok.txt", "fine")
        zf.writestr("../../evil.txt", "zip-slip")
    dest = tmp / "a" / "b" / "dest"
    return Case(["download", "--extract", p, "--dest", dest, "--marker", tmp / "done.json"], [str(p)],
                [dest, tmp / "evil.txt", tmp / "a" / "evil.txt", tmp / "done.json"])


# --------------------------------------------------------------------------- predict (images)


def _image(tmp: Path) -> Path:
    import cv2

    p = tmp / "photo.png"
    cv2.imwrite(str(p), (np.random.default_rng(0).random((120, 160, 3)) * 255).astype(np.uint8))
    return p


@builder("predict_zero_focal")
def _(ws, tmp):
    argv = ["predict", _image(tmp), "--checkpoint", ws.init, "--params", ws.params, "--intrinsics", "0,591,320,240",
            "--out", tmp / "preds.json", "--device", "cpu"]
    return Case(argv, ["--intrinsics"], [tmp / "preds.json"])


@builder("predict_truncated_image")
def _(ws, tmp):
    p = _image(tmp)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    argv = ["predict", p, "--checkpoint", ws.init, "--params", ws.params, "--intrinsics", "real",
            "--out", tmp / "preds.json", "--device", "cpu"]
    return Case(argv, [str(p)], [tmp / "preds.json"])


@builder("data_out_not_an_index")
def _(ws, tmp):
    out = tmp / "idx"  # a user's folder: writing an index there would replace it as a whole
    out.mkdir()
    (out / "notes.txt").write_text("keep", encoding="utf-8")
    return Case(_prepare_argv(ws, ws.data, tmp), [str(out)])


# --------------------------------------------------------------------------- the tests


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".tmp" in p.name or p.name.endswith(".part")]


def _exists_with_files(p: Path) -> bool:
    if p.is_dir():
        return any(q.is_file() or q.is_symlink() for q in p.rglob("*"))
    return p.exists() or p.is_symlink()


def test_catalogue_has_a_builder_per_row():
    ids = [f.id for f in CATALOGUE]
    assert len(ids) == len(set(ids)) and len(ids) >= 20
    assert sorted(BUILDERS) == sorted(ids)


@pytest.mark.parametrize("fault", [
    pytest.param(f, marks=pytest.mark.xfail(strict=True, raises=AssertionError, reason=f.gap)) if f.gap else f
    for f in CATALOGUE
], ids=[f.id for f in CATALOGUE])
def test_bad_input(ws, tmp_path, fault):
    case = BUILDERS[fault.id](ws, tmp_path)
    rc, out, err = run_cli(case.argv)
    assert rc == 2, f"{fault.id}: exit code {rc}, expected 2 (a YopoError)\nstdout: {out}\nstderr: {err}"
    errors = [ln for ln in err.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1, f"{fault.id}: expected one 'error: ' line (the CLI's YopoError message), got: {err}"
    msg = errors[0]
    for s in [*case.names, *fault.names]:
        assert s in msg, f"{fault.id}: {s!r} not named in the message: {msg}"
    for p in case.outputs:
        assert not _exists_with_files(p), f"{fault.id}: partial output {p} exists"
    assert _leftovers(tmp_path) == [], f"{fault.id}: temporaries left behind"


def test_controls_succeed_on_valid_input(ws, tmp_path):
    """The commands of the catalogue succeed on the unmodified inputs (so each fault is what fails)."""
    rc, _, err = run_cli(["evaluate", ws.result_pkl, "--out", tmp_path / "m.json", "--params", ws.params])
    assert rc == 0 and (tmp_path / "m.json").is_file(), err
    rc, _, err = run_cli(["prepare", "--dataset", "synthetic_real", "--split", "train", "--root", ws.data,
                          "--out", tmp_path / "idx", "--params", ws.params, "--no-progress"])
    assert rc == 0 and (tmp_path / "idx" / "meta.json").is_file(), err
    rc, _, err = run_cli(["predict", _image(tmp_path), "--checkpoint", ws.init, "--params", ws.params,
                          "--intrinsics", "real", "--out", tmp_path / "p.json", "--device", "cpu"])
    assert rc == 0 and (tmp_path / "p.json").is_file(), err
    rc, _, err = run_cli(["validate", ws.params])
    assert rc == 0, err


def test_readme_matches_catalogue():
    text = README.read_text(encoding="utf-8")
    assert readme_section(text) == render_section(), (
        "README faults section is out of date: run `python tests/faults/catalogue.py --write`")
