"""`sfm-face texture WS`: the mesh and the registered images to ``WS/texture/model.{obj,mtl,png,ply}``."""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError, ReconstructionError
from sfm_face.progress import Progress
from sfm_face.surface.poisson import Mesh, read_mesh_ply, simplify
from sfm_face.surface.stage import latest_mesh
from sfm_face.texture.atlas import plan_atlas
from sfm_face.texture.bake import bake, keep_best_views, raycasting_scene, view_weights
from sfm_face.texture.config import BlendMode, TextureConfig
from sfm_face.texture.export import vertex_colours_from_atlas, write_coloured_ply, write_obj
from sfm_face.texture.quality import atlas_fill_of, border_edges, seam_jump
from sfm_face.texture.render import Rendered, psnr, render_view
from sfm_face.texture.views import TexView, load_views
from sfm_face.workspace import StageResult, Workspace, atomic_dir

logger = logging.getLogger(__name__)

STAGE = "texture"
FORMAT = 1  # bumped when the texture files change meaning


@dataclass(frozen=True, kw_only=True)
class TexturedModel:
    """A mesh with its per-face atlas, texture and vertex colours.

    ``vertices`` and ``triangles`` are the mesh that was textured: the input mesh, or a simplified
    copy of it when it had more faces than the largest allowed atlas holds (``figures["simplified"]``).
    """

    vertices: NDArray[np.float64]  # (V, 3) the textured mesh's
    triangles: NDArray[np.int64]  # (F, 3) the textured mesh's
    corner_uvs: NDArray[np.float64]  # (F, 3, 2) OBJ UVs
    texture: NDArray[np.float32]  # (S, S, 3) RGB in [0, 1]
    vertex_colours: NDArray[np.float64]  # (V, 3) in [0, 1]
    figures: dict[str, Any]  # counts (faces_in, faces, simplified, texture_size chosen), gains, seconds
    coverage_maps: dict[str, NDArray[np.uint8]] = field(default_factory=dict)  # view -> (h, w, 3) RGB: its photo
    # (every other pixel, around the subject: subject_window) with the subject's pixels the mesh does not show from the
    # front tinted (rerender_psnr)


