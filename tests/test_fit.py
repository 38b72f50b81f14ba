"""`sfm-face fit` (issue 20, docs/fit.md): the RBF morph exact at the landmarks, the energy decreasing, the vertex
error against a known correspondence, the stage through the CLI and its bad inputs; the deforming sample head.

Measured (scripts/bench_fit.py, seeds 0 1 2, GT scan with 0.1% noise, 1700-face template moved by a 2% RMS
smooth field): sample head p90 vertex error 0.46-0.68% of the diagonal, Spot 0.37-0.45%; accuracy90 0.09-0.10%.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from sfm_face.cli import app
from sfm_face.errors import ConfigError, InputError
from sfm_face.fit.nonrigid import NonrigidConfig, refine, vertex_normals
from sfm_face.fit.rbf import Kernel, fit_rbf
from sfm_face.fit.stage import distance_to_surface, fit_mesh
from sfm_face.fit.template import Template, check_manifold
from sfm_face.synthetic.deform import (
    DeformConfig,
    DeformPart,
    deform_sample_head,
    parse_deform,
    smooth_field,
)
from tests.test_viz import make_demo_workspace

runner = CliRunner()


@pytest.fixture(scope="session")
def demo_ws(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shared demo workspace of tests/test_viz.py (sparse model; a sphere stands in for the mesh)."""
    return make_demo_workspace(tmp_path_factory)


@pytest.fixture(scope="module")
def head_obj(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The sample head on a 64 x 96 grid (12k triangles): head.obj, landmarks.json."""
    from sfm_face.synthetic.sample import SampleHeadConfig, make_sample_head

    return make_sample_head(tmp_path_factory.mktemp("fit_head"), SampleHeadConfig(n_lat=64, n_lon=96, texture_width=256))


@pytest.fixture(scope="module")
def head(head_obj: Path) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
    """The sample head's vertices (m), triangles, landmarks."""
    from sfm_face.synthetic.mesh import load_mesh

    mesh = load_mesh(head_obj)
    return mesh.vertices, mesh.triangles, json.loads((head_obj.parent / "landmarks.json").read_text())


@pytest.fixture(scope="module")
def fit_ws(tmp_path_factory: pytest.TempPathFactory, head: tuple[np.ndarray, np.ndarray, dict[str, int]]) -> Path:
    """A workspace whose mesh is the sample head in mm (no sparse model: fits run with --no-texture)."""
    import open3d as o3d

    v, f, lm = head
    root = tmp_path_factory.mktemp("fit_ws")
    (root / "mesh").mkdir()
    o3d.io.write_triangle_mesh(str(root / "mesh" / "poisson_d8.ply"),
                               o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v * 1000), o3d.utility.Vector3iVector(f)))
    (root / "lm.json").write_text(json.dumps({k: (v[i] * 1000).tolist() for k, i in lm.items()}))
    return root


def _run(*args: str) -> tuple[int, str]:
    result = runner.invoke(app, list(args))
    return result.exit_code, result.output


def _clean_error(code: int, out: str, *fragments: str) -> None:
    assert code != 0
    assert "Traceback" not in out and "error:" in out, out
    flat = out.replace("\n", "")
    for frag in fragments:
        assert frag in flat, out


def test_rbf_exact_at_landmarks_and_affine() -> None:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(12, 3))
    q = p + 0.1 * rng.normal(size=(12, 3))
    for kernel in Kernel:
        m = fit_rbf(p, q, kernel=kernel)
        assert np.abs(m.apply(p) - q).max() < 1e-9  # exact interpolation (measured ~1e-14)
    # a similarity of the landmarks is carried exactly everywhere (the affine part), no radial bending
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    m = fit_rbf(p, 1.3 * p @ R.T + [1, 2, 3])
    x = rng.normal(size=(50, 3))
    assert np.abs(m.apply(x) - (1.3 * x @ R.T + [1, 2, 3])).max() < 1e-9
    with pytest.raises(InputError, match="at least 4"):
        fit_rbf(p[:3], q[:3])
    flat = p.copy()
    flat[:, 2] = 0
    with pytest.raises(InputError, match="one plane"):
        fit_rbf(flat, q)


def _sphere_case() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import open3d as o3d

    scan = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
    tpl = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=12)
    sv, sf = np.asarray(scan.vertices), np.asarray(scan.triangles, np.int64)
    tv, tf = np.asarray(tpl.vertices), np.asarray(tpl.triangles, np.int64)
    start = tv * [1.15, 0.9, 1.05]  # an ellipsoid round the unit sphere
    lm = np.array([0, 1, 5, 40, 77])
    return start, tf, sv, sf, lm, tv[lm]


