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
from scipy.special import gammaln

from sfm_face.errors import ConfigError
from sfm_face.features.solvers import (
    _CAUCHY_DIV,
    _IRLS_STEPS,
    _count_per_batch,
    _epipolar_rows,
    _essential_5pt,
    _essential_svd,
    _fundamental_7pt,
    _fundamental_8pt,
    _hartley,
    _homog,
    _homography_4pt,
    _homography_dlt,
    _linear_epipolar,
    _normalise_model,
    _polish_essential,
    _polish_fundamental,
    _project_essential,
    _sampson_weights,
)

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
    u, vt, w = _essential_svd(e)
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
