"""Photo-consistency of oriented patches and their optimisation, for batches of patches at once.

A patch (Furukawa & Ponce 2010, Sec. 2) is a centre c, a unit normal n and a reference image
R. Its mu x mu grid is laid so that it projects onto a regular grid of 2^level-pixel steps
around c's projection in R: grid ray k through pixel u_k of R meets the patch plane at
X_k = C_R + s_k d_k with s_k = n . (c - C_R) / (n . d_k). The grid is sampled bilinearly in
every other image at the pyramid level whose pixel matches its footprint there, and compared
with the reference samples by normalised cross-correlation (NCC; PMVS's g = 1 - NCC).

Everything here works on arrays of B patches x V views; there is no loop over patches or
pixels, only over views and pyramid levels.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.dense.kernels import pyramid_list, warp_kernel
from sfm_face.dense.views import View

logger = logging.getLogger(__name__)

_REMAP_ROWS = 30000  # cv2.remap maps must stay below SHRT_MAX rows


@dataclass(frozen=True, kw_only=True)
class Cameras:
    """The views' geometry stacked for vectorised indexing (V views)."""

    K: NDArray[np.float64]  # (V, 3, 3) pinhole intrinsics
    Kinv: NDArray[np.float64]  # (V, 3, 3)
    R: NDArray[np.float64]  # (V, 3, 3) cam_from_world rotations
    t: NDArray[np.float64]  # (V, 3) cam_from_world translations
    C: NDArray[np.float64]  # (V, 3) camera centres in the world frame
    size: NDArray[np.float64]  # (V, 2) width, height in pixels
    A: NDArray[np.float64]  # (V, 3, 3) R^T K^-1: pixel (u, v, 1) to world direction
    KRA: NDArray[np.float64]  # (V, V, 3, 3) K_j R_j A_r: the rotation part of the homographies from r to j
    e: NDArray[np.float64]  # (V, V, 3) K_j (R_j C_r + t_j): centre of r projected by j

    @staticmethod
    def of(views: list[View]) -> Cameras:
        K = np.stack([v.K for v in views])
        Kinv, R, t = np.linalg.inv(K), np.stack([v.R for v in views]), np.stack([v.t for v in views])
        C = np.stack([v.centre for v in views])
        A = np.einsum("vji,vjk->vik", R, Kinv)
        KR = K @ R
        return Cameras(
            K=K, Kinv=Kinv, R=R, t=t, C=C, size=np.array([[v.width, v.height] for v in views], np.float64), A=A,
            KRA=np.einsum("jab,rbc->jrac", KR, A), e=np.einsum("jab,rb->jra", KR, C) + np.einsum("jab,jb->ja", K, t)[:, None, :],
        )


