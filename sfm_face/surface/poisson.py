"""Screened Poisson surface reconstruction, trimming and simplification, on arrays.

Poisson reconstruction (Kazhdan, Bolitho & Hoppe 2006) solves for an indicator function whose
gradient matches the oriented normals; the screened variant (Kazhdan & Hoppe 2013) adds a term
``alpha * sum_p chi(p)^2`` pulling the iso-surface through the samples. Where no samples lie the
solver still closes the surface ("hallucinated" lids); those parts are removed by the sample
density of each output vertex and by their distance to the input points.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import ConfigError, InputError, ReconstructionError, write_failed
from sfm_face.geometry.ply import check_ply
from sfm_face.surface.config import MeshConfig, PoissonBackend
from sfm_face.workspace import atomic_path

logger = logging.getLogger(__name__)

MIN_DEPTH, MAX_DEPTH = 1, 16  # PoissonRecon's octree depths; > 16 overflows its node keys


@dataclass(frozen=True, kw_only=True)
class Mesh:
    """A triangle mesh in the world frame of the reconstruction."""

    vertices: NDArray[np.float64]  # (V, 3)
    triangles: NDArray[np.int64]  # (F, 3) vertex indices, counter-clockwise seen from outside
    colours: NDArray[np.float64] | None = None  # (V, 3) RGB in [0, 1], or None
    densities: NDArray[np.float64] | None = None  # (V,) Poisson sample density (octree depth of support), or None

    @property
    def diagonal(self) -> float:
        """Length of the bounding-box diagonal (0 for an empty mesh)."""
        if len(self.vertices) == 0:
            return 0.0
        return float(np.linalg.norm(self.vertices.max(0) - self.vertices.min(0)))


def check_depth(depth: int) -> None:
    """ConfigError unless ``depth`` is in 1..16."""
    if not MIN_DEPTH <= depth <= MAX_DEPTH:
        raise ConfigError(f"--octree-depth {depth}: must be in {MIN_DEPTH}..{MAX_DEPTH}; use 10 (seed 002), 7 for a quick shape")


def check_cloud(points: NDArray[np.float64], normals: NDArray[np.float64] | None, *, min_points: int, where: str = "cloud") -> None:
    """Shape and content checks of an oriented cloud before Poisson.

    Raises:
        InputError: wrong shapes, fewer than ``min_points`` points, missing or zero normals.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"{where}: points must be (N, 3), got {points.shape}")
    if len(points) < min_points:
        raise InputError(
            f"{where}: {len(points)} points, Poisson needs at least {min_points}; densify first (`sfm-face dense`) or add photos"
        )
    if normals is None or normals.shape != points.shape:
        raise InputError(f"{where}: normals must be (N, 3) like the points, got {None if normals is None else normals.shape}; estimate normals first")
    if not np.all(np.isfinite(points)) or not np.all(np.isfinite(normals)):
        raise InputError(f"{where}: non-finite points or normals; clean the cloud")
    if np.mean(np.linalg.norm(normals, axis=1) > 0.5) < 0.5:
        raise InputError(f"{where}: most normals are zero; estimate oriented normals before meshing")


def poisson(
    points: NDArray[np.float64],
    normals: NDArray[np.float64],
    colours: NDArray[np.float64] | None = None,
    *,
    depth: int = 10,
    backend: PoissonBackend = PoissonBackend.OPEN3D,
    point_weight: float = 4.0,
    scale: float = 1.1,
    linear_fit: bool = False,
    threads: int = 1,
    min_points: int = 50,
) -> Mesh:
    """Screened Poisson surface of an oriented cloud (Kazhdan & Hoppe 2013).

    Args:
        points: (N, 3) samples.
        normals: (N, 3) outward normals (unit or not; their length weighs the sample in Open3D).
        colours: (N, 3) RGB in [0, 1], interpolated onto the vertices, or None.
        depth: maximum octree depth, 1..16 (resolution 2^depth across the bounding cube).
        backend: Open3D or pymeshlab.
        point_weight: screening weight alpha (pymeshlab only; Open3D uses PoissonRecon's 4).
        scale: bounding cube / cloud bounds.
        linear_fit: linear iso-vertex placement.
        threads: worker threads (-1 all). One by default: Open3D's threaded Poisson crashes the process now and then
            (a segmentation fault, Open3D issue 6828; here about one call in 2000 small ones, and one CI run lost a
            test worker to it), and its sums depend on the order the threads finish.
        min_points: smallest accepted cloud.
    Returns:
        The closed (untrimmed) mesh with per-vertex densities (Open3D) or None (pymeshlab), in
        :func:`canonical_order` (the same cloud gives the same arrays whatever the threads did).
    Raises:
        ConfigError: depth outside 1..16.
        InputError: see :func:`check_cloud`.
        ReconstructionError: the solver returned no triangles.
    """
    check_depth(depth)
    check_cloud(points, normals, min_points=min_points)
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    if backend == PoissonBackend.OPEN3D:
        mesh = _poisson_open3d(points, n, colours, depth=depth, scale=scale, linear_fit=linear_fit, threads=threads)
    else:
        mesh = _poisson_pymeshlab(points, n, colours, depth=depth, scale=scale, point_weight=point_weight, threads=threads)
    if len(mesh.triangles) == 0:
        raise ReconstructionError(f"Poisson at depth {depth} returned no surface from {len(points)} points; check the normals' orientation")
    return canonical_order(mesh)


