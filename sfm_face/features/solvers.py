"""The solvers under AC-RANSAC (features/acransac.py): batched minimal solvers and least-squares refits.

Pure numpy and SciPy, no sampling and no scoring: the Hartley normalisation, the 7- and 8-point
fundamental matrix (Hartley & Zisserman 2003, 11.1-11.2), the 4-point and DLT homography (4.1), Nister's
5-point essential matrix (PAMI 2004) through its degree-10 polynomial, and the robust Sampson polish of F
and E. Every solver takes a batch of samples (B, s, 2) and returns every model of each sample with the
index of its sample, so that the NFA scoring in acransac.py sees all of them at once. The names stay
private to the features package (acransac.py is their one user).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


def _normalise_model(m: FloatArray) -> FloatArray:
    """Each model (..., 3, 3) scaled to unit Frobenius norm."""
    return m / np.linalg.norm(m, axis=(-2, -1), keepdims=True)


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


def _essential_svd(e: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """U, V^T of E's SVD, both proper rotations, and W (Hartley & Zisserman 9.13): R = U W V^T or U W^T V^T, t = +-U[:, 2]."""
    u, _, vt = np.linalg.svd(e)
    if np.linalg.det(u) < 0:
        u = -u
    if np.linalg.det(vt) < 0:
        vt = -vt
    w = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    return u, vt, w


def _polish_essential(
    e: FloatArray,
    k1_inv: FloatArray,
    k2_inv: FloatArray,
    x1h: FloatArray,
    x2h: FloatArray,
    scale: float,
) -> FloatArray:
    """Refine E = [t]_x R on the Sampson error; chart R exp(w), t + a b1 + b b2 (5 params)."""
    u, vt, w = _essential_svd(e)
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
