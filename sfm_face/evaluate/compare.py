"""Compare a point cloud (or mesh) with a reference cloud (or mesh).

Two families of figures:

1. **Surface figures** as :mod:`sfm_face.evaluate.surface` defines them (Seitz et al. 2006):
   accuracy = 90% quantile of the cloud -> reference distances, completeness = share of reference
   points within a threshold (default 0.6% of the reference bounding-box diagonal) of the cloud,
   Chamfer = mean of both mean distances; plus RMSE / MAE of the cloud -> reference distances.
2. **Seed 003's grid protocol** (section 4.2.2-4.2.3): both clouds are projected on a plane (PCA
   fit of the reference, or given) and turned into height fields; each is interpolated onto a
   regular grid (200 x 200) with nearest / linear / cubic ``scipy.interpolate.griddata``; the
   RMSE between the two grids (eq. 4.8) is reported. The interpolation method of each cloud is the
   one with the lowest MAE (eq. 4.7) when 30% of its points are held out and interpolated from
   the other 70% (Algorithm 4).

A cross-section of both grids (seed 003's soil profiles) can be drawn to PNG.
"""

from __future__ import annotations

import enum
import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.interpolate import griddata
from scipy.spatial import cKDTree

from sfm_face.errors import ConfigError, InputError
from sfm_face.evaluate.poses import umeyama
from sfm_face.evaluate.surface import (
    SurfaceScores,
    apply_similarity,
    distances_to_mesh,
    icp_point_to_plane,
)
from sfm_face.geometry.camera import Camera
from sfm_face.workspace import atomic_path

logger = logging.getLogger(__name__)

CLOUD_SUFFIXES = (".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts")
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".gltf", ".glb")


class AlignMode(enum.StrEnum):
    """How the cloud is brought into the reference frame before comparing."""

    NONE = "none"  # already in the same frame
    ICP = "icp"  # rigid point-to-plane ICP (Chen & Medioni 1992) from the identity
    CAMERAS = "cameras"  # similarity (Umeyama 1991) of camera centres matched by image name, then ICP-free


class Interpolation(enum.StrEnum):
    """griddata method for the grid protocol."""

    AUTO = "auto"  # per cloud, the method with the lowest hold-out MAE (seed 003 Algorithm 4)
    NEAREST = "nearest"
    LINEAR = "linear"
    CUBIC = "cubic"


@dataclass(frozen=True, kw_only=True)
class CompareConfig:
    """Cloud-to-reference comparison (command `compare`)."""

    align: AlignMode = AlignMode.NONE  # alignment before comparing
    threshold_rel: float = 0.006  # completeness threshold / reference diagonal (0.6%, issue 6 and evaluate/surface.py)
    accuracy_quantile: float = 0.9  # accuracy = this quantile of cloud -> reference distances (Middlebury)
    icp_max_distance_rel: float = 0.02  # ICP correspondence distance / diagonal (2%: the spurious-point bound of surface.py)
    grid_size: int = 200  # cells per side of the comparison grid (seed 003: 200 x 200)
    interpolation: Interpolation = Interpolation.AUTO  # griddata method for both clouds (AUTO: best per cloud)
    holdout: float = 0.3  # share of points held out by the interpolation check (seed 003: 7:3 split)
    max_grid_points: int = 60000  # clouds are subsampled to this many points for griddata (Delaunay cost)
    seed: int = 0  # RNG seed of the hold-out split and subsampling
    plane_normal: tuple[float, float, float] | None = None  # projection plane normal; None = PCA of the reference
    plane_point: tuple[float, float, float] | None = None  # a point of the plane; None = reference centroid

    def __post_init__(self) -> None:
        if not 0 < self.holdout < 1:
            raise ConfigError(f"holdout={self.holdout}: the held-out share must be in (0, 1), e.g. 0.3")
        if self.grid_size < 2:
            raise ConfigError(f"grid_size={self.grid_size}: the grid needs at least 2 cells per side (default 200)")
        if self.threshold_rel <= 0:
            raise ConfigError(f"threshold_rel={self.threshold_rel}: must be positive (default 0.006)")


