"""The HouseCat6D converter's boxes on one tiny hand-made frame, against worked values.

The index keeps boxes in pixel-edge coordinates: the projected box is the tight box of the
projected cuboid corners (pixel centres at integers) plus 0.5.  Without the shift every
projected box sits half a pixel up and left of the mask boxes; that box is the training target
with ``box_source: projected`` and the direct box of every kept unseen test object.

A test-split object that is missing from the instance mask is kept with its projected box,
clipped to the image, as its direct box.  The image here is wider than high (80 x 48) and the
object crosses the right and the top edges, so clipping x by the height (or y by the width)
gives other numbers.
"""

import pickle

import cv2
import numpy as np

from yopo.data.housecat import process_housecat_frame

W, H = 80, 48
K = np.array([[100.0, 0.0, 40.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]])
SIZE = np.array([0.2, 0.2, 0.2])  # 20 cm cube: corners at depth 0.9 and 1.1 m


def _frame(root):
    sc = root / "test_scene1"
    for sub in ("rgb", "depth", "instance", "labels"):
        (sc / sub).mkdir(parents=True)
    mask = np.zeros((H, W), np.uint8)
    mask[13:36, 29:52] = 1  # instance 1 (visible); instance 7 is not in the mask
    depth = np.where(mask > 0, 1000, 0).astype(np.uint16)
    cv2.imwrite(str(sc / "rgb" / "000000.png"), np.zeros((H, W, 3), np.uint8))
    cv2.imwrite(str(sc / "depth" / "000000.png"), depth)
    # instance ids in channel 2 only (HouseCat6D's, OpenCV's R); channels 0 and 1 hold other ids, so
    # reading the wrong one finds instance 7 visible or instance 1 everywhere
    cv2.imwrite(str(sc / "instance" / "000000.png"), np.stack([1 - mask, 7 * mask, mask], -1))
    lab = {"class_ids": np.array([2, 5]), "instance_ids": np.array([1, 7]),
           "rotations": np.stack([np.eye(3), np.eye(3)]),
           "translations": np.array([[0.0, 0.0, 1.0], [0.3, -0.2, 1.0]]),
           "gt_scales": np.stack([SIZE, SIZE])}
    (sc / "labels" / "000000_label.pkl").write_bytes(pickle.dumps(lab))
    return process_housecat_frame("test_scene1/000000", root, {"min_depth_pixels": 64},
                                  {"test_scene1": K}, {"test_scene1": {}}, keep_all=True)


def test_projected_boxes_are_shifted_to_pixel_edges_and_unseen_boxes_clipped_by_width_and_height(tmp_path):
    r = _frame(tmp_path)
    assert r["status"] == "kept" and (r["width"], r["height"]) == (W, H)
    assert r["notes"]["test_ground_truth_kept_not_in_mask"] == 1
    seen, unseen = r["instances"]
    # visible cube at (0, 0, 1): x = 40 -+ 100 * 0.1 / 0.9, y = 24 -+ 100 * 0.1 / 0.9, then + 0.5
    e = 10 / 0.9
    np.testing.assert_allclose(seen["box_projected"], [40.5 - e, 24.5 - e, 40.5 + e, 24.5 + e], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(seen["box_direct"], [29, 13, 52, 36])  # the mask box, x2/y2 exclusive
    # unseen cube at (0.3, -0.2, 1): x from 40 + 100 * 0.2 / 1.1 to 40 + 100 * 0.4 / 0.9,
    # y from 24 - 100 * 0.3 / 0.9 to 24 - 100 * 0.1 / 1.1, then + 0.5 (not clipped)
    proj = [40.5 + 20 / 1.1, 24.5 - 30 / 0.9, 40.5 + 40 / 0.9, 24.5 - 10 / 1.1]
    np.testing.assert_allclose(unseen["box_projected"], proj, rtol=0, atol=1e-9)
    assert proj[2] > W and proj[1] < 0 and H < proj[0] < W
    # its direct box: clipped to x in [0, W], y in [0, H]
    np.testing.assert_allclose(unseen["box_direct"], [proj[0], 0.0, W, proj[3]], rtol=0, atol=1e-9)
