"""AC-RANSAC: a contrario RANSAC for two-view geometry, in vectorised numpy.

AC-RANSAC (Moisan & Stival, IJCV 2004, "A probabilistic criterion to detect rigid point matches
between two images and estimate the fundamental matrix"; Moisan, Moulon & Monasse, IPOL 2012,
"Automatic homographic registration of a pair of images, with a contrario elimination of
outliers"; Moulon, Monasse & Marlet, ACCV 2012, "Adaptive structure from motion with a contrario
model estimation") replaces RANSAC's fixed inlier threshold with the Number of False Alarms of a
model: the expected number of models at least as good as the observed one that would arise from
purely random correspondences. For a hypothesis whose residuals over all ``n`` correspondences,
sorted increasingly, are ``e_1 <= ... <= e_n`` (squared pixel errors), the NFA of keeping the
``k`` best as inliers is (ACCV 2012, eq. 1-2)::

    NFA(k) = N_out * (n - s) * C(n, k) * C(k, s) * (alpha0 * e_k ** d) ** (k - s)

where ``s`` is the minimal sample size, ``N_out`` the number of models the minimal solver returned
for the sample (up to 3 for the 7-point F, up to 10 for the 5-point E, 1 for H), and
``alpha0 * e ** d`` the probability that a uniformly random point of image 2 has an error below
``e``:

* point-to-line errors (F, E): the points within distance ``r`` of a line crossing an image of
  diagonal ``D`` and area ``A`` cover at most ``2 r D``, so ``P = 2 D / A * r``. Residuals are
  squared distances ``e = r**2``, hence ``alpha0 = 2 D / A`` and ``d = 0.5``.
* point-to-point errors (H): the disc of radius ``r`` has area ``pi r**2``, so
  ``P = pi / A * r**2``; with ``e = r**2`` that is ``alpha0 = pi / A`` and ``d = 1``.

This is exactly OpenMVG's design (``robust_estimator_ACRansac.hpp`` with its kernel adaptors:
``logalpha0 = log10(2 D / A)`` resp. ``log10(pi / A)``, ``multError = 0.5`` resp. ``1.0`` applied
to squared residuals), except that we compute residuals directly in pixels of image 2 instead of
normalised coordinates, so no normalisation factor enters ``alpha0``. Everything is computed in
log10 (``scipy.special.gammaln`` tables for the binomials) and the NFA is minimised over
``k = s + 1 .. n`` for every hypothesis; a model is meaningful when ``log10 NFA < 0``.

The sampling loop follows OpenMVG: ``max_iterations`` minus a 10 % reserve are run drawing samples
uniformly from all correspondences; as soon as a meaningful model improves the best one, the
following samples are drawn only from its inliers and (the first time) the loop is shortened to
the current iteration plus the reserve (early exit). If the main budget is spent without a
meaningful model, the reserve samples from the inliers of the best (non-meaningful) model found.
Hypotheses are generated, solved and scored in chunks of tens of samples at once (a
``(models, n)`` residual array sorted along rows), so the update of the sampling pool happens per
chunk, not per sample; the chunk sizes grow (16, 32, 64, 128 ...) to keep the early exit cheap.

Minimal solvers, all batched over samples and written here:

* F: 7-point algorithm (Hartley & Zisserman, "Multiple View Geometry", 2nd ed., sec. 11.1.2) on
  Hartley-normalised points (ibid. sec. 4.4.4): null space ``F1, F2`` of the 7x9 system, real
  roots of the cubic ``det(a F1 + (1 - a) F2) = 0``.
* H: 4-point normalised DLT (ibid. alg. 4.2).
* E: 5-point algorithm of Nistér (PAMI 2004, "An efficient solution to the five-point relative
  pose problem"): null space ``E = x X + y Y + z Z + W`` of the 5x9 system on calibrated
  coordinates, the ten cubic constraints ``det E = 0`` and ``2 E E^T E - tr(E E^T) E = 0``
  (Nistér eq. 3-4) in the monomial order of his paper, Gauss-Jordan elimination, the hidden
  variable 3x3 polynomial matrix in ``z`` whose determinant is a degree-10 polynomial (roots
  via a batched companion matrix), then ``x, y`` from its null vector.

Residuals (squared, pixels of image 2):

* F and E: squared distance of ``x2`` to the epipolar line ``F x1`` (OpenMVG's
  ``EpipolarDistanceError``; one direction, so that ``alpha0`` is computed for image 2 only, as
  the NFA's background model requires). For E, ``F = K2^-T E K1^-1``.
* H: squared transfer distance ``|x2 - H x1|^2``.

After the loop the model is optionally refitted on all its inliers, at the fixed AC-RANSAC
threshold, for two rounds: normalised 8-point + rank 2 for F and normalised linear 8-point
projected onto the essential manifold for E (both Sampson-reweighted, then polished by a few
robust (Cauchy) Levenberg-Marquardt steps on the Sampson distance over a minimal
parametrisation: the plain projection onto the manifold alone cost up to 2 px of accuracy in
our tests), DLT for H. A refit is kept when its truncated-quadratic (MSAC) score at the same
threshold is lower, which rewards more inliers and smaller inlier residuals ("no inlier lost"
alone rejected most accurate refits that dropped one borderline point).

Speed: each chunk's hypotheses are scored with float32 residuals computed in Hartley-normalised
coordinates (values O(1), so float32 ranks them correctly); the chunk's winner is re-scored in
float64 before it can replace the best model, so reported NFA, threshold and inliers are exact.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.special import gammaln

from sfm_face.errors import ConfigError

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

_LOG10 = math.log(10.0)
# Floor added to squared residuals before taking logs (px^2): the sample points themselves have
# ~0 residual; OpenMVG adds a float epsilon for the same reason.
_RESIDUAL_FLOOR = 1e-12


# --------------------------------------------------------------------------------------------
# Public dataclasses
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class AcRansacConfig:
    """Parameters of AC-RANSAC.

    Attributes:
        max_iterations: Number of minimal samples drawn at most (before the early exit shortens
            the loop). 1024 is OpenMVG's default (``ACRANSAC(..., nIter = 1024, ...)``).
        reserve_fraction: Fraction of ``max_iterations`` kept back to sample only from the best
            inlier set (OpenMVG: ``nIterReserve = nIter / 10``).
        max_log10_nfa: A model is meaningful when ``log10 NFA`` is below this (a contrario
            theory: ``NFA < 1``, i.e. 0; Moisan & Stival 2004).
        max_threshold_px: Optional upper bound on the adaptive inlier threshold, in pixels
            (OpenMVG's ``precision`` argument, default infinity).
        min_inliers: Below this number of inliers a result is reported as not meaningful, even
            with a low NFA (15: too few for a trustworthy two-view model in an SfM pipeline;
            OpenMVG's relative-pose code uses a similar minimum).
        refine: Refit the model on all inliers with a least-squares solver after the loop.
        polish: After the linear refit of F or E, minimise the robust Sampson error with
            scipy's least squares (more accurate models, about 3x the cost of the whole loop).
        plane_parallax: F only: when one homography explains most of the best F's inliers (a
            dominant plane), also try the F's compatible with it through pairs of off-plane
            matches (DEGENSAC, Chum, Werner & Matas 2005) and keep the one with the lower NFA.
        seed: Seed of ``numpy.random.default_rng``; results are deterministic given it.
    """

    max_iterations: int = 1024
    reserve_fraction: float = 0.1
    max_log10_nfa: float = 0.0
    max_threshold_px: float | None = None
    min_inliers: int = 15
    refine: bool = True
    polish: bool = True
    plane_parallax: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        if int(self.max_iterations) != self.max_iterations or self.max_iterations < 1:
            raise ConfigError(
                f"AcRansacConfig.max_iterations must be a positive integer, got "
                f"{self.max_iterations!r}"
            )
        if not 0.0 <= self.reserve_fraction < 1.0:
            raise ConfigError(
                f"AcRansacConfig.reserve_fraction must be in [0, 1), got {self.reserve_fraction!r}"
            )
        if self.max_threshold_px is not None and not self.max_threshold_px > 0.0:
            raise ConfigError(
                f"AcRansacConfig.max_threshold_px must be positive or None, got "
                f"{self.max_threshold_px!r}"
            )
        if self.min_inliers < 0:
            raise ConfigError(f"AcRansacConfig.min_inliers must be >= 0, got {self.min_inliers!r}")


@dataclass(frozen=True, kw_only=True)
class AcRansacResult:
    """Outcome of an AC-RANSAC estimation.

    Attributes:
        model: (3, 3) float64 model (F, H or E), Frobenius-normalised for F and E.
        inliers: (N,) bool mask of the correspondences with residual <= threshold.
        threshold_px: Adaptive inlier threshold in pixels of image 2 (square root of the squared
            residual at the NFA-minimising k).
        log10_nfa: log10 of the Number of False Alarms of the model.
        iterations: Number of minimal samples drawn.
        max_log10_nfa: Meaningfulness bound copied from the configuration.
        min_inliers: Minimum inlier count copied from the configuration.
    """

    model: FloatArray
    inliers: BoolArray
    threshold_px: float
    log10_nfa: float
    iterations: int
    max_log10_nfa: float = 0.0
    min_inliers: int = 15

    @property
    def num_inliers(self) -> int:
        """Number of inliers."""
        return int(np.count_nonzero(self.inliers))

    @property
    def meaningful(self) -> bool:
        """Whether ``log10_nfa < max_log10_nfa`` and ``num_inliers >= min_inliers``."""
        return bool(self.log10_nfa < self.max_log10_nfa and self.num_inliers >= self.min_inliers)


# --------------------------------------------------------------------------------------------
# Input checks and small linear algebra helpers
# --------------------------------------------------------------------------------------------


def _check_points(x1: Any, x2: Any) -> tuple[FloatArray, FloatArray]:
    a = np.asarray(x1, dtype=np.float64)
    b = np.asarray(x2, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ConfigError(f"x1 must have shape (N, 2), got {a.shape}")
    if b.ndim != 2 or b.shape[1] != 2:
        raise ConfigError(f"x2 must have shape (N, 2), got {b.shape}")
    if a.shape[0] != b.shape[0]:
        raise ConfigError(
            f"x1 and x2 must have the same number of points, got {a.shape} and {b.shape}"
        )
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ConfigError("x1 and x2 must be finite (found NaN or inf)")
    return a, b


def _check_size(size: Any, name: str) -> tuple[float, float]:
    s = np.asarray(size, dtype=np.float64)
    if s.shape != (2,) or not np.all(s > 0):
        raise ConfigError(f"{name} must be (width, height) with positive values, got {size!r}")
    return float(s[0]), float(s[1])


def _check_k(k: Any, name: str) -> FloatArray:
    m = np.asarray(k, dtype=np.float64)
    if m.shape != (3, 3):
        raise ConfigError(f"{name} must have shape (3, 3), got {m.shape}")
    if not np.all(np.isfinite(m)) or abs(np.linalg.det(m)) < 1e-12:
        raise ConfigError(f"{name} must be a finite invertible (3, 3) intrinsic matrix")
    return m


def _hartley(pts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Hartley normalisation (H&Z sec. 4.4.4).

    Args:
        pts: (N, 2) points.

    Returns:
        (N, 3) normalised homogeneous points and the (3, 3) similarity T with ``p_n = T p``.
    """
    c = pts.mean(axis=0)
    mean_dist = float(np.mean(np.linalg.norm(pts - c, axis=1)))
    scale = math.sqrt(2.0) / mean_dist if mean_dist > 1e-12 else 1.0
    t = np.array([[scale, 0.0, -scale * c[0]], [0.0, scale, -scale * c[1]], [0.0, 0.0, 1.0]])
    out = np.empty((pts.shape[0], 3))
    out[:, :2] = (pts - c) * scale
    out[:, 2] = 1.0
    return out, t


def _homog(pts: FloatArray) -> FloatArray:
    return np.hstack([pts, np.ones((pts.shape[0], 1))])


def _det3(m: FloatArray) -> FloatArray:
    """Determinants of a (..., 3, 3) stack."""
    return (
        m[..., 0, 0] * (m[..., 1, 1] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 1])
        - m[..., 0, 1] * (m[..., 1, 0] * m[..., 2, 2] - m[..., 1, 2] * m[..., 2, 0])
        + m[..., 0, 2] * (m[..., 1, 0] * m[..., 2, 1] - m[..., 1, 1] * m[..., 2, 0])
    )


