"""Visibility, view weights, exposure balance and the baking of the atlas, all vectorised.

* Visibility of face f in view c: the face's centroid is in front of the camera, inside the image
  (all three corners too) and inside the mask if any, the face is front-facing (or, with ``back_faces``,
  seen from behind when no view sees it from the front), and a ray from the camera centre hits the mesh
  (Open3D RaycastingScene, Embree) no earlier than the centroid.
* Weight (Enciso et al., "Synthesis of 3D faces", seed 001: cosine of the angle between the normal
  and the viewing direction), extended by resolution: ``w = cos^p * (f / d)^2``, the face's
  projected area in pixels per unit area; zero when not visible or ``cos < min_cos``. With ``back_faces`` a face
  that no view sees from the front may be seen from behind (``cos < -min_cos``: the inside of the mesh through a
  hole in it), with ``|cos|`` in the weight.
* Exposure: gains g_c per image and channel minimising
  ``sum_(i<j) n_ij (log g_i - log g_j - m_ij)^2`` with ``m_ij`` the median log ratio of the colours
  of the faces both see and ``sum log g = 0`` (a gauge), solved by least squares.
* Baking (:func:`bake`): every face gets a view (texture/labels.py), the faces are grouped into charts laid out in
  the atlas (texture/charts.py), and every texel inside a chart's triangle (found by ray casting the flat UV
  triangles, :func:`sfm_face.texture.atlas.rasterise_uvs`) takes its colour: in CHART and BEST modes the photo of
  the chart's view at the texel's image position (the barycentric mix of the face's projected corners, i.e. the
  photo resampled), times the exposure gain, plus the levelling correction (texture/level.py); in BLEND mode the
  mean of every view that sees the face at the texel's 3D point, weighted by the view weights interpolated from
  the vertices. Faces no view sees get a cell each, coloured from their vertices' diffused colours. Every texel no
  triangle covers then takes the colour of the nearest covered texel (a dilation: bilinear and mip lookups at a
  chart border read the chart's own colour).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ReconstructionError
from sfm_face.texture.atlas import rasterise_uvs
from sfm_face.texture.charts import Layout, chart_ids, chart_shapes, chart_uvs, plan_layout
from sfm_face.texture.config import BlendMode, PhotoSampling, TextureConfig
from sfm_face.texture.labels import Labelling, candidates, edge_faces, label_faces, seam_weights
from sfm_face.texture.level import global_levelling, make_nodes, seam_blending
from sfm_face.texture.views import TexView, sample_image

logger = logging.getLogger(__name__)


def face_normals(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(F, 3) unit normals (counter-clockwise = outside) and (F,) areas."""
    v = vertices[triangles]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    a = np.linalg.norm(n, axis=1)
    return n / np.maximum(a, 1e-30)[:, None], 0.5 * a


