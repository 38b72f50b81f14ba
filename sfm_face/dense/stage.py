"""`sfm-face dense`: the sparse model to an oriented, coloured point cloud ``dense/points.ply``."""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.dense.config import DenseConfig
from sfm_face.dense.patches import Patches
from sfm_face.dense.ply import write_points_ply
from sfm_face.dense.pmvs import densify
from sfm_face.dense.views import View, load_views, read_mask
from sfm_face.progress import Progress
from sfm_face.workspace import StageResult, Workspace

logger = logging.getLogger(__name__)

STAGE = "dense"
FORMAT = 2  # bumped when points.ply changes meaning (2: confidence 0 marks contour-generator patches)


def points_path(workspace: Workspace) -> Path:
    """``dense/points.ply`` of the workspace."""
    return workspace.dense_points_path


def resolve_level(config: DenseConfig, rec: object, workspace: Workspace | None = None) -> DenseConfig:
    """``config`` with ``level`` set: when None, 0 up to ``auto_level_pixels`` reference pixels in all, else 1.

    The reference pixels are those of the registered images, or of ``max_references`` of them (their mean size) when
    that is fewer: the patches are laid out in the reference images only. With ``workspace``, an image that has a mask
    there counts the pixels inside its mask only: patches lie inside the masks, so the work (and the time) grows with
    the subject's area, not the frame's (the Spot ring, 15 x 960x540 = 7.8 MP, has 0.8 MP inside its masks).
    """
    if config.level is not None:
        return config
    sizes = []
    for im in (im for im in rec.images.values() if im.has_pose):  # type: ignore[attr-defined]
        w, h = im.camera.width, im.camera.height
        mask = read_mask(workspace.mask_path(im.name), (h, w)) if workspace is not None else None
        sizes.append(float(w * h if mask is None else np.count_nonzero(mask)))
    pixels = float(sum(sizes))
    if 0 < config.max_references < len(sizes):
        pixels *= config.max_references / len(sizes)
    level = 0 if pixels <= config.auto_level_pixels else 1
    logger.info("dense: %.1f MP of reference images (inside the masks where there are masks), level %d", pixels / 1e6, level)
    return dataclasses.replace(config, level=level)


def resolve_protrusion(config: DenseConfig, workspace: Workspace) -> DenseConfig:
    """``config`` with ``protrusion`` off when it is None and the masks are not the subject stage's own (``auto``).

    Masks the user or the videos' motion gave are taken as they are: nothing beyond them is the subject. Used by the
    dense stage and by ``fit --frames``' per-instant clouds.
    """
    if config.protrusion is None and workspace.read_subject().get("masks_source") != "auto":
        return dataclasses.replace(config, protrusion=False)
    return config


def stage_inputs(workspace: Workspace) -> list[Path]:
    """What the cloud is made from besides the images: the model's files, the masks and ``subject.json`` (those present)."""
    model = workspace.sparse_model_dir(0)
    paths = [model / f for f in ("cameras.bin", "images.bin", "points3D.bin")]
    return paths + [p for p in (workspace.masks_dir, workspace.subject_path) if p.exists()]


#: Below this median share of the subject's mask cells holding a dense point the report warns.
LOW_COVERAGE = 0.5


