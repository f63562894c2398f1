"""A prediction that ``draw_cuboid`` skips (t = 1e9 m, NaN; see tests/evaluation/test_cli_tables_viz.py::
test_a_cuboid_that_cannot_be_drawn_is_skipped) gets no label either: ``cv2.putText`` at its projected
centre raised (an int beyond its range, or int(NaN)) and stopped `yopo viz` and `yopo evaluate
--viz-count` on one unbounded prediction of an untrained model.
"""

import numpy as np
import pytest

from yopo.predict import parse_intrinsics
from yopo.viz import draw_record


@pytest.mark.parametrize("t", [(1e9, 0.0, 0.5), (np.nan, 0.0, 1.0), (1e12, 1e12, 0.01)])
def test_a_prediction_that_cannot_be_drawn_gets_no_label_either(t):
    rec = {"gt_class_ids": np.zeros(0, int), "gt_R": np.zeros((0, 3, 3)), "gt_t": np.zeros((0, 3)),
           "gt_size": np.zeros((0, 3)), "pred_class_ids": np.array([3]), "pred_scores": np.array([0.9]),
           "pred_R": np.eye(3)[None], "pred_t": np.array([t]), "pred_size": np.array([[0.1, 0.1, 0.1]])}
    out = draw_record(np.zeros((480, 640, 3), np.uint8), rec, parse_intrinsics("real"), score_threshold=0.5)
    assert not out.any()
    rec["pred_t"] = np.array([[0.0, 0.0, 1.0]])  # a drawable one is drawn and labelled
    assert draw_record(np.zeros((480, 640, 3), np.uint8), rec, parse_intrinsics("real"), score_threshold=0.5).any()
