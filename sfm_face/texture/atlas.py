"""Atlas layout helpers: per-face cells, the atlas size limits, and the rasterisation of UV triangles.

The chart atlas (texture/charts.py) uses the per-face cells only for the faces no view sees (:func:`cell_block`), and
:func:`rasterise_uvs` to find the face and barycentrics of every texel; :func:`plan_atlas` decides whether a mesh must
be simplified (every face could be unseen and need a cell). The per-face layout:

Every triangle gets its own square cell of ``s x s`` texels.

Cells are laid out row-major on a square grid of ``n = ceil(sqrt(F))`` cells per side, with
``s = floor(size / n)``. Triangle corners 0, 1, 2 map to the texel centres (0, 0), (s - 1, 0) and
(0, s - 1) of the cell (a right isosceles triangle). Texels beyond the hypotenuse get the colour
of the nearest hypotenuse point (clamped barycentrics), so every texel a bilinear lookup inside
the triangle touches belongs to that face: no bleeding between charts, no gutter pass needed.
One template of barycentrics serves every cell, which keeps baking a single vectorised pass.

A ``size`` atlas holds at most ``floor(size / min_cell)^2`` faces (``n <= size // min_cell``).
:func:`plan_atlas` sizes the atlas for a mesh: the configured size when the faces fit, else the
smallest doubling of it up to a ceiling that holds them, else the ceiling and the number of faces
the mesh must be simplified to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError

MIN_TEXTURE_SIZE, MAX_TEXTURE_SIZE = 64, 16384  # below 64 px an atlas holds < 441 faces at 3 texels (useless);
# 16384 is the largest texture desktop GPUs load (GL_MAX_TEXTURE_SIZE) and a 3 GiB float bake buffer


def check_texture_size(size: int, *, option: str = "texture size", fix: str = "use 2048 (default) or 4096") -> None:
    """ConfigError unless ``size`` is in ``MIN_TEXTURE_SIZE..MAX_TEXTURE_SIZE``.

    Args:
        size: atlas side in texels.
        option: how the message names the value.
        fix: what the message suggests.
    """
    if not MIN_TEXTURE_SIZE <= size <= MAX_TEXTURE_SIZE:
        raise ConfigError(f"{option} {size}: must be in {MIN_TEXTURE_SIZE}..{MAX_TEXTURE_SIZE}; {fix}")


def check_min_cell(min_cell: int) -> None:
    """ConfigError unless a cell of ``min_cell`` texels can hold its triangle's three corner texels (>= 2)."""
    if min_cell < 2:
        raise ConfigError(f"min_cell_texels {min_cell}: must be >= 2 (a cell needs distinct corner texels); use 3 (default)")


