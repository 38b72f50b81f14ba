"""Surface stage: Poisson on exact geometry, trimming, simplification, bad input, atomic outputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import sfm_face  # noqa: F401 - before pycolmap (zlib / PNG writer clash)
from sfm_face.errors import ConfigError, InputError
from sfm_face.surface import (
    MeshConfig,
    PoissonBackend,
    mesh_from_cloud,
    poisson,
    read_mesh_ply,
    simplify,
)
from sfm_face.surface import run as mesh_run
from sfm_face.surface.cloud import orient_towards
from sfm_face.workspace import Workspace


def sphere_cloud(n: int, *, seed: int = 0, radius: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return radius * d, d.copy()


def write_cloud(path: Path, points: np.ndarray, normals: np.ndarray | None) -> None:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals is not None:
        pcd.normals = o3d.utility.Vector3dVector(normals)
    path.parent.mkdir(parents=True, exist_ok=True)
    o3d.io.write_point_cloud(str(path), pcd)


def test_poisson_sphere_within_tolerance() -> None:
    pts, nrm = sphere_cloud(20_000)
    mesh, counts = mesh_from_cloud(pts, nrm, None, MeshConfig(octree_depth=7))
    r = np.linalg.norm(mesh.vertices, axis=1)
    # depth 7 over a 2.2-wide cube: cells of 0.017; the surface is within a fraction of a cell
    assert np.quantile(np.abs(r - 1.0), 0.9) < 0.005
    assert np.abs(r - 1.0).max() < 0.02
    assert len(mesh.triangles) > 5000
    assert counts["poisson_triangles"] >= len(mesh.triangles)
    # closed sphere: the trim must not have eaten more than the density quantile's share
    assert len(mesh.vertices) > 0.8 * counts["poisson_vertices"]


def test_pymeshlab_backend_sphere() -> None:
    pts, nrm = sphere_cloud(3_000, seed=1)
    mesh = poisson(pts, nrm, depth=5, backend=PoissonBackend.PYMESHLAB, threads=2)
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.quantile(np.abs(r - 1.0), 0.9) < 0.03


def test_trim_removes_unsupported_lid() -> None:
    pts, nrm = sphere_cloud(20_000, seed=2)
    keep = pts[:, 2] < 0.5  # an open cap: Poisson closes it, the trim must cut the lid away
    mesh, _ = mesh_from_cloud(pts[keep], nrm[keep], None, MeshConfig(octree_depth=7, max_distance_rel=0.02))
    assert mesh.vertices[:, 2].max() < 0.5 + 0.05
    assert np.quantile(np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1.0), 0.9) < 0.01


def test_simplify_to_target_faces() -> None:
    pts, nrm = sphere_cloud(10_000, seed=3)
    mesh = poisson(pts, nrm, depth=6)
    small = simplify(mesh, 1700)
    assert 1500 <= len(small.triangles) <= 1700
    assert np.abs(np.linalg.norm(small.vertices, axis=1) - 1.0).max() < 0.05


def test_orientation_towards_cameras() -> None:
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    towards = np.array([[0.0, 0.0, -2.0], [0.1, 0.0, 3.0]])
    out = orient_towards(n, towards)
    assert out[0, 2] == -1.0 and out[1, 2] == 1.0


def test_dense_normals_are_flipped_only_when_they_face_no_camera() -> None:
    """A sphere's cloud seen by 4 phones on a 90 degree arc (as the demo's rig): the true outward normals of its sides,
    which only an outer phone sees obliquely, face away from the mean direction to the phones; the rule of the sparse
    points flips them inside out, the dense cloud's rule keeps every normal that faces a phone and turns one that faces none."""
    import math

    from sfm_face.surface.cloud import CameraCentres, orient_to_face_a_camera

    pts, true = sphere_cloud(4000, seed=5)
    az = np.radians([-45.0, -15.0, 15.0, 45.0])
    centres = 6.0 * np.stack([np.sin(az), np.zeros(4), np.cos(az)], 1)
    cams = CameraCentres(centres=centres, axes=-centres / 6.0, half_frame_tan=math.tan(math.radians(20)))
    seen = np.any(np.einsum("ij,kj->ik", true, centres) - 1.0 > 0, axis=1)  # n . (c - p) > 0 for some phone (|p| = 1)
    assert 0.5 < seen.mean() < 0.9
    to_phones = sum((c - pts) / np.linalg.norm(c - pts, axis=1, keepdims=True) for c in centres)  # every phone frames the sphere
    old = orient_towards(true, to_phones)
    assert np.mean(np.einsum("ij,ij->i", old[seen], true[seen]) < 0) > 0.05  # the mean rule turns the sides inside out
    new = orient_to_face_a_camera(pts, true, cams)
    assert np.array_equal(new[seen], true[seen])
    inward = orient_to_face_a_camera(pts, -true, cams)  # the front cap's inward normals face no phone: turned out
    front = np.einsum("ij,j->i", pts, [0.0, 0.0, 1.0]) > 0.9
    assert front.sum() > 50 and np.array_equal(inward[front], true[front])


