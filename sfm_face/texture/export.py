"""Writers of the textured model: OBJ + MTL + PNG (UV atlas) and PLY with vertex colours."""

from __future__ import annotations

from pathlib import Path
from typing import TextIO

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import write_failed
from sfm_face.geometry.ply import check_ply


def write_obj(folder: Path, stem: str, vertices: NDArray[np.float64], triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64],
              texture: NDArray[np.float32]) -> Path:
    """Write ``stem.obj``, ``stem.mtl`` (map_Kd) and ``stem.png`` into ``folder`` (vectorised text formatting).

    Args:
        folder: output folder (exists).
        stem: file name stem.
        vertices: (V, 3).
        triangles: (F, 3).
        corner_uvs: (F, 3, 2), one UV per face corner (vt index 3 f + k).
        texture: (H, W, 3) float32 RGB in [0, 1].
    Returns:
        The OBJ path.
    """
    png = folder / f"{stem}.png"
    bgr = np.ascontiguousarray((np.clip(texture, 0, 1) * 255.0 + 0.5).astype(np.uint8)[:, :, ::-1])
    if not cv2.imwrite(str(png), bgr):
        raise write_failed(png, "the texture")
    (folder / f"{stem}.mtl").write_text(
        f"# sfm-face texture\nnewmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {stem}.png\n", encoding="ascii"
    )
    F = len(triangles)
    vi = triangles + 1
    ti = np.arange(1, 3 * F + 1).reshape(F, 3)
    faces = np.stack([vi, ti], 2).reshape(F, 6)
    obj = folder / f"{stem}.obj"
    with open(obj, "w", encoding="ascii") as f:
        f.write(f"# sfm-face textured mesh: {len(vertices)} vertices, {F} faces\nmtllib {stem}.mtl\n")
        _write_rows(f, np.asarray(vertices, np.float64), "v %.7g %.7g %.7g\n")
        _write_rows(f, np.asarray(corner_uvs, np.float64).reshape(-1, 2), "vt %.7f %.7f\n")
        f.write("usemtl material0\n")
        _write_rows(f, np.asarray(faces, np.int64), "f %d/%d %d/%d %d/%d\n")
    return obj


def _write_rows(f: TextIO, rows: NDArray[np.generic], line: str, chunk: int = 20_000) -> None:
    """Write ``rows`` (N, k) with the printf ``line`` (k fields) per row: the text of ``np.savetxt``, formatted a
    chunk of rows per ``%`` operation instead of one row per Python call (3x faster on a 600k-face OBJ)."""
    for a in range(0, len(rows), chunk):
        part = rows[a : a + chunk]
        f.write((line * len(part)) % tuple(part.ravel().tolist()))


def write_coloured_ply(path: Path, vertices: NDArray[np.float64], triangles: NDArray[np.int64], colours: NDArray[np.float64]) -> Path:
    """Binary PLY with per-vertex RGB (``colours`` (V, 3) in [0, 1])."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles.astype(np.int32)))
    m.vertex_colors = o3d.utility.Vector3dVector(np.clip(colours, 0, 1))
    m.compute_vertex_normals()
    if not o3d.io.write_triangle_mesh(str(path), m, write_ascii=False, print_progress=False):
        raise write_failed(path, "the mesh")
    check_ply(path, fix="free disk space and rerun `sfm-face texture`", written=True)
    return path


def vertex_colours_from_atlas(triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64], texture: NDArray[np.float32],
                              num_vertices: int, seen: NDArray[np.bool_]) -> NDArray[np.float64]:
    """(V, 3) vertex colours: mean of the texel colours at the vertex's corners in its seen faces."""
    from sfm_face.geometry.sampling import sample_texture

    col = sample_texture(texture, corner_uvs.reshape(-1, 2)).astype(np.float64).reshape(-1, 3, 3)
    w = np.repeat(seen.astype(np.float64), 3)
    acc = np.zeros((num_vertices, 3))
    cnt = np.zeros(num_vertices)
    np.add.at(acc, triangles.ravel(), col.reshape(-1, 3) * w[:, None])
    np.add.at(cnt, triangles.ravel(), w)
    fallback = np.zeros((num_vertices, 3))
    np.add.at(fallback, triangles.ravel(), col.reshape(-1, 3))
    n_all = np.bincount(triangles.ravel(), minlength=num_vertices).astype(np.float64)
    return np.where(cnt[:, None] > 0, acc / np.maximum(cnt, 1e-30)[:, None], fallback / np.maximum(n_all, 1.0)[:, None])
