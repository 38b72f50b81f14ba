"""Millimetres from a printed ChArUco board: corners found in the images, triangulated with the registered cameras.

1. Detection (OpenCV's ``cv2.aruco.CharucoDetector``, Garrido-Jurado et al. 2014): the ArUco markers, then the
   chessboard corners between them, sub-pixel. A view *sees* the board when it finds ``min_corners`` of them.
2. Triangulation (:mod:`sfm_face.scale.triangulate`) of every corner seen by 2+ views of one *group*: the images
   taken at one instant. Photos of a still subject are one group; in rig mode (videos, ``phoneK/frame_NNNN.png``)
   the board stands still with the phones while the model is in the subject's frame, so each instant's images
   place it anew, and each instant is its own group.
3. The board's similarity to its triangulated corners (Umeyama 1991): ``x_colmap = s R x_board_mm + t``; the
   corners off by more than 3 times the median residual are dropped and the fit made again. ``1 / s`` is the
   group's millimetres per COLMAP unit; the groups' estimates are averaged, weighted by their corners.
4. Per-view estimates (the uncertainty): each view's rays through its own corners meet the group's board plane;
   the similarity of the board to those points gives that view's millimetres per unit. ``uncertainty_rel`` is
   their spread (sample standard deviation over the mean): how far one view alone would be off.
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera
from sfm_face.geometry.transforms import umeyama
from sfm_face.scale.spec import BoardSpec
from sfm_face.scale.triangulate import (
    intersect_plane,
    normalised_points,
    reprojection_errors,
    triangulate_robust,
)

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class Detection:
    """The board corners one image shows."""

    name: str  # image name in the workspace
    ids: NDArray[np.int64]  # (N,) ChArUco corner ids
    pixels: NDArray[np.float64]  # (N, 2) their positions, COLMAP pixels (the first pixel's centre at (0.5, 0.5))


@dataclass(frozen=True, kw_only=True)
class BoardEstimate:
    """What the board gave: millimetres per COLMAP unit, per group and per view."""

    mm_per_unit: float  # the estimate: the groups' fits, weighted by their corners
    uncertainty_rel: float  # spread of the per-view estimates: sample std / mm_per_unit (0 with one view)
    groups: list[dict[str, Any]]  # per group: key, views, corners, mm_per_unit, fit_rms_mm
    views: list[dict[str, Any]]  # per view: image, group, corners, mm_per_unit
    seen_by: list[str]  # images that found min_corners corners
    reprojection_px_median: float  # of the kept corner observations


def detect(image: NDArray[np.uint8], board: BoardSpec, *, detector: Any | None = None) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """ChArUco corners in a grayscale image: (N,) ids and (N, 2) COLMAP pixels (N = 0 when the board is not found).

    Args:
        image: (H, W) uint8.
        board: The printed board.
        detector: A ``cv2.aruco.CharucoDetector`` of that board (made when None; pass one for many images).
    """
    import cv2

    if image.ndim != 2:
        raise InputError(f"board detection needs a (H, W) grayscale image, got shape {image.shape}")
    det = detector if detector is not None else cv2.aruco.CharucoDetector(board.board())
    corners, ids, _, _ = det.detectBoard(image)
    if ids is None or len(ids) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 2))
    return np.asarray(ids, np.int64).ravel(), np.asarray(corners, np.float64).reshape(-1, 2) + 0.5  # OpenCV -> COLMAP pixels


def _fit(object_mm: NDArray[np.float64], X: NDArray[np.float64]) -> tuple[float, NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Similarity colmap_from_board (s, R, t) of corners (N, 3) mm to points X (N, 3), refit without the corners off by
    more than 3 times the median residual; returns it and which corners it kept."""
    s, R, t = umeyama(object_mm, X)
    res = np.linalg.norm(object_mm @ (s * R).T + t - X, axis=1)
    keep = res <= max(3.0 * float(np.median(res)), 1e-12)
    if keep.sum() >= 4 and not keep.all():
        s, R, t = umeyama(object_mm[keep], X[keep])
    return s, R, t, keep


