"""The fit stage: one topology for every animal, the template fitted to the workspace's mesh (seed 001; docs/fit.md).

`sfm-face fit WS --template T.obj|sample --landmarks L.json [--iterations N]`:

1. the template (:mod:`sfm_face.fit.template`) and the scan's landmarks (:mod:`sfm_face.fit.landmarks`: given in
   3D, picked in 2+ images and triangulated, or found automatically);
2. the landmark morph (:func:`sfm_face.fit.rbf.fit_rbf`, thin plate with an affine part: exact at the landmarks);
3. the refinement E = E_dis + E_spring (:func:`sfm_face.fit.nonrigid.refine`);
4. the texture, through the texture stage's library form (:func:`sfm_face.texture.stage.texture_mesh`) onto the
   fitted topology.

Writes, into a temporary folder that replaces ``WS/fit`` only on success (a failed fit loses nothing; a new fit also
drops the ``fit/frames/`` and ``fit/animation.glb`` that `fit --frames` tracked from the old one):

- ``fit/fitted.obj`` (+ ``fitted.mtl``, ``fitted.png`` when textured): the template's vertices, in its order, and its
  triangles, in the model frame of ``WS/orientation.json`` (the mesh's frame and unit);
- ``fit/fit.json`` (format 1): ``distance_to_scan`` (per vertex, the mesh's unit), ``covered_vertices`` (per vertex,
  1 where the scan covers it: matched, its nearest scan point off the scan's open rim), ``landmarks`` (per name: its source, the scan point, the
  fitted vertex, the residual), the figures and the energy of every step. ``distance_*`` figures are over the
  covered vertices (``covered``: their share); ``distance_p90_all_rel`` over all of them.

Resume: current while the mesh, the template, the landmarks file, the orientation (and, when textured or
triangulating, the sparse model and masks) are unchanged and the config is the same.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.config import check_value
from sfm_face.errors import InputError
from sfm_face.fit.landmarks import (
    ScanLandmark,
    auto_landmarks,
    read_landmarks,
)
from sfm_face.fit.nonrigid import NonrigidConfig, Refined, refine, vertex_normals
from sfm_face.fit.rbf import Kernel, fit_rbf
from sfm_face.fit.template import SAMPLE, Template, load_template
from sfm_face.progress import Progress
from sfm_face.scale.triangulate import picked_point
from sfm_face.texture.config import TextureConfig
from sfm_face.workspace import StageResult, Workspace, atomic_dir

logger = logging.getLogger(__name__)

STAGE = "fit"
FORMAT = 1  # fit.json's format_version
MIN_LANDMARKS = 4  # the affine part of the morph needs 4 points off one plane


@dataclass(frozen=True, kw_only=True)
class FitConfig:
    """What `sfm-face fit` fits, and how."""

    template: str = SAMPLE  # `--template`: T.obj / T.ply with its landmarks JSON, or "sample" (the procedural head)
    template_landmarks: str | None = None  # `--template-landmarks`: name -> vertex index; None: beside the template
    landmarks: str | None = None  # `--landmarks L.json` (sfm_face.fit.landmarks); None: found automatically
    auto_landmarks: bool = False  # with a landmarks file: also find the template's other landmarks automatically
    kernel: Kernel = Kernel.THIN_PLATE  # the morph's radial function (thin plate: no width to choose)
    refine: NonrigidConfig = field(default_factory=NonrigidConfig)  # E = E_dis + E_spring: weights, `--iterations`
    texture: TextureConfig | None = field(default_factory=TextureConfig)  # texture the fitted mesh; None: geometry only
    max_point_reprojection_px: float = 5.0  # a landmark picked in images may miss its triangulated point by this much

    def __post_init__(self) -> None:
        check_value(self, "max_point_reprojection_px", lo=0.1, hi=1000.0, why="pixels")


@dataclass(frozen=True, kw_only=True)
class FitResult:
    """The library form's result (:func:`fit_mesh`)."""

    vertices: NDArray[np.float64]  # (V, 3) the fitted template in the scan's frame
    morphed: NDArray[np.float64]  # (V, 3) after the landmark morph only
    triangles: NDArray[np.int64]  # (F, 3) the template's
    distance_to_scan: NDArray[np.float64]  # (V,) each fitted vertex's distance to the scan surface
    covered: NDArray[np.bool_]  # (V,) vertices the scan covers: matched, their nearest scan point off its rim
    landmark_residuals: dict[str, float]  # name -> distance of the fitted landmark vertex to its scan point
    refined: Refined  # the refinement's energies and steps
    seconds: float  # wall time of the morph and the refinement


