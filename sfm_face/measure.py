"""`sfm-face measure WS`: the model's bounding box in millimetres, its surface area, its volume when it is closed,
and the distances between landmarks; read-only (docs/scale.md, "Measuring").

The mesh: ``--mesh``, else ``WS/texture/model.ply`` (the textured model), else the last `sfm-face mesh` output.
Its unit (:func:`mesh_units`) comes from what is on disk:

- ``WS/orientation.json`` (the mesh stage's model frame, ``x_model = s R x_colmap + t``): the mesh is in the
  model frame (subject at the origin, +Y up, +Z towards the phones); ``s`` is millimetres per COLMAP unit when
  the frame was made with a scale (``units`` "mm"), so the file is in mm. A frame made without one (``units``
  "colmap", s = 1) while ``WS/scale.json`` exists now is scaled here by its ``mm_per_unit / s`` (with a
  warning: `sfm-face mesh` again writes it in mm).
- no orientation.json: the mesh is in sparse/0's frame; ``WS/scale.json``'s ``mm_per_unit`` gives mm. The box
  is along sparse/0's axes, which are not upright.
- neither scale: the figures are in the model's own unit (a warning says so).

The box is axis-aligned in the mesh's frame. The area is the sum of the triangles' areas. The volume
(divergence theorem, ``sum det[v0, v1, v2] / 6``) is given only for a watertight mesh: once vertices at the
same position are merged (the copies at UV seams), every edge has exactly two faces, traversed in opposite
directions (consistently oriented). Landmarks (``--landmarks L.json``) are points in the mesh file's frame and
unit, as picked in MeshLab or Blender on that file: ``{"muzzle": [x, y, z], "eye_left": [x, y, z], ...}`` (every
pair measured), or ``{"points": {...}, "pairs": [["muzzle", "eye_left"], ...]}``.

What the cameras support (:func:`coverage`, when the workspace has ``sparse/0``): a face is seen when
``min_views`` (2) registered images see it (in frame, from the front, unoccluded); the share of the area seen,
the box of the seen faces, and per axis the share of the box's size that lies beyond them at either end. An axis
with more than ``extent_tolerance`` (1%) there is named in ``unsupported_axes`` with a warning: that end of the
box is the surface stage's closing of what no two phones filmed (the back of a cow filmed from its front). Surface
missing from the mesh altogether is not seen by that test (the box stops where the mesh does), so an end is also
unsupported when fewer than ``min_views`` cameras look at it from outside: within ``max_end_angle_deg`` (115) of its
outward axis, seen from the end's extreme vertex (:func:`end_view_angles`).
"""

from __future__ import annotations

import itertools
import json
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sfm_face.config import read_json_file
from sfm_face.errors import InputError
from sfm_face.geometry.camera import Camera
from sfm_face.workspace import Workspace

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class MeasureConfig:
    """What `sfm-face measure` reads."""

    mesh: str | None = None  # the mesh to measure (.ply, .obj) in the workspace's model frame; None: texture/model.ply,
    # else the last `sfm-face mesh` output
    landmarks: str | None = None  # JSON of named points in the mesh's frame and unit (module docstring); None: none
    min_views: int = 2  # a face is "seen" when this many registered images see it (in frame, from the front, unoccluded):
    # two, as a point needs two views to be triangulated (a surface one view sees is Poisson's guess in depth)
    extent_tolerance: float = 0.01  # an end of the box lies on surface no min_views images saw when the seen faces stop more
    # than this share of the box's size short of it (the 1% bound on the box: beyond it the figure is not measured)
    max_end_angle_deg: float = 115.0  # an end of the box is filmed when min_views cameras lie within this angle of its outward
    # axis, seen from its extreme point. Measured (2nd nearest camera): the top and the bottom seen by phones at the subject's
    # height 99-102 deg; the back of a subject filmed from its front 137-143 deg (Spot, the demo); Spot's back from 15
    # phones on 280 deg 48-49 deg


@dataclass(frozen=True, kw_only=True)
class MeshUnits:
    """The unit and frame of a workspace's meshes, read from what is on disk (:func:`mesh_units`)."""

    mm_per_unit: float | None  # millimetres per unit of the mesh file; None: no scale (the model's own unit)
    frame: str  # "model" (orientation.json: upright, subject at the origin) or "colmap" (sparse/0's axes)
    source: str | None  # the scale's source (scale.json's), or None
    uncertainty_rel: float | None  # the scale's relative uncertainty, or None
    warnings: tuple[str, ...]  # what the user should know (unscaled, scaled here, not upright)


