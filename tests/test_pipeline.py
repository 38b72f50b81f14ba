"""`sfm-face run`: photos and videos through the whole chain (as far as --until), and bad input."""

from __future__ import annotations

from pathlib import Path

import pycolmap
import pytest
from typer.testing import CliRunner

from sfm_face.cli import app
from sfm_face.errors import InputError
from sfm_face.evaluate.poses import (
    pose_errors,
    poses_from_reconstruction,
    read_gt_poses,
    relative_rotation_errors_deg,
)
from sfm_face.pipeline import classify_inputs
from sfm_face.synthetic.camera import PhoneRigConfig
from sfm_face.synthetic.sample import make_sample_head
from sfm_face.synthetic.video import VideoConfig, render_videos
from sfm_face.workspace import Workspace


@pytest.fixture(scope="module")
def head_videos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("head_videos")
    mesh = make_sample_head(root / "mesh")
    cfg = VideoConfig(rig=PhoneRigConfig(num_phones=4, width=640, height=360, height_jitter=0.05), duration_s=1.2, fps=15.0, seed=3)
    render_videos(mesh, root / "capture", cfg)
    return root / "capture"


def test_videos_to_sparse_model_of_one_instant(head_videos: Path, tmp_path: Path) -> None:
    videos = sorted((head_videos / "videos").glob("phone*.mp4"))
    ws = tmp_path / "ws"
    result = CliRunner().invoke(app, ["run", *map(str, videos), "-o", str(ws), "--until", "sparse", "-n", "4", "--mode", "static"])
    assert result.exit_code == 0, result.output
    w = Workspace(ws)
    names = w.image_names()
    # One synchronized instant: one image per phone, same frame name.
    assert len(names) == 4 and len({Path(n).name for n in names}) == 1, names
    assert {Path(n).parent.name for n in names} == {"phone1", "phone2", "phone3", "phone4"}
    rec = pycolmap.Reconstruction(str(w.sparse_model_dir(0)))
    assert rec.num_reg_images() == 4
    # The phones are static: their poses are the GT cameras whatever the instant.
    est = {Path(k).parent.name + ".png": v for k, v in poses_from_reconstruction(rec).items()}
    gt = read_gt_poses(head_videos / "gt")
    assert pose_errors(est, gt).registered == 4
    rel = relative_rotation_errors_deg(est, gt)
    assert rel.max() < 3.0, rel  # 640x360 h264 frames of a moving subject: measured 0.1-1.5 deg
    assert (ws / "sync.json").exists() and (ws / "keyframes.json").exists()


def test_photo_folder_run_clears_a_video_image_list(tmp_path: Path, temple_sparse_ring: Path) -> None:
    """A photo run into a workspace that held a video run's image list drops the list (3 neighbouring temple views:
    the list is dropped while the photos are staged, whatever their number)."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(6, 9):
        (photos / f"templeSR{k:04d}.png").symlink_to(temple_sparse_ring / f"templeSR{k:04d}.png")
    ws = Workspace(tmp_path / "ws").create()
    ws.images_dir.mkdir()
    ws.write_image_list([])
    result = CliRunner().invoke(app, ["run", str(photos), "-o", str(ws.root), "--until", "sparse"])
    assert result.exit_code == 0, result.output
    assert not ws.image_list_path.exists()
    assert pycolmap.Reconstruction(str(ws.sparse_model_dir(0))).num_reg_images() == 3


def test_classify_inputs_errors(tmp_path: Path) -> None:
    v = tmp_path / "a.mp4"
    v.write_bytes(b"")
    d = tmp_path / "photos"
    d.mkdir()
    with pytest.raises(InputError, match="one video only"):
        classify_inputs([v])
    with pytest.raises(InputError, match="neither a video"):
        classify_inputs([v, d])
    with pytest.raises(InputError, match="no such file"):
        classify_inputs([tmp_path / "nope.mp4", v])
    assert classify_inputs([d]) == ("photos", [d])


def test_run_bad_until(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["run", str(tmp_path), "-o", str(tmp_path / "ws"), "--until", "paint"])
    assert result.exit_code == 3
    assert "--until 'paint'" in result.output


def test_run_checks_every_option_before_the_first_stage(tmp_path: Path, temple_sparse_ring: Path) -> None:
    """`run --octree-depth 0` used to fail only after sparse and dense had run: now at once, exit 3, nothing written."""
    ws = tmp_path / "ws"
    result = CliRunner().invoke(app, ["run", str(temple_sparse_ring), "-o", str(ws), "--octree-depth", "0"])
    assert result.exit_code == 3, result.output
    assert "--octree-depth 0" in result.output
    assert not (ws / "sparse").exists() and not (ws / "database.db").exists()
