"""The oriented point cloud that is meshed: dense/points.ply, else the sparse model's points.

Normals of the sparse points are estimated by PCA of their k nearest neighbours (Hoppe et al.
1992) and flipped to face the mean direction towards the cameras that observed each point, so
that Poisson's indicator function (Kazhdan et al. 2006) has a consistent inside. Dense clouds
keep their own normals (a PMVS patch faces the images it was found in): only a normal that faces
none of the cameras the point lies in front of is flipped. Flipping towards the *mean* direction to
those cameras (the rule for the sparse points) turned the normals of the surface that only an outer
phone sees obliquely (the side of a neck, a flank) inside out: on the demo it flipped 9.9% of the dense
normals and left 11.9% on the wrong side of the true surface (1.9% before), on Spot 15.4% and 16.1%
(1.2%); Poisson made inside-out sheets and low-density holes of them (docs/surface.md, "Normals that face their phones").
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError, ReconstructionError
from sfm_face.geometry.ply import check_ply
from sfm_face.surface.config import CloudSource, MeshConfig, NormalOrientation
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class OrientedCloud:
    """Points with unit normals (and optional colours) in the world frame of the sparse model."""

    points: NDArray[np.float64]  # (N, 3) points_in_world
    normals: NDArray[np.float64]  # (N, 3) unit normals, pointing out of the subject (towards the cameras)
    colours: NDArray[np.float64] | None  # (N, 3) RGB in [0, 1], or None
    source: str  # "dense" or "sparse" or a file name


@dataclass(frozen=True, kw_only=True)
class CameraCentres:
    """Registered cameras of the sparse model, for orientation and the subject region."""

    centres: NDArray[np.float64]  # (C, 3) camera centres in the world
    axes: NDArray[np.float64]  # (C, 3) optical axes (unit, world)
    half_frame_tan: float  # min over cameras of (min(W, H) / 2) / focal: tangent of the narrowest half field of view


def dense_path(workspace: Workspace) -> Path:
    """``WS/dense/points.ply`` (written by `sfm-face dense`; :attr:`Workspace.dense_points_path`)."""
    return workspace.dense_points_path


def camera_centres(rec: object) -> CameraCentres:
    """Centres and optical axes of the registered images of ``rec``."""
    c, a, h = [], [], []
    for im in rec.images.values():  # type: ignore[attr-defined]
        if not im.has_pose:
            continue
        m = np.asarray(im.cam_from_world().matrix(), np.float64)
        c.append(-m[:, :3].T @ m[:, 3])
        a.append(m[2, :3])
        k = np.asarray(im.camera.calibration_matrix(), np.float64)
        h.append(0.5 * min(im.camera.width, im.camera.height) / max(k[0, 0], k[1, 1]))
    return CameraCentres(centres=np.array(c).reshape(-1, 3), axes=np.array(a).reshape(-1, 3), half_frame_tan=min(h, default=1.0))


def convergence_point(cams: CameraCentres) -> NDArray[np.float64] | None:
    """The point nearest (least squares) to all optical axes; None when they are near parallel.

    Args:
        cams: C >= 2 cameras.
    Returns:
        (3,) point, or None.
    """
    if len(cams.centres) < 2:
        return None
    proj = np.eye(3)[None] - cams.axes[:, :, None] * cams.axes[:, None, :]  # (C, 3, 3)
    m = proj.sum(0)
    b = np.einsum("cij,cj->i", proj, cams.centres)
    if np.linalg.cond(m) > 1e4:
        return None
    p = np.linalg.solve(m, b)
    # behind the cameras means the axes diverge: no subject in common
    if np.median(np.einsum("ci,ci->c", p - cams.centres, cams.axes)) <= 0:
        return None
    return p


def estimate_normals(points: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """Unoriented unit normals by PCA of the k nearest neighbours (Open3D; Hoppe et al. 1992).

    Args:
        points: (N, 3).
        k: neighbours.
    Returns:
        (N, 3) unit normals (sign arbitrary).
    """
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=max(3, min(k, len(points) - 1))))
    return np.asarray(pcd.normals, np.float64).copy()


def orient_towards(normals: NDArray[np.float64], towards: NDArray[np.float64]) -> NDArray[np.float64]:
    """Flip each normal whose dot product with ``towards`` (N, 3) is negative."""
    flip = np.einsum("ij,ij->i", normals, towards) < 0
    out = normals.copy()
    out[flip] *= -1.0
    return out


def orient_to_face_a_camera(points: NDArray[np.float64], normals: NDArray[np.float64], cams: CameraCentres) -> NDArray[np.float64]:
    """The (N, 3) normals of the (N, 3) points, each flipped only when it faces none of the cameras the point lies in front of."""
    faces = np.zeros(len(points), bool)
    front = np.zeros(len(points), bool)
    for c, a in zip(cams.centres, cams.axes, strict=True):
        d = c - points
        ahead = (-(d @ a)) > 0
        front |= ahead
        faces |= ahead & (np.einsum("ij,ij->i", normals, d) > 0)
    out = normals.copy()
    out[front & ~faces] *= -1.0
    return out


def _sparse_cloud(rec: object, config: MeshConfig) -> OrientedCloud:
    cams = camera_centres(rec)
    pts3d = rec.points3D  # type: ignore[attr-defined]
    ids = list(pts3d)
    if not ids:
        raise ReconstructionError("sparse/0 has no 3D points; rerun `sfm-face sparse` with more overlapping photos")
    image_ids = [i for i, im in rec.images.items() if im.has_pose]  # type: ignore[attr-defined]
    centre_of = {iid: cams.centres[k] for k, iid in enumerate(image_ids)}
    points = np.array([pts3d[p].xyz for p in ids], np.float64)
    colours = np.array([pts3d[p].color for p in ids], np.float64) / 255.0
    # mean unit direction to the observing cameras (track lengths are small: 2-4 for phones)
    lengths = np.array([pts3d[p].track.length() for p in ids], np.int64)
    owners = np.repeat(np.arange(len(ids)), lengths)
    centres = np.array([centre_of[e.image_id] for p in ids for e in pts3d[p].track.elements], np.float64).reshape(-1, 3)
    d = centres - points[owners]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    towards = np.zeros_like(points)
    np.add.at(towards, owners, d)
    normals = estimate_normals(points, config.normal_neighbours) if len(points) >= 3 else towards
    return OrientedCloud(points=points, normals=orient_towards(normals, towards), colours=colours, source="sparse")


def _towards_visible_cameras(points: NDArray[np.float64], cams: CameraCentres) -> NDArray[np.float64]:
    """Sum of unit directions to the cameras each point lies in front of (N, 3)."""
    out = np.zeros_like(points)
    for c, a in zip(cams.centres, cams.axes, strict=True):  # a handful of cameras, vectorised over points
        d = c - points
        dist = np.linalg.norm(d, axis=1, keepdims=True)
        front = (-(d @ a)) > 0
        out += np.where(front[:, None], d / np.maximum(dist, 1e-12), 0.0)
    return out


def read_cloud_ply(path: Path) -> OrientedCloud:
    """Read an oriented PLY cloud (x y z nx ny nz [red green blue]).

    Raises:
        InputError: unreadable, empty or without normals.
    """
    import open3d as o3d

    if not path.exists():
        raise InputError(f"{path}: no such point cloud; run `sfm-face dense` or give a PLY with x y z nx ny nz")
    if path.suffix.lower() == ".ply":
        check_ply(path, fix="rerun `sfm-face dense WS --overwrite`")
    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, np.float64)
    if len(pts) == 0:
        raise InputError(f"{path}: the point cloud is empty or unreadable; rerun `sfm-face dense` or check the file")
    nrm = np.asarray(pcd.normals, np.float64) if pcd.has_normals() else np.zeros((0, 3))
    if len(nrm) != len(pts) or not np.any(np.linalg.norm(nrm, axis=1) > 0.5):
        raise InputError(f"{path}: the cloud has no normals (nx ny nz); estimate them (e.g. `sfm-face dense`) or use --source sparse")
    col = np.asarray(pcd.colors, np.float64) if pcd.has_colors() else None
    return OrientedCloud(points=pts, normals=nrm, colours=col, source=path.name)


def load_cloud(workspace: Workspace, config: MeshConfig, rec: object | None) -> tuple[OrientedCloud, CameraCentres | None]:
    """The cloud to mesh, oriented towards the cameras (see module docstring).

    Args:
        workspace: the workspace.
        config: options (source, normal neighbours).
        rec: the sparse model (pycolmap.Reconstruction) or None when there is none.
    Returns:
        The cloud and the cameras (None without a sparse model).
    """
    dense = dense_path(workspace)
    cams = camera_centres(rec) if rec is not None else None
    use_dense = config.source == CloudSource.DENSE or (config.source == CloudSource.AUTO and dense.exists())
    if use_dense:
        cloud = read_cloud_ply(dense)
        normals = cloud.normals / np.maximum(np.linalg.norm(cloud.normals, axis=1, keepdims=True), 1e-12)
        if cams is not None and len(cams.centres) and config.dense_orientation == NormalOrientation.MEAN:
            normals = orient_towards(normals, _towards_visible_cameras(cloud.points, cams))
        elif cams is not None and len(cams.centres):
            normals = orient_to_face_a_camera(cloud.points, normals, cams)
        cloud = OrientedCloud(points=cloud.points, normals=normals, colours=cloud.colours, source="dense")
        return cloud, cams
    if rec is None:
        raise InputError(f"{workspace.sparse_model_dir(0)}: no sparse model and no {dense}; run `sfm-face sparse` first")
    return _sparse_cloud(rec, config), cams


def subject_box(points: NDArray[np.float64], cams: CameraCentres | None, config: MeshConfig) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Robust axis-aligned bounds of the subject: points near the axes' convergence, per-axis quantiles, margin.

    Args:
        points: (N, 3) cloud.
        cams: the cameras (None: no sphere prefilter).
        config: crop options.
    Returns:
        (3,) lower and (3,) upper corner.
    """
    sel = points
    if cams is not None:
        p = convergence_point(cams)
        if p is not None:
            dist = float(np.median(np.linalg.norm(cams.centres - p, axis=1)))
            radius = config.subject_radius_frames * cams.half_frame_tan * dist
            near = np.linalg.norm(points - p, axis=1) <= radius
            if near.sum() >= config.min_points:
                sel = points[near]
            else:
                logger.warning("mesh: only %d points within %.3g of the cameras' focus; using the whole cloud", int(near.sum()), radius)
    q = config.crop_quantile
    lo, hi = np.quantile(sel, q, axis=0), np.quantile(sel, 1.0 - q, axis=0)
    margin = config.crop_margin_rel * float(np.linalg.norm(hi - lo))
    return lo - margin, hi + margin


def crop(cloud: OrientedCloud, lo: NDArray[np.float64], hi: NDArray[np.float64]) -> OrientedCloud:
    """The points of ``cloud`` inside the box [lo, hi]."""
    keep = np.all((cloud.points >= lo) & (cloud.points <= hi), axis=1)
    return OrientedCloud(
        points=cloud.points[keep], normals=cloud.normals[keep],
        colours=None if cloud.colours is None else cloud.colours[keep], source=cloud.source,
    )
