"""yopo.predict and yopo.viz in detail: the intrinsics parser's checks, the class count and category
set of a checkpoint, the padded batch the network sees, the progress line, the images and index
drivers, the predictions file, and where the drawings put their pixels.

The network is a randomly initialised, very small YOPO (one encoder and one decoder layer,
10 queries); no test trains or downloads anything.
"""

from __future__ import annotations

import functools
import json

import cv2
import numpy as np
import pytest
import torch

from yopo.categories import HOUSECAT, NOCS
from yopo.io import ConfigError, DataError
from yopo.predict import (
    Predictor,
    _Progress,
    draw_detections,
    parse_intrinsics,
    predict_images,
    predict_index,
    write_json_predictions,
)
from yopo.postprocess import PostprocessOptions

from model_files import SMALL_MODEL, tiny_params, write_model_file

REAL = "real"


@functools.lru_cache(maxsize=None)
def _params_json(*overrides: str) -> str:
    return json.dumps(tiny_params(*SMALL_MODEL, *overrides))


def _params(*overrides: str) -> dict:
    return json.loads(_params_json(*overrides))


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    """model.pt of a 6-class NOCS model, 160x120 input."""
    return write_model_file(tmp_path_factory.mktemp("pd") / "model.pt", _params("train.input_size=[160, 120]"))


@pytest.fixture(scope="module")
def predictor(ckpt):
    return Predictor.from_checkpoint(ckpt, device="cpu", top_n=5)


def _image(seed: int, w: int = 160, h: int = 120) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


# --------------------------------------------------------------------------- parse_intrinsics


def test_a_text_file_may_separate_the_numbers_by_commas(tmp_path):
    (tmp_path / "k.txt").write_text("600, 610, 320.5, 240\n")
    assert np.allclose(parse_intrinsics(str(tmp_path / "k.txt")), [[600, 0, 320.5], [0, 610, 240], [0, 0, 1]])


def test_a_json_dict_missing_a_field_is_a_config_error_naming_the_file(tmp_path):
    (tmp_path / "k.json").write_text(json.dumps({"fx": 600, "fy": 610, "cx": 320}))
    with pytest.raises(ConfigError, match=r"k\.json: cannot read intrinsics"):
        parse_intrinsics(str(tmp_path / "k.json"))


@pytest.mark.parametrize("spec", ["0,610,320,240", "600,0,320,240", "nan,610,320,240", "600,inf,320,240"])
def test_a_zero_or_non_finite_focal_length_is_not_a_pinhole_K(spec):
    with pytest.raises(ConfigError, match="not a pinhole K"):
        parse_intrinsics(spec)


def test_a_3x3_matrix_needs_the_last_row_0_0_1(tmp_path):
    (tmp_path / "k.txt").write_text("600 0 320\n0 610 240\n0 0 2\n")
    with pytest.raises(ConfigError, match="last row 0 0 1"):
        parse_intrinsics(str(tmp_path / "k.txt"))


# --------------------------------------------------------------------------- from_checkpoint


def test_without_a_recorded_category_set_10_classes_are_housecat_and_6_nocs(tmp_path):
    ten = Predictor.from_checkpoint(write_model_file(tmp_path / "ten.pt", _params(), 10, category_set=None), device="cpu")
    assert ten.categories.name == "housecat" and ten.categories.num_classes == 10
    six = Predictor.from_checkpoint(write_model_file(tmp_path / "six.pt", _params(), 6, category_set=None), device="cpu")
    assert six.categories.name == "nocs"


def test_the_categories_flag_wins_over_the_recorded_set(ckpt, tmp_path):
    assert Predictor.from_checkpoint(ckpt, device="cpu").categories.name == "nocs"
    obj = torch.load(ckpt, weights_only=False)
    obj["extra"]["category_set"] = "housecat"  # a 6-class model recorded under the wrong set
    torch.save(obj, tmp_path / "mislabelled.pt")
    assert Predictor.from_checkpoint(tmp_path / "mislabelled.pt", device="cpu", categories="nocs").categories.name == "nocs"


