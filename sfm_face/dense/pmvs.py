"""PMVS-style patch densification: seeds, expansion waves and filters (Furukawa & Ponce 2010).

The algorithm's driver, :func:`densify`: seeds from features matched along epipolar lines and from the sparse
model's points, then rounds of expansion waves (candidates in the empty cells next to accepted patches) and the
filters; the reference images (:func:`choose_references`). The patches, the cell grid and the
photo-consistency test they all go through are in :mod:`sfm_face.dense.patches`.

With few views (2-image patches accepted) two priors fill in where two images leave the depth
open (:mod:`sfm_face.dense.holes`, run by :func:`_fill`): holes of the surface get points on a paraboloid
fitted to the patches around them, and the silhouettes give points on their contour generators; after the
final filters, :func:`rescue_removed` brings back removed patches where the surface around them supports them.
"""

from __future__ import annotations

import dataclasses
import logging
import time

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from sfm_face.dense.config import DenseConfig
from sfm_face.dense.holes import accept_filled, contour_patches, fill_candidates
from sfm_face.dense.patches import (
    Grid,
    Patches,
    Stats,
    _margin,
    footprint,
    keep_best_per_cell,
    on_support,
    outside_masks,
    refine,
)
from sfm_face.dense.photo import Cameras, ncc_matrix, project
from sfm_face.dense.views import View
from sfm_face.geometry import frame

logger = logging.getLogger(__name__)


