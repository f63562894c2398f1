"""``python -m yopo`` commands: the dispatcher's exit codes, the flag checks of yopo.commands, and
what each command passes on or writes (flags that override params, sources entries, --image-id,
--viz-count/--viz-max, --seed/--height).

Commands run in-process through ``yopo.cli.main``; where the expensive part (a checkpoint, a
benchmark) is not the point, it is replaced by a fake that records what it was given.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cli_helpers import one_error, run_cli
from yopo.cli import main
from yopo.io import ConfigError

cv2 = pytest.importorskip("cv2")


def _record(image_id: str, n: int = 1) -> dict:
    """``n`` GT boxes in front of the REAL camera, predicted exactly (scores 0.9, 0.8, ...)."""
    R = np.repeat(np.eye(3)[None], n, 0)
    t = np.array([[0.05 * i - 0.05, 0.0, 0.8] for i in range(n)])
    size = np.full((n, 3), 0.1)
    cls = np.arange(1, n + 1)
    return {"image_id": image_id, "gt_class_ids": cls, "gt_R": R, "gt_t": t, "gt_size": size,
            "gt_handle_visibility": np.ones(n, int), "pred_class_ids": cls, "pred_scores": 0.9 - 0.1 * np.arange(n),
            "pred_R": R, "pred_t": t, "pred_size": size}


@pytest.fixture
def two_images(tmp_path) -> tuple[Path, Path]:
    """A predictions file of images s/0000 and s/0001 and an image root holding both."""
    from yopo.evaluation.io import write_predictions

    (tmp_path / "img" / "s").mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(tmp_path / "img" / "s" / f"{i:04d}_color.png"), np.zeros((48, 64, 3), np.uint8))
    write_predictions(tmp_path / "p.npz", [_record("s/0000", 2), _record("s/0001", 3)])
    return tmp_path / "p.npz", tmp_path / "img"


# --------------------------------------------------------------------------- yopo.cli


def test_no_command_prints_help_and_exits_1(capsys):
    rc, out, _ = run_cli([], capsys)
    assert rc == 1 and "COMMAND" in out


def test_an_interrupted_command_exits_130(monkeypatch, capsys):
    import yopo.commands.validate as validate

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(validate, "run", interrupted)
    rc, _, err = run_cli(["validate"], capsys)
    assert rc == 130 and err.strip() == "interrupted"


def test_only_an_absent_command_module_is_skipped(monkeypatch):
    """A command whose module is not installed is left out; a command whose module fails to import one
    of its own dependencies is an error, not a silently missing command."""
    import importlib

    import yopo.cli as cli

    real = importlib.import_module

    def fake(missing_module: str, missing_name: str):
        def import_module(name):
            if name == missing_module:
                raise ModuleNotFoundError(f"No module named {missing_name!r}", name=missing_name)
            return real(name)

        return SimpleNamespace(import_module=import_module)

    monkeypatch.setattr(cli, "importlib", fake("yopo.commands.tables", "yopo.commands.tables"))
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert "tables" not in sub.choices and "viz" in sub.choices
    monkeypatch.setattr(cli, "importlib", fake("yopo.commands.viz", "cv2"))
    with pytest.raises(ModuleNotFoundError, match="cv2"):
        cli.build_parser()


# --------------------------------------------------------------------------- yopo.commands checks


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_check_min_refuses_non_finite_values(value):
    from yopo.commands import check_min

    with pytest.raises(ConfigError, match=f"--timeout {value}: must be more than 0"):
        check_min(value, "--timeout", 0, strict=True)
    with pytest.raises(ConfigError, match=f"--retries {value}: must be at least 0"):
        check_min(value, "--retries", 0)


def test_download_refuses_a_nan_timeout(tmp_path, capsys):
    (tmp_path / "src.bin").write_bytes(b"x")
    rc, _, err = run_cli(["download", "--url", (tmp_path / "src.bin").as_uri(), "--out", tmp_path / "d.bin",
                       "--timeout", "nan", "--no-progress"], capsys)
    assert rc == 2 and not (tmp_path / "d.bin").exists()
    one_error(err, "--timeout nan")


def test_check_output_accepts_what_can_be_written(tmp_path):
    from yopo.commands import check_output

    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    check_output(str(tmp_path / "afile"))  # an existing file output is replaced
    check_output(str(tmp_path / "adir"), folder=True)  # an existing folder output is written into
    check_output(str(tmp_path / "new" / "deeper" / "x.json"))  # missing folders are made
    check_output(None)
    for path, folder, what in ((tmp_path / "afile" / "x.json", False, "is a file, not a folder"),
                               (tmp_path / "afile" / "sub" / "x.json", False, "is a file, not a folder"),
                               (tmp_path / "afile" / "sub", True, "is a file, not a folder"),
                               (tmp_path / "adir", False, "is a folder"),
                               (tmp_path / "afile", True, "is a file; give a folder")):
        with pytest.raises(ConfigError, match=what):
            check_output(str(path), folder=folder)


def test_tables_writes_into_an_existing_folder(tmp_path, capsys):
    (tmp_path / "metrics").mkdir()
    (tmp_path / "t").mkdir()
    rc, _, err = run_cli(["tables", "--metrics-dir", tmp_path / "metrics", "--out", tmp_path / "t"], capsys)
    assert rc == 0, err
    assert (tmp_path / "t" / "table2_comparison.md").is_file()


# --------------------------------------------------------------------------- bench


@pytest.mark.parametrize("argv, names", [
    (["--warmup", "-1"], ["--warmup -1"]),
    (["--input-size", "64", "0"], ["--input-size 64 0"]),
    (["--out", "{tmp}"], ["--out", "is a folder"]),
])
def test_bench_refuses_bad_flags_before_timing(monkeypatch, tmp_path, capsys, argv, names):
    import yopo.bench

    def never(*args, **kwargs):
        raise AssertionError("benchmark_model called")

    monkeypatch.setattr(yopo.bench, "benchmark_model", never)
    rc, _, err = run_cli(["bench", "--variant", "tiny", "--images", "1", "--device", "cpu",
                       *[a.format(tmp=tmp_path) for a in argv]], capsys)
    assert rc == 2, err
    one_error(err, *names)


# --------------------------------------------------------------------------- download


def _sources(tmp_path, **entry) -> Path:
    import yaml

    p = tmp_path / "sources.yaml"
    p.write_text(yaml.safe_dump({"ds": {"archives": {"a.zip": entry}}}), encoding="utf-8")
    return p


def _zip(tmp_path) -> Path:
    import zipfile

    p = tmp_path / "a.zip"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("top/x.txt", "x")
    return p


def test_download_usage_errors_name_the_missing_flags(tmp_path, capsys):
    rc, _, err = run_cli(["download", "--pack", tmp_path, "--flavour", "real"], capsys)
    assert rc == 2
    one_error(err, "--pack needs --flavour and --out")
    src = _sources(tmp_path, url=None, sha256=None, dest="D", strip=True)
    rc, _, err = run_cli(["download", "--sources", src, "--dataset", "ds", "--out", tmp_path / "o.zip"], capsys)
    assert rc == 2
    one_error(err, "--sources needs --dataset and --archive")


def test_extract_takes_dest_and_strip_from_a_sources_entry_without_url(tmp_path, capsys):
    """HouseCat6D's archives have url: null (placed by hand): extraction still uses the entry."""
    archive = _zip(tmp_path)
    src = _sources(tmp_path, url=None, sha256=None, dest="Sub", strip=False)
    rc, _, err = run_cli(["download", "--sources", src, "--dataset", "ds", "--archive", "a.zip", "--extract", archive,
                       "--dest", tmp_path / "data"], capsys)
    assert rc == 0, err
    assert (tmp_path / "data" / "Sub" / "top" / "x.txt").read_text() == "x"  # strip: false keeps top/


