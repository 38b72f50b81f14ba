"""PMVS-style patch densification: seeds, expansion waves and filters (Furukawa & Ponce 2010).

State is a set of N patches held in arrays (centre, normal, reference view, V* as an (N, V)
boolean matrix, score = mean NCC over V* minus the reference). Every step works on all the
patches of a wave at once: candidate generation, the photo-consistency tests and the
optimisation of :mod:`sfm_face.dense.photo` are vectorised; Python loops run over views,
pyramid levels, waves and rounds only.

With few views (2-image patches accepted) two priors fill in where two images leave the depth
open: holes of the surface get points on a paraboloid fitted to the patches around them, kept
where the images do not contradict it (:func:`fill_candidates`, :func:`accept_filled`; where the
only other views see it edge-on, inside the refined silhouettes), and the silhouettes give points
on their contour generators (:func:`contour_patches`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from sfm_face.dense.config import DenseConfig
from sfm_face.dense.photo import Cameras, mean_score, ncc_matrix, optimise, project, tangent_axes
from sfm_face.dense.views import View

logger = logging.getLogger(__name__)


@dataclass(kw_only=True)
class Patches:
    """N oriented patches (Furukawa & Ponce 2010, Sec. 2.1)."""

    centre: NDArray[np.float64]  # (N, 3) world frame
    normal: NDArray[np.float64]  # (N, 3) unit, towards the reference camera
    ref: NDArray[np.int64]  # (N,) reference view R(p)
    vstar: NDArray[np.bool_]  # (N, V) photo-consistent views V*(p), reference included
    score: NDArray[np.float64]  # (N,) mean NCC over V*(p) without the reference; 0 for contour-generator patches (no NCC)

    @staticmethod
    def empty(num_views: int) -> Patches:
        return Patches(centre=np.zeros((0, 3)), normal=np.zeros((0, 3)), ref=np.zeros(0, np.int64),
                       vstar=np.zeros((0, num_views), bool), score=np.zeros(0))

    def __len__(self) -> int:
        return len(self.ref)

    def take(self, idx: NDArray[np.int64] | NDArray[np.bool_]) -> Patches:
        return Patches(centre=self.centre[idx], normal=self.normal[idx], ref=self.ref[idx], vstar=self.vstar[idx], score=self.score[idx])

    def concat(self, other: Patches) -> Patches:
        return Patches(
            centre=np.concatenate([self.centre, other.centre]), normal=np.concatenate([self.normal, other.normal]),
            ref=np.concatenate([self.ref, other.ref]), vstar=np.concatenate([self.vstar, other.vstar]),
            score=np.concatenate([self.score, other.score]),
        )


@dataclass(kw_only=True)
class Stats:
    """Timings and counts of one densification."""

    seconds: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    rounds: list[dict[str, float]] = field(default_factory=list)
    optimised: int = 0  # candidate patches optimised in total
    optimise_seconds: float = 0.0


class Grid:
    """Cells of beta1 x beta1 pixels (at `level`) in every view: occupancy and front-most depth.

    ``reference`` (V,) marks the views whose empty cells receive candidates (seeds, expansion, hole filling) and
    which serve as patches' reference images (PMVS2's target images, :func:`choose_references`); every view
    takes part in V(p), V*(p), the depth tests and the filters.
    """

    def __init__(self, views: list[View], cfg: DenseConfig, reference: NDArray[np.bool_] | None = None) -> None:
        self.reference = np.ones(len(views), bool) if reference is None else np.asarray(reference, bool)
        self.cs = cfg.cell_size * (2.0**cfg.level)  # cell side in full-resolution pixels
        self.shape = [(int(np.ceil(v.height / self.cs)), int(np.ceil(v.width / self.cs))) for v in views]
        self.count = [np.zeros(s, np.int32) for s in self.shape]
        self.tried = [np.zeros(s, np.int32) for s in self.shape]  # expansion candidates proposed in each cell (PMVS2 m_counts)
        self.depth = [np.full(s, np.inf) for s in self.shape]
        self.mask = []
        self._outlines: dict[int, tuple[cKDTree | None, NDArray[np.float64], NDArray[np.float64]]] = {}
        for v in views:
            if v.mask is None:
                self.mask.append(None)
            else:
                h, w = self.shape[len(self.mask)]
                m = cv2.resize(v.mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0
                self.mask.append(m)

    def outline(self, views: list[View], j: int, cfg: DenseConfig) -> tuple[cKDTree | None, NDArray[np.float64], NDArray[np.float64]]:
        """View j's refined silhouette (:func:`silhouette_edges`, computed once): KD-tree, points (M, 2), inward normals (M, 2)."""
        if j not in self._outlines:
            e, nrm = silhouette_edges(views[j], cfg)
            self._outlines[j] = (cKDTree(e) if len(e) else None, e, nrm)
        return self._outlines[j]

    def cells(self, cams: Cameras, j: int, X: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
        uv, z = project(cams, j, X)
        h, w = self.shape[j]
        cx = np.floor(uv[:, 0] / self.cs).astype(np.int64)
        cy = np.floor(uv[:, 1] / self.cs).astype(np.int64)
        ok = (z > 0) & (cx >= 0) & (cx < w) & (cy >= 0) & (cy < h)
        return np.clip(cx, 0, w - 1), np.clip(cy, 0, h - 1), z, ok

    def add(self, cams: Cameras, P: Patches) -> None:
        for j in range(len(self.count)):
            sel = np.nonzero(P.vstar[:, j])[0]
            if len(sel) == 0:
                continue
            cx, cy, z, ok = self.cells(cams, j, P.centre[sel])
            np.add.at(self.count[j], (cy[ok], cx[ok]), 1)
            np.minimum.at(self.depth[j], (cy[ok], cx[ok]), z[ok])

    def rebuild(self, cams: Cameras, P: Patches) -> None:
        for j in range(len(self.count)):
            self.count[j][:] = 0
            self.depth[j][:] = np.inf
        self.add(cams, P)


def footprint(cams: Cameras, j: NDArray[np.int64] | int, depth: NDArray[np.float64], cfg: DenseConfig) -> NDArray[np.float64]:
    """World size of one cell at ``depth`` in view j."""
    return depth * cfg.cell_size * (2.0**cfg.level) / cams.K[j, 0, 0]


def _margin(cams: Cameras, j: int, centre: NDArray[np.float64], normal: NDArray[np.float64], z: NDArray[np.float64],
            cfg: DenseConfig) -> NDArray[np.float64]:
    """Depth margin of the depth tests in view j: ``depth_margin_cells`` footprints plus the depth extent of the
    patch's plane over one cell, footprint x tan(angle between normal and view ray), the angle capped at ``slope_margin_max_deg``.

    Without the second term, patches of one surface seen obliquely in view j fall into the same cell at depths
    farther apart than the margin and outvote each other (measured on templeSparseRing, round 1: 27k of 67k new
    patches removed as conflicting).
    """
    if cfg.slope_margin_max_deg <= 0:
        return cfg.depth_margin_cells * footprint(cams, j, z, cfg)
    to_cam = cams.C[j] - centre
    cos = np.abs(np.einsum("bi,bi->b", normal, to_cam)) / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-12)
    tan = np.sqrt(np.maximum(1 - cos**2, 0)) / np.maximum(cos, np.cos(np.radians(cfg.slope_margin_max_deg)))
    return (cfg.depth_margin_cells + tan) * footprint(cams, j, z, cfg)


