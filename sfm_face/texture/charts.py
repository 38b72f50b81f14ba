"""Charts of the atlas: connected faces with the same source view, each laid out as its own photo region.

* A **chart** is a connected group of faces (across shared edges) with the same label (texture/labels.py). Its UVs
  are the projection of its corners into that view (image coordinates, lens distortion included), turned by the
  angle of the points' minimum-area rectangle so its long side lies along the atlas rows, scaled by one factor
  ``k`` (atlas texels per photo pixel) shared by all charts, and shifted to the chart's place: the chart's texels
  are the photo resampled, no parametrisation library is needed (Waechter et al. 2014).
* **Tiles**: a chart is cut into square tiles (by face centroid, in its turned frame) before packing. A tile border
  inside a chart is no seam (same photo, same levelling on both sides; only the UVs part), and interior tiles pack
  as full squares where a whole chart's outline (legs, ears) leaves large gaps: atlas fill on Spot 51% with whole
  charts, 70% with tiles of 128 texels.
* Faces no view sees have no photo: they get one square cell of ``cell`` texels each (a per-face block laid out by
  :func:`sfm_face.texture.atlas.cell_block`), packed like a piece; their colour is diffused from the seen surface.
* **Packing** (texture/packing.py): the pieces' exact column profiles, grown by the padding, placed from the top of
  the atlas by a "Tetris" horizon, each piece also tried turned by 180 degrees. ``k`` is the largest scale found
  to pack; the atlas grows by doublings while ``k`` would be below ``min_texel_scale`` and the ceiling allows.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.texture.atlas import MAX_TEXTURE_SIZE, Atlas, cell_block
from sfm_face.texture.packing import horizon_pack, profiles

logger = logging.getLogger(__name__)

BLOCKS = 2048  # the packing grid: an atlas side in blocks (1 texel up to 2048 px, 2 at 4096); 1024 blocks: Spot's fill 65%, not 70%


def chart_ids(labels: NDArray[np.int64], faces: NDArray[np.int64]) -> tuple[NDArray[np.int64], int]:
    """Connected components of the faces with the same label (scipy.sparse.csgraph, deterministic order).

    Args:
        labels: (F,) view per face, negative for unseen faces.
        faces: (E, 2) adjacent faces.
    Returns:
        (F,) chart of each seen face (-1 for unseen faces) and the number of charts.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = len(labels)
    same = (labels[faces[:, 0]] == labels[faces[:, 1]]) & (labels[faces[:, 0]] >= 0)
    a, b = faces[same, 0], faces[same, 1]
    graph = coo_matrix((np.ones(len(a), np.int8), (a, b)), shape=(F, F))
    _, comp = connected_components(graph, directed=False)
    seen = labels >= 0
    ids = np.full(F, -1, np.int64)
    # number the components of the seen faces 0..n-1 in order of their first face
    _, first, inv = np.unique(comp[seen], return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    ids[seen] = rank[inv]
    return ids, len(first)


@dataclass(frozen=True, kw_only=True)
class ChartShapes:
    """The pieces the atlas packs: charts turned to lie along the atlas rows, large ones cut into tiles."""

    piece: NDArray[np.int64]  # (F,) piece of each face, -1 for none
    chart_of_piece: NDArray[np.int64]  # (N,) chart each piece belongs to
    extent: NDArray[np.float64]  # (N, 2) width and height of each piece in photo pixels
    local: NDArray[np.float64]  # (F, 3, 2) turned corners minus the piece's lowest corner, photo pixels (0: unseen)


def chart_shapes(corner_px: NDArray[np.float64], chart: NDArray[np.int64], num_charts: int, *, tile: float = 0.0) -> ChartShapes:
    """Turn every chart by the angle of its corners' minimum-area rectangle (cv2.minAreaRect, long side along the
    rows) and cut it into square tiles of ``tile`` photo pixels (by face centroid; 0: whole charts).

    A tile border inside a chart is no seam: both sides come from the same photo with the same levelling, only the
    UVs part (the packing is then tighter: interior tiles are full squares).

    Args:
        corner_px: (F, 3, 2) image coordinates of every face corner in the face's view (rows of unseen faces ignored).
        chart: (F,) chart per face, -1 for none.
        num_charts: charts.
        tile: tile side in photo pixels (0: no tiles).
    Returns:
        The pieces, numbered by chart, then tile row, then tile column.
    """
    rot = np.tile(np.eye(2), (num_charts, 1, 1))
    faces = np.flatnonzero(chart >= 0)
    order = faces[np.argsort(chart[faces], kind="stable")]
    bounds = np.searchsorted(chart[order], np.arange(num_charts + 1))
    pts_all = corner_px[order].reshape(-1, 2).astype(np.float32)
    for c in range(num_charts):  # one call per chart (not per face): the rectangle's angle
        pts = pts_all[3 * bounds[c] : 3 * bounds[c + 1]]
        (_, _), (w, h), ang = cv2.minAreaRect(pts)
        t = math.radians(ang) + (math.pi / 2 if h > w else 0.0)
        rot[c] = [[math.cos(t), math.sin(t)], [-math.sin(t), math.cos(t)]]
    q = np.einsum("fij,fkj->fki", rot[chart[faces]], corner_px[faces])  # (n, 3, 2) turned corners
    lo = np.full((num_charts, 2), np.inf)
    np.minimum.at(lo, np.repeat(chart[faces], 3), q.reshape(-1, 2))
    q -= lo[chart[faces]][:, None]
    if tile > 0:
        cell = np.floor(q.mean(1) / tile).astype(np.int64)  # (n, 2) tile column, row
    else:
        cell = np.zeros((len(faces), 2), np.int64)
    span = cell.max(0, initial=0) + 1 if len(faces) else np.ones(2, np.int64)
    key = (chart[faces] * span[1] + cell[:, 1]) * span[0] + cell[:, 0]
    ukey, piece_of = np.unique(key, return_inverse=True)
    N = len(ukey)
    plo = np.full((N, 2), np.inf)
    phi = np.full((N, 2), -np.inf)
    pid = np.repeat(piece_of, 3)
    np.minimum.at(plo, pid, q.reshape(-1, 2))
    np.maximum.at(phi, pid, q.reshape(-1, 2))
    local = np.zeros(corner_px.shape)
    local[faces] = q - plo[piece_of][:, None]
    piece = np.full(len(chart), -1, np.int64)
    piece[faces] = piece_of
    return ChartShapes(piece=piece, chart_of_piece=ukey // (span[0] * span[1]), extent=phi - plo, local=local)


@dataclass(frozen=True, kw_only=True)
class Layout:
    """Where every piece and the unseen faces' cells lie in the atlas."""

    size: int  # atlas side in texels
    scale: float  # k: atlas texels per photo pixel of every chart
    padding: int  # gutter texels on each side of a piece (a whole number of blocks)
    block: int  # packing grid in texels
    offset: NDArray[np.float64]  # (N, 2) atlas position (column, row) of each piece's lowest corner (turned or not)
    turned: NDArray[np.bool_]  # (N,) pieces turned by 180 degrees
    span: NDArray[np.float64]  # (N, 2) texels a turned piece's coordinates are mirrored in (its columns and rows)
    cells: Atlas | None  # layout of the unseen faces' cells inside their block (None: no unseen face)
    cells_offset: tuple[int, int]  # atlas position (column, row) of that block's top-left texel


@dataclass(frozen=True, kw_only=True)
class _Packed:
    k: float
    pos: NDArray[np.int64]  # (N + 1, 2) blocks
    turned: NDArray[np.bool_]
    rows: int  # texels
    block: int
    pad: int  # blocks
    span: NDArray[np.float64]  # (N, 2) texels


def plan_layout(shapes: ChartShapes, num_unseen: int, *, size: int, max_size: int, cell: int, padding: int,
                min_scale: float) -> Layout:
    """Size the atlas and place the pieces (see module docstring and texture/packing.py).

    Starting at ``size``, the atlas doubles (up to ``max_size``) while the pieces at ``min_scale`` and the unseen
    faces' block do not fit; then ``k`` is the largest scale found to pack: from the area, secant steps on the
    packed height (which grows with ``k^2``) keep the best ``k`` that fits (within 0.5% of the height). When even a
    tiny scale does not pack (thousands of pieces in a small atlas) the padding is dropped, then the atlas grows
    beyond ``max_size``.

    Args:
        shapes: the pieces (N).
        num_unseen: faces that get a cell.
        size: starting atlas side.
        max_size: ceiling of the growth.
        cell: cell side of an unseen face in texels.
        padding: gutter texels per side.
        min_scale: texels per photo pixel below which the atlas grows.
    Returns:
        The layout.
    """
    n = math.ceil(math.sqrt(num_unseen)) if num_unseen else 0
    side = n * cell
    area = float((shapes.extent[:, 0] * shapes.extent[:, 1]).sum()) if len(shapes.extent) else 0.0
    faces = np.flatnonzero(shapes.piece >= 0)

    def pack(k: float, S: int, pad_texels: int) -> _Packed:
        blk = max(1, S // BLOCKS)
        pad = -(-pad_texels // blk)
        prof = profiles(shapes.piece[faces], shapes.local[faces] * (k / blk), shapes.extent * (k / blk), pad,
                        (-(-side // blk),) * 2 if side else None)
        pos, turned, rows = horizon_pack(prof, S // blk)
        N = len(shapes.extent)
        span = (np.stack([prof.width[:N], prof.height[:N]], 1) - 2 * pad).astype(np.float64) * blk
        return _Packed(k=k, pos=pos, turned=turned[:N], rows=rows * blk, block=blk, pad=pad, span=span)

    def best_scale(S: int, pad_texels: int) -> _Packed | None:
        if area <= 0:
            got = pack(1.0, S, pad_texels)
            return got if got.rows <= S else None
        k = math.sqrt(0.6 * max(S * S - side * side, 1) / area)
        best: _Packed | None = None  # the largest k that packed
        too_big = math.inf  # the smallest k that did not
        for _ in range(16):
            got = pack(k, S, pad_texels)
            if got.rows <= S:
                best = got if best is None or k > best.k else best
            else:
                too_big = min(too_big, k)
            lo = best.k if best is not None else 0.0
            if best is not None and (best.rows >= 0.995 * S or too_big / lo < 1.002):
                break
            step = k * min(math.sqrt(S / max(got.rows, 1)), 2.0)  # the packed height grows with k^2
            k = step if lo < step < too_big else (math.sqrt(lo * too_big) if lo > 0 and too_big < math.inf else
                                                  (0.7 * k if lo == 0 else 1.3 * lo))
        while best is None and k > 1e-4:  # nothing packed yet: shrink until it does
            k *= 0.7
            got = pack(k, S, pad_texels)
            if got.rows <= S:
                best = got
        return best

    found = best_scale(size, padding)
    while size * 2 <= max_size and (found is None or found.k < min_scale):
        size *= 2
        found = best_scale(size, padding)
    pad_texels = padding
    while found is None:
        if pad_texels:
            logger.warning("texture: %d pieces do not pack into a %d px atlas with %d texels of padding; packed without",
                           len(shapes.extent), size, padding)
            pad_texels = 0
        elif size < MAX_TEXTURE_SIZE:  # more unseen cells and pieces than max_size holds: beyond the ceiling
            size *= 2
            logger.warning("texture: %d pieces and %d unseen faces do not fit a %d px atlas; grown to %d px",
                           len(shapes.extent), num_unseen, size // 2, size)
        else:  # cannot happen: the stage simplifies meshes with more faces than max_size holds as cells
            raise RuntimeError(f"texture: {len(shapes.extent)} pieces and {num_unseen} unseen faces do not fit {size} px (a bug)")
        found = best_scale(size, pad_texels)
    if found.k < min_scale:
        logger.info("texture: the charts get %.2f texels per photo pixel in the %d px atlas (max_texture_size %d): the photos "
                    "are downsampled", found.k, size, max_size)
    N = len(shapes.extent)
    origin = (found.pos + found.pad) * found.block
    cells = cell_block(num_unseen, cell) if num_unseen else None
    return Layout(size=size, scale=found.k, padding=found.pad * found.block, block=found.block, offset=origin[:N].astype(np.float64),
                  turned=found.turned, span=found.span, cells=cells,
                  cells_offset=(int(origin[N, 0]), int(origin[N, 1])) if side else (0, 0))


def chart_uvs(shapes: ChartShapes, layout: Layout, unseen: NDArray[np.int64]) -> NDArray[np.float64]:
    """(F, 3, 2) OBJ UVs (v up) of every face corner: charts from their photo coordinates, unseen faces from their cells.

    Args:
        shapes: the pieces and the faces' turned photo coordinates.
        layout: the placement.
        unseen: (U,) faces that get a cell, in cell order.
    Returns:
        The UVs.
    """
    F = len(shapes.piece)
    xy = np.zeros((F, 3, 2))
    seen = np.flatnonzero(shapes.piece >= 0)
    p = shapes.piece[seen]
    own = layout.scale * shapes.local[seen]
    turned = layout.turned[p][:, None, None]
    xy[seen] = np.where(turned, layout.span[p][:, None] - own, own) + layout.offset[p][:, None]
    if layout.cells is not None and len(unseen):
        cell_uv = layout.cells.corner_uvs  # in the block's own [0, 1] square
        b = layout.cells.size
        ox, oy = layout.cells_offset
        xy[unseen, :, 0] = ox + cell_uv[..., 0] * b
        xy[unseen, :, 1] = oy + (1.0 - cell_uv[..., 1]) * b
    S = layout.size
    return np.stack([xy[..., 0] / S, 1.0 - xy[..., 1] / S], -1)
