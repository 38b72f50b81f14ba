"""Compiled inner loop of the dense stage (numba): warping patch grids into views and sampling them.

:func:`sfm_face.dense.photo.warp_samples` maps every (patch, view) pair's mu x mu grid into the view
by the patch plane's homography, picks the pyramid level of its footprint, samples it bilinearly and
normalises the samples. In numpy that is a dozen temporary (pairs, mu^2) arrays per view and pyramid
level; the profile of a rig-mode run (48 images) had 60% of the dense stage's time in it, most of it
in numpy's element-wise arithmetic rather than in ``cv2.remap``. Here one compiled loop per pair does
the same arithmetic in the same order and precision, so the samples are bit for bit those of the
numpy code it replaces (``tests/test_dense.py``):

- the homography in float64, the grid in float32 (the numpy code's casts);
- bilinear sampling as OpenCV's ``remap`` (INTER_LINEAR, BORDER_REPLICATE, float32 maps; OpenCV 4.11+
  on x86-64 with FMA): fractional offsets in float32, ``f = fma(a, p1 - p0, p0)`` along x then y, each
  tap clamped to the image;
- the mean and the standard deviation with numpy's pairwise summation of a row.
"""

from __future__ import annotations

import os

import numba as nb
import numpy as np
from numba.typed import List
from numpy.typing import NDArray

if "NUMBA_THREADING_LAYER" not in os.environ:
    # numba's own thread pool: always there, and no warning about a system TBB too old for it. Each patch is one
    # iteration writing its own rows, so the result does not depend on the threads or their order.
    nb.config.THREADING_LAYER = "workqueue"


@nb.njit(cache=True, inline="always")
def _fma32(a: np.float32, b: np.float32, c: np.float32) -> np.float32:
    # a * b is exact in float64 (24 + 24 bits); one rounding to float32 after the sum, as a fused multiply-add
    return np.float32(np.float64(a) * np.float64(b) + np.float64(c))


@nb.njit(cache=True, inline="always")
def _pairwise_sum(x: NDArray[np.float32], n: int) -> np.float32:
    """numpy's pairwise summation of x[:n] for n <= 128 (float32, the order of ``np.add.reduce`` along a row:
    eight running sums, combined as a tree, then the remainder); beyond 128 numpy splits in halves, here the
    eight sums simply run on (patches of more than 11 x 11 samples are not bit-identical to numpy)."""
    if n < 8:
        res = np.float32(0.0)
        for i in range(n):
            res = np.float32(res + x[i])
        return res
    r0, r1, r2, r3, r4, r5, r6, r7 = x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7]
    i = 8
    stop = n - (n % 8)
    while i < stop:
        r0 = np.float32(r0 + x[i])
        r1 = np.float32(r1 + x[i + 1])
        r2 = np.float32(r2 + x[i + 2])
        r3 = np.float32(r3 + x[i + 3])
        r4 = np.float32(r4 + x[i + 4])
        r5 = np.float32(r5 + x[i + 5])
        r6 = np.float32(r6 + x[i + 6])
        r7 = np.float32(r7 + x[i + 7])
        i += 8
    res = np.float32(np.float32(np.float32(r0 + r1) + np.float32(r2 + r3)) + np.float32(np.float32(r4 + r5) + np.float32(r6 + r7)))
    while i < n:
        res = np.float32(res + x[i])
        i += 1
    return res


@nb.njit(cache=True, inline="always")
def _bilinear(img: NDArray[np.float32], x: np.float32, y: np.float32) -> np.float32:
    """OpenCV's INTER_LINEAR sample at array coordinates (x, y), BORDER_REPLICATE."""
    h, w = img.shape
    fx, fy = np.floor(x), np.floor(y)
    ax, ay = np.float32(x - fx), np.float32(y - fy)
    x0, y0 = int(fx), int(fy)
    xa, xb = min(max(x0, 0), w - 1), min(max(x0 + 1, 0), w - 1)
    ya, yb = min(max(y0, 0), h - 1), min(max(y0 + 1, 0), h - 1)
    p00, p01, p10, p11 = img[ya, xa], img[ya, xb], img[yb, xa], img[yb, xb]
    f0 = _fma32(ax, np.float32(p01 - p00), p00)
    f1 = _fma32(ax, np.float32(p11 - p10), p10)
    return _fma32(ay, np.float32(f1 - f0), f0)