def mask_coverage(views: list[View], centres: np.ndarray, vstar: np.ndarray, config: DenseConfig) -> dict[str, float]:
    """Per view with a mask: the share of its mask's cells (``cell_size`` px at level 0) that hold a patch it sees.

    A completeness proxy without ground truth: parts of the subject only this phone sees cannot be dense,
    so a few phones give 0.6-0.8 (demo: 0.7-0.8); far below means the surface is missing.
    """
    out: dict[str, float] = {}
    cs = max(1, config.cell_size)
    for j, v in enumerate(views):
        if v.mask is None:
            continue
        h, w = (v.height + cs - 1) // cs, (v.width + cs - 1) // cs
        cells = cv2.resize(v.mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_AREA) > 0
        if not cells.any():
            continue
        x = centres[vstar[:, j]] @ v.R.T + v.t
        ok = x[:, 2] > 0
        uv = x[ok, :2] / x[ok, 2:3] @ v.K[:2, :2].T + v.K[:2, 2]
        c = np.floor(uv / cs).astype(np.int64)
        inside = (c[:, 0] >= 0) & (c[:, 0] < w) & (c[:, 1] >= 0) & (c[:, 1] < h)
        hit = np.zeros((h, w), bool)
        hit[c[inside, 1], c[inside, 0]] = True
        # a patch covers its cell and the 8 around it (cells of 2 px; patches are seeded one per cell at `level`)
        hit = cv2.dilate(hit.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        out[v.name] = float((hit & cells).sum() / cells.sum())
    return out


def _share_in_subject_box(workspace: Workspace, centres: np.ndarray) -> float | None:
    box = workspace.read_subject().get("region_in_world")
    if not box or len(centres) == 0:
        return None
    lo, hi = np.asarray(box["min"]), np.asarray(box["max"])
    return float(np.all((centres >= lo) & (centres <= hi), axis=1).mean())


def seed_points(rec: Any, index: dict[int, int]) -> tuple[NDArray[np.float64], list[NDArray[np.int64]]]:
    """The model's sparse points (N, 3) and, per point, its track as view indices (``index``: image id -> view; the
    observations in images outside ``index`` left out): the seeds :func:`densify` takes besides the features."""
    ids = list(rec.points3D)
    points = np.array([rec.points3D[p].xyz for p in ids], np.float64).reshape(-1, 3)
    tracks = [np.array([index[e.image_id] for e in rec.points3D[p].track.elements if e.image_id in index], np.int64) for p in ids]
    return points, tracks


def patch_colours(views: list[View], P: Patches) -> NDArray[np.uint8]:
    """(N, 3) uint8 colour of each patch: its reference view's pixel at its centre (one pass per reference view)."""
    colours = np.zeros((len(P), 3), np.uint8)
    for j in np.unique(P.ref):
        sel = np.nonzero(P.ref == j)[0]
        v = views[int(j)]
        x = P.centre[sel] @ v.R.T + v.t
        uv = x[:, :2] / x[:, 2:3] @ v.K[:2, :2].T + v.K[:2, 2]
        col = np.clip(np.floor(uv[:, 0]).astype(int), 0, v.width - 1)
        row = np.clip(np.floor(uv[:, 1]).astype(int), 0, v.height - 1)
        colours[sel] = v.rgb[row, col]
    return colours


def run(workspace: Workspace, config: DenseConfig, *, overwrite: bool = False, progress: Progress | None = None) -> StageResult:
    """Densify ``sparse/0`` into ``dense/points.ply`` (Furukawa & Ponce, PAMI 2010).

    Images are undistorted to pinhole first; patches are seeded from Harris/DoG features matched
    along epipolar lines and from the sparse points, then grown in ``config.rounds`` rounds of
    expansion and filtering; with 2-image patches, holes are filled from the surrounding surface and
    the silhouettes add contour-generator patches (see docs/dense.md). Resumable: skipped when the recorded config
    hash, model fingerprint and format match and the PLY exists.

    Returns:
        The PLY path (binary; x y z nx ny nz red green blue confidence num_images).
    Raises:
        InputError: no workspace, no sparse model, missing images.
        ReconstructionError: fewer than 2 registered images.
    """
    progress = progress or Progress()
    rec = workspace.read_sparse_model(min_registered=2, needed_by="dense")
    out = points_path(workspace)
    st = workspace.stage(STAGE, config, FORMAT, inputs=stage_inputs(workspace), after=["mapping", "subject", "refine"], outputs=[out],
                         overwrite=overwrite)
    if st.current:
        return st.skipped(out)
    t0 = time.perf_counter()
    config = resolve_protrusion(resolve_level(config, rec, workspace), workspace)
    views, index = load_views(workspace, rec, levels=config.level + 3, mask_margin_px=config.mask_margin_px)  # type: ignore[operator]
    t1 = time.perf_counter()
    points, tracks = seed_points(rec, index)
    with progress.task("dense: expand + filter rounds", total=config.rounds) as task:
        P, stats = densify(views, points, tracks, config, progress_task=task)
    t2 = time.perf_counter()
    logger.debug("dense: densified in %.2f s", t2 - t1)
    colours = patch_colours(views, P)
    if len(P) == 0:
        logger.warning("dense: no photo-consistent patch found (textureless or black images?); wrote an empty %s", out)
    write_points_ply(out, P.centre, P.normal, colours, P.score, P.vstar.sum(1))
    t3 = time.perf_counter()
    coverage = mask_coverage(views, P.centre, P.vstar, config)
    in_subject = _share_in_subject_box(workspace, P.centre)
    warnings = []
    if coverage and np.median(list(coverage.values())) < LOW_COVERAGE:
        warnings.append(
            f"the dense points cover {100 * np.median(list(coverage.values())):.0f}% of the subject's mask cells (median over the images; "
            f"below {100 * LOW_COVERAGE:.0f}%): much of the subject has no surface; check the masks (WS/masks), the images' sharpness "
            "and the overlap of the phones"
        )
    if in_subject is not None and in_subject < 0.5:
        warnings.append(f"only {100 * in_subject:.0f}% of the dense points lie in the subject's box (subject.json): most of the cloud is "
                        "background; use --subject auto or give masks (--subject masks:DIR)")
    figures = {
        "seconds": round(t3 - t0, 3),
        "seconds_undistort": round(t1 - t0, 3),
        **{f"seconds_{k}": round(v, 3) for k, v in stats.seconds.items()},
        "seconds_rounds": [r["expand_seconds"] + r["filter_seconds"] for r in stats.rounds],
        "rounds": stats.rounds,
        "images": len(views),
        "level": config.level,
        "points": len(P),
        "two_view_points": int((P.vstar.sum(1) == 2).sum()),
        "mean_confidence": float(P.score.mean()) if len(P) else 0.0,
        "share_confidence_above_0.7": float((P.score > 0.7).mean()) if len(P) else 0.0,
        "mask_coverage": coverage,
        "mask_coverage_median": float(np.median(list(coverage.values()))) if coverage else None,
        "share_in_subject_box": in_subject,
        "warnings": warnings,
        "candidates_optimised": stats.optimised,
        "patches_per_second": round(stats.optimised / max(stats.optimise_seconds, 1e-9), 1),
        **stats.counts,
    }
    result = st.done(figures, path=out)
    logger.info("dense: %d points in %.1f s -> %s", len(P), t3 - t0, out)
    return result
