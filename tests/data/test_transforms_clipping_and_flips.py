"""Augmentation edge cases (mutation-testing round, yopo/data/transforms.py): boxes at and beyond the
image border, an instance whose visible pixels are all shifted out, the flip probability, the range of the
translation draw and ``exact_cut_boxes``. Closed-form boxes on a small synthetic image."""

from __future__ import annotations

import numpy as np

from yopo.data.transforms import AugmentConfig, Sample, augment, cut_by_border, translate

H, W = 20, 30
K = np.array([[50.0, 0.0, 14.5], [0.0, 50.0, 9.5], [0.0, 0.0, 1.0]])


def _sample(boxes, mask=None, ids=None):
    boxes = np.asarray(boxes, dtype=np.float64)
    n = len(boxes)
    return Sample(np.zeros((H, W, 3), np.uint8), K.copy(), "nocs", np.full(n, 1), np.tile(np.eye(3), (n, 1, 1)),
                  np.tile([0.0, 0.0, 1.0], (n, 1)), np.full((n, 3), 0.1), boxes, boxes.copy(), mask,
                  None if ids is None else np.asarray(ids))


def test_direct_boxes_clip_to_the_image_edges_in_pixel_edge_coordinates():
    s = _sample([[W - 10, 5, W - 2, 18], [2, 3, 8, 10]])
    out, vis = translate(s, 5, 4)
    assert out.box_direct.tolist() == [[W - 5, 9, W, H], [7, 7, 13, 14]]  # right/bottom edge = W, H
    assert out.box_projected.tolist() == [[W - 5, 9, W + 3, 22], [7, 7, 13, 14]]  # projected: not clipped
    assert vis.tolist() == [True, True]


def test_a_box_shifted_entirely_out_of_the_image_is_not_visible():
    s = _sample([[W - 6, 5, W, 10], [2, 3, 8, 10]])
    _, vis = translate(s, 6, 0)  # the first box lands on [W, 5, W, 10]: zero width
    assert vis.tolist() == [False, True]
    _, vis = translate(s, 0, -10)  # the first box's bottom edge lands on row 0
    assert vis.tolist() == [False, False]


def test_an_instance_whose_pixels_all_leave_the_image_is_dropped_even_if_its_box_stays():
    """Two diagonal pixels of instance 7 span the box [0, 0, 10, 10]; a shift by (-5, 11) keeps part of the
    box inside, but neither pixel: the mask decides, and the instance is not visible."""
    mask = np.full((H, W), 255, np.uint8)
    mask[0, 0] = mask[9, 9] = 7
    mask[2:6, 20:25] = 8
    s = _sample([[0, 0, 10, 10], [20, 2, 25, 6]], mask, [7, 8])
    out, vis = translate(s, -5, 11)
    assert vis.tolist() == [False, True]
    assert out.box_direct[1].tolist() == [15, 13, 20, 17]


def test_a_box_touching_the_border_is_not_cut():
    s = _sample([[0, 0, W, H]])
    assert not cut_by_border(s, 0, 0, False) and not cut_by_border(s, 0, 0, True)
    assert cut_by_border(s, 1, 0, False) and cut_by_border(s, 0, -1, False)


def test_hflip_prob_one_always_flips():
    s = _sample([[2, 3, 8, 10]])
    cfg = AugmentConfig(True, 1.0, 0)
    for seed in range(20):
        a, _ = augment(s, cfg, np.random.default_rng(seed))
        assert a.K[0, 2] == W - 1 - K[0, 2] and a.box_direct.tolist() == [[W - 8, 3, W - 2, 10]]


def test_translation_draws_cover_both_ends_of_the_range():
    """max_translate_px m: dx, dy uniform on the integers -m..m, both ends included."""
    s = _sample([[10, 8, 14, 12]])
    cfg = AugmentConfig(True, 0.0, 1)
    seen = set()
    for seed in range(60):
        a, _ = augment(s, cfg, np.random.default_rng(seed))
        seen.add((int(a.K[0, 2] - K[0, 2]), int(a.K[1, 2] - K[1, 2])))
    assert {dx for dx, _ in seen} == {-1, 0, 1} and {dy for _, dy in seen} == {-1, 0, 1}


def test_exact_cut_boxes_false_never_decodes_the_mask():
    s = _sample([[0, 0, 6, 6]])  # any shift left or up cuts it
    mask = np.full((H, W), 255, np.uint8)
    mask[0:6, 0:6] = 1
    s.instance_id = np.array([1])
    calls = []

    def loader():
        calls.append(1)
        return mask

    for exact in (False, True):
        calls.clear()
        for seed in range(20):
            augment(s, AugmentConfig(True, 0.0, 3, exact_cut_boxes=exact), np.random.default_rng(seed), loader)
        assert bool(calls) is exact