@nb.njit(cache=True, parallel=True)
def warp_kernel(
    imgs: List,  # type: ignore[type-arg]
    first: NDArray[np.int64], nlev: NDArray[np.int64], which: NDArray[np.bool_], slot_view: NDArray[np.int64],
    axes: NDArray[np.float64], uv0: NDArray[np.float64], gC: NDArray[np.float64], gray: NDArray[np.float64],
    ref: NDArray[np.int64], centre: NDArray[np.float64], normal: NDArray[np.float64], A: NDArray[np.float64],
    e: NDArray[np.float64], KRA: NDArray[np.float64], size: NDArray[np.float64], mu: int, out: NDArray[np.float32],
) -> None:
    """Normalised samples of B patches' grids in their slots' views, written into ``out`` (B, K, mu^2), NaN left
    where a pair is not evaluated (view not in ``which``, plane seen edge-on, grid leaving the image).

    Args:
        imgs: the pyramid images, view j's level L at ``imgs[first[j] + L]`` (``nlev[j]`` levels).
        which: (B, V) views to evaluate; slot_view (B, K) the view of each slot (-1: none).
        axes, uv0, gC, gray: the reference grids (:class:`sfm_face.dense.photo.RefGrid`: (B, K, 2, 2), (B, 2),
            (B, 3) reference centres, (B, 3) rays through uv0).
        ref, centre, normal: (B,), (B, 3), (B, 3).
        A, e, KRA, size: of :class:`sfm_face.dense.photo.Cameras`.
    """
    B, K = slot_view.shape
    M = mu * mu
    c0 = (mu // 2) * mu + mu // 2
    half = (mu - 1) / 2.0
    # the grid offsets of sample m (column m % mu, row m // mu), once per call instead of two integer divisions per
    # sample of every pair (the same float32 values)
    offx = np.empty(M, np.float32)
    offy = np.empty(M, np.float32)
    for m in range(M):
        offx[m] = np.float32(m % mu - half)
        offy[m] = np.float32(m // mu - half)
    for b in nb.prange(B):
        r = ref[b]
        n0, n1, n2 = normal[b, 0], normal[b, 1], normal[b, 2]
        q = n0 * (centre[b, 0] - gC[b, 0]) + n1 * (centre[b, 1] - gC[b, 1]) + n2 * (centre[b, 2] - gC[b, 2])
        if not abs(q) > 1e-12:
            continue
        nr = n0 * gray[b, 0] + n1 * gray[b, 1] + n2 * gray[b, 2]
        sgn = np.float32(np.sign(q * nr))
        # n^T A of the reference (the plane in the reference's pixel rays)
        nA0 = n0 * A[r, 0, 0] + n1 * A[r, 1, 0] + n2 * A[r, 2, 0]
        nA1 = n0 * A[r, 0, 1] + n1 * A[r, 1, 1] + n2 * A[r, 2, 1]
        nA2 = n0 * A[r, 0, 2] + n1 * A[r, 1, 2] + n2 * A[r, 2, 2]
        t0, t1, t2 = nA0 / q, nA1 / q, nA2 / q
        u0x, u0y = uv0[b, 0], uv0[b, 1]
        u = np.empty(M, np.float32)
        v = np.empty(M, np.float32)
        s = np.empty(M, np.float32)
        for k in range(K):
            j = slot_view[b, k]
            if j < 0 or not which[b, j]:
                continue
            a1x, a1y, a2x, a2y = axes[b, k, 0, 0], axes[b, k, 1, 0], axes[b, k, 0, 1], axes[b, k, 1, 1]
            # the plane must not be seen edge-on through the grid's corners (|n . d| > 0.05)
            edge = True
            for cy in (-half, half):
                for cx in (-half, half):
                    px = u0x + cx * a1x + cy * a2x
                    py = u0y + cx * a1y + cy * a2y
                    d0 = A[r, 0, 0] * px + A[r, 0, 1] * py + A[r, 0, 2]
                    d1 = A[r, 1, 0] * px + A[r, 1, 1] * py + A[r, 1, 2]
                    d2 = A[r, 2, 0] * px + A[r, 2, 1] * py + A[r, 2, 2]
                    nd = (n0 * d0 + n1 * d1 + n2 * d2) / np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
                    if not abs(nd) > 0.05:
                        edge = False
            if not edge:
                continue
            # the plane's homography from the reference to view j, its columns along the grid axes (float32 as before)
            H = np.empty((3, 3))
            for row in range(3):
                er = e[j, r, row]
                H[row, 0] = er * t0 + KRA[j, r, row, 0]
                H[row, 1] = er * t1 + KRA[j, r, row, 1]
                H[row, 2] = er * t2 + KRA[j, r, row, 2]
            ax0 = np.float32(H[0, 0] * u0x + H[0, 1] * u0y + H[0, 2])
            ay0 = np.float32(H[1, 0] * u0x + H[1, 1] * u0y + H[1, 2])
            az0 = np.float32(H[2, 0] * u0x + H[2, 1] * u0y + H[2, 2])
            gx1, gx2 = np.float32(H[0, 0] * a1x + H[0, 1] * a1y), np.float32(H[0, 0] * a2x + H[0, 1] * a2y)
            gy1, gy2 = np.float32(H[1, 0] * a1x + H[1, 1] * a1y), np.float32(H[1, 0] * a2x + H[1, 1] * a2y)
            gz1, gz2 = np.float32(H[2, 0] * a1x + H[2, 1] * a1y), np.float32(H[2, 0] * a2x + H[2, 1] * a2y)
            w, h = size[j, 0], size[j, 1]
            inside = True
            for m in range(M):
                ix = offx[m]
                iy = offy[m]
                xh = np.float32(np.float32(ax0 + np.float32(gx1 * ix)) + np.float32(gx2 * iy))
                yh = np.float32(np.float32(ay0 + np.float32(gy1 * ix)) + np.float32(gy2 * iy))
                zh = np.float32(np.float32(az0 + np.float32(gz1 * ix)) + np.float32(gz2 * iy))
                # zh = z_j / s with s the depth along the reference ray: z_j > 0 where zh has the sign of s
                if not np.float32(zh * sgn) > 0:
                    inside = False
                    break
                zs = zh if abs(zh) >= np.float32(1e-9) else np.float32(1e-9)
                u[m] = np.float32(xh / zs)
                v[m] = np.float32(yh / zs)
                if not (u[m] >= 0.5 and u[m] <= w - 0.5 and v[m] >= 0.5 and v[m] <= h - 0.5):
                    inside = False
                    break
            if not inside:
                continue
            # the pyramid level whose pixel matches one grid step there: geometric mean of the two axes' steps
            fx = np.float32(np.hypot(np.float32(u[c0 + 1] - u[c0 - 1]), np.float32(v[c0 + 1] - v[c0 - 1])) / np.float32(2))
            fy = np.float32(np.hypot(np.float32(u[c0 + mu] - u[c0 - mu]), np.float32(v[c0 + mu] - v[c0 - mu])) / np.float32(2))
            foot = np.float32(np.sqrt(np.float32(fx * fy)))
            lv = np.float32(np.rint(np.float32(np.log2(max(foot, np.float32(1e-6))))))
            L = int(min(max(lv, np.float32(0)), np.float32(nlev[j] - 1)))
            img = imgs[first[j] + L]
            sc = np.float32(1.0 / 2.0**L)
            for m in range(M):
                s[m] = _bilinear(img, np.float32(np.float32(u[m] * sc) - np.float32(0.5)), np.float32(np.float32(v[m] * sc) - np.float32(0.5)))
            mean = np.float32(_pairwise_sum(s, M) / np.float32(M))
            for m in range(M):
                s[m] = np.float32(s[m] - mean)
                u[m] = np.float32(s[m] * s[m])  # u is free now: the squares
            std = np.float32(np.sqrt(np.float32(_pairwise_sum(u, M) / np.float32(M))))
            den = max(std, np.float32(1e-6))
            for m in range(M):
                out[b, k, m] = np.float32(s[m] / den)


_LISTS: dict[tuple[int, ...], tuple[list[NDArray[np.float32]], List, NDArray[np.int64], NDArray[np.int64]]] = {}  # type: ignore[type-arg]


def pyramid_list(pyramids: list[list[NDArray[np.float32]]]) -> tuple[List, NDArray[np.int64], NDArray[np.int64]]:  # type: ignore[type-arg]
    """The views' pyramid images as a numba typed list (view j's level L at ``first[j] + L``), with ``first`` and ``nlev``.

    Built once per set of pyramids: the last set is kept (keyed by the images' identity, holding them), so the
    dense stage's thousands of calls share one list and at most one stage's images outlive it.
    """
    flat = [p for pyr in pyramids for p in pyr]
    key = tuple(id(p) for p in flat)
    hit = _LISTS.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], flat, strict=True)):
        return hit[1], hit[2], hit[3]
    lst = List()
    for p in flat:
        lst.append(np.ascontiguousarray(p, np.float32))
    nlev = np.array([len(pyr) for pyr in pyramids], np.int64)
    first = np.concatenate([[0], np.cumsum(nlev)[:-1]]).astype(np.int64)
    _LISTS.clear()
    _LISTS[key] = (flat, lst, first, nlev)
    return lst, first, nlev