def visible(views: list[View], cams: Cameras, grid: Grid, centre: NDArray[np.float64], normal: NDArray[np.float64],
            cfg: DenseConfig, *, depth_test: bool) -> NDArray[np.bool_]:
    """V(p): views where each of B patches is in the image, in the mask, faces the camera and (optionally) is not occluded.

    Returns:
        (B, V) bool.
    """
    B, V = len(centre), len(views)
    out = np.zeros((B, V), bool)
    cos_max = np.cos(np.radians(cfg.max_view_angle_deg))
    for j in range(V):
        to_cam = cams.C[j] - centre
        dist = np.linalg.norm(to_cam, axis=1)
        facing = np.einsum("bi,bi->b", normal, to_cam) > cos_max * dist
        cx, cy, z, ok = grid.cells(cams, j, centre)
        ok &= facing
        if grid.mask[j] is not None:
            ok &= grid.mask[j][cy, cx]
        if depth_test:
            d = grid.depth[j][cy, cx]
            ok &= ~(z > d + _margin(cams, j, centre, normal, z, cfg))
        out[:, j] = ok
    return out


def _stretch_cap(vis: NDArray[np.bool_], cfg: DenseConfig) -> NDArray[np.float64]:
    """Per patch, the cap of its grids' stretch (photo.ref_grid): ``max_stretch`` where V(p) holds at most
    ``stretch_max_images`` images (reference included), else 1 (square grids)."""
    return np.where(vis.sum(1) <= cfg.stretch_max_images, cfg.max_stretch, 1.0)


def _sharp_along_depth(views: list[View], cams: Cameras, ref: NDArray[np.int64], centre: NDArray[np.float64],
                       normal: NDArray[np.float64], Vs: NDArray[np.bool_], best: NDArray[np.float64], vis: NDArray[np.bool_],
                       cfg: DenseConfig) -> NDArray[np.bool_]:
    """Whether the NCC of B two-image patches with their one other view (in ``Vs``, NCC ``best``) drops by at least
    ``two_view_sharp_drop`` when the patch moves along its reference ray by ``two_view_sharp_px`` pixels (at `level`)
    of displacement in that view, either way.

    A geometric check instead of a high NCC alone: on low texture, or texture running along the epipolar line, a
    wrong depth matches about as well as the right one and the peak is flat (measured on Spot: the 2-image tail
    0.19% of the diagonal with this test at NCC > 0.7 and a drop of 0.2, 0.35% with NCC > 0.88 alone).
    """
    B = len(ref)
    other = np.argmax(Vs, axis=1)  # the one view of Vs
    d0 = centre - cams.C[ref]
    t = np.linalg.norm(d0, axis=1)
    d0 /= t[:, None]
    dj = centre - cams.C[other]
    dj /= np.linalg.norm(dj, axis=1, keepdims=True)
    sin = np.sqrt(np.maximum(1 - np.einsum("bi,bi->b", d0, dj) ** 2, 1e-4))
    step = cfg.two_view_sharp_px * t * (2.0**cfg.level) / cams.K[ref, 0, 0] / sin
    which = np.zeros_like(Vs)
    which[np.arange(B), other] = True
    off = np.full(B, -1.0)
    for sg in (-1.0, 1.0):
        ncc, _ = ncc_matrix(views, cams, ref, centre + sg * step[:, None] * d0, normal, which, mu=cfg.patch_size, level=cfg.level,
                            max_stretch=_stretch_cap(vis, cfg), stretch_px=cfg.stretch_px, stretch_filter=cfg.stretch_filter)
        off = np.maximum(off, np.nan_to_num(ncc[np.arange(B), other], nan=-1.0))
    need = np.full(B, cfg.two_view_sharp_drop)
    if cfg.two_view_sharp_rel > 0:  # a near-perfect match may peak broadly (smooth texture): 1 - NCC rises by this factor
        need = np.minimum(need, cfg.two_view_sharp_rel * (1 - best))
    return best - off > need