@dataclass(frozen=True, kw_only=True)
class Geometry:
    """Points of a cloud, or vertices + triangles of a mesh."""

    points: np.ndarray  # (N, 3) float64 points (mesh: vertices)
    colors: np.ndarray | None = None  # (N, 3) float64 in [0, 1], when the file has colours
    triangles: np.ndarray | None = None  # (F, 3) int32, meshes only

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal."""
        return float(np.linalg.norm(self.points.max(0) - self.points.min(0)))


def read_geometry(path: str | Path) -> Geometry:
    """Read a cloud (PLY, PCD, XYZ) or a mesh (PLY/OBJ/OFF/STL with faces) with Open3D.

    Raises:
        InputError: missing file, unknown format, unreadable or empty file.
    """
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: no such cloud/mesh file; give a .ply or .pcd")
    suffix = path.suffix.lower()
    if suffix not in CLOUD_SUFFIXES + MESH_SUFFIXES:
        raise InputError(f"{path}: unknown format {suffix!r}; give a .ply or .pcd (or {', '.join(MESH_SUFFIXES[1:])} meshes)")
    if suffix in MESH_SUFFIXES:
        mesh = o3d.io.read_triangle_mesh(str(path))
        if len(mesh.triangles) > 0:
            cols = np.asarray(mesh.vertex_colors, np.float64) if mesh.has_vertex_colors() else None
            return Geometry(points=np.asarray(mesh.vertices, np.float64), colors=cols,
                            triangles=np.asarray(mesh.triangles, np.int32))
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(f"{path}: mesh file without triangles; give a mesh with faces or a .ply/.pcd cloud")
    pc = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pc.points, np.float64)
    if len(pts) == 0:
        raise InputError(f"{path}: no points could be read (empty or not a valid {suffix[1:].upper()} file); check the file")
    if not np.all(np.isfinite(pts)):
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        if len(pts) == 0:
            raise InputError(f"{path}: all points are NaN/inf; check the file")
    cols = np.asarray(pc.colors, np.float64) if pc.has_colors() else None
    return Geometry(points=pts, colors=cols if cols is None or len(cols) == len(pts) else None)


def _as_geometry(x: Geometry | np.ndarray, what: str) -> Geometry:
    if isinstance(x, Geometry):
        g = x
    else:
        arr = np.asarray(x, np.float64)
        if arr.ndim != 2 or arr.shape[1] != 3:
            raise InputError(f"{what}: expected (N, 3) points, got shape {arr.shape}")
        g = Geometry(points=arr)
    if len(g.points) < 3:
        raise InputError(f"{what}: {len(g.points)} points; a comparison needs at least 3")
    return g


# ----------------------------------------------------------------------------- distances


@dataclass(frozen=True, kw_only=True)
class DistanceFigures:
    """Cloud -> reference distances and the surface scores built on them."""

    scores: SurfaceScores  # accuracy, completeness, Chamfer (as evaluate/surface.py)
    rmse: float  # sqrt(mean d^2) of cloud -> reference distances
    mae: float  # mean |d| of cloud -> reference distances (= scores.mean_distance)
    median: float  # median cloud -> reference distance


def cloud_to_reference_distances(points: np.ndarray, reference: Geometry) -> np.ndarray:
    """(N,) distance of each point to the reference surface (mesh: exact; cloud: nearest point)."""
    if reference.triangles is not None:
        return distances_to_mesh(points, reference.points, reference.triangles)
    d, _ = cKDTree(reference.points).query(points, k=1, workers=-1)
    return np.asarray(d, np.float64)


def distance_figures(points: np.ndarray, reference: Geometry, *, threshold_rel: float = 0.006,
                     accuracy_quantile: float = 0.9) -> DistanceFigures:
    """Accuracy / completeness / Chamfer (Seitz et al. 2006, as evaluate/surface.py) and RMSE / MAE.

    Completeness counts the reference points (mesh: vertices) within ``threshold_rel`` x diagonal
    of ``points``; the diagonal is the reference bounding box's.

    Args:
        points: (N, 3) cloud in the reference frame.
        reference: the reference cloud or mesh.
    """
    diag = reference.diagonal
    d_rec = cloud_to_reference_distances(points, reference)
    d_ref, _ = cKDTree(points).query(reference.points, k=1, workers=-1)
    thr = threshold_rel * diag
    acc = float(np.quantile(d_rec, accuracy_quantile))
    scores = SurfaceScores(
        accuracy=acc, accuracy_rel=acc / diag, completeness=float(np.mean(d_ref <= thr)), threshold=thr,
        threshold_rel=threshold_rel, num_points=len(points), num_gt_points=len(reference.points),
        mean_distance=float(d_rec.mean()), chamfer=float(0.5 * (d_rec.mean() + d_ref.mean())),
        spurious_share=float(np.mean(d_rec > 0.02 * diag)),
    )
    return DistanceFigures(scores=scores, rmse=float(np.sqrt(np.mean(d_rec**2))), mae=float(d_rec.mean()),
                           median=float(np.median(d_rec)))


# ----------------------------------------------------------------------------- alignment


def align_icp(points: np.ndarray, reference: Geometry, *, max_distance: float, iterations: int = 50) -> np.ndarray:
    """(4, 4) rigid transform reference_from_cloud by point-to-plane ICP (Open3D), from the identity."""
    return icp_point_to_plane(points, reference.points, max_distance=max_distance, iterations=iterations)


def read_cameras(path: str | Path) -> dict[str, Camera]:
    """Camera poses by image file name: a COLMAP model folder or a Middlebury ``*_par.txt``."""
    from sfm_face.evaluate.poses import poses_from_reconstruction, read_middlebury_par

    path = Path(path)
    if path.is_dir():
        import pycolmap

        try:
            rec = pycolmap.Reconstruction(str(path))
        except Exception as exc:  # pycolmap raises plain RuntimeError/ValueError
            raise InputError(f"{path}: not a readable COLMAP model ({exc}); give a sparse model folder") from None
        return {Path(k).name: v for k, v in poses_from_reconstruction(rec).items()}
    if path.is_file():
        return {Path(k).name: v for k, v in read_middlebury_par(path).items()}
    raise InputError(f"{path}: no such camera file/folder; give a COLMAP model folder or a Middlebury *_par.txt")


def align_by_cameras(cloud_cameras: dict[str, Camera], reference_cameras: dict[str, Camera]) -> tuple[float, np.ndarray, np.ndarray]:
    """Similarity reference_from_cloud (s, R, t) from camera centres shared by name (Umeyama 1991)."""
    names = sorted(set(cloud_cameras) & set(reference_cameras))
    if len(names) < 3:
        raise InputError(f"--align cameras: {len(names)} images shared by both camera sets, need >= 3; check the image names")
    src = np.array([cloud_cameras[n].centre for n in names])
    dst = np.array([reference_cameras[n].centre for n in names])
    return umeyama(src, dst)


# ----------------------------------------------------------------------------- grid protocol (seed 003)


def fit_plane(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PCA plane: (origin (3,), axes (3, 3)) with rows u, v (in-plane) and n (normal, least variance)."""
    origin = points.mean(0)
    _, _, vt = np.linalg.svd(points - origin, full_matrices=False)
    axes = vt.copy()
    if np.linalg.det(axes) < 0:
        axes[2] *= -1
    return origin, axes


