"""Geometry edges against closed forms: full axis-rotation matrices, the 6D map, geodesic distances of
non-commuting rotations, uniform random rotations, NMS of one box and of score ties, intrinsics edits
(translation, copies, the mirror matrix), and projected boxes of rotated cuboids clipped at the near plane."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from yopo.categories import REAL_INTRINSICS, intrinsics_matrix
from yopo.geometry.boxes import mask_to_box, nms
from yopo.geometry.camera import MIRROR_X, backproject, flip_intrinsics, project, scale_intrinsics, translate_intrinsics
from yopo.geometry.cuboids import NEAR_PLANE_M, projected_box, projected_corners, transform_points
from yopo.geometry.rotations import (
    geodesic_angle,
    is_rotation,
    matrix_to_rot6d,
    random_rotation,
    rot6d_to_matrix,
    rot_x,
    rot_y,
    rot_z,
    rotation_angle_deg,
    y_axis_angle,
)

K = intrinsics_matrix(*REAL_INTRINSICS)


# ---------------------------------------------------------------- axis rotations

def test_axis_rotations_match_their_full_closed_forms():
    """Every entry of rot_x / rot_y / rot_z (not only the image of one axis), batched and in float64."""
    a = np.array([0.3, -1.2])
    c, s = np.cos(a), np.sin(a)
    for i in range(2):
        ci, si = c[i], s[i]
        assert np.allclose(rot_x(a)[i], [[1, 0, 0], [0, ci, -si], [0, si, ci]], atol=1e-15)
        assert np.allclose(rot_y(a)[i], [[ci, 0, si], [0, 1, 0], [-si, 0, ci]], atol=1e-15)
        assert np.allclose(rot_z(a)[i], [[ci, -si, 0], [si, ci, 0], [0, 0, 1]], atol=1e-15)
    for f in (rot_x, rot_y, rot_z):
        assert f(a).shape == (2, 3, 3) and f(a).dtype == np.float64 and f(0.3).dtype == np.float64
        assert is_rotation(f(a)).all()
    # each fixes its own axis
    ex, ey, ez = np.eye(3)
    assert np.allclose(rot_x(0.7) @ ex, ex) and np.allclose(rot_y(0.7) @ ey, ey) and np.allclose(rot_z(0.7) @ ez, ez)


# ---------------------------------------------------------------- 6D representation and distances

def test_rot6d_of_known_columns_gives_the_known_matrix():
    """The 6D vector is the first two COLUMNS: rot6d(R[:, 0], R[:, 1]) = R for R = rot_z(t) rot_x(u), and back."""
    R = torch.from_numpy(rot_z(0.4) @ rot_x(-0.9))
    d6 = torch.cat((R[:, 0], R[:, 1]))
    assert torch.allclose(rot6d_to_matrix(d6), R, atol=1e-12)
    assert torch.allclose(matrix_to_rot6d(R), d6, atol=0)
    # unnormalised, non-orthogonal input: Gram-Schmidt keeps a1's direction and the a1-a2 plane
    out = rot6d_to_matrix(torch.tensor([2.0, 0.0, 0.0, 3.0, 4.0, 0.0], dtype=torch.float64))
    assert torch.allclose(out, torch.eye(3, dtype=torch.float64), atol=1e-12)


def test_geodesic_of_non_commuting_rotations_uses_the_relative_rotation():
    """angle(Rz(a) R, R) = a for any R (the relative rotation R1 R2^T), in torch and numpy (degrees)."""
    rng = np.random.default_rng(5)
    R = random_rotation(rng, 8)
    a = np.linspace(0.1, 2.5, 8)
    R1 = rot_z(a) @ R
    assert torch.allclose(geodesic_angle(torch.from_numpy(R1), torch.from_numpy(R)), torch.from_numpy(a), atol=1e-6)
    assert np.allclose(rotation_angle_deg(R1, R), np.degrees(a), atol=1e-5)
    assert torch.allclose(geodesic_angle(torch.from_numpy(R), torch.from_numpy(R)), torch.zeros(8, dtype=torch.float64),
                          atol=1e-3)


def test_geodesic_gradient_is_finite_at_a_half_turn():
    """At exactly 180 degrees the clamp keeps d acos finite (docstring: clamped to [-1 + eps, 1 - eps])."""
    R1 = torch.from_numpy(rot_z(np.pi)).requires_grad_(True)
    ang = geodesic_angle(R1, torch.eye(3, dtype=torch.float64))
    assert float(ang.detach()) == pytest.approx(math.pi, abs=1e-3)
    ang.backward()
    assert torch.isfinite(R1.grad).all()


def test_rotation_angle_deg_of_identical_rotations_is_zero_not_nan():
    """cos rounds above 1 for many R; the clip keeps the angle 0 instead of NaN."""
    R = random_rotation(np.random.default_rng(6), 500)
    cos = (np.einsum("...ij,...ij->...", R, R) - 1.0) / 2.0
    assert (cos > 1.0).any()  # the case the clip is there for does occur
    ang = rotation_angle_deg(R, R)
    assert np.isfinite(ang).all() and ang.max() < 1e-5


def test_y_axis_angle_of_an_upside_down_object_is_pi():
    """An object turned upside down (y axis flipped) is pi away, not 0: y-symmetry is not up-down symmetry."""
    R1 = torch.from_numpy(rot_x(np.array([np.pi, np.pi / 2])))
    ang = y_axis_angle(R1, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    assert torch.allclose(ang, torch.tensor([math.pi, math.pi / 2], dtype=torch.float64), atol=1e-3)


# ---------------------------------------------------------------- random rotations and is_rotation

def test_random_rotation_is_a_proper_rotation_of_the_right_shape():
    rng = np.random.default_rng(7)
    R = random_rotation(rng, 200)
    assert R.shape == (200, 3, 3) and is_rotation(R).all()
    one = random_rotation(rng)
    assert one.shape == (3, 3) and is_rotation(one)


def test_random_rotation_is_uniform_haar_moments():
    """Haar measure: E[R] = 0 and E[R_ij^2] = 1/3 (std of each mean about 0.005 at n = 20000)."""
    R = random_rotation(np.random.default_rng(8), 20000)
    assert np.abs(R.mean(0)).max() < 0.03
    assert np.abs((R ** 2).mean(0) - 1.0 / 3.0).max() < 0.03


def test_is_rotation_accepts_a_non_trivial_rotation():
    """R^T R = I (not R R = I): rotations other than the identity and half-turns pass."""
    assert is_rotation(rot_z(0.3)) and is_rotation(rot_x(1.0) @ rot_y(-0.4))
    assert is_rotation(np.stack([rot_z(0.3), np.eye(3), 2 * np.eye(3)])).tolist() == [True, True, False]


# ---------------------------------------------------------------- boxes

def test_nms_of_a_single_box_keeps_it():
    assert nms(torch.tensor([[0.0, 0.0, 4.0, 4.0]]), torch.tensor([0.3]), 0.5).tolist() == [0]


def test_nms_score_ties_keep_the_earlier_box():
    """Equal scores: the box that comes first in the input survives (docstring), whatever the count."""
    n = 40
    boxes = torch.tensor([[0.0, 0.0, 10.0, 10.0]]).repeat(n, 1)
    assert nms(boxes, torch.full((n,), 0.5), 0.5).tolist() == [0]
    # two clusters with one tied score each: kept indices are the first of each cluster
    boxes = torch.cat([boxes, torch.tensor([[50.0, 50.0, 60.0, 60.0]]).repeat(n, 1)])
    assert nms(boxes, torch.full((2 * n,), 0.5), 0.5).tolist() == [0, n]


def test_mask_to_box_of_a_single_pixel_and_a_wide_mask():
    m = np.zeros((4, 9), bool)
    m[3, 8] = True
    assert mask_to_box(m).tolist() == [8, 3, 9, 4]
    m[0, 1] = True
    assert mask_to_box(m).tolist() == [1, 0, 9, 4]


# ---------------------------------------------------------------- intrinsics

def test_torch_backprojection_keeps_float64_precision_of_a_numpy_k():
    """float64 pixels with a numpy K: K is used at the pixels' precision, so torch and numpy agree to 1e-12 m."""
    rng = np.random.default_rng(4)
    pts = np.column_stack([rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.2, 0.2, 20), rng.uniform(0.3, 1.5, 20)])
    uv = project(pts, K)
    t = backproject(torch.from_numpy(uv), torch.from_numpy(pts[:, 2]), K)
    assert t.dtype == torch.float64
    assert np.allclose(t.numpy(), backproject(uv, pts[:, 2], K), rtol=0, atol=1e-12)
    assert np.allclose(t.numpy(), pts, rtol=0, atol=1e-12)