def thin_voxel_size(points: NDArray[np.float64], *, depth: int, scale: float, cells: float) -> float:
    """Edge of the thinning voxel: ``cells`` x the finest octree cell (bounding cube x scale / 2^depth); 0 when off."""
    if cells <= 0 or len(points) == 0:
        return 0.0
    cube = float(np.max(points.max(0) - points.min(0))) * scale
    return cells * cube / 2.0**depth


def voxel_thin(points: NDArray[np.float64], normals: NDArray[np.float64], colours: NDArray[np.float64] | None, voxel: float
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64] | None]:
    """Average the samples per voxel of edge ``voxel`` (vectorised; Poisson at a cell cannot hold finer detail).

    Samples are grouped by voxel and by the dominant axis and sign of their normal (6 classes), so
    the two sides of a sheet thinner than a voxel are not averaged into a null normal. Positions and
    colours are means; normals are the normalised sum of the unit normals.

    Args:
        points: (N, 3).
        normals: (N, 3).
        colours: (N, 3) or None.
        voxel: edge length (<= 0 returns the input).
    Returns:
        (M, 3) points, (M, 3) unit normals, (M, 3) colours or None, M <= N.
    """
    if voxel <= 0 or len(points) == 0:
        return points, normals, colours
    n = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    keys = np.floor((points - points.min(0)) / voxel).astype(np.int64)
    dims = keys.max(0) + 1
    if float(np.prod(dims.astype(np.float64))) * 6 >= 2.0**62:
        raise ConfigError(f"thinning voxel {voxel:.3g} is too small for the cloud's extent; raise thin_voxel_cells or set it to 0")
    axis = np.argmax(np.abs(n), axis=1)
    cls = 2 * axis + (n[np.arange(len(n)), axis] < 0)
    flat = (((keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]) * 6) + cls
    _, inv, counts = np.unique(flat, return_inverse=True, return_counts=True)
    inv = inv.ravel()
    m = len(counts)

    def _sum(a: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([np.bincount(inv, weights=a[:, j], minlength=m) for j in range(a.shape[1])], axis=1)

    pts = _sum(points) / counts[:, None]
    nrm = _sum(n)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    col = None if colours is None else _sum(colours) / counts[:, None]
    return pts, nrm, col


def canonical_order(mesh: Mesh) -> Mesh:
    """The same mesh with its vertices sorted (by x, then y, z, colour, density) and its triangles sorted, each
    rotated to start at its lowest vertex (orientation kept).

    Open3D's Poisson emits the vertices in the order its threads finish them: the same surface comes out
    numbered differently from run to run (a 48-image rig run: two meshes with the same vertices, 1.8 units
    apart at the same index). Sorted, the mesh file is the same bytes for the same cloud.
    """
    V = mesh.vertices
    keys: list[NDArray[np.float64]] = []
    if mesh.densities is not None:
        keys.append(mesh.densities)
    if mesh.colours is not None:
        keys.extend(mesh.colours[:, k] for k in (2, 1, 0))
    keys.extend((V[:, 2], V[:, 1], V[:, 0]))
    order = np.lexsort(keys)
    rank = np.empty(len(order), np.int64)
    rank[order] = np.arange(len(order))
    T = rank[mesh.triangles]
    if len(T):
        first = np.argmin(T, axis=1)
        T = np.take_along_axis(T, (first[:, None] + np.arange(3)) % 3, axis=1)
        T = T[np.lexsort((T[:, 2], T[:, 1], T[:, 0]))]
    return Mesh(vertices=V[order], triangles=T, colours=None if mesh.colours is None else mesh.colours[order],
                densities=None if mesh.densities is None else mesh.densities[order])


def _poisson_open3d(points: NDArray[np.float64], normals: NDArray[np.float64], colours: NDArray[np.float64] | None, *,
                    depth: int, scale: float, linear_fit: bool, threads: int) -> Mesh:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd.normals = o3d.utility.Vector3dVector(normals)
    if colours is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.clip(colours, 0.0, 1.0))
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, dens = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, width=0, scale=scale, linear_fit=linear_fit, n_threads=threads
        )
    col = np.asarray(mesh.vertex_colors, np.float64) if colours is not None and mesh.has_vertex_colors() else None
    return Mesh(vertices=np.asarray(mesh.vertices, np.float64).copy(), triangles=np.asarray(mesh.triangles, np.int64).copy(),
                colours=None if col is None else col.copy(), densities=np.asarray(dens, np.float64).copy())


