"""`sfm-face fit WS --frames` (issue 20, part 2; docs/fit.md): per-instant dense clouds of a rig workspace and the fit
tracked through them, against the true motion of the deforming sample head.

The workspace is built small and exact: the sample head (64 x 96 grid) rendered by 4 phones at 3 instants of its
`--deform jaw,ears` motion (rest, fully open) at 640x360 (the per-instant clouds at half of it, level 1), the rig's poses written as sparse/0 in the rig
layout (GT cameras, the subject still: what a rig model holds up to a similarity), the subjects' silhouettes as masks and
the rest mesh as the workspace's mesh. The dense clouds, the fit and the tracking are the command's own.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from sfm_face.cli import app
from sfm_face.synthetic.deform import DeformConfig, DeformPart, deform_sample_head

runner = CliRunner()
TIMES = (0.0, 1.0)  # s: rest, fully open (period 2 s)
MOTION = DeformConfig(parts=(DeformPart.JAW, DeformPart.EARS))


def _decimated(vertices: np.ndarray, triangles: np.ndarray, faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    m.merge_close_vertices(1e-9)
    m.remove_unreferenced_vertices()
    dec = m.simplify_quadric_decimation(faces)
    return np.asarray(m.vertices), np.asarray(m.triangles, np.int64), np.asarray(dec.vertices), np.asarray(dec.triangles, np.int64)


def build_rig_workspace(root: Path, head_obj: Path, times: tuple[float, ...] = TIMES, size: tuple[int, int] = (640, 360)) -> Path:
    """A rig-layout workspace of the deforming head with exact cameras (module docstring); the subject frame is the mesh's."""
    import open3d as o3d
    import pycolmap

    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.mesh import DetailConfig
    from sfm_face.synthetic.render import RenderConfig, pixel_rays
    from sfm_face.synthetic.stills import prepare_subject

    setup = prepare_subject(head_obj, rig=PhoneRigConfig(num_phones=4, width=size[0], height=size[1]), render=RenderConfig(backdrop=False),
                            detail=DetailConfig(seed=0, min_texture_px=1024), subject_yaw_deg=None)
    pose = setup.world_from_subject_rest
    rec = pycolmap.Reconstruction()
    rng = np.random.default_rng(0)
    for k, cam in enumerate(setup.cameras):
        K = cam.K
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height, camera_id=k + 1,
                                                        params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))
    image_id = 0
    for i, t in enumerate(times):
        setup.scene.set_subject_vertices(deform_sample_head(setup.mesh.vertices, t, MOTION))
        setup.scene.set_pose(pose)
        for k, cam in enumerate(setup.cameras):
            name = f"phone{k + 1}/frame_{i + 1:04d}.png"
            img = setup.scene.render(cam, pose, rng=rng)
            (root / "images" / name).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "images" / name), img[:, :, ::-1])
            hit = np.isfinite(setup.scene.cast(pixel_rays(cam))["t_hit"]).reshape(cam.height, cam.width)
            (root / "masks" / name).parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "masks" / f"{name}.png"), hit.astype(np.uint8) * 255)
            cam_from_subject = np.eye(4)
            cam_from_subject[:3, :3], cam_from_subject[:3, 3] = cam.R, cam.t
            cam_from_subject = cam_from_subject @ pose
            image_id += 1
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=k + 1, image_id=image_id),
                                             pycolmap.Rigid3d(pycolmap.Rotation3d(cam_from_subject[:3, :3]), cam_from_subject[:3, 3]))
    setup.scene.set_subject_vertices(None)
    (root / "sparse" / "0").mkdir(parents=True)
    rec.write(str(root / "sparse" / "0"))
    (root / "keyframes.json").write_text(json.dumps({"keyframes": [{"name": f"frame_{i + 1:04d}.png", "instant_s": 10.0 + t}
                                                                   for i, t in enumerate(times)]}))
    (root / "mesh").mkdir()
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(setup.mesh.vertices), o3d.utility.Vector3iVector(setup.mesh.triangles))
    o3d.io.write_triangle_mesh(str(root / "mesh" / "poisson_d8.ply"), mesh)
    return root


