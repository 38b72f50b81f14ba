"""Metric scale (issue 16, part 3): `--scale board:|distance:|known:`, WS/scale.json, `sfm-face measure`, `synth --board`.

The truth: a ChArUco board rendered beside the procedural head (`synth --board`, 4 phones, 640x360, stills), the
capture reconstructed by the sparse stage; the true millimetres per COLMAP unit are the scale of the similarity
from the estimated camera centres to the ground-truth ones (Umeyama) times the scene's mm per unit (1000: the head
is in metres). Measured (this capture, seed 0): board 0.17% off (bound 0.5%; its per-view spread 0.11%), phone
distance 0.0003% (bound 1%), two board corners picked as pixels in two images 0.09% (bound 0.5%); rendered corners
within 0.11 px RMS of their GT projections in the three views that face the board. The board's focal length in rig
mode (scale.calibrate) is checked on a rig model built here (4 phones, the board's corners projected through the true
focal length with 0.1 px noise): a focal length 1.5% long comes back within 0.16%, and rotations 0.15 deg off are
turned back under the prior (0.26%; held, 1.5%). The videos themselves are too slow for the suite:
scripts/bench_scale.py --rows videos (docs/scale.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from sfm_face import scale, sparse
from sfm_face.cli import app
from sfm_face.config import SparseConfig
from sfm_face.errors import ConfigError, InputError
from sfm_face.evaluate.poses import poses_from_reconstruction, read_gt_poses
from sfm_face.geometry.camera import Camera
from sfm_face.geometry.transforms import umeyama
from sfm_face.measure import MeasureConfig, landmark_distances, measure_mesh, read_landmarks
from sfm_face.measure import run as measure
from sfm_face.scale.board import Detection
from sfm_face.scale.calibrate import rig_board_focal
from sfm_face.scale.sources import phone_distance, read_points, resolve_phone
from sfm_face.scale.spec import ScaleKind, parse_board, parse_scale
from sfm_face.scale.triangulate import normalised_points, triangulate, triangulate_robust
from sfm_face.synthetic.board import BoardConfig
from sfm_face.synthetic.camera import PhoneRigConfig
from sfm_face.synthetic.mesh import load_mesh
from sfm_face.synthetic.sample import make_sample_head
from sfm_face.synthetic.stills import StillsConfig, render_stills
from sfm_face.workspace import Workspace

BOARD = "charuco,5,7,45,34,DICT_4X4_50"  # 20-26 px squares at 640x360: 4x4 markers have bits of 3 px
runner = CliRunner()


@pytest.fixture(scope="module")
def head(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sample_head(tmp_path_factory.mktemp("scale_head"))


@pytest.fixture(scope="module")
def board_capture(head: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = StillsConfig(rig=PhoneRigConfig(num_phones=4, width=640, height=360, height_jitter=0.05), board=BoardConfig(spec=parse_board(BOARD)),
                       num_surface_samples=2000)
    return render_stills(head, tmp_path_factory.mktemp("scale_capture"), cfg)


@pytest.fixture(scope="module")
def board_ws(board_capture: Path, tmp_path_factory: pytest.TempPathFactory) -> Workspace:
    ws = Workspace(tmp_path_factory.mktemp("scale_ws"))
    sparse.run(board_capture / "images", ws, SparseConfig())
    return ws


def _truth(ws: Workspace, capture: Path) -> tuple[float, dict[str, Camera], dict[str, Camera]]:
    """True mm per unit of sparse/0, and the estimated and GT cameras by image name."""
    est = poses_from_reconstruction(ws.read_sparse_model())
    gt = read_gt_poses(capture / "gt")
    names = sorted(est)
    s, _, _ = umeyama(np.array([est[n].centre for n in names]), np.array([gt[n].centre for n in names]))
    return s * json.loads((capture / "gt" / "board.json").read_text())["mm_per_unit"], est, gt


# -- parsing ----------------------------------------------------------------------------------------------------
def test_scale_values_parse_to_their_canonical_source() -> None:
    assert parse_scale("board:charuco,5,7,30,22").source == "board:charuco,5,7,30,22,DICT_5X5_100"
    assert parse_scale("board:charuco,5,7,30,22,4x4_50").source == "board:charuco,5,7,30,22,DICT_4X4_50"
    d = parse_scale(" distance:phone1, phone3 ,1200.5")
    assert (d.kind, d.a, d.b, d.mm) == (ScaleKind.DISTANCE, "phone1", "phone3", 1200.5)
    assert parse_scale("known:85").mm == 85.0
    assert parse_scale("none").kind is ScaleKind.NONE
    b = parse_board("charuco,5,7,30,22").board()
    assert len(b.getChessboardCorners()) == 24 and b.getSquareLength() == 30.0


@pytest.mark.parametrize("value, words", [
    ("board:charuco,5,7,30", "SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM"),
    ("board:charuco,5,7,22,30", "smaller than SQUARE_MM"),
    ("board:charuco,2,7,30,22", "3 or more"),
    ("board:charuco,5,7,30,22,DICT_9X9_1", "not an OpenCV ArUco dictionary"),
    ("board:charuco,12,12,30,22,DICT_4X4_50", "needs 72 markers"),
    ("board:checker,5,7,30,22", "board:charuco"),
    ("distance:phone1,phone1,100", "the same phone"),
    ("distance:phone1,100", "distance:A,B,MM"),
    ("distance:phone1,phone2,-3", "positive length"),
    ("known:abc", "not a number"),
    ("meters:3", "unknown kind"),
    ("board", "give board:"),
])
def test_malformed_scale_values_are_one_config_error(value: str, words: str) -> None:
    with pytest.raises(ConfigError, match=None) as err:
        parse_scale(value)
    assert words in str(err.value), str(err.value)


# -- triangulation (exact on noise-free observations) ------------------------------------------------------------
def test_triangulation_recovers_points_through_distortion() -> None:
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (30, 3))
    cams = []
    for k, az in enumerate(np.radians([-40.0, -10.0, 25.0])):
        c = np.array([3 * np.sin(az), 0.2 * k, 3 * np.cos(az)])
        z = -c / np.linalg.norm(c)
        x = np.cross(z, [0.0, 1.0, 0.0])
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(Camera(K=np.array([[600.0, 0, 320.5], [0, 600.0, 240.2], [0, 0, 1]]), R=R, t=-R @ c, width=640, height=480,
                           dist=np.array([-0.08, 0.02, 0.001, -0.0015, 0.0])))
    point = np.repeat(np.arange(30), 3)
    cam = np.tile(np.arange(3), 30)
    px = np.concatenate([cams[c].project(X[p:p + 1])[0] for p, c in zip(point, cam, strict=True)])
    xy = np.concatenate([normalised_points(cams[c], px[i:i + 1]) for i, c in enumerate(cam)])
    assert np.abs(triangulate(cams, point, cam, xy, 30) - X).max() < 1e-9
    bad = xy.copy()
    bad[0] += 0.05  # one observation 30 px off: dropped, its point kept from the other two
    Xr, kept = triangulate_robust(cams, point, cam, bad, 30, max_error_px=2.0)
    assert not kept[0] and kept[1:].all() and np.abs(Xr - X).max() < 1e-9


# -- the rendered board -------------------------------------------------------------------------------------------
def test_rendered_board_corners_are_where_the_ground_truth_puts_them(board_capture: Path) -> None:
    gt = json.loads((board_capture / "gt" / "board.json").read_text())
    assert gt["seen_by"] == ["phone1", "phone2", "phone3", "phone4"]
    cams = read_gt_poses(board_capture / "gt")
    spec = parse_board(BOARD)
    det = cv2.aruco.CharucoDetector(spec.board())
    X = np.asarray(gt["corners_in_world"])
    errors = []
    for name in ("phone1.png", "phone2.png", "phone3.png"):
        img = cv2.imread(str(board_capture / "images" / name), cv2.IMREAD_GRAYSCALE)
        corners, ids, _, _ = det.detectBoard(img)
        uv, _ = cams[name].project(X[ids.ravel()])
        errors.append(corners.reshape(-1, 2) + 0.5 - uv)  # OpenCV -> COLMAP pixels
    rms = float(np.sqrt(np.mean(np.concatenate(errors) ** 2) * 2))
    assert rms < 0.2, rms  # measured 0.11 px (supersampled board pixels; phone4, at 60 degrees, 0.30 px)


# -- the three sources against the truth ------------------------------------------------------------------------
def test_board_scale_within_half_a_percent(board_ws: Workspace, board_capture: Path) -> None:
    result = scale.run(board_ws, scale.ScaleConfig(spec=parse_scale(f"board:{BOARD}")), overwrite=True)
    assert result is not None and result.ran
    truth, _, _ = _truth(board_ws, board_capture)
    doc = json.loads(board_ws.scale_path.read_text())
    assert doc["source"] == f"board:{BOARD}" and doc["method"] == "board" and doc["frame"] == "sparse/0"
    assert abs(doc["mm_per_unit"] / truth - 1) < 0.005, (doc["mm_per_unit"], truth)  # measured 0.17%
    assert len(doc["details"]["seen_by"]) == 4 and len(doc["details"]["views"]) == 4
    assert 0 < doc["uncertainty_rel"] < 0.01, doc["uncertainty_rel"]  # the per-view spread: measured 0.11%
    again = scale.run(board_ws, scale.ScaleConfig(spec=parse_scale(f"board:{BOARD}")))
    assert again is not None and not again.ran  # current: not redone
    kept = scale.run(board_ws, scale.ScaleConfig())  # no spec: the recorded one, still current
    assert kept is not None and not kept.ran and kept.figures["mm_per_unit"] == doc["mm_per_unit"]


def test_board_scale_on_stills_keeps_the_mapped_cameras(board_ws: Workspace) -> None:
    # the board fixes the focal length only in rig mode: photos keep the mapping's cameras, sparse/0 is not rewritten
    before = board_ws.digest(board_ws.sparse_model_dir(0))
    scale.run(board_ws, scale.ScaleConfig(spec=parse_scale(f"board:{BOARD}")), overwrite=True)
    focal = json.loads(board_ws.scale_path.read_text())["details"]["focal"]
    assert not focal["applied"] and "not a rig" in focal["why"]
    assert board_ws.digest(board_ws.sparse_model_dir(0)) == before


def _rig_board_model(focal_model: float, phones: tuple[float, ...], mm_per_unit: float, noise_px: float, turn_deg: float = 0.0
                     ) -> tuple[pycolmap.Reconstruction, list[Detection], float]:
    """A rig model of phones at ``phones`` degrees around a board beside the subject they look at (true focal 554.26 px,
    640x360), the model's cameras
    at ``focal_model``, its layout true in units of ``mm_per_unit`` mm; the board's corners as the phones see them
    through the true focal length, with Gaussian noise; the model's phones but the first turned by ``turn_deg`` in the rig
    (a mapping's rotation error); returns the model, the detections and the true focal length."""
    f_true, w, h = 554.26, 640, 360
    board = parse_board(BOARD)
    obj = np.asarray(board.board().getChessboardCorners(), np.float64).reshape(-1, 3)
    X = (obj - obj.mean(0)) / mm_per_unit  # the board in the model's frame and unit, facing -z
    subject = np.array([280.0, 0.0, 0.0]) / mm_per_unit  # what the phones look at: the board stands beside it
    rng = np.random.default_rng(3)
    rec = pycolmap.Reconstruction()
    poses = []
    for k, a in enumerate(np.radians(phones)):
        centre = np.array([np.sin(a), 0.15 * (k % 2), -np.cos(a)]) * (800.0 + 150.0 * k) / mm_per_unit
        z = subject - centre
        z /= np.linalg.norm(z)
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        poses.append((R, -R @ centre))
        rec.add_camera(pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[focal_model, w / 2, h / 2, 0.0], camera_id=k + 1))
    rig = pycolmap.Rig(rig_id=1)
    R1, t1 = poses[0]
    for k, (R, t) in enumerate(poses):  # sensor_from_rig = cam_k_from_world o world_from_cam_1
        sid = rec.cameras[k + 1].sensor_id
        if k == 0:
            rig.add_ref_sensor(sid)
        else:
            axis = rng.normal(size=3)
            turn = cv2.Rodrigues(np.radians(turn_deg) * axis / np.linalg.norm(axis))[0]  # the mapping's error
            rig.add_sensor(sid, pycolmap.Rigid3d(pycolmap.Rotation3d(turn @ R @ R1.T), turn @ (t - R @ R1.T @ t1)))
    rec.add_rig(rig)
    frame = pycolmap.Frame(frame_id=1, rig_id=1)
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R1), t1)
    images, detections = [], []
    for k, (R, t) in enumerate(poses):
        name = f"phone{k + 1}/frame_0000.png"
        im = pycolmap.Image(name=name, camera_id=k + 1, image_id=k + 1)
        im.frame_id = 1
        frame.add_data_id(im.data_id)
        images.append(im)
        Xc = X @ R.T + t
        uv = f_true * Xc[:, :2] / Xc[:, 2:3] + [w / 2, h / 2]
        detections.append(Detection(name=name, ids=np.arange(len(obj)), pixels=uv + rng.normal(0.0, noise_px, uv.shape)))
    rec.add_frame(frame)
    for im in images:
        rec.add_image(im)
    return rec, detections, f_true