def _poisson_pymeshlab(points: NDArray[np.float64], normals: NDArray[np.float64], colours: NDArray[np.float64] | None, *,
                       depth: int, scale: float, point_weight: float, threads: int) -> Mesh:
    import os

    import pymeshlab

    kw = {}
    if colours is not None:
        kw["v_color_matrix"] = np.hstack([np.clip(colours, 0, 1), np.ones((len(colours), 1))])
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=points, v_normals_matrix=normals, **kw))
    ms.generate_surface_reconstruction_screened_poisson(
        depth=depth, scale=scale, pointweight=point_weight, preclean=False,
        threads=os.cpu_count() if threads < 1 else threads,
    )
    m = ms.current_mesh()
    col = m.vertex_color_matrix()[:, :3].astype(np.float64) if colours is not None else None
    return Mesh(vertices=m.vertex_matrix().astype(np.float64), triangles=m.face_matrix().astype(np.int64), colours=col, densities=None)


def remove_vertices(mesh: Mesh, drop: NDArray[np.bool_]) -> Mesh:
    """The mesh without the vertices flagged in ``drop`` (V,) and every triangle touching them."""
    keep_tri = ~np.any(drop[mesh.triangles], axis=1)
    return compact(mesh, keep_tri)


def compact(mesh: Mesh, keep_tri: NDArray[np.bool_]) -> Mesh:
    """The mesh with only the triangles in ``keep_tri`` (F,) and their vertices, re-indexed."""
    tri = mesh.triangles[keep_tri]
    used = np.zeros(len(mesh.vertices), bool)
    used[tri.ravel()] = True
    new_index = np.cumsum(used) - 1
    return Mesh(
        vertices=mesh.vertices[used], triangles=new_index[tri],
        colours=None if mesh.colours is None else mesh.colours[used],
        densities=None if mesh.densities is None else mesh.densities[used],
    )