@pytest.fixture(scope="module")
def head_obj(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sfm_face.synthetic.sample import SampleHeadConfig, make_sample_head

    return make_sample_head(tmp_path_factory.mktemp("frames_head"), SampleHeadConfig(n_lat=64, n_lon=96, texture_width=512))


@pytest.fixture(scope="module")
def rig_ws(tmp_path_factory: pytest.TempPathFactory, head_obj: Path) -> tuple[Path, np.ndarray, np.ndarray, float]:
    """The workspace, and the template's truth: its rest vertices (the decimated head), triangles, the head's diagonal."""
    from sfm_face.synthetic.mesh import load_mesh

    root = build_rig_workspace(tmp_path_factory.mktemp("frames_ws") / "ws", head_obj)
    mesh = load_mesh(head_obj)
    gv, _, tv, tf = _decimated(mesh.vertices, mesh.triangles, 1700)
    names = {k: int(np.argmin(np.linalg.norm(tv - mesh.vertices[i], axis=1)))
             for k, i in json.loads((head_obj.parent / "landmarks.json").read_text()).items()}
    from sfm_face.synthetic.deform import smooth_field

    moved = smooth_field(tv, amplitude=0.02, seed=0)  # a template whose true correspondence is known: tv
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in moved] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in tf]
    (root.parent / "template.obj").write_text("\n".join(lines) + "\n")
    (root.parent / "template.landmarks.json").write_text(json.dumps(names))
    (root.parent / "lm.json").write_text(json.dumps({k: tv[i].tolist() for k, i in names.items()}))
    return root, tv, tf, float(np.linalg.norm(gv.max(axis=0) - gv.min(axis=0)))


def _run(*args: str) -> tuple[int, str]:
    result = runner.invoke(app, list(args))
    return result.exit_code, result.output


def test_frames_track_the_jaw_one_topology_and_the_glb_loads(rig_ws: tuple[Path, np.ndarray, np.ndarray, float]) -> None:
    import pygltflib

    root, tv, tf, diag = rig_ws
    code, out = _run("fit", str(root), "--template", str(root.parent / "template.obj"), "--landmarks", str(root.parent / "lm.json"),
                     "--no-texture", "--frames")
    assert code == 0, out
    frames = sorted((root / "fit" / "frames").glob("frame_*.obj"))
    assert [p.name for p in frames] == ["frame_0001.obj", "frame_0002.obj"]
    errors, held = [], []
    fitted = np.array([ln.split()[1:4] for ln in (root / "fit" / "fitted.obj").read_text().splitlines() if ln.startswith("v ")], np.float64)
    for p, t in zip(frames, TIMES, strict=True):
        lines = p.read_text().splitlines()
        v = np.array([ln.split()[1:4] for ln in lines if ln.startswith("v ")], np.float64)
        f = np.array([ln.split()[1:4] for ln in lines if ln.startswith("f ")], np.int64) - 1
        assert np.array_equal(f, tf) and len(v) == len(tv)  # one topology: the template's
        truth = deform_sample_head(tv, t, MOTION)
        errors.append(np.percentile(np.linalg.norm(v - truth, axis=1), 90) / diag)
        held.append(np.percentile(np.linalg.norm(fitted - truth, axis=1), 90) / diag)  # the fit not tracked
    # measured (all vertices, the unseen back included): p90 0.56% at rest, 0.84% fully open (the jaw and the ears
    # move the truth by up to 7.5%), where the fit not tracked is 0.38% and 1.99% (frames.TRACK without the photometric
    # term: 0.58% and 1.38%; the tracking before frames.TRACK: 0.51% and 1.68%; docs/fit.md)
    assert errors[0] < 0.01 and errors[1] < 0.012, errors
    assert errors[1] < 0.6 * held[1], (errors, held)  # the motion followed (measured 0.42 of the fit held still)
    g = pygltflib.GLTF2().load(str(root / "fit" / "animation.glb"))
    prim = g.meshes[0].primitives[0]
    assert len(prim.targets) == len(TIMES) - 1  # a morph target per frame after the first
    times = g.accessors[g.animations[0].samplers[0].input]
    assert times.count == len(TIMES) and abs(times.max[0] - TIMES[-1]) < 1e-5  # keyframes.json's instants, from the first
    doc = json.loads((root / "fit" / "frames" / "frames.json").read_text())
    assert list(doc["frames"]) == ["frame_0001.png", "frame_0002.png"] and not doc["left_out"]
    report = json.loads((root / "report.json").read_text())["stages"]
    assert report["instants"]["clouds"] == 2 and report["frames"]["frames"] == 2
    # a rerun is up to date: nothing redone, the files as they were
    before = (root / "fit" / "animation.glb").read_bytes()
    code, out = _run("fit", str(root), "--template", str(root.parent / "template.obj"), "--landmarks", str(root.parent / "lm.json"),
                     "--no-texture", "--frames")
    assert code == 0 and "up to date" in out, out
    assert (root / "fit" / "animation.glb").read_bytes() == before