def test_energy_decreases() -> None:
    """A coarse ellipsoid refined onto a fine unit sphere (no morph first, so the springs hold part of it back)."""
    start, tf, sv, sf, lm, lp = _sphere_case()
    sn = vertex_normals(sv, sf)
    before = np.percentile(np.abs(np.linalg.norm(start, axis=1) - 1.0), 90)  # 0.114
    # point to point (plane = 0): every step provably lowers E (measured 0.180 -> 0.107 in 14 steps)
    r = refine(start, tf, sv, sn, lm, lp, NonrigidConfig(plane=0.0, iterations=15, tolerance=0.0))
    assert np.all(np.diff(r.energies) <= 1e-12 * r.energies[0]), r.energies
    assert r.energies[-1] < 0.8 * r.energies[0]
    assert np.percentile(np.abs(np.linalg.norm(r.vertices, axis=1) - 1.0), 90) < 0.5 * before  # measured 0.024
    # the default weights (point to plane too): lower at the end (0.284 -> 0.108 in 12 steps), closer to the sphere
    r = refine(start, tf, sv, sn, lm, lp, NonrigidConfig())
    assert np.all(np.diff(r.energies) <= 1e-6 * r.energies[0]), r.energies
    assert r.energies[-1] < 0.7 * r.energies[0] and r.converged
    assert np.percentile(np.abs(np.linalg.norm(r.vertices, axis=1) - 1.0), 90) < 0.3 * before  # measured 0.011
    with pytest.raises(ConfigError, match="--iterations"):
        NonrigidConfig(iterations=-1)