def atlas_capacity(size: int, min_cell: int) -> int:
    """Most faces a ``size`` x ``size`` atlas holds with cells of at least ``min_cell`` texels: ``floor(size / min_cell)^2``."""
    return (size // min_cell) ** 2


@dataclass(frozen=True, kw_only=True)
class AtlasPlan:
    """The atlas size chosen for a mesh and how many of its faces it textures."""

    size: int  # atlas side in texels: the configured size, a doubling of it, or the ceiling
    capacity: int  # faces that size holds at the minimum cell (atlas_capacity)
    faces_in: int  # faces of the mesh given
    faces: int  # faces to texture: faces_in when they fit, else capacity (simplify to this many)

    @property
    def simplify(self) -> bool:
        """True when the mesh has more faces than the largest allowed atlas holds."""
        return self.faces < self.faces_in


def plan_atlas(num_faces: int, size: int, *, max_size: int, min_cell: int = 3) -> AtlasPlan:
    """Size the atlas for ``num_faces`` faces: grow ``size`` by powers of two, then simplify.

    The candidates are ``size * 2^k`` for k = 0, 1, ... while ``<= max(size, max_size)``; the
    smallest that holds ``num_faces`` at ``min_cell`` texels per face wins (so a mesh that fits
    the configured size is textured exactly as before). When none does, the largest candidate is
    kept and ``faces`` is its capacity: the number of faces to simplify the mesh to.

    Args:
        num_faces: faces of the mesh (>= 1).
        size: configured atlas side (MIN_TEXTURE_SIZE..MAX_TEXTURE_SIZE).
        max_size: ceiling of the growth (same range; below ``size`` means no growth).
        min_cell: smallest cell side in texels (>= 2).
    Returns:
        The plan.
    Raises:
        ConfigError: a size, ceiling or cell outside its range, or no faces.
    """
    if num_faces < 1:
        raise ConfigError("the mesh has no faces to texture; rerun `sfm-face mesh`")
    check_texture_size(size)
    check_texture_size(max_size, option="max_texture_size", fix="use 4096 (default), or the texture size to keep it fixed")
    check_min_cell(min_cell)
    chosen = size
    while atlas_capacity(chosen, min_cell) < num_faces and 2 * chosen <= max_size:
        chosen *= 2
    capacity = atlas_capacity(chosen, min_cell)
    return AtlasPlan(size=chosen, capacity=capacity, faces_in=num_faces, faces=min(num_faces, capacity))


@dataclass(frozen=True, kw_only=True)
class Atlas:
    """Per-face cell layout of a square texture."""

    size: int  # texture side in texels
    cell: int  # cell side s in texels
    per_row: int  # cells per row n
    num_faces: int  # F
    corner_uvs: NDArray[np.float64]  # (F, 3, 2) OBJ UVs (v up) of the triangle corners
    template_xy: NDArray[np.int64]  # (s * s, 2) texel offsets (column, row) inside a cell
    template_bary: NDArray[np.float64]  # (s * s, 3) clamped barycentrics of those texels

    def texel_index(self) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
        """(F, s * s) rows and columns of every face's texels in the texture image."""
        f = np.arange(self.num_faces)
        cx = (f % self.per_row) * self.cell
        cy = (f // self.per_row) * self.cell
        cols = cx[:, None] + self.template_xy[None, :, 0]
        rows = cy[:, None] + self.template_xy[None, :, 1]
        return rows, cols


def make_atlas(num_faces: int, size: int, *, min_cell: int = 3) -> Atlas:
    """Lay out ``num_faces`` cells in a ``size`` x ``size`` texture (size it first with :func:`plan_atlas`).

    Args:
        num_faces: F >= 1.
        size: atlas side in texels (MIN_TEXTURE_SIZE..MAX_TEXTURE_SIZE).
        min_cell: smallest cell side in texels (>= 2).
    Returns:
        The layout: (F, 3, 2) corner UVs and the (s * s, .) cell template.
    Raises:
        ConfigError: no faces, a size out of range, or cells smaller than ``min_cell`` texels (too many faces).
    """
    if num_faces < 1:
        raise ConfigError("the mesh has no faces to texture; rerun `sfm-face mesh`")
    check_texture_size(size)
    check_min_cell(min_cell)
    n = math.ceil(math.sqrt(num_faces))
    s = size // n
    if s < min_cell:
        max_faces = atlas_capacity(size, min_cell)
        raise ConfigError(
            f"{num_faces} faces leave {s} texel(s) per face in a {size}px atlas (need {min_cell}); "
            f"simplify with `sfm-face mesh --target-faces {max_faces}` or raise --texture-size"
        )
    return _cells(num_faces, size, n, s)


def cell_block(num_faces: int, cell: int) -> Atlas:
    """The per-face layout of :func:`make_atlas` for ``num_faces`` cells of exactly ``cell`` texels, in a square block
    of ``ceil(sqrt(num_faces)) * cell`` texels (the faces no view sees, packed into the chart atlas as one piece).

    Raises:
        ConfigError: no faces or a cell below 2 texels.
    """
    if num_faces < 1:
        raise ConfigError("the mesh has no faces to texture; rerun `sfm-face mesh`")
    check_min_cell(cell)
    n = math.ceil(math.sqrt(num_faces))
    return _cells(num_faces, n * cell, n, cell)


def _cells(num_faces: int, size: int, n: int, s: int) -> Atlas:
    """``num_faces`` cells of ``s`` texels, ``n`` per row, in a ``size`` texture (see module docstring)."""
    jj, ii = np.meshgrid(np.arange(s), np.arange(s), indexing="ij")  # jj rows, ii columns
    xy = np.stack([ii.ravel(), jj.ravel()], 1).astype(np.int64)
    b1 = xy[:, 0] / (s - 1)
    b2 = xy[:, 1] / (s - 1)
    over = b1 + b2 > 1.0
    tot = np.where(over, b1 + b2, 1.0)
    b1, b2 = b1 / tot, b2 / tot
    bary = np.stack([np.clip(1.0 - b1 - b2, 0.0, 1.0), b1, b2], 1)
    f = np.arange(num_faces)
    x0 = (f % n) * s + 0.5
    y0 = (f // n) * s + 0.5
    corners_x = np.stack([x0, x0 + (s - 1), x0], 1)
    corners_y = np.stack([y0, y0, y0 + (s - 1)], 1)
    uv = np.stack([corners_x / size, 1.0 - corners_y / size], 2)
    return Atlas(size=size, cell=s, per_row=n, num_faces=num_faces, corner_uvs=uv, template_xy=xy, template_bary=bary)


def rasterise_uvs(corner_uvs: NDArray[np.float64], size: int) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64]]:
    """Which face's UV triangle holds each texel centre of a ``size`` x ``size`` atlas, and where in it.

    A compiled scan of every face's bounding box of texels (numba, one thread): a texel centre belongs to the face
    when its barycentrics are all >= 0 (to -1e-9); on an edge two faces share, the later face keeps it, so the result
    depends only on the input. Degenerate (zero-area) UV triangles hold no texel.

    Args:
        corner_uvs: (F, 3, 2) OBJ UVs (v up) of the face corners.
        size: atlas side in texels.
    Returns:
        ``texel`` (N,) flat indices (row * size + column) of the covered texels in increasing order, ``face`` (N,) the
        face holding each, and ``bary`` (N, 3) the texel centre's barycentrics in that face (corners 0, 1, 2).
    """
    F = len(corner_uvs)
    if F == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3))
    xy = np.empty((F, 3, 2), np.float64)
    xy[..., 0] = corner_uvs[..., 0] * size
    xy[..., 1] = (1.0 - corner_uvs[..., 1]) * size
    owner = np.full(size * size, -1, np.int64)
    lam = np.zeros((size * size, 2), np.float32)
    _raster(xy, size, owner, lam)
    texel = np.flatnonzero(owner >= 0)
    l12 = lam[texel].astype(np.float64)
    bary = np.clip(np.stack([1.0 - l12[:, 0] - l12[:, 1], l12[:, 0], l12[:, 1]], 1), 0.0, 1.0)
    return texel, owner[texel], bary / bary.sum(1, keepdims=True)