@pytest.mark.parametrize("null", ["null", "None", ""])
def test_sha256_null_on_the_command_line_means_not_given(tmp_path, capsys, null):
    (tmp_path / "src.bin").write_bytes(b"payload")
    rc, _, err = run_cli(["download", "--url", (tmp_path / "src.bin").as_uri(), "--sha256", null,
                       "--out", tmp_path / "d.bin", "--no-progress"], capsys)
    assert rc == 0, err
    assert (tmp_path / "d.bin").read_bytes() == b"payload"


def test_download_enforces_the_sources_entry_sha256(tmp_path, capsys):
    (tmp_path / "src.bin").write_bytes(b"payload")
    url = (tmp_path / "src.bin").as_uri()
    src = _sources(tmp_path, url=url, sha256="0" * 64, dest="D", strip=True)
    rc, _, err = run_cli(["download", "--sources", src, "--dataset", "ds", "--archive", "a.zip", "--out",
                       tmp_path / "d.bin", "--no-progress", "--retries", "0"], capsys)
    assert rc == 2 and not (tmp_path / "d.bin").exists(), err
    good = _sources(tmp_path, url=url, sha256=hashlib.sha256(b"payload").hexdigest(), dest="D", strip=True)
    rc, _, err = run_cli(["download", "--sources", good, "--dataset", "ds", "--archive", "a.zip", "--out",
                       tmp_path / "d.bin", "--no-progress"], capsys)
    assert rc == 0 and (tmp_path / "d.bin").read_bytes() == b"payload", err