@pytest.mark.parametrize("depth", [0, 17, -3])
def test_depth_outside_range(depth: int) -> None:
    pts, nrm = sphere_cloud(1000)
    with pytest.raises(ConfigError, match="1..16"):
        poisson(pts, nrm, depth=depth)


def test_empty_tiny_and_normal_free_clouds() -> None:
    with pytest.raises(InputError, match="0 points"):
        poisson(np.zeros((0, 3)), np.zeros((0, 3)), depth=6)
    pts, nrm = sphere_cloud(10)
    with pytest.raises(InputError, match="at least"):
        poisson(pts, nrm, depth=6)
    pts, _ = sphere_cloud(1000)
    with pytest.raises(InputError, match="normals"):
        poisson(pts, np.zeros_like(pts), depth=6)
    with pytest.raises(InputError, match="normals"):
        poisson(pts, None, depth=6)  # type: ignore[arg-type]


def test_stage_failed_run_keeps_previous_mesh(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    dense = ws.root / "dense" / "points.ply"
    pts, nrm = sphere_cloud(8000, seed=4)
    write_cloud(dense, pts, nrm)
    cfg = MeshConfig(octree_depth=6)
    first = mesh_run(ws, cfg)
    out = first.path
    assert out.name == "poisson_d6.ply" and first.ran
    before = out.read_bytes()
    assert len(read_mesh_ply(out).triangles) > 1000
    assert first.figures["source"] == ws.read_report()["stages"]["mesh"]["source"] == "dense"
    # resumable: a rerun with the same config and input is skipped, and gives the recorded figures
    again = mesh_run(ws, cfg)
    assert again.path == out and not again.ran and again.figures["triangles"] == first.figures["triangles"] and out.read_bytes() == before
    write_cloud(dense, pts[:5], nrm[:5])
    with pytest.raises(InputError, match="points"):
        mesh_run(ws, cfg, overwrite=True)
    write_cloud(dense, pts, None)
    with pytest.raises(InputError, match="no normals"):
        mesh_run(ws, cfg, overwrite=True)
    assert out.read_bytes() == before
    assert not [p for p in out.parent.iterdir() if p.name.startswith(".")]


def test_stage_needs_a_workspace(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such workspace"):
        mesh_run(Workspace(tmp_path / "nope"), MeshConfig())
    ws = Workspace(tmp_path / "empty").create()
    with pytest.raises(InputError, match="sparse"):
        mesh_run(ws, MeshConfig())


def test_voxel_thin_averages_per_voxel_and_keeps_opposite_sides() -> None:
    from sfm_face.surface.poisson import thin_voxel_size, voxel_thin

    pts = np.array([[0.1, 0.1, 0.1], [0.3, 0.3, 0.3], [0.2, 0.2, 0.2], [1.5, 0.2, 0.2]])
    up, down = [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]
    nrm = np.array([up, up, down, up])
    col = np.array([[0.0, 0, 0], [1.0, 1, 1], [0.5, 0.5, 0.5], [0.2, 0.2, 0.2]])
    p, n, c = voxel_thin(pts, nrm, col, 1.0)
    assert len(p) == 3  # the two up-facing samples of voxel 0 merge; the down-facing one (other side) stays
    i = int(np.argmin(np.linalg.norm(p - [0.2, 0.2, 0.2], axis=1) + (n[:, 2] < 0)))
    assert np.allclose(p[i], [0.2, 0.2, 0.2]) and np.allclose(n[i], up) and np.allclose(c[i], 0.5)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    assert voxel_thin(pts, nrm, None, 0.0)[0] is pts
    assert thin_voxel_size(pts, depth=2, scale=1.0, cells=0.5) == pytest.approx(0.5 * 1.4 / 4)
    assert thin_voxel_size(pts, depth=2, scale=1.0, cells=0.0) == 0.0


def test_thinning_keeps_accuracy() -> None:
    pts, nrm = sphere_cloud(60_000, seed=5)
    mesh, counts = mesh_from_cloud(pts, nrm, None, MeshConfig(octree_depth=6, thin_voxel_cells=1.0))
    assert counts["thinned_points"] > 10_000
    assert np.quantile(np.abs(np.linalg.norm(mesh.vertices, axis=1) - 1.0), 0.9) < 0.01


def test_largest_components_drops_small_islands() -> None:
    from sfm_face.surface.poisson import largest_components

    big = poisson(*sphere_cloud(5_000, seed=6), depth=5)
    small = poisson(*(a * s for a, s in zip(sphere_cloud(2_000, seed=7), (0.2, 1.0), strict=True)), depth=3)
    merged = type(big)(vertices=np.vstack([big.vertices, small.vertices + 5.0]),
                       triangles=np.vstack([big.triangles, small.triangles + len(big.vertices)]))
    out = largest_components(merged, 0.5)
    assert len(out.triangles) == len(big.triangles) and out.vertices.max() < 2.0


def test_canonical_order_is_the_same_for_any_numbering_and_keeps_the_orientation() -> None:
    """The Poisson mesh comes out numbered in thread order: the canonical order of two numberings of one mesh is one
    array, and every triangle keeps its outward normal."""
    from sfm_face.surface.poisson import Mesh, canonical_order, poisson

    rng = np.random.default_rng(4)
    p = rng.normal(size=(3000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    mesh = poisson(p, p, depth=5)
    perm = rng.permutation(len(mesh.vertices))
    inv = np.empty_like(perm)
    inv[perm] = np.arange(len(perm))
    tri = inv[mesh.triangles][rng.permutation(len(mesh.triangles))]
    tri = np.roll(tri, 1, axis=1)  # another starting corner, same orientation
    shuffled = Mesh(vertices=mesh.vertices[perm], triangles=tri, densities=mesh.densities[perm])
    a, b = canonical_order(mesh), canonical_order(shuffled)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.triangles, b.triangles)
    v = a.vertices[a.triangles]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert (np.einsum("ij,ij->i", normal, v.mean(1)) > 0).mean() > 0.99  # outward on the unit sphere, as Poisson made it


def test_edge_manifold_faces_keeps_two_largest_per_edge() -> None:
    from sfm_face.surface.stage import edge_manifold_faces

    v = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -1, 0], [0.5, 0, 2], [0.5, 0, 0.1], [3, 3, 3]])
    # four faces on edge 0-1 (areas 0.5, 0.5, 1.0, 0.05), a repeat of face 0 turned over, a degenerate face
    t = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [1, 0, 5], [2, 1, 0], [6, 6, 2]])
    keep, removed = edge_manifold_faces(v, t)
    assert removed == {"degenerate": 1, "duplicate": 1, "non_manifold": 2}
    assert keep.tolist() == [True, False, True, False, False, False]  # face 4 is face 0's repeat; 1 and 3 the smallest
    keep2, removed2 = edge_manifold_faces(v, t[keep])
    assert keep2.all() and removed2 == {"degenerate": 0, "duplicate": 0, "non_manifold": 0}


