"""`yopo predict`: intrinsics parsing, the image and index modes, batching and resizing invariants."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from yopo.cli import main
from yopo.config import load_params
from yopo.io import ConfigError, DataError
from yopo.predict import Predictor, list_images, parse_intrinsics

from model_files import tiny_params, write_model_file


# --------------------------------------------------------------------------- intrinsics and inputs


def test_parse_intrinsics_forms(tmp_path):
    K = parse_intrinsics("600,610,320.5,240.25")
    assert np.allclose(K, [[600, 0, 320.5], [0, 610, 240.25], [0, 0, 1]])
    assert np.isclose(parse_intrinsics("real")[0, 0], 591.0125)
    assert np.isclose(parse_intrinsics("CAMERA")[1, 2], 239.5)
    (tmp_path / "k.txt").write_text("600 0 320\n0 610 240\n0 0 1\n")
    assert np.allclose(parse_intrinsics(str(tmp_path / "k.txt"))[1], [0, 610, 240])
    (tmp_path / "k.json").write_text(json.dumps({"fx": 1, "fy": 2, "cx": 3, "cy": 4}))
    assert np.allclose(parse_intrinsics(str(tmp_path / "k.json"))[:2, 2], [3, 4])
    np.save(tmp_path / "k.npy", K)
    assert np.allclose(parse_intrinsics(str(tmp_path / "k.npy")), K)


@pytest.mark.parametrize("spec, msg", [
    ("600,610,320", "got 3 numbers"),
    ("a,b,c,d", "fx,fy,cx,cy"),
    ("-600,610,320,240", "not a pinhole K"),
])
def test_parse_intrinsics_rejects_bad_values(spec, msg):
    with pytest.raises(ConfigError, match=msg):
        parse_intrinsics(spec)


def test_parse_intrinsics_rejects_a_bad_file(tmp_path):
    (tmp_path / "k.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(ConfigError, match="got 5 numbers"):
        parse_intrinsics(str(tmp_path / "k.txt"))


def test_list_images_expands_folders_and_names_missing_paths(tmp_path):
    for n in ("b.png", "a.jpg", "notes.txt"):
        (tmp_path / n).write_bytes(b"x")
    assert [p.name for p in list_images([tmp_path])] == ["a.jpg", "b.png"]
    with pytest.raises(DataError, match="nope.png: no such image"):
        list_images([tmp_path / "nope.png"])


# --------------------------------------------------------------------------- a small network


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """model.pt of a randomly initialised tiny YOPO (160x120 input), with its params recorded."""
    return write_model_file(tmp_path_factory.mktemp("ckpt") / "model.pt", tiny_params("train.input_size=[160, 120]"))


def _image(seed: int, w: int = 320, h: int = 240) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.resize(rng.integers(0, 255, (h // 8, w // 8, 3), dtype=np.uint8), (w, h), interpolation=cv2.INTER_NEAREST)
    return img


def test_boxes_come_back_in_original_pixels_and_poses_do_not_change_with_resizing(checkpoint):
    from yopo.geometry.camera import scale_intrinsics

    pred = Predictor.from_checkpoint(checkpoint, device="cpu", top_n=5)
    assert pred.input_size == (160, 120)
    big = _image(1, 320, 240)
    small = cv2.resize(big, (160, 120), interpolation=cv2.INTER_LINEAR)  # what prepare() does to `big`
    K = parse_intrinsics("real")
    d_big = pred.predict([big], [K])[0]
    d_small = pred.predict([small], [scale_intrinsics(K, 0.5, 0.5)])[0]
    assert len(d_big["scores"]) == 5
    assert np.allclose(d_big["boxes"], 2 * d_small["boxes"], atol=1e-3)
    for key in ("scores", "R", "t", "size"):
        assert np.allclose(d_big[key], d_small[key], atol=1e-5), key
    assert np.allclose(np.linalg.det(d_big["R"]), 1, atol=1e-4) and (d_big["size"] > 0).all()


def test_a_resize_that_changes_the_aspect_ratio_scales_K_per_axis(checkpoint):
    # 320 x 240 to 160 x 100: sx = 1/2, sy = 5/12, so K must scale per axis and the model must see (H, W)
    from yopo.geometry.camera import scale_intrinsics
    from yopo.postprocess import postprocess

    pred = Predictor.from_checkpoint(checkpoint, device="cpu", top_n=5)
    pred.params["train"]["input_size"] = [160, 100]  # (W, H)
    big, K = _image(4), parse_intrinsics("real")
    x, K_in = pred.prepare(big, K)
    assert x.shape == (3, 100, 160)
    assert np.allclose(K_in, scale_intrinsics(K, 0.5, 100 / 240))
    det = pred.predict([big], [K])[0]
    with torch.no_grad():  # the same network input, run by hand with its (H, W) size
        out = pred.model(x[None], torch.zeros((1, 100, 160), dtype=torch.bool),
                         intrinsics=torch.as_tensor(K_in[None], dtype=torch.float32), image_sizes=torch.tensor([[100, 160]]))
    ref = postprocess(out, torch.tensor([[100, 160]]), box_sizes=torch.tensor([[240, 320]]), **pred.options.kwargs())[0]
    for key in ("class_ids", "scores", "boxes", "R", "t", "size"):
        assert np.allclose(det[key], ref[key], atol=1e-5), key


def test_a_batch_gives_the_same_detections_as_single_images(checkpoint):
    pred = Predictor.from_checkpoint(checkpoint, device="cpu", top_n=4)
    imgs, K = [_image(2), _image(3)], parse_intrinsics("real")
    batch = pred.predict(imgs, [K, K])
    for img, det in zip(imgs, batch):
        single = pred.predict([img], [K])[0]
        for key in ("class_ids", "scores", "boxes", "R", "t", "size"):
            assert np.allclose(det[key], single[key], atol=1e-4), key


def test_weights_that_do_not_fit_the_recorded_params_are_refused(checkpoint, tmp_path):
    obj = torch.load(checkpoint, weights_only=False)
    params = json.loads(obj["extra"]["params_json"])
    params["model"]["enc_layers"] = 1  # the weights have 2 encoder layers
    obj["extra"]["params_json"] = json.dumps(params)
    bad = tmp_path / "bad.pt"
    torch.save(obj, bad)
    with pytest.raises(DataError, match="do not fit"):
        Predictor.from_checkpoint(bad, device="cpu")


def test_a_training_checkpoint_predicts_with_its_ema_weights(checkpoint, tmp_path):
    # as model.pt and the held-out evaluation do (Trainer.eval_model) when the run keeps an EMA
    obj = torch.load(checkpoint, weights_only=False)
    ema = obj["model"]
    raw = {k: v + 1.0 if v.is_floating_point() else v for k, v in ema.items()}
    last = tmp_path / "last.pt"
    torch.save({"model": raw, "ema": {"decay": 0.999, "updates": 5, "module": ema}, "extra": obj["extra"]}, last)
    pred = Predictor.from_checkpoint(last, device="cpu")
    assert all(torch.equal(v, ema[k]) for k, v in pred.model.state_dict().items())


def test_cli_images_mode_writes_json_and_pngs(checkpoint, tmp_path, capsys):
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"img{i}.png"), cv2.cvtColor(_image(10 + i), cv2.COLOR_RGB2BGR))
    out = tmp_path / "preds.json"
    rc = main(["predict", str(tmp_path), "--checkpoint", str(checkpoint), "--intrinsics", "591,590,160,120",
               "--out", str(out), "--viz", str(tmp_path / "viz"), "--batch-size", "2", "--top-n", "3",
               "--score-threshold", "0", "--device", "cpu"])
    assert rc == 0
    data = json.loads(out.read_text())
    assert data["categories"] == "nocs" and len(data["images"]) == 3
    det = data["images"][0]["detections"]
    assert len(det) == 3 and {"class", "score", "box_xyxy", "R", "t", "size"} <= set(det[0])
    assert det[0]["class"] in ("bottle", "bowl", "camera", "can", "laptop", "mug")
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["img0_pred.png", "img1_pred.png", "img2_pred.png"]


def test_selection_and_nms_come_from_params_or_flags(checkpoint, tmp_path):
    from yopo.geometry.boxes import box_iou

    img, K = _image(4), parse_intrinsics("real")
    plain = Predictor.from_checkpoint(checkpoint, device="cpu", top_n=100)
    assert (plain.options.mode, plain.options.nms_iou, plain.options.nms_class_wise) == ("pairs", None, False)  # params.yaml defaults
    nms = Predictor.from_checkpoint(checkpoint, device="cpu", top_n=100, nms_iou=0.5)
    d_plain, d_nms = plain.predict([img], [K])[0], nms.predict([img], [K])[0]
    assert len(d_nms["scores"]) < len(d_plain["scores"]) == 100  # a random model's pairs share boxes
    iou = box_iou(torch.as_tensor(d_nms["boxes"]), torch.as_tensor(d_nms["boxes"]))[0]
    assert float((iou - torch.eye(len(iou))).max()) <= 0.5
    assert np.allclose(d_nms["scores"][0], d_plain["scores"][0])  # the best detection always survives
    argmax = Predictor.from_checkpoint(checkpoint, device="cpu", top_n=100, selection="argmax")
    assert len(argmax.predict([img], [K])[0]["scores"]) == 50  # one per query (tiny: 50 queries)
    with pytest.raises(ConfigError, match="evaluation.nms_iou 2.0"):
        Predictor.from_checkpoint(checkpoint, device="cpu", nms_iou=2.0)
    out = tmp_path / "preds.json"
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    rc = main(["predict", str(tmp_path / "a.png"), "--checkpoint", str(checkpoint), "--intrinsics", "real",
               "--out", str(out), "--top-n", "100", "--score-threshold", "0", "--nms-iou", "0.5",
               "--nms-class-wise", "--device", "cpu"])
    data = json.loads(out.read_text())
    assert rc == 0 and data["nms_iou"] == 0.5 and data["nms_class_wise"] is True and data["selection"] == "pairs"
    assert len(d_nms["scores"]) < len(data["images"][0]["detections"])  # class-wise keeps the pairs of one query


def test_cli_needs_intrinsics_for_images(checkpoint, tmp_path, capsys):
    cv2.imwrite(str(tmp_path / "a.png"), _image(0))
    rc = main(["predict", str(tmp_path / "a.png"), "--checkpoint", str(checkpoint), "--out", str(tmp_path / "p.json")])
    assert rc == 2 and "--intrinsics is required" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()


# --------------------------------------------------------------------------- index mode


@pytest.fixture(scope="module")
def test_index(tmp_path_factory):
    from yopo.data.nocs import prepare_nocs
    from yopo.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("synth")
    generate_dataset(root, "real", "test", 3, seed=5, width=160, height=120, frames_per_scene=3)
    prepare_nocs("synthetic_real", "test", root, root / "index", progress=False)
    return root / "index"


def test_cli_index_mode_writes_evaluation_records(checkpoint, test_index, tmp_path, capsys):
    from yopo.data.index import load_index
    from yopo.evaluation.io import read_predictions

    out = tmp_path / "preds.npz"
    rc = main(["predict", "--index", str(test_index), "--checkpoint", str(checkpoint), "--out", str(out),
               "--viz", str(tmp_path / "viz"), "--viz-max", "2", "--top-n", "7", "--device", "cpu"])
    assert rc == 0
    recs = read_predictions(out)
    index = load_index(test_index)
    assert [r["image_id"] for r in recs] == [index[i].image_id for i in range(len(index))]
    for i, r in enumerate(recs):
        assert np.array_equal(r["gt_class_ids"], index[i].class_id)
        assert np.allclose(r["gt_t"], index[i].t) and np.allclose(r["gt_size"], index[i].size)
        assert len(r["pred_scores"]) == 7
        assert np.array_equal(r["K"], index[i].K)  # each image's camera, for drawing the file later
    assert len(list((tmp_path / "viz").glob("*.png"))) == 2


def test_a_missing_index_names_the_snakemake_target(checkpoint, tmp_path, capsys):
    rc = main(["predict", "--index", str(tmp_path / "results/index/real275_test"), "--checkpoint", str(checkpoint),
               "--out", str(tmp_path / "p.npz")])
    err = capsys.readouterr().err
    assert rc == 2 and "snakemake" in err and "real275_test" in err


def test_error_analysis_benchmark_reports_every_table_on_an_index(checkpoint, test_index, tmp_path, capsys,
                                                                  load_benchmark):
    """benchmarks/bench_error_analysis.py end to end: the figures add up to the index's GT and K."""
    from yopo.data.index import load_index
    from yopo.evaluation.diagnostics import ERROR_KINDS

    bench = load_benchmark("bench_error_analysis")
    out = tmp_path / "errors.json"
    assert bench.main(["--checkpoint", str(checkpoint), "--index", str(test_index), "--json", str(out)]) == 0
    rep = json.loads(out.read_text())
    index = load_index(test_index)
    n_gt = sum(len(index[i].class_id) for i in range(len(index)))
    assert rep["images"] == len(index) and rep["breakdown"]["n_gt"] == n_gt == rep["pose_errors"]["n_gt"]
    assert rep["breakdown"]["n_pred"] == len(index) * load_params(variant="tiny")["evaluation"]["top_n"]
    for row in rep["breakdown"]["top"]:
        assert sum(row[k] for k in ERROR_KINDS) == row["k"] <= rep["breakdown"]["n_pred"]
    assert len(rep["oracle"]) == len(bench.ORACLES) and "+gt z,uv,rot,size" in rep["oracle"]
    # the readings' intervals: scenes of two frames drawn whole (synthetic REAL-like ids name their scene)
    boot = rep["bootstrap"]
    assert (boot["resamples"], boot["units"], boot["groups"]) == (1000, "scenes", len({index[i].image_id.rsplit("/", 1)[0]
                                                                                    for i in range(len(index))}))
    depth = rep["depth_sources"]
    assert depth["detections"]["n"] == rep["pose_errors"]["found"] and depth["class_mean_size"]["n"] == n_gt
    # with NMS the duplicates of the same predictions are gone (a random model: many pairs share a box)
    assert bench.main(["--checkpoint", str(checkpoint), "--index", str(test_index), "--json", str(out),
                       "--nms-iou", "0.5"]) == 0
    with_nms = json.loads(out.read_text())["breakdown"]
    assert with_nms["n_pred"] < rep["breakdown"]["n_pred"]
    # the read-out options reach the predictor: at most --top-n detections per image, none below the threshold
    assert bench.main(["--checkpoint", str(checkpoint), "--index", str(test_index), "--json", str(out),
                       "--top-n", "3"]) == 0
    assert json.loads(out.read_text())["breakdown"]["n_pred"] == 3 * len(index)
    assert bench.main(["--checkpoint", str(checkpoint), "--index", str(test_index), "--json", str(out),
                       "--score-threshold", "1.0"]) == 0
    assert json.loads(out.read_text())["breakdown"]["n_pred"] == 0
    printed = capsys.readouterr().out
    assert "| model |" in printed and "| top K |" in printed and "false positives" in printed
    assert "model 90 % intervals (1000 resamples of the " in printed
    assert bench.main(["--checkpoint", str(checkpoint), "--index", str(test_index), "--json", str(out),
                       "--bootstrap", "0"]) == 0
    assert json.loads(out.read_text())["bootstrap"] is None and "intervals" not in capsys.readouterr().out
    assert "depth error sources" in printed and "class-mean size" in printed
