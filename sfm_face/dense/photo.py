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

    @staticmethod
    def of(views: list[View]) -> Cameras:
        K = np.stack([v.K for v in views])
        return Cameras(
            K=K, Kinv=np.linalg.inv(K), R=np.stack([v.R for v in views]), t=np.stack([v.t for v in views]),
            C=np.stack([v.center for v in views]), size=np.array([[v.width, v.height] for v in views], np.float64),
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
    h = np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], axis=-1)
    d_cam = np.einsum("bij,bmj->bmi", cams.Kinv[ref], h)
    d = np.einsum("bji,bmj->bmi", cams.R[ref], d_cam)  # R^T d_cam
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


@dataclass(frozen=True, kw_only=True)
class RefGrid:
    """What stays fixed while a patch moves along its reference ray and turns: rays and reference samples."""

    C: NDArray[np.float64]  # (B, 3) reference camera centres
    rays: NDArray[np.float32]  # (B, M, 3) unit world rays through the grid pixels
    an: NDArray[np.float32]  # (B, M) normalised reference samples (zero mean, unit std)
    std: NDArray[np.float32]  # (B,) std of the reference samples, grey levels


def ref_grid(views: list[View], cams: Cameras, ref: NDArray[np.int64], centre: NDArray[np.float64], *, mu: int, level: int) -> RefGrid:
    """Rays and reference samples of B patches whose centres project to the same reference pixel."""
    x = np.einsum("bij,bj->bi", cams.R[ref], centre) + cams.t[ref]
    uv0 = x[:, :2] / x[:, 2:3]
    uv0 = np.einsum("bij,bj->bi", cams.K[ref][:, :2, :2], uv0) + cams.K[ref][:, :2, 2]
    uv = uv0[:, None, :] + grid_offsets(mu, level)[None]
    d = rays(cams, ref, uv).astype(np.float32)
    a = np.empty((len(ref), mu * mu), np.float32)
    for r in np.unique(ref):
        sel = np.nonzero(ref == r)[0]
        lv = min(level, len(views[r].pyramid) - 1)
        a[sel] = sample(views[r].pyramid[lv], uv[sel], lv)
    an, std = _normalise(a)
    return RefGrid(C=cams.C[ref], rays=d, an=an, std=std)


