"""Triangle-mesh math that several stages share (the mesh stage's hull, the fit, the synthetic renderer)."""

from __future__ import annotations

from typing import Any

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


def raycasting_scene(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> Any:
    """Open3D's ray-casting scene of a triangle mesh ((V, 3) vertices, (F, 3) triangles; float32 inside): build it once
    per mesh and cast the rays of every camera into it (:func:`rays_to`)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices).astype(np.float32)), o3d.core.Tensor(np.asarray(triangles).astype(np.uint32)))
    return scene


def rays_to(scene: Any, centre: NDArray[np.float64], points: NDArray[np.float64]
            ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The rays from a camera at ``centre`` (3,) towards (N, 3) points, cast into a :func:`raycasting_scene`.

    Returns:
        (N,) the points' distances, (N, 3) the unit directions, and (N,) the distance at which each ray first meets the
        mesh (inf: never): a point the camera sees (not hidden by the mesh) has the second at least the first, up to a
        tolerance the caller chooses.
    """
    import open3d as o3d

    ray = points - centre
    dist = np.linalg.norm(ray, axis=1)
    dirs = ray / np.maximum(dist, 1e-300)[:, None]
    hit = scene.cast_rays(o3d.core.Tensor(np.concatenate([np.repeat(centre[None], len(points), 0), dirs], 1).astype(np.float32)))
    return dist, dirs, hit["t_hit"].numpy().astype(np.float64)


__all__ = ["raycasting_scene", "rays_to", "vertex_normals"]