def plane_from_normal(normal: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(origin, axes) of the plane with the given normal (any in-plane basis)."""
    n = np.asarray(normal, float)
    if np.linalg.norm(n) == 0:
        raise ConfigError("plane normal is zero; give a non-zero normal such as 0,0,1")
    n = n / np.linalg.norm(n)
    a = np.eye(3)[np.argmin(np.abs(n))]
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return np.asarray(origin, float), np.stack([u, np.cross(n, u), n])


def to_heightfield(points: np.ndarray, origin: np.ndarray, axes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Plane coordinates (N, 2) and heights (N,) of points over the plane (origin, axes)."""
    local = (points - origin) @ axes.T
    return local[:, :2], local[:, 2]


def interpolation_check(uv: np.ndarray, h: np.ndarray, *, holdout: float = 0.3, seed: int = 0) -> dict[str, float]:
    """Seed 003 Algorithm 4: MAE (eq. 4.7) of each griddata method predicting held-out heights.

    Held-out points outside the convex hull of the training points (where linear/cubic give NaN)
    are left out for every method, so the three MAE are over the same points.

    Args:
        uv: (N, 2) plane coordinates; h: (N,) heights.
        holdout: share held out (0.3: the 7:3 split).
    Returns:
        {"nearest": MAE, "linear": MAE, "cubic": MAE}.
    """
    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(h))
    n_test = max(1, int(round(holdout * len(h))))
    test, train = perm[:n_test], perm[n_test:]
    preds = {m: griddata(uv[train], h[train], uv[test], method=m) for m in ("nearest", "linear", "cubic")}
    ok = np.isfinite(preds["linear"]) & np.isfinite(preds["cubic"])
    if not ok.any():
        raise InputError("interpolation check: no held-out point inside the hull of the others; the cloud is degenerate (collinear?)")
    return {m: float(np.mean(np.abs(p[ok] - h[test][ok]))) for m, p in preds.items()}