def test_rotation_springs_let_a_part_turn() -> None:
    """As-rigid-as-possible springs (``NonrigidConfig.rotations``, tracking's turning ears and jaw): an ellipsoid turned by
    20 degrees is followed where springs on the displacement resist the turn; point to point, every step still lowers E."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from sfm_face.fit.nonrigid import _Problem

    axes = np.array([1.6, 1.0, 0.6])
    scan = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=40)
    tpl = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=12)
    tv, tf = np.asarray(tpl.vertices) * axes, np.asarray(tpl.triangles, np.int64)
    turn = Rotation.from_euler("z", 20, degrees=True).as_matrix()
    sv, sf = np.asarray(scan.vertices) * axes @ turn.T, np.asarray(scan.triangles, np.int64)
    truth, diag = tv @ turn.T, float(np.linalg.norm(sv.max(axis=0) - sv.min(axis=0)))
    none = (np.zeros(0, np.int64), np.zeros((0, 3)))
    cfg = NonrigidConfig(spring=10.0, slide=0.0, reject=0.5, coverage=0.5, iterations=40)
    p90 = {rot: np.percentile(np.linalg.norm(refine(tv, tf, sv, vertex_normals(sv, sf), *none, dataclasses.replace(cfg, rotations=rot)).vertices
                                             - truth, axis=1), 90) / diag for rot in (False, True)}
    # measured: 12.5% of the diagonal at the start; 11.8% with springs on the displacement, 6.5% as rigid as possible
    assert p90[True] < 0.7 * p90[False], p90
    r = refine(tv, tf, sv, vertex_normals(sv, sf), *none, dataclasses.replace(cfg, rotations=True, plane=0.0, point=1.0, iterations=8,
                                                                            tolerance=0.0))
    assert np.all(np.diff(r.energies) <= 1e-9 * r.energies[0]), r.energies
    prob = _Problem(tv, tf, sv, vertex_normals(sv, sf), *none, dataclasses.replace(cfg, rotations=True))
    prob.correspond(truth)  # the local step on the turned template: every vertex's rotation is the turn, the springs at rest
    assert np.abs(prob.rot - turn).max() < 1e-9 and np.abs(truth[prob.edges[:, 0]] - truth[prob.edges[:, 1]] - prob._rest_edges()).max() < 1e-9


def test_hold_weights_free_only_what_moved() -> None:
    """``TrackConfig.hold``: the sliding term weighs 1 where the rest shape lies on the instant's cloud, 0 where the cloud
    moved away from it (here half the shape shifted by 12% of its diagonal)."""
    import open3d as o3d

    from sfm_face.fit.track import hold_weights

    tpl = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=20)
    tv, tf = np.asarray(tpl.vertices) * [1.6, 1.0, 0.6], np.asarray(tpl.triangles, np.int64)
    diag = float(np.linalg.norm(tv.max(axis=0) - tv.min(axis=0)))
    cloud = np.concatenate([tv[tv[:, 0] > 0], tv[tv[:, 0] < 0] + [0.0, 0.0, 0.5]])
    w = hold_weights(tv, tf, cloud, 0.01 * diag)
    assert w.shape == (len(tv),) and np.all((w >= 0) & (w <= 1))
    assert np.all(w[tv[:, 0] > 0.8] == 1.0) and np.all(w[tv[:, 0] < -0.8] == 0.0), (w[tv[:, 0] > 0.8].min(), w[tv[:, 0] < -0.8].max())
    with pytest.raises(InputError, match="slide_weights"):
        refine(tv, tf, tv, vertex_normals(tv, tf), np.zeros(0, np.int64), np.zeros((0, 3)), NonrigidConfig(), slide_weights=-w)


def test_outward_tracking_starts_each_instant_from_its_neighbour_nearer_the_first() -> None:
    """``TrackConfig.order`` "outward": the instant the start lies on best is tracked first, then forward to the last and
    backward to the first instant, each refined from the fit of its neighbour nearer that one (the ``photo`` callback is
    handed that fit); a second sweep (``passes``) refines each again in the same order; "forward" is the order before."""
    import open3d as o3d

    from sfm_face.fit.track import TrackConfig, nearest_instant, track_clouds, tracking_order

    assert tracking_order(5, "outward", 3) == [(3, None), (4, 3), (2, 3), (1, 2), (0, 1)]
    assert tracking_order(3, "forward", 2) == [(0, None), (1, 0), (2, 1)]
    with pytest.raises(ConfigError, match="order"):
        TrackConfig(order="sideways")
    with pytest.raises(InputError, match="to track first"):
        tracking_order(3, "outward", 3)
    tpl = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=8)
    tv, tf = np.asarray(tpl.vertices) * [1.6, 1.0, 0.6], np.asarray(tpl.triangles, np.int64)
    diag = float(np.linalg.norm(tv.max(axis=0) - tv.min(axis=0)))
    clouds = [(tv + [0.0, 0.0, s * diag], vertex_normals(tv, tf)) for s in (0.02, 0.01, 0.005, 0.0, 0.005)]
    assert nearest_instant(tv, clouds) == 3
    for order, passes, sequence in (("outward", 1, [3, 4, 2, 1, 0]), ("outward", 2, [3, 4, 2, 1, 0] * 2), ("forward", 1, [0, 1, 2, 3, 4])):
        calls: list[tuple[int, np.ndarray]] = []

        def spy(k: int, which: str, prev: np.ndarray, calls: list[tuple[int, np.ndarray]] = calls) -> None:
            calls.append((k, prev.copy()))

        out = track_clouds(tv, tf, clouds, TrackConfig(order=order, passes=passes), diagonal=diag, photo=spy)
        assert [k for k, _ in calls] == sequence, (order, [k for k, _ in calls])
        assert [k for k, _ in calls[:1]] == [nearest_instant(tv, clouds) if order == "outward" else 0]
        came_from = dict(tracking_order(5, order, 3))
        for k, prev in calls[-5:]:  # the last sweep: each from its neighbour's final fit (the first one from the start)
            assert np.array_equal(prev, tv if came_from[k] is None else out[came_from[k]].vertices), (order, k)
    with pytest.raises(InputError, match="forward"):  # image targets run from each previous instant: forward only
        track_clouds(tv, tf, clouds, TrackConfig(order="outward"), diagonal=diag, target_weight=1.0,
                     targets=lambda k, x: (np.zeros(0, np.int64), np.zeros((0, 3))))


def test_vertex_error_bound_on_synthetic_case(head: tuple[np.ndarray, np.ndarray, dict[str, int]]) -> None:
    """Template = the head decimated to 1700 faces and moved by a known smooth field; the truth is the decimated mesh."""
    import open3d as o3d

    v, f, lm = head
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.merge_close_vertices(1e-9)
    m.remove_unreferenced_vertices()
    gv, gf = np.asarray(m.vertices), np.asarray(m.triangles, np.int64)
    dec = m.simplify_quadric_decimation(1700)
    tv, tf = np.asarray(dec.vertices), np.asarray(dec.triangles, np.int64)
    names = {k: int(np.argmin(np.linalg.norm(tv - v[i], axis=1))) for k, i in lm.items()}
    diag = float(np.linalg.norm(gv.max(axis=0) - gv.min(axis=0)))
    moved = smooth_field(tv, amplitude=0.02, seed=0)
    assert np.percentile(np.linalg.norm(moved - tv, axis=1), 90) > 0.02 * diag  # a real deformation to undo (2.9%)
    scan = gv + np.random.default_rng(1).normal(0, 0.001 * diag, gv.shape)
    template = Template(vertices=moved, triangles=tf, landmarks=names, source="test", landmarks_source="test")
    res = fit_mesh(template, scan, gf, {k: tv[i] for k, i in names.items()})
    err = np.linalg.norm(res.vertices - tv, axis=1) / diag
    # measured: p90 0.51%, mean 0.27% (64 x 96 head); the bound 1%
    assert np.percentile(err, 90) < 0.01, np.percentile(err, 90)
    assert np.percentile(distance_to_surface(res.vertices, scan, gf) / diag, 90) < 0.005  # measured 0.11%
    assert max(res.landmark_residuals.values()) / diag < 0.005  # measured 0.05%
    assert res.refined.energies[-1] < res.refined.energies[0]


def test_partial_scan_does_not_slide(head: tuple[np.ndarray, np.ndarray, dict[str, int]]) -> None:
    """A reconstruction in small: the head's faces towards +z only, off the truth by a 0.5% smooth field and noise.
    The data terms leave the vertices free along the scan; the tangential term (`slide`) keeps them where the landmark
    morph put them. Measured p90 over all vertices 0.50% (slide 10) against 3.2% without (slide 0)."""
    gv, gf, tv, tf = _decimated(head, 1700)
    diag = float(np.linalg.norm(gv.max(axis=0) - gv.min(axis=0)))
    names = {k: int(np.argmin(np.linalg.norm(tv - head[0][i], axis=1))) for k, i in head[2].items()}
    fn = np.cross(gv[gf[:, 1]] - gv[gf[:, 0]], gv[gf[:, 2]] - gv[gf[:, 0]])
    front = gf[fn[:, 2] > 0.2 * np.linalg.norm(fn, axis=1)]
    used, front = np.unique(front, return_inverse=True)
    front = front.reshape(-1, 3)
    scan = smooth_field(gv, amplitude=0.005, seed=5, rotation_deg=0.0, scale=0.0, shift=0.0)[used]
    scan = scan + np.random.default_rng(1).normal(0, 0.001 * diag, scan.shape)
    template = Template(vertices=smooth_field(tv, amplitude=0.02, seed=0), triangles=tf, landmarks=names, source="t", landmarks_source="t")
    res = fit_mesh(template, scan, front, {k: tv[i] for k, i in names.items()})
    err = np.linalg.norm(res.vertices - tv, axis=1) / diag
    assert np.percentile(err, 90) < 0.008, np.percentile(err, 90)  # measured 0.50%; slide 0: 3.2% (the bound 1%)
    assert np.percentile(err[res.covered], 90) < 0.007  # measured 0.45% where the scan is
    assert 0.15 < res.covered.mean() < 0.4  # the faces towards +z: measured 26% of the vertices
    acc = distance_to_surface(res.vertices[res.covered], scan, front) / diag
    assert np.percentile(acc, 90) < 0.005, np.percentile(acc, 90)  # it still follows the scan: measured 0.14%


def test_fit_command_writes_one_topology(fit_ws: Path) -> None:
    code, out = _run("fit", str(fit_ws), "--template", "sample", "--landmarks", str(fit_ws / "lm.json"), "--no-texture")
    assert code == 0, out
    doc = json.loads((fit_ws / "fit" / "fit.json").read_text())
    lines = (fit_ws / "fit" / "fitted.obj").read_text().splitlines()
    assert sum(ln.startswith("f ") for ln in lines) == doc["faces"] == 1680  # the sample template's topology
    assert len(doc["distance_to_scan"]) == doc["vertices"] == sum(ln.startswith("v ") for ln in lines)
    assert doc["landmark_sources"]["given"] == 11
    assert doc["distance_p90_rel"] < 0.005  # measured 0.13% (a coarse template on the fine head)
    assert doc["landmark_residual_max"] / doc["scan_diagonal"] < 0.01  # measured 0.12%
    # automatic landmarks land near the true ones (measured: max 1.5% of the diagonal, the ear tips; 0 for 4 of 11)
    code, out = _run("fit", str(fit_ws), "--no-texture")
    assert code == 0, out
    auto = json.loads((fit_ws / "fit" / "fit.json").read_text())
    truth = json.loads((fit_ws / "lm.json").read_text())
    far = max(np.linalg.norm(np.subtract(auto["landmarks"][n]["scan"], truth[n])) for n in truth) / auto["scan_diagonal"]
    assert auto["landmark_sources"]["auto"] == 11 and far < 0.04, far


def test_fit_bad_inputs_one_line_nothing_lost(fit_ws: Path, tmp_path: Path) -> None:
    ws = str(fit_ws)
    code, out = _run("fit", ws, "--landmarks", str(fit_ws / "lm.json"), "--no-texture")
    assert code == 0, out
    fitted = (fit_ws / "fit" / "fitted.obj").read_bytes()
    truth = json.loads((fit_ws / "lm.json").read_text())
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({**truth, "tail_tip": [0, 0, 0]}))
    _clean_error(*_run("fit", ws, "--landmarks", str(bad), "--no-texture"), "'tail_tip' is not a landmark of the template")
    bad.write_text(json.dumps({k: truth[k] for k in list(truth)[:3]}))
    _clean_error(*_run("fit", ws, "--landmarks", str(bad), "--no-texture"), "3 landmarks", "at least 4")
    bad.write_text(json.dumps({**truth, "chin": {"phone1/frame_0001.png": [10.0, 20.0]}}))
    _clean_error(*_run("fit", ws, "--landmarks", str(bad), "--no-texture"), "'chin' is picked in 1 image only", "2 or more")
    quad = tmp_path / "quad.obj"
    quad.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 3 4\nf 1 2 5\n")
    (tmp_path / "quad.landmarks.json").write_text(json.dumps({"a": 0, "b": 1, "c": 2, "d": 4}))
    _clean_error(*_run("fit", ws, "--template", str(quad), "--no-texture"), "quad.obj", "4 corners", "triangle mesh")
    fin = tmp_path / "fin.obj"  # three triangles on one edge
    fin.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 -1 0\nv 0 0 1\nf 1 2 3\nf 2 1 4\nf 1 2 5\n")
    (tmp_path / "fin.landmarks.json").write_text(json.dumps({"a": 0, "b": 1, "c": 2, "d": 4}))
    _clean_error(*_run("fit", ws, "--template", str(fin), "--no-texture"), "fin.obj", "manifold triangle mesh")
    _clean_error(*_run("synth", str(quad), "-o", str(tmp_path / "cap"), "--deform", "jaw"), "--deform 'jaw'", "needs --videos")
    empty = tmp_path / "empty_ws"
    empty.mkdir()
    _clean_error(*_run("fit", str(empty), "--no-texture"), "no mesh", f"sfm-face mesh {empty}")
    assert (fit_ws / "fit" / "fitted.obj").read_bytes() == fitted  # nothing lost
    with pytest.raises(InputError, match="manifold"):
        check_manifold(np.zeros((5, 3)), np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]]), where="t")


def test_deforming_sample_head(head: tuple[np.ndarray, np.ndarray, dict[str, int]]) -> None:
    v, _, lm = head
    cfg = parse_deform("jaw,ears")
    assert cfg is not None and cfg.parts == (DeformPart.JAW, DeformPart.EARS)
    assert parse_deform("") is None
    with pytest.raises(ConfigError, match="unknown part 'tail'"):
        parse_deform("jaw,tail")
    assert np.array_equal(deform_sample_head(v, 0.0, cfg), v)  # at rest at t = 0
    open_ = deform_sample_head(v, cfg.period_s / 2, cfg)
    assert np.array_equal(deform_sample_head(v, cfg.period_s / 2, cfg), open_)  # a pure function of (vertex, time)
    moved = np.linalg.norm(open_ - v, axis=1)
    chin, ear, eye = moved[lm["chin"]], moved[lm["ear_left"]], moved[lm["eye_left"]]
    assert chin > 0.01 and ear > 0.03 and eye < 1e-9, (chin, ear, eye)  # jaw and ear move, the eye stays
    # mirror-symmetric motion: the right ear is the left one's mirror image
    mirror = open_[lm["ear_right"]] * [-1, 1, 1]
    assert np.allclose(mirror, open_[lm["ear_left"]], atol=1e-6)
    jaw_only = deform_sample_head(v, cfg.period_s / 2, dataclasses.replace(cfg, parts=(DeformPart.JAW,)))
    assert np.linalg.norm(jaw_only[lm["ear_left"]] - v[lm["ear_left"]]) < 1e-12
    assert DeformConfig().parts == ()


def test_deformed_render_moves_only_the_parts(head_obj: Path) -> None:
    """The render path of `synth --videos --deform`: the deformed vertices are drawn, and None restores the rest."""
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.render import RenderConfig
    from sfm_face.synthetic.stills import prepare_subject

    setup = prepare_subject(head_obj, rig=PhoneRigConfig(num_phones=2, width=192, height=108), render=RenderConfig(backdrop=False),
                            detail=None, subject_yaw_deg=None)
    cam, pose = setup.cameras[0], setup.world_from_subject_rest
    rest = setup.scene.render(cam, pose, rng=None)
    cfg = DeformConfig(parts=(DeformPart.JAW, DeformPart.EARS))
    setup.scene.set_subject_vertices(deform_sample_head(setup.mesh.vertices, cfg.period_s / 2, cfg))
    opened = setup.scene.render(cam, pose, rng=None)
    changed = np.abs(opened.astype(int) - rest.astype(int)).max(axis=2) > 30
    assert 0.005 < changed.mean() < 0.2, changed.mean()  # measured: 1.0% of the pixels change (chin, ears)
    setup.scene.set_subject_vertices(None)
    assert np.array_equal(setup.scene.render(cam, pose, rng=None), rest)


def test_landmarks_picked_in_images_are_triangulated(demo_ws: Path, tmp_path: Path) -> None:
    """Landmarks given as pixels in 2-3 registered images: triangulated with the cameras, into the model frame."""
    import shutil

    from sfm_face.geometry import frame
    from sfm_face.geometry.camera import Camera
    from sfm_face.workspace import Workspace

    ws = Workspace(tmp_path / "ws")
    shutil.copytree(demo_ws / "sparse", ws.root / "sparse")
    shutil.copytree(demo_ws / "mesh", ws.root / "mesh")  # a sphere round the subject (test_viz's stand-in)
    if (demo_ws / "orientation.json").exists():
        shutil.copy(demo_ws / "orientation.json", ws.root / "orientation.json")
    rec = ws.read_sparse_model()
    cams = sorted((Camera.from_pycolmap(im) for im in rec.images.values() if im.has_pose), key=lambda c: c.name)[:3]
    from sfm_face.surface.poisson import read_mesh_ply

    sphere = read_mesh_ply(ws.root / "mesh" / "poisson_d6.ply").vertices
    centre, radius = sphere.mean(axis=0), float(np.linalg.norm(sphere - sphere.mean(axis=0), axis=1).mean())
    names = ["muzzle_tip", "eye_left", "eye_right", "ear_left", "chin"]
    rng = np.random.default_rng(0)
    truth = centre + 0.5 * radius * rng.normal(size=(len(names), 3))  # points in the model frame
    px = {c.name: c.project(frame.in_colmap(ws, truth))[0] for c in cams}
    doc = {n: {c.name: (px[c.name][k] + rng.normal(0, 0.3, 2)).tolist() for c in cams[: 2 + k % 2]} for k, n in enumerate(names)}
    (tmp_path / "lm.json").write_text(json.dumps(doc))
    code, out = _run("fit", str(ws.root), "--landmarks", str(tmp_path / "lm.json"), "--no-texture")
    assert code == 0, out
    got = json.loads(ws.fit_json_path.read_text())["landmarks"]
    err = max(float(np.linalg.norm(np.subtract(got[n]["scan"], truth[k]))) for k, n in enumerate(names)) / radius
    assert all(got[n]["source"] == "triangulated" and got[n]["reprojection_px"] < 1.0 for n in names)
    assert err < 0.01, err  # measured 0.39% of the sphere's radius (0.3 px pixel noise; reprojection 0.06-0.22 px)


def _decimated(head: tuple[np.ndarray, np.ndarray, dict[str, int]], faces: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    import open3d as o3d

    v, f, _ = head
    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f))
    m.merge_close_vertices(1e-9)
    m.remove_unreferenced_vertices()
    dec = m.simplify_quadric_decimation(faces)
    return np.asarray(m.vertices), np.asarray(m.triangles, np.int64), np.asarray(dec.vertices), np.asarray(dec.triangles, np.int64)


def _tracking_start(head: tuple[np.ndarray, np.ndarray, dict[str, int]]
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float, np.random.Generator, np.ndarray, np.ndarray]:
    """The tracking tests' start: the head and its 1700-face decimation (a template moved by a smooth field), the
    diagonal, the noise generator, the still head with 0.1% noise and the template fitted to it (the first instant)."""
    gv, gf, tv, tf = _decimated(head, 1700)
    diag = float(np.linalg.norm(gv.max(axis=0) - gv.min(axis=0)))
    names = {k: int(np.argmin(np.linalg.norm(tv - head[0][i], axis=1))) for k, i in head[2].items()}
    rng = np.random.default_rng(2)
    still = gv + rng.normal(0, 0.001 * diag, gv.shape)
    template = Template(vertices=smooth_field(tv, amplitude=0.02, seed=0), triangles=tf, landmarks=names, source="t", landmarks_source="t")
    first = fit_mesh(template, still, gf, {k: tv[i] for k, i in names.items()}).vertices
    return gv, gf, tv, tf, diag, rng, still, first


def test_tracking_does_not_drift_and_follows_the_jaw(head: tuple[np.ndarray, np.ndarray, dict[str, int]], tmp_path: Path) -> None:
    import pygltflib

    from sfm_face.fit.track import track, write_animation_glb

    gv, gf, tv, tf, diag, rng, still, first = _tracking_start(head)  # the fit of the first instant
    frames = track(first, tf, [(still, gf)] * 6)
    p90 = [np.percentile(np.linalg.norm(x - tv, axis=1), 90) / diag for x in frames]
    assert p90[-1] <= 1.1 * p90[0] and p90[-1] < 0.01, p90  # a still subject: measured 0.37% -> 0.37% in 6 instants (slide 0: +10%)
    from sfm_face.fit.frames import TRACK
    from sfm_face.fit.track import track_clouds

    # `fit --frames`' tracking on the same still scan as a cloud (as rigid as possible, the sliding term where it lies on it)
    held = [np.percentile(np.linalg.norm(r.vertices - tv, axis=1), 90) / diag
            for r in track_clouds(first, tf, [(still, vertex_normals(still, gf))] * 4, TRACK)]
    assert held[-1] <= 1.1 * held[0] and held[-1] < 0.01, held  # measured 0.377% at every instant
    # tracked outward from the middle instant (forward to the last, backward to the first), in two sweeps: no drift either way
    out = [np.percentile(np.linalg.norm(r.vertices - tv, axis=1), 90) / diag
           for r in track_clouds(first, tf, [(still, vertex_normals(still, gf))] * 5, dataclasses.replace(TRACK, order="outward", passes=2),
                                 first=2)]
    assert max(out[0], out[-1]) <= 1.1 * out[2] and max(out) < 0.01, out  # measured 0.377% at every instant
    motion = DeformConfig(parts=(DeformPart.JAW, DeformPart.EARS))
    times = [0.0, 0.25, 0.5, 0.75, 1.0]  # rest to fully open
    scans = [(deform_sample_head(gv, t, motion) + rng.normal(0, 0.001 * diag, gv.shape), gf) for t in times]
    moving = track(first, tf, scans)
    err = [np.percentile(np.linalg.norm(x - deform_sample_head(tv, t, motion), axis=1), 90) / diag for t, x in zip(times, moving, strict=True)]
    assert max(err) < 0.015, err  # the bound at every instant; measured 0.36, 0.43, 0.56, 0.86, 0.94%
    glb = write_animation_glb(tmp_path / "animation.glb", moving, tf, times)
    g = pygltflib.GLTF2().load(str(glb))
    prim = g.meshes[0].primitives[0]
    assert len(prim.targets) == len(times) - 1 and g.animations[0].channels[0].target.path == "weights"
    acc = g.accessors[prim.targets[-1]["POSITION"]]
    view = g.bufferViews[acc.bufferView]
    blob = g.binary_blob()
    last = np.frombuffer(blob[view.byteOffset:view.byteOffset + view.byteLength], np.float32).reshape(-1, 3)
    assert acc.count == len(tv) and np.allclose(last, moving[-1] - moving[0], atol=1e-5)  # the last frame's displacement


def test_moving_parts_bend_from_their_last_pose(head: tuple[np.ndarray, np.ndarray, dict[str, int]]) -> None:
    """``TrackConfig.rest_moving``: the springs rest on the first fit where the sliding term holds a vertex (the still parts:
    the noise does not add up) and on the fit of the instant it is tracked from where the cloud moved away (the jaw and the
    ears bend from their last pose, not back towards the rest fit's). The deforming head from rest to fully open in 4 steps,
    each instant's cloud the moved ground truth with 0.1% noise: the moving vertices end nearer the truth, the others as near."""
    from sfm_face.fit.frames import TRACK
    from sfm_face.fit.track import track_clouds

    gv, gf, tv, tf, diag, rng, still, first = _tracking_start(head)  # the fit of the first instant
    motion = DeformConfig(parts=(DeformPart.JAW, DeformPart.EARS))
    times = [0.0, 0.25, 0.5, 0.75, 1.0]  # rest to fully open
    clouds = []
    for t in times:
        scan = deform_sample_head(gv, t, motion) + rng.normal(0, 0.001 * diag, gv.shape)
        clouds.append((scan, vertex_normals(scan, gf)))
    open_truth = deform_sample_head(tv, times[-1], motion)
    moving = np.linalg.norm(open_truth - tv, axis=1) > 0.01 * diag
    p90 = {}
    for on in (False, True):
        cfg = dataclasses.replace(TRACK, rest_moving=0.02 if on else 0.0)
        e = np.linalg.norm(track_clouds(first, tf, clouds, cfg, diagonal=diag)[-1].vertices - open_truth, axis=1) / diag
        p90[on] = (np.percentile(e[moving], 90), np.percentile(e[~moving], 90))
    # measured, fully open (p90 on the moving / the other vertices): 3.27% / 0.39% with it, 4.17% / 0.39% without
    assert p90[True][0] < 0.9 * p90[False][0] and p90[True][1] < p90[False][1] + 0.0005, p90


def _textured_sphere_views(body_from_world: np.ndarray, width: int = 200, height: int = 150) -> list:
    """A unit sphere whose texture is a seeded sum of sinusoids of the body point, ray-cast exactly by 4 cameras 4 units
    away (grey 0.2 behind it), the body turned by ``body_from_world``; the photometric term's views (pyramid, K, pose)."""
    from sfm_face.fit.photo import make_view

    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(12, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    waves, phase = dirs * rng.uniform(5, 9, 12)[:, None], rng.uniform(0, 2 * np.pi, 12)
    f = 180.0
    K = np.array([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]])
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    rays = np.stack([(u - K[0, 2]) / f, (v - K[1, 2]) / f, np.ones_like(u)], -1).reshape(-1, 3)
    views = []
    for a in np.radians([-50.0, -10.0, 30.0, 70.0]):
        centre = 4.0 * np.array([np.cos(a), np.sin(a), 0.5])
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])  # cam_from_world's rotation: looking at the centre, z up in the image's -y
        d = rays @ R
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        b = d @ centre
        disc = b**2 - (centre @ centre - 1.0)
        hit = disc > 0
        p = centre + (-b - np.sqrt(np.maximum(disc, 0.0)))[:, None] * d
        grey = np.full(len(d), 0.2)
        grey[hit] = 0.5 + 0.35 * np.tanh(np.sin((p[hit] @ body_from_world.T) @ waves.T + phase).sum(axis=1) / 2)
        views.append(make_view(grey.reshape(height, width), K, np.concatenate([R, (-R @ centre)[:, None]], axis=1)))
    return views