@dataclass(frozen=True, kw_only=True)
class Topology:
    """Edge counts of a mesh whose vertices at one position are merged."""

    boundary_edges: int  # edges with one face (holes, the open rim of a trimmed mesh)
    non_manifold_edges: int  # edges with three faces or more
    misoriented_edges: int  # edges whose two faces traverse them in the same direction
    components: int  # connected pieces (faces sharing edges)

    @property
    def watertight(self) -> bool:
        """Closed and consistently oriented: its volume is defined."""
        return self.boundary_edges == 0 and self.non_manifold_edges == 0 and self.misoriented_edges == 0


def weld(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(V', 3) distinct positions and (F', 3) triangles over them, degenerate triangles (a repeated vertex) dropped.

    Args:
        vertices: (V, 3).
        triangles: (F, 3) indices into ``vertices``.
    """
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    f = np.asarray(triangles, np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise InputError(f"mesh: triangle indices {f.min()}..{f.max()} outside its {len(v)} vertices; the file is damaged, write it again")
    unique, inverse = np.unique(v, axis=0, return_inverse=True)
    t = inverse.reshape(-1)[f]
    ok = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 0] != t[:, 2])
    return unique, t[ok]


def topology(triangles: NDArray[np.int64], num_vertices: int) -> Topology:
    """Boundary, non-manifold and misoriented edges, and connected components, of (F, 3) welded triangles."""
    import scipy.sparse
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(triangles, np.int64).reshape(-1, 3)
    if len(f) == 0:
        return Topology(boundary_edges=0, non_manifold_edges=0, misoriented_edges=0, components=0)
    directed = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)  # (3F, 2) each face's edges in its winding order
    undirected = np.sort(directed, axis=1)
    key = undirected[:, 0] * np.int64(num_vertices) + undirected[:, 1]
    _, edge_id, counts = np.unique(key, return_inverse=True, return_counts=True)
    forward = (directed[:, 0] < directed[:, 1]).astype(np.int64)
    n_forward = np.bincount(edge_id.reshape(-1), weights=forward, minlength=len(counts))
    misoriented = int(np.sum((counts == 2) & (n_forward != 1)))
    face = np.repeat(np.arange(len(f)), 3)
    # faces sharing an edge: link every face to the first face of each of its edges
    first = np.full(len(counts), -1, np.int64)
    order = np.argsort(edge_id.reshape(-1), kind="stable")
    eid = edge_id.reshape(-1)[order]
    starts = np.r_[0, np.flatnonzero(eid[1:] != eid[:-1]) + 1]
    first[eid[starts]] = face[order][starts]
    graph = scipy.sparse.coo_matrix((np.ones(len(face)), (face, first[edge_id.reshape(-1)])), shape=(len(f), len(f)))
    components = int(connected_components(graph, directed=False)[0])
    return Topology(boundary_edges=int(np.sum(counts == 1)), non_manifold_edges=int(np.sum(counts > 2)), misoriented_edges=misoriented,
                    components=components)


def surface_area(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> float:
    """Total area of the triangles (F, 3) over vertices (V, 3), in the vertices' unit squared."""
    p = np.asarray(vertices, np.float64)[np.asarray(triangles, np.int64)]
    return float(0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1).sum())


def enclosed_volume(vertices: NDArray[np.float64], triangles: NDArray[np.int64]) -> float:
    """Signed volume of a closed, consistently oriented mesh (divergence theorem): positive for outward normals."""
    p = np.asarray(vertices, np.float64)[np.asarray(triangles, np.int64)]
    p = p - p.reshape(-1, 3).mean(axis=0)  # about the centre: less cancellation
    return float(np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0)