def test_tracking_follows_the_turning_parts_better_than_before(rig_ws: tuple[Path, np.ndarray, np.ndarray, float],
                                                              tmp_path: Path) -> None:
    """The tracking of now (``frames.TRACK``: a stiff, wide, as-rigid-as-possible refinement first, the sliding term only
    where the fit already lies on the cloud; the photometric term, ``FramesConfig.photo``) against the tracking before it
    (``frames.TRACK_BEFORE``, no photometric term) and against ``frames.TRACK`` without the photometric term, on copies of
    the workspace: the vertices the jaw and the ears move end nearer the truth, the others no further."""
    import shutil

    from sfm_face.fit.frames import TRACK_BEFORE, FramesConfig, run_frames
    from sfm_face.fit.photo import PhotoConfig
    from sfm_face.workspace import Workspace

    root, tv, _, diag = rig_ws
    if not (root / "fit" / "frames" / "frames.json").exists():
        pytest.skip("needs the command's run above")
    shutil.copytree(root, tmp_path / "ws", symlinks=True)
    ws = Workspace(tmp_path / "ws")
    shutil.copytree(root, tmp_path / "geometry", symlinks=True)
    geometry = Workspace(tmp_path / "geometry")
    with ws.lock():  # the tracking before: one refinement, no photometric term
        run_frames(ws, FramesConfig(track=TRACK_BEFORE, photo=PhotoConfig(weight=0.0)))
    with geometry.lock():  # frames.TRACK without the photometric term
        run_frames(geometry, FramesConfig(photo=PhotoConfig(weight=0.0)))

    def vertices(path: Path) -> np.ndarray:
        return np.array([ln.split()[1:4] for ln in path.read_text().splitlines() if ln.startswith("v ")], np.float64)

    truth = deform_sample_head(tv, TIMES[1], MOTION)
    moving = np.linalg.norm(truth - tv, axis=1) > 0.01 * diag
    now, before, geo = (np.linalg.norm(vertices(p) - truth, axis=1) / diag for p in
                        (root / "fit" / "frames" / "frame_0002.obj", ws.fit_frames_dir / "frame_0002.obj", geometry.fit_frames_dir / "frame_0002.obj"))
    p90 = {k: (np.percentile(e[moving], 90), np.percentile(e[~moving], 90)) for k, e in (("now", now), ("before", before), ("geometry", geo))}
    # measured (rest -> fully open in one step, p90 on the moving / the other vertices): now 2.28% / 0.63%, frames.TRACK without
    # the photometric term 3.74% / 0.83%, before 7.07% / 0.88%
    assert p90["now"][0] < 0.5 * p90["before"][0] and p90["now"][1] < p90["before"][1] + 0.002, p90
    assert p90["geometry"][0] < 0.85 * p90["before"][0], p90  # the springs, the coarse pass and the held sliding
    assert p90["now"][0] < 0.8 * p90["geometry"][0] and p90["now"][1] < p90["geometry"][1] + 0.002, p90  # the pictures: the jaw along the surface


def test_instant_clouds_stay_inside_the_given_masks(rig_ws: tuple[Path, np.ndarray, np.ndarray, float]) -> None:
    """Masks that were given (here the silhouettes; the videos' motion masks in `sfm-face run`) are taken as they are, as
    the dense stage takes them: no protrusion pass beyond them. A point of the subject projects inside its silhouette in
    every phone, so a cloud point outside a grown mask is one the masks said is not the subject."""
    import pycolmap

    from sfm_face.dense.config import DenseConfig
    from sfm_face.dense.ply import read_points_ply

    root = rig_ws[0]
    if not (root / "dense" / "instants").is_dir():
        pytest.skip("needs the command's run above")
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * DenseConfig().mask_margin_px + 5,) * 2)  # the stage's margin + 2 px
    for ply in sorted((root / "dense" / "instants").glob("*.ply")):
        pts = read_points_ply(ply)
        xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
        outside = np.zeros(len(xyz), bool)
        for im in rec.images.values():
            if not im.name.endswith(f"/{ply.stem}.png"):
                continue
            mask = cv2.dilate(cv2.imread(str(root / "masks" / f"{im.name}.png"), cv2.IMREAD_GRAYSCALE), grow) > 0
            cam_from_world = im.cam_from_world().matrix()
            in_cam = xyz @ cam_from_world[:, :3].T + cam_from_world[:, 3]
            fx_fy_cx_cy = np.asarray(rec.cameras[im.camera_id].params)  # PINHOLE, COLMAP's pixels
            uv = in_cam[:, :2] / in_cam[:, 2:] * fx_fy_cx_cy[[0, 1]] + fx_fy_cx_cy[[2, 3]]
            u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
            inside = (u >= 0) & (v >= 0) & (u < mask.shape[1]) & (v < mask.shape[0])
            outside |= ~inside
            outside[inside] |= ~mask[v[inside], u[inside]]
        # measured: 0.15% and 0.40% of the 2 clouds' points; 8.9% with the protrusion pass (up to 30 px beyond the masks)
        assert outside.mean() < 0.01, (ply.name, outside.mean())