@dataclass(frozen=True, kw_only=True)
class GridComparison:
    """Seed 003 eq. 4.8 on a regular grid of the projection plane."""

    rmse: float  # RMSE of cloud height - reference height over the common cells
    mae: float  # mean |difference| over the common cells
    bias: float  # mean signed difference (cloud - reference) along the plane normal
    cells: int  # grid cells where both interpolations are defined
    method_cloud: str  # griddata method used for the cloud
    method_reference: str  # griddata method used for the reference
    mae_cloud: dict[str, float] = field(default_factory=dict)  # interpolation check of the cloud (method -> MAE)
    mae_reference: dict[str, float] = field(default_factory=dict)  # interpolation check of the reference
    u: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # (G,) grid coordinates along u
    v: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))  # (G,) grid coordinates along v
    z_cloud: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))  # (G, G) heights, NaN = outside
    z_reference: np.ndarray = field(repr=False, default_factory=lambda: np.zeros((0, 0)))  # (G, G)

    def as_dict(self) -> dict[str, Any]:
        return {"rmse": self.rmse, "mae": self.mae, "bias": self.bias, "cells": self.cells,
                "method_cloud": self.method_cloud, "method_reference": self.method_reference,
                "holdout_mae_cloud": self.mae_cloud, "holdout_mae_reference": self.mae_reference}