def largest_components(mesh: Mesh, keep_ratio: float) -> Mesh:
    """Keep connected components (sharing vertices) with >= ``keep_ratio`` x the largest's triangle count.

    Vectorised (scipy.sparse.csgraph on the vertex graph of the triangle edges): 2.0 s on a 5.9M-triangle
    grid, where Open3D's cluster_connected_triangles took 17.7 s on the 5.9M-triangle depth-10 head.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if len(mesh.triangles) == 0:
        return mesh
    t = mesh.triangles
    nv = len(mesh.vertices)
    rows = np.concatenate([t[:, 0], t[:, 1]])
    cols = np.concatenate([t[:, 1], t[:, 2]])
    graph = coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(nv, nv)).tocsr()
    n_comp, labels = connected_components(graph, directed=False)
    tri_label = labels[t[:, 0]]
    counts = np.bincount(tri_label, minlength=n_comp)
    big = counts >= keep_ratio * counts.max()
    return compact(mesh, big[tri_label])


def trim(
    mesh: Mesh,
    points: NDArray[np.float64],
    *,
    density_quantile: float,
    max_distance: float,
    box: tuple[NDArray[np.float64], NDArray[np.float64]] | None,
    keep_component_ratio: float,
) -> tuple[Mesh, dict[str, int]]:
    """Remove unsupported surface: low density, far from the samples, outside the box; keep big components.

    Args:
        mesh: Poisson output (with densities from Open3D, else the density test is skipped).
        points: (N, 3) the input samples.
        density_quantile: vertices below this quantile of the densities go (0 keeps all).
        max_distance: vertices further than this from every input point go (<= 0 keeps all).
        box: (lo, hi) crop box, or None.
        keep_component_ratio: see :func:`largest_components`.
    Returns:
        The trimmed mesh and the number of vertices each test removed.
    """
    from scipy.spatial import cKDTree

    v = mesh.vertices
    drop_density = np.zeros(len(v), bool)
    if mesh.densities is not None and density_quantile > 0:
        drop_density = mesh.densities < np.quantile(mesh.densities, density_quantile)
    drop_far = np.zeros(len(v), bool)
    if max_distance > 0:
        d, _ = cKDTree(points).query(v, k=1, distance_upper_bound=max_distance, workers=-1)
        drop_far = ~np.isfinite(d)
    drop_box = np.zeros(len(v), bool)
    if box is not None:
        drop_box = ~np.all((v >= box[0]) & (v <= box[1]), axis=1)
    counts = {"trimmed_density": int(drop_density.sum()), "trimmed_distance": int((drop_far & ~drop_density).sum()),
              "trimmed_box": int((drop_box & ~drop_far & ~drop_density).sum())}
    out = remove_vertices(mesh, drop_density | drop_far | drop_box)
    n_before = len(out.triangles)
    out = largest_components(out, keep_component_ratio)
    counts["trimmed_component_triangles"] = n_before - len(out.triangles)
    if len(out.triangles) == 0:
        raise ReconstructionError("trimming removed the whole surface; lower density_quantile or raise max_distance_rel")
    return out, counts


def _boundary_next(he: NDArray[np.int64], b: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """(B,) for each boundary half-edge ``b[i] = (a, v)`` the index of the one the hole's boundary goes on with from ``v``.

    ``he`` (3F, 2) are the faces' half-edges as :func:`fill_holes` stacks them (edge k of face f at row k F + f), ``n``
    the number of vertices. A vertex with one boundary edge out has one choice. A *pinch* vertex (two fans of faces
    meet at it, two boundary edges in and two out: two holes, or one hole and the open side, touch there) pairs each edge
    in with the edge out of the *other* fan: going round a hole, the boundary leaves the vertex along the face fan it did
    not come in on (with one fan the edge out is that fan's own). Vertices with three or more fans get -1 (the walk
    through them is left open).
    """
    out_deg = np.bincount(b[:, 0], minlength=n)
    nxt = np.full(len(b), -1, np.int64)
    one = out_deg[b[:, 1]] == 1
    first_out = np.full(n, -1, np.int64)
    first_out[b[::-1, 0]] = np.arange(len(b))[::-1]  # the (only or first) boundary half-edge out of each vertex
    nxt[one] = first_out[b[one, 1]]
    pinch = np.flatnonzero(out_deg == 2)
    if pinch.size == 0:
        return nxt
    num_faces = len(he) // 3
    near = np.flatnonzero(np.isin(he[:, 0], pinch) | np.isin(he[:, 1], pinch))  # the faces' half-edges at a pinch vertex
    face_of = {u * n + v: f for (u, v), f in zip(he[near].tolist(), (near % num_faces).tolist(), strict=True)}
    out_at = np.flatnonzero(np.isin(b[:, 0], pinch))  # the boundary half-edges out of a pinch vertex
    b_index = {u * n + v: int(i) for (u, v), i in zip(b[out_at].tolist(), out_at.tolist(), strict=True)}
    into = np.flatnonzero(np.isin(b[:, 1], pinch))  # ... and into one, grouped by that vertex
    into = into[np.argsort(b[into, 1], kind="stable")]
    for group in np.split(into, np.flatnonzero(np.diff(b[into, 1])) + 1):
        if len(group) != 2:
            continue
        v = int(b[group[0], 1])
        fan_out = []
        for i in group.tolist():  # turn about v through the faces from this edge in to the boundary edge out of its fan
            f = face_of[int(b[i, 0]) * n + v]
            for _ in range(num_faces):
                k = int(np.flatnonzero(he[[f, f + num_faces, f + 2 * num_faces], 0] == v)[0])
                x = int(he[f + k * num_faces, 1])  # the face's edge v -> x
                g = face_of.get(x * n + v)
                if g is None:
                    break
                f = g
            fan_out.append(b_index.get(v * n + x, -1))
        if fan_out[0] >= 0 and fan_out[1] >= 0 and fan_out[0] != fan_out[1]:
            nxt[group[0]], nxt[group[1]] = fan_out[1], fan_out[0]
    return nxt


def fill_holes(mesh: Mesh, max_edges: int) -> tuple[Mesh, int]:
    """Close the holes whose boundary loop has at most ``max_edges`` edges, each with a fan around its centroid.

    The density trimming cuts holes where the dense cloud has no samples (a textureless patch of coat); a phone
    looking through one sees the inside of the far side, textured from another view: on the demo 686 of phone 1's
    subject pixels did, and closing them took its re-rendered PSNR from 28.5 to 30.3 dB (docs/surface.md, "Holes").
    A loop is the walk along boundary edges (an edge with one face) round one hole (:func:`_boundary_next`: where two
    holes, or a hole and the open side, touch at a vertex, each walk keeps to its own); its new faces take the winding
    of the faces along it (each boundary half-edge ``a -> b`` gets the face ``(b, a, centre)``), so the normals stay
    outward. The open side no phone sees is one loop far longer than any hole and is left open. Vectorised
    (``scipy.sparse.csgraph`` on the walks) but for the few vertices where two holes touch.

    Args:
        mesh: the trimmed, edge-manifold mesh.
        max_edges: longest boundary loop closed, in edges; 0 returns ``mesh``.
    Returns:
        The mesh with one new vertex per closed loop (at the mean of its vertices; colour their mean; densities
        dropped) and the number of faces added.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    T = mesh.triangles
    if max_edges <= 0 or len(T) == 0:
        return mesh, 0
    he = np.concatenate([T[:, [0, 1]], T[:, [1, 2]], T[:, [2, 0]]])  # directed half-edges
    n = len(mesh.vertices)
    key = he[:, 0] * n + he[:, 1]
    rev = he[:, 1] * n + he[:, 0]
    b = he[~np.isin(rev, key)]  # boundary half-edges: their reverse is in no face
    if len(b) == 0:
        return mesh, 0
    nxt = _boundary_next(he, b, n)
    ok = nxt >= 0
    graph = coo_matrix((np.ones(int(ok.sum())), (np.flatnonzero(ok), nxt[ok])), shape=(len(b), len(b)))
    _, loop = connected_components(graph, directed=False)  # each walk (a cycle of the successor map), or a broken one
    edges = np.bincount(loop)
    closed = np.ones(len(edges), bool)  # a walk is a cycle when every edge of it has a successor in it
    closed[np.unique(loop[~ok])] = False
    close = closed & (edges >= 3) & (edges <= max_edges)
    pick = close[loop]
    if not pick.any():
        return mesh, 0
    ids, inv = np.unique(loop[pick], return_inverse=True)  # the closed loops, numbered 0..L-1
    bb = b[pick]
    L = len(ids)
    cnt = np.bincount(inv, minlength=L).astype(np.float64)
    centre = np.stack([np.bincount(inv, weights=mesh.vertices[bb[:, 0], k], minlength=L) for k in range(3)], 1) / cnt[:, None]
    faces = np.stack([bb[:, 1], bb[:, 0], n + inv], 1)
    colours = None
    if mesh.colours is not None:
        col = np.stack([np.bincount(inv, weights=mesh.colours[bb[:, 0], k], minlength=L) for k in range(3)], 1) / cnt[:, None]
        colours = np.vstack([mesh.colours, col])
    return Mesh(vertices=np.vstack([mesh.vertices, centre]), triangles=np.vstack([T, faces]), colours=colours, densities=None), len(faces)


