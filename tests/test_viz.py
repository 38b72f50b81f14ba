"""sfm_face.viz: exact answers on tiny synthetic inputs, and smoke tests on the demo workspace."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sfm_face import viz
from sfm_face.errors import InputError
from sfm_face.viz.interactive import MAX_FIGURE_POINTS
from sfm_face.workspace import Workspace
from tests.conftest import demo_sparse_build, shared_build


def make_demo_workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo workspace (sparse + evaluation) plus small stand-ins for the dense, mesh and texture
    outputs and a sync.json, made once per test session and shared by the viz, report and notebook tests."""
    # sync.json: written last
    return shared_build(tmp_path_factory, "viz_demo_ws", lambda root: _build_demo_workspace(root, demo_sparse_build(tmp_path_factory) / "ws"),
                        "sync.json")


def _build_demo_workspace(root: Path, demo_ws: Path) -> None:
    """``demo_ws`` (`sfm-face demo --until sparse`'s workspace) copied to ``root``, and the stand-ins written into it."""
    import shutil

    import open3d as o3d

    from sfm_face.dense.ply import write_points_ply

    shutil.copytree(demo_ws, root, symlinks=True)
    ws = Workspace(root)
    scene = viz.load_sparse(ws.sparse_model_dir(0))
    assert scene is not None
    centre = scene.subject_centre()
    radius = 0.2 * float(np.linalg.norm(scene.centres_in_world - centre, axis=1).mean())
    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=30)
    sphere.translate(centre)
    sphere.compute_vertex_normals()
    (root / "mesh").mkdir(exist_ok=True)
    o3d.io.write_triangle_mesh(str(root / "mesh" / "poisson_d6.ply"), sphere)
    v = np.asarray(sphere.vertices)
    sphere.vertex_colors = o3d.utility.Vector3dVector(0.5 + 0.5 * (v - centre) / radius)
    (root / "texture").mkdir(exist_ok=True)
    o3d.io.write_triangle_mesh(str(root / "texture" / "model.ply"), sphere)
    pcd = sphere.sample_points_uniformly(5000)
    (root / "dense").mkdir(exist_ok=True)
    # the dense stage's format, with its confidence (5% contour patches at 0) and num_images fields
    rng = np.random.default_rng(0)
    confidence = np.where(rng.random(5000) < 0.05, 0.0, rng.uniform(0.3, 1.0, 5000))
    write_points_ply(root / "dense" / "points.ply", np.asarray(pcd.points), np.asarray(pcd.normals),
                     (np.asarray(pcd.colors) * 255).round().astype(np.uint8), confidence, rng.integers(2, 5, 5000))
    ws.update_report("dense", {"seconds": 1.5, "points": 5000})
    # the subject stage's box around the sphere (the region: grown by half its radius)
    ws.write_json(ws.subject_path, {"format_version": 1, "method": "box", "frame": "sparse/0",
                                    "box_in_world": {"min": (centre - radius).tolist(), "max": (centre + radius).tolist()},
                                    "region_in_world": {"min": (centre - 1.5 * radius).tolist(), "max": (centre + 1.5 * radius).tolist()}})
    ws.write_json(root / "sync.json", {"method": "audio", "warnings": ["phone3: low confidence 0.4; give --offsets"],
                                       "phones": {f"phone{k}": {"video": f"/x/phone{k}.mp4", "offset_s": 0.1 * k, "method": "audio",
                                                                "confidence": 3.0, "fps": 30.0} for k in range(1, 5)}})


@pytest.fixture(scope="session")
def demo_ws(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_demo_workspace(tmp_path_factory)


def test_look_at_puts_the_target_on_the_principal_point() -> None:
    cam = viz.look_at(np.array([0.0, 0.0, -5.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]), width=100, height=80)
    pc = cam.R @ np.zeros(3) + cam.t
    uv = cam.K @ pc / pc[2]
    np.testing.assert_allclose(uv[:2], [50, 40])
    np.testing.assert_allclose(cam.R @ cam.R.T, np.eye(3), atol=1e-12)
    # world up is image up (camera y points down)
    assert (cam.R @ np.array([0.0, 1.0, 0.0]))[1] < 0


def test_render_points_nearest_point_wins() -> None:
    cam = viz.look_at(np.array([0.0, 0.0, -5.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]), width=21, height=21)
    pts = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])  # same ray, the second is nearer
    img = viz.render_points(pts, np.array([[1.0, 0, 0], [0, 0, 1.0]]), cam, radius_px=0)
    assert tuple(img[10, 10]) == (0, 0, 255)
    assert tuple(img[0, 0]) == (255, 255, 255)
    with pytest.raises(InputError, match=r"shape \(3,\)"):
        viz.render_points(np.zeros(3), None, cam)


