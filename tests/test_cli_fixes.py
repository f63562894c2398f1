"""The CLI review's fixes: intrinsics of the drawings, output paths, flag ranges, device strings,
``prepare --out``, and the one-line errors (exit code 2) of the usage mistakes."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from cli_helpers import one_error, run_cli
from yopo.io import ConfigError

cv2 = pytest.importorskip("cv2")


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """A 160x120 REAL-like test set (K = REAL's / 4), its index and its GT as a predictions file."""
    from yopo.data.index import load_index
    from yopo.data.nocs import prepare_nocs
    from yopo.data.synthetic import generate_dataset
    from yopo.evaluation.io import write_predictions

    root = tmp_path_factory.mktemp("cli_fixes")
    generate_dataset(root / "data", "real", "test", 2, seed=3, width=160, height=120)
    prepare_nocs("synthetic_real", "test", root / "data", root / "index", progress=False)
    index = load_index(root / "index")
    recs = []
    for r in index:
        gt = {"gt_class_ids": r.class_id, "gt_R": r.R, "gt_t": r.t, "gt_size": r.size,
              "gt_handle_visibility": r.handle_visible.astype(int)}
        recs.append({"image_id": r.image_id, **gt, **{"pred" + k[2:]: v for k, v in gt.items() if k != "gt_handle_visibility"},
                     "pred_scores": np.ones(len(r.class_id))})
    write_predictions(root / "preds.npz", recs)
    return root


def _corner_pixel(R, t, size, K) -> tuple[int, int]:
    from yopo.geometry.cuboids import cuboid_corners, transform_points

    p = transform_points(cuboid_corners(np.asarray(size, dtype=np.float64)), R, t)[0] @ np.asarray(K).T
    return int(round(p[0] / p[2])), int(round(p[1] / p[2]))


# --------------------------------------------------------------------------- 1. each record's own K


def test_write_examples_draws_a_record_with_its_own_K(tmp_path):
    from yopo.categories import REAL_INTRINSICS, intrinsics_matrix
    from yopo.viz import write_examples

    K = intrinsics_matrix(295.50625, 295.083875, 161.0125, 121.80542)  # a 320x240 image's
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "a_color.png"), np.zeros((240, 320, 3), np.uint8))
    R, t, size = np.eye(3), np.array([-0.1, -0.08, 1.0]), np.array([0.1, 0.1, 0.1])
    rec = {"image_id": "a", "K": K, "gt_class_ids": np.array([1]), "gt_R": R[None], "gt_t": t[None],
           "gt_size": size[None], "pred_class_ids": np.zeros(0, int), "pred_scores": np.zeros(0),
           "pred_R": np.zeros((0, 3, 3)), "pred_t": np.zeros((0, 3)), "pred_size": np.zeros((0, 3))}
    real = intrinsics_matrix(*REAL_INTRINSICS)
    [png] = write_examples([rec], tmp_path / "img", tmp_path / "out", 1, real)  # REAL: only the fallback
    img = cv2.imread(str(png))
    u, v = _corner_pixel(R, t, size, K)
    assert img[v - 1:v + 2, u - 1:u + 2, 1].max() > 150  # the GT (green) corner where K puts it
    u, v = _corner_pixel(R, t, size, real)
    assert 0 <= u < 320 and 0 <= v < 240 and not img[v - 1:v + 2, u - 1:u + 2].any()  # not where REAL's K would


@pytest.mark.parametrize("command", ["viz", "evaluate"])
def test_viz_and_evaluate_take_each_images_K_from_the_index(synth, tmp_path, capsys, command):
    from yopo.data.index import load_index

    if command == "viz":
        argv = ["viz", synth / "preds.npz", "--out", tmp_path / "v", "--count", "1"]
        out_dir = tmp_path / "v"
    else:
        argv = ["evaluate", synth / "preds.npz", "--out", tmp_path / "m.json", "--viz-count", "1"]
        out_dir = tmp_path / "m_viz"
    rc, _, err = run_cli([*argv, "--image-root", synth / "data", "--index", synth / "index"], capsys)
    assert rc == 0, err
    r = load_index(synth / "index")[0]
    img = cv2.imread(str(out_dir / (r.image_id.replace("/", "_") + "_cuboids.png")))
    assert img.shape == (120, 160, 3)
    k = int(np.argmax(r.t[:, 2]))  # a corner of the farthest object: inside the small image
    u, v = _corner_pixel(r.R[k], r.t[k], r.size[k], r.K)
    assert img[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2, 1].max() > 150