def refine(views: list[View], cams: Cameras, grid: Grid, centre: NDArray[np.float64], normal: NDArray[np.float64],
           ref: NDArray[np.int64], cfg: DenseConfig, *, tau: float, two_view: bool, depth_test: bool, stats: Stats) -> Patches:
    """Test, optimise and accept candidate patches (Furukawa & Ponce 2010, Sec. 4.1-4.2), in batches.

    A candidate keeps the views of V(p) with NCC > ncc_before, is optimised over them, and is
    accepted when at least ``min_images`` views (reference included) have NCC > tau after
    optimisation; with ``two_view`` also when one other view has NCC > tau and > ``two_view_ncc`` and
    that NCC peaks sharply along the reference ray (:func:`_sharp_along_depth`).
    """
    V = len(views)
    out = Patches.empty(V)
    need = 2 if two_view else cfg.min_images
    for a in range(0, len(ref), cfg.batch):
        c, n, r = centre[a : a + cfg.batch], normal[a : a + cfg.batch], ref[a : a + cfg.batch]
        vis = best_views(cams, visible(views, cams, grid, c, n, cfg, depth_test=depth_test), r, c, n, cfg.max_views)
        inref = vis[np.arange(len(r)), r]
        ncc0, std = ncc_matrix(views, cams, r, c, n, vis, mu=cfg.patch_size, level=cfg.level,
                             max_stretch=_stretch_cap(vis, cfg), stretch_px=cfg.stretch_px, stretch_filter=cfg.stretch_filter)
        S = vis & (np.nan_to_num(ncc0, nan=-1.0) > cfg.ncc_before)
        S[np.arange(len(r)), r] = False
        if cfg.max_optimise_views > 0 and S.sum(1).max(initial=0) > cfg.max_optimise_views:
            # Optimise over the best views only (the cost grows with |S|); V* is decided over all of V(p) after.
            order = np.argsort(-np.where(S, np.nan_to_num(ncc0, nan=-1.0), -np.inf), axis=1, kind="stable")
            top = np.zeros_like(S)
            np.put_along_axis(top, order[:, : cfg.max_optimise_views], True, axis=1)
            S &= top
        keep = inref & (std > cfg.min_texture) & (S.sum(1) + 1 >= need)
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            continue
        t0 = time.perf_counter()
        c2, n2 = optimise(views, cams, r[idx], c[idx], n[idx], S[idx], mu=cfg.patch_size, level=cfg.level,
                          iterations=cfg.optimise_iterations, depth_step_px=cfg.depth_step_px, normal_step_deg=cfg.normal_step_deg,
                          depth_only=cfg.depth_only_iterations, lm_iterations=cfg.lm_iterations,
                          max_stretch=_stretch_cap(vis[idx], cfg), stretch_px=cfg.stretch_px, stretch_filter=cfg.stretch_filter)
        stats.optimise_seconds += time.perf_counter() - t0
        stats.optimised += len(idx)
        r2 = r[idx]
        vis2 = best_views(cams, visible(views, cams, grid, c2, n2, cfg, depth_test=depth_test), r2, c2, n2, cfg.max_views)
        ncc1, _ = ncc_matrix(views, cams, r2, c2, n2, vis2, mu=cfg.patch_size, level=cfg.level,
                             max_stretch=_stretch_cap(vis2, cfg), stretch_px=cfg.stretch_px, stretch_filter=cfg.stretch_filter)
        v1 = np.nan_to_num(ncc1, nan=-1.0)
        Vs = vis2 & (v1 > tau)
        Vs[np.arange(len(r2)), r2] = False
        k = Vs.sum(1)
        ok = vis2[np.arange(len(r2)), r2] & (k + 1 >= cfg.min_images)
        if two_view:
            best = (v1 * Vs).max(1)
            two = np.nonzero(vis2[np.arange(len(r2)), r2] & (k == 1) & (best > cfg.two_view_ncc))[0]
            if cfg.two_view_sharp_drop > 0 and len(two):
                sharp = _sharp_along_depth(views, cams, r2[two], c2[two], n2[two], Vs[two], best[two], vis2[two], cfg)
                stats.counts["two_view_not_sharp"] = stats.counts.get("two_view_not_sharp", 0) + int((~sharp).sum())
                two = two[sharp]
            ok[two] = True
        sc = mean_score(ncc1, Vs)
        Vs[np.arange(len(r2)), r2] = True
        good = np.nonzero(ok)[0]
        out = out.concat(Patches(centre=c2[good], normal=n2[good], ref=r2[good], vstar=Vs[good], score=sc[good]))
    return out