def test_rig_board_focal_recovers_the_focal_length_and_scale() -> None:
    # the model's focal length 1.5% long, its layout true: the board's corners (0.1 px noise) seen by 4 phones fix both
    rec, dets, f_true = _rig_board_model(554.26 * 1.015, (-40.0, -12.0, 15.0, 45.0), 250.0, 0.1)
    board = parse_board(BOARD)
    fit = rig_board_focal(dets, rec, board, 250.0 * 1.05, min_corners=6)
    assert fit is not None and len(fit.focal) == 1 and fit.focal[0].phones == 4 and fit.focal[0].views == 4
    f = fit.focal[0]
    assert abs(f.focal_px / f_true - 1) < 0.003, f  # measured +0.157% (its sd 0.17%)
    assert abs(fit.mm_per_unit / 250.0 - 1) < 0.003, fit.mm_per_unit  # measured +0.101% (started 5% off)
    assert 0 < f.sigma_px < 0.005 * f.focal_px and 0.8 < fit.rms_weighted < 1.25  # residuals at the corners' noise: 0.94
    # the mapping's rotations 0.15 deg off: held, they pull the focal length 1.5% off; free under the prior, 0.26%
    rec, dets, f_true = _rig_board_model(554.26 * 1.015, (-40.0, -12.0, 15.0, 45.0), 250.0, 0.1, turn_deg=0.15)
    free = rig_board_focal(dets, rec, board, 250.0, min_corners=6)
    held = rig_board_focal(dets, rec, board, 250.0, min_corners=6, rotation_sigma_deg=0.0)
    assert free is not None and held is not None
    assert abs(free.focal[0].focal_px / f_true - 1) < 0.005, free.focal[0]  # measured -0.264%
    assert abs(held.focal[0].focal_px / f_true - 1) > 0.01, held.focal[0]  # measured -1.52%
    assert all(0.1 < v < 0.5 for v in free.rotation_moved_deg.values()) and not held.rotation_moved_deg
    # one phone sees the board at one angle only: no fit
    assert rig_board_focal(dets[:1], rec, board, 250.0, min_corners=6) is None