def _epipolar_rows(p1: FloatArray, p2: FloatArray) -> FloatArray:
    """Rows of the linear system ``p2^T M p1 = 0`` in the row-major entries of M.

    Args:
        p1: (..., 3) homogeneous points of image 1.
        p2: (..., 3) homogeneous points of image 2.

    Returns:
        (..., 9) rows ``kron(p2, p1)``.
    """
    return (p2[..., :, None] * p1[..., None, :]).reshape(*p1.shape[:-1], 9)


def _poly_roots_real(coeffs: FloatArray) -> tuple[IntArray, FloatArray]:
    """Real roots of a batch of polynomials through companion matrices.

    Args:
        coeffs: (B, m + 1) coefficients in ascending powers (degree m).

    Returns:
        The batch index of each real root and the (R,) real roots.
    """
    b, m1 = coeffs.shape
    m = m1 - 1
    lead = coeffs[:, -1]
    scale = np.max(np.abs(coeffs), axis=1)
    ok = np.abs(lead) > 1e-10 * np.maximum(scale, 1e-300)
    if not np.any(ok):
        return np.empty(0, dtype=np.int64), np.empty(0)
    idx_ok = np.nonzero(ok)[0]
    c = coeffs[idx_ok] / lead[idx_ok, None]
    comp = np.zeros((idx_ok.size, m, m))
    comp[:, 0, :] = -c[:, m - 1 :: -1][:, :m]
    if m > 1:
        r = np.arange(m - 1)
        comp[:, r + 1, r] = 1.0
    ev = np.linalg.eigvals(comp)
    real = np.abs(ev.imag) <= 1e-8 * (1.0 + np.abs(ev.real))
    real &= np.isfinite(ev.real)
    bi, ri = np.nonzero(real)
    return idx_ok[bi].astype(np.int64), ev.real[bi, ri]