def simplify(mesh: Mesh, target_faces: int, *, preserve_topology: bool = False) -> Mesh:
    """Quadric edge collapse (Garland & Heckbert 1997, pymeshlab) to ``target_faces``, boundaries preserved.

    Args:
        mesh: the mesh (not modified; a new one is returned).
        target_faces: faces wanted; 0 or more than the mesh has returns ``mesh`` itself.
        preserve_topology: refuse collapses that change the genus or close holes (pymeshlab
            ``preservetopology``); the collapse may then stop above ``target_faces``.
    Returns:
        The simplified mesh (at most ``target_faces`` faces unless a constraint stopped it).
    """
    import pymeshlab

    if target_faces <= 0 or len(mesh.triangles) <= target_faces:
        return mesh
    kw = {}
    if mesh.colours is not None:
        kw["v_color_matrix"] = np.hstack([mesh.colours, np.ones((len(mesh.colours), 1))])
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.triangles.astype(np.int32), **kw))
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target_faces), preserveboundary=True, boundaryweight=2.0, preservenormal=True,
        optimalplacement=True, planarquadric=True, autoclean=True, preservetopology=preserve_topology,
    )
    m = ms.current_mesh()
    col = m.vertex_color_matrix()[:, :3].astype(np.float64) if mesh.colours is not None else None
    return Mesh(vertices=m.vertex_matrix().astype(np.float64), triangles=m.face_matrix().astype(np.int64), colours=col)