def _raise_best(keys: NDArray[np.int64], scores: NDArray[np.float64], best: NDArray[np.float64]
                ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Per key, the highest-scoring of the (N,) candidates where it beats ``best[key]``; ``best`` is raised in place.

    Returns:
        the keys raised (K,) and the index of each one's winning candidate (K,) (ties: the first candidate).
    """
    o = np.lexsort((-scores, keys))
    u, first = np.unique(keys[o], return_index=True)
    sel = o[first]
    better = scores[sel] > best[u]
    best[u[better]] = scores[sel][better]
    return u[better], sel[better]


def seed_candidates(views: list[View], cams: Cameras, rec_points: NDArray[np.float64], cfg: DenseConfig,
                    grid: Grid) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Seeds from Harris and DoG features matched along epipolar lines (Furukawa & Ponce 2010, Sec. 3).

    For every view i and its ``seed_neighbours`` nearest views j (angle of optical axes), each
    feature of j within ``epipolar_px`` of the epipolar line of a feature of i is triangulated;
    per feature of i the candidate with the best NCC between i and j is kept.

    Returns:
        centres (S, 3), normals (S, 3) facing view i, reference views (S,).
    """
    V = len(views)
    axes = cams.R[:, 2]
    cos = axes @ axes.T
    refs = np.nonzero(grid.reference)[0]
    partners = {int(i): [int(j) for j in np.argsort(-cos[i]) if j != i and cos[i, j] > np.cos(np.radians(80))][: cfg.seed_neighbours]
                for i in refs}
    used = set(partners) | {j for js in partners.values() for j in js}
    feats = [_features(v, cfg) if k in used else np.zeros((0, 2)) for k, v in enumerate(views)]
    depth_rng = _depth_ranges(cams, rec_points, V)
    out_c, out_n, out_r = [], [], []
    for i in refs:
        order = partners[int(i)]
        xi = feats[i]
        if len(xi) == 0:
            continue
        best_c = np.zeros((len(xi), 3))
        best_s = np.full(len(xi), -np.inf)
        for j in order:
            xj = feats[j]
            if len(xj) == 0:
                continue
            F = _fundamental(cams, i, j)
            hi = np.hstack([xi, np.ones((len(xi), 1))])
            hj = np.hstack([xj, np.ones((len(xj), 1))])
            lines = hi @ F.T  # (Ni, 3): epipolar lines in j
            lines /= np.linalg.norm(lines[:, :2], axis=1, keepdims=True)
            ii, jj = [], []
            for a in range(0, len(xi), 512):
                d = np.abs(lines[a : a + 512] @ hj.T)
                r_, c_ = np.nonzero(d < cfg.epipolar_px)
                ii.append(r_ + a)
                jj.append(c_)
            ii_a, jj_a = np.concatenate(ii), np.concatenate(jj)
            if len(ii_a) == 0:
                continue
            X = _triangulate(cams.K[i] @ np.hstack([cams.R[i], cams.t[i][:, None]]),
                             cams.K[j] @ np.hstack([cams.R[j], cams.t[j][:, None]]), xi[ii_a], xj[jj_a])
            fin = np.isfinite(X).all(1)
            ii_a, X = ii_a[fin], X[fin]
            _, zi = project(cams, i, X)
            _, zj = project(cams, j, X)
            lo, hi_ = depth_rng[i]
            ok = (zi > lo) & (zi < hi_) & (zj > 0)
            ii_a, X = ii_a[ok], X[ok]
            if len(ii_a) == 0:
                continue
            n0 = cams.C[i] - X
            n0 /= np.linalg.norm(n0, axis=1, keepdims=True)
            which = np.zeros((len(X), V), bool)
            which[:, j] = True
            ref = np.full(len(X), i, np.int64)
            sc = np.empty(len(X))
            for a in range(0, len(X), 20000):
                ncc, _ = ncc_matrix(views, cams, ref[a : a + 20000], X[a : a + 20000], n0[a : a + 20000], which[a : a + 20000],
                                    mu=cfg.patch_size, level=cfg.level)  # square grids: ranking only (stretching here doubled seed matching on the temple)
                sc[a : a + 20000] = np.nan_to_num(ncc[:, j], nan=-1.0)
            u, sel = _raise_best(ii_a, sc, best_s)  # best candidate per feature of i
            best_c[u] = X[sel]
        good = best_s > cfg.ncc_before
        c = best_c[good]
        n = cams.C[i] - c
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        out_c.append(c)
        out_n.append(n)
        out_r.append(np.full(len(c), i, np.int64))
    if not out_c:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.concatenate(out_c), np.concatenate(out_n), np.concatenate(out_r)


def sweep_candidates(views: list[View], cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig, stats: Stats | None = None) -> tuple[
        NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Seed candidates inside the islands of the masks that no patch covers: a plane sweep over the depths the patches
    around them suggest (a second seeding pass, run by :func:`densify` before the expansion of rounds >= ``island_from_round``).

    With two images of a surface, one of them grazing, expansion enters a region of 20-80 px only when one candidate at
    its border is accepted, and the epipolar seeds find few features on a dark part (a hind leg in shadow): whole islands
    stayed empty from render to render by chance (Spot with nothing given, seed 6: 3287 of the 5011 missed GT points
    seen by two phones never had a candidate near them). Here every ``island_stride``-th cell (in x and y) of a reference
    view i's mask that lies at least ``island_gap_cells`` cells from every occupied cell, in a connected region of at
    least ``island_min_cells`` such cells, with at least ``fill_min_neighbours`` of its ``island_neighbours`` nearest front-most
    patches in i (i in V*) within ``island_radius_cells`` cells, is swept along its ray: depths uniform in inverse depth over those patches' depth
    range in i widened by ``island_depth_pad`` of their median, ``island_step_px`` of displacement apart in each partner j
    (the ``seed_neighbours`` views nearest in optical axis, where ``island_partner_share`` of the patches have j in V*;
    at most ``island_depths``), kept where j could see the point (inside j's mask, not behind its front-most patch).
    The normals tried: the patches' mean and (optionally) i's ray tilted away from j in their epipolar plane by ``island_tilts_deg``
    (where j sees the surface near grazing, NCC holds only near the right normal: on a GT point of Spot's hind leg seen
    by the partner at 82 degrees, 0.84 at the GT normal, 0.52 at the best depth facing i). Per (cell, j) the best
    depth and normal, NCC (stretched grids) above ``ncc_before`` and textured reference samples, is a candidate; the
    usual optimisation and acceptance (:func:`refine`) follow.

    Args:
        views, cams, grid: the views, their cameras and cells (of the patches ``P``); stats: counts ``island_sweep_samples``.
    Returns:
        centres (S, 3), normals (S, 3), reference views (S,).
    """
    out_c, out_n, out_r = [], [], []
    axes = cams.R[:, 2]
    cosax = axes @ axes.T
    st = max(1, int(cfg.island_stride))
    n_eval = 0
    for i in np.nonzero(grid.reference)[0]:
        i = int(i)
        m = grid.mask[i]
        if m is None:
            continue
        sel = np.nonzero(P.vstar[:, i])[0]
        cx, cy, z, ok = grid.cells(cams, i, P.centre[sel])
        front = ok & (z <= grid.depth[i][cy, cx] + _margin(cams, i, P.centre[sel], P.normal[sel], z, cfg))
        sel, z = sel[front], z[front]
        if len(sel) < cfg.fill_min_neighbours:
            continue
        gap = cv2.distanceTransform((grid.count[i] == 0).astype(np.uint8), cv2.DIST_L2, 3)
        cand = m & (gap >= cfg.island_gap_cells)
        if cfg.island_min_cells > 1:  # small holes are the hole filling's
            _, lab, area, _ = cv2.connectedComponentsWithStats(cand.astype(np.uint8), connectivity=8)
            cand &= (area[:, cv2.CC_STAT_AREA] >= cfg.island_min_cells)[lab] & (lab > 0)
        sub = np.zeros_like(cand)
        sub[::st, ::st] = True
        ey, ex = np.nonzero(cand & sub)
        if len(ex) == 0:
            continue
        uv = np.stack([(ex + 0.5) * grid.cs, (ey + 0.5) * grid.cs], axis=1)
        uvp, _ = project(cams, i, P.centre[sel])
        k = min(cfg.island_neighbours, len(sel))
        dist, idx = cKDTree(uvp).query(uv, k=k, distance_upper_bound=cfg.island_radius_cells * grid.cs)
        dist, idx = dist.reshape(len(uv), k), idx.reshape(len(uv), k)
        valid = np.isfinite(dist)
        enough = valid.sum(1) >= cfg.fill_min_neighbours
        uv, idx, valid = uv[enough], np.where(valid, idx, 0)[enough], valid[enough]
        if len(uv) == 0:
            continue
        zn = np.where(valid, z[idx], np.nan)
        zmed = np.nanmedian(zn, axis=1)
        zlo = np.nanmin(zn, axis=1) - cfg.island_depth_pad * zmed
        zhi = np.nanmax(zn, axis=1) + cfg.island_depth_pad * zmed
        zlo = np.maximum(zlo, 0.1 * zmed)  # in front of the camera whatever the pad
        nrm = (P.normal[sel][idx] * valid[..., None]).sum(1)
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        d = np.hstack([uv, np.ones((len(uv), 1))]) @ cams.A[i].T  # world ray directions, unit depth along i's axis
        d = d / (d @ cams.R[i, 2])[:, None]
        # a mean normal that i sees beyond ~84 degrees (neighbours on two sides of an edge) is replaced by i's ray
        back = np.einsum("bi,bi->b", nrm, -d) <= 0.1 * np.linalg.norm(d, axis=1)
        nrm[back] = -d[back] / np.linalg.norm(d[back], axis=1, keepdims=True)
        partners = [int(j) for j in np.argsort(-cosax[i]) if j != i and cosax[i, j] > np.cos(np.radians(80))][: cfg.seed_neighbours]
        ray = d / np.linalg.norm(d, axis=1, keepdims=True)
        share = (P.vstar[sel][idx] & valid[..., None]).sum(1) / valid.sum(1)[:, None]  # (B, V) neighbours that j sees
        for j in partners:
            near_j = share[:, j] >= cfg.island_partner_share  # j sees the surface around the cell
            a_, _ = project(cams, j, cams.C[i] + zlo[:, None] * d)
            b_, _ = project(cams, j, cams.C[i] + zhi[:, None] * d)
            span = np.nan_to_num(np.linalg.norm(b_ - a_, axis=1), nan=0.0, posinf=0.0)
            nd = np.clip(np.ceil(span / cfg.island_step_px).astype(np.int64) + 1, 2, cfg.island_depths)
            owner = np.repeat(np.arange(len(uv)), nd)
            step = np.arange(len(owner)) - np.repeat(np.cumsum(nd) - nd, nd)
            t = step / (nd[owner] - 1.0)
            zz = 1.0 / ((1 - t) / zlo[owner] + t / zhi[owner])  # uniform in inverse depth
            X = cams.C[i] + zz[:, None] * d[owner]
            # Normals: the neighbours' mean, and i's ray tilted away from j in the epipolar plane by `island_tilts_deg`
            # (where j sees the surface near grazing, the NCC holds only near the right normal).
            e = cams.C[j] - cams.C[i]
            axis = np.cross(ray, e)
            axis /= np.maximum(np.linalg.norm(axis, axis=1, keepdims=True), 1e-12)
            away = np.cross(axis, -ray)  # in the epipolar plane, perpendicular to the ray, pointing away from j
            away *= np.where(np.einsum("bi,i->b", away, e) > 0, -1.0, 1.0)[:, None]
            hyps = [nrm] + [np.cos(np.radians(tl)) * -ray + np.sin(np.radians(tl)) * away for tl in cfg.island_tilts_deg]
            # Only depths inside j's mask and not behind j's front-most patch: the ray's part that j can see.
            cxj, cyj, zj, okj = grid.cells(cams, j, X)
            if grid.mask[j] is not None:
                okj &= grid.mask[j][cyj, cxj]
            okj &= zj <= grid.depth[j][cyj, cxj] + cfg.depth_margin_cells * footprint(cams, j, np.maximum(zj, 1e-9), cfg)
            okj &= near_j[owner]
            keep = np.nonzero(okj)[0]
            if len(keep) == 0:
                continue
            best_s = np.full(len(uv), -np.inf)
            best_x = np.zeros((len(uv), 3))
            best_n = np.zeros((len(uv), 3))
            Xk, ow = X[keep], owner[keep]
            which = np.zeros((len(Xk), len(views)), bool)
            which[:, j] = True
            ref = np.full(len(Xk), i, np.int64)
            for h in hyps:
                nk = h[ow]
                sc = np.empty(len(Xk))
                for a in range(0, len(Xk), 20000):
                    sl = slice(a, a + 20000)
                    ncc, std = ncc_matrix(views, cams, ref[sl], Xk[sl], nk[sl], which[sl], mu=cfg.patch_size, level=cfg.level,
                                          max_stretch=cfg.max_stretch, stretch_px=cfg.stretch_px, stretch_filter=cfg.stretch_filter)
                    sc[sl] = np.where(std > cfg.min_texture, np.nan_to_num(ncc[:, j], nan=-1.0), -1.0)
                n_eval += len(Xk)
                u, bi = _raise_best(ow, sc, best_s)
                best_x[u] = Xk[bi]
                best_n[u] = nk[bi]
            good = best_s > cfg.ncc_before
            out_c.append(best_x[good])
            out_n.append(best_n[good])
            out_r.append(np.full(int(good.sum()), i, np.int64))
    if stats is not None:
        stats.counts["island_sweep_samples"] = stats.counts.get("island_sweep_samples", 0) + n_eval
    if not out_c:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.concatenate(out_c), np.concatenate(out_n), np.concatenate(out_r)


def sparse_seed_candidates(cams: Cameras, points: NDArray[np.float64], tracks: list[NDArray[np.int64]],
                           reference: NDArray[np.bool_] | None = None) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Seeds from the sparse model's points: normal towards the mean of the track's cameras, reference the most frontal
    of the track's images among ``reference`` (V,) (all: None); points seen by no reference image are left out."""
    if len(points) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    V = len(cams.C)
    member = np.zeros((len(points), V), bool)
    for k, tr in enumerate(tracks):
        member[k, tr] = True
    dirs = cams.C[None] - points[:, None, :]
    dirs /= np.linalg.norm(dirs, axis=2, keepdims=True)
    n = (dirs * member[..., None]).sum(1)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    if reference is not None:
        member &= reference[None]
    cosang = np.where(member, np.einsum("pi,pvi->pv", n, dirs), -2)
    keep = member.any(1)
    return points[keep], n[keep], np.argmax(cosang[keep], axis=1).astype(np.int64)


def expand_candidates(cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig) -> tuple[
        NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Candidates in the empty cells next to each patch's cell in every view of V*(p) (Sec. 4.1).

    The candidate's centre is where the ray through the empty cell's centre meets p's plane,
    its normal is p's; of the patches next to one empty cell, the one with the best score (mean NCC) lays it
    (``expand_best_parent``: its plane is the surest start; the first in the 4-neighbour order before: Spot with
    nothing given, 7 renders end to end: accuracy90 0.270% -> 0.246%, completeness 90.9% -> 91.7% on average; see
    docs/dense.md "Islands"). Its reference view is the view of the cell, unless that view sees the plane beyond
    ``reference_max_angle_deg``: then the view of V*(p) that sees it most frontally (a grazing reference
    lays the square grid where that view has the least detail; measured on Spot: completeness 80.3% ->
    83.2% with the most frontal view always, but on templeSparseRing that costs 60% more candidates).
    A cell receives candidates at most ``max_cell_trials`` times per round (a candidate that moves off the
    cell during optimisation would otherwise be proposed in every wave: 400 waves on Spot).
    """
    out_c, out_n, out_r, out_p = [], [], [], []
    cos_max = np.cos(np.radians(cfg.max_view_angle_deg))
    for j in np.nonzero(grid.reference)[0]:
        sel = np.nonzero(P.vstar[:, j])[0]
        if len(sel) == 0:
            continue
        cx, cy, _, ok = grid.cells(cams, j, P.centre[sel])
        sel, cx, cy = sel[ok], cx[ok], cy[ok]
        h, w = grid.shape[j]
        nb_p, nb_x, nb_y = [], [], []
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            x2, y2 = cx + dx, cy + dy
            inb = (x2 >= 0) & (x2 < w) & (y2 >= 0) & (y2 < h)
            x2c, y2c = np.clip(x2, 0, w - 1), np.clip(y2, 0, h - 1)
            empty = inb & (grid.count[j][y2c, x2c] == 0)
            if grid.grow[j] is not None:
                empty &= grid.grow[j][y2c, x2c]
            nb_p.append(sel[empty])
            nb_x.append(x2[empty])
            nb_y.append(y2[empty])
        p_, x_, y_ = np.concatenate(nb_p), np.concatenate(nb_x), np.concatenate(nb_y)
        if len(p_) == 0:
            continue
        if cfg.expand_best_parent:  # of the new patches next to a cell, the best-scoring one lays its candidate (stable: ties by order)
            o = np.lexsort((-P.score[p_], y_ * w + x_))
            p_, x_, y_ = p_[o], x_[o], y_[o]
        _, first = np.unique(y_ * w + x_, return_index=True)
        p_, x_, y_ = p_[first], x_[first], y_[first]
        if cfg.max_cell_trials > 0:
            fresh = grid.tried[j][y_, x_] < cfg.max_cell_trials
            p_, x_, y_ = p_[fresh], x_[fresh], y_[fresh]
            grid.tried[j][y_, x_] += 1
        uv = np.stack([(x_ + 0.5) * grid.cs, (y_ + 0.5) * grid.cs, np.ones(len(x_))], axis=1)
        d = (uv @ cams.Kinv[j].T) @ cams.R[j]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        n = P.normal[p_]
        den = np.einsum("bi,bi->b", n, d)
        s = np.einsum("bi,bi->b", n, P.centre[p_] - cams.C[j]) / np.where(np.abs(den) < 1e-9, -1e-9, den)
        ok2 = (den < -cos_max) & (s > 0)
        out_c.append(cams.C[j] + s[ok2, None] * d[ok2])
        out_n.append(n[ok2])
        out_r.append(np.full(int(ok2.sum()), j, np.int64))
        out_p.append(p_[ok2])
    if not out_c:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    c, n, r = np.concatenate(out_c), np.concatenate(out_n), np.concatenate(out_r)
    if cfg.reference_max_angle_deg < 90:
        # A candidate whose cell's view sees its plane beyond reference_max_angle_deg takes, of the parent's V*(p)
        # (views known to see this part of the surface), the view that sees the plane most frontally.
        parent = np.concatenate(out_p)
        score = np.full((len(c), len(grid.count)), -np.inf)
        for j in np.nonzero(grid.reference)[0]:
            to_cam = cams.C[j] - c
            cosang = np.einsum("bi,bi->b", n, to_cam) / np.linalg.norm(to_cam, axis=1)
            _, _, _, inside = grid.cells(cams, j, c)
            score[:, j] = np.where(inside & P.vstar[parent, j], cosang, -np.inf)
        own = np.arange(len(c)), r
        score[own] = np.maximum(score[own], -1.0)  # the cell's view always qualifies
        grazing = score[own] < np.cos(np.radians(cfg.reference_max_angle_deg))
        r = np.where(grazing, np.argmax(score, axis=1), r).astype(np.int64)
    return c, n, r


def filter_patches(cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig, *, two_view: bool,
                   removed: list[Patches] | None = None) -> tuple[Patches, dict[str, int]]:
    """The filters of Furukawa & Ponce (2010, Sec. 4.3) plus small-component removal.

    1. Visibility consistency: p goes when |V*(p)| (score of p) < the summed scores of the
       patches that share a cell with p in a view of V*(p) but lie beyond the depth margin.
    2. Depth-map visibility: views of V*(p) where p is behind the front-most patch of its
       cell are dropped from V*(p); p goes when too few remain.
    3. Neighbourhood: p goes when fewer than ``neighbour_share`` of the patches within three
       cell footprints are n-adjacent (|(c'-c).n| + |(c-c').n'| < 2 footprints).
    4. Connected groups of n-adjacent patches smaller than ``min_component`` go.

    ``removed``, when given, receives the patches the visibility tests (1, 2) removed (for :func:`rescue_removed`).
    """
    info: dict[str, int] = {}
    if len(P) == 0:
        return P, info
    need = 2 if two_view else cfg.min_images
    N = len(P)
    conflict = np.zeros(N)
    nvis = np.zeros(N, np.int64)
    for j in range(len(grid.count)):
        sel = np.nonzero(P.vstar[:, j])[0]
        if len(sel) == 0:
            continue
        cx, cy, z, ok = grid.cells(cams, j, P.centre[sel])
        sel, z = sel[ok], z[ok]
        cell = (cy * grid.shape[j][1] + cx)[ok]
        margin = _margin(cams, j, P.centre[sel], P.normal[sel], z, cfg)
        zmax = z.max() * 2 + 1
        key = cell * zmax + z
        o = np.argsort(key)
        ks, sc_s = key[o], P.score[sel][o]
        csum = np.concatenate([[0.0], np.cumsum(sc_s)])
        lo = np.searchsorted(ks, key - margin, "left")
        hi = np.searchsorted(ks, key + margin, "right")
        g_lo = np.searchsorted(ks, cell * zmax, "left")
        g_hi = np.searchsorted(ks, (cell + 1) * zmax, "left")
        near = csum[hi] - csum[lo]
        total = csum[g_hi] - csum[g_lo]
        conflict[sel] += total - near
        front = ks[np.minimum(g_lo, len(ks) - 1)] - cell * zmax  # smallest depth in the cell
        nvis[sel] += z <= front + margin
    k = P.vstar.sum(1)
    keep = (k * P.score >= conflict) & (nvis >= need)
    info["filter_visibility"] = int((~keep).sum())
    info["filter_visibility_conflict"] = int((k * P.score < conflict).sum())  # of which: outvoted by patches in their cells
    info["filter_visibility_occluded"] = int((nvis < need).sum())  # of which: behind front-most patches in too many views
    if removed is not None:
        removed.append(P.take(~keep))
    P = P.take(keep)
    if len(P) == 0:
        return P, info
    foot = footprint(cams, P.ref, np.linalg.norm(P.centre - cams.C[P.ref], axis=1), cfg)
    tree = cKDTree(P.centre)
    pairs = tree.query_pairs(3 * float(np.median(foot)), output_type="ndarray")
    a, b = pairs[:, 0], pairs[:, 1]
    dv = P.centre[b] - P.centre[a]
    rho = 0.5 * (foot[a] + foot[b])
    adj = (np.abs(np.einsum("ij,ij->i", dv, P.normal[a])) + np.abs(np.einsum("ij,ij->i", dv, P.normal[b]))) < 2 * rho
    n_all = np.bincount(a, minlength=len(P)) + np.bincount(b, minlength=len(P))
    n_adj = np.bincount(a[adj], minlength=len(P)) + np.bincount(b[adj], minlength=len(P))
    share = np.where(P.vstar.sum(1) <= 2, cfg.two_view_neighbour_share, cfg.neighbour_share)
    keep = n_adj >= share * n_all
    info["filter_neighbourhood"] = int((~keep).sum())
    graph = coo_matrix((np.ones(int(adj.sum())), (a[adj], b[adj])), shape=(len(P), len(P)))
    ncomp, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels, minlength=ncomp)
    small = sizes[labels] < cfg.min_component
    info["filter_components"] = int((small & keep).sum())
    return P.take(keep & ~small), info


def densify(views: list[View], points: NDArray[np.float64], tracks: list[NDArray[np.int64]], cfg: DenseConfig,
            *, progress_task: object | None = None) -> tuple[Patches, Stats]:
    """Seeds, then ``rounds`` x (expansion waves + filters). Returns the patches and timings.

    With 2-image patches (``protrusion``), a last expansion beyond the masks follows (:func:`protrude`).
    """
    if cfg.level is None:  # callers resolve it (stage.resolve_level); full resolution otherwise
        cfg = dataclasses.replace(cfg, level=0)
    stats = Stats()
    cams = Cameras.of(views)
    grid = Grid(views, cfg, choose_references(cams, points, cfg.max_references))
    V = len(views)
    two_view = cfg.two_view if cfg.two_view is not None else V <= 4
    if two_view:
        # Stretched grids (2-image patches) make grazing views useful; with >= 3 images they only cost time.
        # Low texture only matters with few views: there the 2-image peak test guards the depth (templeSparseRing:
        # min_texture 0.5 adds 30% candidates on its dark background).
        cfg = dataclasses.replace(cfg, max_view_angle_deg=max(cfg.max_view_angle_deg, cfg.two_view_max_view_angle_deg),
                                  min_texture=min(cfg.min_texture, cfg.two_view_min_texture))
    fill = cfg.fill if cfg.fill is not None else two_view
    pool: list[Patches] | None = [] if (cfg.rescue if cfg.rescue is not None else two_view) else None
    t0 = time.perf_counter()
    c, n, r = seed_candidates(views, cams, points, cfg, grid)
    stats.counts["references"] = int(grid.reference.sum())
    stats.counts["seed_feature_candidates"] = len(r)
    if cfg.use_sparse_points and len(points):
        c2, n2, r2 = sparse_seed_candidates(cams, points, tracks, grid.reference)
        c, n, r = np.concatenate([c, c2]), np.concatenate([n, n2]), np.concatenate([r, r2])
        stats.counts["seed_sparse_candidates"] = len(r2)
    t1 = time.perf_counter()
    P = refine(views, cams, grid, c, n, r, cfg, tau=cfg.ncc_after, two_view=two_view, depth_test=False, stats=stats)
    P = keep_best_per_cell(cams, grid, P)
    grid.rebuild(cams, P)
    stats.counts["seeds"] = len(P)
    stats.seconds["seed_matching"] = t1 - t0
    stats.seconds["seed_optimisation"] = time.perf_counter() - t1
    logger.info("dense: %d seeds from %d candidates in %.2f s", len(P), len(r), time.perf_counter() - t0)
    islands = cfg.island_seeds if cfg.island_seeds is not None else two_view
    for rnd in range(cfg.rounds):
        tr = time.perf_counter()
        tau = cfg.ncc_after - cfg.ncc_relax_per_round * rnd
        if islands and rnd + 1 >= cfg.island_from_round and any(m is not None for m in grid.mask):
            c, n, r = sweep_candidates(views, cams, grid, P, cfg, stats)
            new = keep_best_per_cell(cams, grid, refine(views, cams, grid, c, n, r, cfg, tau=tau, two_view=two_view, depth_test=True,
                                                        stats=stats))
            grid.add(cams, new)
            P = P.concat(new)
            stats.counts["island_candidates"] = stats.counts.get("island_candidates", 0) + len(r)
            stats.counts["island_seeds"] = stats.counts.get("island_seeds", 0) + len(new)
            stats.seconds["island_seeds"] = stats.seconds.get("island_seeds", 0.0) + time.perf_counter() - tr
        frontier = P
        waves, added = 0, 0
        for t in grid.tried:
            t[:] = 0  # each round may try every cell again (its NCC threshold is lower)
        opt0 = stats.optimised
        while len(frontier) and waves < cfg.max_waves and len(P) < cfg.max_patches:
            c, n, r = expand_candidates(cams, grid, frontier, cfg)
            if len(r) == 0:
                break
            new = refine(views, cams, grid, c, n, r, cfg, tau=tau, two_view=two_view, depth_test=True, stats=stats,
                         not_sharp=pool if cfg.rescue_not_sharp else None)
            new = keep_best_per_cell(cams, grid, new)
            grid.add(cams, new)
            P = P.concat(new)
            frontier = new
            added += len(new)
            waves += 1
        if fill and rnd + 1 >= cfg.fill_from_round:
            P = _fill(views, cams, grid, P, cfg, stats=stats)
        te = time.perf_counter()
        P, info = filter_patches(cams, grid, P, cfg, two_view=two_view, removed=pool)
        grid.rebuild(cams, P)
        tf = time.perf_counter()
        stats.rounds.append({"round": rnd + 1, "waves": waves, "added": added, "candidates_optimised": stats.optimised - opt0,
                             "patches": len(P), "expand_seconds": round(te - tr, 3), "filter_seconds": round(tf - te, 3), **info})
        logger.info("dense round %d: %d waves, +%d patches, %d after filters, %.2f s", rnd + 1, waves, added, len(P), tf - tr)
        if progress_task is not None:
            progress_task.advance(1)  # type: ignore[attr-defined]
    if fill and cfg.fill_final:
        tr = time.perf_counter()
        P = _fill(views, cams, grid, P, cfg, stats=stats, contour=cfg.contour)
        P, info = filter_patches(cams, grid, P, cfg, two_view=two_view, removed=pool)
        grid.rebuild(cams, P)
        stats.seconds["fill_final"] = time.perf_counter() - tr
        stats.counts["fill_final_patches"] = len(P)
    if pool:
        tr = time.perf_counter()
        added = 0
        for _ in range(cfg.rescue_passes):
            new = rescue_removed(cams, grid, P, pool, cfg)
            if len(new) == 0:
                break
            grid.add(cams, new)
            P = P.concat(new)
            added += len(new)
        stats.seconds["rescue"] = time.perf_counter() - tr
        stats.counts["rescue_pool"] = sum(len(q) for q in pool)
        stats.counts["rescue_added"] = added
    reach = cfg.protrusion_px > 0 if cfg.protrusion_px is not None else cfg.protrusion_share > 0
    if (cfg.protrusion if cfg.protrusion is not None else two_view) and reach and any(m is not None for m in grid.mask):
        tr = time.perf_counter()
        P = protrude(views, cams, grid, P, cfg, two_view=two_view, stats=stats)
        stats.seconds["protrusion"] = time.perf_counter() - tr
    return P, stats


def find_support(cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig) -> tuple[tuple[NDArray[np.float64], float, float] | None, str]:
    """The plane the subject stands on (a floor, a table), from the patches expansion found beyond the masks.

    Beyond the masks (:func:`protrude`) expansion reaches the parts of the subject the masks left out (horns the
    colour of the wall) and the surface the subject stands on. That surface is a level plane below the subject:
    of the patches outside their reference view's mask whose normal lies within ``zone_floor_tilt_deg`` of the
    cameras' up (:func:`sfm_face.geometry.frame.up_from_cameras`), ``zone_floor_hypotheses`` (seeded) each propose
    their own plane; the one with the most such patches within half the margin (``zone_floor_margin`` times the
    median camera distance) and normals within the tilt of its own is refit to them (least squares) and taken when
    it holds at least ``zone_floor_min_patches`` of them and lies below the median height of the patches inside the
    masks (the subject's middle). A head has no such plane beyond its masks; neither has a subject the masks hold whole.

    Returns:
        ((3,) unit normal up, offset d of n.x = d, margin), or None; and why, in words.
    """
    if len(P) == 0 or all(m is None for m in grid.mask):
        return None, "no floor test: no patches or no masks"
    up, _, _, _ = frame.up_from_cameras(cams.R, frame.FrameConfig())
    outside = outside_masks(cams, grid, P)
    cos_tilt = np.cos(np.radians(cfg.zone_floor_tilt_deg))
    level = outside & (P.normal @ up >= cos_tilt)
    Z = P.take(level)
    distance = float(np.median(np.linalg.norm(P.centre[:, None, :] - cams.C[None], axis=2)))
    margin = cfg.zone_floor_margin * distance
    if len(Z) < cfg.zone_floor_min_patches:
        return None, f"no floor beyond the masks: {len(Z)} level patches outside them (a floor needs {cfg.zone_floor_min_patches})"
    rng = np.random.default_rng(0)
    hyp = np.sort(rng.choice(len(Z), min(cfg.zone_floor_hypotheses, len(Z)), replace=False))
    n_h, d_h = Z.normal[hyp], np.einsum("ki,ki->k", Z.normal[hyp], Z.centre[hyp])
    inl = (np.abs(Z.centre @ n_h.T - d_h) <= 0.5 * margin) & (Z.normal @ n_h.T >= cos_tilt)  # (M, K)
    best = int(np.argmax(inl.sum(0)))
    pts = Z.centre[inl[:, best]]
    mu = pts.mean(0)
    normal = np.linalg.svd(pts - mu, full_matrices=False)[2][2]
    normal = normal * (1.0 if normal @ up >= 0 else -1.0)
    offset = float(normal @ mu)
    count = int((np.abs(Z.centre @ normal - offset) <= 0.5 * margin).sum())
    middle = float(np.median(P.centre[~outside] @ normal)) if (~outside).any() else float(np.median(P.centre @ normal))
    if count < cfg.zone_floor_min_patches or np.degrees(np.arccos(min(1.0, float(normal @ up)))) > cfg.zone_floor_tilt_deg:
        return None, f"no floor beyond the masks: the best level plane holds {count} patches (a floor needs {cfg.zone_floor_min_patches})"
    if offset >= middle:
        return None, "no floor beyond the masks: the best level plane is not below the subject"
    return (normal, offset, margin), f"floor beyond the masks: {count} patches, {100 * (middle - offset) / distance:.1f}% of the camera distance below the subject's middle"


def rescue_removed(cams: Cameras, grid: Grid, P: Patches, pool: list[Patches], cfg: DenseConfig) -> Patches:
    """Patches the visibility filter removed that the final surface supports, where it left their cell empty.

    With two images of a surface, one of them grazing, patches of that surface fall into one cell of the grazing
    view at depths farther apart than the depth margin: they outvote or occlude each other and the visibility
    filter removes both the wrong and the right ones (Spot, 4 phones: about half of the removed patches lie within
    0.3% of the diagonal from the GT surface, and near 1261 of the 6119 GT points missed). A removed patch comes
    back when its cell in its reference view holds no patch after the final filters and at least ``rescue_neighbours``
    of the final patches within three cell footprints lie around it, ``rescue_share`` of them n-adjacent to it
    (``|(c'-c).n| + |(c-c').n'| < 2`` footprints, as the neighbourhood filter, and normals within ``rescue_normal_deg``:
    a wrong patch floats off the surface or turns away from it). One per cell, the best score first
    (:func:`keep_best_per_cell`).

    Args:
        cams: the cameras; grid: the cells of the final patches ``P`` (rebuilt); pool: removed patches, per filter run.
    Returns:
        The patches to add (not yet in the grid).
    """
    Q = pool[0]
    for q in pool[1:]:
        Q = Q.concat(q)
    if len(Q) == 0 or len(P) < cfg.rescue_neighbours:
        return Patches.empty(len(grid.count))
    empty = np.zeros(len(Q), bool)
    for j in np.unique(Q.ref):
        sel = np.nonzero(Q.ref == j)[0]
        cx, cy, _, ok = grid.cells(cams, int(j), Q.centre[sel])
        empty[sel] = ok & (grid.count[int(j)][cy, cx] == 0)
    Q = Q.take(empty)
    if len(Q) == 0:
        return Q
    return keep_best_per_cell(cams, grid, Q.take(supported(cams, P, Q, cfg)))


def supported(cams: Cameras, P: Patches, Q: Patches, cfg: DenseConfig) -> NDArray[np.bool_]:
    """(M,) whether the surface of the patches ``P`` supports each patch of ``Q``: at least ``rescue_neighbours`` of ``P``
    within ``rescue_radius_cells`` footprints, ``rescue_share`` of them n-adjacent with normals within ``rescue_normal_deg``."""
    if len(Q) == 0 or len(P) < cfg.rescue_neighbours:
        return np.zeros(len(Q), bool)
    foot = footprint(cams, Q.ref, np.linalg.norm(Q.centre - cams.C[Q.ref], axis=1), cfg)
    k = min(4 * cfg.rescue_neighbours, len(P))
    dist, idx = cKDTree(P.centre).query(Q.centre, k=k)
    dist, idx = dist.reshape(len(Q), k), idx.reshape(len(Q), k)
    near = dist <= cfg.rescue_radius_cells * foot[:, None]
    dv = P.centre[idx] - Q.centre[:, None, :]  # (M, k, 3)
    adj = (np.abs(np.einsum("mki,mi->mk", dv, Q.normal)) + np.abs(np.einsum("mki,mki->mk", dv, P.normal[idx]))) < 2 * foot[:, None]
    adj &= np.einsum("mi,mki->mk", Q.normal, P.normal[idx]) > np.cos(np.radians(cfg.rescue_normal_deg))
    n_near = near.sum(1)
    return (n_near >= cfg.rescue_neighbours) & ((near & adj).sum(1) >= cfg.rescue_share * n_near)


def touching(cams: Cameras, P: Patches, Q: Patches, cfg: DenseConfig) -> NDArray[np.bool_]:
    """(M,) whether each patch of ``Q`` continues the surface of ``P``: the nearest patch of ``P`` lies within
    ``protrusion_gap_cells`` footprints and is n-adjacent to it (``|(c'-c).n| + |(c-c').n'| < 2`` footprints)."""
    if len(Q) == 0 or len(P) == 0:
        return np.zeros(len(Q), bool)
    foot = footprint(cams, Q.ref, np.linalg.norm(Q.centre - cams.C[Q.ref], axis=1), cfg)
    dist, idx = cKDTree(P.centre).query(Q.centre, k=1)
    dv = P.centre[idx] - Q.centre
    adj = (np.abs(np.einsum("mi,mi->m", dv, Q.normal)) + np.abs(np.einsum("mi,mi->m", dv, P.normal[idx]))) < 2 * foot
    return adj & (dist <= cfg.protrusion_gap_cells * foot)


def protrusion_reach_cells(grid: Grid, cfg: DenseConfig) -> list[int]:
    """How far (cells) the protrusion may go beyond each view's grown mask: ``protrusion_px`` when it is set, else
    ``protrusion_share`` of the subject's size there, the square root of the mask's area (so the reach follows the
    image's resolution and the subject's distance, as the parts a mask leaves out do). One radius per view; 0 where
    the view has no mask or an empty one."""
    if cfg.protrusion_px is not None:
        fixed = int(np.ceil(cfg.protrusion_px / grid.cs))
        return [0 if m is None else fixed for m in grid.zone]
    return [0 if m is None else int(np.ceil(cfg.protrusion_share * np.sqrt(np.count_nonzero(m)))) for m in grid.zone]  # area in cells


def protrude(views: list[View], cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig, *, two_view: bool,
             stats: Stats) -> Patches:
    """Expansion beyond the masks after the final filters, kept where the surface supports it (``protrusion_px``).

    The masks leave out thin parts of the subject coloured like the background behind them (Spot's horns against the
    barn's planks: no view's GrabCut keeps them, so no view brings them back). Here, once the cloud is final,
    expansion waves (:func:`expand_candidates`, the last round's alpha1, ``min_images`` unless ``protrusion_two_view``)
    propose only cells beyond the grown masks, up to :func:`protrusion_reach_cells` (``protrusion_share`` of the subject's
    size in each view, or ``protrusion_px``), and V(p) may reach as far. A new patch is kept when it continues the surface
    already there (:func:`touching`): a horn grows out of the head, while the background seen past the outline,
    matched at a depth off the subject, is not n-adjacent to it (Spot seed 0: without this test 1059 of the cloud's
    points beyond the masks more than 2% of the diagonal off the GT surface, 96.2% on the subject). What does
    continue the surface beyond the masks without being the subject is the floor at its feet: once the patches
    beyond the masks hold one (:func:`find_support`), those on it go, and so do the later waves' (``grid.support``,
    :func:`patches.on_support`). Accepted patches support the next wave; the cloud inside the masks is left as it was.

    Returns:
        P with the new patches (also added to ``grid``).
    """
    radii = protrusion_reach_cells(grid, cfg)
    zone = [m if m is None else cv2.dilate(m.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) > 0
            for m, r in zip(grid.zone, radii, strict=True)]
    ring = [z if z is None or m is None else z & ~m for z, m in zip(zone, grid.zone, strict=True)]
    if all(z is None for z in ring):
        return P
    max_waves = cfg.protrusion_waves if cfg.protrusion_waves is not None else int(np.ceil(2.5 * max(radii)))
    old_zone, old_grow = grid.zone, grid.grow
    grid.zone, grid.grow = zone, ring
    for t in grid.tried:
        t[:] = 0
    tau = cfg.ncc_after - cfg.ncc_relax_per_round * (cfg.rounds - 1)
    frontier, added, waves, start = P, 0, 0, len(P)
    try:
        while len(frontier) and waves < max_waves:
            c, n, r_ = expand_candidates(cams, grid, frontier, cfg)
            if len(r_) == 0:
                break
            new = keep_best_per_cell(cams, grid, refine(views, cams, grid, c, n, r_, cfg, tau=tau, two_view=two_view and cfg.protrusion_two_view,
                                                        depth_test=True, stats=stats))
            new = new.take(touching(cams, P, new, cfg))
            if len(new) == 0:
                break
            grid.add(cams, new)
            P = P.concat(new)
            frontier = new
            added += len(new)
            waves += 1
            if grid.support is None and cfg.zone_floor_margin > 0:
                grid.support, why = find_support(cams, grid, P, cfg)
                if grid.support is not None:
                    logger.info("dense: protrusion wave %d: %s", waves, why)
                    floor = on_support(cams, grid, P)
                    floor[:start] = False  # the cloud inside the masks stays as it was
                    stats.counts["support_rejected"] = int(floor.sum())
                    added -= int(floor.sum())
                    P, frontier = P.take(~floor), frontier.take(~on_support(cams, grid, frontier))
                    grid.rebuild(cams, P)
    finally:
        grid.zone, grid.grow = old_zone, old_grow
    stats.counts["protrusion_added"] = added
    stats.counts["protrusion_waves"] = waves
    return P


def _fill(views: list[View], cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig, *, stats: Stats, contour: bool = False) -> Patches:
    """``fill_passes`` passes of hole filling (:func:`fill_candidates`, :func:`accept_filled`), after contour-generator
    patches (:func:`contour_patches`) when ``contour``; returns P with the new patches."""
    tr = time.perf_counter()
    if contour:
        new = keep_best_per_cell(cams, grid, contour_patches(views, cams, grid, P, cfg, stats))
        stats.counts["contour_added"] = stats.counts.get("contour_added", 0) + len(new)
        grid.add(cams, new)
        P = P.concat(new)
    for _ in range(cfg.fill_passes):
        c, n, r = fill_candidates(cams, grid, P, cfg)
        new = keep_best_per_cell(cams, grid, accept_filled(views, cams, grid, c, n, r, cfg, stats=stats))
        stats.counts["fill_candidates"] = stats.counts.get("fill_candidates", 0) + len(r)
        stats.counts["fill_added"] = stats.counts.get("fill_added", 0) + len(new)
        if len(new) == 0:
            break
        grid.add(cams, new)
        P = P.concat(new)
    stats.seconds["fill"] = stats.seconds.get("fill", 0.0) + time.perf_counter() - tr
    return P


def _features(view: View, cfg: DenseConfig) -> NDArray[np.float64]:
    """Harris corners and DoG blobs of a view, COLMAP pixel coordinates (N, 2), inside its mask.

    As PMVS2 does, only the ``seed_per_block`` strongest of each detector are kept per block of
    ``seed_block_px`` pixels (Furukawa & Ponce 2010, Sec. 3: 32 x 32 blocks, 4 features): the
    seeds spread over the image and the epipolar bands stay short (measured: this makes seed
    matching on templeSparseRing fast enough; expansion fills in between seeds).
    """
    grey = view.pyramid[0].astype(np.uint8)
    mask = None if view.mask is None else view.mask.astype(np.uint8) * 255
    pts = []
    if cfg.harris_features > 0:
        h = cv2.goodFeaturesToTrack(grey, cfg.harris_features, 0.001, 3, mask=mask, useHarrisDetector=True, k=0.04)
        if h is not None:
            pts.append(_per_block(h.reshape(-1, 2).astype(np.float64), None, view.width, cfg))
    if cfg.dog_features > 0:
        kps = cv2.SIFT_create(nfeatures=cfg.dog_features, contrastThreshold=0.02).detect(grey, mask)
        if kps:
            pts.append(_per_block(np.array([k.pt for k in kps], np.float64), np.array([k.response for k in kps]), view.width, cfg))
    if not pts:
        return np.zeros((0, 2))
    return np.concatenate(pts) + 0.5


def _per_block(xy: NDArray[np.float64], strength: NDArray[np.float64] | None, width: int, cfg: DenseConfig) -> NDArray[np.float64]:
    """The ``seed_per_block`` strongest points per block (``strength`` None: already strongest first)."""
    if cfg.seed_per_block <= 0 or len(xy) == 0:
        return xy
    order = np.arange(len(xy)) if strength is None else np.argsort(-strength, kind="stable")
    xy = xy[order]
    nbx = width // cfg.seed_block_px + 1
    block = (xy[:, 1] // cfg.seed_block_px).astype(np.int64) * nbx + (xy[:, 0] // cfg.seed_block_px).astype(np.int64)
    o = np.argsort(block, kind="stable")
    b = block[o]
    start = np.searchsorted(b, b, "left")
    rank = np.arange(len(b)) - start
    return xy[np.sort(o[rank < cfg.seed_per_block])]


def _axes_focus(cams: Cameras) -> NDArray[np.float64]:
    """(3,) least-squares meeting point of the optical axes: sum (I - a a^T) (x - C) = 0."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for j in range(len(cams.C)):
        a = cams.R[j, 2]
        M = np.eye(3) - np.outer(a, a)
        A += M
        b += M @ cams.C[j]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def choose_references(cams: Cameras, points: NDArray[np.float64], k: int) -> NDArray[np.bool_]:
    """(V,) the views that serve as reference images: all of them when ``k`` <= 0 or >= V, else ``k`` spread evenly
    over the directions the scene is seen from.

    PMVS2 reconstructs patches in its target images and uses the other images for photo-consistency only; CMVS
    picks them so that each part of the scene keeps enough views. Here the directions from the scene's centre (the
    median of the sparse points, else where the optical axes meet) to the cameras are sampled farthest-point first,
    from the most central one: in rig mode (phones x instants around a turning head) that takes the ends of each
    phone's arc of instants first, then their middles. Every view still enters V(p) and V*(p).
    """
    V = len(cams.C)
    out = np.ones(V, bool)
    if k <= 0 or k >= V:
        return out
    centre = np.median(points, axis=0) if len(points) >= 10 else _axes_focus(cams)
    d = cams.C - centre
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    chosen = [int(np.argmax(d @ d.mean(0)))]
    near = d @ d[chosen[0]]  # cosine to the nearest chosen direction
    for _ in range(k - 1):
        j = int(np.argmin(near))
        chosen.append(j)
        near = np.maximum(near, d @ d[j])
    out[:] = False
    out[chosen] = True
    return out


def _depth_ranges(cams: Cameras, points: NDArray[np.float64], V: int) -> list[tuple[float, float]]:
    """Seed depth range per view: the sparse points' 1-99% depths widened, else around where the optical axes meet."""
    focus = _axes_focus(cams)
    out = []
    for j in range(V):
        z = np.zeros(0)
        if len(points) >= 10:
            _, z = project(cams, j, points)
            z = z[z > 0]
        if len(z) >= 10:
            lo, hi = np.quantile(z, [0.01, 0.99])
            out.append((0.7 * lo, 1.4 * hi))
        else:
            _, zf = project(cams, j, focus[None])
            out.append((0.5 * float(zf[0]), 2.0 * float(zf[0])) if zf[0] > 0 else (1e-6, np.inf))
    return out


def _fundamental(cams: Cameras, i: int, j: int) -> NDArray[np.float64]:
    """F with x_j^T F x_i = 0 (pixel coordinates)."""
    R = cams.R[j] @ cams.R[i].T
    t = cams.t[j] - R @ cams.t[i]
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return cams.Kinv[j].T @ tx @ R @ cams.Kinv[i]


def _triangulate(P1: NDArray[np.float64], P2: NDArray[np.float64], x1: NDArray[np.float64], x2: NDArray[np.float64]) -> NDArray[np.float64]:
    """Linear triangulation of N correspondences (Hartley & Zisserman 2004, Sec. 12.2, inhomogeneous form) -> (N, 3).

    The four DLT equations A [X; 1] = 0 are solved in least squares for X through the 3 x 3 normal
    equations (one batched solve; an SVD per point was the bottleneck of seed matching).
    """
    A = np.stack([x1[:, 0, None] * P1[2] - P1[0], x1[:, 1, None] * P1[2] - P1[1],
                  x2[:, 0, None] * P2[2] - P2[0], x2[:, 1, None] * P2[2] - P2[1]], axis=1)
    M, b = A[:, :, :3], -A[:, :, 3]
    MtM = np.einsum("nki,nkj->nij", M, M)
    rhs = np.einsum("nki,nk->ni", M, b)
    c0, c1, c2 = MtM[:, :, 0], MtM[:, :, 1], MtM[:, :, 2]
    adj = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=1)  # rows of the adjugate (symmetric MtM)
    det = np.einsum("ni,ni->n", c0, adj[:, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.einsum("nij,nj->ni", adj, rhs) / det[:, None]  # NaN / inf when degenerate: dropped by the depth test