def _upright_workspace(root: Path) -> tuple[Workspace, object]:
    """A workspace whose sparse model (4 phones on a 90 degree arc, raised 0.3 and looking down at a 0.3-radius sphere, in
    a +Y-up world) and dense cloud (the sphere's half they see) are seen through a random similarity, as SfM's frame is: (ws, colmap_from_world)."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    from sfm_face.geometry.camera import Camera
    from sfm_face.geometry.frame import Similarity
    from sfm_face.synthetic.camera import look_at, write_colmap_model

    colmap_from_world = Similarity(s=2.0, R=Rotation.random(random_state=7).as_matrix(), t=np.array([1.0, 2.0, -3.0]))
    world_from_colmap = colmap_from_world.inverse()
    ws = Workspace(root).create()
    cams, names = [], []
    for k, az in enumerate(np.radians([-45.0, -15.0, 15.0, 45.0])):
        T = look_at(np.array([1.5 * np.sin(az), 0.3, 1.5 * np.cos(az)]), np.zeros(3))  # cam_from_world
        R = T[:3, :3] @ world_from_colmap.R  # cam_from_colmap = cam_from_world world_from_colmap (scaled: t / s)
        t = (T[:3, :3] @ world_from_colmap.t + T[:3, 3]) * colmap_from_world.s
        K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        cams.append(Camera(K=K, R=R, t=t, width=640, height=480, name=f"phone{k + 1}.png"))
        names.append(f"phone{k + 1}.png")
    model = ws.sparse_model_dir(0)
    write_colmap_model(cams, names, model)
    pycolmap.Reconstruction(str(model)).write(str(model))  # binary, as the mapping stage writes it
    pts, nrm = sphere_cloud(6000, seed=8, radius=0.3)
    front = nrm[:, 2] > 0.0  # the half the phones see (the dense stage orients normals towards the cameras that see a point)
    pts, nrm = pts[front], nrm[front]
    write_cloud(ws.dense_points_path, colmap_from_world.apply(pts), colmap_from_world.apply_directions(nrm))
    c = colmap_from_world.apply(np.zeros(3))  # the subject stage's box: the sphere's, in COLMAP's frame
    ws.write_json(ws.subject_path, {"format_version": 1, "method": "box", "box_in_world": {"min": (c - 0.6).tolist(), "max": (c + 0.6).tolist()}})
    return ws, colmap_from_world


def test_mesh_stage_writes_the_upright_model_and_reruns_for_a_new_scale(tmp_path: Path) -> None:
    """The mesh comes out in the model frame (the sphere at the origin, the world's +Y up and +Z towards the phones),
    edge-manifold, with orientation.json; scale.json appearing or changing reruns the stage, in millimetres."""
    import open3d as o3d

    from sfm_face.geometry import frame

    ws, colmap_from_world = _upright_workspace(tmp_path / "ws")
    cfg = MeshConfig(octree_depth=6)
    first = mesh_run(ws, cfg)
    model_from_colmap = frame.load(ws)
    assert first.ran and model_from_colmap is not None and ws.orientation_path.exists()
    data = frame.read(ws)
    assert data is not None and data["up_from"] == "camera x axes" and data["units"] == "colmap"
    assert data["centre_from"] == "the subject's box (subject.json)" and data["floor"] is None
    model_from_world = model_from_colmap.compose(colmap_from_world)
    assert model_from_world.s == pytest.approx(2.0)
    assert np.allclose(model_from_world.R, np.eye(3), atol=1e-9)  # +Y up (the phones' level x axes), +Z towards them
    assert np.allclose(model_from_world.t, 0.0, atol=1e-9)  # the subject's centre at the origin
    mesh = read_mesh_ply(first.path)
    front = mesh.vertices[:, 2] > 0.35  # the cap the phones saw lies towards +Z (at its rim and behind it: Poisson's closing surface)
    assert front.sum() > 500 and np.quantile(np.abs(np.linalg.norm(mesh.vertices[front], axis=1) - 0.6), 0.9) < 0.01  # the
    # sphere (radius 0.3 x 2) centred at the origin
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.triangles.astype(np.int32)))
    assert m.is_edge_manifold(allow_boundary_edges=True)
    # back in COLMAP's frame (what the evaluation does) it lies on the input cloud
    back = model_from_colmap.inverse().apply(mesh.vertices)
    centre = colmap_from_world.apply(np.zeros(3))
    assert np.quantile(np.abs(np.linalg.norm(back[front] - centre, axis=1) - 0.6), 0.9) < 0.01
    assert first.figures["frame"]["up_from"] == "camera x axes" and not mesh_run(ws, cfg).ran  # current: skipped
    ws.write_json(ws.scale_path, {"mm_per_unit": 250.0, "source": "known:150", "uncertainty_rel": 0.01})
    scaled = mesh_run(ws, cfg)
    assert scaled.ran and frame.read(ws)["units"] == "mm"  # type: ignore[index]
    v_mm = read_mesh_ply(scaled.path).vertices
    np.testing.assert_allclose(v_mm, 250.0 * mesh.vertices, rtol=1e-9, atol=1e-9)  # the same mesh, 0.6 COLMAP units = 150 mm
    assert not mesh_run(ws, cfg).ran
    ws.write_json(ws.scale_path, {"mm_per_unit": 500.0, "source": "known:300", "uncertainty_rel": 0.01})
    assert mesh_run(ws, cfg).ran and frame.load(ws).s == 500.0  # type: ignore[union-attr]
    before = scaled.path.read_bytes()
    ws.scale_path.write_text('{"mm_per_unit": "a lot"}', encoding="utf-8")
    with pytest.raises(InputError, match="scale.json: .*mm_per_unit"):
        mesh_run(ws, cfg)
    assert scaled.path.read_bytes() == before and frame.load(ws).s == 500.0  # type: ignore[union-attr]  # the last good run's outputs


def test_fill_holes_closes_small_loops_outward_and_leaves_the_open_side() -> None:
    """A UV sphere with one vertex's faces removed (a small hole) and a cap cut off (the open side): the hole is closed
    by a fan whose normals point out and whose centre lies near the sphere; the cap's long loop stays open."""
    import open3d as o3d

    from sfm_face.surface.poisson import Mesh, fill_holes

    s = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=24)
    V, T = np.asarray(s.vertices, np.float64), np.asarray(s.triangles, np.int64)
    hole_vertex = int(np.argmin(np.linalg.norm(V - np.array([1.0, 0.0, 0.0]), axis=1)))
    drop = np.any(T == hole_vertex, axis=1) | np.all(V[T][:, :, 2] > 0.7, axis=1)
    mesh = Mesh(vertices=V, triangles=T[~drop])

    def boundary_edges(tri: np.ndarray) -> int:
        e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), 1)
        _, c = np.unique(e, axis=0, return_counts=True)
        return int((c == 1).sum())

    before = boundary_edges(mesh.triangles)
    ring = int(np.any(T == hole_vertex, axis=1).sum())  # the hole's loop: one edge per removed face
    out, added = fill_holes(mesh, 2 * ring)
    assert added == ring and len(out.vertices) == len(V) + 1
    assert boundary_edges(out.triangles) == before - ring > 2 * ring  # only the cap's loop is left open
    new = out.triangles[len(mesh.triangles):]
    p = out.vertices[new]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    assert np.all(np.einsum("ij,ij->i", n, p.mean(1)) > 0)  # outward, like the sphere's own faces
    assert abs(np.linalg.norm(out.vertices[-1]) - 1.0) < 0.02  # the fan's centre on the sphere (flat by under 2%)
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(out.vertices), o3d.utility.Vector3iVector(out.triangles.astype(np.int32)))
    assert m.is_edge_manifold()
    assert fill_holes(mesh, 0)[1] == 0 and fill_holes(mesh, ring - 1)[1] == 0  # off, and a loop longer than the limit