def distance_to_surface(points: NDArray[np.float64], vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> NDArray[np.float64]:
    """(N,) distance of (N, 3) points to the triangle mesh (exact point-to-triangle; Open3D's ray-casting scene)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)), o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    return np.asarray(scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy(), np.float64)


def fit_mesh(template: Template, scan_vertices: NDArray[np.float64], scan_triangles: NDArray[np.int64],
             scan_landmarks: dict[str, NDArray[np.float64]], *, kernel: Kernel = Kernel.THIN_PLATE,
             config: NonrigidConfig | None = None) -> FitResult:
    """Fit the template to a scan mesh (the library form of `sfm-face fit`, without landmarks search or texture).

    Args:
        template: the template and its landmark vertices.
        scan_vertices: (S, 3) the scan mesh's vertices.
        scan_triangles: (G, 3) its triangles (outward normals by their winding).
        scan_landmarks: name -> (3,) point on the scan, for names of ``template.landmarks`` (4 or more).
        kernel: the morph's radial function.
        config: the refinement's weights and stopping rule.
    Raises:
        InputError: fewer than 4 landmarks, a name the template lacks, landmarks in one plane.
    """
    cfg = config or NonrigidConfig()
    unknown = [n for n in scan_landmarks if n not in template.landmarks]
    if unknown:
        raise InputError(f"landmark {unknown[0]!r} is not a landmark of the template {template.source}; rename it")
    if len(scan_landmarks) < MIN_LANDMARKS:
        raise InputError(f"{len(scan_landmarks)} landmarks; the morph needs at least {MIN_LANDMARKS} (not in one plane)")
    t0 = time.perf_counter()
    names = sorted(scan_landmarks, key=list(template.landmarks).index)
    idx = np.array([template.landmarks[n] for n in names], np.int64)
    targets = np.array([scan_landmarks[n] for n in names], np.float64)
    morph = fit_rbf(template.vertices[idx], targets, kernel=kernel)
    morphed = morph.apply(template.vertices)
    sv = np.asarray(scan_vertices, np.float64)
    st = np.asarray(scan_triangles, np.int64)
    scan_normals = vertex_normals(sv, st)
    tris = template.triangles
    # a template wound inside out would match no scan normal: turn it for the refinement when most disagree
    from scipy.spatial import cKDTree

    _, near = cKDTree(sv).query(morphed)
    if np.median(np.einsum("ij,ij->i", vertex_normals(morphed, tris), scan_normals[near])) < 0:
        tris = tris[:, [0, 2, 1]]
    refined = refine(morphed, tris, sv, scan_normals, idx, targets, cfg)
    seconds = time.perf_counter() - t0
    dist = distance_to_surface(refined.vertices, sv, st)
    residuals = {n: float(np.linalg.norm(refined.vertices[i] - p)) for n, i, p in zip(names, idx, targets, strict=True)}
    return FitResult(vertices=refined.vertices, morphed=morphed, triangles=template.triangles, distance_to_scan=dist,
                     covered=covered_vertices(refined.vertices, refined.matched, sv, st), landmark_residuals=residuals,
                     refined=refined, seconds=seconds)


RIM = 0.005  # a vertex whose nearest scan point is this near the scan's open rim (share of its diagonal) is beyond it


def covered_vertices(vertices: NDArray[np.float64], matched: NDArray[np.bool_], scan_vertices: NDArray[np.float64],
                     scan_triangles: NDArray[np.int64]) -> NDArray[np.bool_]:
    """(V,) the fitted vertices a partial scan covers: matched in the refinement, and their nearest scan vertex more
    than :data:`RIM` of the diagonal from the scan's boundary (vertices beyond a trimmed mesh's rim project onto it:
    the phones see one side of the head)."""
    from scipy.spatial import cKDTree

    e = np.sort(np.concatenate([scan_triangles[:, [0, 1]], scan_triangles[:, [1, 2]], scan_triangles[:, [2, 0]]]), axis=1)
    edges, count = np.unique(e, axis=0, return_counts=True)
    rim = np.unique(edges[count == 1])
    if len(rim) == 0:
        return matched.copy()
    diag = float(np.linalg.norm(scan_vertices.max(axis=0) - scan_vertices.min(axis=0)))
    _, near = cKDTree(scan_vertices).query(vertices)
    return matched & (cKDTree(scan_vertices[rim]).query(scan_vertices[near])[0] > RIM * diag)


def _cameras(workspace: Workspace) -> dict[str, Any]:
    from sfm_face.geometry.camera import Camera

    rec = workspace.read_sparse_model(min_registered=2, needed_by="triangulating landmarks picked in images")
    return {im.name: Camera.from_pycolmap(im, where=str(workspace.sparse_model_dir(0))) for im in rec.images.values() if im.has_pose}


def scan_landmarks(workspace: Workspace, config: FitConfig, template: Template, given: dict[str, Any],
                   scan: NDArray[np.float64]) -> dict[str, ScanLandmark]:
    """Every landmark on the scan in the model frame: the given ones (3D, or triangulated from pixels), then the
    automatic ones for the names not given (all of them without a file; with ``auto_landmarks``)."""
    from sfm_face.geometry import frame

    out: dict[str, ScanLandmark] = {}
    path = Path(config.landmarks) if config.landmarks else Path("landmarks")
    if any(isinstance(v, dict) for v in given.values()):
        cameras = _cameras(workspace)
        model_from_colmap = frame.load(workspace) or frame.Similarity.identity()
        for name, value in given.items():
            if isinstance(value, dict):
                X, rms, _ = picked_point(name, value, cameras, what="landmark", path=path, max_error_px=config.max_point_reprojection_px)
                out[name] = ScanLandmark(point=model_from_colmap.apply(X[None])[0], source="triangulated", views=len(value),
                                         reprojection_px=rms)
    for name, value in given.items():
        if not isinstance(value, dict):
            out[name] = ScanLandmark(point=np.asarray(value, np.float64), source="given")
    if not config.landmarks or config.auto_landmarks:
        auto = auto_landmarks(template.vertices, template.triangles, template.landmarks, scan)
        for name, lm in auto.items():
            out.setdefault(name, lm)  # the user's points win
    return {n: out[n] for n in template.landmarks if n in out}


def _write_plain_obj(path: Path, vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> None:
    text = "".join(["# sfm-face fit: the template fitted to the mesh (model frame)\n",
                    ("v {:.6f} {:.6f} {:.6f}\n" * len(vertices)).format(*vertices.ravel().tolist()),
                    ("f {} {} {}\n" * len(triangles)).format(*(triangles + 1).ravel().tolist())])
    path.write_text(text, encoding="utf-8")


def _texture(workspace: Workspace, vertices: NDArray[np.float64], triangles: NDArray[np.int64], config: TextureConfig) -> Any:
    """The texture stage's library form on the fitted mesh (vertices in the model frame), or None when it changed the mesh."""
    from sfm_face.geometry import frame
    from sfm_face.texture.stage import texture_mesh
    from sfm_face.texture.views import load_views

    model_from_colmap = frame.load(workspace) or frame.Similarity.identity()
    rec = workspace.read_sparse_model(min_registered=1, needed_by="the fit's texture (or give --no-texture)")
    views = load_views(workspace.images_dir, rec, workspace.masks_dir if workspace.masks_dir.is_dir() else None)
    tex = texture_mesh(model_from_colmap.inverse().apply(vertices), triangles, views, config)
    if len(tex.triangles) != len(triangles):
        logger.warning("fit: the texture stage simplified the fitted mesh; fitted.obj is written without texture")
        return None
    return tex


