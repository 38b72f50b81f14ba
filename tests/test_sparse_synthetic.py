"""The sparse stage on synthetic captures with exact ground truth: Spot (4 phones) and the demo."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from typer.testing import CliRunner

from sfm_face import sparse
from sfm_face.cli import app
from sfm_face.config import SparseConfig
from sfm_face.evaluate.poses import (
    pose_errors,
    poses_from_reconstruction,
    read_gt_poses,
    relative_rotation_errors_deg,
)
from sfm_face.synthetic.camera import PhoneRigConfig
from sfm_face.synthetic.stills import StillsConfig, render_stills
from sfm_face.workspace import Workspace
from tests.conftest import DEMO_CLI_RESULT, shared_dataset


@pytest.fixture(scope="module")
def spot_capture(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cow = shared_dataset("spot_cow") / "cow.obj"
    out = tmp_path_factory.mktemp("spot4")
    render_stills(cow, out, StillsConfig(rig=PhoneRigConfig(num_phones=4, width=960, height=540, arc_deg=90.0, height_jitter=0.05)))
    return out


def test_spot_four_phone_stills_rotation_error_under_half_degree(spot_capture: Path, tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws")
    model = sparse.run(spot_capture / "images", ws, SparseConfig()).path
    est = poses_from_reconstruction(pycolmap.Reconstruction(str(model)))
    gt = read_gt_poses(spot_capture / "gt")
    err = pose_errors(est, gt)
    assert err.registered == 4
    assert err.rotation_max_deg < 0.5, err.as_dict()
    assert err.center_max_rel < 0.01, err.as_dict()
    rel = relative_rotation_errors_deg(est, gt)
    assert rel.max() < 0.5, rel
    # One shared camera (same phone model), focal length within 2% of the truth (fx = 831.4 px).
    cams = list(pycolmap.Reconstruction(str(model)).cameras.values())
    assert len(cams) == 1
    assert abs(cams[0].focal_length - 831.38) / 831.38 < 0.02, cams[0]


def test_known_intrinsics_are_used(spot_capture: Path, tmp_path: Path) -> None:
    import dataclasses

    cfg = SparseConfig()
    cfg = dataclasses.replace(cfg, mapper=dataclasses.replace(cfg.mapper, camera_params="831.384,480,270,0", ba_refine_focal_length=False))
    ws = Workspace(tmp_path / "ws")
    model = sparse.run(spot_capture / "images", ws, cfg).path
    cam = next(iter(pycolmap.Reconstruction(str(model)).cameras.values()))
    assert cam.focal_length == pytest.approx(831.384, abs=1e-6)
    err = pose_errors(poses_from_reconstruction(pycolmap.Reconstruction(str(model))), read_gt_poses(spot_capture / "gt"))
    assert err.registered == 4


def test_demo_command_end_to_end(demo_sparse: Path, tmp_path: Path) -> None:
    """`sfm-face demo -o WS --until sparse` (run once for the session by the ``demo_sparse`` fixture), then rerun on a copy."""
    result = json.loads((demo_sparse / DEMO_CLI_RESULT).read_text())
    assert result["exit_code"] == 0, result["output"]
    assert "4/4 images registered" in " ".join(result["output"].split()), result["output"]
    ws = tmp_path / "demo"
    shutil.copytree(demo_sparse / "ws", ws, symlinks=True)
    report = Workspace(ws).read_report()["stages"]
    cams = report["evaluate"]["cameras"]
    assert cams["registered"] == 4
    # Measured on the cow's head with the subject's camera refinement: 0.013 deg, relative rotations at most
    # 0.018 deg (0.07 / 0.19 deg before the refinement; 1.25 / 0.84 deg before the plane-and-parallax step).
    assert cams["rotation_median_deg"] < 0.1, cams
    assert report["evaluate"]["relative_rotation_max_deg"] < 0.1
    assert (ws / "report.html").exists()
    assert np.isfinite(report["mapping"]["mean_reprojection_error_px"])
    # Rerun: the capture is cached and every stage is current.
    again = CliRunner().invoke(app, ["demo", "-o", str(ws), "--until", "sparse"])
    assert again.exit_code == 0, again.output
