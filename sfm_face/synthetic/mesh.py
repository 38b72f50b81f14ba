"""Textured triangle meshes as plain arrays: loading, detail texture, surface sampling, PLY export.

Representations held by `TexturedMesh`:

| field            | shape            | meaning                                               |
|------------------|------------------|-------------------------------------------------------|
| `vertices`       | (V, 3) float64   | positions in the subject frame (the file's units)     |
| `triangles`      | (F, 3) int64     | vertex indices, counter-clockwise seen from outside   |
| `corner_uvs`     | (F, 3, 2) float64| texture coordinates per triangle corner, or None      |
| `texture`        | (H, W, 3) float32| albedo in [0, 1], row 0 at the top, or None           |
| `vertex_colors`  | (V, 3) float32   | albedo per vertex in [0, 1], or None                  |

UV convention (OBJ / OpenGL): u to the right, v up, so texel row = (1 - v) * H and texel
column = u * W, with texel centres at integer + 0.5. Texture lookups wrap (repeat).
A mesh has either (`corner_uvs`, `texture`) or `vertex_colors`.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError
from sfm_face.geometry.mesh import vertex_normals
from sfm_face.geometry.sampling import sample_texture
from sfm_face.synthetic.procedural import modulate_albedo

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class TexturedMesh:
    """A triangle mesh with a UV-mapped albedo texture or per-vertex colours (see module doc)."""

    vertices: NDArray[np.float64]  # (V, 3) positions in the subject frame
    triangles: NDArray[np.int64]  # (F, 3) vertex indices
    corner_uvs: NDArray[np.float64] | None = None  # (F, 3, 2) UV per triangle corner
    texture: NDArray[np.float32] | None = None  # (H, W, 3) albedo in [0, 1]
    vertex_colors: NDArray[np.float32] | None = None  # (V, 3) albedo in [0, 1]

    @property
    def has_texture(self) -> bool:
        """Whether the albedo comes from a UV-mapped texture image."""
        return self.texture is not None and self.corner_uvs is not None


@dataclass(frozen=True, kw_only=True)
class DetailConfig:
    """Procedural high-frequency albedo detail baked into the texture (for SIFT/ORB)."""

    strength: float = 0.35  # std of the multiplicative albedo factor; 0.35 gives clear corners
    finest_period_px: float = 2.0  # finest octave's feature size in texels of the input map
    octaves: int = 5  # noise octaves, finest first; 5 spans 2..32 texels
    min_texture_px: int = 2048  # the texture is upsampled to at least this side before detail
    seed: int = 0  # seed of the noise


@dataclass(frozen=True, kw_only=True)
class SurfaceSamples:
    """Points sampled on a mesh surface, with where they lie on it."""

    points: NDArray[np.float64]  # (P, 3) positions in the mesh's frame
    normals: NDArray[np.float64]  # (P, 3) unit interpolated vertex normals
    face_ids: NDArray[np.int64]  # (P,) triangle of each point
    barycentrics: NDArray[np.float64]  # (P, 2) (b1, b2): p = (1-b1-b2) v0 + b1 v1 + b2 v2
    albedo: NDArray[np.float32]  # (P, 3) albedo at each point in [0, 1]


def _read_image_rgb(path: Path) -> NDArray[np.float32]:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{path}: texture image cannot be read; check the map_Kd path in the MTL")
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    scale = 65535.0 if img.dtype == np.uint16 else 255.0
    return (img[:, :, ::-1].astype(np.float32) / scale).copy()


def _parse_mtl_map_kd(mtl_path: Path) -> Path | None:
    if not mtl_path.is_file():
        raise InputError(f"{mtl_path}: material library named by the OBJ is missing; put it beside the OBJ")
    for line in mtl_path.read_text(errors="replace").splitlines():
        parts = line.split("#", 1)[0].split()
        if len(parts) >= 2 and parts[0] == "map_Kd":
            # Options such as "-s 1 1 1" may precede the file name; the name is the last token.
            return (mtl_path.parent / parts[-1]).resolve()
    return None


@dataclass(frozen=True, kw_only=True)
class _ObjGeometry:
    """What :func:`_parse_obj` reads of an OBJ's text (read-only arrays)."""

    vertices: NDArray[np.float64]  # (V, 3)
    triangles: NDArray[np.int64]  # (F, 3) vertex indices (polygons fan-triangulated)
    tex_idx: NDArray[np.int64]  # (F, 3) index into ``uvs`` of each corner, -1 where none
    uvs: NDArray[np.float64]  # (T, 2) the vt rows
    mtllib: str | None  # the first mtllib