def test_translate_intrinsics_shifts_every_pixel():
    p = np.array([[0.1, -0.05, 0.8], [-0.2, 0.1, 1.3]])
    K2 = translate_intrinsics(K, 12.5, -7.0)
    assert np.allclose(project(p, K2), project(p, K) + [12.5, -7.0])


def test_intrinsics_edits_return_copies():
    """scale / translate / flip leave the caller's K untouched."""
    K0 = K.copy()
    scale_intrinsics(K0, 0.5, 0.5)
    translate_intrinsics(K0, 3.0, 4.0)
    flip_intrinsics(K0, 640)
    assert np.array_equal(K0, K)


def test_mirror_matrix_matches_flipped_intrinsics():
    """The pose change of a mirrored image is MIRROR_X = diag(-1, 1, 1): a point p seen at (u, v) is seen
    at (W - 1 - u, v) as MIRROR_X p through flip_intrinsics(K, W)."""
    assert np.array_equal(MIRROR_X, np.diag([-1.0, 1.0, 1.0]))
    p = np.array([0.1, -0.05, 0.8])
    u, v = project(p, K)
    assert np.allclose(project(MIRROR_X @ p, flip_intrinsics(K, 640)), [639 - u, v])


# ---------------------------------------------------------------- cuboids

def test_transform_points_and_projected_corners_of_a_quarter_turn():
    """R = rot_z(90 deg) maps (x, y, z) to (-y, x, z): each corner of a posed box, and its pixel."""
    R, t = rot_z(np.pi / 2), np.array([0.1, 0.0, 1.0])
    assert np.allclose(transform_points(np.array([[1.0, 0.0, 0.0], [0.0, 2.0, 3.0]]), R, t),
                       [[0.1, 1.0, 1.0], [-1.9, 0.0, 4.0]], atol=1e-12)
    size = np.array([0.2, 0.4, 0.6])
    uv = projected_corners(R, t, size, K)
    corners = np.array([[sx * 0.1, sy * 0.2, sz * 0.3] for sx, sy, sz in itertools.product((1, -1), repeat=3)])
    cam = np.column_stack([-corners[:, 1], corners[:, 0], corners[:, 2]]) + t
    expected = np.column_stack([K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2], K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]])
    assert uv.shape == (8, 2) and np.allclose(uv, expected)


