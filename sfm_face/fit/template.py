"""The template of `sfm-face fit`: a manifold triangle mesh with named landmark vertices.

A template is a mesh file (OBJ or PLY) and a JSON object of landmark name -> 0-based vertex index (the order of
the file's ``v`` lines): ``--template-landmarks``, else ``T.landmarks.json`` beside ``T.obj``, else
``landmarks.json`` in its folder (what `make_sample_head` writes). ``sample`` is the procedural cow's head of
`sfm_face.synthetic.sample` built on a coarse grid (28 rings of 30 vertices: 1680 triangles, the seed's ~1700
polygons) with its 11 landmarks (muzzle tip, nostrils, eyes, ears, horns, forehead, chin).

The mesh must be made of triangles only, every edge shared by at most two faces and every vertex's faces one
fan (edge- and vertex-manifold, Open3D's checks); it may be open (a face without the back of the head).
"""

from __future__ import annotations

import functools
import json
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError

logger = logging.getLogger(__name__)

SAMPLE = "sample"  # the --template value of the procedural head
SAMPLE_GRID = (28, 30)  # (rings, vertices per ring) of the sample template: 2 * 28 * 30 = 1680 triangles


@dataclass(frozen=True, kw_only=True)
class Template:
    """A template mesh and its landmarks."""

    vertices: NDArray[np.float64]  # (V, 3) in the template's own frame and unit
    triangles: NDArray[np.int64]  # (F, 3) vertex indices
    landmarks: dict[str, int]  # landmark name -> vertex index, in the file's order
    source: str  # "sample" or the mesh file's path
    landmarks_source: str  # the landmarks file read ("sample": the procedural head's)