def _subsample(x: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    return x if len(x) <= n else x[rng.choice(len(x), n, replace=False)]


def grid_comparison(points: np.ndarray, reference: np.ndarray, config: CompareConfig | None = None, *,
                    origin: np.ndarray | None = None, axes: np.ndarray | None = None) -> GridComparison:
    """Seed 003's protocol: both clouds as height fields over one plane, on a grid, RMSE between them.

    The grid spans the overlap of both clouds' plane bounding boxes; cells outside either cloud's
    convex hull are ignored (for every method, so methods are compared on the same cells).

    Args:
        points: (N, 3) cloud, in the reference frame.
        reference: (M, 3) reference points.
        config: grid size, interpolation, hold-out share.
        origin, axes: the plane (see :func:`fit_plane`); default: config's plane, else PCA of the reference.
    """
    config = config or CompareConfig()
    rng = np.random.default_rng(config.seed)
    if origin is None or axes is None:
        if config.plane_normal is not None:
            origin, axes = plane_from_normal(np.array(config.plane_normal), np.array(config.plane_point) if config.plane_point else reference.mean(0))
        else:
            origin, axes = fit_plane(reference)
    pts = _subsample(points, config.max_grid_points, rng)
    ref = _subsample(reference, config.max_grid_points, rng)
    uv_c, h_c = to_heightfield(pts, origin, axes)
    uv_r, h_r = to_heightfield(ref, origin, axes)
    lo = np.maximum(uv_c.min(0), uv_r.min(0))
    hi = np.minimum(uv_c.max(0), uv_r.max(0))
    if np.any(hi <= lo):
        raise InputError("the cloud and the reference do not overlap on the projection plane; align them first (--align icp/cameras)")
    mae_c: dict[str, float] = {}
    mae_r: dict[str, float] = {}
    if config.interpolation == Interpolation.AUTO:
        mae_c = interpolation_check(uv_c, h_c, holdout=config.holdout, seed=config.seed)
        mae_r = interpolation_check(uv_r, h_r, holdout=config.holdout, seed=config.seed)
        m_c, m_r = min(mae_c, key=mae_c.__getitem__), min(mae_r, key=mae_r.__getitem__)
    else:
        m_c = m_r = str(config.interpolation)
    u = np.linspace(lo[0], hi[0], config.grid_size)
    v = np.linspace(lo[1], hi[1], config.grid_size)
    gu, gv = np.meshgrid(u, v)
    cells = np.column_stack([gu.ravel(), gv.ravel()])
    z_c = griddata(uv_c, h_c, cells, method=m_c)
    z_r = griddata(uv_r, h_r, cells, method=m_r)
    inside = np.isfinite(griddata(uv_c, h_c, cells, method="linear") if m_c != "linear" else z_c)
    inside &= np.isfinite(griddata(uv_r, h_r, cells, method="linear") if m_r != "linear" else z_r)
    inside &= np.isfinite(z_c) & np.isfinite(z_r)
    if not inside.any():
        raise InputError("no grid cell lies inside both clouds; align them first (--align icp/cameras)")
    z_c = np.where(inside, z_c, np.nan)
    z_r = np.where(inside, z_r, np.nan)
    diff = (z_c - z_r)[inside]
    g = config.grid_size
    return GridComparison(
        rmse=float(np.sqrt(np.mean(diff**2))), mae=float(np.mean(np.abs(diff))), bias=float(diff.mean()),
        cells=int(inside.sum()), method_cloud=m_c, method_reference=m_r, mae_cloud=mae_c, mae_reference=mae_r,
        u=u, v=v, z_cloud=z_c.reshape(g, g), z_reference=z_r.reshape(g, g),
    )


def profile_plot(grid: GridComparison, path: str | Path, *, row: int | None = None, labels: tuple[str, str] = ("cloud", "reference")) -> Path:
    """Cross-section (seed 003's soil profiles): heights of both grids along u at one grid row, as PNG.

    Args:
        grid: a :class:`GridComparison`.
        path: PNG file (written atomically).
        row: grid row (index along v); default: the row with the most common cells.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = np.isfinite(grid.z_cloud) & np.isfinite(grid.z_reference)
    if row is None:
        row = int(np.argmax(ok.sum(1)))
    fig, ax = plt.subplots(figsize=(8, 3.5), dpi=120)
    ax.plot(grid.u, grid.z_reference[row], label=labels[1], lw=1.5)
    ax.plot(grid.u, grid.z_cloud[row], label=labels[0], lw=1.0)
    ax.set_xlabel("u (along the plane)")
    ax.set_ylabel("height over the plane")
    ax.set_title(f"cross-section at v = {grid.v[row]:.4g}; grid RMSE {grid.rmse:.4g}")
    ax.legend()
    fig.tight_layout()
    path = Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- entry points


@dataclass(frozen=True, kw_only=True)
class CompareReport:
    """Everything `compare` measures."""

    distances: DistanceFigures  # accuracy / completeness / Chamfer / RMSE / MAE
    grid: GridComparison  # seed 003 grid RMSE
    transform: np.ndarray  # (4, 4) reference_from_cloud applied before comparing (scale folded in)
    diagonal: float  # reference bounding-box diagonal

    def as_dict(self) -> dict[str, Any]:
        return {
            **self.distances.scores.as_dict(), "rmse": self.distances.rmse, "mae": self.distances.mae,
            "median_distance": self.distances.median, "diagonal": self.diagonal,
            "grid": self.grid.as_dict(), "transform": self.transform.tolist(),
        }


def compare_points(points: np.ndarray | Geometry, reference: np.ndarray | Geometry, config: CompareConfig | None = None, *,
                   cloud_cameras: dict[str, Camera] | None = None,
                   reference_cameras: dict[str, Camera] | None = None) -> CompareReport:
    """Compare arrays (or :class:`Geometry`): align, distance figures, seed 003 grid RMSE.

    E.g. a stereo cloud against the multi-view dense cloud:
    ``compare_points(result.points_in_world, read_geometry("dense.ply"))``.

    Args:
        points: (N, 3) cloud (or Geometry).
        reference: (M, 3) reference (or Geometry, possibly a mesh).
        config: options (alignment, thresholds, grid).
        cloud_cameras, reference_cameras: poses by image name for ``align=cameras``.
    """
    config = config or CompareConfig()
    cloud = _as_geometry(points, "cloud")
    ref = _as_geometry(reference, "reference")
    pts = cloud.points
    T = np.eye(4)
    if config.align == AlignMode.CAMERAS:
        if cloud_cameras is None or reference_cameras is None:
            raise ConfigError("--align cameras needs --cloud-cameras and --reference-cameras (COLMAP folders or *_par.txt)")
        s, R, t = align_by_cameras(cloud_cameras, reference_cameras)
        pts = apply_similarity(pts, s, R, t)
        T[:3, :3], T[:3, 3] = s * R, t
    elif config.align == AlignMode.ICP:
        T = align_icp(pts, ref, max_distance=config.icp_max_distance_rel * ref.diagonal)
        pts = pts @ T[:3, :3].T + T[:3, 3]
    dist = distance_figures(pts, ref, threshold_rel=config.threshold_rel, accuracy_quantile=config.accuracy_quantile)
    grid = grid_comparison(pts, ref.points, config)
    return CompareReport(distances=dist, grid=grid, transform=T, diagonal=ref.diagonal)


def _in_sparse_frame(geometry: Geometry, path: Path) -> Geometry:
    """A workspace's ``mesh/`` or ``texture/`` file (in the model frame of its ``orientation.json``) in sparse/0's frame,
    that of the workspace's cameras (``--cloud-cameras WS/sparse/0``); any other file as it is."""
    from sfm_face.geometry import frame

    folder = path.resolve().parent
    if folder.name not in ("mesh", "texture"):
        return geometry
    if frame.read(folder.parent) is None:
        return geometry
    logger.info("%s: in the model frame of %s/orientation.json; compared in sparse/0's frame", path, folder.parent)
    return replace(geometry, points=frame.in_colmap(folder.parent, geometry.points))


def run(cloud_path: str | Path, reference_path: str | Path, config: CompareConfig, *, output: str | Path | None = None,
        cloud_cameras: str | Path | None = None, reference_cameras: str | Path | None = None) -> CompareReport:
    """The ``compare`` command: read both files, compare, write ``compare.json`` + ``profile.png`` to ``output``."""
    cloud, ref = read_geometry(cloud_path), read_geometry(reference_path)
    if config.align == AlignMode.CAMERAS:  # the cameras are sparse/0's: so must the workspace's mesh be
        cloud = _in_sparse_frame(cloud, Path(cloud_path))
    cams_c = read_cameras(cloud_cameras) if cloud_cameras is not None else None
    cams_r = read_cameras(reference_cameras) if reference_cameras is not None else None
    report = compare_points(cloud, ref, config, cloud_cameras=cams_c, reference_cameras=cams_r)
    if output is not None:
        out = Path(output)
        out.mkdir(parents=True, exist_ok=True)
        data = {"cloud": str(cloud_path), "reference": str(reference_path), **report.as_dict()}
        with atomic_path(out / "compare.json") as tmp:
            tmp.write_text(json.dumps(data, indent=1), encoding="utf-8")
        profile_plot(report.grid, out / "profile.png", labels=(Path(cloud_path).name, Path(reference_path).name))
    return report