def simplified_copy(vertices: NDArray[np.float64], triangles: NDArray[np.int64], max_faces: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """A copy of the mesh simplified to at most ``max_faces`` faces (the inputs are not modified).

    Quadric edge collapse (Garland & Heckbert 1997, pymeshlab, :func:`sfm_face.surface.simplify`),
    boundaries preserved, first with the topology preserved too; when that constraint stops the
    collapse above ``max_faces`` the rest is collapsed without it (single-threaded). 639,186 ->
    300,000 faces: 11.6 s CPU, 10-20 s wall on a shared 2-core CPU at load 3.5-5.4; -> 465,124
    (the 2048 px capacity): 7.9 s CPU (docs/surface.md).

    Args:
        vertices: (V, 3).
        triangles: (F, 3) with F > ``max_faces``.
        max_faces: faces the atlas holds.
    Returns:
        (V', 3) vertices and (F', 3) triangles with 0 < F' <= ``max_faces``.
    Raises:
        ReconstructionError: the collapse could not get down to ``max_faces``.
    """
    out = simplify(Mesh(vertices=vertices, triangles=triangles), max_faces, preserve_topology=True)
    if len(out.triangles) > max_faces:  # the topology constraint stopped the collapse early: finish without it
        out = simplify(out, max_faces)
    if not 0 < len(out.triangles) <= max_faces:
        raise ReconstructionError(
            f"quadric edge collapse left {len(out.triangles)} faces, not 1..{max_faces} (what the atlas holds); "
            f"simplify with `sfm-face mesh --target-faces {max_faces}` and texture that mesh"
        )
    return out.vertices, out.triangles


def texture_mesh(vertices: NDArray[np.float64], triangles: NDArray[np.int64], views: list[TexView], config: TextureConfig) -> TexturedModel:
    """Texture a mesh from posed images (the library form of `sfm-face texture`).

    Visibility and view weights (:func:`~sfm_face.texture.bake.view_weights`), one view per face from a labelling
    that trades view quality against seams (texture/labels.py), charts of connected faces with one view laid out
    as their photo regions (texture/charts.py), colours levelled across the seams and blended at them
    (texture/level.py); faces no view sees get a cell each and the colour diffused from the seen surface. The
    atlas is ``texture_size`` wide, grown by doublings up to ``max_texture_size`` while the charts would get
    fewer than ``min_texel_scale`` texels per photo pixel; the charts are scaled to fill it. A mesh with more faces
    than ``max_texture_size`` holds as cells of ``min_cell_texels`` (:func:`sfm_face.texture.atlas.plan_atlas`:
    every face could be unseen) is replaced by a simplified copy (:func:`simplified_copy`, a warning,
    ``figures["simplified"]``). The inputs are never modified.

    Args:
        vertices: (V, 3) in the frame of the views.
        triangles: (F, 3).
        views: the posed images.
        config: options.
    Returns:
        The textured model (its mesh is the simplified copy when one was needed).
    Raises:
        InputError: wrong array shapes.
        ConfigError: a texture size, ceiling or cell side out of range, or a mesh too large for
            ``max_texture_size`` with ``simplify_to_fit`` off.
        ReconstructionError: no view sees any face; the simplification could not fit the atlas.
    """
    if vertices.ndim != 2 or vertices.shape[1] != 3 or triangles.ndim != 2 or triangles.shape[1] != 3:
        raise InputError(f"texture_mesh: vertices (V, 3) and triangles (F, 3) expected, got {vertices.shape} and {triangles.shape}")
    ts = time.perf_counter()
    faces_in, vertices_in = len(triangles), len(vertices)
    # every face could be unseen and need a cell: the mesh is simplified when the ceiling cannot hold them all
    plan = plan_atlas(faces_in, config.texture_size, max_size=config.max_texture_size, min_cell=config.min_cell_texels)
    if plan.simplify:
        if not config.simplify_to_fit:
            raise ConfigError(
                f"{faces_in} faces do not fit a {plan.size}px atlas at {config.min_cell_texels} texels per face (at most "
                f"{plan.capacity}) and simplify_to_fit is off; turn it on, raise max_texture_size or simplify with "
                f"`sfm-face mesh --target-faces {plan.capacity}`"
            )
        vertices, triangles = simplified_copy(vertices, triangles, plan.capacity)
        logger.warning("texture: %d faces do not fit a %d px atlas at %d texels per face; textured a simplified copy with %d faces "
                       "(quadric edge collapse, %.1f s), the mesh file keeps all of them (raise max_texture_size to keep more)",
                       faces_in, plan.size, config.min_cell_texels, len(triangles), time.perf_counter() - ts)
    t0 = time.perf_counter()
    scene = raycasting_scene(vertices, triangles)
    w_all = view_weights(vertices, triangles, views, config, scene)
    w = keep_best_views(w_all, config.max_views_per_face)
    t1 = time.perf_counter()
    baked = bake(vertices, triangles, views, w, config, size=config.texture_size)
    t2 = time.perf_counter()
    seen = baked.seen_faces
    vcol = vertex_colours_from_atlas(triangles, baked.corner_uvs, baked.texture, len(vertices), seen)
    size = baked.layout.size
    lab = baked.labelling
    labelled = lab.labels[seen]
    borders = border_edges(triangles, baked.corner_uvs)
    figures = {
        "faces_in": faces_in,
        "vertices_in": vertices_in,
        "faces": len(triangles),
        "vertices": len(vertices),
        "simplified": plan.simplify,
        "views": len(views),
        "faces_seen": int(seen.sum()),
        "faces_unseen_share": float(1.0 - seen.mean()),
        "faces_filled": int(baked.filled_faces.sum()),
        "faces_grey_share": float(np.mean(~seen & ~baked.filled_faces)),
        "fill_rings": baked.fill_rings,
        "mean_views_per_seen_face": float(w_all.visible[seen].sum(1).mean()),
        "mean_views_blended_per_face": float(w.visible[seen].sum(1).mean()) if config.mode == BlendMode.BLEND else 1.0,
        "best_view_share": {v.name: float(np.mean(baked.best_view[seen] == k)) for k, v in enumerate(views)},
        "label_share": {v.name: float(np.mean(labelled == k)) for k, v in enumerate(views)},
        "label_is_best_share": float(np.mean(labelled == baked.best_view[seen])),
        "label_energy": round(lab.energy, 3),
        "label_seam_energy": round(lab.seam_energy, 3),
        "label_bp_rounds": lab.bp_rounds,
        "label_icm_moves": lab.icm_moves,
        "charts": baked.num_charts,
        "seam_vertices": baked.seam_vertices,
        "atlas_fill": atlas_fill_of(baked.covered),
        "texels_per_pixel": round(baked.layout.scale, 4),
        "chart_padding": baked.layout.padding,
        "seam_jump_before": round(seam_jump(baked.unlevelled, triangles, baked.corner_uvs, lab.labels, borders=borders), 3),
        "seam_jump_after": round(seam_jump(baked.texture, triangles, baked.corner_uvs, lab.labels, borders=borders), 3),
        "gains": {v.name: baked.gains[k].round(4).tolist() for k, v in enumerate(views)},
        "texture_size": size,
        "texture_size_requested": config.texture_size,
        "atlas_capacity_faces": plan.capacity,
        "cell_texels": config.min_cell_texels,
        "mode": str(config.mode),
        "seconds_simplify": round(t0 - ts, 3),
        "seconds_visibility": round(t1 - t0, 3),
        "seconds_bake": round(t2 - t1, 3),
        **{f"seconds_{k}": round(v, 3) for k, v in baked.seconds.items()},
        "warnings": [f"the mesh's {faces_in} faces do not fit a {plan.size} px atlas: a simplified copy with {len(triangles)} faces "
                     "was textured (WS/mesh keeps them all; raise max_texture_size or lower --octree-depth)"] if plan.simplify else [],
    }
    rendered, maps = rerender_psnr(vertices, triangles, baked.corner_uvs, baked.texture, views, config.psnr_views, scene,
                                   min_coverage=config.min_coverage)
    for w in rendered.get("coverage_warnings", []):
        logger.warning("texture: %s", w)
    figures["warnings"] += rendered.pop("coverage_warnings", [])
    figures.update(rendered)
    if size != config.texture_size:
        logger.info("texture: the charts need a %d px atlas for %.2f texels per photo pixel (texture_size %d)", size,
                    baked.layout.scale, config.texture_size)
    return TexturedModel(vertices=vertices, triangles=triangles, corner_uvs=baked.corner_uvs, texture=baked.texture,
                         vertex_colours=vcol, figures=figures, coverage_maps=maps)


def rerender_psnr(vertices: NDArray[np.float64], triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64],
                  texture: NDArray[np.float32], views: list[TexView], max_views: int, scene: object | None = None,
                  *, min_coverage: float = 0.0) -> tuple[dict[str, Any], dict[str, NDArray[np.uint8]]]:
    """The textured mesh re-rendered from up to ``max_views`` of the views (evenly spread) against their photos.

    PSNR (dB) inside the view's subject mask where the mesh is hit (every hit pixel when the view has no mask), on
    every other pixel of every other row (a quarter of the rays: within 0.15 dB of all pixels on the demo):
    ``psnr_db`` per view, ``psnr_mean_db``, ``psnr_min_db``; nothing when ``max_views`` is 0. ``coverage`` per view
    with a mask: the share of its mask's pixels whose ray meets the mesh from the front (the PSNR does not see the rest:
    pixels with no surface, or looking through an opening, whose colour is the inside of the far side), and
    ``coverage_min``; a warning for each view under ``min_coverage``. Also returns each such view's coverage map
    (:func:`coverage_map`) in the window :func:`subject_window` of its mask.
    """
    if max_views <= 0 or not views:
        return {}, {}
    pick = np.unique(np.linspace(0, len(views) - 1, min(max_views, len(views))).round().astype(int))
    t0 = time.perf_counter()
    per_view, coverage, warnings, maps = {}, {}, [], {}
    for k in pick.tolist():
        v = views[k]
        r = render_view(vertices, triangles, corner_uvs, texture, v, scene=scene, stride=2)
        photo, subject = v.rgb[::2, ::2], v.mask[::2, ::2] if v.mask is not None else None
        per_view[v.name] = round(psnr(r.image, photo, r.hit & subject if subject is not None else r.hit), 3)
        if subject is not None and subject.any():
            coverage[v.name] = round(float(np.mean(r.front[subject])), 4)
            rows, cols = subject_window(subject)
            maps[v.name] = coverage_map(photo[rows, cols], subject[rows, cols], r.window(rows, cols))
            if coverage[v.name] < min_coverage:
                warnings.append(f"{v.name}: the model covers {100 * coverage[v.name]:.0f}% of the subject this view films "
                                f"(under {100 * min_coverage:.0f}%); the rest is surface no second view films, or the "
                                "mask is wider than the subject: add a phone that sees that side, or check WS/masks")
    vals = [x for x in per_view.values() if np.isfinite(x)]
    out: dict[str, Any] = {"psnr_db": per_view, "psnr_mean_db": round(float(np.mean(vals)), 3) if vals else float("nan"),
                           "psnr_min_db": round(float(np.min(vals)), 3) if vals else float("nan")}
    if coverage:
        out.update(coverage=coverage, coverage_min=min(coverage.values()))
    if warnings:
        out["coverage_warnings"] = warnings
    out["seconds_psnr"] = round(time.perf_counter() - t0, 3)
    return out, maps


