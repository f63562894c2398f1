"""Pinhole camera: projection, back-projection and how intrinsics follow image edits.

Convention: OpenCV camera frame (x right, y down, z forward), pixel (u, v)
with the centre of the top-left pixel at (0, 0), K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (skew s,
0 for every dataset here).
"""

from __future__ import annotations

import numpy as np
import torch

ArrayLike = np.ndarray | torch.Tensor


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project camera-frame points (..., 3) to pixels (..., 2): u = fx x/z + cx, v = fy y/z + cy."""
    p = np.asarray(points, dtype=np.float64)
    uvw = p @ np.asarray(K, dtype=np.float64).T
    return uvw[..., :2] / uvw[..., 2:3]


def backproject(uv: ArrayLike, z: ArrayLike, K: ArrayLike) -> ArrayLike:
    """Paper Eq. (back-projection): t = z K^-1 [u, v, 1]^T, for numpy or torch inputs.

    ``uv`` is (..., 2) pixels, ``z`` (...) depth in metres or a scalar (broadcast to every
    point), ``K`` (3, 3) or broadcastable (..., 3, 3), an intrinsic matrix
    [[fx, s, cx], [0, fy, cy], [0, 0, 1]] whose skew ``s`` is used as :func:`project` uses
    it. Returns (..., 3) camera-frame points.
    """
    # K is upper triangular with last row (0, 0, 1), so K^-1 [u, v, 1] is a back substitution:
    # y_n = (v - cy) / fy, x_n = (u - cx - s y_n) / fx. With s = 0 (every K of the datasets)
    # it gives the same floats as the skew-free form, so training is unchanged, and it needs no
    # batched solve on the GPU.
    if isinstance(uv, torch.Tensor):
        K = torch.as_tensor(K, dtype=uv.dtype, device=uv.device)
        z = torch.as_tensor(z, dtype=uv.dtype, device=uv.device)
        fx, fy, cx, cy, skew = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
        yn = (uv[..., 1] - cy) / fy
        x = (uv[..., 0] - cx - skew * yn) / fx * z
        y = yn * z
        x, y, z = torch.broadcast_tensors(x, y, z)  # a scalar (or per-image) z for every point
        return torch.stack((x, y, z), dim=-1)
    uv = np.asarray(uv, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    z = np.asarray(z, dtype=np.float64)
    fx, fy, cx, cy, skew = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 0, 1]
    yn = (uv[..., 1] - cy) / fy
    x, y, z = np.broadcast_arrays((uv[..., 0] - cx - skew * yn) / fx * z, yn * z, z)
    return np.stack((x, y, z), axis=-1)


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K after resizing the image by (sx, sy): pixel centres map as u' = sx (u + 0.5) - 0.5."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 0] *= sx
    K2[0, 1] *= sx  # the skew term of u scales with u
    K2[1, 1] *= sy
    K2[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K2[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K2


def translate_intrinsics(K: np.ndarray, du: float, dv: float) -> np.ndarray:
    """K after shifting the image content by (du, dv) pixels (a crop or a pad)."""
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 2] += du
    K2[1, 2] += dv
    return K2


def flip_intrinsics(K: np.ndarray, width: int) -> np.ndarray:
    """K of the horizontally mirrored image of ``width`` pixels: u' = W - 1 - u, so cx' = W - 1 - cx.

    Mirroring also flips the camera's x axis; the matching pose change is
    :data:`MIRROR_X` applied to R and t (see ``yopo.data.transforms``).
    """
    K2 = np.array(K, dtype=np.float64, copy=True)
    K2[0, 1] = -K[0, 1]  # u' = W - 1 - u flips the skew term's sign too (x' = -x, y unchanged)
    K2[0, 2] = width - 1 - K[0, 2]
    return K2


# Reflection of the camera x axis (det -1); a mirrored image shows the scene under this reflection.
MIRROR_X = np.diag([-1.0, 1.0, 1.0])