def read_landmarks(path: Path) -> tuple[dict[str, NDArray[np.float64]], list[tuple[str, str]]]:
    """Named points (3,) and the pairs to measure from a landmarks JSON (module docstring).

    Raises:
        InputError: a missing or malformed file, naming what is wrong and the form.
    """
    form = '{"name": [x, y, z], ...} (2 or more points) or {"points": {...}, "pairs": [["a", "b"], ...]}'
    data = read_json_file(path, what="landmarks file", option="--landmarks L.json", form=form)
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object, {form}")
    raw = data.get("points") if isinstance(data.get("points"), dict) else data
    points: dict[str, NDArray[np.float64]] = {}
    for name, value in raw.items():
        if name == "pairs" and raw is data:
            continue
        if not (isinstance(value, list) and len(value) == 3 and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                                                                     for v in value)):
            raise InputError(f"{path}: landmark {name!r} is {json.dumps(value)[:60]}; give [x, y, z] in the mesh's frame")
        points[str(name)] = np.asarray(value, np.float64)
    if len(points) < 2:
        raise InputError(f"{path}: {len(points)} landmark(s); give 2 or more as {form}")
    pairs_raw = data.get("pairs")
    if pairs_raw is None:
        return points, list(itertools.combinations(points, 2))
    pairs: list[tuple[str, str]] = []
    for pair in pairs_raw if isinstance(pairs_raw, list) else [pairs_raw]:
        if not (isinstance(pair, list) and len(pair) == 2 and all(isinstance(n, str) for n in pair)):
            raise InputError(f"{path}: pair {json.dumps(pair)[:60]} is not two landmark names; give \"pairs\": [[\"a\", \"b\"], ...]")
        missing = [n for n in pair if n not in points]
        if missing:
            raise InputError(f"{path}: pair {pair} names {missing[0]!r}, which is not a landmark ({', '.join(points)}); fix the name")
        pairs.append((pair[0], pair[1]))
    return points, pairs


def _scale_record(workspace: Workspace) -> dict[str, Any] | None:
    from sfm_face.scale import read_scale

    return read_scale(workspace)


def mesh_units(workspace: Workspace) -> MeshUnits:
    """The unit and frame of the workspace's meshes (see the module docstring).

    Raises:
        InputError: an unreadable scale.json or orientation.json.
    """
    scale = _scale_record(workspace)
    orientation_path = workspace.orientation_path
    warnings: list[str] = []
    if orientation_path.exists():
        orient = workspace.read_json(orientation_path)
        s = orient.get("s") if orient else None
        if not (isinstance(s, int | float) and not isinstance(s, bool) and math.isfinite(s) and s > 0):
            raise InputError(f"{orientation_path}: no positive scale s; run `sfm-face mesh {workspace.root} --overwrite` to write it again")
        applied = orient.get("scale") if isinstance(orient.get("scale"), dict) and orient.get("units") == "mm" else None
        if applied is not None:
            mm = float(applied["mm_per_unit"]) / float(s)
            if scale is not None and not math.isclose(float(scale["mm_per_unit"]), float(applied["mm_per_unit"]), rel_tol=1e-9):
                warnings.append(f"{workspace.scale_path.name} changed since the mesh was made ({applied.get('source')} -> {scale.get('source')}): "
                                f"measured with the scale the mesh was made with; run `sfm-face mesh {workspace.root}` for the new one")
            return MeshUnits(mm_per_unit=mm, frame="model", source=applied.get("source"), uncertainty_rel=applied.get("uncertainty_rel"),
                             warnings=tuple(warnings))
        if scale is not None:
            warnings.append(f"the mesh was made before {workspace.scale_path.name}: scaled here by its mm_per_unit; "
                            f"`sfm-face mesh {workspace.root}` writes it in mm")
            return MeshUnits(mm_per_unit=float(scale["mm_per_unit"]) / float(s), frame="model", source=scale.get("source"),
                             uncertainty_rel=scale.get("uncertainty_rel"), warnings=tuple(warnings))
        warnings.append(f"no scale: figures in the model's own unit; give one with `sfm-face scale {workspace.root} SPEC` (docs/scale.md)")
        return MeshUnits(mm_per_unit=None, frame="model", source=None, uncertainty_rel=None, warnings=tuple(warnings))
    warnings.append("no orientation.json: the mesh is in sparse/0's frame, its box is along those axes (not upright)")
    if scale is None:
        warnings.append(f"no scale: figures in the model's own unit; give one with `sfm-face scale {workspace.root} SPEC` (docs/scale.md)")
        return MeshUnits(mm_per_unit=None, frame="colmap", source=None, uncertainty_rel=None, warnings=tuple(warnings))
    return MeshUnits(mm_per_unit=float(scale["mm_per_unit"]), frame="colmap", source=scale.get("source"),
                     uncertainty_rel=scale.get("uncertainty_rel"), warnings=tuple(warnings))


def default_mesh(workspace: Workspace) -> Path:
    """``texture/model.ply``, else the last `sfm-face mesh` output.

    Raises:
        InputError: neither exists.
    """
    from sfm_face.surface.stage import latest_mesh

    textured = workspace.texture_dir / "model.ply"
    if textured.exists():
        return textured
    mesh = latest_mesh(workspace)
    if mesh is None:
        raise InputError(f"{workspace.root}: no mesh to measure; run `sfm-face mesh {workspace.root}` (or `sfm-face run`) first, or give --mesh")
    return mesh


