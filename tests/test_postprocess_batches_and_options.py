"""Post-processing details the other tests leave open (mutation testing, round 4): batches of
several images, the class-wise size slice, the options read from params.yaml and the records'
image ids and default handle visibility."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from yopo.postprocess import PostprocessOptions, check_selection, postprocess, to_prediction_records

from test_postprocess import _outputs


def _batch_of_two():
    """Image 0 as in ``_outputs``; image 1 with other boxes, poses and sizes, and its best pair at query 1 class 2."""
    a, b = _outputs(), _outputs()
    b["pred_logits"] = torch.full((1, 4, 3), -5.0)
    b["pred_logits"][0, 1, 2] = 4.0
    b["pred_boxes"] = torch.tensor([[[0.25, 0.75, 0.1, 0.2]] * 4])
    b["pred_rot"] = b["pred_rot"].flip(1)
    b["pred_size"] = b["pred_size"] + 100.0
    b["pred_trans"] = b["pred_trans"] + 10.0
    return {k: torch.cat([a[k], b[k]]) for k in a}


def test_each_image_of_a_batch_gets_its_own_size_boxes_and_pose():
    out = _batch_of_two()
    d0, d1 = postprocess(out, torch.tensor([[480, 640], [240, 320]]), top_n=1)
    assert d0["class_ids"].tolist() == [2] and d1["class_ids"].tolist() == [3]
    assert np.allclose(d0["boxes"][0], [256, 144, 384, 336])  # (.5, .5, .2, .4) of 640 x 480
    assert np.allclose(d1["boxes"][0], [64, 156, 96, 204])  # (.25, .75, .1, .2) of 320 x 240
    # image 1's pose comes from image 1's outputs, slice of its class (query 1, class index 2)
    assert np.allclose(d1["R"][0], out["pred_rot"][1, 1, 2].numpy())
    assert np.allclose(d1["size"][0], out["pred_size"][1, 1, 2].numpy())
    assert np.allclose(d1["t"][0], out["pred_trans"][1, 1].numpy())
    assert np.allclose(d0["t"][0], out["pred_trans"][0, 2].numpy())


def test_class_wise_size_is_the_slice_of_the_detected_class():
    out = _outputs()
    det, = postprocess(out, [[480, 640]], top_n=3)
    # detections: (query 2, class 1), (query 0, class 0), (query 2, class 0)
    for k, (q, c) in enumerate([(2, 1), (0, 0), (2, 0)]):
        assert np.allclose(det["size"][k], out["pred_size"][0, q, c].numpy()), k
        assert np.allclose(det["R"][k], out["pred_rot"][0, q, c].numpy()), k


def test_options_from_params_read_every_field():
    opts = PostprocessOptions.from_params({"top_n": 20, "score_threshold": 0.3, "selection": "pairs",
                                           "nms_iou": 0.6, "nms_class_wise": True})
    assert opts == PostprocessOptions(top_n=20, score_threshold=0.3, mode="pairs", nms_iou=0.6, nms_class_wise=True)


@pytest.mark.parametrize("value", [True, False])
def test_a_boolean_top_n_is_not_a_count(value):
    # YAML ``top_n: true`` would otherwise pass as 1 (bool is an int in Python)
    with pytest.raises(ValueError, match="top_n"):
        check_selection(top_n=value)
    with pytest.raises(ValueError, match=r"evaluation\.top_n"):
        PostprocessOptions.from_params({"top_n": value})


def _target(image_id=None, n=1):
    t = {"labels": torch.tensor([5] * n), "R": torch.eye(3).repeat(n, 1, 1), "t": torch.tensor([[0.0, 0.0, 1.0]] * n),
         "size": torch.tensor([[0.1, 0.2, 0.1]] * n)}
    if image_id is not None:
        t["image_id"] = image_id
    return t


def test_records_take_the_image_id_of_their_own_index():
    det = postprocess(_batch_of_two(), [[480, 640], [240, 320]], top_n=2)
    recs = to_prediction_records(det, [_target(), _target()], image_ids=["scene_1/0000", "scene_1/0001"])
    assert [r["image_id"] for r in recs] == ["scene_1/0000", "scene_1/0001"]
    recs = to_prediction_records(det, [_target("a"), _target("b")])
    assert [r["image_id"] for r in recs] == ["a", "b"]
    assert recs[1]["pred_class_ids"].tolist() == det[1]["class_ids"].tolist()


def test_handle_visibility_defaults_to_visible():
    # without ``handle_visible`` a mug keeps its handle (visible = 1): it is not made y-symmetric
    rec, = to_prediction_records(postprocess(_outputs(), [[480, 640]], top_n=1), [_target("x", n=2)])
    assert rec["gt_class_ids"].tolist() == [6, 6]
    assert rec["gt_handle_visibility"].tolist() == [1, 1]