# --------------------------------------------------------------------------- evaluate


def test_evaluate_flags_override_the_params_selection(tmp_path, capsys):
    from yopo.evaluation.io import load_results
    from yopo.evaluation.nocs_metrics import evaluate, get_protocol

    from yopo.evaluation.io import write_predictions

    write_predictions(tmp_path / "p.npz", [_record("a", 3), _record("b", 2)])
    out = tmp_path / "m.json"
    rc, _, err = run_cli(["evaluate", tmp_path / "p.npz", "--out", out, "--top-n", "1", "--score-threshold", "0.75"],
                      capsys)
    assert rc == 0, err
    m = json.loads(out.read_text())
    assert m["top_n"] == 1 and m["score_threshold"] == 0.75
    proto = get_protocol("nocs")
    ref = evaluate(load_results([tmp_path / "p.npz"], categories=proto.categories), proto, score_threshold=0.75,
                   top_n=1)
    assert m["mean"] == ref["mean"]


def test_evaluate_convention_flag_overrides_the_params(tmp_path, capsys):
    """[sR|t] result pickles: auto (params.yaml's evaluation.convention) reads them; --convention metric refuses."""
    import pickle

    k = 2
    size = np.array([[0.1, 0.2, 0.1], [0.2, 0.1, 0.1]])
    s = np.linalg.norm(size, axis=1)
    RT = np.tile(np.eye(4), (k, 1, 1))
    RT[:, :3, :3] = np.eye(3) * s[:, None, None]
    RT[:, :3, 3] = [[-0.1, 0.0, 0.8], [0.1, 0.0, 0.9]]
    d = {"image_path": "Real/test/scene_1/0000", "gt_class_ids": np.array([1, 2]), "gt_RTs": RT,
         "gt_scales": size / s[:, None], "gt_handle_visibility": np.ones(k, np.int64), "pred_class_ids": np.array([1, 2]),
         "pred_scores": np.array([0.9, 0.8]), "pred_RTs": RT, "pred_scales": size / s[:, None]}
    (tmp_path / "results_test_scene_1_0000.pkl").write_bytes(pickle.dumps(d))
    pkl = tmp_path / "results_test_scene_1_0000.pkl"
    rc, _, err = run_cli(["evaluate", pkl, "--out", tmp_path / "a.json"], capsys)
    assert rc == 0, err
    rc, _, err = run_cli(["evaluate", pkl, "--out", tmp_path / "m.json", "--convention", "metric"], capsys)
    assert rc == 2 and not (tmp_path / "m.json").exists()
    one_error(err, "--convention srt or auto")


