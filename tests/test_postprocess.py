"""Inference post-processing (issue 6 item 4): top-N selection, CW slices, records."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from yopo.geometry.rotations import random_rotation
from yopo.postprocess import MIN_SIZE_M, PostprocessOptions, postprocess, to_prediction_records


def _outputs(s=3):
    rng = np.random.default_rng(0)
    logits = torch.full((1, 4, 3), -5.0)
    logits[0, 2, 1] = 3.0   # best: query 2 class 1
    logits[0, 0, 0] = 2.0   # second: query 0 class 0
    logits[0, 2, 0] = 1.0   # third: query 2 again, class 0
    R = torch.as_tensor(random_rotation(rng, 4 * s), dtype=torch.float32).view(1, 4, s, 3, 3)
    return {
        "pred_logits": logits,
        "pred_boxes": torch.tensor([[[0.5, 0.5, 0.2, 0.4]] * 4]),
        "pred_rot": R,
        "pred_size": torch.arange(4 * s * 3, dtype=torch.float32).view(1, 4, s, 3) + 1,
        "pred_trans": torch.rand(1, 4, 3),
    }


def test_pairs_mode_top_n_threshold_and_class_slices():
    out = _outputs()
    det, = postprocess(out, torch.tensor([[480, 640]]), top_n=3, score_threshold=0.0)
    assert det["class_ids"].tolist() == [2, 1, 1]  # 1-based
    assert np.allclose(det["scores"], torch.sigmoid(torch.tensor([3.0, 2.0, 1.0])).numpy())
    assert np.allclose(det["boxes"][0], [256, 144, 384, 336])  # xyxy pixels of 640 x 480
    # CW: R and size of the detection's class slice
    assert np.allclose(det["R"][0], out["pred_rot"][0, 2, 1].numpy())
    assert np.allclose(det["R"][2], out["pred_rot"][0, 2, 0].numpy())
    assert np.allclose(det["size"][1], out["pred_size"][0, 0, 0].numpy())
    assert np.allclose(det["t"][0], out["pred_trans"][0, 2].numpy())
    det2, = postprocess(out, [[480, 640]], top_n=10, score_threshold=0.5)
    assert len(det2["scores"]) == 3  # sigmoid(1) = 0.73 >= 0.5 > sigmoid(-5)
    det3, = postprocess(out, [[480, 640]], top_n=100)
    assert len(det3["scores"]) == 12  # capped at queries x classes


def test_argmax_mode_and_class_agnostic():
    out = _outputs(s=1)
    det, = postprocess(out, [[480, 640]], top_n=2, mode="argmax")
    assert det["class_ids"].tolist() == [2, 1]
    assert np.allclose(det["R"][0], out["pred_rot"][0, 2, 0].numpy())
    with pytest.raises(ValueError):
        postprocess(out, [[480, 640]], mode="nms")


def test_nms_removes_duplicates_class_agnostic_or_within_a_class():
    out = _outputs()  # every query has the same box: 12 (query, class) pairs on one object
    det, = postprocess(out, [[480, 640]], top_n=100, nms_iou=0.5)
    assert det["class_ids"].tolist() == [2] and len(det["R"]) == len(det["t"]) == len(det["size"]) == 1
    assert np.allclose(det["R"][0], out["pred_rot"][0, 2, 1].numpy())  # the best pair's slice
    det, = postprocess(out, [[480, 640]], top_n=100, nms_iou=0.5, nms_class_wise=True)
    assert sorted(det["class_ids"].tolist()) == [1, 2, 3] and det["class_ids"][:2].tolist() == [2, 1]
    assert np.all(np.diff(det["scores"]) <= 0)
    # two queries far apart both survive; without NMS the default output is unchanged
    out["pred_boxes"] = torch.tensor([[[0.2, 0.2, 0.1, 0.1], [0.8, 0.8, 0.1, 0.1], [0.2, 0.2, 0.1, 0.1],
                                       [0.8, 0.8, 0.1, 0.1]]])
    det, = postprocess(out, [[480, 640]], top_n=100, nms_iou=0.5, mode="argmax")
    assert len(det["scores"]) == 2
    assert len(postprocess(out, [[480, 640]], top_n=100, mode="argmax")[0]["scores"]) == 4
    with pytest.raises(ValueError, match="nms_iou"):
        postprocess(out, [[480, 640]], nms_iou=1.5)


def test_options_from_the_evaluation_section():
    opts = PostprocessOptions.from_params({"top_n": 50, "selection": "argmax", "nms_iou": 0.7})
    assert opts.kwargs() == {"top_n": 50, "score_threshold": 0.0, "mode": "argmax", "nms_iou": 0.7,
                             "nms_class_wise": False}
    assert PostprocessOptions.from_params(None) == PostprocessOptions()
    # overrides win unless None; 0 (or DINO's -1) turns a configured NMS off
    assert PostprocessOptions.from_params({"nms_iou": 0.7}, top_n=5, mode=None).top_n == 5
    assert PostprocessOptions.from_params({"nms_iou": 0.7}, nms_iou=0).nms_iou is None
    assert PostprocessOptions.from_params({"nms_iou": 0.7}, nms_iou=-1).nms_iou is None
    with pytest.raises(ValueError, match=r"evaluation\.selection 'nms'"):
        PostprocessOptions.from_params({"selection": "nms"})
    with pytest.raises(ValueError, match=r"evaluation\.nms_iou 1\.0"):
        PostprocessOptions.from_params({"nms_iou": 1.0})


def test_a_score_equal_to_the_threshold_is_kept():
    # "minimum score kept" (score >= threshold, as the evaluator selects): logit 0 scores exactly 0.5
    out = _outputs()
    out["pred_logits"][0, 1, 2] = 0.0
    det, = postprocess(out, [[480, 640]], top_n=100, score_threshold=0.5)
    assert det["scores"].tolist()[-1] == 0.5 and len(det["scores"]) == 4  # 3.0, 2.0, 1.0 and the 0.0 logit
    assert det["class_ids"][-1] == 3
    det, = postprocess(out, [[480, 640]], top_n=100, score_threshold=float(np.nextafter(np.float32(0.5), np.float32(1))))
    assert len(det["scores"]) == 3


@pytest.mark.parametrize("field,value", [
    ("top_n", 0), ("top_n", -3), ("top_n", 2.5),
    ("score_threshold", -0.1), ("score_threshold", 1.5), ("score_threshold", float("nan")),
    ("score_threshold", float("inf")),
    ("nms_iou", 0.0), ("nms_iou", 1.0), ("nms_iou", float("nan")),
])
def test_options_and_postprocess_refuse_out_of_range_values_naming_the_field(field, value):
    # the rules of params.schema.yaml's evaluation section (and the CLI's --top-n / --score-threshold)
    with pytest.raises(ValueError, match=rf"evaluation\.{field} "):
        PostprocessOptions(**{field: value})
    with pytest.raises(ValueError, match=rf"postprocess: {field} "):
        postprocess(_outputs(), [[480, 640]], **{field: value})
    if field != "nms_iou":  # from_params turns an nms_iou of 0 or below off (the "0 = no NMS" of --nms-iou)
        with pytest.raises(ValueError, match=rf"evaluation\.{field} "):
            PostprocessOptions.from_params({field: value})


def test_options_accept_the_range_bounds():
    assert PostprocessOptions(top_n=1, score_threshold=0.0).top_n == 1
    assert PostprocessOptions(score_threshold=1.0, nms_iou=0.5).score_threshold == 1.0
    assert PostprocessOptions.from_params({"nms_iou": 0.0}).nms_iou is None


def test_records_validate_in_evaluation_format():
    io = pytest.importorskip("yopo.evaluation.io")
    out = _outputs()
    det = postprocess(out, [[480, 640]], top_n=5)
    rng = np.random.default_rng(1)
    tgt = {
        "image_id": "Real/test/scene_1/0000",
        "labels": torch.tensor([1, 5]),
        "R": torch.as_tensor(random_rotation(rng, 2), dtype=torch.float32),
        "t": torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.0, 0.8]]),
        "size": torch.tensor([[0.1, 0.2, 0.1], [0.1, 0.1, 0.1]]),
        "handle_visible": torch.tensor([True, False]),
        "boxes": torch.tensor([[0.5, 0.5, 0.1, 0.1], [0.2, 0.2, 0.1, 0.1]]),
        "size_hw": torch.tensor([480, 640]),
    }
    rec, = to_prediction_records(det, [tgt])
    assert rec["gt_class_ids"].tolist() == [2, 6] and rec["gt_handle_visibility"].tolist() == [1, 0]
    io.validate_record(rec)
    with pytest.raises(ValueError, match="1 detections for 0 targets"):
        to_prediction_records(det, [])
    # an image without an id is an error naming its index, not the id 'None' shared by all such images
    with pytest.raises(ValueError, match="no image id for image 0"):
        to_prediction_records(det, [dict(tgt, image_id=None)])
    with pytest.raises(ValueError, match="no image id for image 0"):
        to_prediction_records(det, [{k: v for k, v in tgt.items() if k != "image_id"}])
    with pytest.raises(ValueError, match="no image id for image 0"):
        to_prediction_records(det, [tgt], image_ids=[None])
    assert to_prediction_records(det, [dict(tgt, image_id=None)], image_ids=["a/0"])[0]["image_id"] == "a/0"


def test_a_non_positive_predicted_size_is_clamped_to_a_valid_box():
    # an untrained class slice of a low-scored pair can regress a negative extent; the evaluator
    # rejects those as invalid input, which would stop a whole prediction or held-out evaluation
    io = pytest.importorskip("yopo.evaluation.io")
    out = _outputs()
    out["pred_size"][0, :, :, 1] = -0.1
    det, = postprocess(out, [[480, 640]], top_n=12)
    assert (det["size"][:, 1] == MIN_SIZE_M).all() and (det["size"][:, [0, 2]] >= 1).all()  # the others as they were
    tgt = {"image_id": "x", "labels": torch.tensor([1]), "R": torch.eye(3)[None], "t": torch.tensor([[0.0, 0.0, 1.0]]),
           "size": torch.tensor([[0.1, 0.2, 0.1]]), "handle_visible": torch.tensor([True]),
           "boxes": torch.tensor([[0.5, 0.5, 0.1, 0.1]]), "size_hw": torch.tensor([480, 640])}
    rec, = to_prediction_records([det], [tgt])
    io.validate_record(rec)
