"""Plain-array views of a workspace's artifacts, for plots, renders and the run report.

Every loader returns ``None`` (or an empty structure) when the artifact is absent, so that the
report and the notebooks can say "not run" instead of failing: the dense, mesh and texture stages
may not have run yet.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class SparseScene:
    """A sparse model as arrays (COLMAP conventions, docs/conventions.md).

    | field | shape | what |
    |---|---|---|
    | ``names`` | (N,) | image names, sorted |
    | ``cam_from_world_R`` | (N, 3, 3) float64 | rotations, ``x_cam = R x_world + t`` |
    | ``cam_from_world_t`` | (N, 3) float64 | translations |
    | ``K`` | (N, 3, 3) float64 | pinhole part of each camera (distortion ignored: plots only) |
    | ``sizes`` | (N, 2) int64 | width, height in pixels |
    | ``points_in_world`` | (M, 3) float64 | 3D points |
    | ``colours`` | (M, 3) uint8 | RGB of each point |
    | ``track_lengths`` | (M,) int64 | observations of each point |
    | ``observation_errors`` | (O,) float64 | reprojection error of every observation, px |
    | ``image_errors`` | (N,) float64 | mean reprojection error of each image's observations, px (nan: none) |
    | ``image_observations`` | (N,) int64 | observations (2D-3D) of each image |
    """

    names: list[str]
    cam_from_world_R: NDArray[np.float64]
    cam_from_world_t: NDArray[np.float64]
    K: NDArray[np.float64]
    sizes: NDArray[np.int64]
    points_in_world: NDArray[np.float64]
    colours: NDArray[np.uint8]
    track_lengths: NDArray[np.int64]
    observation_errors: NDArray[np.float64]
    image_errors: NDArray[np.float64]
    image_observations: NDArray[np.int64]

    @property
    def centres_in_world(self) -> NDArray[np.float64]:
        """(N, 3) camera centres ``C = -R^T t``."""
        return -np.einsum("nji,nj->ni", self.cam_from_world_R, self.cam_from_world_t)

    @property
    def up_in_world(self) -> NDArray[np.float64]:
        """(3,) unit vector: minus the mean camera y axis (phones are held upright, y points down)."""
        up = -self.cam_from_world_R[:, 1, :].mean(axis=0)
        n = np.linalg.norm(up)
        return up / n if n > 1e-9 else np.array([0.0, 1.0, 0.0])

    def subject_centre(self) -> NDArray[np.float64]:
        """(3,) the point nearest to all optical axes in the least-squares sense (what the phones
        look at); the median of the points when fewer than 2 cameras or the axes are parallel."""
        fallback = np.median(self.points_in_world, axis=0) if len(self.points_in_world) else np.zeros(3)
        if len(self.names) < 2:
            return fallback
        d = self.cam_from_world_R[:, 2, :]  # optical axes in the world
        P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # projectors orthogonal to each axis
        A, b = P.sum(0), np.einsum("nij,nj->i", P, self.centres_in_world)
        if np.linalg.cond(A) > 1e8:
            return fallback
        return np.linalg.solve(A, b)

    def subject_mask(self, factor: float = 1.0) -> NDArray[np.bool_]:
        """(M,) bool: points within ``factor`` times the mean camera-to-subject distance of
        :meth:`subject_centre` (drops the far background that dominates the extent)."""
        if len(self.names) < 2:
            return np.ones(len(self.points_in_world), bool)
        c = self.subject_centre()
        r = factor * float(np.linalg.norm(self.centres_in_world - c, axis=1).mean())
        return np.linalg.norm(self.points_in_world - c, axis=1) <= r


@dataclass(frozen=True, kw_only=True)
class TriMesh:
    """A triangle mesh as arrays: ``vertices`` (V, 3) float64, ``triangles`` (F, 3) int64,
    ``colours`` (V, 3) float64 in [0, 1] or None."""

    vertices: NDArray[np.float64]
    triangles: NDArray[np.int64]
    colours: NDArray[np.float64] | None


@dataclass(frozen=True, kw_only=True)
class MatchMatrix:
    """Matches per image pair from ``matches.npz``: ``inliers`` and ``putative`` (N, N) int64,
    symmetric, zero on the diagonal; ``verified`` (N, N) bool."""

    names: list[str]
    inliers: NDArray[np.int64]
    putative: NDArray[np.int64]
    verified: NDArray[np.bool_]


def load_sparse(model_dir: str | Path) -> SparseScene | None:
    """Read a COLMAP model folder (binary or text) into a :class:`SparseScene`; None if absent.

    Per-observation errors are recomputed by projecting each 3D point with the image's full
    camera model (distortion included), so they match COLMAP's own ``mean_reprojection_error``.
    """
    import pycolmap  # sfm_face (hence cv2) is already imported: the order matters, see __init__.py

    model_dir = Path(model_dir)
    if not (model_dir / "images.bin").exists() and not (model_dir / "images.txt").exists():
        return None
    rec = pycolmap.Reconstruction(str(model_dir))
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    point_ids = sorted(rec.points3D.keys())
    xyz = np.array([rec.points3D[i].xyz for i in point_ids], np.float64).reshape(-1, 3)
    colours = np.array([rec.points3D[i].color for i in point_ids], np.uint8).reshape(-1, 3)
    tracks = np.array([rec.points3D[i].track.length() for i in point_ids], np.int64)
    index_of = {pid: k for k, pid in enumerate(point_ids)}

    Rs, ts, Ks, sizes, img_err, img_obs, all_err = [], [], [], [], [], [], []
    for im in images:
        cam = im.camera
        T = im.cam_from_world()
        R, t = np.asarray(T.rotation.matrix()), np.asarray(T.translation)
        Rs.append(R)
        ts.append(t)
        Ks.append(np.asarray(cam.calibration_matrix()))
        sizes.append((cam.width, cam.height))
        obs = [(p.xy, index_of[p.point3D_id]) for p in im.points2D if p.has_point3D() and p.point3D_id in index_of]
        if obs:
            xy = np.array([o[0] for o in obs], np.float64)
            pc = xyz[[o[1] for o in obs]] @ R.T + t
            proj = np.asarray(cam.img_from_cam(pc), np.float64)
            err = np.linalg.norm(proj - xy, axis=1)
            err = err[np.isfinite(err)]
        else:
            err = np.zeros(0)
        all_err.append(err)
        img_err.append(float(err.mean()) if len(err) else float("nan"))
        img_obs.append(len(err))
    n = len(images)
    return SparseScene(
        names=[im.name for im in images],
        cam_from_world_R=np.array(Rs, np.float64).reshape(n, 3, 3),
        cam_from_world_t=np.array(ts, np.float64).reshape(n, 3),
        K=np.array(Ks, np.float64).reshape(n, 3, 3),
        sizes=np.array(sizes, np.int64).reshape(n, 2),
        points_in_world=xyz,
        colours=colours,
        track_lengths=tracks,
        observation_errors=np.concatenate(all_err) if all_err else np.zeros(0),
        image_errors=np.array(img_err, np.float64),
        image_observations=np.array(img_obs, np.int64),
    )


def load_matches(path: str | Path) -> MatchMatrix | None:
    """Per-pair match counts from ``matches.npz`` (layout in ``sfm_face/features/match.py``); None if absent."""
    path = Path(path)
    if not path.exists():
        return None
    d = Workspace.read_npz(path)
    names = [str(n) for n in d["names"]]
    n = len(names)
    pairs = d["pairs"].reshape(-1, 2).astype(np.int64)
    inl = np.diff(d["inlier_offsets"]).astype(np.int64) if "inlier_offsets" in d else np.zeros(len(pairs), np.int64)
    put = np.diff(d["putative_offsets"]).astype(np.int64) if "putative_offsets" in d else np.zeros(len(pairs), np.int64)
    ver = d["verified"].astype(bool) if "verified" in d else np.zeros(len(pairs), bool)
    inliers, putative = np.zeros((n, n), np.int64), np.zeros((n, n), np.int64)
    verified = np.zeros((n, n), bool)
    for (i, j), a, b, v in zip(pairs, inl, put, ver, strict=True):
        inliers[i, j] = inliers[j, i] = a if v else 0
        putative[i, j] = putative[j, i] = b
        verified[i, j] = verified[j, i] = v
    return MatchMatrix(names=names, inliers=inliers, putative=putative, verified=verified)


def load_cloud(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64] | None] | None:
    """Points (N, 3) float64 and colours (N, 3) float64 in [0, 1] (or None) of a .ply/.pcd; None if absent."""
    path = Path(path)
    if not path.exists():
        return None
    import open3d as o3d

    pcd = o3d.io.read_point_cloud(str(path))
    pts = np.asarray(pcd.points, np.float64)
    cols = np.asarray(pcd.colors, np.float64) if pcd.has_colors() else None
    return pts, cols


def in_sparse_frame(mesh: TriMesh, workspace: Workspace | str | Path) -> TriMesh:
    """``mesh`` of the workspace's mesh/ or texture/ (in the model frame: upright, centred, maybe mm) brought to
    sparse/0's frame, that of the cameras; unchanged when the workspace has no ``orientation.json``."""
    from sfm_face.geometry import frame

    ws = workspace if isinstance(workspace, Workspace) else Workspace(Path(workspace))
    return TriMesh(vertices=frame.in_colmap(ws, mesh.vertices), triangles=mesh.triangles, colours=mesh.colours)