def ncc_grid(
    views: list[View], cams: Cameras, g: RefGrid, ref: NDArray[np.int64], centre: NDArray[np.float64],
    normal: NDArray[np.float64], which: NDArray[np.bool_], *, mu: int,
) -> NDArray[np.float32]:
    """NCC of B patches (grid ``g``) with every view in ``which`` (B, V); NaN where not evaluated.

    The grid points are X_k = C_R + s_k d_k, s_k = n . (c - C_R) / (n . d_k): the grid stays a
    regular pixel grid in the reference view whatever the normal (Furukawa & Ponce 2010, Sec. 2.3).
    """
    B, V = which.shape
    num = np.einsum("bi,bi->b", normal, centre - g.C).astype(np.float32)
    den = np.einsum("bi,bmi->bm", normal.astype(np.float32), g.rays)
    ok = (np.abs(den) > 0.05).all(1)
    s = num[:, None] / np.where(np.abs(den) < 1e-6, np.float32(1e-6), den)
    X = g.C.astype(np.float32)[:, None, :] + s[..., None] * g.rays
    out = np.full((B, V), np.nan, np.float32)
    c0 = (mu // 2) * mu + mu // 2
    for j in range(V):
        sel = np.nonzero(which[:, j] & (ref != j) & ok)[0]
        if len(sel) == 0:
            continue
        xc = X[sel] @ cams.R[j].T.astype(np.float32) + cams.t[j].astype(np.float32)
        z = xc[..., 2]
        zs = np.where(np.abs(z) < 1e-9, np.float32(1e-9), z)
        K = cams.K[j]
        u = xc[..., 0] / zs * np.float32(K[0, 0]) + np.float32(K[0, 2])
        v = xc[..., 1] / zs * np.float32(K[1, 1]) + np.float32(K[1, 2])
        w, h = cams.size[j]
        inside = (z > 0).all(1) & (u.min(1) >= 0.5) & (u.max(1) <= w - 0.5) & (v.min(1) >= 0.5) & (v.max(1) <= h - 0.5)
        # Footprint of one grid step in view j picks its pyramid level (Furukawa & Ponce 2010, Sec. 2.3).
        foot = np.hypot(u[:, c0 + 1] - u[:, c0 - 1], v[:, c0 + 1] - v[:, c0 - 1]) / 2
        lvl = np.clip(np.round(np.log2(np.maximum(foot, 1e-6))), 0, len(views[j].pyramid) - 1).astype(int)
        for L in np.unique(lvl[inside]):
            s2 = np.nonzero(inside & (lvl == L))[0]
            sc = np.float32(1.0 / 2.0**L)
            mx, my = u[s2] * sc - np.float32(0.5), v[s2] * sc - np.float32(0.5)
            b = _remap(views[j].pyramid[L], mx, my)
            bn, _ = _normalise(b)
            out[sel[s2], j] = (g.an[sel[s2]] * bn).mean(axis=1)
    return out


def _remap(img: NDArray[np.float32], mx: NDArray[np.float32], my: NDArray[np.float32]) -> NDArray[np.float32]:
    if mx.shape[0] <= _REMAP_ROWS:
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.concatenate([
        cv2.remap(img, mx[a : a + _REMAP_ROWS], my[a : a + _REMAP_ROWS], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        for a in range(0, mx.shape[0], _REMAP_ROWS)
    ])


def ncc_matrix(
    views: list[View], cams: Cameras, ref: NDArray[np.int64], centre: NDArray[np.float64], normal: NDArray[np.float64],
    which: NDArray[np.bool_], *, mu: int, level: int,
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
    Returns:
        ncc (B, V) float32, NaN where not evaluated or out of the image, and the std of the
        reference samples (B,) in grey levels (texture measure).
    """
    g = ref_grid(views, cams, ref, centre, mu=mu, level=level)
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

    g = ref_grid(views, cams, ref, centre, mu=mu, level=level)

    def evaluate(cent: NDArray[np.float64], nor: NDArray[np.float64]) -> NDArray[np.float64]:
        c_ = cent.shape[1]
        rep = np.repeat(np.arange(B), c_)
        gc = RefGrid(C=g.C[rep], rays=g.rays[rep], an=g.an[rep], std=g.std[rep])
        Sc = S[rep]
        ncc = ncc_grid(views, cams, gc, ref[rep], cent.reshape(-1, 3), nor.reshape(-1, 3), Sc, mu=mu)
        sc = mean_score(ncc, Sc).reshape(B, c_)
        facing = np.einsum("bci,bci->bc", nor, (C[:, None, :] - cent)) > 0
        return np.where(facing, sc, -np.inf)

    for it in range(iterations):
        ts = t[:, None] + hd[:, None] * offs_d[None]
        cent = C[:, None, :] + ts[..., None] * d0[:, None, :]
        sc = evaluate(cent, np.repeat(normal[:, None, :], len(offs_d), axis=1))
        best = np.argmax(sc, axis=1)
        t = ts[np.arange(B), best]
        if it == iterations - 1:
            # Parabola through (t - h, t, t + h) when the best is the centre of the three.
            mid = best == 0
            y0, ym, yp = sc[:, 0], sc[:, 1], sc[:, 2]
            den = ym - 2 * y0 + yp
            shift = np.where(mid & np.isfinite(den) & (den < -1e-9), 0.5 * (ym - yp) / np.where(den < -1e-9, den, -1), 0.0)
            t = t + np.clip(shift, -0.5, 0.5) * hd
        centre = C + t[:, None] * d0
        e1, e2 = tangent_axes(normal)
        ta = np.tan(hn * grid_n)
        nc = normal[:, None, :] + ta[None, :, 0, None] * e1[:, None, :] + ta[None, :, 1, None] * e2[:, None, :]
        nc /= np.linalg.norm(nc, axis=2, keepdims=True)
        sc = evaluate(np.repeat(centre[:, None, :], len(grid_n), axis=1), nc)
        normal = nc[np.arange(B), np.argmax(sc, axis=1)]
        hd = hd * 0.5
        hn = hn * 0.5
    return centre, normal