def read_mesh(path: Path) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(V, 3) vertices and (F, 3) triangles of a .ply / .obj / .glb mesh (Open3D).

    Raises:
        InputError: a missing file, or one without triangles.
    """
    import open3d as o3d

    if not Path(path).is_file():
        raise InputError(f"{path}: no such mesh; give a .ply or .obj file (--mesh)")
    mesh = o3d.io.read_triangle_mesh(str(path))
    v = np.asarray(mesh.vertices, np.float64)
    f = np.asarray(mesh.triangles, np.int64)
    if len(f) == 0:
        raise InputError(f"{path}: no triangles read; give a triangle mesh (.ply, .obj), or run `sfm-face mesh` again")
    return v, f


def measure_mesh(vertices: NDArray[np.float64], triangles: NDArray[np.int64], *, mm_per_unit: float | None) -> dict[str, Any]:
    """The figures of one mesh (vertices (V, 3), triangles (F, 3) in its file's unit): box, area, volume when watertight.

    Lengths are mm and areas cm^2, volumes cm^3, when ``mm_per_unit`` is given; else the file's unit (``unit`` says).
    """
    v, f = weld(vertices, triangles)
    k = 1.0 if mm_per_unit is None else float(mm_per_unit)
    lo, hi = (v.min(axis=0), v.max(axis=0)) if len(v) else (np.zeros(3), np.zeros(3))
    topo = topology(f, len(v))
    area = surface_area(v, f) * k * k
    out: dict[str, Any] = {
        "unit": "mm" if mm_per_unit is not None else "model unit",
        "box_min": (lo * k).tolist(), "box_max": (hi * k).tolist(), "box_size": ((hi - lo) * k).tolist(),
        "area": area / 100.0 if mm_per_unit is not None else area,
        "area_unit": "cm^2" if mm_per_unit is not None else "model unit^2",
        "vertices": len(v), "triangles": len(f), "components": topo.components,
        "boundary_edges": topo.boundary_edges, "non_manifold_edges": topo.non_manifold_edges,
        "misoriented_edges": topo.misoriented_edges, "watertight": topo.watertight,
        "volume": None, "volume_unit": "cm^3" if mm_per_unit is not None else "model unit^3",
    }
    if topo.watertight:
        vol = enclosed_volume(v, f) * k**3
        out["volume"] = abs(vol) / 1000.0 if mm_per_unit is not None else abs(vol)
        out["normals_inward"] = vol < 0
    return out


AXES = ("x", "y", "z")


def views_seeing(vertices: NDArray[np.float64], triangles: NDArray[np.int64], cameras: Sequence[Camera], *,
                 epsilon_rel: float = 1e-3) -> NDArray[np.int64]:
    """(F,) how many of ``cameras`` see each face: its centroid in the image and in front of the camera, the face
    turned towards it (outward normal by the winding), and the ray from the camera to the centroid meeting no other
    face more than ``epsilon_rel`` x the mesh's diagonal before it (Open3D ray casting, as the texture stage does).

    Args:
        vertices: (V, 3) in the cameras' world frame.
        triangles: (F, 3) indices, counter-clockwise seen from outside.
        cameras: the registered images' cameras (distortion applied by :meth:`Camera.project`).
        epsilon_rel: ray-hit tolerance, share of the bounding-box diagonal.
    """
    import open3d as o3d

    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64).reshape(-1, 3)
    count = np.zeros(len(f), np.int64)
    if len(f) == 0 or not cameras:
        return count
    p = v[f]
    centroid = p.mean(axis=1)
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    eps = epsilon_rel * float(np.linalg.norm(v.max(0) - v.min(0)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    for cam in cameras:  # a handful of images (a rig run: tens); vectorised over the faces
        d = cam.centre - centroid
        dist = np.linalg.norm(d, axis=1)
        uv, depth = cam.project(centroid)
        ok = ((np.einsum("ij,ij->i", normal, d) > 0) & (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width)
              & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height))
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            continue
        rays = np.hstack([np.broadcast_to(cam.centre, (idx.size, 3)), -d[idx] / dist[idx, None]]).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        first = hit["primitive_ids"].numpy().astype(np.int64)
        t_hit = hit["t_hit"].numpy()
        count[idx[(first == idx) | (t_hit >= dist[idx] - eps)]] += 1
    return count


def box_support(vertices: NDArray[np.float64], triangles: NDArray[np.int64], seen: NDArray[np.bool_], *, tolerance: float,
                mm_per_unit: float | None) -> dict[str, Any]:
    """Which ends of the mesh's box lie on surface that was seen (faces flagged in ``seen``) and which do not.

    An end (the min or the max of an axis) is unsupported when the seen faces' vertices stop more than ``tolerance`` x
    the box's size on that axis short of it: that part of the box is Poisson's closing of surface no camera filmed
    (the back of a cow filmed from its front), not a measurement. Surface that is not in the mesh at all (a side the
    dense stage found no points on, trimmed away) cannot be told this way: the box stops where the mesh does.

    Args:
        vertices: (V, 3) in the measured file's frame and unit.
        triangles: (F, 3).
        seen: (F,) bool.
        tolerance: share of the box's size.
        mm_per_unit: as :func:`measure_mesh` (lengths in mm when given).
    Returns:
        ``seen_area_share`` (share of the area seen), ``seen_box_size`` (the seen faces' box, mm or the file's unit),
        ``unseen_extent_share`` ({axis: [at its min, at its max]}, share of the box's size beyond the seen faces) and
        ``unsupported_axes`` (the axes with an unsupported end, x, y, z order).
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(triangles, np.int64).reshape(-1, 3)
    k = 1.0 if mm_per_unit is None else float(mm_per_unit)
    p = v[f]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    lo, hi = p.reshape(-1, 3).min(0), p.reshape(-1, 3).max(0)
    size = np.maximum(hi - lo, 1e-300)
    if seen.any():
        q = p[seen].reshape(-1, 3)
        slo, shi = q.min(0), q.max(0)
    else:
        slo, shi = hi, lo
    short_lo, short_hi = (slo - lo) / size, (hi - shi) / size
    unseen = {a: [round(float(short_lo[i]), 6), round(float(short_hi[i]), 6)] for i, a in enumerate(AXES)}
    return {"seen_area_share": float(area[seen].sum() / max(area.sum(), 1e-300)),
            "seen_box_size": (np.maximum(shi - slo, 0.0) * k).tolist(), "unseen_extent_share": unseen,
            "unsupported_axes": [a for i, a in enumerate(AXES) if max(short_lo[i], short_hi[i]) > tolerance]}


def registered_cameras(workspace: Workspace) -> list[Camera]:
    """The cameras of ``sparse/0``'s registered images (sorted by name), or [] without a sparse model."""
    import pycolmap

    model = workspace.sparse_model_dir(0)
    if not (model / "images.bin").exists():
        return []
    rec = pycolmap.Reconstruction(str(model))
    cams = []
    for im in sorted((i for i in rec.images.values() if i.has_pose), key=lambda i: i.name):
        try:
            cams.append(Camera.from_pycolmap(im, where=str(model)))
        except InputError:  # fisheye, FOV: projected as a pinhole with its K (a coarse visibility test is enough here)
            cams.append(Camera.from_pycolmap(im, where=str(model), pinhole=True))
    return cams


def landmark_distances(points: dict[str, NDArray[np.float64]], pairs: list[tuple[str, str]], *, mm_per_unit: float | None) -> list[dict[str, Any]]:
    """Distances between the named points (file units) of each pair, in mm when ``mm_per_unit`` is given."""
    k = 1.0 if mm_per_unit is None else float(mm_per_unit)
    return [{"a": a, "b": b, "distance": float(np.linalg.norm(points[a] - points[b]) * k)} for a, b in pairs]


def coverage(workspace: Workspace, vertices: NDArray[np.float64], triangles: NDArray[np.int64], config: MeasureConfig, *,
             mm_per_unit: float | None) -> dict[str, Any] | None:
    """How much of the mesh (vertices (V, 3) in the measured file's frame, triangles (F, 3)) the registered images saw,
    and which axes of its box that supports (:func:`views_seeing`, :func:`box_support`); None without a sparse model."""
    from sfm_face.geometry import frame

    cams = registered_cameras(workspace)
    if not cams:
        return None
    v, f = weld(vertices, triangles)
    seen = views_seeing(frame.in_colmap(workspace, v), f, cams) >= config.min_views
    out = {"images": len(cams), "min_views": config.min_views,
           **box_support(v, f, seen, tolerance=config.extent_tolerance, mm_per_unit=mm_per_unit)}
    angles = end_view_angles(workspace, v, np.array([c.centre for c in cams]), config.min_views)
    out["end_view_angle_deg"] = {a: [round(float(angles[i, 0]), 2), round(float(angles[i, 1]), 2)] for i, a in enumerate(AXES)}
    unfilmed = [a for i, a in enumerate(AXES) if angles[i].max() > config.max_end_angle_deg]
    out["unsupported_axes"] = [a for a in AXES if a in out["unsupported_axes"] or a in unfilmed]
    return out


def end_view_angles(workspace: Workspace, vertices: NDArray[np.float64], centres_in_colmap: NDArray[np.float64], k: int) -> NDArray[np.float64]:
    """(3, 2) per axis and end (min, max) of the box of ``vertices`` (V, 3, the measured file's frame): the angle between the
    end's outward axis and the direction from the end's extreme vertex to the ``k``-th nearest (in angle) of the cameras at
    ``centres_in_colmap`` (C, 3, sparse/0's frame), in degrees; 180 with fewer than ``k`` cameras.

    A camera within 90 degrees of the outward axis looks at the end from outside it; the back of a subject filmed
    from its front is at 140 degrees.
    """
    from sfm_face.geometry import frame

    out = np.full((3, 2), 180.0)
    if len(centres_in_colmap) < k or len(vertices) == 0:
        return out
    for a in range(3):
        for e, i in enumerate((int(np.argmin(vertices[:, a])), int(np.argmax(vertices[:, a])))):
            step = np.zeros(3)
            step[a] = (1.0 if e else -1.0) * max(float(np.ptp(vertices[:, a])), 1e-12)
            p, q = frame.in_colmap(workspace, np.stack([vertices[i], vertices[i] + step]))
            outward = (q - p) / max(float(np.linalg.norm(q - p)), 1e-300)
            d = centres_in_colmap - p
            cos = d @ outward / np.maximum(np.linalg.norm(d, axis=1), 1e-300)
            out[a, e] = float(np.degrees(np.arccos(np.clip(np.sort(cos)[::-1][k - 1], -1.0, 1.0))))
    return out


def run(workspace: Workspace, config: MeasureConfig) -> dict[str, Any]:
    """Measure the workspace's mesh (see the module docstring); nothing is written.

    Returns:
        The figures: ``mesh``, ``frame``, ``scale`` (source, mm_per_unit, uncertainty_rel), ``warnings``, the box, area,
        volume (None unless watertight), ``coverage`` (:func:`coverage`: the share of the area the images saw, the seen
        faces' box, the axes of the box that lie on unseen surface, each with a warning; None without sparse/0),
        ``landmarks`` (distances).
    Raises:
        InputError: no workspace or mesh, an unreadable scale.json / orientation.json / landmarks file.
    """
    workspace.require()
    units = mesh_units(workspace)
    path = Path(config.mesh) if config.mesh else default_mesh(workspace)
    v, f = read_mesh(path)
    figures = {"mesh": str(path), "frame": units.frame,
               "scale": {"source": units.source, "mm_per_unit": units.mm_per_unit, "uncertainty_rel": units.uncertainty_rel},
               "warnings": list(units.warnings), **measure_mesh(v, f, mm_per_unit=units.mm_per_unit)}
    figures["coverage"] = coverage(workspace, v, f, config, mm_per_unit=units.mm_per_unit)
    cov = figures["coverage"]
    for axis in [] if cov is None else cov["unsupported_axes"]:
        share = max(cov["unseen_extent_share"][axis])
        why = [f"{100 * share:.1f}% of its size lies on surface fewer than {config.min_views} of the {cov['images']} images saw"] if (
            share > config.extent_tolerance) else []
        ends = [e for e, ang in zip(("min", "max"), cov["end_view_angle_deg"][axis], strict=True) if ang > config.max_end_angle_deg]
        why += [f"no {config.min_views} cameras look at its {' and '.join(ends)} end from outside (within {config.max_end_angle_deg:g} deg)"] if ends else []
        w = f"box {axis}: {'; '.join(why)}: not measured; film the subject from around it for this axis (docs/scale.md)"
        figures["warnings"].append(w)
        logger.info("measure: %s", w)
    if config.landmarks:
        points, pairs = read_landmarks(Path(config.landmarks))
        figures["landmarks"] = landmark_distances(points, pairs, mm_per_unit=units.mm_per_unit)
    for w in units.warnings:
        logger.info("measure: %s", w)  # the figures carry them (the CLI prints them once)
    return figures
