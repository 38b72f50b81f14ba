"""Where the subject is, from the cameras and the sparse points alone (pure functions).

The phones of a capture look at the subject: their optical axes meet near it (the fixation point,
least squares over the axes), every phone has it in its frame while the background changes from
phone to phone, and the background lies behind a gap in depth. :func:`subject_points` keeps the
sparse points that are inside the frame of (nearly) every registered image and closer to the
fixation point than the first gap in their sorted distances to it; :func:`robust_box` bounds them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfm_face.subject.config import SubjectConfig

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class Fixation:
    """The point the phones look at."""

    point_in_world: NDArray[np.float64]  # (3,) least-squares point nearest to every optical axis
    camera_distance: float  # median distance of the camera centres to it
    axis_miss: NDArray[np.float64]  # (C,) distance of each optical axis to the point, over camera_distance
    axes_spread_deg: float  # largest angle between two optical axes


def fixation_point(centres_in_world: NDArray[np.float64], axes_in_world: NDArray[np.float64]) -> Fixation | None:
    """The least-squares point nearest to the optical axes ``c_i + s a_i`` (Hartley & Zisserman's mid-point, for C rays).

    Args:
        centres_in_world: (C, 3) camera centres, C >= 2.
        axes_in_world: (C, 3) unit viewing directions (+z of each camera).
    Returns:
        The fixation, or None when the axes are (near) parallel or the point lies behind the cameras.
    """
    c = np.asarray(centres_in_world, np.float64).reshape(-1, 3)
    a = np.asarray(axes_in_world, np.float64).reshape(-1, 3)
    if len(c) < 2 or len(c) != len(a):
        return None
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    proj = np.eye(3)[None] - a[:, :, None] * a[:, None, :]  # (C, 3, 3) projections off each axis
    m = proj.sum(0)
    if np.linalg.cond(m) > 1e6:
        return None
    p = np.linalg.solve(m, np.einsum("cij,cj->i", proj, c))
    ahead = np.einsum("ci,ci->c", p - c, a)
    if np.median(ahead) <= 0:
        return None
    dist = float(np.median(np.linalg.norm(c - p, axis=1)))
    miss = np.linalg.norm(np.einsum("cij,cj->ci", proj, p - c), axis=1) / max(dist, 1e-12)
    cosines = np.clip(a @ a.T, -1.0, 1.0)
    spread = float(np.degrees(np.arccos(cosines.min())))
    return Fixation(point_in_world=p, camera_distance=dist, axis_miss=miss, axes_spread_deg=spread)


def radial_cut(distances: NDArray[np.float64], config: SubjectConfig) -> float:
    """Distance (in camera distances) where the subject ends: the first gap in the sorted distances.

    A gap is a jump larger than ``config.gap`` and than ``config.gap_rel`` times the distance reached;
    none within ``config.max_radius``: the cut is ``max_radius``.

    Args:
        distances: (N,) distances of points to the fixation point over the camera distance.
    """
    d = np.sort(np.asarray(distances, np.float64))
    if len(d) < 2:
        return float(config.max_radius)
    jumps = np.diff(d)
    need = np.maximum(config.gap, config.gap_rel * d[:-1])
    gap = (jumps > need) & (d[:-1] <= config.max_radius)
    # The first few points (strays at the very centre) cannot end the subject.
    gap[: min(config.min_points, len(gap))] = False
    where = np.nonzero(gap)[0]
    return float(d[where[0]]) if len(where) else float(config.max_radius)


def subject_points(
    points_in_world: NDArray[np.float64],
    inside_share: NDArray[np.float64],
    fixation: Fixation,
    config: SubjectConfig,
) -> NDArray[np.bool_]:
    """Which sparse points belong to the subject.

    Args:
        points_in_world: (N, 3) sparse points.
        inside_share: (N,) share of the registered images whose frame each point projects into.
        fixation: the phones' fixation point.
        config: thresholds.
    Returns:
        (N,) bool.
    """
    r = np.linalg.norm(points_in_world - fixation.point_in_world, axis=1) / fixation.camera_distance
    framed = inside_share >= config.frustum_share - 1e-9
    if not framed.any():
        return framed
    cut = radial_cut(r[framed], config)
    return framed & (r <= cut)


def robust_box(points_in_world: NDArray[np.float64], config: SubjectConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Axis-aligned bounds of the subject's points: per-axis quantiles grown by ``box_margin`` of the extent.

    Args:
        points_in_world: (N, 3), N >= 1.
    Returns:
        (3,) lower and (3,) upper corner.
    """
    q = config.box_quantile
    lo = np.quantile(points_in_world, q, axis=0)
    hi = np.quantile(points_in_world, 1.0 - q, axis=0)
    return grow_box(lo, hi, config.box_margin)


def grow_box(lo: NDArray[np.float64], hi: NDArray[np.float64], margin: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The box [lo, hi] grown by ``margin`` times its largest extent on every side (a flat box gets thickness)."""
    ext = float(np.max(hi - lo))
    pad = margin * max(ext, 1e-9)
    return np.asarray(lo, np.float64) - pad, np.asarray(hi, np.float64) + pad


def box_corners(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> NDArray[np.float64]:
    """(8, 3) corners of the box [lo, hi]."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])], np.float64)