def test_an_unknown_category_set_is_a_config_error_listing_the_valid_ones(ckpt):
    with pytest.raises(ConfigError, match=r"--categories 'coco': valid category sets: housecat, nocs"):
        Predictor.from_checkpoint(ckpt, device="cpu", categories="coco")


def test_weights_of_another_shape_are_refused_naming_them(ckpt, tmp_path):
    # the same keys, but the recorded params ask for wider feed-forward layers: no key is missing or extra
    obj = torch.load(ckpt, weights_only=False)
    params = json.loads(obj["extra"]["params_json"])
    params["model"]["dim_feedforward"] = 96
    obj["extra"]["params_json"] = json.dumps(params)
    torch.save(obj, tmp_path / "wide.pt")
    with pytest.raises(DataError, match=r"missing 0 keys .*unexpected 0 .*other shape [1-9]"):
        Predictor.from_checkpoint(tmp_path / "wide.pt", device="cpu")


# --------------------------------------------------------------------------- prepare / predict


def test_prepare_refuses_an_image_that_is_not_uint8(predictor):
    with pytest.raises(DataError, match="uint8 RGB, got shape .* dtype float32"):
        predictor.prepare(_image(0).astype(np.float32), parse_intrinsics(REAL))


def test_predict_needs_one_K_per_image_and_takes_an_empty_batch(predictor):
    with pytest.raises(ValueError, match="2 images but 1 intrinsics"):
        predictor.predict([_image(0), _image(1)], [parse_intrinsics(REAL)])
    assert predictor.predict([], []) == []


class _Recorder(torch.nn.Module):
    """The predictor's network, keeping what it was called with."""

    def __init__(self, inner: torch.nn.Module) -> None:
        super().__init__()
        self.inner, self.calls = inner, []

    def forward(self, x, masks, **kw):
        self.calls.append((x.clone(), masks.clone(), {k: v.clone() for k, v in kw.items()}))
        return self.inner(x, masks, **kw)


def test_images_of_two_sizes_are_zero_padded_with_the_padding_masked(predictor):
    """Native size (no train.input_size): the batch is the largest H and W, each image top-left, the
    rest zero and masked True; image_sizes are each image's (H, W)."""
    from yopo.data.dataset import normalise

    params = {**predictor.params, "train": {**predictor.params["train"], "input_size": None}}
    rec = _Recorder(predictor.model)
    pred = Predictor(model=rec, params=params, categories=NOCS, device=torch.device("cpu"), options=predictor.options)
    small, big = _image(1, 128, 96), _image(2, 160, 120)
    pred.predict([small, big], [parse_intrinsics(REAL)] * 2)
    [(x, masks, kw)] = rec.calls
    assert x.shape == (2, 3, 120, 160) and masks.shape == (2, 120, 160)
    assert torch.equal(kw["image_sizes"], torch.tensor([[96, 128], [120, 160]]))
    assert not masks[1].any() and not masks[0, :96, :128].any()
    assert masks[0, 96:].all() and masks[0, :, 128:].all()
    assert torch.equal(x[0, :, :96, :128], normalise(small)) and not x[0, :, 96:].any() and not x[0, :, :, 128:].any()
    assert torch.equal(x[1], normalise(big))


def test_the_progress_line_reports_rate_and_eta_and_always_the_last_batch(monkeypatch):
    import yopo.predict as P

    clock = iter([0.0, 1.0, 6.0, 8.0])
    monkeypatch.setattr(P.time, "perf_counter", lambda: next(clock))
    lines = []
    progress = _Progress(4, "predict", lines.append, every_s=5.0)  # starts at t = 0
    progress.update(1)  # t = 1: not yet 5 s since the last line
    progress.update(1)  # t = 6: 2 images in 6 s, 2 to go
    progress.update(2)  # t = 8: only 2 s later, but the last batch
    assert lines == ["predict: 2/4 images, 0.33 img/s, ETA 6 s", "predict: 4/4 images, 0.50 img/s, ETA 0 s"]


# --------------------------------------------------------------------------- drivers