def test_distance_between_phones_within_one_percent(board_ws: Workspace, board_capture: Path) -> None:
    truth, _, gt = _truth(board_ws, board_capture)
    mm = float(np.linalg.norm(gt["phone1.png"].centre - gt["phone4.png"].centre)) * 1000.0
    result = scale.run(board_ws, scale.ScaleConfig(spec=parse_scale(f"distance:phone1,phone4.png,{mm:.3f}")))
    assert result is not None
    assert abs(result.figures["mm_per_unit"] / truth - 1) < 0.01, (result.figures, truth)  # measured 0.0003%


def test_known_points_picked_as_pixels(board_ws: Workspace, board_capture: Path, tmp_path: Path) -> None:
    truth, _, gt = _truth(board_ws, board_capture)
    board = json.loads((board_capture / "gt" / "board.json").read_text())
    X, mm = np.asarray(board["corners_in_world"]), np.asarray(board["corners_mm"])
    a, b = 0, len(X) - 1  # opposite corners of the board
    points = {name: {im: gt[im].project(X[i:i + 1])[0][0].round(1).tolist() for im in ("phone1.png", "phone2.png")}
              for name, i in (("top_left", a), ("bottom_right", b))}
    path = tmp_path / "points.json"
    path.write_text(json.dumps(points))
    length = float(np.linalg.norm(mm[a] - mm[b]))
    result = scale.run(board_ws, scale.ScaleConfig(spec=parse_scale(f"known:{length}"), points=str(path)))
    assert result is not None
    assert abs(result.figures["mm_per_unit"] / truth - 1) < 0.005, (result.figures, truth)  # measured 0.09%
    assert 0 < result.figures["uncertainty_rel"] < 0.02
    gone = scale.run(board_ws, scale.ScaleConfig(spec=parse_scale("none")))
    assert gone is not None and gone.figures["removed"] and not board_ws.scale_path.exists()
    assert scale.run(board_ws, scale.ScaleConfig()) is None  # nothing asked, nothing recorded: unscaled