@functools.lru_cache(maxsize=4)
def _parse_obj(text: str) -> _ObjGeometry:
    """Parse an OBJ's text, kept for the last 4 texts: a Python loop over the lines (~0.35 s of CPU for the sample head's
    3 MB), and the test suite renders the same head ~15 times from files in different folders."""
    verts: list[list[float]] = []
    uvs: list[list[float]] = []
    faces_v: list[list[int]] = []
    faces_t: list[list[int]] = []
    mtllib: str | None = None
    for line in text.splitlines():
        parts = line.split()
        if not parts:
            continue
        key = parts[0]
        if key == "v":
            verts.append([float(x) for x in parts[1:4]])
        elif key == "vt":
            uvs.append([float(x) for x in parts[1:3]])
        elif key == "f":
            vi: list[int] = []
            ti: list[int] = []
            for tok in parts[1:]:
                fields = tok.split("/")
                a = int(fields[0])
                vi.append(a - 1 if a > 0 else len(verts) + a)
                if len(fields) > 1 and fields[1]:
                    b = int(fields[1])
                    ti.append(b - 1 if b > 0 else len(uvs) + b)
                else:
                    ti.append(-1)
            for k in range(1, len(vi) - 1):  # fan triangulation of polygons
                faces_v.append([vi[0], vi[k], vi[k + 1]])
                faces_t.append([ti[0], ti[k], ti[k + 1]])
        elif key == "mtllib" and mtllib is None:
            mtllib = line.split(None, 1)[1].strip()
    out = _ObjGeometry(vertices=np.asarray(verts, np.float64).reshape(-1, 3), triangles=np.asarray(faces_v, np.int64).reshape(-1, 3),
                       tex_idx=np.asarray(faces_t, np.int64).reshape(-1, 3), uvs=np.asarray(uvs, np.float64).reshape(-1, 2),
                       mtllib=mtllib)
    for a in (out.vertices, out.triangles, out.tex_idx, out.uvs):
        a.flags.writeable = False
    return out


def _load_obj(path: Path) -> TexturedMesh:
    geo = _parse_obj(path.read_text(errors="replace"))
    if not len(geo.vertices) or not len(geo.triangles):
        raise InputError(f"{path}: OBJ has no vertices or no faces; export the mesh with faces")
    vertices = geo.vertices.copy()
    triangles = geo.triangles.copy()
    texture = None
    corner_uvs = None
    map_kd = _parse_mtl_map_kd(path.parent / geo.mtllib) if geo.mtllib else None
    if map_kd is not None and len(geo.uvs) and (geo.tex_idx >= 0).all():
        texture = _read_image_rgb(map_kd)
        corner_uvs = geo.uvs[geo.tex_idx]
    else:
        logger.warning("%s: no usable map_Kd texture or UVs; rendering it uniform grey", path)
    colors = None if texture is not None else np.full((len(vertices), 3), 0.7, np.float32)
    return TexturedMesh(
        vertices=vertices,
        triangles=triangles,
        corner_uvs=corner_uvs,
        texture=texture,
        vertex_colors=colors,
    )


def _load_with_open3d(path: Path) -> TexturedMesh:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path), enable_post_processing=False)
    if len(mesh.triangles) == 0:
        raise InputError(f"{path}: Open3D read no triangles; check that the file is a triangle mesh")
    vertices = np.asarray(mesh.vertices, np.float64)
    triangles = np.asarray(mesh.triangles, np.int64)
    if mesh.has_triangle_uvs() and len(mesh.textures) > 0:
        # Open3D's triangle_uvs follow the OBJ convention (v up): checked on cow.obj, where
        # they equal the file's vt values. glTF goes through the same reader (not tested here).
        uv = np.asarray(mesh.triangle_uvs, np.float64).reshape(-1, 3, 2).copy()
        tex = np.asarray(mesh.textures[0])
        if tex.ndim == 2:
            tex = np.repeat(tex[..., None], 3, axis=2)
        scale = 65535.0 if tex.dtype == np.uint16 else 255.0
        texture = (tex[..., :3].astype(np.float32) / scale).copy()
        return TexturedMesh(vertices=vertices, triangles=triangles, corner_uvs=uv, texture=texture)
    if mesh.has_vertex_colors():
        colors = np.asarray(mesh.vertex_colors, np.float32).copy()
    else:
        logger.warning("%s: no texture and no vertex colours; rendering it uniform grey", path)
        colors = np.full((len(vertices), 3), 0.7, np.float32)
    return TexturedMesh(vertices=vertices, triangles=triangles, vertex_colors=colors)