def run(workspace: Workspace, config: FitConfig, *, overwrite: bool = False, progress: Progress | None = None) -> StageResult:
    """Fit the template to the workspace's mesh; write ``WS/fit/`` (module docstring).

    Returns:
        ``WS/fit/fitted.obj``.
    Raises:
        InputError: no mesh (run `sfm-face mesh` first); a template that is not a manifold triangle mesh or without
            landmarks; a landmarks file with names the template lacks, fewer than 4 landmarks, a point picked in one
            image only or pixels that do not meet.
    """
    from sfm_face.geometry import frame
    from sfm_face.surface.poisson import read_mesh_ply
    from sfm_face.surface.stage import latest_mesh

    progress = progress or Progress()
    workspace.require()
    mesh_file = latest_mesh(workspace)
    if mesh_file is None:
        raise InputError(f"{workspace.root / 'mesh'}: no mesh to fit to; run `sfm-face mesh {workspace.root}` first")
    template = load_template(config.template, config.template_landmarks)
    lm_path = Path(config.landmarks) if config.landmarks else None
    given = read_landmarks(lm_path, list(template.landmarks)) if lm_path else {}
    if lm_path and not config.auto_landmarks and len(given) < MIN_LANDMARKS:
        raise InputError(f"{lm_path}: {len(given)} landmarks ({', '.join(given)}); give at least {MIN_LANDMARKS} not in one plane, "
                         "or add --auto-landmarks to find the others")
    triangulating = any(isinstance(v, dict) for v in given.values())
    model = workspace.sparse_model_dir(0)
    inputs = [mesh_file, workspace.orientation_path]
    if template.source != SAMPLE:
        inputs.append(Path(template.source))
    if template.landmarks_source != SAMPLE:
        inputs.append(Path(template.landmarks_source))
    if lm_path:
        inputs.append(lm_path)
    if config.texture is not None or triangulating:
        inputs += [model / f for f in ("cameras.bin", "images.bin", "cameras.txt", "images.txt")] + [workspace.masks_dir]
    inputs = [p for p in inputs if p.exists()]
    out_dir = workspace.fit_dir
    out = workspace.fitted_mesh_path
    # the files, not the folder: `fit --frames` writes fit/frames/ and fit/animation.glb beside them (sfm_face.fit.frames)
    st = workspace.stage(STAGE, config, FORMAT, inputs=inputs, after=["mesh"], outputs=[out, workspace.fit_json_path], overwrite=overwrite)
    if st.current and out.exists() and workspace.fit_json_path.exists():
        return st.skipped(out)
    with progress.task("fit: landmarks, morph, refinement, texture", total=3) as task:
        scan = read_mesh_ply(mesh_file)
        found = scan_landmarks(workspace, config, template, given, scan.vertices)
        task.advance()
        result = fit_mesh(template, scan.vertices, scan.triangles, {n: lm.point for n, lm in found.items()}, kernel=config.kernel,
                          config=config.refine)
        task.advance()
        tex = _texture(workspace, result.vertices, result.triangles, config.texture) if config.texture is not None else None
        diag = float(np.linalg.norm(scan.vertices.max(axis=0) - scan.vertices.min(axis=0)))
        d = result.distance_to_scan
        covered = result.covered
        dc = d[covered] if covered.any() else d
        res = np.array(list(result.landmark_residuals.values()))
        orientation = frame.read(workspace) or {}
        figures: dict[str, Any] = {
            "template": template.source, "mesh": workspace.rel(mesh_file), "vertices": len(result.vertices),
            "faces": len(result.triangles), "landmarks": len(found),
            "landmark_sources": {s: sum(lm.source == s for lm in found.values()) for s in ("given", "triangulated", "auto")},
            "iterations": result.refined.iterations, "converged": result.refined.converged,
            "energy_first": result.refined.energies[0], "energy_last": result.refined.energies[-1],
            "covered": float(covered.mean()), "distance_mean": float(dc.mean()), "distance_p90": float(np.percentile(dc, 90)),
            "distance_p90_rel": float(np.percentile(dc, 90) / diag), "distance_p90_all_rel": float(np.percentile(d, 90) / diag),
            "landmark_residual_mean": float(res.mean()),
            "landmark_residual_max": float(res.max()), "scan_diagonal": diag, "units": orientation.get("units", "colmap"),
            "seconds_fit": round(result.seconds, 3), "textured": tex is not None,
        }
        doc = {
            "format_version": FORMAT, **figures,
            "landmarks": {n: {"source": lm.source, "scan": lm.point, "fitted": result.vertices[template.landmarks[n]],
                              "residual": result.landmark_residuals[n], "views": lm.views, "reprojection_px": lm.reprojection_px}
                          for n, lm in found.items()},
            "energies": result.refined.energies,
            "distance_to_scan": np.round(d, 9),
            "covered_vertices": covered.astype(np.int8),
        }
        with atomic_dir(out_dir) as tmp:
            if tex is not None:
                from sfm_face.texture.export import png_bytes, write_obj

                png = png_bytes(tex.texture, tmp / "fitted.png")
                write_obj(tmp, "fitted", result.vertices, result.triangles, tex.corner_uvs, tex.texture, png=png)
            else:
                _write_plain_obj(tmp / "fitted.obj", result.vertices, result.triangles)
            Workspace.write_json(tmp / "fit.json", doc)
        if tex is not None:
            st.outputs += [out_dir / "fitted.mtl", out_dir / "fitted.png"]
        task.advance()
    logger.info("fit: %d vertices, %d landmarks, %d steps, distance to the scan p90 %.3g (%.3f%% of the diagonal) -> %s",
                len(result.vertices), len(found), result.refined.iterations, figures["distance_p90"], 100 * figures["distance_p90_rel"], out)
    return st.done(figures, path=out)


__all__ = ["STAGE", "FitConfig", "FitResult", "covered_vertices", "distance_to_surface", "fit_mesh", "run", "scan_landmarks"]