def test_projected_box_clips_a_cuboid_whose_near_face_is_in_front_of_the_camera_but_behind_the_plane():
    """A 0.5 m cube whose near face is at z = 0.5 mm (> 0 but < NEAR_PLANE_M): still clipped at the plane,
    so the box reaches f * 0.25 / NEAR_PLANE_M from the principal point, not f * 0.25 / 0.0005."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    box = projected_box(np.eye(3), np.array([0.0, 0.0, 0.25 + 5e-4]), np.array([0.5, 0.5, 0.5]), K)
    assert np.allclose(box, [cx - fx * 0.25 / NEAR_PLANE_M, cy - fy * 0.25 / NEAR_PLANE_M,
                             cx + fx * 0.25 / NEAR_PLANE_M, cy + fy * 0.25 / NEAR_PLANE_M])


def _clipped_box_reference(R, t, size, K):
    """Box of the cuboid clipped at z = NEAR_PLANE_M, built independently of the module's corner order and
    edge table: corners from itertools, edges = corner pairs that differ in one coordinate, each edge
    cut at the plane by its own line equation."""
    corners = np.array([0.5 * size * np.array(s) for s in itertools.product((1.0, -1.0), repeat=3)])
    cam = corners @ R.T + t
    pts = [p for p in cam if p[2] >= NEAR_PLANE_M]
    for i, j in itertools.combinations(range(8), 2):
        if np.count_nonzero(corners[i] != corners[j]) != 1:
            continue
        p, q = cam[i], cam[j]
        if (p[2] - NEAR_PLANE_M) * (q[2] - NEAR_PLANE_M) < 0:
            s = (NEAR_PLANE_M - p[2]) / (q[2] - p[2])
            pts.append(p + s * (q - p))
    pts = np.array(pts)
    uv = np.column_stack([K[0, 0] * pts[:, 0] / pts[:, 2] + K[0, 1] * pts[:, 1] / pts[:, 2] + K[0, 2],
                          K[1, 1] * pts[:, 1] / pts[:, 2] + K[1, 2]])
    return np.concatenate([uv.min(0), uv.max(0)])


def test_projected_box_of_rotated_cuboids_across_the_camera_plane_matches_an_independent_clip():
    """Rotated cuboids that straddle the camera plane (edges oblique to it): the box of the clipped solid."""
    rng = np.random.default_rng(9)
    R = random_rotation(rng, 12)
    size = np.array([0.4, 0.3, 0.5])
    t = np.column_stack([rng.uniform(-0.1, 0.1, 12), rng.uniform(-0.1, 0.1, 12), rng.uniform(0.02, 0.12, 12)])
    boxes = projected_box(R, t, np.broadcast_to(size, (12, 3)), K)
    for i in range(12):
        depth = (np.array([0.5 * size * np.array(s) for s in itertools.product((1.0, -1.0), repeat=3)])
                 @ R[i].T + t[i])[:, 2]
        assert depth.min() < 0 < depth.max() - NEAR_PLANE_M  # really across the plane
        ref = _clipped_box_reference(R[i], t[i], size, K)
        assert np.allclose(boxes[i], ref, rtol=1e-9, atol=1e-6), i
        assert np.allclose(projected_box(R[i], t[i], size, K), ref, rtol=1e-9, atol=1e-6)