def test_fill_holes_closes_two_holes_that_touch_at_a_vertex() -> None:
    """A 10 x 10 grid of unit squares with two 2 x 2 holes that share one corner vertex (two fans of faces meet there: the
    density trimming leaves such pinches): each hole is walked on its own and closed by its own fan, at its own centre,
    facing the grid's way; the grid's outer border (36 edges) stays open. (The walk of before took the two holes for one
    figure-of-eight and closed neither: the demo's phone 1 looked through such a hole in the chin.)"""
    from sfm_face.surface.poisson import Mesh, fill_holes

    n = 11
    x, y = np.meshgrid(np.arange(n, dtype=np.float64), np.arange(n, dtype=np.float64))
    V = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    cells = [(i, j) for j in range(n - 1) for i in range(n - 1) if not ({i, j} <= {2, 3} or {i, j} <= {4, 5})]
    T = np.array([t for i, j in cells for t in ([j * n + i, j * n + i + 1, (j + 1) * n + i + 1],
                                                 [j * n + i, (j + 1) * n + i + 1, (j + 1) * n + i])], np.int64)
    out, added = fill_holes(Mesh(vertices=V, triangles=T), 20)
    assert added == 16 and len(out.vertices) == n * n + 2
    assert sorted(map(tuple, out.vertices[n * n:, :2].tolist())) == [(3.0, 3.0), (5.0, 5.0)]  # one fan per hole, at its centre
    new = out.vertices[out.triangles[len(T):]]
    assert np.all(np.cross(new[:, 1] - new[:, 0], new[:, 2] - new[:, 0])[:, 2] > 0)  # +z, like the grid's faces
    e = np.sort(np.concatenate([out.triangles[:, [0, 1]], out.triangles[:, [1, 2]], out.triangles[:, [2, 0]]]), 1)
    _, c = np.unique(e, axis=0, return_counts=True)
    assert (c == 1).sum() == 4 * (n - 1) and c.max() == 2  # only the outer border is open; every edge in at most 2 faces