def mesh_from_cloud(points: NDArray[np.float64], normals: NDArray[np.float64], colours: NDArray[np.float64] | None,
                    config: MeshConfig, *, box: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
                    seen: Callable[[Mesh], NDArray[np.bool_]] | None = None) -> tuple[Mesh, dict[str, int]]:
    """Poisson + trimming + optional simplification of an oriented cloud (the library form of `sfm-face mesh`).

    Args:
        points: (N, 3).
        normals: (N, 3) outward.
        colours: (N, 3) in [0, 1] or None.
        config: options.
        box: the subject's crop box, or None.
        seen: (F,) which faces of a mesh some view sees (the stage's :func:`sfm_face.surface.hull.seen_faces`): the faces no
            view sees are also trimmed at ``config.unseen_density_quantile``; None: one quantile for all.
    Returns:
        The mesh and the trimming counts.
    """
    from scipy.spatial import cKDTree

    voxel = thin_voxel_size(points, depth=config.octree_depth, scale=config.scale, cells=config.thin_voxel_cells)
    n_in = len(points)
    points, normals, colours = voxel_thin(points, normals, colours, voxel)
    raw = poisson(points, normals, colours, depth=config.octree_depth, backend=config.backend, point_weight=config.point_weight,
                  scale=config.scale, linear_fit=config.linear_fit, threads=config.threads, min_points=config.min_points)
    diag = float(np.linalg.norm(points.max(0) - points.min(0)))
    k = min(2, len(points) - 1)
    spacing = float(np.median(cKDTree(points).query(points, k=k + 1)[0][:, -1]))
    max_d = max(config.max_distance_rel * diag, config.max_distance_spacings * spacing)
    mesh, counts = trim(raw, points, density_quantile=config.density_quantile, max_distance=max_d, box=box,
                        keep_component_ratio=config.keep_component_ratio)
    counts["trimmed_unseen_triangles"] = 0
    if seen is not None and mesh.densities is not None and raw.densities is not None and config.unseen_density_quantile > config.density_quantile:
        low = mesh.densities < np.quantile(raw.densities, config.unseen_density_quantile)
        drop = np.any(low[mesh.triangles], axis=1)
        if drop.any():
            drop &= ~seen(mesh)
            counts["trimmed_unseen_triangles"] = int(drop.sum())
            if drop.any():
                mesh = largest_components(compact(mesh, ~drop), config.keep_component_ratio)
    counts = {"thinned_points": n_in - len(points), "poisson_vertices": len(raw.vertices), "poisson_triangles": len(raw.triangles), **counts}
    mesh = simplify(mesh, config.target_faces)
    return mesh, counts


def write_mesh_ply(path: Path, mesh: Mesh) -> Path:
    """Write ``mesh`` atomically as binary PLY (vertex colours when present)."""
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32)))
    if mesh.colours is not None:
        m.vertex_colors = o3d.utility.Vector3dVector(np.clip(mesh.colours, 0, 1))
    m.compute_vertex_normals()
    with atomic_path(path, suffix=".ply") as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), m, write_ascii=False, compressed=False, print_progress=False):
            raise write_failed(path, "the mesh")
        check_ply(tmp, shown=path, fix="free disk space and rerun `sfm-face mesh`", written=True)  # Open3D says True for a file it could not finish
    return path


def read_mesh_ply(path: Path) -> Mesh:
    """Read a triangle mesh (PLY/OBJ) into a :class:`Mesh`.

    Raises:
        InputError: missing, unreadable or without triangles.
    """
    import open3d as o3d

    if not Path(path).exists():
        raise InputError(f"{path}: no such mesh; run `sfm-face mesh WS` first")
    if Path(path).suffix.lower() == ".ply":
        check_ply(Path(path), fix="rerun `sfm-face mesh WS --overwrite`")
    m = o3d.io.read_triangle_mesh(str(path))
    if len(m.triangles) == 0:
        raise InputError(f"{path}: the mesh has no triangles; rerun `sfm-face mesh`")
    col = np.asarray(m.vertex_colors, np.float64).copy() if m.has_vertex_colors() else None
    return Mesh(vertices=np.asarray(m.vertices, np.float64).copy(), triangles=np.asarray(m.triangles, np.int64).copy(), colours=col)
