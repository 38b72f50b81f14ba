"""Landmark-guided volume morph: a radial-basis-function interpolant with an affine part (pure numpy).

Seed 001 ("Synthesis of 3D faces", Enciso et al.), section III: the prototype is first deformed by a scattered-data
interpolation of the landmark displacements (Fang, Raghavan & Richtsmeier, "Volume morphing methods for landmark
based 3D image deformation", 1996). The map is

    f(x) = A x + b + sum_k w_k phi(|x - p_k|)

with ``phi(r) = r`` (the thin-plate spline of 3D, the biharmonic kernel: it minimises the bending energy of the
map, Duchon 1977) or ``phi(r) = exp(-(r / sigma)^2)`` (Gaussian), and the side conditions ``sum_k w_k = 0``,
``sum_k w_k p_k^T = 0`` so the affine part carries every similarity exactly. One dense solve of the
(K + 4) x (K + 4) system; the map is exact at the landmarks (up to ``regularisation``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError


class Kernel(enum.StrEnum):
    """The radial function of the morph."""

    THIN_PLATE = "thin-plate"  # phi(r) = r: biharmonic in 3D, no scale to choose
    GAUSSIAN = "gaussian"  # phi(r) = exp(-(r / sigma)^2): local, sigma to choose


@dataclass(frozen=True, kw_only=True)
class RbfMorph:
    """A fitted morph ``f``: :meth:`apply` maps (N, 3) points of the template's frame to the scan's."""

    centres: NDArray[np.float64]  # (K, 3) the template's landmarks
    weights: NDArray[np.float64]  # (K, 3) the radial weights w_k
    affine: NDArray[np.float64]  # (4, 3): rows A^T (3) then b (1): f(x) = [x, 1] @ affine + ...
    kernel: Kernel  # the radial function
    sigma: float  # the Gaussian's width (unused for the thin plate)

    def apply(self, points: NDArray[np.floating]) -> NDArray[np.float64]:
        """(N, 3) ``f(points)`` for (N, 3) points."""
        x = np.asarray(points, np.float64).reshape(-1, 3)
        phi = _phi(np.linalg.norm(x[:, None, :] - self.centres[None], axis=2), self.kernel, self.sigma)
        return np.hstack([x, np.ones((len(x), 1))]) @ self.affine + phi @ self.weights


def _phi(r: NDArray[np.float64], kernel: Kernel, sigma: float) -> NDArray[np.float64]:
    if kernel is Kernel.THIN_PLATE:
        return r
    return np.exp(-((r / sigma) ** 2))


def fit_rbf(source: NDArray[np.floating], target: NDArray[np.floating], *, kernel: Kernel = Kernel.THIN_PLATE,
            sigma: float | None = None, regularisation: float = 0.0) -> RbfMorph:
    """The morph taking each landmark ``source[k]`` to ``target[k]`` (see the module docstring).

    Args:
        source: (K, 3) the template's landmarks, K >= 4 and not coplanar (the affine part needs 4 points in
            general position).
        target: (K, 3) the same landmarks on the scan.
        kernel: thin plate (default) or Gaussian.
        sigma: the Gaussian's width; None: the mean distance between the source landmarks.
        regularisation: lambda added to the kernel's diagonal (0: exact interpolation; larger: smoother, and the
            landmarks are no longer met exactly).
    Returns:
        The morph.
    Raises:
        InputError: shapes that differ, fewer than 4 landmarks, or landmarks in one plane (no affine part).
    """
    p = np.asarray(source, np.float64)
    q = np.asarray(target, np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or q.shape != p.shape:
        raise InputError(f"RBF morph: source and target landmarks must both be (K, 3), got {p.shape} and {q.shape}")
    k = len(p)
    if k < 4:
        raise InputError(f"RBF morph: {k} landmarks; give at least 4 (not in one plane) so the affine part is fixed")
    centred = p - p.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[-1] <= 1e-9 * max(sv[0], 1e-300):
        raise InputError(f"RBF morph: the {k} template landmarks lie in one plane; add a landmark off that plane")
    dist = np.linalg.norm(p[:, None] - p[None], axis=2)
    s = float(sigma) if sigma is not None else float(dist[np.triu_indices(k, 1)].mean())
    P = np.hstack([p, np.ones((k, 1))])
    M = np.zeros((k + 4, k + 4))
    M[:k, :k] = _phi(dist, kernel, s) + regularisation * np.eye(k)
    M[:k, k:] = P
    M[k:, :k] = P.T
    rhs = np.vstack([q, np.zeros((4, 3))])
    sol = np.linalg.solve(M, rhs)
    return RbfMorph(centres=p, weights=sol[:k], affine=sol[k:], kernel=kernel, sigma=s)