# -- bad input: one line, the fix, a non-zero exit -------------------------------------------------------------
def _cli(*args: str) -> tuple[int, str]:
    result = runner.invoke(app, list(args))
    return result.exit_code, result.output.replace("\n", "")


def test_bad_scale_inputs_are_one_line_errors(board_ws: Workspace, tmp_path: Path) -> None:
    ws = str(board_ws.root)
    code, out = _cli("scale", ws, "board:charuco,5,7,45,34,DICT_6X6_250")  # the print is 4x4: no marker decodes
    assert code == InputError.exit_code and "must be seen by 2 or more" in out and "Traceback" not in out, out
    code, out = _cli("scale", ws, "board:charuco,5,7")
    assert code == ConfigError.exit_code and "SQUARES_X,SQUARES_Y,SQUARE_MM,MARKER_MM" in out, out
    code, out = _cli("scale", ws, "distance:phone1,phone9,1000")
    assert code == InputError.exit_code and "'phone9'" in out and "phone4" in out, out
    code, out = _cli("scale", ws, "known:100")
    assert code == ConfigError.exit_code and "--scale-points" in out, out
    code, out = _cli("run", str(tmp_path / "none"), "-o", str(tmp_path / "ws"), "--scale", "distance:a,b")
    assert code == ConfigError.exit_code and "distance:A,B,MM" in out and not (tmp_path / "ws").exists(), out  # before any stage
    code, out = _cli("synth", "mesh.obj", "-o", str(tmp_path / "cap"), "--board", "charuco,5,7,30")
    assert code == ConfigError.exit_code and "--board" in out and not (tmp_path / "cap").exists(), out  # before rendering
    bad = tmp_path / "one.json"
    bad.write_text(json.dumps({"a": [0, 0, 0]}))
    with pytest.raises(InputError, match="two entries"):
        read_points(bad)