def test_predict_images_records_width_and_height_and_draws_only_viz_max_images(predictor, tmp_path):
    paths = []
    for i in range(3):
        paths.append(tmp_path / f"im{i}.png")
        cv2.imwrite(str(paths[-1]), _image(10 + i, 160, 120))
    K = parse_intrinsics("591,590,80,60")
    res = predict_images(predictor, paths, K, batch_size=2, log=lambda s: None, viz_dir=tmp_path / "viz", viz_max=2)
    assert [(r["width"], r["height"]) for r in res] == [(160, 120)] * 3
    assert sorted(p.name for p in (tmp_path / "viz").iterdir()) == ["im0_pred.png", "im1_pred.png"]


def test_predict_images_draws_from_the_predictors_score_threshold(ckpt, tmp_path):
    """--viz draws every detection the selection kept (threshold 0 here; a random model scores < 0.3)."""
    pred = Predictor.from_checkpoint(ckpt, device="cpu", top_n=3, score_threshold=0.0)
    img = _image(7, 160, 120)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    K = parse_intrinsics("300,300,80,60")
    predict_images(pred, [tmp_path / "a.png"], K, log=lambda s: None, viz_dir=tmp_path / "viz")
    det = pred.predict([img], [K])[0]
    assert (det["scores"] < 0.3).any()  # so the default min_score of draw_detections would drop one
    want = draw_detections(img, det, K, pred.categories, min_score=0.0)
    got = cv2.imread(str(tmp_path / "viz" / "a_pred.png"))
    assert np.array_equal(got, want)


@pytest.fixture(scope="module")
def nocs_index(tmp_path_factory):
    from yopo.data.nocs import prepare_nocs
    from yopo.data.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("pd_index")
    generate_dataset(root, "real", "test", 2, seed=5, width=160, height=120, frames_per_scene=2)
    prepare_nocs("synthetic_real", "test", root, root / "index", progress=False)
    return root / "index"


def test_predict_index_stops_at_the_limit(predictor, nocs_index):
    from yopo.data.index import load_index

    assert len(load_index(nocs_index)) == 2
    records, _ = predict_index(predictor, nocs_index, limit=1, log=lambda s: None)
    assert len(records) == 1 and len(records[0]["pred_scores"]) == 5


def test_predict_index_refuses_a_model_of_another_category_set(predictor, nocs_index):
    other = Predictor(model=predictor.model, params=predictor.params, categories=HOUSECAT, device=torch.device("cpu"))
    with pytest.raises(DataError, match="index uses category set 'nocs' but the model predicts 'housecat'"):
        predict_index(other, nocs_index, log=lambda s: None)


def test_the_predictions_file_records_the_selection_settings(tmp_path):
    opts = PostprocessOptions(top_n=7, score_threshold=0.25, mode="argmax", nms_iou=0.6, nms_class_wise=True)
    pred = Predictor(model=torch.nn.Identity(), params={}, categories=HOUSECAT, device=torch.device("cpu"), options=opts)
    write_json_predictions(tmp_path / "p.json", [], "run/model.pt", pred)
    data = json.loads((tmp_path / "p.json").read_text())
    assert {k: data[k] for k in ("checkpoint", "categories", "top_n", "score_threshold", "selection", "nms_iou",
                                 "nms_class_wise", "images")} == {
        "checkpoint": "run/model.pt", "categories": "housecat", "top_n": 7, "score_threshold": 0.25,
        "selection": "argmax", "nms_iou": 0.6, "nms_class_wise": True, "images": []}


# --------------------------------------------------------------------------- drawing (yopo.viz)

K_REAL = parse_intrinsics(REAL)  # fx 591.0, cx 322.5, cy 244.1 (rounded)
RED, WHITE = (0, 0, 255), (255, 255, 255)


def _det(score: float) -> dict:
    return {"class_ids": np.array([3]), "scores": np.array([score]), "boxes": np.array([[300.0, 220, 340, 260]]),
            "R": np.eye(3)[None], "t": np.array([[0.0, 0.0, 1.0]]), "size": np.array([[0.1, 0.1, 0.1]])}


def test_a_detection_scored_exactly_min_score_is_drawn():
    canvas = draw_detections(np.zeros((480, 640, 3), np.uint8), _det(0.3), K_REAL, NOCS, min_score=0.3)
    assert ((canvas[:, :, 2] > 150) & (canvas[:, :, 1] < 100)).sum() > 50


