"""`sfm-face mesh WS`: the workspace's oriented cloud to ``WS/mesh/poisson_d{D}.ply``, in the model frame.

The cloud (``dense/points.ply`` or ``sparse/0``) is in COLMAP's frame; the mesh is written in the model frame
(subject at the origin, +Y up, +Z towards the phones, millimetres when ``WS/scale.json`` says how many per
unit: :mod:`sfm_face.geometry.frame`), and the similarity ``model_from_colmap`` goes to ``WS/orientation.json``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.geometry import frame
from sfm_face.progress import Progress
from sfm_face.scale import read_scale
from sfm_face.surface.cloud import crop, dense_path, load_cloud, subject_box
from sfm_face.surface.config import MeshConfig
from sfm_face.surface.hull import pull_into_hull, seen_faces, workspace_silhouettes
from sfm_face.surface.poisson import fill_holes, largest_components, mesh_from_cloud, write_mesh_ply
from sfm_face.workspace import StageResult, Workspace

logger = logging.getLogger(__name__)

STAGE = "mesh"
FORMAT = 2  # bumped when the mesh file changes meaning (2: in the model frame of orientation.json, edge-manifold)


def mesh_path(workspace: Workspace, depth: int) -> Path:
    """``WS/mesh/poisson_d{depth}.ply``."""
    return workspace.mesh_path(depth)


def _inputs(workspace: Workspace) -> list[Path]:
    """The cloud (dense, else the sparse model's files), ``subject.json``, the masks (the hull), the model's cameras and ``scale.json``:
    those present."""
    model = workspace.sparse_model_dir(0)
    paths = [dense_path(workspace), workspace.subject_path, workspace.masks_dir] + [model / f for f in ("cameras.bin", "images.bin", "points3D.bin")]
    return [p for p in paths + [workspace.scale_path] if p.exists()]


def edge_manifold_faces(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> tuple[NDArray[np.bool_], dict[str, int]]:
    """Which faces to keep so that no edge has more than two faces (an edge-manifold mesh, boundaries allowed).

    Degenerate faces (a repeated vertex) and repeats of a face (the same three vertices, either orientation:
    the first is kept) go first; then on every edge that still has more than two faces only its two
    largest are kept (Open3D's ``remove_non_manifold_edges`` rule, vectorised). Removing faces never adds
    a face to an edge, so one pass suffices.

    Args:
        vertices: (V, 3).
        triangles: (F, 3) vertex indices.
    Returns:
        (F,) bool, True for the faces kept, and the counts removed: degenerate, duplicate, non_manifold.
    """
    T = np.asarray(triangles, np.int64).reshape(-1, 3)
    F = len(T)
    keep = ~((T[:, 0] == T[:, 1]) | (T[:, 1] == T[:, 2]) | (T[:, 0] == T[:, 2]))
    n_degenerate = int(F - keep.sum())
    alive = np.flatnonzero(keep)
    _, first = np.unique(np.sort(T[alive], axis=1), axis=0, return_index=True)
    unique = np.zeros(F, bool)
    unique[alive[first]] = True
    n_duplicate = int(keep.sum() - unique.sum())
    keep &= unique
    alive = np.flatnonzero(keep)
    v = np.asarray(vertices, np.float64)[T[alive]]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    e = np.sort(T[alive][:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)  # (3F', 2): the faces' edges
    key = e[:, 0] * (int(T.max(initial=0)) + 1) + e[:, 1]
    face = np.repeat(np.arange(len(alive)), 3)
    order = np.lexsort((face, -area[face], key))  # per edge: the largest faces first (ties: the first face)
    ks = key[order]
    start = np.r_[0, np.flatnonzero(ks[1:] != ks[:-1]) + 1]
    rank = np.arange(len(ks)) - np.repeat(start, np.diff(np.r_[start, len(ks)]))
    drop = np.unique(face[order][rank >= 2])
    keep[alive[drop]] = False
    return keep, {"degenerate": n_degenerate, "duplicate": n_duplicate, "non_manifold": len(drop)}


def orientation_of(workspace: Workspace, rec: Any, crop_box: tuple[NDArray[np.float64], NDArray[np.float64]],
                   config: frame.FrameConfig) -> frame.Orientation:
    """The model frame of the workspace (:func:`sfm_face.geometry.frame.estimate_orientation`).

    Its centre is the subject stage's box (``subject.json``), else the middle of ``crop_box`` (the subject's
    bounds the mesh was cropped to); up and forward come from the registered cameras of ``rec`` (sorted by
    name: the first is phone 1), the floor from its sparse points. Without a sparse model: COLMAP's axes.
    """
    scale = read_scale(workspace)
    if rec is None:
        return frame.identity_orientation("no sparse model: COLMAP's axes and origin", scale=scale)
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        return frame.identity_orientation("no registered camera: COLMAP's axes and origin", scale=scale)
    R = np.array([np.asarray(im.cam_from_world().rotation.matrix(), np.float64) for im in images])
    t = np.array([np.asarray(im.cam_from_world().translation, np.float64) for im in images])
    centres = -np.einsum("cji,cj->ci", R, t)
    box = workspace.read_subject().get("box_in_world")
    if box:
        centre, centre_from = 0.5 * (np.asarray(box["min"], np.float64) + np.asarray(box["max"], np.float64)), "the subject's box (subject.json)"
    else:
        centre, centre_from = 0.5 * (crop_box[0] + crop_box[1]), "the mesh stage's crop box (no subject box)"
    points = np.array([p.xyz for p in rec.points3D.values()], np.float64).reshape(-1, 3)
    return frame.estimate_orientation(R, centres, centre, points=points, centre_from=centre_from, scale=scale, config=config)


def run(workspace: Workspace, config: MeshConfig, *, overwrite: bool = False, progress: Progress | None = None,
        frame_config: frame.FrameConfig | None = None) -> StageResult:
    """Mesh the workspace's cloud by screened Poisson (Kazhdan et al. 2006; Kazhdan & Hoppe 2013), in the model frame.

    Input: ``dense/points.ply`` when present (``config.source`` auto), else the points of
    ``sparse/0`` with PCA normals oriented towards their cameras. The cloud is cropped to the
    subject's robust bounds, meshed at ``config.octree_depth``, trimmed (density quantile,
    distance to the samples, crop box, small components), optionally simplified and made
    edge-manifold (:func:`edge_manifold_faces`). Then the mesh is moved into the model frame
    (:func:`orientation_of`: subject at the origin, +Y up, +Z towards the phones, mm when
    ``WS/scale.json`` exists), whose similarity is written to ``WS/orientation.json``.
    Resumable: skipped when the recorded config hash, input fingerprint (``scale.json`` among
    them) and format match.

    Returns:
        ``WS/mesh/poisson_d{D}.ply`` (binary PLY with vertex colours, in the model frame).
    Raises:
        ConfigError: depth outside 1..16.
        InputError: no workspace / cloud, a cloud without normals, too few points, an unreadable scale.json.
        ReconstructionError: Poisson or trimming left no surface.
    """
    progress = progress or Progress()
    frame_config = frame_config or frame.FrameConfig()
    workspace.require()
    out = mesh_path(workspace, config.octree_depth)
    st = workspace.stage(STAGE, config, frame_config, FORMAT, inputs=_inputs(workspace), after=["mapping", "subject", "dense"],
                         outputs=[out, workspace.orientation_path], overwrite=overwrite)
    if st.current:
        return st.skipped(out)
    t0 = time.perf_counter()
    with progress.task("mesh: screened Poisson", total=3) as task:
        read_scale(workspace)  # a bad scale.json fails before Poisson
        has_sparse = (workspace.sparse_model_dir(0) / "images.bin").exists()
        rec = workspace.read_sparse_model() if has_sparse else None
        cloud, cams = load_cloud(workspace, config, rec)
        box = subject_box(cloud.points, cams, config)
        region = workspace.read_subject().get("region_in_world")
        if region:  # the subject stage's box (grown by its region margin): nothing outside it is the subject
            box = (np.maximum(box[0], region["min"]), np.minimum(box[1], region["max"]))
        sub = crop(cloud, *box)
        task.advance()
        t1 = time.perf_counter()
        # the views' silhouettes: the surface none of them sees is trimmed harder, the rest pulled inside them (hull)
        sils = workspace_silhouettes(workspace, rec, sub.points, margin_px=config.hull_margin_px, footprint=config.hull_footprint)
        tol = 1e-3 * float(np.linalg.norm(box[1] - box[0]))
        seen = (lambda m: seen_faces(m, sils, tolerance=tol)) if sils else None
        mesh, counts = mesh_from_cloud(sub.points, sub.normals, sub.colours, config, box=box, seen=seen)
        keep, removed = edge_manifold_faces(mesh.vertices, mesh.triangles)
        if not keep.all():
            mesh = dataclasses.replace(mesh, triangles=mesh.triangles[keep])
        counts.update(hull_outside_vertices=0, hull_moved_vertices=0, hull_removed_vertices=0, hull_views=0)
        if config.hull and sils:
            mesh, moved = pull_into_hull(mesh, sils, max_move=config.hull_max_move_rel * mesh.diagonal, steps=config.hull_steps,
                                         drop_rest=True)
            counts.update(moved, hull_views=len(sils))
            if moved["hull_removed_vertices"]:
                mesh = largest_components(mesh, config.keep_component_ratio)
        mesh, counts["hole_faces_added"] = fill_holes(mesh, config.fill_hole_edges)  # needs the edge-manifold mesh
        t2 = time.perf_counter()
        task.advance()
        orientation = orientation_of(workspace, rec, box, frame_config)
        model_from_colmap = orientation.model_from_colmap
        in_model = dataclasses.replace(mesh, vertices=model_from_colmap.apply(mesh.vertices))
        write_mesh_ply(out, in_model)
        workspace.write_json(workspace.orientation_path, orientation.as_dict())
        task.advance()
    size = np.ptp(in_model.vertices, axis=0) if len(in_model.vertices) else np.zeros(3)
    figures = {
        "seconds": round(time.perf_counter() - t0, 3),
        "seconds_poisson_and_trim": round(t2 - t1, 3),
        "source": cloud.source,
        "input_points": len(cloud.points),
        "points_in_subject_box": len(sub.points),
        "subject_box": [box[0].tolist(), box[1].tolist()],  # in COLMAP's frame (sparse/0)
        "octree_depth": config.octree_depth,
        "backend": str(config.backend),
        **counts,
        "removed_degenerate_triangles": removed["degenerate"],
        "removed_duplicate_triangles": removed["duplicate"],
        "removed_non_manifold_triangles": removed["non_manifold"],
        "vertices": len(mesh.vertices),
        "triangles": len(mesh.triangles),
        "diagonal": mesh.diagonal,  # of the box in COLMAP's frame and unit (the figure of before the model frame)
        "frame": {"units": orientation.units, "scale": model_from_colmap.s, "size_in_model": size.round(6).tolist(),
                  "centre_from": orientation.centre_from, "up_from": orientation.up_from, "floor": orientation.floor_why,
                  "forward_from": orientation.forward_from, "output": workspace.rel(workspace.orientation_path)},
        "output": workspace.rel(out),
    }
    if cloud.source == "sparse":
        logger.warning("mesh: meshed %d sparse points (no dense/points.ply); expect a coarse surface, run `sfm-face dense` first",
                       len(sub.points))
    result = st.done(figures, path=out)
    logger.info("mesh: %d triangles in %.1f s -> %s (model frame: up from %s, %s units)", len(mesh.triangles), figures["seconds"], out,
                orientation.up_from, orientation.units)
    return result


def latest_mesh(workspace: Workspace) -> Path | None:
    """The mesh the last `sfm-face mesh` run wrote (manifest), else the newest ``mesh/*.ply``, else None."""
    for key in workspace.read_manifest(STAGE).get("outputs", {}):
        if key.endswith(".ply") and workspace.resolve(key).exists():
            return workspace.resolve(key)
    meshes = sorted(workspace.mesh_dir.glob("poisson_d*.ply"), key=lambda p: p.stat().st_mtime) if workspace.mesh_dir.is_dir() else []
    return meshes[-1] if meshes else None


__all__ = ["STAGE", "edge_manifold_faces", "latest_mesh", "mesh_path", "orientation_of", "run"]
