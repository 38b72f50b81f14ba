"""Figures of a texture atlas that do not need the photos: how much of it the surface uses, and how visible its seams are.

* **Fill**: the share of the atlas's texels that the textured surface reads. A texel is read when its centre lies
  inside a face's UV triangle, or next to such a texel (a bilinear lookup inside the triangle reads the 2 x 2 texels
  around it: a 3 x 3 dilation of the covered texels). Padding, gutters and empty space do not count.
* **Seam jump**: at every mesh edge where the two faces' UVs part (an edge on a chart border), the texture is sampled
  at points along the edge through each face's UVs; the jump is the mean RGB distance of the two samples in 8-bit
  levels (0 = invisible seam; a per-face atlas has every edge on a border).
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.geometry.sampling import sample_texture
from sfm_face.texture.atlas import rasterise_uvs
from sfm_face.texture.labels import edge_faces

SEAM_SAMPLES = (0.25, 0.5, 0.75)  # points along a border edge where both sides are compared (the corners are shared
# vertices whose colour the levelling matches by construction; the interior points show what it could not)


def atlas_fill_of(covered: NDArray[np.bool_]) -> float:
    """Share of the atlas's texels read by the surface, from the (S, S) texels whose centre a UV triangle covers."""
    return float(cv2.dilate(covered.astype(np.uint8), np.ones((3, 3), np.uint8)).mean())


def atlas_fill(corner_uvs: NDArray[np.float64], size: int) -> float:
    """Share of the ``size`` x ``size`` atlas's texels the surface reads (see module docstring).

    Args:
        corner_uvs: (F, 3, 2) OBJ UVs (v up) of the face corners.
        size: atlas side in texels.
    Returns:
        The share in [0, 1].
    """
    texel, _, _ = rasterise_uvs(corner_uvs, size)
    covered = np.zeros(size * size, bool)
    covered[texel] = True
    return atlas_fill_of(covered.reshape(size, size))


def border_edges(triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64], *, tol: float = 1e-9
                 ) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The interior edges whose two faces give their shared vertices different UVs (chart borders).

    Returns:
        ``faces`` (B, 2) and ``slots`` (B, 2, 2) as in :func:`sfm_face.texture.labels.edge_faces`, for the border edges only.
    """
    _, faces, slots = edge_faces(triangles)
    uv0 = corner_uvs[faces[:, 0, None], slots[:, 0]]  # (E, 2 vertices, 2)
    uv1 = corner_uvs[faces[:, 1, None], slots[:, 1]]
    part = np.abs(uv0 - uv1).max(axis=(1, 2)) > tol
    return faces[part], slots[part]


def seam_jump(texture: NDArray[np.float32], triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64],
              labels: NDArray[np.int64] | None = None, *, borders: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None) -> float:
    """Mean RGB distance (8-bit levels) across the chart borders of the atlas (see module docstring).

    Args:
        texture: (S, S, 3) float32 RGB in [0, 1].
        triangles: (F, 3).
        corner_uvs: (F, 3, 2).
        labels: (F,) source view of each face (negative: none): the borders are then the edges between faces of two
            different views (the seams; a tile border inside a chart is none); None: every edge where the UVs part.
        borders: :func:`border_edges` of these triangles and UVs, when already at hand.
    Returns:
        The mean jump; 0.0 when there is no border.
    """
    faces, slots = borders if borders is not None else border_edges(triangles, corner_uvs)
    if labels is not None:
        la, lb = labels[faces[:, 0]], labels[faces[:, 1]]
        keep = (la >= 0) & (lb >= 0) & (la != lb)
        faces, slots = faces[keep], slots[keep]
    if len(faces) == 0:
        return 0.0
    t = np.asarray(SEAM_SAMPLES)[None, :, None]  # (1, T, 1)
    sides = []
    for s in (0, 1):
        p0 = corner_uvs[faces[:, s], slots[:, s, 0]][:, None]  # (B, 1, 2)
        p1 = corner_uvs[faces[:, s], slots[:, s, 1]][:, None]
        sides.append(sample_texture(texture, ((1.0 - t) * p0 + t * p1).reshape(-1, 2)).astype(np.float64))
    return float(255.0 * np.linalg.norm(sides[0] - sides[1], axis=1).mean())