def load_mesh(path: Path | str, *, texture: Path | str | None = None) -> TexturedMesh:
    """Load a textured mesh: OBJ+MTL (map_Kd), PLY with vertex colours, or glTF/GLB.

    OBJ is parsed here (per-corner UVs and the map_Kd image); PLY, glTF and other formats go
    through Open3D's legacy reader.

    Args:
        path: Mesh file.
        texture: Optional image that replaces the mesh's own texture (the mesh needs UVs).

    Returns:
        The mesh in its file's frame and units.

    Raises:
        InputError: The file is missing, unreadable or has no faces.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: mesh file does not exist; pass an OBJ, PLY or glTF file")
    if path.suffix.lower() == ".obj":
        mesh = _load_obj(path)
    elif path.suffix.lower() in {".ply", ".gltf", ".glb", ".off", ".stl"}:
        mesh = _load_with_open3d(path)
    else:
        raise InputError(f"{path}: unsupported mesh format {path.suffix!r}; use .obj, .ply or .gltf")
    if texture is not None:
        tex_path = Path(texture)
        if not tex_path.is_file():
            raise InputError(f"{tex_path}: texture image does not exist; pass a PNG or JPEG file")
        if mesh.corner_uvs is None:
            raise InputError(f"{path}: the mesh has no texture coordinates (vt), so --texture cannot apply; use an OBJ with UVs")
        mesh = dataclasses.replace(mesh, texture=_read_image_rgb(tex_path), vertex_colors=None)
    logger.info(
        "loaded %s: %d vertices, %d triangles, texture %s",
        path.name,
        len(mesh.vertices),
        len(mesh.triangles),
        None if mesh.texture is None else mesh.texture.shape,
    )
    return mesh


def with_detail(mesh: TexturedMesh, detail: DetailConfig | None) -> TexturedMesh:
    """Bake procedural high-frequency detail into the mesh's albedo texture.

    Args:
        mesh: A mesh; a vertex-coloured one is returned unchanged (with a warning).
        detail: Detail options; None returns the mesh unchanged.

    Returns:
        A new mesh whose texture is upsampled to `detail.min_texture_px` and modulated by
        multi-octave value noise.
    """
    if detail is None or detail.strength == 0.0:
        return mesh
    if detail.strength < 0 or detail.octaves < 1 or detail.finest_period_px <= 0:
        raise ConfigError(
            f"DetailConfig {detail}: strength must be >= 0, octaves >= 1, finest_period_px > 0; fix the values"
        )
    if not mesh.has_texture:
        logger.warning("detail texture needs a UV-mapped texture; vertex-coloured mesh left as is")
        return mesh
    assert mesh.texture is not None
    tex = mesh.texture
    h, w = tex.shape[:2]
    scale = max(1.0, detail.min_texture_px / max(h, w))
    if scale > 1.0:
        tex = cv2.resize(
            tex, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_CUBIC
        ).clip(0.0, 1.0)
    out = modulate_albedo(
        tex,
        strength=detail.strength,
        finest_period_px=detail.finest_period_px * scale,
        octaves=detail.octaves,
        seed=detail.seed,
    )
    return dataclasses.replace(mesh, texture=out)



def albedo_at(
    mesh: TexturedMesh, face_ids: NDArray[np.int64], barycentrics: NDArray[np.float64]
) -> NDArray[np.float32]:
    """Albedo at points given by triangle and barycentric coordinates.

    Args:
        mesh: The mesh.
        face_ids: (N,) triangle indices.
        barycentrics: (N, 2) (b1, b2), weights of corners 1 and 2 (Embree's u, v).

    Returns:
        (N, 3) float32 albedo in [0, 1].
    """
    b1 = barycentrics[:, 0:1]
    b2 = barycentrics[:, 1:2]
    b0 = 1.0 - b1 - b2
    if mesh.has_texture:
        assert mesh.corner_uvs is not None and mesh.texture is not None
        c = mesh.corner_uvs[face_ids]
        uv = b0 * c[:, 0] + b1 * c[:, 1] + b2 * c[:, 2]
        return sample_texture(mesh.texture, uv)
    assert mesh.vertex_colors is not None
    tri = mesh.triangles[face_ids]
    vc = mesh.vertex_colors
    return (b0 * vc[tri[:, 0]] + b1 * vc[tri[:, 1]] + b2 * vc[tri[:, 2]]).astype(np.float32)


def interpolate_normals(
    normals: NDArray[np.float64],
    triangles: NDArray[np.int64],
    face_ids: NDArray[np.int64],
    barycentrics: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Unit normals interpolated from vertex normals at barycentric points.

    Args:
        normals: (V, 3) vertex normals.
        triangles: (F, 3) vertex indices.
        face_ids: (N,) triangle of each point.
        barycentrics: (N, 2) (b1, b2) weights of corners 1 and 2.

    Returns:
        (N, 3) unit normals.
    """
    tri = triangles[face_ids]
    b1 = barycentrics[:, 0:1]
    b2 = barycentrics[:, 1:2]
    n = (1.0 - b1 - b2) * normals[tri[:, 0]] + b1 * normals[tri[:, 1]] + b2 * normals[tri[:, 2]]
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def sample_surface(mesh: TexturedMesh, count: int, *, seed: int) -> SurfaceSamples:
    """Sample points uniformly by area on the mesh surface.

    Args:
        mesh: The mesh.
        count: Number of points P.
        seed: Seed of the sampler.

    Returns:
        The samples, in the mesh's frame.
    """
    rng = np.random.default_rng(seed)
    v = mesh.vertices[mesh.triangles]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    total = float(area.sum())
    if total <= 0:
        raise InputError("mesh has zero surface area; check the mesh file")
    face_ids = rng.choice(len(area), size=count, p=area / total).astype(np.int64)
    r1 = rng.random(count)
    r2 = rng.random(count)
    flip = r1 + r2 > 1.0
    r1[flip] = 1.0 - r1[flip]
    r2[flip] = 1.0 - r2[flip]
    bary = np.stack([r1, r2], axis=1)
    tv = v[face_ids]
    points = (1.0 - r1 - r2)[:, None] * tv[:, 0] + r1[:, None] * tv[:, 1] + r2[:, None] * tv[:, 2]
    vn = vertex_normals(mesh.vertices, mesh.triangles)
    normals = interpolate_normals(vn, mesh.triangles, face_ids, bary)
    return SurfaceSamples(
        points=points,
        normals=normals,
        face_ids=face_ids,
        barycentrics=bary,
        albedo=albedo_at(mesh, face_ids, bary),
    )


def transform_points(
    target_from_source: NDArray[np.float64], points_in_source: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Apply a 4x4 rigid transform to points.

    Args:
        target_from_source: (4, 4) transform.
        points_in_source: (N, 3) points.

    Returns:
        (N, 3) points in the target frame.
    """
    return points_in_source @ target_from_source[:3, :3].T + target_from_source[:3, 3]


def write_ply(
    mesh: TexturedMesh,
    path: Path,
    *,
    target_from_subject: NDArray[np.float64] | None = None,
) -> Path:
    """Write the mesh as a binary PLY with per-vertex colours (texture sampled at vertices).

    Texture colours are averaged over the corners meeting at each vertex, so seams are
    approximate; the geometry is exact.

    Args:
        mesh: The mesh.
        path: Output file.
        target_from_subject: (4, 4) transform applied to the vertices; identity if None.

    Returns:
        The written path.
    """
    import open3d as o3d

    verts = mesh.vertices
    if target_from_subject is not None:
        verts = transform_points(target_from_subject, verts)
    if mesh.has_texture:
        assert mesh.corner_uvs is not None and mesh.texture is not None
        corner_col = sample_texture(mesh.texture, mesh.corner_uvs.reshape(-1, 2))
        col = np.zeros((len(verts), 3), np.float64)
        cnt = np.zeros(len(verts), np.float64)
        np.add.at(col, mesh.triangles.reshape(-1), corner_col)
        np.add.at(cnt, mesh.triangles.reshape(-1), 1.0)
        colors = col / np.maximum(cnt, 1.0)[:, None]
    else:
        assert mesh.vertex_colors is not None
        colors = mesh.vertex_colors.astype(np.float64)
    o3m = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32))
    )
    o3m.vertex_colors = o3d.utility.Vector3dVector(colors)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp" + path.suffix)
    if not o3d.io.write_triangle_mesh(str(tmp), o3m, write_ascii=False):
        raise InputError(f"{path}: cannot write PLY; check that the folder is writable")
    tmp.replace(path)
    return path