#: RGB of the subject's pixels where the mesh has no surface, and where it is seen from behind (through an opening)
NO_SURFACE_RGB, THROUGH_RGB = (230, 30, 30), (255, 200, 0)


def subject_window(mask: NDArray[np.bool_], *, margin: float = 0.15) -> tuple[slice, slice]:
    """Rows and columns of the (H, W) ``mask``'s bounding box grown by ``margin`` of its size on each side (in the image)."""
    r, c = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    dr, dc = int(margin * (r[-1] - r[0] + 1)) + 4, int(margin * (c[-1] - c[0] + 1)) + 4
    return (slice(max(r[0] - dr, 0), min(r[-1] + 1 + dr, mask.shape[0])), slice(max(c[0] - dc, 0), min(c[-1] + 1 + dc, mask.shape[1])))


def coverage_map(rgb: NDArray[np.float32], subject: NDArray[np.bool_], rendered: Rendered) -> NDArray[np.uint8]:
    """(H, W, 3) uint8: the photo ``rgb`` (H, W, 3) in [0, 1], dimmed outside the ``subject`` mask (H, W), with the
    subject's pixels where ``rendered`` (the same pixels) meets no face in :data:`NO_SURFACE_RGB` and those where it meets
    one from behind in :data:`THROUGH_RGB` (70% over the photo)."""
    out = np.clip(rgb * 255.0, 0, 255)
    out[~subject] *= 0.4
    for sel, colour in ((subject & ~rendered.hit, NO_SURFACE_RGB), (subject & rendered.hit & ~rendered.front, THROUGH_RGB)):
        out[sel] = 0.3 * out[sel] + 0.7 * np.asarray(colour, np.float64)
    return out.round().astype(np.uint8)


