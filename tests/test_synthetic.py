"""Tests of sfm_face.synthetic: camera conventions, visibility, sample head, videos with sync."""

from __future__ import annotations

import json
from pathlib import Path

import av
import cv2
import numpy as np
import pycolmap
import pytest

from sfm_face.errors import ConfigError
from sfm_face.synthetic.camera import PhoneRigConfig
from sfm_face.synthetic.mesh import load_mesh
from sfm_face.synthetic.sample import SampleHeadConfig, make_sample_head
from sfm_face.synthetic.stills import StillsConfig, render_stills
from sfm_face.synthetic.video import VideoConfig, render_videos

SPOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "spot_cow" / "cow.obj"


@pytest.fixture(scope="module")
def spot_stills(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not SPOT.is_file():
        pytest.skip(f"{SPOT} is absent (../shared/data not available)")
    out = tmp_path_factory.mktemp("spot_stills")
    # Height jitter tilts the cameras so a transposed rotation is not the same rotation.
    cfg = StillsConfig(
        rig=PhoneRigConfig(width=320, height=180, height_jitter=0.1, seed=3),
        num_surface_samples=30_000,
        seed=1,
    )
    return render_stills(SPOT, out, cfg)


@pytest.fixture(scope="module")
def head_obj(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sample_head(tmp_path_factory.mktemp("head"), SampleHeadConfig(n_lat=40, n_lon=80))


def _colour_errors(out: Path, *, flip: str | None) -> list[float]:
    """Median |rendered - expected| (8-bit levels) over visible points, one per image."""
    rec = pycolmap.Reconstruction()
    rec.read_text(str(out / "gt"))
    gt = np.load(out / "gt" / "visibility.npz", allow_pickle=False)
    points, visible, shaded = gt["points_in_world"], gt["visible"], gt["shaded"]
    medians = []
    for image_id, image in sorted(rec.images.items()):
        cam = rec.cameras[image.camera_id]
        pose = image.cam_from_world()
        rot = pose.rotation.matrix()
        if flip == "transpose":
            rot = rot.T
        p_cam = points @ rot.T + pose.translation
        uv = np.asarray(cam.img_from_cam(p_cam))
        if flip == "y":
            uv[:, 1] = cam.height - uv[:, 1]
        rgb = cv2.imread(str(out / "images" / image.name))[:, :, ::-1].astype(np.float64)
        ok = (
            visible[:, image_id - 1]
            & (p_cam[:, 2] > 0)
            & (uv[:, 0] >= 0)
            & (uv[:, 0] < cam.width)
            & (uv[:, 1] >= 0)
            & (uv[:, 1] < cam.height)
        )
        ij = np.floor(uv[ok]).astype(int)  # COLMAP: pixel (i, j) covers [i, i+1) x [j, j+1)
        err = np.abs(rgb[ij[:, 1], ij[:, 0]] - 255.0 * shaded[ok]).mean(axis=1)
        assert ok.sum() > 1000, f"{image.name}: only {ok.sum()} visible points project"
        medians.append(float(np.median(err)))
    return medians


def test_gt_points_project_onto_their_texture_colour(spot_stills: Path) -> None:
    medians = _colour_errors(spot_stills, flip=None)
    assert max(medians) < 12.0, medians


@pytest.mark.parametrize("flip", ["transpose", "y"])
def test_flipped_convention_would_fail(spot_stills: Path, flip: str) -> None:
    # The same check with a wrong convention fails the tolerance above, by far, in some image.
    medians = _colour_errors(spot_stills, flip=flip)
    assert max(medians) > 20.0, medians


def test_colmap_model_and_layout(spot_stills: Path) -> None:
    rec = pycolmap.Reconstruction()
    rec.read_text(str(spot_stills / "gt"))
    assert sorted(im.name for im in rec.images.values()) == [f"phone{k}.png" for k in range(1, 5)]
    for cam in rec.cameras.values():
        assert cam.model == pycolmap.CameraModelId.PINHOLE
        assert (cam.width, cam.height) == (320, 180)
        assert cam.principal_point_x == pytest.approx(160.0)
    for name in ("mesh_world.ply", "mesh_subject.ply", "scene.json", "points3D.txt"):
        assert (spot_stills / "gt" / name).is_file()
    img = cv2.imread(str(spot_stills / "images" / "phone1.png"))
    assert img.shape == (180, 320, 3)


def test_visibility_sanity(spot_stills: Path) -> None:
    gt = np.load(spot_stills / "gt" / "visibility.npz", allow_pickle=False)
    points, normals, visible = gt["points_in_world"], gt["normals_in_world"], gt["visible"]
    assert visible.shape == (len(points), 4) and visible.dtype == bool
    scene = json.loads((spot_stills / "gt" / "scene.json").read_text())
    for k, cam in enumerate(scene["cameras"]):
        t = np.asarray(cam["cam_from_world"])
        centre = -t[:3, :3].T @ t[:3, 3]
        to_cam = centre - points
        cos = np.einsum("ij,ij->i", normals, to_cam) / np.linalg.norm(to_cam, axis=1)
        assert not visible[cos < 0, k].any(), "back-facing points marked visible"
        # Points facing the camera that are nearest to it are never occluded.
        depth = np.linalg.norm(to_cam, axis=1)
        front = (cos > 0.7) & (depth < np.quantile(depth, 0.1))
        assert front.sum() > 100
        assert visible[front, k].mean() > 0.95
    # Some points are occluded: front-facing but not visible.
    assert (~visible).sum() > 0.3 * visible.size


def test_sample_head_renders_with_texture(head_obj: Path, tmp_path: Path) -> None:
    mesh = load_mesh(head_obj)
    assert mesh.has_texture and 2000 <= len(mesh.triangles) <= 20000
    assert mesh.texture is not None and mesh.texture.std() > 0.05
    out = render_stills(
        head_obj,
        tmp_path,
        StillsConfig(rig=PhoneRigConfig(num_phones=2, width=160, height=90), num_surface_samples=2000),
    )
    img = cv2.imread(str(out / "images" / "phone1.png")).astype(float)
    centre = img[30:60, 60:100]
    assert centre.std() > 10.0  # textured subject in the middle of the frame
    gt = np.load(out / "gt" / "visibility.npz")
    assert gt["visible"].any(axis=0).all()


def _decode(path: Path) -> tuple[list[int], np.ndarray | None, float]:
    with av.open(str(path)) as c:
        vs = c.streams.video[0]
        tb = vs.time_base
        pts = sorted(int(f.pts) for f in c.decode(vs))
        assert tb.denominator == 90000, tb
    with av.open(str(path)) as c:
        if not c.streams.audio:
            return pts, None, 0.0
        a = c.streams.audio[0]
        frames = list(c.decode(a))
        t0 = float(frames[0].pts * a.time_base)
        samples = np.concatenate([f.to_ndarray().reshape(-1) for f in frames]).astype(np.float64)
        assert a.sample_rate == 48000 and a.channels == 1
    return pts, samples, t0


def _clap_onset(samples: np.ndarray, t0: float, rate: int) -> float:
    env = np.sqrt(np.convolve(samples**2, np.ones(24) / 24, mode="same"))  # 0.5 ms RMS
    return t0 + np.flatnonzero(env > 0.5 * env.max())[0] / rate


@pytest.mark.parametrize(
    ("vfr", "codec", "tol_ms"),
    # AAC's pre-echo can move the onset ~1 ms early (see VideoConfig.audio_codec).
    [(True, "pcm_s16le", 1.0), (False, "aac", 2.0)],
)
def test_videos_timestamps_and_clap(
    head_obj: Path, tmp_path: Path, vfr: bool, codec: str, tol_ms: float
) -> None:
    cfg = VideoConfig(
        rig=PhoneRigConfig(num_phones=3, width=160, height=90),
        duration_s=1.2,
        max_offset_s=0.5,
        variable_frame_rate=vfr,
        audio_codec=codec,  # type: ignore[arg-type]
        drop_audio_phones=(2,),
        seed=5,
    )
    out = render_videos(head_obj, tmp_path, cfg)
    sync = json.loads((out / "gt" / "sync.json").read_text())
    poses = json.loads((out / "gt" / "subject_poses.json").read_text())
    offsets = [p["offset_s"] for p in sync["phones"].values()]
    assert len(set(offsets)) == 3 and all(0 <= o < 0.5 for o in offsets)
    assert all(abs(o * 30 - round(o * 30)) > 0.01 for o in offsets)  # not whole frames
    for name, ph in sync["phones"].items():
        pts, samples, t0 = _decode(out / "videos" / f"{name}.mp4")
        assert len(pts) == 36
        assert pts == ph["frame_pts"]
        assert np.allclose(np.asarray(pts) / 90000.0, ph["frame_times_s"])
        steps = np.diff(pts) / 90000.0
        if vfr:
            assert steps.std() > 1e-3
        else:
            assert np.allclose(steps, 1 / 30, atol=1e-4)
        assert len(poses["phones"][name]) == 36
        w0 = poses["phones"][name][0]
        assert w0["world_time_s"] == pytest.approx(ph["offset_s"])
        assert np.allclose(np.asarray(w0["world_from_subject"])[3], [0, 0, 0, 1])
        if name == "phone2":
            assert samples is None and not ph["has_audio"]
            continue
        onset = _clap_onset(samples, t0, 48000)
        expected = sync["clap_time_s"] - ph["offset_s"]
        assert abs(onset - expected) * 1000 < tol_ms, (name, onset, expected)
    assert (out / "gt" / "mesh_subject.ply").is_file()


def test_video_config_errors(head_obj: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        render_videos(head_obj, tmp_path, VideoConfig(max_offset_s=5.0))
    with pytest.raises(ConfigError):
        render_videos(head_obj, tmp_path, VideoConfig(drop_audio_phones=(9,)))