def test_an_interrupted_cloud_run_resumes(rig_ws: tuple[Path, np.ndarray, np.ndarray, float], tmp_path: Path) -> None:
    """The instants whose cloud was written are kept; a lost one is made again, the same as before."""
    import shutil

    from sfm_face.fit.frames import FramesConfig, run_clouds
    from sfm_face.workspace import Workspace

    root = rig_ws[0]
    if not (root / "dense" / "instants").is_dir():
        pytest.skip("needs the command's run above")
    shutil.copytree(root, tmp_path / "ws", symlinks=True)
    ws = Workspace(tmp_path / "ws")
    lost = ws.instant_cloud_path("frame_0002.png")
    kept = ws.instant_cloud_path("frame_0001.png").read_bytes()
    truth = lost.read_bytes()
    lost.unlink()  # as if killed while the second instant was made
    ws.invalidate_stage("instants")
    res = run_clouds(ws, FramesConfig())
    assert res.figures["instants"]["frame_0001.png"]["reused"] and not res.figures["instants"]["frame_0002.png"]["reused"]
    assert ws.instant_cloud_path("frame_0001.png").read_bytes() == kept and lost.read_bytes() == truth  # the same outputs


def test_frames_of_a_workspace_that_is_not_rig_mode(rig_ws: tuple[Path, np.ndarray, np.ndarray, float], tmp_path: Path) -> None:
    """Photos (images outside phone folders) or one instant: one line, exit != 0, nothing written or lost."""
    import pycolmap

    root = rig_ws[0]
    ws = tmp_path / "static"
    (ws / "sparse" / "0").mkdir(parents=True)
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    one = pycolmap.Reconstruction()
    for cam in rec.cameras.values():
        one.add_camera_with_trivial_rig(cam)
    for im in rec.images.values():
        if im.name.endswith("frame_0001.png"):  # one instant only: a static-mode model of the rig layout
            one.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id), im.cam_from_world())
    one.write(str(ws / "sparse" / "0"))
    (ws / "fit").mkdir()
    (ws / "fit" / "fitted.obj").write_text("v 0 0 0\n")
    def files() -> list[str]:  # the lock and the log a command leaves aside
        return sorted(p.relative_to(ws).as_posix() for p in ws.rglob("*") if p.is_file() and not p.name.startswith(".") and "logs" not in p.parts)

    before = files()
    code, out = _run("fit", str(ws), "--no-texture", "--frames")
    assert code != 0 and "Traceback" not in out and "error:" in out, out
    flat = out.replace("\n", "")
    assert "--frames needs a rig-mode workspace" in flat and "1 instant(s)" in flat and "--mode rig" in flat, out
    after = files()
    assert after == before and (ws / "fit" / "fitted.obj").read_text() == "v 0 0 0\n"  # nothing written, nothing lost


