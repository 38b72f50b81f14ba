"""Rotations and similarity transforms (shapes in the docstrings; ``a_from_b`` maps frame b into frame a)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError


def rotation_angle_deg(R: NDArray[np.float64]) -> NDArray[np.float64]:
    """Angle of rotation matrices (..., 3, 3) in degrees."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.degrees(np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0)))


def umeyama(src: NDArray[np.float64], dst: NDArray[np.float64]) -> tuple[float, NDArray[np.float64], NDArray[np.float64]]:
    """Similarity ``dst_from_src`` = (s, R, t) minimising sum |dst - (s R src + t)|^2 (Umeyama 1991).

    Args:
        src: (N, 3) points, N >= 3 not collinear.
        dst: (N, 3) points.
    Returns:
        scale s, rotation R (3, 3), translation t (3,).
    Raises:
        InputError: arrays of other shapes, or fewer than 3 points.
    """
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or src.shape[0] < 3:
        raise InputError(f"umeyama needs two (N, 3) arrays with N >= 3, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    a, b = src - mu_s, dst - mu_d
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (a**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s) if var_s > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t
