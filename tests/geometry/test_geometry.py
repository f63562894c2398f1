"""Geometry against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from yopo.categories import NOCS, REAL_INTRINSICS, intrinsics_matrix
from yopo.geometry.boxes import box_cxcywh_to_xyxy, box_xyxy_to_cxcywh, generalized_box_iou, mask_to_box, nms
from yopo.geometry.camera import backproject, flip_intrinsics, project, scale_intrinsics
from yopo.geometry.cuboids import cuboid_corners, projected_box, transform_points
from yopo.geometry.rotations import (
    geodesic_angle,
    is_rotation,
    matrix_to_rot6d,
    random_rotation,
    rot6d_to_matrix,
    rot_y,
    rot_z,
    symmetric_geodesic_angle,
)

K = intrinsics_matrix(*REAL_INTRINSICS)


def test_rot6d_gives_proper_rotation_and_roundtrips():
    torch.manual_seed(0)
    d6 = torch.randn(100, 6, dtype=torch.float64, requires_grad=True)
    R = rot6d_to_matrix(d6)
    eye = torch.eye(3, dtype=torch.float64).expand(100, 3, 3)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(R), torch.ones(100, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-12)
    R.sum().backward()
    assert torch.isfinite(d6.grad).all() and d6.grad.abs().sum() > 0


def test_geodesic_closed_form():
    a = np.deg2rad(np.array([0.0, 10.0, 90.0, 170.0]))
    R1 = torch.from_numpy(rot_z(a))
    R2 = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
    ang = geodesic_angle(R1, R2)
    assert torch.allclose(ang[1:], torch.from_numpy(a[1:]), atol=1e-6)
    assert ang[0] < 1e-3  # clamped near zero for a finite gradient
    assert torch.allclose(geodesic_angle(R1, R2), geodesic_angle(R2, R1))


def test_symmetric_geodesic_invariant_to_y_rotation():
    rng = np.random.default_rng(1)
    R = torch.from_numpy(random_rotation(rng, 20))
    Ry = torch.from_numpy(rot_y(rng.uniform(0, 2 * math.pi, 20)))
    sym = torch.ones(20, dtype=torch.bool)
    d = symmetric_geodesic_angle(R @ Ry, R, sym)
    assert d.max() < 1e-3
    d_full = symmetric_geodesic_angle(R @ Ry, R, ~sym)
    assert d_full.max() > 0.1


def test_symmetric_mask_follows_nocs_rule():
    ids = np.array([1, 2, 3, 4, 5, 6, 6])
    vis = np.array([1, 1, 1, 1, 1, 1, 0])
    assert NOCS.symmetric_mask(ids, vis).tolist() == [True, True, False, True, False, False, True]
    assert NOCS.is_symmetric(6, handle_visible=0) and not NOCS.is_symmetric(3)


def test_backprojection_inverts_projection():
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.2, 0.2, 50), rng.uniform(0.3, 1.5, 50)])
    uv = project(pts, K)
    assert np.allclose(backproject(uv, pts[:, 2], K), pts, atol=1e-12)
    t = backproject(torch.from_numpy(uv), torch.from_numpy(pts[:, 2]), torch.from_numpy(K))
    assert torch.allclose(t, torch.from_numpy(pts), atol=1e-10)


def test_backprojection_uses_the_skew_of_k_and_broadcasts_a_scalar_depth():
    # project() applies the full K; backproject must invert it, skew included (numpy and torch)
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.2, 0.2, 20), rng.uniform(0.3, 1.5, 20)])
    Ks = K.copy()
    Ks[0, 1] = 5.0
    uv = project(pts, Ks)
    assert np.allclose(backproject(uv, pts[:, 2], Ks), pts, atol=1e-12)
    t = backproject(torch.from_numpy(uv), torch.from_numpy(pts[:, 2]), torch.from_numpy(Ks))
    assert torch.allclose(t, torch.from_numpy(pts), atol=1e-10)
    # one depth for every pixel: (N, 2) with a scalar z gives (N, 3) at that depth
    flat = pts * (0.8 / pts[:, 2:3])
    uv = project(flat, Ks)
    assert np.allclose(backproject(uv, 0.8, Ks), flat, atol=1e-12)
    t = backproject(torch.from_numpy(uv), 0.8, torch.from_numpy(Ks))
    assert t.shape == (20, 3) and torch.allclose(t, torch.from_numpy(flat), atol=1e-10)
    t = backproject(torch.from_numpy(uv), torch.tensor(0.8, dtype=torch.float64), torch.from_numpy(Ks))
    assert torch.allclose(t, torch.from_numpy(flat), atol=1e-10)


def test_scale_and_flip_intrinsics_move_pixels_consistently():
    p = np.array([[0.1, -0.05, 0.8]])
    uv = project(p, K)[0]
    K2 = scale_intrinsics(K, 0.5, 0.5)
    assert np.allclose(project(p, K2)[0], 0.5 * (uv + 0.5) - 0.5)
    Kf = flip_intrinsics(K, 640)
    mirrored = p * np.array([-1.0, 1.0, 1.0])
    assert np.allclose(project(mirrored, Kf)[0], [639 - uv[0], uv[1]])


def test_boxes_convert_and_giou():
    b = torch.tensor([[0.5, 0.5, 0.2, 0.4]])
    assert torch.allclose(box_xyxy_to_cxcywh(box_cxcywh_to_xyxy(b)), b)
    a = torch.tensor([[0.0, 0.0, 1.0, 1.0]])
    c = torch.tensor([[2.0, 0.0, 3.0, 1.0]])
    # IoU 0, hull area 3, union 2 -> GIoU = -1/3
    assert torch.allclose(generalized_box_iou(a, c), torch.tensor([[-1.0 / 3.0]]))
    assert torch.allclose(generalized_box_iou(a, a), torch.tensor([[1.0]]))


def test_nms_worked_case():
    # A and B: intersection 8 x 10, union 120 -> IoU 2/3; C overlaps neither; D is B shifted, IoU(B, D) = 1/3
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0], [2.0, 0.0, 12.0, 10.0], [50.0, 50.0, 60.0, 60.0],
                          [7.0, 0.0, 17.0, 10.0]])
    scores = torch.tensor([0.9, 0.8, 0.7, 0.6])
    # IoU(A, D) = 3/17: D survives A; B is dropped by A, so it cannot drop D
    assert nms(boxes, scores, 0.5).tolist() == [0, 2, 3]
    assert nms(boxes, scores, 0.7).tolist() == [0, 1, 2, 3]      # 2/3 is not above 0.7
    assert nms(boxes, scores, 0.3).tolist() == [0, 2, 3]
    assert nms(boxes, scores, 0.1).tolist() == [0, 2]            # 3/17 > 0.1: A drops D as well
    # class-wise: B of another class than A survives, and then drops D (1/3 > 0.3) of its own class
    classes = torch.tensor([0, 1, 0, 1])
    assert nms(boxes, scores, 0.3, classes).tolist() == [0, 1, 2]
    # order follows the scores, not the input order; a zero-area box suppresses nothing
    assert nms(boxes, torch.tensor([0.1, 0.8, 0.7, 0.6]), 0.5).tolist() == [1, 2, 3]  # B drops A
    flat = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    assert nms(flat, torch.tensor([0.5, 0.4]), 0.5).tolist() == [0, 1]
    assert nms(torch.zeros(0, 4), torch.zeros(0), 0.5).tolist() == []


def test_cuboid_projection_contains_centre():
    size = np.array([0.1, 0.2, 0.1])
    corners = cuboid_corners(size)
    assert corners.shape == (8, 3) and np.allclose(corners.max(0), size / 2)
    R, t = rot_y(0.3), np.array([0.0, 0.0, 1.0])
    box = projected_box(R, t, size, K)
    u, v = project(t, K)
    assert box[0] < u < box[2] and box[1] < v < box[3]
    assert np.allclose(transform_points(corners, R, t).mean(0), t)


def test_projected_box_of_a_cuboid_reaching_behind_the_camera_is_clipped_at_the_near_plane():
    # t_z = 0.1 m and a 0.5 m cube: z from -0.15 to 0.35. Its corners behind the camera would
    # project to mirrored pixels; clipped at z = NEAR_PLANE_M the box reaches f x / NEAR beyond
    # the principal point on the sides that cross the plane, and stays exact on the others
    from yopo.geometry.cuboids import NEAR_PLANE_M

    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    size = np.array([0.5, 0.5, 0.5])
    box = projected_box(np.eye(3), np.array([0.0, 0.0, 0.1]), size, K)
    assert np.allclose(box, [cx - fx * 0.25 / NEAR_PLANE_M, cy - fy * 0.25 / NEAR_PLANE_M,
                             cx + fx * 0.25 / NEAR_PLANE_M, cy + fy * 0.25 / NEAR_PLANE_M])
    # shifted right by 0.3 m: x from 0.05 to 0.55; the left side is the near face's far corner x/z
    shifted = projected_box(np.eye(3), np.array([0.3, 0.0, 0.1]), size, K)
    assert shifted[0] == pytest.approx(cx + fx * 0.05 / 0.35)
    assert shifted[2] == pytest.approx(cx + fx * 0.55 / NEAR_PLANE_M)
    # batched, with a cuboid in front (the plain corner box) beside it
    t = np.array([[0.0, 0.0, 1.0], [0.3, 0.0, 0.1]])
    both = projected_box(np.stack([np.eye(3)] * 2), t, np.stack([size] * 2), K)
    assert np.allclose(both[0], projected_box(np.eye(3), t[0], size, K)) and np.allclose(both[1], shifted)
    # nothing in front of the plane: no box
    with pytest.raises(ValueError, match=r"lies behind the camera \(largest corner depth z = -0\.75 m\)"):
        projected_box(np.eye(3), np.array([0.0, 0.0, -1.0]), size, K)


def test_mask_to_box_exclusive_max():
    m = np.zeros((10, 10), bool)
    m[2:5, 3:7] = True
    assert mask_to_box(m).tolist() == [3, 2, 7, 5]
    assert mask_to_box(np.zeros((3, 3), bool)) is None


@pytest.mark.parametrize("bad", [np.diag([1.0, 1.0, -1.0]), np.full((3, 3), np.inf), 2 * np.eye(3)])
def test_is_rotation_rejects(bad):
    assert not is_rotation(bad)
    assert is_rotation(np.eye(3))
