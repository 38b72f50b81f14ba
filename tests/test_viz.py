"""sfm_face.viz: exact answers on tiny synthetic inputs, and smoke tests on the demo workspace."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from sfm_face import viz
from sfm_face.errors import InputError
from sfm_face.workspace import Workspace


def make_demo_workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo workspace (sparse + evaluation) plus small stand-ins for the dense, mesh and texture
    outputs and a sync.json, made once per test session and shared by the viz, report and notebook tests."""
    root = tmp_path_factory.getbasetemp() / "viz_demo_ws"
    if (root / "texture" / "model.ply").exists():
        return root
    import dataclasses

    import open3d as o3d

    from sfm_face import demo
    from sfm_face.pipeline import Stage

    ws = Workspace(root)
    cfg = demo.DemoConfig()
    demo.run(ws, dataclasses.replace(cfg, pipeline=dataclasses.replace(cfg.pipeline, until=Stage.SPARSE)))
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
    o3d.io.write_point_cloud(str(root / "dense" / "points.ply"), pcd)
    ws.update_report("dense", {"seconds": 1.5, "points": 5000})
    ws.write_json(root / "sync.json", {"method": "audio", "warnings": ["phone3: low confidence 0.4; give --offsets"],
                                       "phones": {f"phone{k}": {"video": f"/x/phone{k}.mp4", "offset_s": 0.1 * k, "method": "audio",
                                                                "confidence": 3.0, "fps": 30.0} for k in range(1, 5)}})
    return root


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


def test_show_falls_back_to_png(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SFM_FACE_STATIC", "1")
    assert not viz.interactive_frontend()
    img = np.zeros((8, 8, 3), np.uint8)
    shown = viz.show(None, fallback=img)
    data = shown.data if hasattr(shown, "data") else shown
    assert data[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="nothing to display"):
        viz.show(None)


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
