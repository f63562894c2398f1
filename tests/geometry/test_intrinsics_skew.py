"""Intrinsics edits keep a skewed K consistent with project(): a resize maps u' = sx (u + 0.5) - 0.5 and a
mirror u' = W - 1 - u for a K with K[0, 1] != 0 too (parse_intrinsics accepts such a 3x3 K from a file)."""

import numpy as np

from yopo.geometry.camera import MIRROR_X, flip_intrinsics, project, scale_intrinsics

K = np.array([[600.0, 5.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
P = np.array([[0.1, -0.2, 0.8], [-0.3, 0.15, 1.4]])


def test_scale_intrinsics_scales_the_skew():
    uv = project(P, K)
    assert np.allclose(project(P, scale_intrinsics(K, 0.5, 0.25)),
                       np.column_stack([0.5 * (uv[:, 0] + 0.5) - 0.5, 0.25 * (uv[:, 1] + 0.5) - 0.5]))


def test_flip_intrinsics_negates_the_skew():
    uv = project(P, K)
    assert np.allclose(project(P @ MIRROR_X.T, flip_intrinsics(K, 640)), np.column_stack([639 - uv[:, 0], uv[:, 1]]))