def keep_best_per_cell(cams: Cameras, grid: Grid, P: Patches) -> Patches:
    """One patch per reference cell: the best-scoring one."""
    if len(P) == 0:
        return P
    key = np.zeros(len(P), np.int64)
    for j in np.unique(P.ref):
        sel = np.nonzero(P.ref == j)[0]
        cx, cy, _, _ = grid.cells(cams, int(j), P.centre[sel])
        key[sel] = (j * 10_000_000) + cy * grid.shape[j][1] + cx
    order = np.lexsort((-P.score, key))
    _, first = np.unique(key[order], return_index=True)
    return P.take(order[first])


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
            # Best candidate per feature of i.
            o = np.lexsort((-sc, ii_a))
            u, first = np.unique(ii_a[o], return_index=True)
            sel = o[first]
            better = sc[sel] > best_s[u]
            best_s[u[better]] = sc[sel][better]
            best_c[u[better]] = X[sel][better]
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
    its normal is p's. Its reference view is the view of the cell, unless that view sees the plane beyond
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
            if grid.mask[j] is not None:
                empty &= grid.mask[j][y2c, x2c]
            nb_p.append(sel[empty])
            nb_x.append(x2[empty])
            nb_y.append(y2[empty])
        p_, x_, y_ = np.concatenate(nb_p), np.concatenate(nb_x), np.concatenate(nb_y)
        if len(p_) == 0:
            continue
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


def filter_patches(cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig, *, two_view: bool) -> tuple[Patches, dict[str, int]]:
    """The filters of Furukawa & Ponce (2010, Sec. 4.3) plus small-component removal.

    1. Visibility consistency: p goes when |V*(p)| (score of p) < the summed scores of the
       patches that share a cell with p in a view of V*(p) but lie beyond the depth margin.
    2. Depth-map visibility: views of V*(p) where p is behind the front-most patch of its
       cell are dropped from V*(p); p goes when too few remain.
    3. Neighbourhood: p goes when fewer than ``neighbour_share`` of the patches within three
       cell footprints are n-adjacent (|(c'-c).n| + |(c-c').n'| < 2 footprints).
    4. Connected groups of n-adjacent patches smaller than ``min_component`` go.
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
    """Seeds, then ``rounds`` x (expansion waves + filters). Returns the patches and timings."""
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
    for rnd in range(cfg.rounds):
        tr = time.perf_counter()
        tau = cfg.ncc_after - cfg.ncc_relax_per_round * rnd
        frontier = P
        waves, added = 0, 0
        for t in grid.tried:
            t[:] = 0  # each round may try every cell again (its NCC threshold is lower)
        opt0 = stats.optimised
        while len(frontier) and waves < cfg.max_waves and len(P) < cfg.max_patches:
            c, n, r = expand_candidates(cams, grid, frontier, cfg)
            if len(r) == 0:
                break
            new = refine(views, cams, grid, c, n, r, cfg, tau=tau, two_view=two_view, depth_test=True, stats=stats)
            new = keep_best_per_cell(cams, grid, new)
            grid.add(cams, new)
            P = P.concat(new)
            frontier = new
            added += len(new)
            waves += 1
        if fill and rnd + 1 >= cfg.fill_from_round:
            P = _fill(views, cams, grid, P, cfg, stats=stats)
        te = time.perf_counter()
        P, info = filter_patches(cams, grid, P, cfg, two_view=two_view)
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
        P, info = filter_patches(cams, grid, P, cfg, two_view=two_view)
        grid.rebuild(cams, P)
        stats.seconds["fill_final"] = time.perf_counter() - tr
        stats.counts["fill_final_patches"] = len(P)
    return P, stats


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


def best_views(cams: Cameras, vis: NDArray[np.bool_], ref: NDArray[np.int64], centre: NDArray[np.float64],
               normal: NDArray[np.float64], k: int) -> NDArray[np.bool_]:
    """``vis`` (B, V) cut to the reference and the ``k`` views that see each patch most frontally (``k`` <= 0: all).

    With tens of images of every point (rig mode) a patch needs a few good views, not all: the most frontal see its
    texture at the highest resolution and least foreshortened.
    """
    B = len(ref)
    if k <= 0 or B == 0 or vis.sum(1).max() <= k + 1:
        return vis
    cosv = _view_cosines(cams, centre, normal)
    score = np.where(vis, cosv, -np.inf)
    score[np.arange(B), ref] = -np.inf
    order = np.argsort(-score, axis=1, kind="stable")[:, :k]
    out = np.zeros_like(vis)
    np.put_along_axis(out, order, True, axis=1)
    out &= vis
    out[np.arange(B), ref] = vis[np.arange(B), ref]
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


def _quadric_through(C: NDArray[np.float64], d: NDArray[np.float64], Q: NDArray[np.float64], w: NDArray[np.float64],
                     ridge: float = 1e-6, *, tangent_gap: NDArray[np.float64] | None = None,
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Where B rays C + s d meet the quadric height fields fitted to B neighbourhoods of K points each.

    Each neighbourhood Q (B, K, 3) with weights w (B, K) (0: absent) gets a local frame: centroid m, normal n0 the
    least-principal axis (turned towards C), tangents e1, e2; the heights h = (q - m).n0 are fitted in weighted
    least squares by h = c0 + c1 a + c2 b + c3 a^2 + c4 a b + c5 b^2 over the tangent coordinates (a, b)
    (the osculating paraboloid of a smooth surface). The ray gives h(s) - q(a(s), b(s)) = 0, a quadratic in s;
    the root nearest the ray's crossing of the tangent plane is taken. With ``tangent_gap`` (B,) the ray is one
    that grazes the surface (a silhouette's ray, tangent to it at the contour generator): the point taken is where
    the ray comes closest to the height field along n0, the vertex of that quadratic (where its two roots meet), and
    that closest approach |h(s) - q| must stay below ``tangent_gap``.

    Returns:
        points (B, 3), unit normals (B, 3) (the height field's gradient, towards C), the rms residual of the
        fit (B,) in world units and ok (B,): a real root in front of C and a well-posed fit.
    """
    nk = np.maximum(w.sum(1), 1e-12)
    m = np.einsum("bk,bki->bi", w, Q) / nk[:, None]
    D = Q - m[:, None, :]
    cov = np.einsum("bk,bki,bkj->bij", w, D, D) / nk[:, None, None]
    _, vec = np.linalg.eigh(cov)
    n0 = vec[:, :, 0]
    n0 = np.where((np.einsum("bi,bi->b", n0, C - m) < 0)[:, None], -n0, n0)
    e1, e2 = tangent_axes(n0)
    a, b, h = np.einsum("bki,bi->bk", D, e1), np.einsum("bki,bi->bk", D, e2), np.einsum("bki,bi->bk", D, n0)
    sc = np.sqrt(np.maximum(np.einsum("bk,bk->b", w, a * a + b * b) / nk, 1e-24))  # conditioning: unit-rms tangent coordinates
    a, b = a / sc[:, None], b / sc[:, None]
    A = np.stack([np.ones_like(a), a, b, a * a, a * b, b * b], axis=2)
    M = np.einsum("bk,bki,bkj->bij", w, A, A) + ridge * np.eye(6)[None]
    coef = np.linalg.solve(M, np.einsum("bk,bki,bk->bi", w, A, h)[..., None])[..., 0]
    res = np.einsum("bki,bi->bk", A, coef) - h
    rms = np.sqrt(np.einsum("bk,bk->b", w, res * res) / nk)
    # Ray in the local frame: a(s) = a0 + s a1 (scaled), b(s) = b0 + s b1, h(s) = h0 + s h1.
    r0 = C - m
    a0, a1 = np.einsum("bi,bi->b", r0, e1) / sc, np.einsum("bi,bi->b", d, e1) / sc
    b0, b1 = np.einsum("bi,bi->b", r0, e2) / sc, np.einsum("bi,bi->b", d, e2) / sc
    h0, h1 = np.einsum("bi,bi->b", r0, n0), np.einsum("bi,bi->b", d, n0)
    c0, c1, c2, c3, c4, c5 = coef.T
    # f(s) = h(s) - q(a(s), b(s)) = al s^2 + be s + ga
    al = -(c3 * a1 * a1 + c4 * a1 * b1 + c5 * b1 * b1)
    be = h1 - (c1 * a1 + c2 * b1 + 2 * c3 * a0 * a1 + c4 * (a0 * b1 + a1 * b0) + 2 * c5 * b0 * b1)
    ga = h0 - (c0 + c1 * a0 + c2 * b0 + c3 * a0 * a0 + c4 * a0 * b0 + c5 * b0 * b0)
    sp = -h0 / np.where(np.abs(h1) < 1e-12, -1e-12, h1)  # crossing of the tangent plane
    disc = be * be - 4 * al * ga
    sq = np.sqrt(np.maximum(disc, 0))
    lin = np.abs(al) < 1e-12 * np.maximum(np.abs(be), 1e-30)
    with np.errstate(divide="ignore", invalid="ignore"):
        s1 = np.where(lin, -ga / be, (-be + sq) / (2 * al))
        s2 = np.where(lin, -ga / be, (-be - sq) / (2 * al))
    s = np.where(np.abs(s1 - sp) < np.abs(s2 - sp), s1, s2)
    ok = np.isfinite(s) & (s > 0) & (lin | (disc >= 0))
    if tangent_gap is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = -be / (2 * al)
        gap = np.abs((al * s + be) * s + ga)
        ok = ~lin & np.isfinite(s) & (s > 0) & (gap < tangent_gap)
    s = np.where(ok, s, 0.0)
    X = C + s[:, None] * d
    ax, bx = a0 + s * a1, b0 + s * b1
    qa, qb = c1 + 2 * c3 * ax + c4 * bx, c2 + c4 * ax + 2 * c5 * bx
    n = n0 - (qa / sc)[:, None] * e1 - (qb / sc)[:, None] * e2
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return X, n, rms, ok