@nb.njit(cache=True)
def _raster(xy: NDArray[np.float64], size: int, owner: NDArray[np.int64], lam: NDArray[np.float32]) -> None:
    for f in range(xy.shape[0]):
        ax, ay, bx, by, cx, cy = xy[f, 0, 0], xy[f, 0, 1], xy[f, 1, 0], xy[f, 1, 1], xy[f, 2, 0], xy[f, 2, 1]
        d = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if d == 0.0:
            continue
        c0 = max(int(np.floor(min(ax, bx, cx) - 0.5)), 0)
        c1 = min(int(np.ceil(max(ax, bx, cx) - 0.5)), size - 1)
        r0 = max(int(np.floor(min(ay, by, cy) - 0.5)), 0)
        r1 = min(int(np.ceil(max(ay, by, cy) - 0.5)), size - 1)
        for r in range(r0, r1 + 1):
            py = r + 0.5
            for c in range(c0, c1 + 1):
                px = c + 0.5
                l1 = ((px - ax) * (cy - ay) - (cx - ax) * (py - ay)) / d
                l2 = ((bx - ax) * (py - ay) - (px - ax) * (by - ay)) / d
                if l1 >= -1e-9 and l2 >= -1e-9 and 1.0 - l1 - l2 >= -1e-9:
                    owner[r * size + c] = f
                    lam[r * size + c, 0] = l1
                    lam[r * size + c, 1] = l2