def test_the_axes_are_half_the_extent_long_and_coloured_x_red_y_green():
    from yopo.viz import draw_cuboid

    img = np.zeros((480, 640, 3), np.uint8)
    # a 20 cm cube 1 m ahead, cuboid edges in white: its x axis ends 0.1 m right of the centre, 59 px
    draw_cuboid(img, np.eye(3), np.array([0.0, 0.0, 1.0]), np.array([0.2, 0.2, 0.2]), K_REAL, WHITE, thickness=1)
    fx, cx, cy = K_REAL[0, 0], K_REAL[0, 2], K_REAL[1, 2]
    u0, v0 = int(round(cx)), int(round(cy))
    b, g, r = (int(c) for c in img[v0, u0 + 30])
    assert r > 150 and g < 50 and b < 50  # on the x axis: red
    b, g, r = (int(c) for c in img[v0 + 30, u0])
    assert g > 150 and r < 50 and b < 50  # on the y axis (pointing down): green
    # between the box's side edges (at 0.1 m x fx / depth 0.9..1.1 = 54..66 px) and twice the half extent
    beyond = u0 + int(fx * 0.1) + 20
    assert beyond < u0 + int(fx * 0.2) and not img[v0 - 2:v0 + 3, beyond].any()


def test_a_cuboid_reaching_behind_the_camera_is_not_drawn():
    from yopo.viz import draw_cuboid

    img = np.zeros((480, 640, 3), np.uint8)
    # centre 2 cm ahead, 10 cm deep: its back half is behind the camera, so its projection is meaningless
    draw_cuboid(img, np.eye(3), np.array([0.0, 0.0, 0.02]), np.array([0.1, 0.1, 0.1]), K_REAL, RED, axes=False)
    assert not img.any()


def _viz_record(pred_scores, pred_t):
    n = len(pred_scores)
    return {"image_id": "a", "gt_class_ids": np.zeros(0, int), "gt_R": np.zeros((0, 3, 3)), "gt_t": np.zeros((0, 3)),
            "gt_size": np.zeros((0, 3)), "pred_class_ids": np.full(n, 3), "pred_scores": np.asarray(pred_scores, float),
            "pred_R": np.tile(np.eye(3), (n, 1, 1)), "pred_t": np.asarray(pred_t, float).reshape(n, 3),
            "pred_size": np.full((n, 3), 0.1)}


def test_draw_record_draws_a_prediction_scored_exactly_the_threshold():
    from yopo.viz import draw_record

    out = draw_record(np.zeros((480, 640, 3), np.uint8), _viz_record([0.5], [[0, 0, 1.0]]), K_REAL, score_threshold=0.5)
    assert ((out[:, :, 2] > 150) & (out[:, :, 1] < 100)).sum() > 50


def test_draw_record_skips_the_label_of_a_prediction_at_the_camera_centre():
    from yopo.viz import draw_record

    # an untrained network can put t at the camera centre: no cuboid, no label, and no error
    out = draw_record(np.zeros((480, 640, 3), np.uint8), _viz_record([0.9], [[0, 0, 0.0]]), K_REAL, score_threshold=0.5)
    assert not out.any()


def test_find_image_takes_an_image_id_that_is_a_file_name(tmp_path):
    from yopo.viz import find_image

    (tmp_path / "frame_7.jpeg").write_bytes(b"x")
    assert find_image(tmp_path, "frame_7.jpeg") == tmp_path / "frame_7.jpeg"
    assert find_image(tmp_path, "frame_8.jpeg") is None


def test_write_examples_needs_a_K_and_known_image_ids(tmp_path):
    from yopo.viz import write_examples

    rec = _viz_record([0.9], [[0, 0, 1.0]])
    with pytest.raises(DataError, match=r"image 'a': no intrinsics"):
        write_examples([rec], tmp_path, tmp_path / "out", 1, None)
    with pytest.raises(DataError, match=r"image 'b' is not in the predictions \(1 images\)"):
        write_examples([rec], tmp_path, tmp_path / "out", 1, K_REAL, image_ids=["b"])
