"""A per-face UV atlas: every triangle gets its own square cell of ``s x s`` texels.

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