def test_photometric_tracking_sees_a_sphere_turning_along_itself() -> None:
    """A textured sphere turning 6 degrees about its axis: every instant's cloud is the same sphere, so nearest points see
    no motion; the photometric term (the faces' grey levels in the 4 phones kept at the rest instant's) finds the turn."""
    import open3d as o3d

    from sfm_face.fit.frames import FramesConfig
    from sfm_face.fit.photo import PhotoTerm, reference_colours
    from sfm_face.fit.track import track_clouds

    mesh = o3d.geometry.TriangleMesh.create_sphere(1.0, resolution=14)  # 366 vertices, 728 faces
    V, T = np.asarray(mesh.vertices), np.asarray(mesh.triangles, np.int64)
    c, s = np.cos(np.radians(6.0)), np.sin(np.radians(6.0))
    turn = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    truth = V @ turn.T
    cloud = np.random.default_rng(1).normal(size=(6000, 3))
    cloud /= np.linalg.norm(cloud, axis=1, keepdims=True)
    cfg = FramesConfig()
    pc = cfg.photo  # the defaults of `fit --frames`
    views = [_textured_sphere_views(np.eye(3)), _textured_sphere_views(turn.T)]
    ref = {lv: reference_colours(views[0], V, T, pc, lv) for lv in {pc.coarse_level, pc.fine_level}}

    def photo(k: int, which: str, prev: np.ndarray) -> PhotoTerm:
        lv = pc.coarse_level if which == "coarse" else pc.fine_level
        return PhotoTerm(views[k], T, *ref[lv], pc, lv, pc.coarse_weight if which == "coarse" and pc.coarse_weight is not None else pc.weight)

    seen = V[:, 0] > 0.2  # the side the phones see
    diag = 2 * np.sqrt(3.0)
    # the sliding term off: `fit --frames` holds it where the rest fit lies on the instant's cloud, all of a sphere turning in itself
    free = dataclasses.replace(cfg.track, coarse=dataclasses.replace(cfg.track.coarse, slide=0.0), refine=dataclasses.replace(cfg.track.refine, slide=0.0))
    p90 = {}
    for name, term in (("nearest", None), ("photo", photo)):
        out = track_clouds(V, T, [(cloud, cloud)] * 2, free, diagonal=diag, photo=term)
        p90[name] = [np.percentile(np.linalg.norm(r.vertices - x, axis=1)[seen], 90) / diag for r, x in zip(out, (V, truth), strict=True)]
    motion = np.percentile(np.linalg.norm(truth - V, axis=1)[seen], 90) / diag
    assert p90["nearest"][1] > 0.9 * motion, (p90, motion)  # nearest points keep the sphere where it was: measured 2.99% (motion 2.9%)
    assert p90["photo"][1] < 0.25 * motion and p90["photo"][0] < 0.004, (p90, motion)  # measured 0.27%; at rest 0.28%
    # a still sphere with `fit --frames`' tracking as it is (the sliding term held where the fit lies on the cloud): no drift
    still = [np.percentile(np.linalg.norm(r.vertices - V, axis=1)[seen], 90) / diag
             for r in track_clouds(V, T, [(cloud, cloud)] * 3, cfg.track, diagonal=diag, photo=lambda k, which, prev: photo(0, which, prev))]
    assert still[-1] <= 1.1 * still[0] and still[-1] < 0.004, still  # measured 0.191% at every instant