def test_render_mesh_hits_a_facing_triangle_with_its_colour() -> None:
    cam = viz.look_at(np.array([0.0, 0.0, -5.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]), width=41, height=41)
    v = np.array([[-1.0, -1, 0], [1, -1, 0], [0, 1.5, 0]])
    img = viz.render_mesh(v, np.array([[0, 1, 2]]), np.tile([0.0, 1.0, 0.0], (3, 1)), cam)
    centre = img[20, 20].astype(int)
    assert centre[1] == 255 and centre[0] == 0 and centre[2] == 0  # facing: full Lambert, pure green
    assert tuple(img[0, 0]) == (255, 255, 255)
    grey = viz.render_mesh(v, np.array([[0, 1, 2]]), None, cam)
    assert 150 < grey[20, 20].min() <= grey[20, 20].max() < 255  # uncoloured: light grey


def test_subject_centre_is_where_the_axes_meet() -> None:
    target = np.array([1.0, 2.0, 3.0])
    cams = [viz.look_at(target + 4 * np.array([np.sin(a), 0.0, np.cos(a)]), target, np.array([0.0, 1.0, 0.0])) for a in (-0.5, 0.0, 0.6)]
    scene = viz.SparseScene(names=["a", "b", "c"], cam_from_world_R=np.array([c.R for c in cams]), cam_from_world_t=np.array([c.t for c in cams]),
                            K=np.array([c.K for c in cams]), sizes=np.array([[480, 480]] * 3), points_in_world=np.zeros((0, 3)),
                            colours=np.zeros((0, 3), np.uint8), track_lengths=np.zeros(0, np.int64), observation_errors=np.zeros(0),
                            image_errors=np.zeros(3), image_observations=np.zeros(3, np.int64))
    np.testing.assert_allclose(scene.subject_centre(), target, atol=1e-9)
    np.testing.assert_allclose(scene.up_in_world, [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(scene.centres_in_world[1], target + [0, 0, 4], atol=1e-9)


def test_load_matches_builds_a_symmetric_matrix(tmp_path: Path) -> None:
    path = tmp_path / "matches.npz"
    Workspace.write_npz(path, names=np.array(["a.png", "b.png", "c.png"]), pairs=np.array([[0, 1], [0, 2]], np.int32),
                        inlier_offsets=np.array([0, 5, 7]), putative_offsets=np.array([0, 9, 20]), verified=np.array([True, False]))
    mm = viz.load_matches(path)
    assert mm is not None
    assert mm.inliers[0, 1] == mm.inliers[1, 0] == 5
    assert mm.inliers[0, 2] == 0 and mm.putative[2, 0] == 11  # unverified pair: no inliers shown
    assert viz.load_matches(tmp_path / "none.npz") is None
    assert viz.matches_figure(mm) is not None


def test_timing_and_table_figures(tmp_path: Path) -> None:
    fig = viz.timing_figure({"stages": {"features": {"seconds": 1.0}, "matching": {"seconds": 2.5}, "evaluate": {"x": 1}}})
    assert "3.5 s" in fig.axes[0].get_title()
    csv = tmp_path / "t.csv"
    csv.write_text("depth,backend,seconds,triangles\n6,open3d,0.5,1000\n8,open3d,1.5,9000\n6,pymeshlab,0.7,1100\n")
    table = viz.read_csv_table(csv)
    assert table["depth"] == [6.0, 8.0, 6.0]
    fig = viz.table_figure(table)
    assert [ax.get_title() for ax in fig.axes[:2]] == ["seconds", "triangles"]
    assert viz.figure_to_png(fig)[:8] == b"\x89PNG\r\n\x1a\n"


def test_show_falls_back_to_png_and_returns_none(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SFM_FACE_STATIC", "1")
    assert not viz.interactive_frontend()
    shown: list[object] = []
    monkeypatch.setattr("sfm_face.viz.interactive._display", shown.append)
    img = np.zeros((8, 8, 3), np.uint8)
    assert viz.show(None, fallback=img) is None  # a cell ending in show(...) must not display it again
    assert len(shown) == 1
    data = getattr(shown[0], "data", shown[0])
    assert data[:4] == b"\x89PNG"  # type: ignore[index]
    with pytest.raises(ValueError, match="nothing to display"):
        viz.show(None)


def _cloud(n: int = 6) -> viz.DenseCloud:
    pts = np.stack([np.arange(n, dtype=np.float64), np.zeros(n), np.zeros(n)], axis=1)
    return viz.DenseCloud(points_in_world=pts, colours=np.full((n, 3), 0.5), confidence=np.linspace(0.0, 1.0, n),
                          num_images=np.array([2, 3, 4, 2, 3, 4])[:n])


def test_filter_cloud_thresholds_and_box(tmp_path: Path) -> None:
    cloud = _cloud()  # confidence 0, .2, .4, .6, .8, 1; num_images 2 3 4 2 3 4; x = 0..5
    assert len(viz.filter_cloud(cloud)) == 6
    np.testing.assert_allclose(viz.filter_cloud(cloud, min_confidence=0.5).points_in_world[:, 0], [3, 4, 5])
    np.testing.assert_allclose(viz.filter_cloud(cloud, min_num_images=3).points_in_world[:, 0], [1, 2, 4, 5])
    both = viz.filter_cloud(cloud, min_confidence=0.5, min_num_images=3, box=(np.array([0, -1, -1]), np.array([4.5, 1, 1])))
    np.testing.assert_allclose(both.points_in_world[:, 0], [4])
    assert both.num_images.tolist() == [3] and both.colours.shape == (1, 3)  # type: ignore[union-attr]
    bare = viz.DenseCloud(points_in_world=cloud.points_in_world, colours=None)  # another tool's PLY: no fields
    assert len(viz.filter_cloud(bare, min_confidence=0.9, min_num_images=9)) == 6
    ws = Workspace(tmp_path)
    assert viz.subject_box(ws) is None
    ws.write_json(ws.subject_path, {"box_in_world": {"min": [0, 0, 0], "max": [1, 1, 1]}, "region_in_world": {"min": [-1, -1, -1], "max": [2, 2, 2]}})
    np.testing.assert_allclose(viz.subject_box(ws)[0], [-1, -1, -1])  # type: ignore[index]
    np.testing.assert_allclose(viz.subject_box(ws, region=False)[1], [1, 1, 1])  # type: ignore[index]
    fig = viz.cloud_fields_figure(cloud, kept=both)
    assert "1 of 6 kept" in fig.axes[0].get_title()


def test_figures_stay_small_for_large_clouds_and_meshes() -> None:
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=120)  # 28.8k triangles
    v = np.asarray(sphere.vertices)
    mesh = viz.TriMesh(vertices=v, triangles=np.asarray(sphere.triangles, np.int64), colours=0.5 + 0.5 * v)
    small = viz.display_mesh(mesh, 5000)
    assert 1000 < len(small.triangles) <= 5000 and small.colours is not None and len(small.colours) == len(small.vertices)
    assert small.vertices.min() > -1.01 and small.vertices.max() < 1.01
    assert viz.display_mesh(small, 5000) is small  # already small: unchanged
    if not viz.have_plotly():
        return
    rng = np.random.default_rng(0)
    cloud = viz.DenseCloud(points_in_world=rng.normal(size=(60000, 3)), colours=rng.random((60000, 3)))
    for fig in (viz.scene_figure(mesh=mesh), viz.scene_figure(cloud=cloud), viz.scene_figure(cloud=cloud, mesh=mesh)):
        assert len(fig.to_json()) < 1_000_000
    assert sum(len(t.x) for t in viz.scene_figure(cloud=cloud).data) == MAX_FIGURE_POINTS


def test_cloud_sliders_redraw(monkeypatch: pytest.MonkeyPatch) -> None:
    widgets = pytest.importorskip("ipywidgets")

    class Handle:
        def __init__(self, view: object) -> None:
            self.views = [view]

        def update(self, view: object) -> None:
            self.views.append(view)

    shown: list[object] = []
    handles: list[Handle] = []
    monkeypatch.setattr("sfm_face.viz.interactive._display", shown.append)
    monkeypatch.setattr("sfm_face.viz.interactive._display_handle", lambda v: handles.append(Handle(v)) or handles[-1])
    monkeypatch.setattr("sfm_face.viz.interactive._cloud_views", lambda cloud, kept, scene, title: (f"{len(kept)} kept", [len(kept), -len(kept)]))
    viz.cloud_sliders(_cloud(), min_num_images=3)
    assert len(shown) == 1 and isinstance(shown[0], widgets.VBox)
    assert [h.views for h in handles] == [[4], [-4]]  # drawn once, at the starting values
    shown[0].children[0].children[0].value = 0.5  # type: ignore[attr-defined]  # the confidence slider
    assert [h.views for h in handles] == [[4, 2], [-4, -2]]  # both figures updated in place
    assert shown[0].children[1].value == "2 kept"  # type: ignore[attr-defined]


def test_demo_workspace_figures(demo_ws: Path) -> None:
    ws = Workspace(demo_ws)
    art = viz.find_artifacts(ws)
    assert art.sparse and art.dense and art.mesh and art.textured and art.sync and art.keyframes is None
    scene = viz.load_sparse(art.sparse)
    assert scene is not None and len(scene.names) == 4
    mapping = ws.read_report()["stages"]["mapping"]
    # our per-observation errors reproduce COLMAP's mean reprojection error
    assert scene.observation_errors.mean() == pytest.approx(mapping["mean_reprojection_error_px"], rel=0.05)
    assert np.all(np.isfinite(scene.image_errors)) and scene.image_observations.sum() == len(scene.observation_errors)
    for fig in (viz.camera_layout_figure(scene), viz.reprojection_figure(scene),
                viz.thumbnails_figure(sorted(ws.images_dir.glob("*.png")))):
        assert len(viz.figure_to_png(fig)) > 5000
    pts, cols = viz.load_cloud(art.dense)  # type: ignore[misc]
    dense = viz.load_dense_cloud(art.dense)
    assert dense is not None and dense.confidence is not None and dense.num_images is not None
    np.testing.assert_allclose(dense.points_in_world, pts, atol=1e-6)
    assert set(dense.num_images.tolist()) == {2, 3, 4} and (dense.confidence == 0).any()
    assert len(viz.filter_cloud(dense, min_confidence=0.5)) < len(dense)
    assert len(viz.filter_cloud(dense, box=viz.subject_box(ws))) == len(dense)  # the region holds the whole sphere
    assert len(viz.figure_to_png(viz.cloud_fields_figure(dense, kept=viz.filter_cloud(dense, min_num_images=3), scene=scene))) > 5000
    for _, img in viz.cloud_renders(pts, cols, scene, size=160):
        assert img.shape == (160, 160, 3) and (img < 250).any(axis=2).mean() > 0.05  # the subject fills part of the frame
    mesh = viz.load_mesh(art.textured)
    assert mesh is not None and mesh.colours is not None
    renders = viz.mesh_renders(mesh, scene, size=160)
    assert len(renders) == 2 and all(len(np.unique(r.reshape(-1, 3), axis=0)) > 50 for _, r in renders)
    if viz.have_plotly():
        fig = viz.scene_figure(scene=scene, cloud=(pts, cols), mesh=mesh)
        assert {t.type for t in fig.data} == {"scatter3d", "mesh3d"}
        json.loads(fig.to_json())  # serialisable: what a notebook frontend receives
        cameras_only = viz.scene_figure(scene=scene, cloud=dense, sparse_points=False)
        assert not any(t.name.startswith("sparse") for t in cameras_only.data) and len(cameras_only.data) == 3