def raycasting_scene(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> object:
    """An Open3D RaycastingScene holding the mesh (geometry id 0)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    return scene


@dataclass(frozen=True, kw_only=True)
class ViewWeights:
    """Per face and view: visibility and weight."""

    visible: NDArray[np.bool_]  # (F, C)
    weight: NDArray[np.float64]  # (F, C), 0 where not visible
    cos: NDArray[np.float64]  # (F, C) cosine between the face normal and the direction to the camera


def view_weights(vertices: NDArray[np.float64], triangles: NDArray[np.int64], views: list[TexView], config: TextureConfig,
                 scene: object | None = None) -> ViewWeights:
    """Visibility by ray casting and the weights of every (face, view) pair (see module docstring).

    Args:
        vertices: (V, 3).
        triangles: (F, 3).
        views: C views.
        config: weighting options.
        scene: a RaycastingScene of this mesh (built when None).
    Returns:
        The weights.
    """
    import open3d as o3d

    scene = scene or raycasting_scene(vertices, triangles)
    normals, _ = face_normals(vertices, triangles)
    tri = vertices[triangles]
    centroid = tri.mean(1)
    diag = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    eps = config.visibility_epsilon_rel * diag
    F, C = len(triangles), len(views)
    visible = np.zeros((F, C), bool)
    weight = np.zeros((F, C))
    cosv = np.zeros((F, C))
    behind = np.zeros((F, C), bool)
    for c, view in enumerate(views):  # a handful of views; everything inside is vectorised over faces
        d = view.centre - centroid
        dist = np.linalg.norm(d, axis=1)
        d /= np.maximum(dist, 1e-30)[:, None]
        cos = np.einsum("ij,ij->i", normals, d)
        uvv, depthv = view.project(vertices)  # each vertex once (the corners share them: 6x fewer points)
        uv = uvv[triangles]  # (F, 3, 2)
        depth = depthv[triangles]
        inside = np.all((uv[..., 0] >= 0.5) & (uv[..., 0] <= view.width - 0.5) & (uv[..., 1] >= 0.5)
                        & (uv[..., 1] <= view.height - 0.5) & (depth > 0), axis=1)
        ok = inside & ((cos > config.min_cos) | ((cos < -config.min_cos) if config.back_faces else False))
        if view.mask is not None and ok.any():
            cuv, _ = view.project(centroid[ok])
            col = np.clip((cuv[:, 0] - 0.5).round().astype(int), 0, view.width - 1)
            row = np.clip((cuv[:, 1] - 0.5).round().astype(int), 0, view.height - 1)
            idx = np.flatnonzero(ok)
            ok[idx[~view.mask[row, col]]] = False
        idx = np.flatnonzero(ok)
        if idx.size:
            rays = np.empty((idx.size, 6), np.float32)
            rays[:, :3] = view.centre
            rays[:, 3:] = -d[idx]
            hit = scene.cast_rays(o3d.core.Tensor(rays))  # type: ignore[attr-defined]
            t_hit = hit["t_hit"].numpy()
            prim = hit["primitive_ids"].numpy().astype(np.int64)
            seen = (prim == idx) | (t_hit >= dist[idx] - eps)
            visible[idx[seen], c] = True
        behind[:, c] = visible[:, c] & (cos < 0)
        cosv[:, c] = cos
        w = np.abs(cos) ** config.cos_power * (view.focal / np.maximum(np.abs(dist), 1e-30)) ** 2
        weight[:, c] = np.where(visible[:, c], w, 0.0)
    # views from behind count only for the faces no view sees from the front
    front = visible & ~behind
    drop = behind & front.any(1, keepdims=True)
    visible &= ~drop
    weight[drop] = 0.0
    return ViewWeights(visible=visible, weight=weight, cos=cosv)


def keep_best_views(weights: ViewWeights, k: int) -> ViewWeights:
    """``weights`` with each face's views cut to the ``k`` of the highest weight (``k`` <= 0 or >= C: unchanged).

    Ties go to the lower view index (a stable sort), so the result does not depend on anything but the inputs.
    """
    F, C = weights.weight.shape
    if k <= 0 or k >= C or F == 0:
        return weights
    order = np.argsort(-weights.weight, axis=1, kind="stable")[:, :k]
    keep = np.zeros((F, C), bool)
    np.put_along_axis(keep, order, True, axis=1)
    keep &= weights.visible
    return ViewWeights(visible=keep, weight=np.where(keep, weights.weight, 0.0), cos=weights.cos)


def exposure_gains(face_colours: NDArray[np.float64], visible: NDArray[np.bool_], *, max_gain: float, min_shared: int = 20) -> NDArray[np.float64]:
    """Per-view, per-channel gains from co-visible faces (least squares on log ratios, see module docstring).

    Args:
        face_colours: (F, C, 3) colour of each face in each view (mean over its centroid), in [0, 1].
        visible: (F, C).
        max_gain: clip of the gains.
        min_shared: view pairs sharing fewer faces give no equation.
    Returns:
        (C, 3) gains; ones when no pair overlaps.
    """
    F, C = visible.shape
    logc = np.log(np.clip(face_colours, 1e-3, None))
    rows, rhs, wts = [], [], []
    for i in range(C):  # C (C - 1) / 2 view pairs; each is vectorised over the faces view i sees
        fi = np.flatnonzero(visible[:, i])
        if fi.size < min_shared:
            continue
        vis_i, log_i = visible[fi], logc[fi]
        shared = vis_i[:, i + 1 :].sum(0)
        for j in np.flatnonzero(shared >= min_shared) + i + 1:
            both = vis_i[:, j]
            m = np.median(log_i[both, j] - log_i[both, i], axis=0)  # (3,): g_i c_i = g_j c_j -> log g_i - log g_j = m
            r = np.zeros(C)
            r[i], r[j] = 1.0, -1.0
            rows.append(r)
            rhs.append(m)
            wts.append(np.sqrt(both.sum()))
    if not rows:
        return np.ones((C, 3))
    A = np.array(rows) * np.array(wts)[:, None]
    b = np.array(rhs) * np.array(wts)[:, None]
    gauge = np.full((1, C), 10.0 * max(wts))
    A = np.vstack([A, gauge])
    b = np.vstack([b, np.zeros((1, 3))])
    logg, *_ = np.linalg.lstsq(A, b, rcond=None)
    return np.clip(np.exp(logg), 1.0 / max_gain, max_gain)


def diffuse_face_colours(triangles: NDArray[np.int64], num_vertices: int, face_colours: NDArray[np.floating],
                         known: NDArray[np.bool_], *, max_rings: int) -> tuple[NDArray[np.float64], NDArray[np.bool_], int]:
    """Spread the colours of the ``known`` faces over the mesh, one ring of faces at a time.

    Each ring: every vertex of a coloured face takes the mean colour of its coloured faces; every uncoloured face
    with a coloured vertex takes the mean of its coloured vertices. Stops when no face changes or after
    ``max_rings`` rings; a component with no known face stays uncoloured.

    Args:
        triangles: (F, 3) vertex indices.
        num_vertices: V.
        face_colours: (F, 3) colours of the known faces (the others are ignored).
        known: (F,) faces whose colour is given.
        max_rings: most rings spread.
    Returns:
        Vertex colours (V, 3) from every coloured face, which faces are coloured (F,) (the known ones included),
        and the number of rings spread.
    """
    col = np.asarray(face_colours, np.float64).copy()
    done = np.asarray(known, bool).copy()
    flat = triangles.ravel()

    def vertex_colours() -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        w = np.repeat(done.astype(np.float64), 3)
        cnt = np.bincount(flat, weights=w, minlength=num_vertices)
        vsum = np.stack([np.bincount(flat, weights=w * np.repeat(col[:, c], 3), minlength=num_vertices) for c in range(3)], 1)
        return vsum / np.maximum(cnt, 1e-30)[:, None], cnt > 0

    rings = 0
    while rings < max_rings:
        vcol, vok = vertex_colours()
        ok = vok[triangles]  # (F, 3)
        new = ~done & ok.any(1)
        if not new.any():
            break
        col[new] = (vcol[triangles[new]] * ok[new][..., None]).sum(1) / ok[new].sum(1, keepdims=True)
        done |= new
        rings += 1
    vcol, _ = vertex_colours()
    return vcol, done, rings


def face_view_colours(centroid: NDArray[np.float64], views: list[TexView], visible: NDArray[np.bool_]) -> NDArray[np.float64]:
    """(F, C, 3) colour of each face's centroid in each view that sees it (0 elsewhere): the exposure balance's data."""
    F, C = visible.shape
    fc = np.zeros((F, C, 3))
    for c, view in enumerate(views):
        idx = np.flatnonzero(visible[:, c])
        if idx.size:
            uv, _ = view.project(centroid[idx])
            fc[idx, c] = sample_image(view.rgb, uv)
    return fc


@dataclass(frozen=True, kw_only=True)
class Baked:
    """The baked atlas, its layout and its figures."""

    texture: NDArray[np.float32]  # (S, S, 3) RGB in [0, 1]
    unlevelled: NDArray[np.float32]  # (S, S, 3) the same before the colour levelling and seam blending (figures)
    corner_uvs: NDArray[np.float64]  # (F, 3, 2) OBJ UVs (v up)
    seen_faces: NDArray[np.bool_]  # (F,) faces some view textures
    gains: NDArray[np.float64]  # (C, 3) exposure gains applied
    best_view: NDArray[np.int64]  # (F,) index of the best view (-1 unseen)
    labelling: Labelling  # the view of each face (-1 unseen) and its energy
    charts: NDArray[np.int64]  # (F,) chart of each seen face, -1 for unseen faces
    num_charts: int  # charts (connected faces with one view)
    pieces: NDArray[np.int64]  # (F,) piece (chart tile) each seen face is packed in, -1 for unseen faces
    layout: Layout  # atlas size, chart scale and placement
    covered: NDArray[np.bool_]  # (S, S) texels inside a face's UV triangle
    filled_faces: NDArray[np.bool_]  # (F,) unseen faces coloured from the seen surface around them
    fill_rings: int  # rings of faces the colour was spread over
    seam_vertices: int  # vertices on a chart border with two or more views
    seconds: dict[str, float]  # labelling, layout, colour, levelling


def bake(vertices: NDArray[np.float64], triangles: NDArray[np.int64], views: list[TexView], weights: ViewWeights,
         config: TextureConfig, *, size: int) -> Baked:
    """Label, chart, pack and colour the atlas (see module docstring).

    Args:
        vertices: (V, 3).
        triangles: (F, 3).
        views: C views.
        weights: visibility and weights of the (face, view) pairs that may colour a face.
        config: options.
        size: starting atlas side (grown up to ``config.max_texture_size`` when the charts need it).
    Returns:
        The atlas and its layout.
    Raises:
        ReconstructionError: no view sees any face.
    """
    t0 = time.perf_counter()
    F, C = weights.weight.shape
    seen = weights.visible.any(1)
    if not seen.any():
        raise ReconstructionError("no camera sees any face of the mesh; check that the mesh and the sparse model share a frame")
    tri = vertices[triangles]
    centroid = tri.mean(1)
    gains = np.ones((C, 3))
    if config.balance_exposure and C > 1:
        gains = exposure_gains(face_view_colours(centroid, views, weights.visible), weights.visible, max_gain=config.max_gain)
    best = np.where(seen, np.argmax(weights.weight, axis=1), -1).astype(np.int64)
    # labelling: one view per face
    _, areas = face_normals(vertices, triangles)
    cand = candidates(weights.weight, weights.visible, areas)
    edges, adj, _ = edge_faces(triangles)
    seam_cost = 0.0 if config.mode == BlendMode.BEST else config.seam_cost
    labelling = label_faces(cand, adj, seam_weights(vertices, edges, seam_cost), iterations=config.label_iterations)
    labels = labelling.labels
    t1 = time.perf_counter()
    # charts and their layout
    chart, num_charts = chart_ids(labels, adj)
    corner_px = np.zeros((F, 3, 2))
    for c, view in enumerate(views):  # each vertex projected once per view that labels a face
        idx = np.flatnonzero(labels == c)
        if idx.size:
            used = np.unique(triangles[idx])
            uv, _ = view.project(vertices[used])
            corner_px[idx] = uv[np.searchsorted(used, triangles[idx])]
    tile = 0.0
    if config.chart_tile_texels > 0:  # the tile side in photo pixels at about the scale the charts will get (65% fill)
        d1, d2 = corner_px[seen, 1] - corner_px[seen, 0], corner_px[seen, 2] - corner_px[seen, 0]
        area_px = 0.5 * float(np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]).sum())
        tile = config.chart_tile_texels / max(math.sqrt(0.65 * size * size / max(area_px, 1e-9)), config.min_texel_scale)
    shapes = chart_shapes(corner_px, chart, num_charts, tile=tile)
    unseen = np.flatnonzero(~seen)
    layout = plan_layout(shapes, len(unseen), size=size, max_size=max(size, config.max_texture_size), cell=config.min_cell_texels,
                         padding=config.chart_padding, min_scale=config.min_texel_scale)
    uvs = chart_uvs(shapes, layout, unseen)
    S = layout.size
    texel, tface, tbary = rasterise_uvs(uvs, S)
    covered = np.zeros(S * S, bool)
    covered[texel] = True
    on_chart = seen[tface]
    texel, tface, tbary = texel[on_chart], tface[on_chart], tbary[on_chart]
    t2 = time.perf_counter()
    # colours of the chart texels
    if config.mode == BlendMode.BLEND:
        shade = _blend_shader(vertices, triangles, views, weights, gains, cubic=config.photo_sampling == PhotoSampling.CUBIC)
    else:
        shade = _chart_shader(corner_px, labels, views, gains)
    raw = shade(tface, tbary)
    t3 = time.perf_counter()
    corr_nodes: NDArray[np.float64] | None = None
    corner_nodes = np.zeros((F, 3), np.int64)
    seam_vertices = 0
    if config.mode != BlendMode.BLEND and config.level_colours:
        nodes = make_nodes(triangles, labels, C)
        seam_vertices = int(len(np.unique(nodes.vertex[nodes.seam_pairs.ravel()])))
        f = np.zeros((len(nodes.vertex), 3))
        for c, view in enumerate(views):  # the view's colour at each of its nodes' vertices (blurred: one pixel of noise)
            idx = np.flatnonzero(nodes.label == c)
            if idx.size:
                uv, _ = view.project(vertices[nodes.vertex[idx]])
                f[idx] = sample_image(cv2.GaussianBlur(view.rgb, (0, 0), 1.0), uv) * gains[c]
        g = global_levelling(nodes, f, smoothness=config.level_smoothness)
        corr_nodes = g + seam_blending(nodes, f + g, band=config.seam_band_rings)
        corner_nodes = nodes.corner  # -1 for unlabelled faces, whose rows are never read
        final = raw + np.einsum("nk,nkc->nc", tbary, corr_nodes[corner_nodes[tface]]).astype(np.float32)
    else:
        final = raw
    np.clip(final, 0.0, 1.0, out=final)
    t4 = time.perf_counter()
    # faces no view sees: one cell each, coloured from the seen surface around them
    fill = np.asarray(config.fill_rgb, np.float32)
    filled = np.zeros(F, bool)
    rings = 0
    cell_rows = cell_cols = np.zeros(0, np.int64)
    cell_rgb = np.zeros((0, 3), np.float32)
    if layout.cells is not None:
        cells = layout.cells
        rows, cols = cells.texel_index()  # (U, s * s) inside the block
        vcol_unseen = np.broadcast_to(fill, (len(unseen), 3, 3)).astype(np.float64)
        if config.fill_unseen:
            third = np.full((int(seen.sum()), 3), 1.0 / 3.0)
            seen_idx = np.flatnonzero(seen)
            face_col = np.zeros((F, 3))
            face_col[seen_idx] = shade(seen_idx, third)
            if corr_nodes is not None:
                face_col[seen_idx] += corr_nodes[corner_nodes[seen_idx]].mean(1)
            vcol, coloured, rings = diffuse_face_colours(triangles, len(vertices), np.clip(face_col, 0.0, 1.0), seen,
                                                         max_rings=config.fill_max_rings)
            filled = coloured & ~seen
            ok = filled[unseen]
            vcol_unseen = vcol_unseen.copy()
            vcol_unseen[ok] = vcol[triangles[unseen[ok]]]
        cell_rgb = np.einsum("tk,ukc->utc", cells.template_bary, vcol_unseen).reshape(-1, 3).astype(np.float32)
        ox, oy = layout.cells_offset
        cell_rows, cell_cols = (rows + oy).ravel(), (cols + ox).ravel()
    have = np.zeros(S * S, bool)
    have[cell_rows * S + cell_cols] = True
    have[texel] = True
    nearest = _nearest_coloured(have.reshape(S, S))
    out = []
    for colours in (final, raw):
        img = np.zeros((S * S, 3), np.float32)
        img[cell_rows * S + cell_cols] = cell_rgb
        img[texel] = colours
        img = img[nearest] if nearest is not None else img
        if not have.any():
            img[:] = fill
        out.append(img.reshape(S, S, 3))
    t5 = time.perf_counter()
    return Baked(texture=out[0], unlevelled=out[1], corner_uvs=uvs, seen_faces=seen, gains=gains, best_view=best, labelling=labelling,
                 charts=chart, num_charts=num_charts, pieces=shapes.piece, layout=layout, covered=covered.reshape(S, S), filled_faces=filled,
                 fill_rings=rings, seam_vertices=seam_vertices,
                 seconds={"labels": t1 - t0, "layout": t2 - t1, "colour": t3 - t2, "level": t4 - t3, "unseen_and_dilation": t5 - t4})


def _nearest_coloured(have: NDArray[np.bool_]) -> NDArray[np.int64] | None:
    """(S * S,) for every texel the flat index of the nearest texel with a colour (itself if it has one), by
    cv2.distanceTransformWithLabels: the dilation that gives the empty texels their chart's border colour. None when
    every texel or none has a colour."""
    if have.all() or not have.any():
        return None
    _, lab = cv2.distanceTransformWithLabels((~have).astype(np.uint8), cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    src = np.flatnonzero(have.ravel())  # the labels number the texels with a colour in raster order, from 1
    return src[lab.ravel() - 1]


Shader = Callable[[NDArray[np.int64], NDArray[np.float64]], NDArray[np.float32]]  # (N,) faces, (N, 3) barycentrics -> (N, 3) RGB


def _chart_shader(corner_px: NDArray[np.float64], labels: NDArray[np.int64], views: list[TexView], gains: NDArray[np.float64]) -> Shader:
    """Colour at (face, barycentrics) of the face's own view: the photo at the mix of its projected corners, times the gain."""

    def shade(face: NDArray[np.int64], bary: NDArray[np.float64]) -> NDArray[np.float32]:
        out = np.zeros((len(face), 3), np.float32)
        lab = labels[face]
        for c, view in enumerate(views):
            idx = np.flatnonzero(lab == c)
            if idx.size:
                px = np.einsum("nk,nkd->nd", bary[idx], corner_px[face[idx]])
                out[idx] = sample_image(view.rgb, px) * gains[c].astype(np.float32)
        return out

    return shade


def _blend_shader(vertices: NDArray[np.float64], triangles: NDArray[np.int64], views: list[TexView], weights: ViewWeights,
                  gains: NDArray[np.float64], *, cubic: bool = False) -> Shader:
    """Colour at (face, barycentrics): every view that sees the face at that 3D point, weighted by the view weights
    averaged onto the vertices and interpolated (smooth across faces: no seams); each photo read bilinear, or bicubic
    clamped with ``cubic`` (:func:`~sfm_face.texture.views.sample_image`)."""
    w = weights.weight
    face_w = w / np.maximum(w.max(1, keepdims=True), 1e-30)
    vert_w = np.zeros((len(vertices), w.shape[1]))
    cnt = np.zeros(len(vertices))
    np.add.at(vert_w, triangles.ravel(), np.repeat(face_w, 3, axis=0))
    np.add.at(cnt, triangles.ravel(), 1.0)
    vert_w /= np.maximum(cnt, 1.0)[:, None]

    def shade(face: NDArray[np.int64], bary: NDArray[np.float64]) -> NDArray[np.float32]:
        pts = np.einsum("nk,nkd->nd", bary, vertices[triangles[face]])
        acc = np.zeros((len(face), 3), np.float32)
        wsum = np.zeros(len(face), np.float32)
        for c, view in enumerate(views):
            idx = np.flatnonzero(weights.visible[face, c] & (face_w[face, c] > 0))
            if idx.size == 0:
                continue
            uv, _ = view.project(pts[idx])
            tw = np.maximum(np.einsum("nk,nk->n", bary[idx], vert_w[triangles[face[idx]], c]), 1e-6).astype(np.float32)
            acc[idx] += sample_image(view.rgb, uv, cubic=cubic) * gains[c].astype(np.float32) * tw[:, None]
            wsum[idx] += tw
        return acc / np.maximum(wsum, 1e-30)[:, None]

    return shade
