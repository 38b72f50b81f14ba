"""Triangle-mesh math that several stages share (the mesh stage's hull, the fit, the synthetic renderer)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def vertex_normals(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> NDArray[np.float64]:
    """Area-weighted unit vertex normals, oriented by the faces' winding (counter-clockwise seen from outside).

    Args:
        vertices: (V, 3) positions.
        triangles: (F, 3) vertex indices.
    Returns:
        (V, 3) unit normals; zero for a vertex in no face (or only in degenerate ones).
    """
    fn = np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]], vertices[triangles[:, 2]] - vertices[triangles[:, 0]])
    n = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(n, triangles[:, k], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


__all__ = ["vertex_normals"]
