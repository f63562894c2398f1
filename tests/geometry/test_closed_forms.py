"""Closed forms: elementwise GIoU, anisotropic intrinsics scaling, right-handed axis rotations, NMS
at exactly its threshold."""

from __future__ import annotations

import numpy as np
import torch

from yopo.categories import REAL_INTRINSICS, intrinsics_matrix
from yopo.geometry.boxes import elementwise_generalized_box_iou, generalized_box_iou, nms
from yopo.geometry.camera import project, scale_intrinsics
from yopo.geometry.rotations import rot_x, rot_y, rot_z

K = intrinsics_matrix(*REAL_INTRINSICS)


def test_elementwise_giou_closed_form_and_pairwise_diagonal():
    a = torch.tensor([[0.0, 0.0, 1.0, 1.0], [0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[2.0, 0.0, 3.0, 1.0], [1.0, 1.0, 3.0, 3.0]])
    # pair 0: disjoint, union 2, hull 3 -> -1/3; pair 1: inter 1, union 7, hull 9 -> 1/7 - 2/9
    assert torch.allclose(elementwise_generalized_box_iou(a, b), torch.tensor([-1 / 3, 1 / 7 - 2 / 9]))
    g = torch.Generator().manual_seed(0)
    x0, y0 = torch.rand(50, 2, generator=g), torch.rand(50, 2, generator=g)
    x, y = torch.cat([x0, x0 + torch.rand(50, 2, generator=g)], 1), torch.cat([y0, y0 + torch.rand(50, 2, generator=g)], 1)
    assert torch.allclose(elementwise_generalized_box_iou(x, y), generalized_box_iou(x, y).diagonal(), atol=1e-6)


def test_scale_intrinsics_anisotropic():
    p = np.array([[0.1, -0.05, 0.8]])
    u, v = project(p, K)[0]
    K2 = scale_intrinsics(K, 0.5, 0.25)
    assert np.allclose(project(p, K2)[0], [0.5 * (u + 0.5) - 0.5, 0.25 * (v + 0.5) - 0.5])


def test_axis_rotations_are_right_handed():
    ex, ey, ez = np.eye(3)
    assert np.allclose(rot_y(np.pi / 2) @ ez, ex)   # y: z -> x
    assert np.allclose(rot_x(np.pi / 2) @ ey, ez)   # x: y -> z
    assert np.allclose(rot_z(np.pi / 2) @ ex, ey)   # z: x -> y


def test_nms_keeps_a_box_at_exactly_the_threshold():
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [0.0, 0.0, 10.0, 5.0]])  # IoU = 50 / 100 = 0.5 exactly
    assert nms(boxes, torch.tensor([0.9, 0.8]), 0.5).tolist() == [0, 1]      # "exceeds" is strict
