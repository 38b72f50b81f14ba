"""`sfm-face texture WS`: the mesh and the registered images to ``WS/texture/model.{obj,mtl,png,ply}``."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.config import config_hash
from sfm_face.errors import InputError
from sfm_face.progress import Progress
from sfm_face.surface.cloud import load_reconstruction
from sfm_face.surface.poisson import read_mesh_ply
from sfm_face.surface.stage import latest_mesh
from sfm_face.texture.atlas import make_atlas
from sfm_face.texture.bake import bake, raycasting_scene, view_weights
from sfm_face.texture.config import TextureConfig
from sfm_face.texture.export import vertex_colours_from_atlas, write_coloured_ply, write_obj
from sfm_face.texture.views import TexView, load_views
from sfm_face.workspace import Workspace, atomic_dir

logger = logging.getLogger(__name__)

STAGE = "texture"
FORMAT = 1  # bumped when the texture files change meaning


@dataclass(frozen=True, kw_only=True)
class TexturedModel:
    """A mesh with its per-face atlas, texture and vertex colours."""

    vertices: NDArray[np.float64]  # (V, 3)
    triangles: NDArray[np.int64]  # (F, 3)
    corner_uvs: NDArray[np.float64]  # (F, 3, 2) OBJ UVs
    texture: NDArray[np.float32]  # (S, S, 3) RGB in [0, 1]
    vertex_colours: NDArray[np.float64]  # (V, 3) in [0, 1]
    figures: dict[str, Any]  # counts, gains, seconds


def texture_mesh(vertices: NDArray[np.float64], triangles: NDArray[np.int64], views: list[TexView], config: TextureConfig) -> TexturedModel:
    """Texture a mesh from posed images (the library form of `sfm-face texture`).

    Args:
        vertices: (V, 3) in the frame of the views.
        triangles: (F, 3).
        views: the posed images.
        config: options.
    Returns:
        The textured model.
    Raises:
        ConfigError: atlas too small for the faces.
        ReconstructionError: no view sees any face.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3 or triangles.ndim != 2 or triangles.shape[1] != 3:
        raise InputError(f"texture_mesh: vertices (V, 3) and triangles (F, 3) expected, got {vertices.shape} and {triangles.shape}")
    t0 = time.perf_counter()
    atlas = make_atlas(len(triangles), config.texture_size, min_cell=config.min_cell_texels)
    scene = raycasting_scene(vertices, triangles)
    w = view_weights(vertices, triangles, views, config, scene)
    t1 = time.perf_counter()
    baked = bake(vertices, triangles, views, atlas, w, config)
    t2 = time.perf_counter()
    vcol = vertex_colours_from_atlas(triangles, atlas.corner_uvs, baked.texture, len(vertices), baked.seen_faces)
    figures = {
        "faces": len(triangles),
        "vertices": len(vertices),
        "views": len(views),
        "faces_seen": int(baked.seen_faces.sum()),
        "faces_unseen_share": float(1.0 - baked.seen_faces.mean()),
        "mean_views_per_seen_face": float(w.visible[baked.seen_faces].sum(1).mean()),
        "best_view_share": {v.name: float(np.mean(baked.best_view[baked.seen_faces] == k)) for k, v in enumerate(views)},
        "gains": {v.name: baked.gains[k].round(4).tolist() for k, v in enumerate(views)},
        "texture_size": config.texture_size,
        "cell_texels": atlas.cell,
        "mode": str(config.mode),
        "seconds_visibility": round(t1 - t0, 3),
        "seconds_bake": round(t2 - t1, 3),
    }
    return TexturedModel(vertices=vertices, triangles=triangles, corner_uvs=atlas.corner_uvs, texture=baked.texture,
                         vertex_colours=vcol, figures=figures)


def texture_dir(workspace: Workspace) -> Path:
    """``WS/texture``."""
    return workspace.root / "texture"


def _fingerprint(paths: list[Path]) -> list[object]:
    return [[str(p), p.stat().st_size, p.stat().st_mtime_ns] for p in paths if p.exists()]


def run(workspace: Workspace, config: TextureConfig, *, overwrite: bool = False, progress: Progress | None = None) -> Path:
    """Texture the workspace's mesh from its registered images.

    Visibility by ray casting against the mesh, weights cos * resolution (seed 001), per-image
    exposure gains, a per-face atlas of ``config.texture_size``; unseen faces get ``fill_rgb``.
    Writes ``WS/texture/model.obj`` + ``.mtl`` + ``.png`` and ``model.ply`` (vertex colours) into
    a temporary folder that replaces ``WS/texture`` only on success. Resumable by config hash and
    the mesh's and model's fingerprints.

    Returns:
        ``WS/texture/model.obj``.
    Raises:
        InputError: no workspace, mesh, sparse model or images.
        ConfigError: bad texture size, too many faces for the atlas.
        ReconstructionError: no camera sees the mesh.
    """
    progress = progress or Progress()
    workspace.require()
    mesh_file = Path(config.mesh) if config.mesh else latest_mesh(workspace)
    if mesh_file is None:
        raise InputError(f"{workspace.root / 'mesh'}: no mesh; run `sfm-face mesh {workspace.root}` first")
    model = workspace.sparse_model_dir(0)
    out_dir = texture_dir(workspace)
    out = out_dir / "model.obj"
    outputs = [out, out_dir / "model.mtl", out_dir / "model.png", out_dir / "model.ply"]
    fp = _fingerprint([mesh_file] + [model / f for f in ("cameras.bin", "images.bin", "cameras.txt", "images.txt")])
    digest = config_hash(config, fp, FORMAT)
    if not overwrite and workspace.stage_is_current(STAGE, digest, outputs):
        logger.info("texture: %s is current, skipped", out)
        return out
    t0 = time.perf_counter()
    with progress.task("texture: visibility, blending, atlas", total=3) as task:
        mesh = read_mesh_ply(mesh_file)
        rec = load_reconstruction(workspace)
        views = load_views(workspace.images_dir, rec, workspace.masks_dir if workspace.masks_dir.is_dir() else None)
        task.advance()
        model_tex = texture_mesh(mesh.vertices, mesh.triangles, views, config)
        task.advance()
        with atomic_dir(out_dir) as tmp:
            write_obj(tmp, "model", model_tex.vertices, model_tex.triangles, model_tex.corner_uvs, model_tex.texture)
            write_coloured_ply(tmp / "model.ply", model_tex.vertices, model_tex.triangles, model_tex.vertex_colours)
        task.advance()
    figures = {"seconds": round(time.perf_counter() - t0, 3), "mesh": str(mesh_file), **model_tex.figures}
    workspace.update_report(STAGE, figures)
    workspace.mark_stage_done(STAGE, digest, {"outputs": [str(p) for p in outputs]})
    logger.info("texture: %d faces (%d seen) in %.1f s -> %s", len(mesh.triangles), model_tex.figures["faces_seen"], figures["seconds"], out)
    return out