@pytest.mark.parametrize("n", [5, 6])
def test_evaluate_lists_at_most_five_source_files(tmp_path, capsys, n):
    from yopo.evaluation.io import write_predictions

    for i in range(n):
        write_predictions(tmp_path / f"p{i}.npz", [_record(f"img{i}")])
    out = tmp_path / "out" / "m.json"
    rc, _, err = run_cli(["evaluate", *[tmp_path / f"p{i}.npz" for i in range(n)], "--out", out], capsys)
    assert rc == 0, err
    listed = json.loads(out.read_text())["source_files"]
    names = [str(tmp_path / f"p{i}.npz") for i in range(5)]
    assert listed == (names if n == 5 else names + ["... 6 files in all"])


def test_evaluate_draws_viz_count_images_into_an_existing_viz_dir(two_images, tmp_path, capsys):
    preds, root = two_images
    viz = tmp_path / "v"
    viz.mkdir()
    rc, out, err = run_cli(["evaluate", preds, "--out", tmp_path / "m.json", "--image-root", root, "--viz-dir", viz,
                         "--viz-count", "1"], capsys)
    assert rc == 0, err
    assert [p.name for p in viz.iterdir()] == ["s_0000_cuboids.png"] and f"{viz}: 1 visualisations" in out


# --------------------------------------------------------------------------- viz


def test_viz_draws_only_the_named_images(two_images, tmp_path, capsys):
    preds, root = two_images
    rc, out, err = run_cli(["viz", preds, "--image-root", root, "--out", tmp_path / "v", "--image-id", "s/0001"],
                        capsys)
    assert rc == 0, err
    assert sorted(p.name for p in (tmp_path / "v").iterdir()) == ["s_0001_cuboids.png"]
    assert out.split() == [str(tmp_path / "v" / "s_0001_cuboids.png")]


def test_viz_names_the_predictions_file_of_an_unknown_image_id(two_images, tmp_path, capsys):
    preds, root = two_images
    rc, out, err = run_cli(["viz", preds, "--image-root", root, "--out", tmp_path / "v", "--image-id", "s/0009"], capsys)
    assert rc == 2 and out == "" and not (tmp_path / "v").exists()
    one_error(err, f"{preds}: image 's/0009' is not in the predictions")


# --------------------------------------------------------------------------- init


def test_init_gives_the_heads_model_num_classes_over_the_category_set(tmp_path, capsys):
    from yopo.model import checkpoints as ck

    out = tmp_path / "init.pth"
    rc, _, err = run_cli(["init", "--from-scratch", "--variant", "tiny", "--set", "model.num_classes=3",
                       "--categories", "housecat", "--out", out], capsys)
    assert rc == 0, err
    assert ck.load_state_dict_file(out)["transformer.decoder.class_embed.0.weight"].shape[0] == 3


def test_init_fetch_of_an_unknown_source_names_it(tmp_path, capsys):
    rc, _, err = run_cli(["init", "--fetch", "nope", "--dest", tmp_path / "w.pth"], capsys)
    assert rc == 2 and not (tmp_path / "w.pth").exists()
    one_error(err, "unknown source 'nope'", "--list")


# --------------------------------------------------------------------------- predict


@pytest.mark.parametrize("argv, names", [
    (["--index", "{tmp}", "--batch-size", "0"], ["--batch-size 0: must be at least 1"]),
    (["--index", "{tmp}", "--nms-iou", "1"], ["--nms-iou 1.0"]),
    (["{tmp}/a.png", "--index", "{tmp}", "--intrinsics", "real"], ["give either image files/folders or --index"]),
])
def test_predict_usage_errors_come_before_the_checkpoint(tmp_path, capsys, argv, names):
    rc, _, err = run_cli(["predict", "--checkpoint", tmp_path / "no.pt", "--out", tmp_path / "p.npz",
                       *[a.format(tmp=tmp_path) for a in argv]], capsys)
    assert rc == 2
    one_error(err, *names)


