"""Rotation representations and distances (numpy and torch).

The 6D representation is Zhou et al., "On the continuity of rotation
representations in neural networks" (CVPR 2019), which the paper uses for the
rotation branch: the first two columns of R, orthonormalised by Gram-Schmidt.
"""

from __future__ import annotations


import numpy as np
import torch

# numpy-only, in their own module so that torch-free code (the synthetic generator, the CLI) can use them
from .axis_rotations import rot_x, rot_y, rot_z

_Y_AXIS = (0.0, 1.0, 0.0)


def rot6d_to_matrix(d6: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Map (..., 6) vectors to rotation matrices (..., 3, 3) by Gram-Schmidt.

    ``d6[..., :3]`` and ``d6[..., 3:]`` are the unnormalised first and second
    columns a1, a2. The result is a rotation (det +1) unless the input is degenerate:
    for a1 = 0 (below ``eps``), a2 = 0 or a2 parallel to a1 a column is zero and the
    matrix is singular (det 0), silently; the gradient stays finite there. Near-parallel
    inputs lose orthonormality gradually in float32 (max |R^T R - I| about 3e-3 at
    1e-4 rad between a1 and a2, 3e-2 at 1e-5 rad).
    """
    # Plain Gram-Schmidt as in Zhou et al.; the cross-product form would be more accurate
    # near parallel inputs, but changing it would change every training run's trajectory.
    a1, a2 = d6[..., :3], d6[..., 3:6]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(eps)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(eps)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`rot6d_to_matrix` for proper rotations: the first two columns, (..., 6)."""
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def geodesic_angle(R1: torch.Tensor, R2: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Geodesic distance (radians) between rotation batches: arccos((tr(R1 R2^T) - 1) / 2).

    The cosine is clamped to [-1 + eps, 1 - eps] so the gradient stays finite.
    """
    cos = ((R1 * R2).sum(dim=(-2, -1)) - 1.0) * 0.5
    return torch.acos(cos.clamp(-1.0 + eps, 1.0 - eps))


def y_axis_angle(R1: torch.Tensor, R2: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Angle (radians) between the object y axes R1·e_y and R2·e_y: the distance for y-symmetric objects."""
    cos = (R1[..., :, 1] * R2[..., :, 1]).sum(-1)
    return torch.acos(cos.clamp(-1.0 + eps, 1.0 - eps))


def symmetric_geodesic_angle(
    R1: torch.Tensor, R2: torch.Tensor, symmetric: torch.Tensor, eps: float = 1e-7
) -> torch.Tensor:
    """Symmetry-aware rotation distance (radians), broadcast over leading dims.

    Where ``symmetric`` is true the object is symmetric about its y axis and
    the distance is the angle between the y axes (invariant to rotations of
    either argument about its own y axis); elsewhere it is the full geodesic.
    This is the rotation error of the NOCS protocol, used by both the matcher
    and the rotation loss so that they agree.
    """
    full = geodesic_angle(R1, R2, eps)
    sym = y_axis_angle(R1, R2, eps)
    return torch.where(symmetric.to(torch.bool), sym, full)


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniformly random rotation(s) from unit quaternions (numpy)."""
    q = rng.normal(size=(1 if n is None else n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    return R[0] if n is None else R


def is_rotation(R: np.ndarray, atol: float = 1e-4) -> np.ndarray:
    """Whether each (..., 3, 3) matrix is orthonormal with det +1 (within ``atol``); NaN gives False."""
    R = np.asarray(R, dtype=np.float64)
    finite = np.isfinite(R).all(axis=(-2, -1))
    R = np.where(finite[..., None, None], R, 0.0)  # keep det() quiet on NaN/inf input
    ortho = np.abs(np.einsum("...ji,...jk->...ik", R, R) - np.eye(3)).max(axis=(-2, -1)) <= atol
    det = np.abs(np.linalg.det(R) - 1.0) <= atol
    return ortho & det & finite


def rotation_angle_deg(R1: np.ndarray, R2: np.ndarray) -> np.ndarray:
    """Geodesic angle in degrees between numpy rotation batches (clipped arccos)."""
    cos = (np.einsum("...ij,...ij->...", R1, R2) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


__all__ = [
    "rot6d_to_matrix",
    "matrix_to_rot6d",
    "geodesic_angle",
    "y_axis_angle",
    "symmetric_geodesic_angle",
    "rot_x",
    "rot_y",
    "rot_z",
    "random_rotation",
    "is_rotation",
    "rotation_angle_deg",
]