def estimate(detections: list[Detection], cameras: dict[str, Camera], groups: dict[str, str], board: BoardSpec, *,
             min_corners: int, max_reprojection_px: float) -> BoardEstimate:
    """Millimetres per COLMAP unit from the board's corners (see the module docstring).

    Args:
        detections: The corners each registered image shows.
        cameras: The registered cameras by image name.
        groups: Image name -> its group (the instant; one key for photos).
        board: The printed board.
        min_corners: A view sees the board with this many corners.
        max_reprojection_px: Corner observations further than this from their triangulated corner are dropped.
    Raises:
        InputError: fewer than two views of one group see the board, or its corners do not triangulate.
    """
    object_points = np.asarray(board.board().getChessboardCorners(), np.float64).reshape(-1, 3)
    seeing = [d for d in detections if len(d.ids) >= min_corners]
    by_group: dict[str, list[Detection]] = defaultdict(list)
    for d in seeing:
        by_group[groups[d.name]].append(d)
    usable = {g: ds for g, ds in sorted(by_group.items()) if len(ds) >= 2}
    where = f"board:{board.text}"
    if not usable:
        found = ", ".join(f"{d.name} ({len(d.ids)})" for d in sorted(detections, key=lambda d: -len(d.ids))[:4] if len(d.ids)) or "none"
        same = " of one instant" if len(by_group) > 1 else ""
        raise InputError(
            f"{where}: seen by {len(seeing)} registered image(s){same} with {min_corners}+ corners (corners found: {found}), "
            "it must be seen by 2 or more; film it whole from two phones, or check SQUARES_X,SQUARES_Y and DICT against the print"
        )
    group_rows: list[dict[str, Any]] = []
    view_rows: list[dict[str, Any]] = []
    errors: list[NDArray[np.float64]] = []
    for key, ds in usable.items():
        cams = [cameras[d.name] for d in ds]
        point = np.concatenate([d.ids for d in ds])
        cam = np.concatenate([np.full(len(d.ids), i, np.int64) for i, d in enumerate(ds)])
        xy = np.concatenate([normalised_points(c, d.pixels) for c, d in zip(cams, ds, strict=True)])
        X, kept = triangulate_robust(cams, point, cam, xy, len(object_points), max_error_px=max_reprojection_px)
        good = np.flatnonzero(np.isfinite(X[:, 0]))
        if len(good) < 4:
            logger.info("board: instant %s: %d corners triangulated, too few", key, len(good))
            continue
        s, R, t, fit_keep = _fit(object_points[good], X[good])
        res = np.linalg.norm(object_points[good] @ (s * R).T + t - X[good], axis=1)
        mm = 1.0 / s
        group_rows.append({"group": key, "views": [d.name for d in ds], "corners": int(fit_keep.sum()), "mm_per_unit": mm,
                           "fit_rms_mm": float(np.sqrt(np.mean(res[fit_keep] ** 2)) * mm)})
        errors.append(reprojection_errors(cams, X, point, cam, xy)[kept])
        origin, normal = t, R[:, 2]
        used = good[fit_keep]
        for c, d in zip(cams, ds, strict=True):
            sel = np.isin(d.ids, used)
            if sel.sum() < min_corners:
                continue
            Y = intersect_plane(c, normalised_points(c, d.pixels[sel]), origin, normal)
            sv, _, _ = umeyama(object_points[d.ids[sel]], Y)
            view_rows.append({"image": d.name, "group": key, "corners": int(sel.sum()), "mm_per_unit": 1.0 / sv})
    if not group_rows:
        raise InputError(f"{where}: the corners seen by two views do not triangulate (fewer than 4 within {max_reprojection_px:g} px); "
                         "check that sparse/0 belongs to these images, and the board's SQUARES_X,SQUARES_Y")
    weights = np.array([g["corners"] for g in group_rows], np.float64)
    mm_per_unit = float(np.sum(weights * np.array([g["mm_per_unit"] for g in group_rows])) / weights.sum())
    per_view = np.array([v["mm_per_unit"] for v in view_rows])
    spread = float(np.std(per_view, ddof=1) / mm_per_unit) if len(per_view) >= 2 else 0.0
    errs = np.concatenate(errors) if errors else np.zeros(0)
    return BoardEstimate(mm_per_unit=mm_per_unit, uncertainty_rel=spread, groups=group_rows, views=view_rows,
                         seen_by=sorted(d.name for d in seeing), reprojection_px_median=float(np.median(errs)) if errs.size else float("nan"))