def _read_obj(path: Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(V, 3) ``v`` lines and (F, 3) ``f`` lines of an OBJ (0-based; ``f a/b/c`` forms; negative indices).

    Raises:
        InputError: a face that is not a triangle, an index out of range, or no faces.
    """
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise InputError(f"{path}: cannot read the template ({exc.strerror}); give --template T.obj or sample") from None
    vlines = [ln[2:] for ln in lines if ln.startswith("v ")]
    flines = [ln[2:].split() for ln in lines if ln.startswith("f ")]
    try:
        verts = np.array([ln.split()[:3] for ln in vlines], np.float64).reshape(-1, 3)
    except ValueError:
        raise InputError(f"{path}: a `v` line without 3 numbers; give a valid OBJ") from None
    if not flines:
        raise InputError(f"{path}: no faces; the template must be a triangle mesh")
    sizes = np.array([len(f) for f in flines])
    if np.any(sizes != 3):
        k = int(np.argmax(sizes != 3))
        raise InputError(f"{path}: face {k + 1} has {sizes[k]} corners; the template must be a triangle mesh "
                         "(triangulate it, e.g. Blender's Triangulate modifier)")
    try:
        idx = np.array([[c.split("/")[0] for c in f] for f in flines], np.int64)
    except ValueError:
        raise InputError(f"{path}: a face index is not a number; give a valid OBJ") from None
    idx = np.where(idx < 0, len(verts) + idx, idx - 1)
    if idx.min() < 0 or idx.max() >= len(verts):
        raise InputError(f"{path}: a face refers to vertex {int(idx.max()) + 1} but there are {len(verts)}; give a valid OBJ")
    return verts, idx


def _read_mesh(path: Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    if not path.is_file():
        raise InputError(f"{path}: no such template; give --template T.obj (with its landmarks JSON) or --template sample")
    if path.suffix.lower() == ".obj":
        return _read_obj(path)
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise InputError(f"{path}: no triangles read; give the template as a triangle mesh (.obj or .ply)")
    return np.asarray(mesh.vertices, np.float64), np.asarray(mesh.triangles, np.int64)


def check_manifold(vertices: NDArray[np.float64], triangles: NDArray[np.int64], *, where: str) -> None:
    """Raise unless (F, 3) ``triangles`` over (V, 3) ``vertices`` are edge- and vertex-manifold without degenerate faces.

    Raises:
        InputError: naming ``where`` and the first problem.
    """
    import open3d as o3d

    t = np.asarray(triangles, np.int64)
    if t.ndim != 2 or t.shape[1] != 3:
        raise InputError(f"{where}: triangles (F, 3) expected, got {t.shape}; the template must be a triangle mesh")
    degenerate = (t[:, 0] == t[:, 1]) | (t[:, 1] == t[:, 2]) | (t[:, 2] == t[:, 0])
    if degenerate.any():
        raise InputError(f"{where}: {int(degenerate.sum())} faces repeat a vertex; the template must be a manifold triangle mesh (clean it up)")
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(t.astype(np.int32)))
    if not mesh.is_edge_manifold(allow_boundary_edges=True):
        bad = len(np.asarray(mesh.get_non_manifold_edges(allow_boundary_edges=True)))
        raise InputError(f"{where}: {bad} edges are shared by 3 or more faces; the template must be a manifold triangle mesh "
                         "(remove the extra faces, e.g. MeshLab's 'Repair non manifold edges')")
    if not mesh.is_vertex_manifold():
        bad = len(np.asarray(mesh.get_non_manifold_vertices()))
        raise InputError(f"{where}: {bad} vertices join separate fans of faces; the template must be a manifold triangle mesh "
                         "(split those vertices, e.g. MeshLab's 'Repair non manifold vertices')")


def _landmarks_file(mesh: Path, given: str | None) -> Path:
    if given:
        return Path(given)
    for cand in (mesh.with_suffix(".landmarks.json"), mesh.parent / "landmarks.json"):
        if cand.is_file():
            return cand
    raise InputError(f"{mesh}: no landmarks for this template ({mesh.with_suffix('.landmarks.json').name} or landmarks.json beside it); "
                     "give --template-landmarks TL.json, a JSON of name -> vertex index")


def _read_landmarks(path: Path, n_vertices: int) -> dict[str, int]:
    from sfm_face.config import read_json_file

    data = read_json_file(path, what="template landmarks file", option="--template-landmarks TL.json", form="a JSON of name -> vertex index")
    if not isinstance(data, dict) or not data:
        raise InputError(f"{path}: expected a JSON object of landmark name -> vertex index, got {type(data).__name__}")
    out: dict[str, int] = {}
    for name, idx in data.items():
        if not isinstance(idx, int) or isinstance(idx, bool) or not 0 <= idx < n_vertices:
            raise InputError(f"{path}: landmark {name!r} is {json.dumps(idx)[:40]}; give a vertex index from 0 to {n_vertices - 1}")
        out[str(name)] = idx
    return out


def sample_template() -> Template:
    """The procedural head on the coarse grid :data:`SAMPLE_GRID`, with its landmarks (built once per process, about
    1 s; each call gets its own arrays)."""
    tpl = _sample_template()
    return Template(vertices=tpl.vertices.copy(), triangles=tpl.triangles.copy(), landmarks=dict(tpl.landmarks), source=SAMPLE,
                    landmarks_source=SAMPLE)


@functools.cache
def _sample_template() -> Template:
    from sfm_face.synthetic.sample import SampleHeadConfig, make_sample_head

    with tempfile.TemporaryDirectory(prefix="sfm-face-template-") as tmp:
        obj = make_sample_head(tmp, SampleHeadConfig(n_lat=SAMPLE_GRID[0], n_lon=SAMPLE_GRID[1], texture_width=64))
        vertices, triangles = _read_obj(obj)
        landmarks = json.loads((Path(tmp) / "landmarks.json").read_text(encoding="utf-8"))
    return Template(vertices=vertices, triangles=triangles,
                    landmarks={str(k): int(v) for k, v in landmarks.items()}, source=SAMPLE, landmarks_source=SAMPLE)


def load_template(template: str, landmarks: str | None = None) -> Template:
    """``--template T.obj|T.ply|sample`` and its landmarks (module docstring), checked.

    Raises:
        InputError: a missing or unreadable file, faces that are not triangles, a mesh that is not manifold,
            landmarks that are not vertex indices.
    """
    if template == SAMPLE:
        tpl = sample_template()
        if landmarks:
            tpl = Template(vertices=tpl.vertices, triangles=tpl.triangles, source=SAMPLE, landmarks_source=landmarks,
                           landmarks=_read_landmarks(Path(landmarks), len(tpl.vertices)))
    else:
        path = Path(template)
        verts, tris = _read_mesh(path)
        lm_path = _landmarks_file(path, landmarks)
        tpl = Template(vertices=verts, triangles=tris, landmarks=_read_landmarks(lm_path, len(verts)), source=str(path),
                       landmarks_source=str(lm_path))
    check_manifold(tpl.vertices, tpl.triangles, where=tpl.source)
    used = np.unique(tpl.triangles)
    if len(used) != len(tpl.vertices):
        logger.info("%s: %d vertices belong to no face; they follow the morph only", tpl.source, len(tpl.vertices) - len(used))
    return tpl
