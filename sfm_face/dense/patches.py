"""The patch core of PMVS-style densification (Furukawa & Ponce 2010): patches, the cell grid and the photo-consistency test.

State is a set of N patches held in arrays (centre, normal, reference view, V* as an (N, V)
boolean matrix, score = mean NCC over V* minus the reference). Every step works on all the
patches of a wave at once: candidate generation, the photo-consistency tests and the
optimisation of :mod:`sfm_face.dense.photo` are vectorised; Python loops run over views,
pyramid levels, waves and rounds only.

Here: :class:`Patches`, :class:`Stats`, the :class:`Grid` of cells per view, the visibility V(p) and depth margins,
the test-optimise-accept step :func:`refine` (with the 2-image peak test), one patch per cell, the most frontal views
of a patch, and the refined silhouettes of the masks (:func:`silhouette_edges`, cached by :meth:`Grid.outline`).
Seeding, expansion, filters and the driver are in :mod:`sfm_face.dense.pmvs`; hole filling and contour generators
in :mod:`sfm_face.dense.holes`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from sfm_face.dense.config import DenseConfig
from sfm_face.dense.photo import Cameras, mean_score, ncc_matrix, optimise, project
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
        # Where expansion may go and views may see a patch: the mask grown by `expand_zone_px` (parts of the subject
        # coloured like the background, which the masks leave out; seeds, hole filling and the hull tests keep the mask).
        r = int(np.ceil(cfg.expand_zone_px / self.cs))
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)) if r > 0 else None
        self.zone = [m if m is None or k is None else cv2.dilate(m.astype(np.uint8), k) > 0 for m in self.mask]
        self.grow = self.zone  # where expansion proposes candidates (pmvs.protrude: beyond the masks only)
        # The support plane (a floor the subject stands on): (unit normal towards the cameras, offset d of n.x = d,
        # margin). Patches beyond the masks less than `margin` above it are the floor, not the subject (on_support).
        self.support: tuple[NDArray[np.float64], float, float] | None = None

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


def outside_masks(cams: Cameras, grid: Grid, P: Patches) -> NDArray[np.bool_]:
    """(N,) the patches whose centre falls outside their reference view's mask cells (False where a view has no mask)."""
    out = np.zeros(len(P), bool)
    for j in np.unique(P.ref):
        m = grid.mask[int(j)]
        if m is None:
            continue
        sel = np.nonzero(P.ref == j)[0]
        cx, cy, _, ok = grid.cells(cams, int(j), P.centre[sel])
        out[sel] = ~(ok & m[cy, cx])
    return out


def on_support(cams: Cameras, grid: Grid, P: Patches) -> NDArray[np.bool_]:
    """(N,) the patches outside their reference view's mask that lie less than the support margin above the support
    plane (``grid.support``), or below it: the floor around the subject's feet, found by expansion beyond the masks.

    Patches inside the masks are never tested (the subject's own flat parts stay), nor is anything without a
    support plane or without masks.
    """
    if grid.support is None or len(P) == 0:
        return np.zeros(len(P), bool)
    normal, offset, margin = grid.support
    return (P.centre @ normal - offset < margin) & outside_masks(cams, grid, P)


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
        if grid.zone[j] is not None:
            ok &= grid.zone[j][cy, cx]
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
           ref: NDArray[np.int64], cfg: DenseConfig, *, tau: float, two_view: bool, depth_test: bool, stats: Stats,
           not_sharp: list[Patches] | None = None) -> Patches:
    """Test, optimise and accept candidate patches (Furukawa & Ponce 2010, Sec. 4.1-4.2), in batches.

    A candidate keeps the views of V(p) with NCC > ncc_before, is optimised over them, and is
    accepted when at least ``min_images`` views (reference included) have NCC > tau after
    optimisation; with ``two_view`` also when one other view has NCC > tau and > ``two_view_ncc`` and
    that NCC peaks sharply along the reference ray (:func:`_sharp_along_depth`). ``not_sharp``, when given,
    receives the 2-image patches that failed only that peak test (for ``pmvs.rescue_removed``).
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
                if not_sharp is not None and (~sharp).any():
                    w = two[~sharp]
                    vw = Vs[w].copy()
                    vw[np.arange(len(w)), r2[w]] = True
                    not_sharp.append(Patches(centre=c2[w], normal=n2[w], ref=r2[w], vstar=vw, score=best[w]))
                two = two[sharp]
            ok[two] = True
        sc = mean_score(ncc1, Vs)
        Vs[np.arange(len(r2)), r2] = True
        good = np.nonzero(ok)[0]
        acc = Patches(centre=c2[good], normal=n2[good], ref=r2[good], vstar=Vs[good], score=sc[good])
        floor = on_support(cams, grid, acc)
        if floor.any():
            stats.counts["support_rejected"] = stats.counts.get("support_rejected", 0) + int(floor.sum())
            acc = acc.take(~floor)
        out = out.concat(acc)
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


def _view_cosines(cams: Cameras, X: NDArray[np.float64], n: NDArray[np.float64]) -> NDArray[np.float64]:
    """(B, V) cosine of the angle between each point's normal (B, 3) and its direction to each camera."""
    return np.stack([np.einsum("bi,bi->b", n, C - X) / np.linalg.norm(C - X, axis=1) for C in cams.C], axis=1)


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
