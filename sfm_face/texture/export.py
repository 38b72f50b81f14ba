"""Writers of the textured model: OBJ + MTL + PNG (UV atlas, ``vn`` normals), binary glTF 2.0 (GLB) and PLY with
vertex colours."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import write_failed
from sfm_face.geometry.ply import check_ply


def vertex_normals(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> NDArray[np.float64]:
    """(V, 3) unit vertex normals: the sum of the adjacent faces' normals weighted by their areas (the cross
    products' lengths), oriented by the faces' winding (counter-clockwise seen from outside). A vertex in no face
    (or only in degenerate ones) gets (0, 0, 1).

    Args:
        vertices: (V, 3).
        triangles: (F, 3).
    """
    v = np.asarray(vertices, np.float64)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    p = v[t]
    fn = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])  # (F, 3), length = 2 x area
    acc = np.zeros((len(v), 3))
    np.add.at(acc, t.ravel(), np.repeat(fn, 3, axis=0))
    n = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.where(n > 1e-300, acc / np.maximum(n, 1e-300), np.array([0.0, 0.0, 1.0]))


def png_bytes(texture: NDArray[np.float32], what: Path) -> bytes:
    """The 8-bit PNG of an (H, W, 3) float RGB texture in [0, 1] (the bytes of ``model.png`` and of the GLB's image)."""
    bgr = np.ascontiguousarray((np.clip(texture, 0, 1) * 255.0 + 0.5).astype(np.uint8)[:, :, ::-1])
    ok, buf = cv2.imencode(".png", bgr)
    if not ok:
        raise write_failed(what, "the texture")
    return buf.tobytes()


def write_obj(folder: Path, stem: str, vertices: NDArray[np.float64], triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64],
              texture: NDArray[np.float32], *, normals: NDArray[np.float64] | None = None, png: bytes | None = None) -> Path:
    """Write ``stem.obj`` (v, vt, vn, f v/vt/vn), ``stem.mtl`` (map_Kd) and ``stem.png`` into ``folder`` (vectorised text formatting).

    Args:
        folder: output folder (exists).
        stem: file name stem.
        vertices: (V, 3).
        triangles: (F, 3).
        corner_uvs: (F, 3, 2), one UV per face corner (vt index 3 f + k).
        texture: (H, W, 3) float32 RGB in [0, 1].
        normals: (V, 3) unit vertex normals (vn index = v index); None: :func:`vertex_normals`.
        png: the texture's PNG bytes when already encoded (:func:`png_bytes`).
    Returns:
        The OBJ path.
    """
    png_path = folder / f"{stem}.png"
    png_path.write_bytes(png if png is not None else png_bytes(texture, png_path))
    (folder / f"{stem}.mtl").write_text(
        f"# sfm-face texture\nnewmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {stem}.png\n", encoding="ascii"
    )
    if normals is None:
        normals = vertex_normals(vertices, triangles)
    F = len(triangles)
    vi = triangles + 1
    ti = np.arange(1, 3 * F + 1).reshape(F, 3)
    faces = np.stack([vi, ti, vi], 2).reshape(F, 9)
    obj = folder / f"{stem}.obj"
    with open(obj, "w", encoding="ascii") as f:
        f.write(f"# sfm-face textured mesh: {len(vertices)} vertices, {F} faces\nmtllib {stem}.mtl\n")
        _write_rows(f, np.asarray(vertices, np.float64), "v %.7g %.7g %.7g\n")
        _write_rows(f, np.asarray(corner_uvs, np.float64).reshape(-1, 2), "vt %.7f %.7f\n")
        _write_rows(f, np.asarray(normals, np.float64), "vn %.6f %.6f %.6f\n")
        f.write("usemtl material0\n")
        _write_rows(f, np.asarray(faces, np.int64), "f %d/%d/%d %d/%d/%d %d/%d/%d\n")
    return obj


#: glTF 2.0 constants (Khronos glTF 2.0 specification, 3.6 and 5.x).
_GLB_MAGIC, _GLB_VERSION, _CHUNK_JSON, _CHUNK_BIN = 0x46546C67, 2, 0x4E4F534A, 0x004E4942
_FLOAT, _UINT32 = 5126, 5125
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_LINEAR, _LINEAR_MIPMAP_LINEAR, _CLAMP_TO_EDGE = 9729, 9987, 33071


def glb_vertices(triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64]) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64]]:
    """glTF's per-vertex attributes from per-corner UVs: one glTF vertex per distinct (mesh vertex, UV) pair.

    An OBJ gives each face corner its own UV; glTF has one UV per vertex, so a mesh vertex is split
    where its corners have different UVs (along the atlas's seams) and shared elsewhere.

    Args:
        triangles: (F, 3) mesh vertex indices.
        corner_uvs: (F, 3, 2) UVs of the corners.
    Returns:
        ``source`` (G,) the mesh vertex of each glTF vertex, ``uv`` (G, 2) its UV (OBJ's convention, v up), and
        ``indices`` (F, 3) the faces in glTF vertices.
    """
    t = np.asarray(triangles, np.int64).reshape(-1)
    uv = np.asarray(corner_uvs, np.float64).reshape(-1, 2)
    keys = np.empty((len(t), 3), np.float64)
    keys[:, 0] = t
    keys[:, 1:] = uv
    _, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    # number the glTF vertices in the order their first corner appears (a stable, readable order)
    order = np.argsort(first, kind="stable")
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    corners = first[order]
    return t[corners], uv[corners], rank[inverse.reshape(-1)].reshape(-1, 3)