def _sphere_views(radius: float, n: int = 4, arc_deg: float = 90.0, distance: float = 6.0) -> list:
    """``n`` 320x240 cameras on a horizontal arc (centred on +z) looking at the origin, each with the exact silhouette of
    the sphere of ``radius`` at the origin (the pixels whose ray passes within ``radius`` of it)."""
    import math

    from sfm_face.geometry.camera import Camera
    from sfm_face.surface.hull import silhouette
    from sfm_face.synthetic.camera import look_at

    w, h, f = 320, 240, 300.0
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    rays = np.stack([(u - w / 2) / f, (v - h / 2) / f, np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    out = []
    for k in range(n):
        az = math.radians(-arc_deg / 2 + k * arc_deg / max(n - 1, 1))
        m = look_at(distance * np.array([math.sin(az), 0.0, math.cos(az)]), np.zeros(3))
        cam = Camera(K=K, R=m[:3, :3], t=m[:3, 3], width=w, height=h, name=f"v{k}")
        # distance of the origin (at depth `distance` on the axis) from each pixel's ray, in the camera frame
        along = rays[..., 2] * distance
        miss = np.sqrt(np.maximum(distance**2 - along**2, 0.0))
        out.append(silhouette(cam, miss <= radius, np.zeros((0, 3)), margin_px=1.0))
    return out


def test_pull_into_hull_brings_a_bloated_rim_inside_the_silhouettes_and_drops_what_it_cannot() -> None:
    import open3d as o3d

    from sfm_face.surface import Mesh
    from sfm_face.surface.hull import outside_count, pull_into_hull

    sils = _sphere_views(1.0)
    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.08, resolution=40)  # 8% proud of the subject all round
    v, t = np.asarray(m.vertices), np.asarray(m.triangles, np.int64)
    spike = np.array([[1.6, 0.0, 0.2], [1.6, 0.05, 0.25], [1.6, -0.05, 0.25]])  # a flap 0.6 outside, beyond max_move
    mesh = Mesh(vertices=np.vstack([v, spike]), triangles=np.vstack([t, [[len(v), len(v) + 1, len(v) + 2]]]))
    before = outside_count(mesh.vertices, sils)
    assert (before[: len(v)] > 0).mean() > 0.3 and np.all(before[len(v):] > 0)  # the rims the phones see are outside
    out, counts = pull_into_hull(mesh, sils, max_move=0.2, steps=20, drop_rest=True)
    assert np.all(outside_count(out.vertices, sils) == 0)
    assert counts["hull_removed_vertices"] == 3 and len(out.triangles) == len(t), counts  # the flap went, the sphere kept every face
    r = np.linalg.norm(out.vertices, axis=1)
    moved = before[: len(v)] > 0
    # moved vertices end within a step and the 1 px margin (6 / 300 * 1 = 0.02 at the subject) of the true silhouette's cone
    assert np.all(r[moved] < 1.08 - 1e-9) and np.all(r[moved] > 0.98), (r[moved].min(), r[moved].max())
    assert np.allclose(r[~moved], 1.08)  # what no silhouette rules out (the side facing the phones) is left alone
    same, none = pull_into_hull(mesh, [], max_move=0.2, steps=20, drop_rest=True)
    assert same is mesh and none["hull_outside_vertices"] == 0


def test_seen_faces_and_the_unseen_trim() -> None:
    """The faces a view sees (inside its silhouette, first on its ray) are the sphere's front; the back no phone sees is
    trimmed at the unseen quantile, the seen surface only at the general one."""
    import open3d as o3d

    from sfm_face.surface import Mesh
    from sfm_face.surface.hull import seen_faces

    sils = _sphere_views(1.0)
    m = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=30)
    v, t = np.asarray(m.vertices), np.asarray(m.triangles, np.int64)
    seen = seen_faces(Mesh(vertices=v, triangles=t), sils, tolerance=1e-3)
    c = v[t].mean(1)
    facing = np.einsum("ij,kj->ik", c / np.linalg.norm(c, axis=1, keepdims=True), np.array([s.camera.centre for s in sils]))
    assert np.all(~seen[np.all(facing < 0.0, axis=1)])  # the far side of the sphere from every phone: no view sees it
    assert seen[np.any(facing > 1.5, axis=1)].mean() > 0.97 and 0.3 < seen.mean() < 0.7

    pts, nrm = sphere_cloud(3000, seed=1)
    cap = pts[:, 2] > -0.2  # the samples stop where the phones do: Poisson closes the back with little support
    cfg = MeshConfig(octree_depth=5, density_quantile=0.0, unseen_density_quantile=0.3, max_distance_rel=1.0, max_distance_spacings=100)
    full, _ = mesh_from_cloud(pts[cap], nrm[cap], None, cfg)
    front = lambda mesh: mesh.vertices[mesh.triangles].mean(1)[:, 2] > 0  # noqa: E731 - the views see z > 0 only
    out, counts = mesh_from_cloud(pts[cap], nrm[cap], None, cfg, seen=front)
    assert counts["trimmed_unseen_triangles"] > 0 and len(out.triangles) < len(full.triangles)
    assert np.sum(front(out)) == np.sum(front(full))  # the seen surface untouched
    assert np.all(out.vertices[out.triangles].mean(1)[:, 2] > -0.6)  # the closing of the unfilmed back (z down to -1) went


