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


def projected_box(R: np.ndarray, t: np.ndarray, size: np.ndarray, K: np.ndarray) -> np.ndarray:
    """xyxy 2D box (..., 4) enclosing the projected cuboid corners.

    Every corner must lie in front of the camera (z > 0): a corner behind it projects to a
    mirrored pixel (z = 0 to infinity), so the box would be meaningless. ``ValueError``
    naming the smallest corner depth (and, for a batch, the first offending box) otherwise.
    """
    pts = transform_points(cuboid_corners(size), R, t)
    depth = pts[..., 2]  # (..., 8)
    bad = ~(depth > 0)  # NaN fails too
    if bad.any():
        where = "" if depth.ndim == 1 else f" (box {tuple(int(i) for i in np.argwhere(bad.any(axis=-1))[0])})"
        raise ValueError(f"projected_box: smallest cuboid corner depth z = {float(np.min(depth)):.4g} m{where}; "
                         "every corner must be in front of the camera (z > 0)")
    uv = project(pts, K)
    return np.concatenate([uv.min(axis=-2), uv.max(axis=-2)], axis=-1)