def test_phones_resolve_by_name_stem_or_folder_and_rig_instants_pair_up() -> None:
    names = [f"phone{p}/frame_{i:04d}.png" for p in (1, 2) for i in range(3)] + ["extra.jpg"]
    assert resolve_phone("phone2", names, spec="s") == [f"phone2/frame_{i:04d}.png" for i in range(3)]
    assert resolve_phone("extra", names, spec="s") == ["extra.jpg"]
    assert resolve_phone("phone1/frame_0002", names, spec="s") == ["phone1/frame_0002.png"]
    with pytest.raises(InputError, match="stem of 2 images"):
        resolve_phone("frame_0001", names, spec="s")
    # a rig 0.8 units wide moving through the subject's frame: one distance per instant, the same every time
    rng = np.random.default_rng(1)
    centres = {}
    for i in range(3):
        o = rng.normal(size=3)
        d = rng.normal(size=3)
        centres[f"phone1/frame_{i:04d}.png"] = o
        centres[f"phone2/frame_{i:04d}.png"] = o + 0.8 * d / np.linalg.norm(d)
    units, spread, how = phone_distance(resolve_phone("phone1", names, spec="s"), resolve_phone("phone2", names, spec="s"), centres,
                                        spec="s", a="phone1", b="phone2")
    assert how["how"] == "per instant" and abs(units - 0.8) < 1e-12 and spread < 1e-12
    with pytest.raises(InputError, match="is not registered"):
        phone_distance(["extra.jpg"], ["phone1/frame_0000.png"], centres, spec="s", a="extra", b="phone1/frame_0000")


