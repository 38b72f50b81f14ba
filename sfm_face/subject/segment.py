"""Per-image subject masks seeded by the sparse points, made consistent by a visual hull (pure functions).

:func:`seeded_grabcut` runs GrabCut (Rother, Kolmogorov & Blake, SIGGRAPH 2004) on the part of an
image where the subject can be (the projection of its grown box), started from the projection of
its sparse points (probable subject) and pinned at the observations of the sparse points: those
of the subject are sure subject, those of the background sure background. GrabCut's colour models
and its contrast-sensitive smoothness then place the outline, also over the parts of the subject
that only one phone sees (no sparse point there).

:func:`carve_hull` and :func:`hull_consistent` make the masks agree: a voxel of the subject box is
kept when it projects inside every mask whose image it falls in (Laurentini's visual hull), and a
mask pixel is kept only near the hull's projection, i.e. when its ray meets the other views' masks.
A piece of wall or floor that one view's GrabCut took for subject has no support in the others.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.subject.config import SubjectConfig

logger = logging.getLogger(__name__)

#: Projects (N, 3) world points into one image: (N, 2) pixel coordinates (COLMAP convention, with
#: the camera's distortion) and (N,) depths (<= 0 behind the camera).
Projector = Callable[[NDArray[np.float64]], tuple[NDArray[np.float64], NDArray[np.float64]]]


def convex_mask(uv: NDArray[np.float64], z: NDArray[np.float64], shape: tuple[int, int]) -> NDArray[np.bool_]:
    """(H, W) mask of the convex hull of the points ``uv`` in front of the camera (z > 0).

    Args:
        uv: (N, 2) pixel coordinates (may lie outside the image).
        z: (N,) depths.
        shape: (H, W).
    """
    out = np.zeros(shape, np.uint8)
    pts = uv[(z > 0) & np.all(np.isfinite(uv), axis=1)]
    if len(pts) >= 3:
        lim = 4.0 * max(shape)  # far-off projections would overflow OpenCV's int coordinates
        hull = cv2.convexHull(np.clip(pts, -lim, lim).astype(np.float32)).astype(np.int32)
        cv2.fillConvexPoly(out, hull, 1)
    return out.astype(bool)


def seeded_grabcut(
    image_bgr: NDArray[np.uint8],
    subject_xy: NDArray[np.float64],
    background_xy: NDArray[np.float64],
    likely: NDArray[np.bool_],
    region: NDArray[np.bool_],
    config: SubjectConfig,
) -> NDArray[np.bool_]:
    """GrabCut inside ``region``, started from ``likely`` and pinned at the seeds.

    Args:
        image_bgr: (H, W, 3) uint8.
        subject_xy: (S, 2) observations of subject points (sure subject discs).
        background_xy: (B, 2) observations of background points (sure background discs).
        likely: (H, W) bool, probable subject at the start (the projection of the subject's points).
        region: (H, W) bool, where the subject can be; sure background outside.
        config: iterations and seed radius.
    Returns:
        (H, W) bool subject mask (empty when there is no seed).
    """
    h, w = image_bgr.shape[:2]
    out = np.zeros((h, w), bool)
    if len(subject_xy) == 0 or not region.any():
        return out
    gc = np.full((h, w), cv2.GC_BGD, np.uint8)
    gc[region] = cv2.GC_PR_BGD
    gc[region & likely] = cv2.GC_PR_FGD
    r = config.seed_radius_px
    seeds = np.zeros((h, w), np.uint8)
    for xy, label in ((background_xy, cv2.GC_BGD), (subject_xy, cv2.GC_FGD)):
        uv = np.round(np.asarray(xy, np.float64).reshape(-1, 2) - 0.5).astype(np.int64)  # COLMAP -> pixel index
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        seeds[:] = 0
        seeds[uv[ok, 1], uv[ok, 0]] = 1
        if r > 0:
            seeds = cv2.dilate(seeds, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))
        gc[(seeds > 0) & region] = label
    if not np.any((gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)) or not np.any((gc == cv2.GC_BGD) | (gc == cv2.GC_PR_BGD)):
        return out
    ys, xs = np.nonzero(region)
    pad = 8
    y0, y1 = max(0, int(ys.min()) - pad), min(h, int(ys.max()) + pad + 1)
    x0, x1 = max(0, int(xs.min()) - pad), min(w, int(xs.max()) + pad + 1)
    crop = np.ascontiguousarray(image_bgr[y0:y1, x0:x1])
    labels = np.ascontiguousarray(gc[y0:y1, x0:x1])
    out[y0:y1, x0:x1] = _grabcut_two_level(crop, labels, config)
    return out


def _grabcut(image: NDArray[np.uint8], labels: NDArray[np.uint8], iterations: int) -> NDArray[np.bool_]:
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # OpenCV seeds its k-means with its own generator: fix it, so the same image gives the same mask.
    cv2.setRNGSeed(0)
    lab = labels.copy()
    cv2.grabCut(image, lab, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)
    return (lab == cv2.GC_FGD) | (lab == cv2.GC_PR_FGD)


def _grabcut_two_level(image: NDArray[np.uint8], labels: NDArray[np.uint8], config: SubjectConfig) -> NDArray[np.bool_]:
    """GrabCut on a copy at most ``grabcut_max_side`` long, then at full size in a band around its outline.

    The full-size pass keeps the pixels further than ``grabcut_band_px`` from the coarse outline as they
    are (sure subject inside, sure background outside; the user's sure labels stay) and runs
    ``grabcut_refine_iterations`` iterations: 960x540 crops 2.7x faster than full-size GrabCut.
    """
    h, w = labels.shape
    scale = config.grabcut_max_side / max(h, w)
    if scale >= 1.0:
        return _grabcut(image, labels, config.grabcut_iterations)
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    # Sure labels survive the shrinking only where a whole small pixel is sure: nearest-neighbour on
    # the sure masks after eroding them would lose thin seeds, so sure labels become probable ones.
    lab = cv2.resize(labels, size, interpolation=cv2.INTER_NEAREST)
    coarse = _grabcut(small, lab, config.grabcut_iterations)
    up = cv2.resize(coarse.astype(np.uint8), (w, h), interpolation=cv2.INTER_LINEAR) > 0
    b = max(1, int(np.ceil(config.grabcut_band_px / scale)))
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * b + 1, 2 * b + 1))
    inner = cv2.erode(up.astype(np.uint8), k) > 0
    outer = cv2.dilate(up.astype(np.uint8), k) > 0
    fine = np.where(up, cv2.GC_PR_FGD, cv2.GC_PR_BGD).astype(np.uint8)
    fine[inner] = cv2.GC_FGD
    fine[~outer] = cv2.GC_BGD
    sure = (labels == cv2.GC_FGD) | (labels == cv2.GC_BGD)
    fine[sure] = labels[sure]
    if not np.any((fine == cv2.GC_FGD) | (fine == cv2.GC_PR_FGD)) or not np.any((fine == cv2.GC_BGD) | (fine == cv2.GC_PR_BGD)):
        return up
    return _grabcut(image, fine, config.grabcut_refine_iterations)


def carve_hull(
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    masks: list[NDArray[np.bool_]],
    projectors: list[Projector],
    config: SubjectConfig,
) -> tuple[NDArray[np.float64], float]:
    """Visual hull of the masks inside the box [lo, hi]: voxels inside every mask whose image they fall in.

    A view whose image a voxel falls outside of does not carve it (it says nothing there). Masks are
    grown by ``carve_tolerance_px`` first, so that one view's slightly tight outline does not cut the
    others' subject.

    Args:
        lo, hi: (3,) box corners.
        masks: per view (H, W) bool.
        projectors: per view, world points -> (pixels, depths).
        config: resolution and tolerance.
    Returns:
        (M, 3) centres of the kept voxels and the voxel side.
    """
    side = float(np.max(hi - lo)) / config.hull_voxels
    n = np.maximum(np.ceil((hi - lo) / side).astype(int), 1)
    axes = [lo[k] + side * (np.arange(n[k]) + 0.5) for k in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    keep = np.ones(len(centres), bool)
    t = int(np.ceil(config.carve_tolerance_px))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * t + 1, 2 * t + 1)) if t > 0 else None
    for mask, project in zip(masks, projectors, strict=True):
        grown = cv2.dilate(mask.astype(np.uint8), kernel) > 0 if kernel is not None else mask
        h, w = mask.shape
        idx = np.nonzero(keep)[0]
        uv, z = project(centres[idx])
        fin = (z > 0) & np.all(np.isfinite(uv), axis=1)
        col = np.full(len(idx), -1, np.int64)
        row = np.full(len(idx), -1, np.int64)
        col[fin] = np.floor(np.clip(uv[fin, 0], -1.0, w)).astype(np.int64)
        row[fin] = np.floor(np.clip(uv[fin, 1], -1.0, h)).astype(np.int64)
        inside = fin & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        carve = np.zeros(len(idx), bool)
        carve[inside] = ~grown[row[inside], col[inside]]
        keep[idx[carve]] = False
    return centres[keep], side


def hull_silhouette(
    voxels: NDArray[np.float64], side: float, project: Projector, focal_px: float, shape: tuple[int, int]
) -> NDArray[np.bool_]:
    """(H, W) projection of the hull's voxels: each voxel a disc of its projected size.

    Args:
        voxels: (M, 3) voxel centres.
        side: voxel side.
        project: the view's projector.
        focal_px: the view's focal length (for the voxels' projected size).
        shape: (H, W).
    """
    h, w = shape
    out = np.zeros(shape, np.uint8)
    if len(voxels) == 0:
        return out.astype(bool)
    uv, z = project(voxels)
    ok = (z > 0) & np.all(np.isfinite(uv), axis=1)
    col = np.floor(np.clip(uv[ok, 0], -1.0, w)).astype(np.int64)
    row = np.floor(np.clip(uv[ok, 1], -1.0, h)).astype(np.int64)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out[row[inside], col[inside]] = 1
    radius = int(np.ceil(0.75 * side * focal_px / max(float(np.median(z[ok])), 1e-12))) if ok.any() else 1
    radius = min(max(radius, 1), 64)
    return cv2.dilate(out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))) > 0


def hull_consistent(mask: NDArray[np.bool_], silhouette: NDArray[np.bool_], config: SubjectConfig) -> NDArray[np.bool_]:
    """``mask`` without the pixels further than ``hull_margin_px`` from the hull's projection ``silhouette``."""
    m = int(np.ceil(config.hull_margin_px))
    near = cv2.dilate(silhouette.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1))) > 0 if m > 0 else silhouette
    return mask & near


def clean_mask(mask: NDArray[np.bool_], subject_xy: NDArray[np.float64], config: SubjectConfig) -> NDArray[np.bool_]:
    """Drop mask components smaller than ``min_component_share`` of the mask that hold no subject seed.

    Args:
        mask: (H, W) bool.
        subject_xy: (S, 2) observations of subject points.
    """
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask
    area = stats[1:, cv2.CC_STAT_AREA]
    keep = np.zeros(n, bool)
    keep[1:] = area >= config.min_component_share * area.sum()
    h, w = mask.shape
    uv = np.floor(np.asarray(subject_xy, np.float64).reshape(-1, 2)).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    keep[np.unique(labels[uv[ok, 1], uv[ok, 0]])] = True
    keep[0] = False
    return keep[labels]


def iou(a: NDArray[np.bool_], b: NDArray[np.bool_]) -> float:
    """Intersection over union of two (H, W) masks (1 when both are empty)."""
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0
