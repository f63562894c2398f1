"""Metric 3D cuboids: corners, rigid transforms and their 2D projections."""

from __future__ import annotations

import numpy as np

from .camera import project

# Corner order: all sign combinations of (x, y, z) halves, x slowest. Edges below index into it.
_SIGNS = np.array([[sx, sy, sz] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)], dtype=np.float64)
CUBOID_EDGES: tuple[tuple[int, int], ...] = (
    (0, 1), (2, 3), (4, 5), (6, 7),  # along z
    (0, 2), (1, 3), (4, 6), (5, 7),  # along y
    (0, 4), (1, 5), (2, 6), (3, 7),  # along x
)


def cuboid_corners(size: np.ndarray) -> np.ndarray:
    """8 corners (..., 8, 3) of axis-aligned boxes of extents ``size`` (..., 3) centred at the origin."""
    size = np.asarray(size, dtype=np.float64)
    return 0.5 * size[..., None, :] * _SIGNS


def transform_points(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """x_cam = R x_obj + t for points (..., N, 3), R (..., 3, 3), t (..., 3)."""
    return np.einsum("...ij,...nj->...ni", R, points) + np.asarray(t)[..., None, :]


def projected_corners(R: np.ndarray, t: np.ndarray, size: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 8, 2) of the posed cuboid's corners."""
    return project(transform_points(cuboid_corners(size), R, t), K)


#: Depth (m) of the plane a cuboid is clipped at where it reaches behind the camera (see projected_box).
NEAR_PLANE_M = 1e-3


def projected_box(R: np.ndarray, t: np.ndarray, size: np.ndarray, K: np.ndarray) -> np.ndarray:
    """xyxy 2D box (..., 4) enclosing the projection of the posed cuboid.

    A cuboid with every corner in front of the camera gives the box of its projected corners. One
    that reaches behind the camera (a label whose pose puts an object across the camera plane; a
    corner behind it would project to a mirrored pixel) is first clipped at the plane z =
    :data:`NEAR_PLANE_M`: its projection extends far beyond the image on the sides it crosses the
    plane (finite, so that clipping the box to the image gives the image border there), and its
    other sides stay exact. ``ValueError`` when no part of a cuboid is in front of that plane.
    """
    pts = transform_points(cuboid_corners(size), R, t)  # (..., 8, 3)
    depth = pts[..., 2]
    if (depth > NEAR_PLANE_M).all():
        uv = project(pts, K)
        return np.concatenate([uv.min(axis=-2), uv.max(axis=-2)], axis=-1)
    # the clipped cuboid's extreme points: corners in front of the plane and the edges' crossings of it
    a, b = pts[..., [e[0] for e in CUBOID_EDGES], :], pts[..., [e[1] for e in CUBOID_EDGES], :]  # (..., 12, 3)
    za, zb = a[..., 2] - NEAR_PLANE_M, b[..., 2] - NEAR_PLANE_M
    crosses = za * zb < 0
    s = np.where(crosses, za / np.where(crosses, za - zb, 1.0), 0.0)
    inter = a + s[..., None] * (b - a)
    inter[..., 2] = NEAR_PLANE_M  # exactly on the plane (no rounding to just behind it)
    cand = np.concatenate([pts, inter], axis=-2)  # (..., 20, 3)
    valid = np.concatenate([depth >= NEAR_PLANE_M, crosses], axis=-1)  # NaN depths are never valid
    if not valid.any(axis=-1).all():
        where = "" if depth.ndim == 1 else f" (box {tuple(int(i) for i in np.argwhere(~valid.any(axis=-1))[0])})"
        raise ValueError(f"projected_box: the cuboid lies behind the camera (largest corner depth z = "
                         f"{float(np.nanmax(depth)):.4g} m){where}")
    cand[..., 2] = np.where(valid, cand[..., 2], 1.0)  # invalid points: any depth > 0, masked out below
    uv = project(cand, K)
    lo = np.where(valid[..., None], uv, np.inf).min(axis=-2)
    hi = np.where(valid[..., None], uv, -np.inf).max(axis=-2)
    return np.concatenate([lo, hi], axis=-1)