def test_footprint_adds_a_part_the_mask_missed_but_not_the_band_of_points_along_its_outline() -> None:
    """A dense cloud whose points stand a little proud of the subject all round (a shell 3% outside a unit sphere: a band
    ~1.6 px wide along the mask's outline) and that holds a horn the mask missed: the silhouette takes the horn, not the band."""
    from sfm_face.geometry.camera import Camera
    from sfm_face.surface.hull import silhouette
    from sfm_face.synthetic.camera import look_at

    w, h, f, dist = 320, 240, 300.0, 6.0
    m = look_at(np.array([0.0, 0.0, dist]), np.zeros(3))
    cam = Camera(K=np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1]]), R=m[:3, :3], t=m[:3, 3], width=w, height=h, name="v0")
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    r_px = np.hypot(u - w / 2, v - h / 2)
    mask = r_px <= f / np.sqrt(dist**2 - 1.0)  # the unit sphere's exact outline (50.7 px)
    rng = np.random.default_rng(0)
    shell, _ = sphere_cloud(40000, seed=2, radius=1.03)  # its outline at 52.3 px
    horn = rng.uniform([1.0, -0.1, -0.1], [1.5, 0.1, 0.1], (6000, 3))  # 25 px beyond the outline along one image axis, 10 px across
    sil = silhouette(cam, mask, np.vstack([shell, horn]), margin_px=0.0)
    uh, _ = cam.project(horn)
    beyond = sil.inside & ~mask
    in_horn = (np.abs(v - h / 2) <= 3.0) & (u > w / 2 + 54) & (u < uh[:, 0].max() - 3)  # the horn's core, past the band
    assert in_horn.sum() > 80 and sil.inside[in_horn].all()  # the part the mask missed stays
    band = (r_px > 50.9) & (r_px < 52.5) & (np.abs(v - h / 2) > 12)  # the outline's band away from the horn
    assert band.sum() > 300 and beyond[band].mean() < 0.02, beyond[band].mean()  # the points' own protrusion does not
    assert np.all(sil.inside[mask])
