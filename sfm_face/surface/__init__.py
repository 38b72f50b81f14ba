"""Surface reconstruction: screened Poisson (Kazhdan et al. 2006; Kazhdan & Hoppe 2013), trimming, simplification.

Entry point :func:`run` (``sfm-face mesh WS``) writes ``WS/mesh/poisson_d{D}.ply``; see docs/surface.md.
"""

from sfm_face.surface.config import CloudSource, MeshConfig, PoissonBackend
from sfm_face.surface.poisson import (
    Mesh,
    mesh_from_cloud,
    poisson,
    read_mesh_ply,
    simplify,
    trim,
    write_mesh_ply,
)
from sfm_face.surface.stage import latest_mesh, mesh_path, run

__all__ = [
    "CloudSource", "Mesh", "MeshConfig", "PoissonBackend", "latest_mesh", "mesh_from_cloud", "mesh_path", "poisson",
    "read_mesh_ply", "run", "simplify", "trim", "write_mesh_ply",
]