def test_flow_targets_follow_the_jaw_along_the_surface(rig_ws: tuple[Path, np.ndarray, np.ndarray, float]) -> None:
    """The image correspondences (sfm_face.fit.flow): the template's true rest vertices carried by each phone's optical flow
    from the rest images to the open ones and triangulated land nearer their true open places than the nearest points of the
    open instant's cloud (what the tracking matches without them), on the vertices the jaw and the ears move."""
    import pycolmap

    from sfm_face.dense.ply import read_points_ply
    from sfm_face.fit.flow import FlowConfig, flow_targets
    from sfm_face.fit.frames import rig_instants
    from sfm_face.fit.nonrigid import vertex_normals
    from sfm_face.workspace import Workspace

    root, tv, tf, diag = rig_ws
    cloud = root / "dense" / "instants" / "frame_0002.ply"
    if not cloud.exists():
        pytest.skip("needs the command's run above")
    rec = pycolmap.Reconstruction(str(root / "sparse" / "0"))
    ids = rig_instants(Workspace(root), rec)
    tris = tf if np.median(np.einsum("ij,ij->i", vertex_normals(tv, tf), tv - tv.mean(axis=0))) > 0 else tf[:, [0, 2, 1]]
    idx, targets, fig = flow_targets(root / "images", rec, ids["frame_0001.png"], ids["frame_0002.png"], tv, tris, FlowConfig(weight=1.0))[:3]
    truth = deform_sample_head(tv, TIMES[1], MOTION)
    moving = np.linalg.norm(truth[idx] - tv[idx], axis=1) > 0.01 * diag
    assert fig["phones"] == 4 and moving.sum() >= 10, (fig, moving.sum())
    flow_err = np.linalg.norm(targets - truth[idx], axis=1)[moving] / diag
    pts = read_points_ply(cloud)
    from scipy.spatial import cKDTree

    xyz = np.stack([pts["x"], pts["y"], pts["z"]], axis=1).astype(np.float64)
    nearest_err = np.linalg.norm(xyz[cKDTree(xyz).query(tv[idx][moving])[1]] - truth[idx][moving], axis=1) / diag
    # measured: 247 targets, 23 of them on vertices that move more than 1% of the diagonal (one step from rest to fully
    # open): there the flow targets lie 0.40% (median; p90 1.08%) from the truth, the cloud's nearest points 1.92% (p90 2.27%)
    assert np.median(flow_err) < 0.01 and np.median(flow_err) < 0.6 * np.median(nearest_err), (np.median(flow_err), np.median(nearest_err))


def test_frames_with_the_flow_on(rig_ws: tuple[Path, np.ndarray, np.ndarray, float], tmp_path: Path) -> None:
    """The tracking with the image correspondences on (FramesConfig.flow.weight 1) on a copy of the workspace: the open
    instant gets flow targets, and the vertices the motion moves end nearer the truth than the tracking without them
    (both the tracking before ``frames.TRACK``, with which the flow was measured; with it the flow gains less, docs/fit.md)."""
    import shutil

    from sfm_face.fit.flow import FlowConfig
    from sfm_face.fit.frames import TRACK_BEFORE, FramesConfig, run_frames
    from sfm_face.fit.photo import PhotoConfig
    from sfm_face.workspace import Workspace

    root, tv, _, diag = rig_ws
    if not (root / "fit" / "frames" / "frames.json").exists():
        pytest.skip("needs the command's run above")
    shutil.copytree(root, tmp_path / "ws", symlinks=True)
    shutil.copytree(root, tmp_path / "without", symlinks=True)
    ws, without = Workspace(tmp_path / "ws"), Workspace(tmp_path / "without")
    with ws.lock():  # the tracking before (one refinement): the one the flow was measured with (docs/fit.md)
        run_frames(ws, FramesConfig(track=TRACK_BEFORE, flow=FlowConfig(weight=1.0), photo=PhotoConfig(weight=0.0)))
    with without.lock():
        run_frames(without, FramesConfig(track=TRACK_BEFORE, photo=PhotoConfig(weight=0.0)))
    doc = json.loads((ws.fit_frames_dir / "frames.json").read_text())
    assert "flow" not in doc["frames"]["frame_0001.png"] and doc["frames"]["frame_0002.png"]["flow"]["targets"] > 100, doc["frames"]

    def vertices(path: Path) -> np.ndarray:
        return np.array([ln.split()[1:4] for ln in path.read_text().splitlines() if ln.startswith("v ")], np.float64)

    truth = deform_sample_head(tv, TIMES[1], MOTION)
    moving = np.linalg.norm(truth - tv, axis=1) > 0.01 * diag
    on, off, held = (np.linalg.norm(vertices(p) - truth, axis=1) / diag for p in
                     (ws.fit_frames_dir / "frame_0002.obj", without.fit_frames_dir / "frame_0002.obj", ws.fitted_mesh_path))
    # measured: on the vertices moving more than 1%, p90 4.43% with the flow, 7.07% without; over all vertices 1.81% with
    # it, 1.64% without (the flow holds back the parts that move less than it sees: docs/fit.md), the fit held still 1.99%
    assert np.percentile(on[moving], 90) < 0.8 * np.percentile(off[moving], 90), (np.percentile(on[moving], 90), np.percentile(off[moving], 90))
    assert np.percentile(on, 90) < np.percentile(held, 90) + 0.002, (np.percentile(on, 90), np.percentile(held, 90))