def test_an_image_missing_from_the_index_is_named(synth, tmp_path, capsys):
    from yopo.evaluation.io import read_predictions, write_predictions

    recs = read_predictions(synth / "preds.npz")
    recs[0]["image_id"] = "Real/test/scene_9/0000"
    write_predictions(tmp_path / "p.npz", recs)
    rc, _, err = run_cli(["viz", tmp_path / "p.npz", "--image-root", synth / "data", "--out", tmp_path / "v",
                       "--index", synth / "index"], capsys)
    assert rc == 2
    one_error(err, str(synth / "index"), "scene_9/0000")


# --------------------------------------------------------------------------- 2. prepare --out


def test_prepare_refuses_an_out_that_is_not_an_index_and_replaces_an_index(synth, tmp_path, capsys):
    user = tmp_path / "mine"
    user.mkdir()
    (user / "important.txt").write_text("keep")
    (tmp_path / "file.txt").write_text("keep")
    base = ["prepare", "--dataset", "synthetic_real", "--split", "test", "--root", synth / "data", "--no-progress"]
    for out in (user, tmp_path / "file.txt"):
        rc, _, err = run_cli([*base, "--out", out], capsys)
        assert rc == 2
        one_error(err, str(out), "not an annotation index")
    assert (user / "important.txt").read_text() == "keep" and (tmp_path / "file.txt").read_text() == "keep"
    idx = tmp_path / "idx"
    for _ in range(2):  # written, then replaced as a whole
        rc, _, err = run_cli([*base, "--out", idx], capsys)
        assert rc == 0 and (idx / "meta.json").is_file(), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "idx", "mine"]  # no temporaries left


# --------------------------------------------------------------------------- 3. / 8. intrinsics


def test_evaluate_checks_intrinsics_before_writing_metrics(synth, tmp_path, capsys):
    out = tmp_path / "m.json"
    rc, _, err = run_cli(["evaluate", synth / "preds.npz", "--out", out, "--image-root", synth / "data",
                       "--intrinsics", "bogus"], capsys)
    assert rc == 2 and not out.exists()
    one_error(err, "--intrinsics", "bogus")


def test_viz_parses_intrinsics_as_predict_does(synth, tmp_path, capsys):
    from yopo.predict import parse_intrinsics  # the one parser; the viz command's flag goes through it

    with pytest.raises(ConfigError, match="--intrinsics '0,591,320,240': not a pinhole K"):
        parse_intrinsics("0,591,320,240")
    base = ["viz", synth / "preds.npz", "--image-root", synth / "data", "--count", "1"]
    rc, _, err = run_cli([*base, "--out", tmp_path / "v1", "--intrinsics", "0,591,320,240"], capsys)
    assert rc == 2 and not (tmp_path / "v1").exists()
    one_error(err, "--intrinsics", "not a pinhole K")
    (tmp_path / "K.json").write_text(json.dumps({"fx": 147.75, "fy": 147.7, "cx": 80.0, "cy": 60.0}))
    rc, _, err = run_cli([*base, "--out", tmp_path / "v2", "--intrinsics", tmp_path / "K.json"], capsys)
    assert rc == 0 and len(list((tmp_path / "v2").glob("*.png"))) == 1, err


# --------------------------------------------------------------------------- 4. output paths


@pytest.mark.parametrize("command", ["evaluate", "predict", "tables", "viz"])
@pytest.mark.parametrize("bad", ["folder", "under_a_file"])
def test_an_unwritable_output_path_is_one_line_naming_it(synth, tmp_path, capsys, command, bad):
    (tmp_path / "afile").write_text("x")
    (tmp_path / "adir").mkdir()
    wants_folder = command in ("tables", "viz")
    if bad == "folder":  # a file output that is a folder, or a folder output that is a file
        out = tmp_path / ("afile" if wants_folder else "adir")
    else:
        out = tmp_path / "afile" / "sub" / "x.json"
    argv = {"evaluate": ["evaluate", synth / "preds.npz"],
            "predict": ["predict", "--index", synth / "index", "--checkpoint", tmp_path / "no.pt"],
            "tables": ["tables", "--metrics-dir", tmp_path / "adir"],
            "viz": ["viz", synth / "preds.npz", "--image-root", synth / "data"]}[command]
    rc, _, err = run_cli([*argv, "--out", out], capsys)
    assert rc == 2
    one_error(err, f"--out {out}")
    assert (tmp_path / "afile").read_text() == "x" and not any((tmp_path / "adir").iterdir())


