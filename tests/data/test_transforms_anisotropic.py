"""A resize that changes the aspect ratio (K, corners and boxes exact), and the border-cut test
on flipped boxes."""

from __future__ import annotations

import numpy as np

from yopo.data.transforms import resize
from yopo.geometry.cuboids import projected_corners

from test_transforms import _sample


def test_resize_anisotropic_exact():
    s, _ = _sample()
    r = resize(s, 320, 120)  # sx = 1/2, sy = 1/4
    c0 = projected_corners(s.R, s.t, s.size, s.K)
    c1 = projected_corners(r.R, r.t, r.size, r.K)
    sc = np.array([0.5, 0.25])
    assert np.allclose(c1, sc * (c0 + 0.5) - 0.5, atol=1e-9)
    assert np.allclose(r.box_direct, s.box_direct * np.array([0.5, 0.25, 0.5, 0.25]))


def test_cut_by_border_sees_the_flipped_boxes():
    from yopo.data.transforms import Sample, cut_by_border

    img = np.zeros((480, 640, 3), np.uint8)
    box = np.array([[10.0, 10.0, 50.0, 50.0]])  # flipped: [590, 10, 630, 50]
    s = Sample(img, np.eye(3), "nocs", np.array([3]), np.eye(3)[None], np.array([[0.0, 0.0, 1.0]]),
               np.full((1, 3), 0.1), box, box.copy())
    assert cut_by_border(s, 20, 0, flip=True)        # 630 + 20 > 640
    assert not cut_by_border(s, 20, 0, flip=False)   # 50 + 20 inside
    assert cut_by_border(s, -20, 0, flip=False) and not cut_by_border(s, -20, 0, flip=True)
