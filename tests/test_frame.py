"""The model frame (sfm_face.geometry.frame): similarities, up from the phones and from a floor, the frame of a rig
under a random similarity, orientation.json, and the upright angle of the demo capture against its ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import sfm_face  # noqa: F401 - before pycolmap (zlib / PNG writer clash)
from sfm_face.errors import ConfigError, InputError
from sfm_face.geometry import frame
from sfm_face.geometry.frame import FrameConfig, Similarity
from sfm_face.workspace import Workspace
from tests.test_viz import make_demo_workspace


def _rotation(seed: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=seed).as_matrix()


def _look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """cam_from_world rotation (rows x right, y down, z forward) of a camera at ``centre`` looking at ``target``."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    a = np.radians(roll_deg)
    xr, yr = np.cos(a) * x + np.sin(a) * y, -np.sin(a) * x + np.cos(a) * y  # rolled about the optical axis
    return np.stack([xr, yr, z])


def _rig(n: int = 4, arc_deg: float = 90.0, height: float = 0.4, distance: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """Phones on an arc about +z in a +Y-up world, raised ``height`` and looking down at the origin: (R (n, 3, 3), C (n, 3))."""
    az = np.radians(np.linspace(-arc_deg / 2, arc_deg / 2, n))
    C = np.stack([distance * np.sin(az), np.full(n, height), distance * np.cos(az)], 1)
    R = np.array([_look_at(c, np.zeros(3), np.array([0.0, 1.0, 0.0])) for c in C])
    return R, C


def test_similarity_apply_inverse_compose_and_dict() -> None:
    a = Similarity(s=2.5, R=_rotation(1), t=np.array([1.0, -2.0, 3.0]))
    b = Similarity(s=0.3, R=_rotation(2), t=np.array([0.5, 0.0, -1.0]))
    p = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)
    np.testing.assert_allclose(a.compose(b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose(a.matrix @ np.r_[p[0], 1.0], np.r_[a.apply(p[0]), 1.0], atol=1e-12)
    np.testing.assert_allclose(a.apply_directions(p), p @ a.R.T, atol=1e-15)
    back = Similarity.from_dict(a.as_dict())
    assert back.s == a.s and np.array_equal(back.t, a.t) and np.allclose(back.R, a.R, atol=1e-15)
    with pytest.raises(InputError, match="not a rotation"):
        Similarity(s=1.0, R=np.diag([1.0, 1.0, -1.0]), t=np.zeros(3))
    with pytest.raises(InputError, match="scale"):
        Similarity(s=0.0, R=np.eye(3), t=np.zeros(3))
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        a.apply(np.zeros((4, 2)))


def test_up_from_the_phones_x_axes_ignores_their_tilt() -> None:
    """Phones looking down at the subject: their mean image up leans towards it, their x axes stay level."""
    R, _ = _rig(height=0.5)
    up, how, y_up, x_up = frame.up_from_cameras(R, FrameConfig())
    assert how == "camera x axes" and x_up is not None
    assert frame.angle_deg(up, [0, 1, 0]) < 1e-6
    assert frame.angle_deg(y_up, [0, 1, 0]) > 15.0  # 15.6 deg here: the mean of -R[1, :] alone would tilt the model
    # phones side by side facing one way: x axes parallel, up from the image up without its roll
    R2 = np.array([_look_at(np.array([x, 0.0, 2.0]), np.array([x, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), roll_deg=r)
                   for x, r in ((-0.2, 3.0), (0.2, -1.0))])
    up2, how2, _, x2 = frame.up_from_cameras(R2, FrameConfig())
    assert how2 == "camera y axes" and x2 is None and frame.angle_deg(up2, [0, 1, 0]) < 1.1  # measured 1.0: their mean roll
    with pytest.raises(InputError, match=r"\(C, 3, 3\)"):
        frame.up_from_cameras(np.zeros((0, 3, 3)), FrameConfig())


def _scene_points(seed: int, *, floor: bool) -> np.ndarray:
    """A subject blob at the origin, a wall behind it (z = -1) and, with ``floor``, a floor at y = -0.6 (+Y up)."""
    rng = np.random.default_rng(seed)
    blob = rng.normal(scale=0.15, size=(600, 3))
    wall = np.c_[rng.uniform(-2, 2, 800), rng.uniform(-0.6, 1.5, 800), np.full(800, -1.0) + rng.normal(scale=0.003, size=800)]
    parts = [blob, wall]
    if floor:
        parts.append(np.c_[rng.uniform(-1.5, 1.5, 700), np.full(700, -0.6) + rng.normal(scale=0.003, size=700), rng.uniform(-1, 1.5, 700)])
    return np.vstack(parts)


def test_floor_refines_up_and_is_used_only_when_clearly_found() -> None:
    _, C = _rig()
    tilted = np.array([np.sin(np.radians(4.0)), np.cos(np.radians(4.0)), 0.0])  # the cameras' up 4 deg off
    plane, why = frame.find_floor(_scene_points(0, floor=True), tilted, np.zeros(3), C, 1.5, FrameConfig())
    assert plane is not None, why
    assert frame.angle_deg(plane.normal, [0, 1, 0]) < 0.2  # measured 0.002 deg (0.003 noise over a 3 m floor)
    assert plane.inliers >= 650 and abs(plane.drop_rel - 0.4) < 0.01
    # no floor: the wall is vertical, the blob is no plane
    plane, why = frame.find_floor(_scene_points(0, floor=False), tilted, np.zeros(3), C, 1.5, FrameConfig())
    assert plane is None and "a floor needs" in why
    # a floor too small to be sure of (60 points, 4.1% of them)
    pts = _scene_points(1, floor=True)
    few = np.vstack([pts[:1400], pts[1400::14]])
    assert frame.find_floor(few, tilted, np.zeros(3), C, 1.5, FrameConfig())[0] is None
    assert frame.find_floor(few, tilted, np.zeros(3), C, 1.5, FrameConfig(floor_min_share=0.02))[0] is not None
    assert frame.find_floor(pts, tilted, np.zeros(3), C, 1.5, FrameConfig(floor=False)) == (None, "floor refinement off")


def test_orientation_recovers_the_upright_frame_under_any_similarity() -> None:
    """A rig in a +Y-up world with the subject at the origin and the phones towards +z, seen through a random
    similarity (what SfM gives): model_from_colmap undoes it up to scale."""
    R_w, C_w = _rig(height=0.3)
    pts_w = _scene_points(2, floor=True)
    colmap_from_world = Similarity(s=3.7, R=_rotation(5), t=np.array([2.0, -1.0, 4.0]))
    R_c = np.einsum("nij,jk->nik", R_w, colmap_from_world.R.T)  # cam_from_colmap = cam_from_world world_from_colmap
    C_c, pts_c, centre_c = colmap_from_world.apply(C_w), colmap_from_world.apply(pts_w), colmap_from_world.apply(np.zeros(3))
    o = frame.estimate_orientation(R_c, C_c, centre_c, points=pts_c, centre_from="test")
    model_from_world = o.model_from_colmap.compose(colmap_from_world)
    assert o.up_from == "floor plane" and o.floor is not None and o.units == "colmap"
    assert model_from_world.s == pytest.approx(3.7)
    assert frame.angle_deg(model_from_world.R @ [0, 1, 0], [0, 1, 0]) < 0.2  # measured 0.015 (the floor's noise)
    assert frame.angle_deg(model_from_world.R @ [0, 0, 1], [0, 0, 1]) < 0.2
    np.testing.assert_allclose(o.model_from_colmap.apply(centre_c), 0.0, atol=1e-9)
    # without the floor: the phones' x axes, exact on level phones
    o2 = frame.estimate_orientation(R_c, C_c, centre_c, points=None)
    assert o2.up_from == "camera x axes" and frame.angle_deg(o2.model_from_colmap.compose(colmap_from_world).R @ [0, 1, 0], [0, 1, 0]) < 1e-6
    assert np.linalg.det(o2.model_from_colmap.R) == pytest.approx(1.0)
    # scaled: millimetres per COLMAP unit
    o3 = frame.estimate_orientation(R_c, C_c, centre_c, scale={"mm_per_unit": 250.0, "source": "known:500", "uncertainty_rel": 0.0})
    assert o3.units == "mm" and o3.model_from_colmap.s == 250.0
    assert np.linalg.norm(o3.model_from_colmap.apply(C_c[0])) == pytest.approx(250.0 * 3.7 * np.linalg.norm(C_w[0]))
    with pytest.raises(InputError, match="mm_per_unit"):
        frame.estimate_orientation(R_c, C_c, centre_c, scale={"mm_per_unit": -1.0})
    # phones all around the subject: their mean centre is on it, +Z points at the first phone
    az = np.radians(np.arange(0, 360, 60))
    C_ring = np.stack([np.sin(az), np.zeros(6), np.cos(az)], 1) * 1.5
    R_ring = np.array([_look_at(c, np.zeros(3), np.array([0.0, 1.0, 0.0])) for c in C_ring])
    o4 = frame.estimate_orientation(R_ring, C_ring, np.zeros(3))
    assert o4.forward_from.startswith("first phone") and frame.angle_deg(o4.forward_in_colmap, C_ring[0]) < 1e-6


def test_orientation_json_round_trip_and_bad_files(tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws").create()
    assert frame.load(ws) is None and frame.read(ws.root) is None
    R, C = _rig()
    o = frame.estimate_orientation(R, C, np.array([0.1, 0.0, 0.0]), points=_scene_points(3, floor=True))
    ws.write_json(ws.orientation_path, o.as_dict())
    back = frame.load(ws)
    assert back is not None and np.allclose(back.matrix, o.model_from_colmap.matrix, atol=1e-12)
    assert frame.load(ws.orientation_path) is not None and frame.read(ws)["up_from"] == "floor plane"  # type: ignore[index]
    ws.orientation_path.write_text("{not json", encoding="utf-8")
    with pytest.raises(InputError, match="orientation.json: unreadable.*sfm-face mesh"):
        frame.load(ws)
    ws.write_json(ws.orientation_path, {"format_version": 1, "s": 1.0, "R": [[1, 0, 0], [0, 1, 0]], "t": [0, 0, 0]})
    with pytest.raises(InputError, match="no valid similarity"):
        frame.load(ws)
    with pytest.raises(ConfigError, match="floor_max_tilt_deg"):
        FrameConfig(floor_max_tilt_deg=95.0)


@pytest.fixture(scope="session")
def demo_ws(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shared demo workspace of tests/test_viz.py (sparse model, subject box, GT in capture/gt)."""
    return make_demo_workspace(tmp_path_factory)


def test_demo_capture_is_upright(demo_ws: Path) -> None:
    """The demo's model frame against its ground truth (+Y up, the face towards +z), through the evaluation's
    alignment (Umeyama on the camera centres). Measured: +Y 0.004 deg from the GT up (from the phones' x axes;
    their mean image up alone is 1.49 deg off; the barn floor holds 2% of the sparse points, not used); +Z 1.3
    deg from the GT front. Bound (issue 16): 2 deg."""
    import pycolmap

    from sfm_face.evaluate.poses import poses_from_reconstruction, read_gt_poses
    from sfm_face.geometry.transforms import umeyama
    from sfm_face.surface.stage import orientation_of

    ws = Workspace(demo_ws)
    rec = pycolmap.Reconstruction(str(ws.sparse_model_dir(0)))
    o = orientation_of(ws, rec, (np.zeros(3), np.zeros(3)), FrameConfig())
    est, gt = poses_from_reconstruction(rec), read_gt_poses(ws.root / "capture" / "gt")
    names = sorted(est)
    _, gt_from_colmap, _ = umeyama(np.array([est[n].centre for n in names]), np.array([{Path(k).name: v for k, v in gt.items()}[Path(n).name].centre for n in names]))
    up_deg = frame.angle_deg(gt_from_colmap @ o.up_in_colmap, [0, 1, 0])
    front_deg = frame.angle_deg(gt_from_colmap @ o.forward_in_colmap, [0, 0, 1])
    assert o.up_from == "camera x axes" and o.floor is None and o.cameras == 4
    assert up_deg <= 2.0 and front_deg <= 3.0, (up_deg, front_deg)
    assert up_deg < 0.1  # measured 0.004