# --------------------------------------------------------------------------- 5. device strings


def test_a_bad_device_string_is_a_config_error_naming_the_flag():
    from yopo.predict import resolve_device
    from yopo.train.distributed import DistInfo
    from yopo.train.stage import pick_device

    for call in (lambda: resolve_device("gpu"), lambda: pick_device("gpu", DistInfo())):
        with pytest.raises(ConfigError, match="--device gpu: not a torch device"):
            call()
    assert str(pick_device("cpu", DistInfo())) == "cpu" and str(resolve_device("cpu")) == "cpu"


# --------------------------------------------------------------------------- 6. / 10. flag ranges, usage


@pytest.mark.parametrize("argv, names", [
    (["synth", "--out", "{tmp}/s", "--flavour", "real", "--split", "test", "--seed", "-1", "--quiet"],
     ["--seed -1", "data.synthetic.seed"]),
    (["synth", "--out", "{tmp}/s", "--flavour", "real", "--split", "test", "--num", "-1", "--quiet"], ["--num -1"]),
    (["synth", "--out", "{tmp}/s", "--flavour", "real", "--split", "test", "--width", "0", "--quiet"], ["--width 0"]),
    (["prepare", "--dataset", "synthetic_real", "--split", "test", "--root", "{tmp}", "--out", "{tmp}/i",
      "--workers", "0"], ["--workers 0", "at least 1"]),
    (["bench", "--variant", "tiny", "--images", "1", "--device", "cpu", "--num-classes", "0"], ["--num-classes 0"]),
    (["download", "--url", "file://{tmp}/src.bin", "--out", "{tmp}/d.bin", "--timeout", "0", "--no-progress"],
     ["--timeout 0"]),
    (["download", "--url", "file://{tmp}/src.bin", "--out", "{tmp}/d.bin", "--retries", "-1", "--no-progress"],
     ["--retries -1"]),
    (["download"], ["download needs --url"]),
    (["download", "--extract", "{tmp}/src.bin"], ["--extract needs --dest"]),
    (["init", "--variant", "tiny", "--from-scratch", "--out", "{tmp}/init.json"], ["--out", "init.json"]),
    (["tables", "--metrics-dir", "{tmp}/nometrics", "--out", "{tmp}/t"], ["--metrics-dir", "nometrics"]),
    (["predict", "--index", "{tmp}", "--checkpoint", "{tmp}/no.pt", "--out", "{tmp}/p.npz", "--limit", "0"],
     ["--limit 0"]),
    (["evaluate", "{tmp}/src.npz", "--out", "{tmp}/m.json", "--viz-dir", "{tmp}/vd"], ["--viz-dir", "--image-root"]),
    (["viz", "{tmp}/src.npz", "--image-root", "{tmp}", "--out", "{tmp}/v", "--count", "0"], ["--count 0"]),
])
def test_bad_flag_values_are_one_line_errors(tmp_path, capsys, argv, names):
    (tmp_path / "src.bin").write_bytes(b"x")
    rc, _, err = run_cli([a.format(tmp=tmp_path) for a in argv], capsys)
    assert rc == 2, err
    one_error(err, *names)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["src.bin"]  # nothing written


def test_viz_finding_no_image_is_an_error(synth, tmp_path, capsys):
    rc, out, err = run_cli(["viz", synth / "preds.npz", "--image-root", tmp_path, "--out", tmp_path / "v"], capsys)
    assert rc == 2 and out == ""
    one_error(err, f"--image-root {tmp_path}")


# --------------------------------------------------------------------------- 12. predict's PNGs