def project(cams: Cameras, j: int, X: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Project world points (..., 3) into view j: pixel coordinates (..., 2) and depths (...)."""
    x = X @ cams.R[j].T + cams.t[j]
    z = x[..., 2]
    zs = np.where(np.abs(z) < 1e-12, 1e-12, z)
    uv = (x[..., :2] / zs[..., None]) @ cams.K[j][:2, :2].T + cams.K[j][:2, 2]
    return uv, z


def rays(cams: Cameras, ref: NDArray[np.int64], uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit world directions of pixels uv (B, M, 2) of views ref (B,) -> (B, M, 3)."""
    d = np.empty(uv.shape[:-1] + (3,))
    for r in np.unique(ref):
        sel = np.nonzero(ref == r)[0]
        A = (cams.R[r].T @ cams.Kinv[r])  # world direction = R^T K^-1 (u, v, 1)
        d[sel] = uv[sel] @ A[:, :2].T + A[:, 2]
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def grid_offsets(mu: int, level: int) -> NDArray[np.float64]:
    """(mu^2, 2) pixel offsets of the patch grid in the reference image (full-resolution pixels)."""
    r = (np.arange(mu) - (mu - 1) / 2) * (2.0**level)
    gx, gy = np.meshgrid(r, r)
    return np.stack([gx.ravel(), gy.ravel()], axis=1)


def patch_points(
    cams: Cameras, ref: NDArray[np.int64], centre: NDArray[np.float64], normal: NDArray[np.float64], mu: int, level: int
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Grid points of B patches on their planes.

    Args:
        cams: the cameras.
        ref: (B,) reference views.
        centre: (B, 3) patch centres.
        normal: (B, 3) unit normals.
        mu: grid side.
        level: pyramid level of the grid step in the reference image.
    Returns:
        X (B, mu^2, 3) world points, uv_ref (B, mu^2, 2) their reference pixels and ok (B,):
        the plane is not seen edge-on from the reference camera.
    """
    C = cams.C[ref]
    x = np.einsum("bij,bj->bi", cams.R[ref], centre) + cams.t[ref]
    uv0 = x[:, :2] / x[:, 2:3]
    uv0 = np.einsum("bij,bj->bi", cams.K[ref][:, :2, :2], uv0) + cams.K[ref][:, :2, 2]
    uv = uv0[:, None, :] + grid_offsets(mu, level)[None]
    d = rays(cams, ref, uv)
    num = np.einsum("bi,bi->b", normal, centre - C)
    den = np.einsum("bi,bmi->bm", normal, d)
    ok = (np.abs(den) > 0.05).all(1) & (x[:, 2] > 0)
    s = num[:, None] / np.where(np.abs(den) < 1e-9, 1e-9, den)
    return C[:, None, :] + s[..., None] * d, uv, ok


def sample(img: NDArray[np.float32], uv: NDArray[np.float64], level: int) -> NDArray[np.float32]:
    """Bilinear samples of a pyramid image at full-resolution COLMAP coordinates uv (N, M, 2) -> (N, M)."""
    s = 1.0 / (2.0**level)
    mx = (uv[..., 0] * s - 0.5).astype(np.float32)
    my = (uv[..., 1] * s - 0.5).astype(np.float32)
    if mx.shape[0] <= _REMAP_ROWS:
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    out = [
        cv2.remap(img, mx[a : a + _REMAP_ROWS], my[a : a + _REMAP_ROWS], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        for a in range(0, mx.shape[0], _REMAP_ROWS)
    ]
    return np.concatenate(out, axis=0)


def _normalise(a: NDArray[np.float32]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    a = a - a.mean(axis=1, keepdims=True)
    std = np.sqrt((a * a).mean(axis=1))
    return a / np.maximum(std, 1e-6)[:, None], std


_STRETCH_MIN = 1.5  # a pair's grid is stretched only when it needs at least this factor (else the square grid, as before)


@dataclass(frozen=True, kw_only=True)
class RefGrid:
    """What stays fixed while a patch moves along its reference ray and turns: its grids and reference samples.

    Every view compared with the reference (slot k of :func:`view_slots`) has its own mu x mu grid in the
    reference image, uv0 + i a1 + k a2 (i, k = -(mu-1)/2 .. (mu-1)/2): square (a1, a2 = 2^level pixels along
    x, y) unless the view sees the patch foreshortened, then stretched along the direction that view
    compresses (see :func:`ref_grid`); the reference samples of a stretched grid are box-filtered along the stretch.
    """

    C: NDArray[np.float64]  # (B, 3) reference camera centres
    uv0: NDArray[np.float64]  # (B, 2) reference pixel of the grid centre
    ray: NDArray[np.float64]  # (B, 3) unit world ray through uv0
    axes: NDArray[np.float64]  # (B, K, 2, 2) grid steps per slot in reference pixels: axes[..., 0] = a1, axes[..., 1] = a2
    an: NDArray[np.float32]  # (B, M) normalised reference samples (zero mean, unit std) of the square grid
    an_slot: NDArray[np.float32] | None  # (B, K, M) per slot, where any slot is stretched; None: all square (an serves every slot)
    std: NDArray[np.float32]  # (B,) std of the reference samples, grey levels (texture measure): the largest over the square and stretched grids
    stretch: NDArray[np.float32]  # (B, K) stretch factor of each slot's grid (1: square)
    slot: NDArray[np.int64]  # (B, V) slot of each view (-1: none)
    slot_view: NDArray[np.int64]  # (B, K) view of each slot (-1: none)

    def take(self, idx: NDArray[np.int64]) -> RefGrid:
        return RefGrid(C=self.C[idx], uv0=self.uv0[idx], ray=self.ray[idx], axes=self.axes[idx], an=self.an[idx],
                       an_slot=None if self.an_slot is None else self.an_slot[idx], std=self.std[idx],
                       stretch=self.stretch[idx], slot=self.slot[idx], slot_view=self.slot_view[idx])

    def ref_samples(self) -> NDArray[np.float32]:
        """(B, K, M) normalised reference samples per slot (a broadcast view where all are square)."""
        if self.an_slot is not None:
            return self.an_slot
        return np.broadcast_to(self.an[:, None, :], (len(self.an), self.slot_view.shape[1], self.an.shape[1]))

    def offsets(self, mu: int) -> NDArray[np.float64]:
        """(B, K, M, 2) grid offsets in reference pixels around uv0."""
        return np.einsum("bkij,mj->bkmi", self.axes, grid_offsets(mu, 0))


def _homography(cams: Cameras, j: int, rs: NDArray[np.int64], normal: NDArray[np.float64], q: NDArray[np.float64]) -> NDArray[np.float64]:
    """(n, 3, 3) plane-induced homographies from reference pixels (views rs) to view j (Hartley & Zisserman 2004, Sec. 13.1).

    X = C_R + s A u~ with A = R_R^T K_R^-1 and s = q / (n . A u~), q = n . (c - C_R), so
    x_j ~ H u~ with H = K_j (R_j C_R + t_j) (n^T A) / q + K_j R_j A.
    """
    nA = np.einsum("bi,bik->bk", normal, cams.A[rs])
    return cams.e[j, rs][:, :, None] * (nA / q[:, None])[:, None, :] + cams.KRA[j, rs]


def ref_grid(
    views: list[View], cams: Cameras, ref: NDArray[np.int64], centre: NDArray[np.float64], normal: NDArray[np.float64],
    which: NDArray[np.bool_], *, mu: int, level: int, max_stretch: float | NDArray[np.float64] = 1.0, stretch_px: float = 1.0,
    stretch_filter: float = 1.0,
) -> RefGrid:
    """Grids and reference samples of B patches for the views in ``which`` (B, V) but the reference.

    Foreshortening-aware footprint: J, the Jacobian at uv0 of the homography from the reference to view j
    (at the patch's current plane), has singular values sqrt(l0) <= sqrt(l1) with right singular vectors
    w0, w1 in the reference image. A square grid of 2^level pixels lands in j with steps sqrt(l0) 2^level
    along w0: on a grazing view (~80 degrees from the normal) a fraction of a pixel, so the 7 x 7 samples
    hold about one pixel of j along w0 while the reference samples carry detail j cannot show. The grid of
    that pair is then laid along w1 (steps 2^level) and w0 (steps g 2^level), with
    g = min(stretch_px / sqrt(l0), sqrt(l1 / l0)) capped at ``max_stretch``: in j both steps are about
    ``stretch_px`` x 2^level pixels (at most isotropic). The reference samples of a stretched grid are the
    mean of ceil(g stretch_filter) taps spread over ``stretch_filter`` steps along w0 (a box prefilter of
    about one pixel of j), so both images compare the same band of frequencies. Pairs with g < 1.5 keep
    the square grid. ``max_stretch`` may be per patch (B,); below 1.5 a patch keeps square grids only.

    Measured on Spot (GT patches seen by 2 phones): NCC at the GT median 0.74 with square grids, 0.85
    stretched (stretch_px 0.75, stretch_filter 1.5); beyond 80 degrees 0.52 -> 0.76.
    """
    B, V = which.shape
    M = mu * mu
    x = np.einsum("bij,bj->bi", cams.R[ref], centre) + cams.t[ref]
    uv0 = x[:, :2] / x[:, 2:3]
    uv0 = np.einsum("bij,bj->bi", cams.K[ref][:, :2, :2], uv0) + cams.K[ref][:, :2, 2]
    step = 2.0**level
    base = grid_offsets(mu, level)
    slot, slot_view = view_slots(which, ref)
    K = slot_view.shape[1]
    axes = np.zeros((B, K, 2, 2))
    axes[..., 0, 0] = step
    axes[..., 1, 1] = step
    gs = np.ones((B, K))
    cap = np.broadcast_to(np.asarray(max_stretch, np.float64), (B,))
    if (cap >= _STRETCH_MIN).any() and K > 0:
        q = np.einsum("bi,bi->b", normal, centre - cams.C[ref])
        for j in range(V):
            sel = np.nonzero((slot[:, j] >= 0) & (np.abs(q) > 1e-12) & (cap >= _STRETCH_MIN))[0]
            if len(sel) == 0:
                continue
            H = _homography(cams, j, ref[sel], normal[sel], q[sel])
            u0 = uv0[sel]
            xh = H[:, :, 0] * u0[:, 0, None] + H[:, :, 1] * u0[:, 1, None] + H[:, :, 2]
            zh = np.where(np.abs(xh[:, 2]) < 1e-12, 1e-12, xh[:, 2])
            J = (H[:, :2, :2] - (xh[:, :2] / zh[:, None])[:, :, None] * H[:, 2, None, :2]) / zh[:, None, None]
            lam, W = np.linalg.eigh(np.einsum("nki,nkj->nij", J, J))  # ascending eigenvalues, eigenvectors in columns
            lam = np.maximum(lam, 1e-12)
            gj = np.clip(np.minimum(stretch_px / np.sqrt(lam[:, 0]), np.sqrt(lam[:, 1] / lam[:, 0])), 1.0, cap[sel])
            st = np.nonzero(gj >= _STRETCH_MIN)[0]
            s2, k2 = sel[st], slot[sel[st], j]
            axes[s2, k2, :, 0] = W[st, :, 1] * step
            axes[s2, k2, :, 1] = W[st, :, 0] * (gj[st, None] * step)
            gs[s2, k2] = gj[st]
    uv = uv0[:, None, :] + base[None]
    a_sq = np.empty((B, M), np.float32)
    for r in np.unique(ref):
        sel = np.nonzero(ref == r)[0]
        lv = min(level, len(views[r].pyramid) - 1)
        a_sq[sel] = sample(views[r].pyramid[lv], uv[sel], lv)
    an, std = _normalise(a_sq)
    an_slot = None
    stretched = (slot_view >= 0) & (gs > 1)
    if stretched.any():
        an_slot = np.repeat(an[:, None, :], K, axis=1)
        ii = base / step  # integer grid coordinates (M, 2)
        taps = np.where(stretched, np.maximum(np.ceil(gs * stretch_filter - 1e-6), 1), 1).astype(np.int64)
        for r in np.unique(ref):
            lv = min(level, len(views[r].pyramid) - 1)
            for T in np.unique(taps[(ref == r)[:, None] & stretched]):
                b, k = np.nonzero((taps == T) & (ref == r)[:, None] & stretched)
                tau = ((np.arange(T) + 0.5) / T - 0.5) * stretch_filter  # taps over stretch_filter steps along a2
                ax = axes[b, k]  # (n, 2, 2)
                pos = (uv0[b, None, None, :] + np.einsum("nij,mj->nmi", ax, ii)[:, :, None, :]
                       + tau[None, None, :, None] * ax[:, None, None, :, 1])  # (n, M, T, 2)
                smp = sample(views[r].pyramid[lv], pos.reshape(len(b), M * T, 2), lv).reshape(len(b), M, T).mean(2)
                an_slot[b, k], sd = _normalise(smp)
                np.maximum.at(std, b, sd)  # texture: a stretched grid may hold texture the square one misses
    ray = rays(cams, ref, uv0[:, None, :])[:, 0]
    return RefGrid(C=cams.C[ref], uv0=uv0, ray=ray, axes=axes, an=an, an_slot=an_slot, std=std, stretch=gs.astype(np.float32),
                   slot=slot, slot_view=slot_view)


def ncc_grid(
    views: list[View], cams: Cameras, g: RefGrid, ref: NDArray[np.int64], centre: NDArray[np.float64],
    normal: NDArray[np.float64], which: NDArray[np.bool_], *, mu: int,
) -> NDArray[np.float32]:
    """NCC of B patches (grids ``g``) with every view in ``which`` (B, V) that has a slot in ``g``; NaN where not evaluated.

    The grid points are X_k = C_R + s_k d_k, s_k = n . (c - C_R) / (n . d_k): each grid stays the same pixel
    grid in the reference view whatever the normal (Furukawa & Ponce 2010, Sec. 2.3); they are mapped to
    the other views by the plane's homography.
    """
    bn, slot_view = warp_samples(views, cams, g, ref, centre, normal, which, mu=mu)
    if g.an_slot is None:
        nc = np.einsum("bkm,bm->bk", bn, g.an) / np.float32(mu * mu)
    else:
        nc = np.einsum("bkm,bkm->bk", bn, g.an_slot) / np.float32(mu * mu)
    out = np.full(which.shape, np.nan, np.float32)
    b, k = np.nonzero(slot_view >= 0)
    out[b, slot_view[b, k]] = nc[b, k]
    return out


def view_slots(which: NDArray[np.bool_], ref: NDArray[np.int64]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Compact layout of the views in ``which`` other than the reference: slot (B, V) (-1: none) and slot_view (B, K)."""
    w = which.copy()
    w[np.arange(len(ref)), ref] = False
    slot = np.cumsum(w, axis=1) - 1
    K = int(w.sum(1).max()) if len(w) else 0
    slot_view = np.full((len(w), K), -1, np.int64)
    b, j = np.nonzero(w)
    slot_view[b, slot[b, j]] = j
    return np.where(w, slot, -1), slot_view


def warp_samples(
    views: list[View], cams: Cameras, g: RefGrid, ref: NDArray[np.int64], centre: NDArray[np.float64],
    normal: NDArray[np.float64], which: NDArray[np.bool_], *, mu: int,
) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
    """Normalised (zero mean, unit std) samples of B patches in the views of ``which`` that have a slot in ``g``.

    Returns (B, K, mu^2) samples in the slot layout of ``g`` (NaN where not evaluated or out of the image)
    and slot_view (B, K), the view of each slot (-1: none).

    Each view is sampled at the pyramid level whose pixel matches the footprint of one grid step there
    (the geometric mean of the two grid axes' steps; measured on Spot: accuracy 0.283% vs 0.294% with the
    x axis alone). A pair is skipped where the plane is seen edge-on through the grid's corners
    (|n . d| <= 0.05) or the grid leaves the image. The loop over pairs is compiled
    (:func:`sfm_face.dense.kernels.warp_kernel`; the numpy version it replaced gave the same samples bit for
    bit and took 60% of a 48-image rig run's dense stage).
    """
    B = which.shape[0]
    out = np.full((B, g.slot_view.shape[1], mu * mu), np.nan, np.float32)
    if B == 0 or g.slot_view.shape[1] == 0:
        return out, g.slot_view
    imgs, first, nlev = pyramid_list([v.pyramid for v in views])
    warp_kernel(imgs, first, nlev, np.ascontiguousarray(which), np.ascontiguousarray(g.slot_view), np.ascontiguousarray(g.axes),
                np.ascontiguousarray(g.uv0), np.ascontiguousarray(g.C), np.ascontiguousarray(g.ray), np.ascontiguousarray(ref, np.int64),
                np.ascontiguousarray(centre, np.float64), np.ascontiguousarray(normal, np.float64), cams.A, cams.e, cams.KRA, cams.size,
                mu, out)
    return out, g.slot_view


def ncc_matrix(
    views: list[View], cams: Cameras, ref: NDArray[np.int64], centre: NDArray[np.float64], normal: NDArray[np.float64],
    which: NDArray[np.bool_], *, mu: int, level: int, max_stretch: float | NDArray[np.float64] = 1.0, stretch_px: float = 1.0,
    stretch_filter: float = 1.0,
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """NCC of B patches between their reference view and every view in ``which``.

    Args:
        views, cams: the views.
        ref: (B,) reference views.
        centre: (B, 3).
        normal: (B, 3) unit normals.
        which: (B, V) views to evaluate (the reference is skipped).
        mu: grid side (PMVS wsize).
        level: reference pyramid level.
        max_stretch, stretch_filter: foreshortening-aware grids (:func:`ref_grid`); max_stretch 1: square grids only.
    Returns:
        ncc (B, V) float32, NaN where not evaluated or out of the image, and the std of the
        reference samples (B,) in grey levels (texture measure).
    """
    g = ref_grid(views, cams, ref, centre, normal, which, mu=mu, level=level, max_stretch=max_stretch, stretch_px=stretch_px,
                 stretch_filter=stretch_filter)
    return ncc_grid(views, cams, g, ref, centre, normal, which, mu=mu), g.std


def mean_score(ncc: NDArray[np.float32], S: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Mean NCC over the views in S (B, V); a view that fell out of the image counts as -1."""
    v = np.where(np.isnan(ncc), -1.0, ncc)
    n = S.sum(1)
    return np.where(n > 0, (v * S).sum(1) / np.maximum(n, 1), -1.0)


def tangent_axes(n: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors (B, 3) orthogonal to the unit normals n (B, 3) and to each other."""
    helper = np.where(np.abs(n[:, [0]]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(n, e1)


def optimise(
    views: list[View], cams: Cameras, ref: NDArray[np.int64], centre: NDArray[np.float64], normal: NDArray[np.float64],
    S: NDArray[np.bool_], *, mu: int, level: int, iterations: int, depth_step_px: float, normal_step_deg: float,
    depth_only: int = 0, lm_iterations: int = 0, max_stretch: float | NDArray[np.float64] = 1.0, stretch_px: float = 1.0,
    stretch_filter: float = 1.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Maximise the mean NCC over S of B patches by depth along the reference ray and two normal angles.

    Furukawa & Ponce (2010, Sec. 4.2) minimise g*(p) over the same three parameters with
    conjugate gradients; we use a vectorised coordinate search: per iteration, 3 depths
    (step h_d, 3 candidates; a parabola through them refines the last) then 3 x 3 normal rotations about
    the patch's tangent axes (step h_n), both steps halved per iteration. All B patches are
    evaluated together. The depth step is expressed in pixels of displacement in the other
    views: one reference pixel at ``level`` over the sine of the mean ray angle.

    Args:
        views, cams: the views.
        ref: (B,) reference views.
        centre: (B, 3) initial centres.
        normal: (B, 3) initial unit normals.
        S: (B, V) views the score averages over.
    Returns:
        Optimised centres (B, 3) and normals (B, 3).
    """
    B = len(ref)
    if B == 0:
        return centre, normal
    C = cams.C[ref]
    d0 = centre - C
    t = np.linalg.norm(d0, axis=1)
    d0 = d0 / t[:, None]
    f = cams.K[ref, 0, 0]
    dirs = centre[:, None, :] - cams.C[None]  # (B, V, 3)
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    sin = np.sqrt(np.maximum(0.0, 1 - np.einsum("bi,bvi->bv", d0, dirs) ** 2))
    sin_mean = (sin * S).sum(1) / np.maximum(S.sum(1), 1)
    unit = t * (2.0**level) / f / np.maximum(sin_mean, 0.1)
    hd = depth_step_px * unit
    hn = np.radians(normal_step_deg)
    offs_d = np.array([0.0, -1.0, 1.0])
    grid_n = np.array([(a, b) for a in (0.0, -1.0, 1.0) for b in (0.0, -1.0, 1.0)])

    g = ref_grid(views, cams, ref, centre, normal, S, mu=mu, level=level, max_stretch=max_stretch, stretch_px=stretch_px,
                 stretch_filter=stretch_filter)

    def evaluate(cent: NDArray[np.float64], nor: NDArray[np.float64]) -> NDArray[np.float64]:
        c_ = cent.shape[1]
        rep = np.repeat(np.arange(B), c_)
        gc = g.take(rep)
        Sc = S[rep]
        ncc = ncc_grid(views, cams, gc, ref[rep], cent.reshape(-1, 3), nor.reshape(-1, 3), Sc, mu=mu)
        sc = mean_score(ncc, Sc).reshape(B, c_)
        facing = np.einsum("bci,bci->bc", nor, (C[:, None, :] - cent)) > 0
        return np.where(facing, sc, -np.inf)

    here: NDArray[np.float64] | None = None  # score of the patch where it is (depth t, normal), once evaluated
    for it in range(iterations):
        ts = t[:, None] + hd[:, None] * offs_d[None]
        cent = C[:, None, :] + ts[..., None] * d0[:, None, :]
        if here is None:
            sc = evaluate(cent, np.repeat(normal[:, None, :], len(offs_d), axis=1))
        else:
            # offset 0 is where the patch is (t + 0 h = t, the same centre bit for bit): its score is known
            sc = np.empty((B, len(offs_d)))
            sc[:, 0] = here
            sc[:, 1:] = evaluate(cent[:, 1:], np.repeat(normal[:, None, :], len(offs_d) - 1, axis=1))
        best = np.argmax(sc, axis=1)
        here = sc[np.arange(B), best]
        t = ts[np.arange(B), best]
        if it == iterations - 1:
            # Parabola through (t - h, t, t + h) when the best is the centre of the three.
            mid = best == 0
            y0, ym, yp = sc[:, 0], sc[:, 1], sc[:, 2]
            den = ym - 2 * y0 + yp
            shift = np.where(mid & np.isfinite(den) & (den < -1e-9), 0.5 * (ym - yp) / np.where(den < -1e-9, den, -1), 0.0)
            t = t + np.clip(shift, -0.5, 0.5) * hd
        centre = C + t[:, None] * d0
        if it >= depth_only:
            e1, e2 = tangent_axes(normal)
            ta = np.tan(hn * grid_n)
            nc = normal[:, None, :] + ta[None, :, 0, None] * e1[:, None, :] + ta[None, :, 1, None] * e2[:, None, :]
            nc /= np.linalg.norm(nc, axis=2, keepdims=True)
            sc = evaluate(np.repeat(centre[:, None, :], len(grid_n), axis=1), nc)
            pick = np.argmax(sc, axis=1)
            normal = nc[np.arange(B), pick]
            here = sc[np.arange(B), pick]
            hn = hn * 0.5
        hd = hd * 0.5
    if lm_iterations > 0:
        t, normal = _levenberg(views, cams, g, ref, C, d0, t, normal, S, unit * (2.0**-level), mu=mu, iterations=lm_iterations)
        centre = C + t[:, None] * d0
    return centre, normal


def _residuals(views: list[View], cams: Cameras, g: RefGrid, ref: NDArray[np.int64], centre: NDArray[np.float64],
               normal: NDArray[np.float64], S: NDArray[np.bool_], *, mu: int) -> NDArray[np.float32]:
    """(B, K, mu^2) differences of normalised samples, (b - a) / mu, in the layout of ``view_slots(S, ref)``.

    Their squared sum over a view is 2 (1 - NCC).
    """
    bn, _ = warp_samples(views, cams, g, ref, centre, normal, S, mu=mu)
    bn -= g.ref_samples()  # in place (bn is new): the same float32 operations without two more (B, K, mu^2) arrays
    bn /= np.float32(mu)
    return bn


def _levenberg(
    views: list[View], cams: Cameras, g: RefGrid, ref: NDArray[np.int64], C: NDArray[np.float64], d0: NDArray[np.float64],
    t: NDArray[np.float64], normal: NDArray[np.float64], S: NDArray[np.bool_], unit: NDArray[np.float64], *, mu: int,
    iterations: int,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Levenberg-Marquardt on depth t and two normal angles of B patches at once, forward-difference Jacobians.

    The residuals are the differences of the normalised samples, so the cost is sum over S of 2 (1 - NCC):
    the same optimum as PMVS's mean (1 - NCC). ``unit`` is the depth of one pixel of displacement (B,).
    A view that leaves the image during a step makes that step fail for the patch. Per iteration: one
    evaluation of the three perturbed patches and one of the trial step. The perturbed patches of a patch
    whose last step failed are where they were, so its Jacobian is kept rather than evaluated again
    (the same values: every patch's samples are computed on their own).
    """
    B = len(ref)
    M = mu * mu
    h = np.array([0.1, np.radians(2.0), np.radians(2.0)])  # forward-difference steps: 0.1 px of depth, 2 degrees
    lam = np.full(B, 1e-2)
    r0 = _residuals(views, cams, g, ref, C + t[:, None] * d0, normal, S, mu=mu)
    valid = ~np.isnan(r0).any(2)  # (B, K)
    r0 = np.where(valid[..., None], r0, np.float32(0))
    cost = (r0 * r0).sum((1, 2), dtype=np.float64)
    active = np.ones(B, bool)
    eye = np.eye(3)
    J = np.zeros((B, 3, r0.shape[1] * M), np.float32)
    moved = np.ones(B, bool)  # patches whose Jacobian is out of date
    for _ in range(iterations):
        e1, e2 = tangent_axes(normal)
        rows = np.nonzero(moved)[0]
        if len(rows):
            rep3 = np.repeat(rows, 3)
            tt = t[rows, None] + eye[None, 0] * (h[0] * unit[rows])[:, None]
            nn = (normal[rows, None, :] + np.tan(h[1]) * eye[None, :, 1, None] * e1[rows, None, :]
                  + np.tan(h[2]) * eye[None, :, 2, None] * e2[rows, None, :])
            nn /= np.linalg.norm(nn, axis=2, keepdims=True)
            cent = C[rows, None, :] + tt[..., None] * d0[rows, None, :]
            rk = _residuals(views, cams, g.take(rep3), ref[rep3], cent.reshape(-1, 3), nn.reshape(-1, 3), S[rep3],
                            mu=mu).reshape(len(rows), 3, -1, M)
            rk -= r0[rows, None]  # in place, as the other large arrays here: the same operations, less memory to fill
            rk *= np.where(valid[rows], np.float32(1), np.float32(0))[:, None, :, None]
            np.copyto(rk, np.float32(0), where=~np.isfinite(rk))  # nan_to_num(nan=posinf=neginf=0) in one pass less
            Jr = rk.reshape(len(rows), 3, -1)
            Jr /= h.astype(np.float32)[None, :, None]
            J[rows] = Jr
        H = np.einsum("bkm,blm->bkl", J, J).astype(np.float64)
        grad = np.einsum("bkm,bm->bk", J, r0.reshape(B, -1)).astype(np.float64)
        Hd = H + (lam[:, None, None] * eye[None]) * (np.einsum("bkk->bk", H)[:, :, None] + 1e-9)
        step = -np.linalg.solve(Hd, grad[..., None])[..., 0]
        step[:, 0] = np.clip(step[:, 0], -1.0, 1.0)  # at most one pixel of displacement
        step[:, 1:] = np.clip(step[:, 1:], -0.2, 0.2)  # at most ~11 degrees
        t1 = t + step[:, 0] * unit
        n1 = normal + np.tan(step[:, 1:2]) * e1 + np.tan(step[:, 2:3]) * e2
        n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
        r1 = _residuals(views, cams, g, ref, C + t1[:, None] * d0, n1, S, mu=mu)
        lost = (valid & np.isnan(r1).any(2)).any(1)
        np.nan_to_num(r1, copy=False)
        r1[~valid] = 0
        c1 = (r1 * r1).sum((1, 2), dtype=np.float64)
        facing = np.einsum("bi,bi->b", n1, -t1[:, None] * d0) > 0
        acc = active & ~lost & facing & (c1 < cost)
        moved = acc
        t = np.where(acc, t1, t)
        normal = np.where(acc[:, None], n1, normal)
        r0[acc] = r1[acc]
        cost = np.where(acc, c1, cost)
        lam = np.where(acc, lam * 0.3, lam * 4.0)
        active &= lam < 1e3
        if not active.any():
            break
    return t, normal
