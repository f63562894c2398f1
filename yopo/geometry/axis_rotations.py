"""Rotations about one camera or object axis (numpy only).

Kept apart from :mod:`yopo.geometry.rotations`, which needs torch, so that the synthetic
generator and the command line start without importing torch; ``rotations`` re-exports them.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rot_x", "rot_y", "rot_z"]


def rot_y(angle: float | np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) about the y axis by ``angle`` radians (numpy)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_x(angle: float | np.ndarray) -> np.ndarray:
    """Rotation matrix about the x axis (numpy)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_z(angle: float | np.ndarray) -> np.ndarray:
    """Rotation matrix about the z axis (numpy)."""
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)