# -- measure ---------------------------------------------------------------------------------------------------------
def _landmarks(head: Path) -> dict[str, list[float]]:
    v = load_mesh(head).vertices
    return {k: v[i].tolist() for k, i in json.loads((head.parent / "landmarks.json").read_text()).items()}


def test_measure_reads_units_from_the_workspace(head: Path, tmp_path: Path) -> None:
    import open3d as o3d

    ws = Workspace(tmp_path / "ws").create()
    mesh = o3d.io.read_triangle_mesh(str(head))  # metres, closed; Open3D splits its vertices at the UV seams
    v = np.asarray(mesh.vertices)
    ws.mesh_dir.mkdir()
    o3d.io.write_triangle_mesh(str(ws.mesh_path(6)), mesh)
    marks = _landmarks(head)
    (tmp_path / "marks.json").write_text(json.dumps({"points": marks, "pairs": [["eye_left", "eye_right"], ["muzzle_tip", "forehead"]]}))
    lm = str(tmp_path / "marks.json")
    unscaled = measure(ws, MeasureConfig(landmarks=lm))
    assert unscaled["unit"] == "model unit" and unscaled["frame"] == "colmap" and any("no scale" in w for w in unscaled["warnings"])
    # before the model frame: the mesh in sparse/0's frame and unit, scale.json gives mm (1000 per metre)
    ws.write_json(ws.scale_path, {"format_version": 1, "mm_per_unit": 1000.0, "source": "known:100", "uncertainty_rel": 0.0})
    fig = measure(ws, MeasureConfig(landmarks=lm))
    size = (v.max(0) - v.min(0)) * 1000
    assert np.allclose(fig["box_size"], size, rtol=1e-12) and fig["unit"] == "mm"
    assert fig["watertight"] and fig["components"] == 1
    assert fig["area"] == pytest.approx(mesh.get_surface_area() * 1e4, rel=1e-9)  # m^2 -> cm^2
    assert 18_000 < fig["volume"] < 19_500  # 18,745 cm^3 (Open3D's get_volume of the welded mesh agrees to 1e-12, in 20 s)
    eyes = np.linalg.norm(np.subtract(marks["eye_left"], marks["eye_right"])) * 1000
    assert fig["landmarks"][0] == {"a": "eye_left", "b": "eye_right", "distance": pytest.approx(eyes, rel=1e-12)}
    # the model frame (orientation.json as the mesh stage writes it): the mesh already in mm
    s, R = 1000.0, np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    mesh_mm = o3d.geometry.TriangleMesh(mesh)
    mesh_mm.vertices = o3d.utility.Vector3dVector(s * v @ R.T)
    o3d.io.write_triangle_mesh(str(ws.mesh_path(6)), mesh_mm)
    scale_doc = ws.read_json(ws.scale_path)
    ws.write_json(ws.orientation_path, {"format_version": 1, "s": s, "R": R.tolist(), "t": [0.0, 0.0, 0.0], "units": "mm", "scale": scale_doc})
    mm_marks = {k: (s * np.asarray(p) @ R.T).tolist() for k, p in marks.items()}
    (tmp_path / "marks_mm.json").write_text(json.dumps(mm_marks))
    fig2 = measure(ws, MeasureConfig(landmarks=str(tmp_path / "marks_mm.json")))
    assert fig2["frame"] == "model" and fig2["scale"]["mm_per_unit"] == 1.0 and not fig2["warnings"]
    assert np.allclose(sorted(fig2["box_size"]), sorted(size), rtol=1e-9) and fig2["volume"] == pytest.approx(fig["volume"], rel=1e-9)
    assert len(fig2["landmarks"]) == len(marks) * (len(marks) - 1) // 2  # no pairs given: every pair
    # a frame made before the scale (units colmap, s = 1): scale.json's mm_per_unit applies, with a warning
    o3d.io.write_triangle_mesh(str(ws.mesh_path(6)), mesh)
    ws.write_json(ws.orientation_path, {"format_version": 1, "s": 1.0, "R": np.eye(3).tolist(), "t": [0, 0, 0], "units": "colmap", "scale": None})
    fig3 = measure(ws, MeasureConfig())
    assert np.allclose(fig3["box_size"], size, rtol=1e-12) and any("before scale.json" in w for w in fig3["warnings"])