def _cubic_roots_real(coeffs: FloatArray) -> tuple[IntArray, FloatArray]:
    """Real roots of a batch of cubics in closed form (Cardano / Viete), one Newton polish step.

    Three times faster than companion-matrix eigenvalues for the 7-point solver. Cubics with a
    vanishing leading coefficient fall back to :func:`_poly_roots_real`.

    Args:
        coeffs: (B, 4) coefficients in ascending powers.
    Returns:
        The batch index of each real root and the (R,) real roots.
    """
    d0, c1, b2, a3 = coeffs.T
    scale = np.max(np.abs(coeffs), axis=1)
    ok = np.abs(a3) > 1e-6 * np.maximum(scale, 1e-300)
    out_b: list[IntArray] = []
    out_r: list[FloatArray] = []
    if not np.all(ok):
        bad = np.nonzero(~ok)[0]
        bb, rr = _poly_roots_real(coeffs[bad])
        out_b.append(bad[bb])
        out_r.append(rr)
    idx = np.nonzero(ok)[0]
    a = b2[idx] / a3[idx]
    b = c1[idx] / a3[idx]
    c = d0[idx] / a3[idx]
    # Depressed cubic t^3 + p t + q with x = t - a/3.
    p = b - a * a / 3.0
    q = 2.0 * a**3 / 27.0 - a * b / 3.0 + c
    disc = (q / 2.0) ** 2 + (p / 3.0) ** 3
    one = disc > 0
    # One real root (Cardano).
    sq = np.sqrt(np.where(one, disc, 0.0))
    t1 = np.cbrt(-q / 2.0 + sq) + np.cbrt(-q / 2.0 - sq)
    # Three real roots (Viete's trigonometric form).
    m = 2.0 * np.sqrt(np.maximum(-p / 3.0, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        arg = np.clip(3.0 * q / (p * m + 1e-300), -1.0, 1.0)
    theta = np.arccos(arg) / 3.0
    three = np.stack([m * np.cos(theta - 2.0 * np.pi * k / 3.0) for k in range(3)], axis=1)
    roots = np.where(one[:, None], np.stack([t1, np.full_like(t1, np.nan), np.full_like(t1, np.nan)], 1), three)
    roots = roots - (a / 3.0)[:, None]
    # One Newton step on the monic cubic sharpens roots near double roots.
    f = ((roots + a[:, None]) * roots + b[:, None]) * roots + c[:, None]
    df = (3.0 * roots + 2.0 * a[:, None]) * roots + b[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.where(np.abs(df) > 1e-12, f / df, 0.0)
    roots = roots - step
    bi, ri = np.nonzero(np.isfinite(roots))
    out_b.append(idx[bi].astype(np.int64))
    out_r.append(roots[bi, ri])
    return np.concatenate(out_b), np.concatenate(out_r)


def _count_per_batch(batch_idx: IntArray, b: int) -> IntArray:
    return np.bincount(batch_idx, minlength=b).astype(np.int64)


# --------------------------------------------------------------------------------------------
# Minimal and least-squares solvers (batched)
# --------------------------------------------------------------------------------------------


_VANDER_INV = np.linalg.inv(
    np.array(
        [[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0], [1.0, -1.0, 1.0, -1.0], [1.0, 2.0, 4.0, 8.0]]
    )
)


def _nullspace(a: FloatArray, dim: int) -> FloatArray:
    """Orthonormal bases of the right null spaces of a batch of full-row-rank matrices.

    The last ``dim`` columns of the complete QR factorisation of ``a^T``; four times faster
    than a batched SVD for the 7x9 and 5x9 minimal systems (any basis of the null space serves
    the 7-point and 5-point solvers).

    Args:
        a: (B, m, n) with m = n - dim.
        dim: null-space dimension.
    Returns:
        (B, n, dim).
    """
    q, _ = np.linalg.qr(np.transpose(a, (0, 2, 1)), mode="complete")
    return q[:, :, a.shape[2] - dim :]


def _fundamental_7pt(p1: FloatArray, p2: FloatArray) -> tuple[FloatArray, IntArray]:
    """Batched 7-point algorithm (H&Z sec. 11.1.2).

    Args:
        p1: (B, 7, 3) normalised homogeneous points of image 1.
        p2: (B, 7, 3) normalised homogeneous points of image 2.

    Returns:
        (M, 3, 3) fundamental matrices (normalised coordinates) and the (M,) sample index of each.
    """
    a = _epipolar_rows(p1, p2)  # (B, 7, 9)
    null = _nullspace(a, 2)  # (B, 9, 2)
    f1 = null[:, :, 0].reshape(-1, 3, 3)
    f2 = null[:, :, 1].reshape(-1, 3, 3)
    g = f1 - f2
    # det(f2 + a g) is a cubic in a; F = a f1 + (1 - a) f2. Fit it from 4 evaluations.
    vals = np.stack([_det3(f2 + s * g) for s in (0.0, 1.0, -1.0, 2.0)], axis=1)  # (B, 4)
    coeffs = vals @ _VANDER_INV.T  # ascending powers
    bi, roots = _cubic_roots_real(coeffs)
    f = f2[bi] + roots[:, None, None] * g[bi]
    return f, bi


def _linear_epipolar(rows: FloatArray, weights: FloatArray | None) -> FloatArray:
    """(Weighted) least-squares solution of ``rows @ vec(M) = 0``, unit norm, (3, 3)."""
    a = rows if weights is None else rows * weights[:, None]
    _, _, vt = np.linalg.svd(a, full_matrices=False)
    return vt[-1].reshape(3, 3)


def _fundamental_8pt(rows: FloatArray, weights: FloatArray | None = None) -> FloatArray:
    """Least-squares 8-point algorithm with rank-2 enforcement (H&Z alg. 11.1).

    Args:
        rows: (N, 9) epipolar rows of normalised points (``_epipolar_rows``), N >= 8.
        weights: Optional (N,) row weights (Sampson re-weighting).

    Returns:
        (3, 3) rank-2 matrix with ``p2^T F p1 ~ 0``.
    """
    f = _linear_epipolar(rows, weights)
    u, s, vt2 = np.linalg.svd(f)
    s[2] = 0.0
    return (u * s) @ vt2


# Iterations of the Sampson-reweighted least squares used by the final refit of F and E: the
# first is the plain normalised 8-point, the following ones weight each row by the inverse
# gradient norm of the epipolar constraint, which turns the algebraic error into the Sampson
# (first-order geometric) error (H&Z sec. 11.4.3).
_IRLS_STEPS = 3
# The Cauchy scale of the final Sampson polish is the AC-RANSAC threshold over this: the
# threshold is typically 3-5 noise standard deviations.
_CAUCHY_DIV = 4.0


def _sampson_weights(f: FloatArray, x1h: FloatArray, x2: FloatArray) -> FloatArray:
    """(N,) weights 1 / |grad (x2^T F x1)| for a pixel-space (3, 3) F."""
    l2 = x1h @ f.T  # F x1
    l1 = _homog(x2) @ f  # F^T x2
    den = l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2
    w = 1.0 / np.sqrt(np.maximum(den, 1e-300))
    return w / np.max(w)


def _homography_rows(p1: FloatArray, p2: FloatArray) -> FloatArray:
    """DLT rows (H&Z eq. 4.3): (..., n, 3) x2 -> (..., 2n, 9)."""
    x, y, w = p2[..., 0:1], p2[..., 1:2], p2[..., 2:3]
    zero = np.zeros_like(p1)
    r1 = np.concatenate([zero, -w * p1, y * p1], axis=-1)
    r2 = np.concatenate([w * p1, zero, -x * p1], axis=-1)
    rows = np.stack([r1, r2], axis=-2)  # (..., n, 2, 9)
    return rows.reshape(*p1.shape[:-2], 2 * p1.shape[-2], 9)


def _homography_4pt(p1: FloatArray, p2: FloatArray) -> tuple[FloatArray, IntArray]:
    """Batched 4-point DLT.

    Args:
        p1: (B, 4, 3) normalised homogeneous points of image 1.
        p2: (B, 4, 3) normalised homogeneous points of image 2.

    Returns:
        (M, 3, 3) homographies (normalised coordinates) and the (M,) sample index of each.
    """
    a = _homography_rows(p1, p2)  # (B, 8, 9)
    _, s, vt = np.linalg.svd(a, full_matrices=True)
    h = vt[:, 8].reshape(-1, 3, 3)
    # Reject degenerate samples (three collinear points): rank of A drops below 8.
    ok = s[:, 7] > 1e-8 * s[:, 0]
    bi = np.nonzero(ok)[0].astype(np.int64)
    return h[bi], bi


def _homography_dlt(p1: FloatArray, p2: FloatArray) -> FloatArray | None:
    """Least-squares DLT on (N, 3) normalised points, N >= 4."""
    if p1.shape[0] < 4:
        return None
    a = _homography_rows(p1, p2)
    _, _, vt = np.linalg.svd(a, full_matrices=False)
    return vt[-1].reshape(3, 3)


def _monomials(max_deg: int) -> list[tuple[int, int, int]]:
    return [
        (a, b, c)
        for a in range(max_deg + 1)
        for b in range(max_deg + 1)
        for c in range(max_deg + 1)
        if a + b + c <= max_deg
    ]


# Nistér's monomial order for the ten cubic constraints in (x, y, z).
_CUBIC = [
    (3, 0, 0), (0, 3, 0), (2, 1, 0), (1, 2, 0), (2, 0, 1), (2, 0, 0), (0, 2, 1), (0, 2, 0),
    (1, 1, 1), (1, 1, 0), (1, 0, 2), (1, 0, 1), (1, 0, 0), (0, 1, 2), (0, 1, 1), (0, 1, 0),
    (0, 0, 3), (0, 0, 2), (0, 0, 1), (0, 0, 0),
]  # fmt: skip
_LIN = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 0)]
_QUAD = _monomials(2)


def _product_table(
    left: list[tuple[int, int, int]],
    right: list[tuple[int, int, int]],
    out: list[tuple[int, int, int]],
) -> FloatArray:
    index = {m: i for i, m in enumerate(out)}
    t = np.zeros((len(left) * len(right), len(out)))
    for i, a in enumerate(left):
        for j, b in enumerate(right):
            t[i * len(right) + j, index[(a[0] + b[0], a[1] + b[1], a[2] + b[2])]] = 1.0
    return t


_T_LL = _product_table(_LIN, _LIN, _QUAD)  # (16, 10)
_T_QL = _product_table(_QUAD, _LIN, _CUBIC)  # (40, 20)


def _mul_ll(p: FloatArray, q: FloatArray) -> FloatArray:
    prod = p[..., :, None] * q[..., None, :]
    return prod.reshape(*prod.shape[:-2], 16) @ _T_LL


def _mul_ql(p: FloatArray, q: FloatArray) -> FloatArray:
    prod = p[..., :, None] * q[..., None, :]
    return prod.reshape(*prod.shape[:-2], 40) @ _T_QL


def _pmul(a: FloatArray, b: FloatArray) -> FloatArray:
    """Batched product of (B, la) and (B, lb) ascending-power polynomials."""
    la, lb = a.shape[1], b.shape[1]
    out = np.zeros((a.shape[0], la + lb - 1))
    for i in range(la):
        out[:, i : i + lb] += a[:, i : i + 1] * b
    return out


def _pad(a: FloatArray, n: int) -> FloatArray:
    return np.pad(a, ((0, 0), (0, n - a.shape[1])))


def _shift(a: FloatArray, n: int) -> FloatArray:
    """Multiply ascending-power polynomials by z and pad to length n."""
    return np.pad(a, ((0, 0), (1, n - 1 - a.shape[1])))


def _polyval(c: FloatArray, z: FloatArray) -> FloatArray:
    """Evaluate (R, m) ascending-power polynomials at (R,) points."""
    out = np.zeros_like(z)
    for i in range(c.shape[1] - 1, -1, -1):
        out = out * z + c[:, i]
    return out


def _essential_5pt(q1: FloatArray, q2: FloatArray) -> tuple[FloatArray, IntArray]:
    """Batched five-point algorithm (Nistér 2004).

    Args:
        q1: (B, 5, 3) calibrated homogeneous points of image 1 (``K1^-1 x1``).
        q2: (B, 5, 3) calibrated homogeneous points of image 2.

    Returns:
        (M, 3, 3) essential matrices and the (M,) sample index of each (up to 10 per sample).
    """
    bsz = q1.shape[0]
    a = _epipolar_rows(q1, q2)  # (B, 5, 9)
    basis = np.transpose(_nullspace(a, 4), (0, 2, 1))  # X, Y, Z, W  (B, 4, 9)
    e = np.transpose(basis, (0, 2, 1)).reshape(bsz, 3, 3, 4)  # linear polys in (x, y, z, 1)

    # det(E) = 0 (Nistér eq. 4).
    cof0 = _mul_ll(e[:, 1, 1], e[:, 2, 2]) - _mul_ll(e[:, 1, 2], e[:, 2, 1])
    cof1 = _mul_ll(e[:, 1, 0], e[:, 2, 2]) - _mul_ll(e[:, 1, 2], e[:, 2, 0])
    cof2 = _mul_ll(e[:, 1, 0], e[:, 2, 1]) - _mul_ll(e[:, 1, 1], e[:, 2, 0])
    det = _mul_ql(cof0, e[:, 0, 0]) - _mul_ql(cof1, e[:, 0, 1]) + _mul_ql(cof2, e[:, 0, 2])
    # 2 E E^T E - tr(E E^T) E = 0 (Nistér eq. 3).
    eet = _mul_ll(e[:, :, None, :, :], e[:, None, :, :, :]).sum(axis=3)  # (B, 3, 3, 10)
    tr = eet[:, 0, 0] + eet[:, 1, 1] + eet[:, 2, 2]  # (B, 10)
    eete = _mul_ql(eet[:, :, :, None, :], e[:, None, :, :, :]).sum(axis=2)  # (B, 3, 3, 20)
    cons = 2.0 * eete - _mul_ql(tr[:, None, None, :], e)
    mat = np.concatenate([det[:, None, :], cons.reshape(bsz, 9, 20)], axis=1)  # (B, 10, 20)

    left = mat[:, :, :10]
    ok = np.abs(np.linalg.det(left)) > 1e-14 * np.max(np.abs(left), axis=(1, 2)) ** 10
    idx_ok = np.nonzero(ok)[0]
    if idx_ok.size == 0:
        return np.empty((0, 3, 3)), np.empty(0, dtype=np.int64)
    g = np.linalg.solve(left[idx_ok], mat[idx_ok, :, 10:])  # rows: monomial_i + g_i . basis

    def row_polys(r: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        b = g[:, r]
        # basis order: xz^2, xz, x, yz^2, yz, y, z^3, z^2, z, 1 -> coefficients of x, y, 1 in z.
        return b[:, [2, 1, 0]], b[:, [5, 4, 3]], b[:, [9, 8, 7, 6]]

    def eliminate(r: int) -> tuple[FloatArray, FloatArray, FloatArray]:
        ax, ay, a1 = row_polys(r)
        bx, by, b1 = row_polys(r + 1)
        return _pad(ax, 4) - _shift(bx, 4), _pad(ay, 4) - _shift(by, 4), _pad(a1, 5) - _shift(b1, 5)

    kx, ky, k1 = eliminate(4)
    lx, ly, l1 = eliminate(6)
    mx, my, m1 = eliminate(8)
    poly = (
        _pmul(kx, _pmul(ly, m1) - _pmul(l1, my))
        - _pmul(ky, _pmul(lx, m1) - _pmul(l1, mx))
        + _pmul(k1, _pad(_pmul(lx, my) - _pmul(ly, mx), 7))
    )  # (B', 11), degree 10 in z
    bi_local, z = _poly_roots_real(poly)
    if z.size == 0:
        return np.empty((0, 3, 3)), np.empty(0, dtype=np.int64)
    rows = np.stack(
        [
            np.stack([_polyval(p[bi_local], z) for p in trio], axis=1)
            for trio in ((kx, ky, k1), (lx, ly, l1), (mx, my, m1))
        ],
        axis=1,
    )  # (R, 3, 3)
    cands = np.stack(
        [
            np.cross(rows[:, 0], rows[:, 1]),
            np.cross(rows[:, 0], rows[:, 2]),
            np.cross(rows[:, 1], rows[:, 2]),
        ],
        axis=1,
    )  # (R, 3, 3)
    best = np.argmax(np.linalg.norm(cands, axis=2), axis=1)
    v = cands[np.arange(z.size), best]
    good = np.abs(v[:, 2]) > 1e-12 * np.linalg.norm(v, axis=1)
    v, z, bi_local = v[good], z[good], bi_local[good]
    x = v[:, 0] / v[:, 2]
    y = v[:, 1] / v[:, 2]
    bi = idx_ok[bi_local].astype(np.int64)
    coef = np.stack([x, y, z, np.ones_like(z)], axis=1)  # (R, 4)
    ems = np.einsum("rk,rkm->rm", coef, basis[bi]).reshape(-1, 3, 3)
    ems /= np.linalg.norm(ems, axis=(1, 2), keepdims=True)
    return ems, bi


def _so3_exp(w: FloatArray) -> FloatArray:
    """Rodrigues' formula, (3,) rotation vector -> (3, 3) rotation."""
    th = float(np.linalg.norm(w))
    k = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-12:
        return np.eye(3) + k
    return np.eye(3) + math.sin(th) / th * k + (1.0 - math.cos(th)) / th**2 * (k @ k)


def _sampson_distances(f: FloatArray, x1h: FloatArray, x2h: FloatArray) -> FloatArray:
    """(N,) signed Sampson distances (pixels) of a pixel-space (3, 3) F (H&Z eq. 11.9)."""
    l2 = x1h @ f.T
    l1 = x2h @ f
    num = np.einsum("ij,ij->i", x2h, l2)
    den = l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2
    return num / np.sqrt(np.maximum(den, 1e-300))


def _polish_sampson(
    to_f: Callable[[FloatArray], FloatArray],
    n_params: int,
    x1h: FloatArray,
    x2h: FloatArray,
    scale: float,
) -> FloatArray | None:
    """Levenberg-Marquardt on the Sampson distances of the inliers over a local chart.

    Args:
        to_f: Maps (n_params,) chart coordinates (0 = the starting model) to a pixel F.
        n_params: Dimension of the chart (5 for E, 7 for F).
        x1h: (N, 3) homogeneous inlier pixels of image 1.
        x2h: (N, 3) homogeneous inlier pixels of image 2.
        scale: Soft inlier scale (pixels) of the Cauchy loss that limits the pull of the
            outliers which fall inside the AC-RANSAC threshold by chance.

    Returns:
        The optimal chart coordinates, or None when there are too few points.
    """
    if x1h.shape[0] < 2 * n_params:
        return None
    sol = least_squares(
        lambda p: _sampson_distances(to_f(p), x1h, x2h),
        np.zeros(n_params),
        method="trf",
        loss="cauchy",
        f_scale=max(scale, 1e-6),
        max_nfev=20,
    )
    return sol.x if np.all(np.isfinite(sol.x)) else None


def _polish_essential(
    e: FloatArray,
    k1_inv: FloatArray,
    k2_inv: FloatArray,
    x1h: FloatArray,
    x2h: FloatArray,
    scale: float,
) -> FloatArray:
    """Refine E = [t]_x R on the Sampson error; chart R exp(w), t + a b1 + b b2 (5 params)."""
    u, _, vt = np.linalg.svd(e)
    if np.linalg.det(u) < 0:
        u = -u
    if np.linalg.det(vt) < 0:
        vt = -vt
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    r0 = u @ w @ vt
    t0, b1, b2 = u[:, 2], u[:, 0], u[:, 1]

    def to_e(p: FloatArray) -> FloatArray:
        t = t0 + p[3] * b1 + p[4] * b2
        t = t / np.linalg.norm(t)
        tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
        return tx @ r0 @ _so3_exp(p[:3])

    p = _polish_sampson(lambda q: k2_inv.T @ to_e(q) @ k1_inv, 5, x1h, x2h, scale)
    return e if p is None else _normalise_model(to_e(p))


def _polish_fundamental(
    f: FloatArray, x1h: FloatArray, x2h: FloatArray, scale: float
) -> FloatArray:
    """Refine a rank-2 F = U diag(1, s, 0) V^T on the Sampson error (7 params: U, V, s)."""
    u, sv, vt = np.linalg.svd(f)
    if sv[0] <= 0:
        return f
    s0 = sv[1] / sv[0]

    def to_f(p: FloatArray) -> FloatArray:
        d = np.array([1.0, s0 + p[6], 0.0])
        return (u @ _so3_exp(p[:3]) * d) @ (_so3_exp(p[3:6]).T @ vt)

    p = _polish_sampson(to_f, 7, x1h, x2h, scale)
    return f if p is None else _normalise_model(to_f(p))


def _project_essential(e: FloatArray) -> FloatArray:
    """Closest essential matrix (singular values (1, 1, 0)), Frobenius-normalised."""
    u, _, vt = np.linalg.svd(e)
    out = (u * np.array([1.0, 1.0, 0.0])) @ vt
    return out / np.linalg.norm(out)


# --------------------------------------------------------------------------------------------
# Residuals
# --------------------------------------------------------------------------------------------


def _epipolar_residuals(f: FloatArray, x1h: FloatArray, x2: FloatArray) -> FloatArray:
    """Squared distances of x2 to the epipolar lines F x1 (pixels^2).

    Args:
        f: (M, 3, 3) fundamental matrices in pixel coordinates.
        x1h: (N, 3) homogeneous pixel points of image 1.
        x2: (N, 2) pixel points of image 2.

    Returns:
        (M, N) squared point-to-line distances.
    """
    m = f.shape[0]
    lines = (f.reshape(m * 3, 3) @ x1h.T).reshape(m, 3, -1)
    a, b, c = lines[:, 0], lines[:, 1], lines[:, 2]
    num = a * x2[:, 0] + b * x2[:, 1] + c
    with np.errstate(divide="ignore", invalid="ignore"):
        res = num * num / (a * a + b * b)
    return np.nan_to_num(res, nan=np.inf, posinf=np.inf)


def _transfer_residuals(h: FloatArray, x1h: FloatArray, x2: FloatArray) -> FloatArray:
    """Squared transfer distances |x2 - H x1|^2 (pixels^2), (M, 3, 3) x (N,) -> (M, N)."""
    m = h.shape[0]
    p = (h.reshape(m * 3, 3) @ x1h.T).reshape(m, 3, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_w = 1.0 / p[:, 2]
        du = p[:, 0] * inv_w - x2[:, 0]
        dv = p[:, 1] * inv_w - x2[:, 1]
        res = du * du + dv * dv
    return np.nan_to_num(res, nan=np.inf, posinf=np.inf)


class _FastResiduals:
    """Float32 residuals of a batch of pixel-space models, evaluated in Hartley coordinates.

    With ``p = T x`` (T a similarity of scale ``s1``, ``s2``), the point-to-line and transfer
    distances in image 2 are ``s2`` times their pixel values, so the normalised-space residuals
    divided by ``s2^2`` are the squared pixel residuals; the O(1) magnitudes of normalised
    coordinates make float32 accurate enough for ranking (the winner is re-scored in float64).
    """

    def __init__(self, p1: FloatArray, p2: FloatArray, t1: FloatArray, t2: FloatArray) -> None:
        self.x1 = p1[:, 0].astype(np.float32)
        self.y1 = p1[:, 1].astype(np.float32)
        self.x2 = p2[:, 0].astype(np.float32)
        self.y2 = p2[:, 1].astype(np.float32)
        self.t1 = t1
        self.t2 = t2
        self.t1_inv = np.linalg.inv(t1)
        self.t2_inv = np.linalg.inv(t2)
        self.inv_s2sq = np.float32(1.0 / t2[0, 0] ** 2)

    def _rows(self, m: FloatArray) -> tuple[NDArray[np.float32], ...]:
        m = m / np.linalg.norm(m, axis=(1, 2), keepdims=True)
        f = m.astype(np.float32)[..., None]
        x, y = self.x1, self.y1
        return tuple(f[:, i, 0] * x + f[:, i, 1] * y + f[:, i, 2] for i in range(3))

    def epipolar(self, f_pix: FloatArray) -> NDArray[np.float32]:
        """(M, 3, 3) pixel F -> (M, N) squared point-to-line distances (px^2)."""
        a, b, c = self._rows(self.t2_inv.T @ f_pix @ self.t1_inv)
        num = a * self.x2 + b * self.y2 + c
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            res = num * num / (a * a + b * b) * self.inv_s2sq
        return np.nan_to_num(res, nan=np.inf, posinf=np.inf)

    def transfer(self, h_pix: FloatArray) -> NDArray[np.float32]:
        """(M, 3, 3) pixel H -> (M, N) squared transfer distances (px^2)."""
        u, v, w = self._rows(self.t2 @ h_pix @ self.t1_inv)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            inv_w = 1.0 / w
            du = u * inv_w - self.x2
            dv = v * inv_w - self.y2
            res = (du * du + dv * dv) * self.inv_s2sq
        return np.nan_to_num(res, nan=np.inf, posinf=np.inf)


# A float32 score within this of the best log10 NFA triggers an exact float64 re-score.
_FAST_NFA_SLACK = 1e-2


def _symmetric_epipolar(f: FloatArray, x1: FloatArray, x2: FloatArray) -> FloatArray:
    """(N,) mean of the two point-to-epipolar-line distances for one (3, 3) F (pixels)."""
    d2 = np.sqrt(_epipolar_residuals(f[None], _homog(x1), x2)[0])
    d1 = np.sqrt(_epipolar_residuals(f.T[None], _homog(x2), x1)[0])
    return 0.5 * (d1 + d2)


# --------------------------------------------------------------------------------------------
# The generic AC-RANSAC loop
# --------------------------------------------------------------------------------------------


@dataclass
class _Kernel:
    """What the generic loop needs to know about a model type."""

    sample_size: int
    log10_alpha0: float
    d: float  # exponent on the squared residual: 0.5 point-to-line, 1 point-to-point
    solve: Callable[[IntArray], tuple[FloatArray, IntArray]]
    residuals: Callable[[FloatArray], FloatArray]
    fast_residuals: Callable[[FloatArray], NDArray[np.float32]]
    refit: Callable[[IntArray, float], FloatArray | None]
    n: int
    name: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


def _sample(rng: np.random.Generator, pool: IntArray, b: int, s: int) -> IntArray:
    """Draw b samples of s distinct elements of pool, (b, s)."""
    p = pool.size
    r = np.empty((b, s), dtype=np.int64)
    for j in range(s):
        v = rng.integers(0, p - j, size=b)
        if j:
            prev = np.sort(r[:, :j], axis=1)
            for c in range(j):
                v += v >= prev[:, c]
        r[:, j] = v
    return pool[r]


class _NfaTables:
    """Per-problem constants of log10 NFA(k) for k = s + 1 .. n."""

    def __init__(self, n: int, s: int, log10_alpha0: float, d: float) -> None:
        k = np.arange(s + 1, n + 1, dtype=np.float64)
        log_c_nk = (gammaln(n + 1) - gammaln(k + 1) - gammaln(n - k + 1)) / _LOG10
        log_c_ks = (gammaln(k + 1) - gammaln(s + 1) - gammaln(k - s + 1)) / _LOG10
        self.s = s
        self.const = math.log10(n - s) + log_c_nk + log_c_ks  # (n - s,)
        self.kms = k - s  # (n - s,)
        self.log10_alpha0 = log10_alpha0
        self.d = d

    def best(
        self, sorted_res: NDArray[Any], n_out: IntArray, max_res: float
    ) -> tuple[FloatArray, IntArray]:
        """Minimum log10 NFA of each row and the k (number of inliers) reaching it.

        Args:
            sorted_res: (M, n) squared residuals sorted along rows.
            n_out: (M,) number of models returned for each model's sample.
            max_res: Squared residual bound (inf for none).

        Returns:
            (M,) minimum log10 NFA and (M,) best k.
        """
        e = sorted_res[:, self.s :]
        dt = e.dtype
        logs = np.log10(e + dt.type(_RESIDUAL_FLOOR))
        nfa = self.const.astype(dt) + self.kms.astype(dt) * (
            dt.type(self.log10_alpha0) + dt.type(self.d) * logs
        )
        if math.isfinite(max_res):
            nfa[e > max_res] = np.inf
        nfa[~np.isfinite(e)] = np.inf
        j = np.argmin(nfa, axis=1)
        rows = np.arange(nfa.shape[0])
        return nfa[rows, j].astype(np.float64) + np.log10(n_out.astype(np.float64)), j + self.s + 1


def _chunk_sizes() -> list[int]:
    return [16, 32, 64]


# Local refinement rounds after the loop (refit on the inliers, recompute them at the fixed
# threshold); two rounds are enough on our synthetic tests.
_REFINE_ROUNDS = 2


def _refine(
    kernel: _Kernel,
    tables: _NfaTables,
    model: FloatArray,
    res: FloatArray,
    thr2: float,
    log_nfa: float,
) -> tuple[FloatArray, BoolArray, float]:
    """Least-squares refit on the inliers at the fixed AC-RANSAC threshold.

    A refit is kept when it is better in the truncated-quadratic (MSAC) sense at the same
    threshold, ``sum(min(r_i, thr^2))``: that rewards both more inliers and smaller inlier
    residuals, whereas "no inlier lost" alone rejects accurate refits that drop one borderline
    point. Its log10 NFA is evaluated at its inlier count with ``e_k = thr^2``.

    Returns:
        The model, its (N,) inlier mask at ``thr2`` and its log10 NFA.
    """
    inliers = res <= thr2
    score = float(np.sum(np.minimum(res, thr2)))
    s = kernel.sample_size
    for _ in range(_REFINE_ROUNDS):
        refined = kernel.refit(np.nonzero(inliers)[0], thr2)
        if refined is None or not np.all(np.isfinite(refined)):
            break
        res_r = kernel.residuals(refined[None])[0]
        score_r = float(np.sum(np.minimum(res_r, thr2)))
        inl_r = res_r <= thr2
        k_r = int(np.count_nonzero(inl_r))
        if score_r >= score or k_r <= s:
            break
        i = k_r - s - 1
        log_nfa = float(
            tables.const[i]
            + tables.kms[i] * (tables.log10_alpha0 + tables.d * math.log10(thr2 + _RESIDUAL_FLOOR))
        )
        model, inliers, score = refined, inl_r, score_r
    return model, inliers, log_nfa


def _ac_ransac(kernel: _Kernel, config: AcRansacConfig) -> AcRansacResult | None:
    n, s = kernel.n, kernel.sample_size
    if n < s + 1:
        logger.debug("%s: %d correspondences, below the %d needed", kernel.name, n, s + 1)
        return None
    rng = np.random.default_rng(config.seed)
    tables = _NfaTables(n, s, kernel.log10_alpha0, kernel.d)
    max_res = math.inf if config.max_threshold_px is None else float(config.max_threshold_px) ** 2
    reserve = int(config.max_iterations * config.reserve_fraction)
    n_iter = config.max_iterations - reserve
    pool = np.arange(n, dtype=np.int64)

    best_nfa = math.inf
    best_model: FloatArray | None = None
    best_k = 0
    best_inliers: IntArray = pool
    it = 0
    growth = _chunk_sizes()
    chunk_i = 0
    while it < n_iter:
        chunk = growth[chunk_i] if chunk_i < len(growth) else 128
        chunk_i += 1
        b = min(chunk, n_iter - it)
        it += b
        better = False
        if pool.size >= s:
            samples = _sample(rng, pool, b, s)
            models, sample_idx = kernel.solve(samples)
            if models.shape[0]:
                n_out = _count_per_batch(sample_idx, b)[sample_idx]
                # Score all hypotheses in float32, then re-score the winner in float64.
                srt = np.sort(kernel.fast_residuals(models), axis=1)  # (M, n)
                nfa, _ = tables.best(srt, n_out, max_res)
                j = int(np.argmin(nfa))
                if nfa[j] < best_nfa + _FAST_NFA_SLACK:
                    row = kernel.residuals(models[j : j + 1])[0]
                    nfa_j, k_j = tables.best(np.sort(row)[None], n_out[j : j + 1], max_res)
                    if nfa_j[0] < best_nfa:
                        better = True
                        best_nfa = float(nfa_j[0])
                        best_model = models[j]
                        best_k = int(k_j[0])
                        thr = np.partition(row, best_k - 1)[best_k - 1]
                        best_inliers = np.nonzero(row <= thr)[0].astype(np.int64)
        if (better and best_nfa < config.max_log10_nfa) or (it >= n_iter and reserve > 0):
            if best_model is None:
                n_iter += reserve  # no model at all yet: keep looking with the whole set
                reserve = 0
            else:
                pool = best_inliers
                if reserve > 0:
                    n_iter = it + reserve
                    reserve = 0
                    chunk_i = 1  # the reserve phase is short: restart with small chunks
    if best_model is None:
        logger.debug("%s: no model found in %d iterations", kernel.name, it)
        return None

    res = kernel.residuals(best_model[None])[0]
    thr2 = float(np.partition(res, best_k - 1)[best_k - 1])
    inliers = res <= thr2
    model = best_model
    log_nfa = best_nfa
    if config.refine:
        model, inliers, log_nfa = _refine(kernel, tables, model, res, thr2, log_nfa)
    threshold_px = math.sqrt(max(thr2, 0.0))
    result = AcRansacResult(
        model=np.asarray(model, dtype=np.float64),
        inliers=inliers,
        threshold_px=threshold_px,
        log10_nfa=float(log_nfa),
        iterations=it,
        max_log10_nfa=config.max_log10_nfa,
        min_inliers=config.min_inliers,
    )
    logger.debug(
        "%s: %d/%d inliers, threshold %.3f px, log10 NFA %.1f, %d iterations",
        kernel.name, result.num_inliers, n, threshold_px, result.log10_nfa, it,
    )  # fmt: skip
    return result


def _log10_alpha0_line(size2: tuple[float, float]) -> float:
    w, h = size2
    return math.log10(2.0 * math.hypot(w, h) / (w * h))


def _log10_alpha0_point(size2: tuple[float, float]) -> float:
    w, h = size2
    return math.log10(math.pi / (w * h))


def _normalise_model(m: FloatArray) -> FloatArray:
    return m / np.linalg.norm(m, axis=(-2, -1), keepdims=True)


# --------------------------------------------------------------------------------------------
# Public estimators
# --------------------------------------------------------------------------------------------


def estimate_fundamental(
    x1: FloatArray,
    x2: FloatArray,
    size1: tuple[float, float],
    size2: tuple[float, float],
    config: AcRansacConfig = AcRansacConfig(),  # noqa: B008 - frozen, immutable default
) -> AcRansacResult | None:
    """Fundamental matrix by AC-RANSAC with the 7-point solver.

    The model satisfies ``x2^T F x1 = 0`` (homogeneous pixel coordinates). Residual: squared
    distance of x2 to the epipolar line ``F x1`` in pixels of image 2; ``alpha0 = 2 D / A`` of
    image 2, ``d = 0.5`` (see the module docstring).

    Args:
        x1: (N, 2) pixel coordinates in image 1.
        x2: (N, 2) pixel coordinates in image 2.
        size1: (width, height) of image 1.
        size2: (width, height) of image 2; sets the NFA's background probability.
        config: AC-RANSAC parameters.

    Returns:
        The result with a (3, 3) unit-Frobenius F, or None when N < 8 or no model was found.

    Raises:
        ConfigError: on badly shaped inputs.
    """
    a, b = _check_points(x1, x2)
    _check_size(size1, "size1")
    s2 = _check_size(size2, "size2")
    n1, t1 = _hartley(a) if a.shape[0] else (a, np.eye(3))
    n2, t2 = _hartley(b) if b.shape[0] else (b, np.eye(3))
    x1h = _homog(a)
    x2h = _homog(b)
    fast = _FastResiduals(n1, n2, t1, t2)

    def solve(idx: IntArray) -> tuple[FloatArray, IntArray]:
        f, bi = _fundamental_7pt(n1[idx], n2[idx])
        return _normalise_model(t2.T @ f @ t1), bi

    def refit(idx: IntArray, thr2: float) -> FloatArray | None:
        if idx.size < 8:
            return None
        p1, u1 = _hartley(a[idx])
        p2, u2 = _hartley(b[idx])
        rows = _epipolar_rows(p1, p2)
        f: FloatArray | None = None
        for _ in range(_IRLS_STEPS):
            w = None if f is None else _sampson_weights(f, x1h[idx], b[idx])
            fn = _fundamental_8pt(rows, w)
            f = _normalise_model(u2.T @ fn @ u1)
        assert f is not None
        if not config.polish:
            return f
        return _polish_fundamental(f, x1h[idx], x2h[idx], math.sqrt(thr2) / _CAUCHY_DIV)

    kernel = _Kernel(
        sample_size=7,
        log10_alpha0=_log10_alpha0_line(s2),
        d=0.5,
        solve=solve,
        residuals=lambda f: _epipolar_residuals(f, x1h, b),
        fast_residuals=fast.epipolar,
        refit=refit,
        n=a.shape[0],
        name="F",
    )
    result = _ac_ransac(kernel, config)
    if config.plane_parallax and result is not None:
        result = _plane_and_parallax(kernel, result, a, b, x1h, size1, s2, config)
    return result


def _skew(v: FloatArray) -> FloatArray:
    """(B, 3) vectors -> (B, 3, 3) cross-product matrices ``[v]_x``."""
    out = np.zeros((v.shape[0], 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def _plane_and_parallax(
    kernel: _Kernel,
    result: AcRansacResult,
    a: FloatArray,
    b: FloatArray,
    x1h: FloatArray,
    size1: tuple[float, float],
    size2: tuple[float, float],
    config: AcRansacConfig,
) -> AcRansacResult:
    """DEGENSAC's plane-and-parallax step (Chum, Werner & Matas, CVPR 2005) after the F loop.

    When one homography H explains most of the best F's inliers, that F was fitted to a dominant
    plane (a wall, a floor, a far background) and is free in the directions the plane cannot
    fix: the off-plane matches (the subject in front of it) are wrongly left out (synthetic Spot
    in a barn: 200 correct subject matches 9-43 px off such an F). Every F compatible with H is
    ``F = [e']_x H`` (Hartley & Zisserman, sec. 13.3), and two off-plane matches fix the epipole
    ``e'``: the lines ``(H x1_i) x x2_i`` meet there. Pairs of off-plane matches are tried, each
    ``F`` is scored by the same NFA (with the 7-point sample size, so it is not favoured), and the
    best one replaces ``result`` when its NFA is lower, after the usual refit on its inliers.

    Returns:
        ``result`` or the better plane-and-parallax model.
    """
    inl = np.nonzero(result.inliers)[0]
    if inl.size < 8:
        return result
    hcfg = AcRansacConfig(
        max_iterations=_PARALLAX_H_ITERATIONS, max_threshold_px=config.max_threshold_px,
        min_inliers=config.min_inliers, refine=True, polish=False, seed=config.seed,
    )
    h = estimate_homography(a[inl], b[inl], size1, size2, hcfg)
    if h is None or not h.meaningful or h.num_inliers < _PARALLAX_PLANE_SHARE * inl.size:
        return result
    H = h.model
    res_h = _transfer_residuals(H[None], x1h, b)[0]
    off = np.nonzero(res_h > max(_PARALLAX_OFF_PLANE * h.threshold_px**2, 1.0))[0]
    m = off.size
    if m < 2:
        return result
    rng = np.random.default_rng(config.seed + 1)
    if m * (m - 1) // 2 <= _PARALLAX_PAIRS:
        i0, i1 = np.triu_indices(m, 1)
    else:
        i0 = rng.integers(0, m, size=_PARALLAX_PAIRS)
        i1 = (i0 + rng.integers(1, m, size=_PARALLAX_PAIRS)) % m
    lines = np.cross(x1h[off] @ H.T, _homog(b[off]))
    lines /= np.maximum(np.linalg.norm(lines[:, :2], axis=1, keepdims=True), 1e-300)
    epi = np.cross(lines[i0], lines[i1])
    epi /= np.maximum(np.linalg.norm(epi, axis=1, keepdims=True), 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        models = _normalise_model(_skew(epi) @ H)
    models = models[np.all(np.isfinite(models), axis=(1, 2))]
    if models.shape[0] == 0:
        return result
    n = kernel.n
    tables = _NfaTables(n, kernel.sample_size, kernel.log10_alpha0, kernel.d)
    max_res = math.inf if config.max_threshold_px is None else float(config.max_threshold_px) ** 2
    best_nfa, best_j = math.inf, -1
    for start in range(0, models.shape[0], _PARALLAX_CHUNK):
        chunk = models[start : start + _PARALLAX_CHUNK]
        srt = np.sort(kernel.fast_residuals(chunk), axis=1)
        nfa, _ = tables.best(srt, np.ones(chunk.shape[0], np.int64), max_res)
        j = int(np.argmin(nfa))
        if nfa[j] < best_nfa:
            best_nfa, best_j = float(nfa[j]), start + j
    row = kernel.residuals(models[best_j : best_j + 1])[0]
    nfa_j, k_j = tables.best(np.sort(row)[None], np.ones(1, np.int64), max_res)
    if not nfa_j[0] < result.log10_nfa:
        return result
    k = int(k_j[0])
    thr2 = float(np.partition(row, k - 1)[k - 1])
    model, inliers, log_nfa = models[best_j], row <= thr2, float(nfa_j[0])
    if config.refine:
        model, inliers, log_nfa = _refine(kernel, tables, model, row, thr2, log_nfa)
    logger.debug(
        "F: plane and parallax: %d -> %d inliers, log10 NFA %.1f -> %.1f",
        result.num_inliers, int(np.count_nonzero(inliers)), result.log10_nfa, log_nfa,
    )  # fmt: skip
    return AcRansacResult(
        model=np.asarray(model, dtype=np.float64),
        inliers=inliers,
        threshold_px=math.sqrt(max(thr2, 0.0)),
        log10_nfa=float(log_nfa),
        iterations=result.iterations + models.shape[0],
        max_log10_nfa=config.max_log10_nfa,
        min_inliers=config.min_inliers,
    )


# Plane-and-parallax step (_plane_and_parallax): AC-RANSAC iterations of the dominant plane's H
# (fitted on the F inliers, mostly inliers, so it exits early), the share of the F inliers H must
# explain to count as dominant (DEGENSAC tests 5 of the 7 sample points, i.e. 0.7), how far off the
# plane a match must be (times H's squared threshold, at least 1 px^2), the pairs of off-plane
# matches tried at most, and how many models are scored at once.
_PARALLAX_H_ITERATIONS = 256
_PARALLAX_PLANE_SHARE = 0.5
_PARALLAX_OFF_PLANE = 4.0
_PARALLAX_PAIRS = 2048
_PARALLAX_CHUNK = 256


def estimate_homography(
    x1: FloatArray,
    x2: FloatArray,
    size1: tuple[float, float],
    size2: tuple[float, float],
    config: AcRansacConfig = AcRansacConfig(),  # noqa: B008 - frozen, immutable default
) -> AcRansacResult | None:
    """Homography by AC-RANSAC with the 4-point normalised DLT.

    The model maps ``x2 ~ H x1``. Residual: squared transfer distance ``|x2 - H x1|^2`` in pixels
    of image 2; ``alpha0 = pi / A`` of image 2, ``d = 1`` (see the module docstring).

    Args:
        x1: (N, 2) pixel coordinates in image 1.
        x2: (N, 2) pixel coordinates in image 2.
        size1: (width, height) of image 1.
        size2: (width, height) of image 2; sets the NFA's background probability.
        config: AC-RANSAC parameters.

    Returns:
        The result with a (3, 3) H scaled to ``H[2, 2] = 1`` when possible (unit Frobenius
        otherwise), or None when N < 5 or no model was found.

    Raises:
        ConfigError: on badly shaped inputs.
    """
    a, b = _check_points(x1, x2)
    _check_size(size1, "size1")
    s2 = _check_size(size2, "size2")
    n1, t1 = _hartley(a) if a.shape[0] else (a, np.eye(3))
    n2, t2 = _hartley(b) if b.shape[0] else (b, np.eye(3))
    t2_inv = np.linalg.inv(t2)
    x1h = _homog(a)
    fast = _FastResiduals(n1, n2, t1, t2)

    def solve(idx: IntArray) -> tuple[FloatArray, IntArray]:
        h, bi = _homography_4pt(n1[idx], n2[idx])
        return _normalise_model(t2_inv @ h @ t1), bi

    def refit(idx: IntArray, thr2: float) -> FloatArray | None:
        if idx.size < 4:
            return None
        p1, u1 = _hartley(a[idx])
        p2, u2 = _hartley(b[idx])
        h = _homography_dlt(p1, p2)
        return None if h is None else _normalise_model(np.linalg.inv(u2) @ h @ u1)

    kernel = _Kernel(
        sample_size=4,
        log10_alpha0=_log10_alpha0_point(s2),
        d=1.0,
        solve=solve,
        residuals=lambda h: _transfer_residuals(h, x1h, b),
        fast_residuals=fast.transfer,
        refit=refit,
        n=a.shape[0],
        name="H",
    )
    result = _ac_ransac(kernel, config)
    if result is not None and abs(result.model[2, 2]) > 1e-12:
        h = result.model / result.model[2, 2]
        result = AcRansacResult(
            model=h,
            inliers=result.inliers,
            threshold_px=result.threshold_px,
            log10_nfa=result.log10_nfa,
            iterations=result.iterations,
            max_log10_nfa=result.max_log10_nfa,
            min_inliers=result.min_inliers,
        )
    return result


def essential_to_fundamental(e: FloatArray, k1: FloatArray, k2: FloatArray) -> FloatArray:
    """``F = K2^-T E K1^-1`` for a (..., 3, 3) stack of essential matrices."""
    return np.linalg.inv(k2).T @ e @ np.linalg.inv(k1)


def estimate_essential(
    x1: FloatArray,
    x2: FloatArray,
    K1: FloatArray,  # noqa: N803 - the usual name of an intrinsic matrix
    K2: FloatArray,  # noqa: N803
    size1: tuple[float, float],
    size2: tuple[float, float],
    config: AcRansacConfig = AcRansacConfig(),  # noqa: B008 - frozen, immutable default
) -> AcRansacResult | None:
    """Essential matrix by AC-RANSAC with Nistér's 5-point solver, for known intrinsics.

    The model satisfies ``(K2^-1 x2)^T E (K1^-1 x1) = 0``. Residual: squared distance of x2 to
    the epipolar line of ``F = K2^-T E K1^-1`` in pixels of image 2; ``alpha0 = 2 D / A`` of
    image 2, ``d = 0.5`` (OpenMVG's ``ACKernelAdaptorEssential`` choice).

    Args:
        x1: (N, 2) pixel coordinates in image 1.
        x2: (N, 2) pixel coordinates in image 2.
        K1: (3, 3) intrinsics of camera 1.
        K2: (3, 3) intrinsics of camera 2.
        size1: (width, height) of image 1.
        size2: (width, height) of image 2; sets the NFA's background probability.
        config: AC-RANSAC parameters.

    Returns:
        The result with a (3, 3) unit-Frobenius E (singular values (1, 1, 0) / sqrt 2), or None
        when N < 6 or no model was found.

    Raises:
        ConfigError: on badly shaped inputs.
    """
    a, b = _check_points(x1, x2)
    k1 = _check_k(K1, "K1")
    k2 = _check_k(K2, "K2")
    _check_size(size1, "size1")
    s2 = _check_size(size2, "size2")
    k1_inv = np.linalg.inv(k1)
    k2_inv = np.linalg.inv(k2)
    q1 = _homog(a) @ k1_inv.T
    q2 = _homog(b) @ k2_inv.T
    x1h = _homog(a)
    x2h = _homog(b)
    n1, t1 = _hartley(a) if a.shape[0] else (_homog(a), np.eye(3))
    n2, t2 = _hartley(b) if b.shape[0] else (_homog(b), np.eye(3))
    fast = _FastResiduals(n1, n2, t1, t2)

    def residuals(e: FloatArray) -> FloatArray:
        return _epipolar_residuals(k2_inv.T @ e @ k1_inv, x1h, b)

    def refit(idx: IntArray, thr2: float) -> FloatArray | None:
        if idx.size < 8:
            return None
        p1, u1 = _hartley(q1[idx, :2] / q1[idx, 2:])
        p2, u2 = _hartley(q2[idx, :2] / q2[idx, 2:])
        rows = _epipolar_rows(p1, p2)
        e: FloatArray | None = None
        for _ in range(_IRLS_STEPS):
            w = None if e is None else _sampson_weights(k2_inv.T @ e @ k1_inv, x1h[idx], b[idx])
            e = _project_essential(u2.T @ _linear_epipolar(rows, w) @ u1)
        assert e is not None
        if not config.polish:
            return e
        return _polish_essential(
            e, k1_inv, k2_inv, x1h[idx], x2h[idx], math.sqrt(thr2) / _CAUCHY_DIV
        )

    kernel = _Kernel(
        sample_size=5,
        log10_alpha0=_log10_alpha0_line(s2),
        d=0.5,
        solve=lambda idx: _essential_5pt(q1[idx], q2[idx]),
        residuals=residuals,
        fast_residuals=lambda e: fast.epipolar(k2_inv.T @ e @ k1_inv),
        refit=refit,
        n=a.shape[0],
        name="E",
    )
    return _ac_ransac(kernel, config)


def relative_pose_from_essential(
    E: FloatArray,  # noqa: N803 - the usual name of an essential matrix
    x1: FloatArray,
    x2: FloatArray,
    K1: FloatArray,  # noqa: N803
    K2: FloatArray,  # noqa: N803
) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Decompose E into the relative pose with the cheirality test.

    Convention: a point ``X1`` in camera-1 coordinates is ``X2 = R X1 + t`` in camera 2, and
    ``E = [t]_x R`` (H&Z sec. 9.6.2, result 9.19). Of the four decompositions
    ``(U W V^T | U W^T V^T) x (+u3 | -u3)`` the one with most points triangulated in front of
    both cameras is returned. Triangulation solves ``d2 q2 = d1 R q1 + t`` for the two depths in
    the least-squares sense, vectorised over all points.

    Args:
        E: (3, 3) essential matrix.
        x1: (N, 2) pixel coordinates in image 1 (typically the inliers).
        x2: (N, 2) pixel coordinates in image 2.
        K1: (3, 3) intrinsics of camera 1.
        K2: (3, 3) intrinsics of camera 2.

    Returns:
        R (3, 3) rotation, t (3,) unit translation and the (N,) bool mask of the points with
        positive depth in both cameras for that pose.

    Raises:
        ConfigError: on badly shaped inputs.
    """
    e = np.asarray(E, dtype=np.float64)
    if e.shape != (3, 3):
        raise ConfigError(f"E must have shape (3, 3), got {e.shape}")
    a, b = _check_points(x1, x2)
    k1 = _check_k(K1, "K1")
    k2 = _check_k(K2, "K2")
    q1 = _homog(a) @ np.linalg.inv(k1).T
    q2 = _homog(b) @ np.linalg.inv(k2).T
    u, _, vt = np.linalg.svd(e)
    if np.linalg.det(u) < 0:
        u = -u
    if np.linalg.det(vt) < 0:
        vt = -vt
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    best: tuple[int, FloatArray, FloatArray, BoolArray] | None = None
    for r in (u @ w @ vt, u @ w.T @ vt):
        for t in (u[:, 2], -u[:, 2]):
            rq1 = q1 @ r.T  # (N, 3)
            # Normal equations of [R q1, -q2] [d1, d2]^T = -t.
            a11 = np.einsum("ij,ij->i", rq1, rq1)
            a12 = -np.einsum("ij,ij->i", rq1, q2)
            a22 = np.einsum("ij,ij->i", q2, q2)
            b1 = -rq1 @ t
            b2 = q2 @ t
            det = a11 * a22 - a12 * a12
            with np.errstate(divide="ignore", invalid="ignore"):
                d1 = (a22 * b1 - a12 * b2) / det
                d2 = (a11 * b2 - a12 * b1) / det
            front = (d1 > 0) & (d2 > 0) & np.isfinite(d1) & np.isfinite(d2)
            count = int(np.count_nonzero(front))
            if best is None or count > best[0]:
                best = (count, r, t, front)
    assert best is not None
    _, r, t, front = best
    return r, t / np.linalg.norm(t), front