class _Stop(Exception):
    pass


@pytest.mark.parametrize("argv, threshold", [
    (["--index", "{tmp}"], None),  # index mode: evaluation.score_threshold of the params (the predictor's default)
    (["{tmp}/a.png", "--intrinsics", "real"], 0.3),  # images mode: a few useful detections
    (["--index", "{tmp}", "--score-threshold", "0.05"], 0.05),
])
def test_predict_passes_the_mode_s_score_threshold(monkeypatch, tmp_path, argv, threshold):
    import yopo.predict as P

    seen = {}

    def from_checkpoint(checkpoint, params, variant, device, top_n, score_threshold, *rest):
        seen["threshold"] = score_threshold
        raise _Stop

    monkeypatch.setattr(P.Predictor, "from_checkpoint", from_checkpoint)
    with pytest.raises(_Stop):
        main(["predict", "--checkpoint", str(tmp_path / "c.pt"), "--out", str(tmp_path / "p.out"),
              *[a.format(tmp=tmp_path) for a in argv]])
    assert seen == {"threshold": threshold}


@pytest.mark.parametrize("viz_max, drawn", [(None, 4), ("0", 0), ("2", 2)])
def test_predict_index_draws_at_most_viz_max_images(monkeypatch, tmp_path, viz_max, drawn):
    import yopo.evaluation.io
    import yopo.predict as P
    import yopo.viz
    from yopo.categories import NOCS

    opts = SimpleNamespace(top_n=5, score_threshold=None, mode="pairs", nms_iou=None, nms_class_wise=False)
    predictor = SimpleNamespace(options=opts, device="cpu", input_size=None, categories=NOCS,
                                params={"evaluation": {"viz_score_threshold": 0.3}})
    monkeypatch.setattr(P.Predictor, "from_checkpoint", lambda *a, **k: predictor)
    monkeypatch.setattr(P, "predict_index", lambda *a, **k: ([], SimpleNamespace(root=tmp_path)))
    monkeypatch.setattr(yopo.evaluation.io, "write_predictions", lambda *a, **k: None)
    counts = []
    monkeypatch.setattr(yopo.viz, "write_examples", lambda records, root, out, n, *a: counts.append(n) or [])
    argv = ["predict", "--index", str(tmp_path), "--checkpoint", str(tmp_path / "c.pt"), "--out",
            str(tmp_path / "p.npz"), "--viz", str(tmp_path / "viz")]
    assert main(argv + ([] if viz_max is None else ["--viz-max", viz_max])) == 0
    assert counts == [drawn] and (tmp_path / "viz").is_dir()


# --------------------------------------------------------------------------- synth


def test_synth_flags_replace_the_params_seed_and_size(tmp_path, capsys):
    from yopo.config import DEFAULT_PARAMS, load_params
    from yopo.data.synthetic import generate_dataset, options_from_params

    syn = load_params(DEFAULT_PARAMS)["data"]["synthetic"]
    assert syn["seed"] != 5 and syn["height"] != 64  # each flag changes something
    rc, _, err = run_cli(["synth", "--out", tmp_path / "cli", "--flavour", "real", "--split", "test", "--num", "1",
                       "--seed", "5", "--width", "80", "--height", "64", "--quiet"], capsys)
    assert rc == 0, err
    generate_dataset(tmp_path / "ref", "real", "test", 1, seed=5, width=80, height=64, progress=False,
                     **options_from_params(syn))
    [cli_png] = sorted((tmp_path / "cli").rglob("*_color.png"))
    ref_png = tmp_path / "ref" / cli_png.relative_to(tmp_path / "cli")
    img = cv2.imread(str(cli_png), cv2.IMREAD_UNCHANGED)
    assert img.shape[:2] == (64, 80)
    assert np.array_equal(img, cv2.imread(str(ref_png), cv2.IMREAD_UNCHANGED))