def test_measure_open_meshes_have_no_volume_and_landmarks_are_checked(tmp_path: Path) -> None:
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(20.0, 30.0, 40.0)  # mm
    fig = measure_mesh(np.asarray(box.vertices), np.asarray(box.triangles), mm_per_unit=1.0)
    assert fig["box_size"] == [20.0, 30.0, 40.0] and fig["area"] == pytest.approx(52.0) and fig["volume"] == pytest.approx(24.0)
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    closed = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    fig = measure_mesh(v, closed, mm_per_unit=10.0)
    assert fig["watertight"] and fig["volume"] == pytest.approx(1000 / 6 / 1000)  # a 10 mm corner tetrahedron, cm^3
    fig = measure_mesh(v, closed[:3], mm_per_unit=10.0)
    assert not fig["watertight"] and fig["boundary_edges"] == 3 and fig["volume"] is None
    flipped = closed.copy()
    flipped[0] = flipped[0, ::-1]
    assert measure_mesh(v, flipped, mm_per_unit=None)["misoriented_edges"] == 3
    assert landmark_distances({"a": np.zeros(3), "b": np.array([3.0, 4.0, 0.0])}, [("a", "b")], mm_per_unit=2.0)[0]["distance"] == 10.0
    path = tmp_path / "l.json"
    path.write_text(json.dumps({"points": {"a": [0, 0, 0], "b": [1, 1, 1]}, "pairs": [["a", "c"]]}))
    with pytest.raises(InputError, match="'c', which is not a landmark"):
        read_landmarks(path)
    path.write_text(json.dumps({"a": [0, 0]}))
    with pytest.raises(InputError, match="give \\[x, y, z\\]"):
        read_landmarks(path)


def test_measure_command_prints_millimetres(head: Path, tmp_path: Path) -> None:
    import open3d as o3d

    ws = Workspace(tmp_path / "ws").create()
    ws.mesh_dir.mkdir()
    o3d.io.write_triangle_mesh(str(ws.mesh_path(6)), o3d.io.read_triangle_mesh(str(head)))
    ws.write_json(ws.scale_path, {"format_version": 1, "mm_per_unit": 1000.0, "source": "known:100", "uncertainty_rel": 0.001})
    code, out = _cli("measure", str(ws.root), "-o", str(tmp_path / "m.json"))
    assert code == 0, out
    assert "470.5 x 490.0 x 437.0 mm" in out and "cm^3 (watertight)" in out, out
    assert json.loads((tmp_path / "m.json").read_text())["scale"]["source"] == "known:100"
    code, out = _cli("measure", str(tmp_path / "nowhere"))
    assert code == InputError.exit_code and "no such workspace" in out, out
