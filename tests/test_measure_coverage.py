"""`sfm-face measure`: which axes of the box the cameras support (issue 16: the box of a capture that does not see the
subject's extent is Poisson's guess there). Analytic: spheres seen by cameras on an arc, with exact answers."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from sfm_face.geometry.camera import Camera
from sfm_face.measure import MeasureConfig, box_support, views_seeing
from sfm_face.measure import run as measure
from sfm_face.synthetic.camera import look_at
from sfm_face.workspace import Workspace

W, H = 640, 480
F = 500.0  # px: a 65-degree horizontal field of view


def _sphere(radius: float = 1.0, centre: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_sphere(radius=radius, resolution=60)  # outward winding
    return np.asarray(m.vertices) + np.asarray(centre), np.asarray(m.triangles, np.int64)


def _arc(n: int, arc_deg: float, distance: float) -> list[Camera]:
    """``n`` cameras on a horizontal arc of ``arc_deg`` centred on +z, at ``distance`` from the origin, looking at it."""
    cams = []
    for k in range(n):
        az = math.radians(-arc_deg / 2 + k * arc_deg / max(n - 1, 1))
        c = distance * np.array([math.sin(az), 0.0, math.cos(az)])
        m = look_at(c, np.zeros(3))
        cams.append(Camera(K=np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1]]), R=m[:3, :3], t=m[:3, 3], width=W, height=H,
                           name=f"phone{k + 1}.png"))
    return cams


def test_one_view_sees_the_cap_in_front_and_nothing_in_its_shadow() -> None:
    v, f = _sphere()
    cam = _arc(1, 0.0, 10.0)
    count = views_seeing(v, f, cam)
    p = v[f]
    area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    share = area[count == 1].sum() / area.sum()
    assert share == pytest.approx((1 - 1 / 10) / 2, abs=0.01), share  # the cap inside the tangent cone: 45%
    # a smaller sphere hidden behind the first (its whole outline inside the first one's) is seen by nothing
    v2, f2 = _sphere(0.5, (0.0, 0.0, -3.0))
    both_v, both_f = np.vstack([v, v2]), np.vstack([f, f2 + len(v)])
    hidden = views_seeing(both_v, both_f, cam)[len(f):]
    assert hidden.sum() == 0, hidden.sum()
    alone = views_seeing(v2, f2, cam)
    assert alone.sum() > 0.4 * len(f2)  # in view without the occluder: the ray test, not the frame test, hid it


def test_a_front_arc_leaves_the_depth_unsupported_and_a_ring_supports_every_axis() -> None:
    v, f = _sphere()
    front = box_support(v, f, views_seeing(v, f, _arc(4, 90.0, 20.0)) >= 2, tolerance=0.01, mm_per_unit=10.0)
    assert front["unsupported_axes"] == ["z"], front
    lo_z, hi_z = front["unseen_extent_share"]["z"]
    # the second view of the back comes from the phone 15 deg off +z on that side, whose limb is acos(1/20) = 87.1 deg
    # from it: it sees back to azimuth 102.1 deg, z = cos(102.1 deg) = -0.21, 39.6% of the box short of z = -1
    assert hi_z == 0 and lo_z == pytest.approx((1 + math.cos(math.radians(15 + 90 - math.degrees(math.asin(1 / 20))))) / 2, abs=0.01), front
    assert front["seen_box_size"][0] == pytest.approx(20.0, rel=0.005)  # x: the sides are seen by the outer two phones each
    assert 0.4 < front["seen_area_share"] < 0.6, front
    ring = box_support(v, f, views_seeing(v, f, _arc(10, 324.0, 20.0)) >= 2, tolerance=0.01, mm_per_unit=10.0)
    assert ring["unsupported_axes"] == [] and ring["seen_area_share"] > 0.95, ring


def test_measure_names_the_axes_no_two_images_saw(tmp_path: Path) -> None:
    import open3d as o3d

    ws = Workspace(tmp_path / "ws").create()
    v, f = _sphere()
    ws.mesh_dir.mkdir()
    o3d.io.write_triangle_mesh(str(ws.mesh_path(6)), o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector(f)))
    fig = measure(ws, MeasureConfig())
    assert fig["coverage"] is None and not any("box z" in w for w in fig["warnings"])  # no sparse model: nothing said
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H, params=[F, F, W / 2, H / 2], camera_id=1))
    for i, cam in enumerate(_arc(4, 90.0, 20.0)):
        rot = pycolmap.Rotation3d(cam.R)
        rec.add_image_with_trivial_frame(pycolmap.Image(image_id=i + 1, name=cam.name, camera_id=1), pycolmap.Rigid3d(rot, cam.t))
    ws.sparse_model_dir(0).mkdir(parents=True)
    rec.write(str(ws.sparse_model_dir(0)))
    fig = measure(ws, MeasureConfig())
    assert fig["coverage"]["images"] == 4 and fig["coverage"]["unsupported_axes"] == ["z"], fig["coverage"]
    assert any(w.startswith("box z:") and "fewer than 2 of the 4 images" in w for w in fig["warnings"]), fig["warnings"]
    # the back (z min) is looked at from 137 deg off its outward axis by the phones nearest to it (45 deg off +z, 20 away):
    # unfilmed; the front (z max) from 16 deg by the two 15 deg off +z (and the parallax of the sphere's radius)
    lo, hi = fig["coverage"]["end_view_angle_deg"]["z"]
    assert lo == pytest.approx(180 - math.degrees(math.atan2(20 * math.sin(math.radians(45)), 20 * math.cos(math.radians(45)) + 1)), abs=0.5)
    assert hi == pytest.approx(math.degrees(math.atan2(20 * math.sin(math.radians(15)), 20 * math.cos(math.radians(15)) - 1)), abs=0.5)
    assert max(fig["coverage"]["end_view_angle_deg"]["y"]) < 95  # the top and the bottom, from the phones' height: filmed
    assert fig["box_size"] == pytest.approx([2.0, 2.0, 2.0], rel=0.002)  # the box itself is unchanged: the figure is flagged, not cut