def test_predict_index_pngs_are_viz_write_examples(synth, tmp_path, capsys):
    """Evenly spread images, evaluation.viz_score_threshold of the params, yopo viz's drawing."""
    import torch

    from yopo.config import load_params
    from yopo.data.index import load_index
    from yopo.evaluation.io import read_predictions
    from yopo.model import build_model
    from yopo.viz import write_examples

    params = load_params(variant="tiny", overrides=["train.input_size=[160, 120]",
                                                    "evaluation.viz_score_threshold=0.0"])
    torch.manual_seed(0)
    model = build_model(params, num_classes=6)
    ckpt = tmp_path / "model.pt"
    params = {k: v for k, v in params.items() if not k.startswith("_")}
    torch.save({"format": "yopo-model", "version": 1, "model": model.state_dict(),
                "extra": {"params_json": json.dumps(params), "category_set": "nocs"}}, ckpt)
    rc, _, err = run_cli(["predict", "--index", synth / "index", "--checkpoint", ckpt, "--out", tmp_path / "p.npz",
                       "--viz", tmp_path / "viz", "--viz-max", "1", "--top-n", "5", "--device", "cpu"], capsys)
    assert rc == 0, err
    index = load_index(synth / "index")
    [png] = sorted((tmp_path / "viz").iterdir())
    assert png.name == index[0].image_id.replace("/", "_") + "_cuboids.png"
    recs = [{**r, "K": index[i].K, "image_path": index[i].image_path}
            for i, r in enumerate(read_predictions(tmp_path / "p.npz"))]
    [ref] = write_examples(recs, index.root, tmp_path / "ref", 1, None, score_threshold=0.0)
    drawn, expected = cv2.imread(str(png)), cv2.imread(str(ref))
    assert (drawn != expected).any(axis=2).mean() < 0.002  # the same drawing (float32 vs float64 poses aside)
    assert ((drawn[:, :, 2] > 150) & (drawn[:, :, 1] < 100)).sum() > 0  # predictions drawn from score 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q"]))


def test_a_predictions_file_keeps_each_images_K_for_drawing(tmp_path):
    # yopo predict --index records carry the index's K; the .npz keeps it, so viz needs no --intrinsics
    from yopo.evaluation.io import read_predictions, write_predictions
    from yopo.io import DataError

    K = np.array([[295.5, 0.0, 161.3], [0.0, 295.1, 122.1], [0.0, 0.0, 1.0]])
    rec = {"image_id": "scene_1/0000", "gt_class_ids": np.array([1]), "gt_R": np.eye(3)[None],
           "gt_t": np.array([[0.0, 0.0, 1.0]]), "gt_size": np.array([[0.1, 0.2, 0.1]]),
           "pred_class_ids": np.zeros(0, int), "pred_scores": np.zeros(0), "pred_R": np.zeros((0, 3, 3)),
           "pred_t": np.zeros((0, 3)), "pred_size": np.zeros((0, 3)), "K": K}
    K2 = K * [[2.0], [2.0], [1.0]]  # another image size's camera
    write_predictions(tmp_path / "p.npz", [rec, {**rec, "image_id": "scene_1/0001", "K": K2}])
    got = read_predictions(tmp_path / "p.npz")
    assert np.array_equal(got[0]["K"], K) and np.array_equal(got[1]["K"], K2)
    no_k = {k: v for k, v in rec.items() if k != "K"}
    write_predictions(tmp_path / "q.npz", [no_k, rec])  # not every record has K: none is stored
    assert all("K" not in r for r in read_predictions(tmp_path / "q.npz"))
    with pytest.raises(DataError, match=r"image 'scene_1/0000'.*field K must be a finite 3x3 camera matrix"):
        write_predictions(tmp_path / "r.npz", [{**rec, "K": np.zeros((3, 3))}])


def test_a_predictions_file_of_the_other_category_set_names_both_flags(tmp_path):
    from yopo.categories import HOUSECAT
    from yopo.evaluation.io import read_predictions, write_predictions
    from yopo.io import DataError

    rec = {"image_id": "a", "gt_class_ids": np.zeros(0, int), "gt_R": np.zeros((0, 3, 3)), "gt_t": np.zeros((0, 3)),
           "gt_size": np.zeros((0, 3)), "pred_class_ids": np.zeros(0, int), "pred_scores": np.zeros(0),
           "pred_R": np.zeros((0, 3, 3)), "pred_t": np.zeros((0, 3)), "pred_size": np.zeros((0, 3))}
    write_predictions(tmp_path / "p.npz", [rec])
    with pytest.raises(DataError, match=r"field categories is 'nocs' but 'housecat' .*evaluate --protocol or viz "
                                        r"--categories"):
        read_predictions(tmp_path / "p.npz", HOUSECAT)