def coverage_sheet(maps: dict[str, NDArray[np.uint8]], coverage: dict[str, float], *, tile_height: int = 300,
                   max_width: int = 1000, gap: int = 6) -> NDArray[np.uint8]:
    """The coverage maps side by side, each scaled to ``tile_height`` (at most ``max_width`` wide) under a label with its
    view's name and coverage, in rows at most ``max_width`` wide: (H, W, 3) uint8 RGB on black."""
    import cv2

    strip = 22
    tiles = []
    for name, img in maps.items():
        scale = min(tile_height / img.shape[0], max_width / img.shape[1])
        size = (max(round(img.shape[1] * scale), 1), max(round(img.shape[0] * scale), 1))
        t = np.zeros((size[1] + strip, size[0], 3), np.uint8)
        t[strip:] = cv2.resize(img, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        label = f"{name}: {100 * coverage.get(name, float('nan')):.1f}%"
        cv2.putText(t, label, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(t)
    rows: list[list[NDArray[np.uint8]]] = [[]]
    for t in tiles:  # left to right, a new row when the next tile would pass max_width
        if rows[-1] and sum(u.shape[1] + gap for u in rows[-1]) + t.shape[1] > max_width:
            rows.append([])
        rows[-1].append(t)
    width = max(sum(u.shape[1] for u in row) + gap * (len(row) - 1) for row in rows)
    heights = [max(u.shape[0] for u in row) for row in rows]
    sheet = np.zeros((sum(heights) + gap * (len(rows) - 1), width, 3), np.uint8)
    y = 0
    for row, h in zip(rows, heights, strict=True):
        x = 0
        for t in row:
            sheet[y:y + t.shape[0], x:x + t.shape[1]] = t
            x += t.shape[1] + gap
        y += h + gap
    return sheet


def texture_dir(workspace: Workspace) -> Path:
    """``WS/texture``."""
    return workspace.texture_dir


def workspace_views(workspace: Workspace, rec: object, vertices_in_world: NDArray[np.float64], config: TextureConfig) -> list[TexView]:
    """The registered images of ``rec`` with their masks (``WS/masks``) as the texture stage takes them.

    With ``config.mask_footprint`` (None: when the masks are the subject stage's own, ``subject.json`` ``masks_source``
    "auto"), each mask is or'ed with the wide parts of the footprint of the mesh's (N, 3) vertices beyond it
    (:func:`sfm_face.surface.hull.silhouette`, no margin): the mesh stage kept there what the dense stage found beyond the
    masks (a horn coloured like the wall), and a face outside a view's mask counts as not seen by it.

    Raises:
        InputError: an image or a mask missing, unreadable or of the wrong size.
    """
    from sfm_face.surface.hull import silhouette

    views = load_views(workspace.images_dir, rec, workspace.masks_dir if workspace.masks_dir.is_dir() else None)
    use = workspace.read_subject().get("masks_source") == "auto" if config.mask_footprint is None else config.mask_footprint
    if not use or not len(vertices_in_world):
        return views
    return [v if v.mask is None else dataclasses.replace(v, mask=silhouette(v.camera, v.mask, vertices_in_world, margin_px=0.0).inside)
            for v in views]


def run(workspace: Workspace, config: TextureConfig, *, overwrite: bool = False, progress: Progress | None = None) -> StageResult:
    """Texture the workspace's mesh from its registered images.

    Visibility by ray casting against the mesh, weights cos * resolution (seed 001), per-image
    exposure gains, a per-face atlas of ``config.texture_size`` grown up to ``max_texture_size``
    when the mesh needs it; a mesh too large even for that is textured as a simplified copy (see
    :func:`texture_mesh`; the mesh file is left as it is). Unseen faces take the colour of the seen surface around them (``fill_unseen``), else ``fill_rgb``.
    Writes ``WS/texture/model.obj`` + ``.mtl`` + ``.png`` (with ``vn`` normals), ``model.glb`` (binary glTF 2.0,
    the same atlas), ``model.ply`` (vertex colours) and ``coverage.png`` (:func:`coverage_sheet`, when the PSNR views
    have masks) into a temporary folder that replaces ``WS/texture`` only on success. The mesh is in the model frame of ``WS/orientation.json`` (what `sfm-face mesh` writes; a mesh
    of your own must be in that frame too, or in COLMAP's when there is no orientation.json): its vertices are
    brought into COLMAP's frame to be projected, and the outputs are written in the model frame, edge-manifold
    (:func:`sfm_face.surface.stage.edge_manifold_faces`). Resumable by config hash and the mesh's, the
    orientation's and the model's fingerprints.

    Returns:
        ``WS/texture/model.obj``.
    Raises:
        InputError: no workspace, mesh, sparse model or images.
        ConfigError: a texture size or cell out of range; too many faces with ``simplify_to_fit`` off.
        ReconstructionError: no camera sees the mesh; the simplification could not fit the atlas.
    """
    progress = progress or Progress()
    plan_atlas(1, config.texture_size, max_size=config.max_texture_size, min_cell=config.min_cell_texels)  # bad sizes fail before any reading
    workspace.require()
    mesh_file = Path(config.mesh) if config.mesh else latest_mesh(workspace)
    if mesh_file is None:
        raise InputError(f"{workspace.root / 'mesh'}: no mesh; run `sfm-face mesh {workspace.root}` first")
    model = workspace.sparse_model_dir(0)
    out_dir = texture_dir(workspace)
    out = out_dir / "model.obj"
    outputs = [out, out_dir / "model.mtl", out_dir / "model.png", out_dir / "model.glb", out_dir / "model.ply"]
    inputs = [p for p in [mesh_file, workspace.masks_dir, workspace.orientation_path]
              + [model / f for f in ("cameras.bin", "images.bin", "cameras.txt", "images.txt")] if p.exists()]
    ours = workspace.rel(mesh_file) in workspace.read_manifest("mesh").get("outputs", {})
    st = workspace.stage(STAGE, config, FORMAT, inputs=inputs, after=["mapping", "mesh"] if ours else ["mapping"], outputs=[out_dir],
                         overwrite=overwrite)
    if st.current and all(p.exists() for p in outputs):
        return st.skipped(out)
    t0 = time.perf_counter()
    with progress.task("texture: visibility, blending, atlas", total=3) as task:
        from sfm_face.geometry import frame
        from sfm_face.surface.stage import edge_manifold_faces
        from sfm_face.texture.export import png_bytes, vertex_normals, write_glb

        mesh = read_mesh_ply(mesh_file)
        orientation = frame.read(workspace)  # the mesh's frame (the mesh stage's)
        model_from_colmap = frame.Similarity.from_dict(orientation) if orientation else frame.Similarity.identity()
        metres_per_unit = 0.001 if orientation and orientation.get("units") == "mm" else None
        rec = workspace.read_sparse_model()
        vertices_in_colmap = model_from_colmap.inverse().apply(mesh.vertices)
        views = workspace_views(workspace, rec, vertices_in_colmap, config)
        task.advance()
        model_tex = texture_mesh(vertices_in_colmap, mesh.triangles, views, config)
        task.advance()
        vertices = model_from_colmap.apply(model_tex.vertices)  # back into the model frame
        keep, _ = edge_manifold_faces(vertices, model_tex.triangles)  # a no-op on the mesh stage's meshes; a simplified copy may need it
        triangles, corner_uvs = model_tex.triangles[keep], model_tex.corner_uvs[keep]
        normals = vertex_normals(vertices, triangles)
        with atomic_dir(out_dir) as tmp:
            png = png_bytes(model_tex.texture, tmp / "model.png")
            write_obj(tmp, "model", vertices, triangles, corner_uvs, model_tex.texture, normals=normals, png=png)
            write_glb(tmp / "model.glb", vertices, triangles, corner_uvs, model_tex.texture, normals=normals, png=png,
                      metres_per_unit=metres_per_unit)
            write_coloured_ply(tmp / "model.ply", vertices, triangles, model_tex.vertex_colours)
            if model_tex.coverage_maps:  # the subject's pixels the model lacks, per view (report.html shows it)
                import cv2

                sheet = coverage_sheet(model_tex.coverage_maps, model_tex.figures.get("coverage", {}))
                if not cv2.imwrite(str(tmp / "coverage.png"), sheet[:, :, ::-1]):
                    raise InputError(f"{out_dir / 'coverage.png'}: cannot write; check that the folder is writable and the disk not full")
        task.advance()
    figures = {"seconds": round(time.perf_counter() - t0, 3), "mesh": workspace.rel(mesh_file), **model_tex.figures,
               "faces_written": int(keep.sum()), "faces_removed_non_manifold": int((~keep).sum()), "frame": {"units": (orientation or {}).get("units", "colmap"), **model_from_colmap.as_dict()}}
    result = st.done(figures, path=out)
    logger.info("texture: %d faces (%d seen) in a %d px atlas in %.1f s -> %s", len(model_tex.triangles), model_tex.figures["faces_seen"],
                model_tex.figures["texture_size"], figures["seconds"], out)
    return result
