"""Boxes scaled to the original image (``box_sizes``), and GT boxes in pixels in the records."""

from __future__ import annotations

import numpy as np
import torch

from yopo.postprocess import postprocess, to_prediction_records

from test_postprocess import _outputs


def test_box_sizes_scale_the_boxes_to_the_original_image():
    out = _outputs()
    det, = postprocess(out, [[240, 320]], top_n=1, box_sizes=[[480, 640]])
    assert np.allclose(det["boxes"][0], [256, 144, 384, 336])   # cxcywh (.5, .5, .2, .4) of 640 x 480
    det, = postprocess(out, [[240, 320]], top_n=1)
    assert np.allclose(det["boxes"][0], [128, 72, 192, 168])


def test_records_gt_boxes_in_pixels():
    det = postprocess(_outputs(), [[480, 640]], top_n=2)
    tgt = {"image_id": "x", "labels": torch.tensor([1]), "R": torch.eye(3)[None], "t": torch.tensor([[0.0, 0.0, 1.0]]),
           "size": torch.tensor([[0.1, 0.2, 0.1]]), "boxes": torch.tensor([[0.5, 0.5, 0.1, 0.1]]),
           "size_hw": torch.tensor([480, 640])}
    rec, = to_prediction_records(det, [tgt])
    assert np.allclose(rec["gt_boxes"][0], [288, 216, 352, 264])
