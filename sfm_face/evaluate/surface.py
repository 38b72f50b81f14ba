"""Accuracy and completeness of a reconstructed cloud or mesh against ground truth.

Definitions (Seitz et al. 2006, the Middlebury protocol; DTU reports the same pair):

- **accuracy**: the distance d such that ``accuracy_quantile`` (90%) of the reconstructed points
  lie within d of the ground-truth surface;
- **completeness**: the share of ground-truth surface points (seen by at least
  ``min_views`` cameras) that lie within ``threshold`` of the reconstruction.

Both are also given relative to the diagonal of the ground-truth bounding box. Reconstructions
are brought into the ground-truth frame first (a similarity from camera centres, see
:mod:`sfm_face.evaluate.poses`, optionally refined by ICP on the surface).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from sfm_face.errors import InputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SurfaceGroundTruth:
    """Ground-truth geometry of a synthetic capture (``gt/`` of `sfm-face synth`)."""

    vertices: np.ndarray  # (V, 3) float64 mesh vertices in the world frame
    triangles: np.ndarray  # (F, 3) int32
    points: np.ndarray  # (P, 3) float64 surface samples in the world frame
    visible: np.ndarray  # (P, N) bool: camera n sees sample p

    @property
    def diagonal(self) -> float:
        """Length of the diagonal of the GT mesh bounding box."""
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


def load_surface_gt(gt_dir: str | Path) -> SurfaceGroundTruth:
    """Read ``mesh_world.ply`` and ``visibility.npz`` from a ground-truth folder."""
    import open3d as o3d

    gt_dir = Path(gt_dir)
    mesh_path, vis_path = gt_dir / "mesh_world.ply", gt_dir / "visibility.npz"
    for p in (mesh_path, vis_path):
        if not p.exists():
            raise InputError(f"{p}: missing; --gt must be the gt/ folder written by `sfm-face synth`")
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    if len(mesh.triangles) == 0:
        raise InputError(f"{mesh_path}: no triangles; regenerate the capture with `sfm-face synth`")
    with np.load(vis_path, allow_pickle=False) as data:
        points = data["points_in_world"].astype(np.float64)
        visible = data["visible"].astype(bool)
    return SurfaceGroundTruth(
        vertices=np.asarray(mesh.vertices, np.float64),
        triangles=np.asarray(mesh.triangles, np.int32),
        points=points,
        visible=visible,
    )


def distances_to_mesh(points: np.ndarray, vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unsigned distance of each point to a triangle mesh (Open3D ray-casting scene, exact).

    Args:
        points: (N, 3).
        vertices: (V, 3).
        triangles: (F, 3).
    Returns:
        (N,) float64 distances.
    """
    import open3d as o3d

    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"distances_to_mesh expects (N, 3) points, got {points.shape}")
    if len(points) == 0:
        return np.zeros(0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    d = scene.compute_distance(o3d.core.Tensor(points.astype(np.float32)))
    return d.numpy().astype(np.float64)


@dataclass(frozen=True, kw_only=True)
class SurfaceScores:
    """Accuracy and completeness of one reconstruction (GT units and relative to the diagonal)."""

    accuracy: float  # distance within which `accuracy_quantile` of the points lie
    accuracy_rel: float  # accuracy / GT bounding-box diagonal
    completeness: float  # share in [0, 1] of GT points (seen by >= min_views) within threshold
    threshold: float  # completeness threshold, GT units
    threshold_rel: float  # threshold / diagonal
    num_points: int  # reconstructed points evaluated
    num_gt_points: int  # GT points counted in completeness
    mean_distance: float  # mean distance of reconstructed points to the GT surface
    chamfer: float  # mean of (recon -> GT) and (GT -> recon) mean distances
    spurious_share: float  # share of reconstructed points further than 2% of the diagonal

    def as_dict(self) -> dict[str, float | int]:
        return {k: float(v) if isinstance(v, float | np.floating) else int(v) for k, v in self.__dict__.items()}


def score_points(
    points: np.ndarray,
    gt: SurfaceGroundTruth,
    *,
    threshold_rel: float = 0.006,
    accuracy_quantile: float = 0.9,
    min_views: int = 2,
    seen: np.ndarray | None = None,
) -> SurfaceScores:
    """Accuracy and completeness of ``points`` (already in the GT frame) against ``gt``.

    Args:
        points: (N, 3) reconstructed points in the GT world frame.
        gt: the ground truth.
        threshold_rel: completeness threshold as a fraction of the GT diagonal (0.6%: issue default).
        accuracy_quantile: share of points the accuracy distance covers (0.9, Middlebury).
        min_views: GT points seen by fewer cameras are not counted in completeness.
        seen: (P,) bool, the GT points that count in completeness; overrides ``min_views``.
    """
    diag = gt.diagonal
    if seen is None:
        seen = gt.visible.sum(1) >= min_views
    if len(points) == 0:
        return SurfaceScores(
            accuracy=float("inf"), accuracy_rel=float("inf"), completeness=0.0, threshold=threshold_rel * diag,
            threshold_rel=threshold_rel, num_points=0, num_gt_points=int(seen.sum()),
            mean_distance=float("inf"), chamfer=float("inf"), spurious_share=0.0,
        )
    d_rec = distances_to_mesh(points, gt.vertices, gt.triangles)
    acc = float(np.quantile(d_rec, accuracy_quantile))
    gt_pts = gt.points[seen]
    d_gt, _ = cKDTree(points).query(gt_pts, k=1, workers=-1)
    thr = threshold_rel * diag
    return SurfaceScores(
        accuracy=acc,
        accuracy_rel=acc / diag,
        completeness=float(np.mean(d_gt <= thr)) if len(gt_pts) else 0.0,
        threshold=thr,
        threshold_rel=threshold_rel,
        num_points=len(points),
        num_gt_points=len(gt_pts),
        mean_distance=float(d_rec.mean()),
        chamfer=float(0.5 * (d_rec.mean() + d_gt.mean())) if len(gt_pts) else float(d_rec.mean()),
        spurious_share=float(np.mean(d_rec > 0.02 * diag)),
    )


def apply_similarity(points: np.ndarray, s: float, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """x' = s R x + t for (N, 3) points."""
    return (s * (R @ points.T)).T + t


def icp_point_to_plane(points: np.ndarray, target: np.ndarray, *, max_distance: float, iterations: int = 30) -> np.ndarray:
    """Rigid point-to-plane ICP (Open3D, from the identity) of (N, 3) ``points`` onto (M, 3) ``target``.

    Returns:
        (4, 4) target_from_points.
    """
    import open3d as o3d

    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
    dst.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=20))
    result = o3d.pipelines.registration.registration_icp(
        src, dst, max_distance, np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations),
    )
    logger.info("ICP: fitness %.3f, inlier RMSE %.4g", result.fitness, result.inlier_rmse)
    return np.asarray(result.transformation)