def load_mesh(path: str | Path, workspace: Workspace | str | Path | None = None) -> TriMesh | None:
    """A triangle mesh (.ply/.obj) with its vertex colours when it has them; None if absent or empty.

    With ``workspace`` (the one the mesh belongs to), the vertices are in sparse/0's frame, where the
    cameras are (:func:`in_sparse_frame`); without it, as in the file.
    """
    path = Path(path)
    if not path.exists():
        return None
    import open3d as o3d

    m = o3d.io.read_triangle_mesh(str(path))
    if len(m.triangles) == 0:
        logger.warning("%s: no triangles", path)
        return None
    cols = np.asarray(m.vertex_colors, np.float64) if m.has_vertex_colors() else None
    mesh = TriMesh(vertices=np.asarray(m.vertices, np.float64), triangles=np.asarray(m.triangles, np.int64), colours=cols)
    return mesh if workspace is None else in_sparse_frame(mesh, workspace)


@dataclass(frozen=True)
class Artifacts:
    """Paths of what a workspace holds (each None when that stage has not run)."""

    sparse: Path | None
    matches: Path | None
    dense: Path | None
    mesh: Path | None
    textured: Path | None
    sync: Path | None
    keyframes: Path | None


def find_artifacts(workspace: Workspace) -> Artifacts:
    """Locate every stage's output in ``workspace`` (layout in docs/workspace.md)."""
    def existing(p: Path) -> Path | None:
        return p if p.exists() else None

    from sfm_face.surface.stage import latest_mesh

    sparse = workspace.sparse_model_dir(0)
    textured = existing(workspace.texture_dir / "model.ply") or existing(workspace.texture_dir / "model.obj")
    return Artifacts(
        sparse=sparse if (sparse / "images.bin").exists() or (sparse / "images.txt").exists() else None,
        matches=existing(workspace.matches_path),
        dense=existing(workspace.dense_points_path),
        mesh=latest_mesh(workspace),
        textured=textured,
        sync=existing(workspace.sync_path),
        keyframes=existing(workspace.keyframes_path),
    )