def fill_candidates(cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Candidates for the empty cells of every view that lie inside a hole of the accepted surface.

    A smoothness prior where photo-consistency leaves the depth open (low texture or a grazing view seen by
    two images: the NCC is high over a range of depths and the peak test rejects it, or no depth matches well).
    The local fit is that of moving least squares surfaces (Alexa et al., "Computing and rendering point set
    surfaces", TVCG 2003: a reference plane, then a polynomial height field over it). An empty cell (in the mask) of view j
    is a candidate when at least ``fill_min_neighbours`` of the ``fill_neighbours`` patches nearest to it in
    j (patches with j in V*, front-most in their cells) project within ``fill_radius_cells`` cells and they
    surround it (the mean of the unit directions from the cell to them is shorter than ``fill_surround``:
    interpolation rather than extrapolation; a straight edge gives 2/pi = 0.64, so 0.75 also grows the surface's
    edges by a cell per pass where the images agree). The candidate is where the ray through the
    cell centre meets the paraboloid fitted to those neighbours (:func:`_quadric_through`), with its normal;
    the fit's rms residual must stay below ``fill_rms_cells`` cell footprints (one smooth surface, not a leg
    in front of the body). Returns centres (B, 3), normals (B, 3), reference views (B,) = j.
    """
    out_c, out_n, out_r = [], [], []
    K = cfg.fill_neighbours
    rad = cfg.fill_radius_cells * grid.cs
    for j in np.nonzero(grid.reference)[0]:
        sel = np.nonzero(P.vstar[:, j])[0]
        if len(sel) < cfg.fill_min_neighbours:
            continue
        cx, cy, z, ok = grid.cells(cams, j, P.centre[sel])
        front = z <= grid.depth[j][cy, cx] + _margin(cams, j, P.centre[sel], P.normal[sel], z, cfg)
        sel = sel[ok & front]
        if len(sel) < cfg.fill_min_neighbours:
            continue
        uvp, _ = project(cams, j, P.centre[sel])
        empty = grid.count[j] == 0
        if grid.mask[j] is not None:
            empty &= grid.mask[j]
        ey, ex = np.nonzero(empty)
        uv = np.stack([(ex + 0.5) * grid.cs, (ey + 0.5) * grid.cs], axis=1)
        dist, idx = cKDTree(uvp).query(uv, k=K, distance_upper_bound=rad)
        valid = np.isfinite(dist)
        enough = valid.sum(1) >= cfg.fill_min_neighbours
        uv, dist, idx, valid = uv[enough], dist[enough], idx[enough], valid[enough]
        if len(uv) == 0:
            continue
        idx = np.where(valid, idx, 0)
        dirs = uvp[idx] - uv[:, None, :]
        dirs /= np.maximum(np.linalg.norm(dirs, axis=2, keepdims=True), 1e-9)
        resultant = np.linalg.norm((dirs * valid[..., None]).sum(1), axis=1) / valid.sum(1)
        inside = resultant < cfg.fill_surround
        uv, idx, valid = uv[inside], idx[inside], valid[inside]
        if len(uv) == 0:
            continue
        d = np.hstack([uv, np.ones((len(uv), 1))]) @ cams.A[j].T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        Cj = np.broadcast_to(cams.C[j], d.shape)
        X, n, rms, okq = _quadric_through(Cj, d, P.centre[sel][idx], valid.astype(np.float64))
        _, zx = project(cams, j, X)
        foot = footprint(cams, j, np.maximum(zx, 1e-9), cfg)
        good = okq & (rms < cfg.fill_rms_cells * foot) & (np.einsum("bi,bi->b", n, cams.C[j] - X) > 0)
        out_c.append(X[good])
        out_n.append(n[good])
        out_r.append(np.full(int(good.sum()), j, np.int64))
    if not out_c:
        return np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64)
    return np.concatenate(out_c), np.concatenate(out_n), np.concatenate(out_r)


def _view_cosines(cams: Cameras, X: NDArray[np.float64], n: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, V) cosine of the angle between each point's normal (B, 3) and its direction to each camera."""
    return np.stack([np.einsum("bi,bi->b", n, C - X) / np.linalg.norm(C - X, axis=1) for C in cams.C], axis=1)


def _inside_outlines(views: list[View], cams: Cameras, grid: Grid, X: NDArray[np.float64], cfg: DenseConfig) -> NDArray[np.bool_]:
    """Whether points (B, 3) lie inside every view's refined silhouette (:func:`silhouette_edges`) within
    ``fill_grazing_outline_px``: a sub-pixel visual-hull test (the masks are grown, their cells 2 px wide)."""
    ok = np.ones(len(X), bool)
    for j in range(len(views)):
        tree, e, nrm = grid.outline(views, j, cfg)
        if tree is None:
            continue
        uv, z = project(cams, j, X)
        dist, i = tree.query(uv, k=1, distance_upper_bound=cfg.contour_search_px)
        near = np.isfinite(dist) & (z > 0)
        i = np.where(near, i, 0)
        sd = np.einsum("bi,bi->b", uv - e[i], nrm[i])  # > 0 inside the subject
        ok &= ~near | (sd >= -cfg.fill_grazing_outline_px)
    return ok


def _inside_hull(cams: Cameras, grid: Grid, X: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Whether points (B, 3) project inside the mask of every view (with a mask) whose image holds them: the visual hull.

    Measured on Spot: 2-5% of the hole candidates fail it, with a p90 error of 2-3.5% of the diagonal (0.6-1.2% for the others).
    """
    ok = np.ones(len(X), bool)
    for j in range(len(grid.count)):
        if grid.mask[j] is not None:
            cx, cy, _, inimg = grid.cells(cams, j, X)
            ok &= ~inimg | grid.mask[j][cy, cx]
    return ok


def accept_filled(views: list[View], cams: Cameras, grid: Grid, centre: NDArray[np.float64], normal: NDArray[np.float64],
                  ref: NDArray[np.int64], cfg: DenseConfig, *, stats: Stats | None = None) -> Patches:
    """Hole candidates (:func:`fill_candidates`) kept where the images do not contradict the interpolated surface.

    Not optimised (photo-consistency does not fix their depth there; the neighbours do): a candidate is kept when
    its reference is in V(p), it lies inside the visual hull (:func:`_inside_hull`), its reference samples are
    textured (``fill_min_texture``) and at least one other view of V(p) matches with NCC > ``fill_ncc``; V* holds
    those views. ``stats`` (optional) counts the rejections.

    Grazing views (``fill_grazing_deg``): where the only other views that see the candidate (in the image and the
    mask, in front, not occluded) see it beyond ``fill_grazing_deg`` from its normal, no NCC can judge it (the band
    of a few pixels inside a grazing view's silhouette, between the last photo-consistent patch and the contour
    generator). Such a candidate is kept without a match when no other view contradicts it and it lies inside
    every view's refined silhouette within ``fill_grazing_outline_px`` (:func:`_inside_outlines`; the masks are
    grown and their cells 2 px wide, and 87% of the waived points more than 0.6% off the surface on Spot
    lay outside the surface). V* = reference + the grazing views; score 0 (PLY confidence 0, like contour patches).
    """
    V = len(views)
    out = Patches.empty(V)
    counts = stats.counts if stats is not None else {}
    for a in range(0, len(ref), cfg.batch):
        c, n, r = centre[a : a + cfg.batch], normal[a : a + cfg.batch], ref[a : a + cfg.batch]
        ar = np.arange(len(r))
        grazing_on = cfg.fill_grazing_deg < 90.0
        if grazing_on:  # V(p) is the views that see it at all, less those beyond max_view_angle_deg
            cosv = _view_cosines(cams, c, n)
            seen = visible(views, cams, grid, c, n, dataclasses.replace(cfg, max_view_angle_deg=89.99), depth_test=True)
            vis = seen & (cosv > np.cos(np.radians(cfg.max_view_angle_deg)))
        else:
            vis = visible(views, cams, grid, c, n, cfg, depth_test=True)
        ncc, std = ncc_matrix(views, cams, r, c, n, vis, mu=cfg.patch_size, level=cfg.level, max_stretch=_stretch_cap(vis, cfg),
                              stretch_px=cfg.stretch_px, stretch_filter=cfg.stretch_filter)
        v = np.nan_to_num(ncc, nan=-1.0)
        Vs = vis & (v > cfg.fill_ncc)
        Vs[ar, r] = False
        hull = _inside_hull(cams, grid, c)
        textured = std > cfg.fill_min_texture
        matched = Vs.sum(1) >= 1
        waived = np.zeros(len(r), bool)
        if grazing_on:
            seen[ar, r] = False
            grazing = seen & (cosv < np.cos(np.radians(cfg.fill_grazing_deg)))
            contradicted = seen & ~grazing & ~(v > cfg.fill_ncc)
            waived = ~matched & grazing.any(1) & ~contradicted.any(1)
            if cfg.fill_grazing_outline_px >= 0 and waived.any():
                waived &= _inside_outlines(views, cams, grid, c, cfg)
            Vs |= grazing & waived[:, None]
        ok = vis[ar, r] & hull & textured & (matched | waived)
        counts["fill_waived"] = counts.get("fill_waived", 0) + int((ok & waived).sum())
        for key, bad in (("fill_not_visible", ~vis[ar, r]), ("fill_outside_hull", vis[ar, r] & ~hull),
                         ("fill_untextured", vis[ar, r] & hull & ~textured), ("fill_no_match", vis[ar, r] & hull & textured & ~ok)):
            counts[key] = counts.get(key, 0) + int(bad.sum())
        sc = np.where(waived, 0.0, mean_score(ncc, Vs))
        Vs[ar, r] = True
        good = np.nonzero(ok)[0]
        out = out.concat(Patches(centre=c[good], normal=n[good], ref=r[good], vstar=Vs[good], score=sc[good]))
    return out


def silhouette_edges(view: View, cfg: DenseConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The subject's occluding contour in a view, refined from its mask onto the image edge.

    Masks are grown beyond the subject (a segmentation's safety margin; the benchmark's by 3 px), so their
    boundary is not the silhouette. From each boundary pixel of the mask the colour profile is sampled inwards
    along the mask's normal (the gradient of its smoothed distance transform) up to ``contour_search_px`` in
    quarter-pixel steps; the silhouette is the strongest colour step (subject against background). Offsets that
    differ by more than ``contour_consistency_px`` from the median of the 9 nearest boundary pixels' are dropped
    (a texture edge of the subject, not the outline; measured on Spot: median error 0.3 px, 80-90% within 1 px).

    Returns:
        points (M, 2) COLMAP pixel coordinates on the silhouette and (M, 2) unit normals pointing into the subject.
    """
    if view.mask is None:
        return np.zeros((0, 2)), np.zeros((0, 2))
    m = view.mask.astype(np.uint8)
    dm = cv2.distanceTransform(m, cv2.DIST_L2, 5)
    gy, gx = np.gradient(cv2.GaussianBlur(dm, (0, 0), 1.5))
    h, w = m.shape
    by, bx = np.nonzero((m > 0) & (dm <= 1.0))
    inner = (bx > 2) & (bx < w - 3) & (by > 2) & (by < h - 3)  # the image border is not a silhouette
    by, bx = by[inner], bx[inner]
    nrm = np.stack([gx[by, bx], gy[by, bx]], axis=1)
    norm = np.linalg.norm(nrm, axis=1)
    keep = norm > 1e-3
    by, bx, nrm = by[keep], bx[keep], nrm[keep] / norm[keep, None]
    if len(bx) < 9:
        return np.zeros((0, 2)), np.zeros((0, 2))
    col = cv2.GaussianBlur(view.rgb.astype(np.float32), (0, 0), 0.7)
    offs = np.arange(0.0, cfg.contour_search_px + 1e-9, 0.25)
    px = (bx[:, None] + offs[None] * nrm[:, :1]).astype(np.float32)  # array-index coordinates
    py = (by[:, None] + offs[None] * nrm[:, 1:]).astype(np.float32)
    prof = np.stack([cv2.remap(col[..., k], px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for k in range(3)], axis=2)
    step = np.linalg.norm(np.diff(prof, axis=1), axis=2)
    k = np.argmax(step, axis=1)
    o = 0.5 * (offs[k] + offs[k + 1])
    _, nb = cKDTree(np.stack([bx, by], axis=1)).query(np.stack([bx, by], axis=1), k=9)
    ok = np.abs(o - np.median(o[nb], axis=1)) <= cfg.contour_consistency_px
    e = np.stack([bx + 0.5, by + 0.5], axis=1) + o[:, None] * nrm
    return e[ok], nrm[ok]


def contour_patches(views: list[View], cams: Cameras, grid: Grid, P: Patches, cfg: DenseConfig, stats: Stats | None = None) -> Patches:
    """Patches on the contour generators of the views' silhouettes (a silhouette prior where a view sees the surface edge-on).

    Where a view j sees the surface at a grazing angle the NCC with it fails (a 7 x 7 patch straddles the outline,
    the texture is compressed below a pixel), yet its silhouette tells exactly where the surface is tangent to j's
    rays: a ray through a point of the outline (:func:`silhouette_edges`) touches the surface, whose normal there is
    the normal of the visual cone's tangent plane (the plane through the ray and the outline's tangent). The depth
    along that ray comes from the accepted patches projecting within ``fill_radius_cells`` of the outline point in
    j: the paraboloid fitted to them (:func:`_quadric_through`, ``tangent_gap``) must come within
    ``contour_gap_cells`` footprints of the ray, its normal within ``contour_normal_deg`` of the cone's, and the
    point lie among the neighbours along the ray. A tangent ray fixes the point to first order: a depth error e
    along the ray moves the point only e^2 / 2 rho off a surface of curvature radius rho.

    The patch's reference is the view that sees it most frontally (visible, in front of the patches there, inside
    every silhouette); V* = {reference, j}; its score (PLY confidence) is 0: no NCC supports it.
    """
    V = len(views)
    out = Patches.empty(V)
    cos_n = np.cos(np.radians(cfg.contour_normal_deg))
    counts = stats.counts if stats is not None else {}

    def count(key: str, n: int) -> None:
        counts[key] = counts.get(key, 0) + n
    for j in range(V):
        e, nrm = silhouette_edges(views[j], cfg)
        count("contour_silhouette_points", len(e))
        if len(e) == 0 or len(P) < cfg.fill_min_neighbours:
            continue
        uvp, zp = project(cams, j, P.centre)
        front = (zp > 0) & (uvp[:, 0] >= 0) & (uvp[:, 0] < cams.size[j, 0]) & (uvp[:, 1] >= 0) & (uvp[:, 1] < cams.size[j, 1])
        sel = np.nonzero(front)[0]
        if len(sel) < cfg.fill_min_neighbours:
            continue
        dist, idx = cKDTree(uvp[sel]).query(e, k=cfg.fill_neighbours, distance_upper_bound=cfg.fill_radius_cells * grid.cs)
        valid = np.isfinite(dist)
        enough = valid.sum(1) >= cfg.fill_min_neighbours
        e, nrm, idx, valid = e[enough], nrm[enough], idx[enough], valid[enough]
        count("contour_with_neighbours", len(e))
        if len(e) == 0:
            continue
        Q = P.centre[sel][np.where(valid, idx, 0)]
        A = cams.A[j]
        d = np.hstack([e, np.ones((len(e), 1))]) @ A.T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        tang = np.stack([-nrm[:, 1], nrm[:, 0]], axis=1)
        d2 = np.hstack([e + tang, np.ones((len(e), 1))]) @ A.T
        n = np.cross(d, d2)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        outside = np.hstack([e - nrm, np.ones((len(e), 1))]) @ A.T
        n = np.where((np.einsum("bi,bi->b", n, outside) < 0)[:, None], -n, n)  # the cone's normal points out of the silhouette
        Cj = np.broadcast_to(cams.C[j], d.shape)
        sq = np.einsum("bki,bi->bk", Q - Cj[:, None, :], d)  # neighbours' depths along the ray
        zq = np.where(valid, sq, np.nan)
        foot = footprint(cams, j, np.nanmedian(zq, axis=1), cfg)
        X, nfit, rms, ok = _quadric_through(Cj, d, Q, valid.astype(np.float64), tangent_gap=cfg.contour_gap_cells * foot)
        s = np.einsum("bi,bi->b", X - Cj, d)
        among = (s >= np.nanmin(zq, axis=1) - foot) & (s <= np.nanmax(zq, axis=1) + foot)
        agree = np.abs(np.einsum("bi,bi->b", n, nfit)) > cos_n
        good = ok & among & agree & (rms < cfg.fill_rms_cells * foot)
        count("contour_no_tangent", int((~ok).sum()))
        count("contour_not_among", int((ok & ~among).sum()))
        count("contour_normal_disagrees", int((ok & among & ~agree).sum()))
        count("contour_fitted", int(good.sum()))
        X, n = X[good], n[good]
        if len(X) == 0:
            continue
        vis = visible(views, cams, grid, X, n, cfg, depth_test=True)
        vis[:, j] = False
        hull = _inside_hull(cams, grid, X)
        cosv = _view_cosines(cams, X, n)
        ref = np.argmax(np.where(vis & grid.reference[None], cosv, -np.inf), axis=1)
        keep = (vis & grid.reference[None]).any(1) & hull
        count("contour_visible", int(keep.sum()))
        vstar = np.zeros((int(keep.sum()), V), bool)
        vstar[np.arange(len(vstar)), ref[keep]] = True
        vstar[:, j] = True
        out = out.concat(Patches(centre=X[keep], normal=n[keep], ref=ref[keep].astype(np.int64), vstar=vstar, score=np.zeros(len(vstar))))
    return out