def write_glb(path: Path, vertices: NDArray[np.float64], triangles: NDArray[np.int64], corner_uvs: NDArray[np.float64],
              texture: NDArray[np.float32], *, normals: NDArray[np.float64] | None = None, png: bytes | None = None,
              metres_per_unit: float | None = None, generator: str = "sfm-face") -> Path:
    """Write a textured mesh as binary glTF 2.0 (``.glb``), following the Khronos glTF 2.0 specification.

    One JSON chunk and one BIN chunk (each padded to 4 bytes: JSON with spaces, BIN with zeros); one mesh with one
    triangle primitive whose attributes are ``POSITION`` (float32, with the min/max the specification requires),
    ``NORMAL`` (float32, unit) and ``TEXCOORD_0`` (float32, v down: ``1 - v`` of the OBJ), indexed by uint32; one
    PBR material (``baseColorTexture`` = the atlas, embedded as PNG in a buffer view; metallic 0, roughness 1, so
    viewers show the colours as they are, lit). Mesh vertices are split where their corners' UVs differ
    (:func:`glb_vertices`). glTF's +Y up is the model frame's; glTF's unit is the metre: with ``metres_per_unit``
    (0.001 for a model in mm) the node carries that scale, so the buffers hold the model's own coordinates (those
    of the OBJ) and viewers show it at its true size; without it (an unscaled model) the node has no scale.

    Args:
        path: the ``.glb`` to write.
        vertices: (V, 3).
        triangles: (F, 3).
        corner_uvs: (F, 3, 2) per-corner UVs (OBJ convention: v up).
        texture: (H, W, 3) float32 RGB in [0, 1].
        normals: (V, 3) unit vertex normals; None: :func:`vertex_normals`.
        png: the texture's PNG bytes when already encoded (:func:`png_bytes`).
        metres_per_unit: the node's scale (metres per model unit), or None.
        generator: ``asset.generator``.
    Returns:
        ``path``.
    """
    if normals is None:
        normals = vertex_normals(vertices, triangles)
    source, uv, indices = glb_vertices(triangles, corner_uvs)
    pos = np.ascontiguousarray(np.asarray(vertices, np.float64)[source], np.float32)
    nrm = np.ascontiguousarray(np.asarray(normals, np.float64)[source], np.float32)
    tex = np.ascontiguousarray(np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1), np.float32)
    idx = np.ascontiguousarray(indices, np.uint32)
    image = png if png is not None else png_bytes(texture, path)
    blobs: list[bytes] = []
    views: list[dict[str, Any]] = []
    offset = 0
    for data, target in ((pos.tobytes(), _ARRAY_BUFFER), (nrm.tobytes(), _ARRAY_BUFFER), (tex.tobytes(), _ARRAY_BUFFER),
                         (idx.tobytes(), _ELEMENT_ARRAY_BUFFER), (image, None)):
        view: dict[str, Any] = {"buffer": 0, "byteOffset": offset, "byteLength": len(data)}
        if target is not None:
            view["target"] = target
        views.append(view)
        pad = (-len(data)) % 4  # every buffer view starts on a 4-byte boundary (accessor alignment)
        blobs.append(data + b"\0" * pad)
        offset += len(data) + pad
    binary = b"".join(blobs)
    lo, hi = (pos.min(0), pos.max(0)) if len(pos) else (np.zeros(3, np.float32), np.zeros(3, np.float32))
    doc = {
        "asset": {"version": "2.0", "generator": generator},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "model", **({"scale": [float(metres_per_unit)] * 3} if metres_per_unit else {})}],
        "meshes": [{"name": "model", "primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}, "indices": 3,
                                                     "material": 0, "mode": 4}]}],
        "materials": [{"name": "material0", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "metallicFactor": 0.0,
                                                                      "roughnessFactor": 1.0}}],
        "textures": [{"sampler": 0, "source": 0}],
        "images": [{"bufferView": 4, "mimeType": "image/png"}],
        "samplers": [{"magFilter": _LINEAR, "minFilter": _LINEAR_MIPMAP_LINEAR, "wrapS": _CLAMP_TO_EDGE, "wrapT": _CLAMP_TO_EDGE}],
        "accessors": [
            {"bufferView": 0, "componentType": _FLOAT, "count": len(pos), "type": "VEC3", "min": [float(x) for x in lo],
             "max": [float(x) for x in hi]},
            {"bufferView": 1, "componentType": _FLOAT, "count": len(nrm), "type": "VEC3"},
            {"bufferView": 2, "componentType": _FLOAT, "count": len(tex), "type": "VEC2"},
            {"bufferView": 3, "componentType": _UINT32, "count": int(idx.size), "type": "SCALAR"},
        ],
        "bufferViews": views,
        "buffers": [{"byteLength": len(binary)}],
    }
    js = json.dumps(doc, separators=(",", ":")).encode("utf-8")
    js += b" " * ((-len(js)) % 4)
    total = 12 + 8 + len(js) + 8 + len(binary)
    with open(path, "wb") as f:
        f.write(struct.pack("<III", _GLB_MAGIC, _GLB_VERSION, total))
        f.write(struct.pack("<II", len(js), _CHUNK_JSON) + js)
        f.write(struct.pack("<II", len(binary), _CHUNK_BIN) + binary)
    return path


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