def icp_refine(points: np.ndarray, gt: SurfaceGroundTruth, *, max_distance: float, iterations: int = 30) -> np.ndarray:
    """ICP of ``points`` onto the GT surface samples; returns the (4, 4) transform."""
    return icp_point_to_plane(points, gt.points, max_distance=max_distance, iterations=iterations)


def visual_hull_mask(
    points: np.ndarray,
    gt: SurfaceGroundTruth,
    cameras: list[tuple[np.ndarray, np.ndarray, tuple[int, int]]],
    *,
    dilate_px: int = 4,
    scale: float = 0.5,
) -> np.ndarray:
    """Which points lie inside the GT subject's visual hull (its silhouettes in the GT cameras).

    The ground truth is the subject alone; a reconstruction also holds the backdrop (floor,
    walls). A point is kept when, in every camera whose image it falls in, it projects inside the
    subject's silhouette dilated by ``dilate_px`` (the observation masks DTU evaluates with).

    Args:
        points: (N, 3) in the GT world frame.
        gt: the ground truth (its mesh gives the silhouettes, by ray casting).
        cameras: per camera (K (3, 3), cam_from_world (3, 4), (width, height)), COLMAP pixels.
        dilate_px: silhouette dilation in full-resolution pixels.
        scale: resolution factor of the silhouette renders.
    Returns:
        (N,) bool.
    """
    import cv2
    import open3d as o3d

    keep = np.ones(len(points), bool)
    if len(points) == 0:
        return keep
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(gt.vertices.astype(np.float32)), o3d.core.Tensor(gt.triangles.astype(np.uint32)))
    for K, cam_from_world, (w, h) in cameras:
        ws, hs = max(1, round(w * scale)), max(1, round(h * scale))
        u, v = np.meshgrid((np.arange(ws) + 0.5) / scale, (np.arange(hs) + 0.5) / scale)
        rays_cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1).reshape(-1, 3)
        R, t = cam_from_world[:, :3], cam_from_world[:, 3]
        origin = -R.T @ t
        dirs = rays_cam @ R  # R^T applied to row vectors
        rays = np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], 1).astype(np.float32)
        hit = np.isfinite(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()).reshape(hs, ws)
        sil = hit.astype(np.uint8)
        k = max(1, int(round(2 * dilate_px * scale)) + 1)
        sil = cv2.dilate(sil, np.ones((k, k), np.uint8))
        pc = points @ R.T + t
        with np.errstate(divide="ignore", invalid="ignore"):
            px = (K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]) * scale
            py = (K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]) * scale
        inside = (pc[:, 2] > 0) & (px >= 0) & (py >= 0) & (px < ws) & (py < hs)
        xi = np.clip(px[inside].astype(np.int64), 0, ws - 1)
        yi = np.clip(py[inside].astype(np.int64), 0, hs - 1)
        on = np.zeros(len(points), bool)
        on[np.nonzero(inside)[0]] = sil[yi, xi] > 0
        keep &= ~inside | on
    return keep
