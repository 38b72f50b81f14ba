"""A per-face UV atlas: every triangle gets its own square cell of ``s x s`` texels.

Cells are laid out row-major on a square grid of ``n = ceil(sqrt(F))`` cells per side, with
``s = floor(size / n)``. Triangle corners 0, 1, 2 map to the texel centres (0, 0), (s - 1, 0) and
(0, s - 1) of the cell (a right isosceles triangle). Texels beyond the hypotenuse get the colour
of the nearest hypotenuse point (clamped barycentrics), so every texel a bilinear lookup inside
the triangle touches belongs to that face: no bleeding between charts, no gutter pass needed.
One template of barycentrics serves every cell, which keeps baking a single vectorised pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError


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
    """Lay out ``num_faces`` cells in a ``size`` x ``size`` texture.

    Raises:
        ConfigError: the cells would be smaller than ``min_cell`` texels (too many faces for the size).
    """
    if num_faces < 1:
        raise ConfigError("the mesh has no faces to texture; rerun `sfm-face mesh`")
    if size < 8 or size > 16384:
        raise ConfigError(f"texture size {size}: must be in 8..16384; use 2048 (default) or 4096")
    n = math.ceil(math.sqrt(num_faces))
    s = size // n
    if s < min_cell:
        max_faces = (size // min_cell) ** 2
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
