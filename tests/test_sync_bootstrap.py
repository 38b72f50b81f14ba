"""Visual sync with no audio and no calibration (issue 17): the epipolar delays of capture/epipolar_sync.py (the
default) and the bootstrap of capture/bootstrap.py (opt-in)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from sfm_face.capture import epipolar_sync, sync
from sfm_face.capture.config import SyncConfig, SyncMethod
from sfm_face.capture.decode import iter_frames
from tests.conftest import textured_image


@pytest.fixture(scope="module")
def silent_head(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """3 phones, 320x180, 2 s at 30 fps, no audio, offsets up to 0.5 s, the turning, nodding procedural head."""
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.video import VideoConfig, render_videos

    root = tmp_path_factory.mktemp("silent_head")
    cfg = VideoConfig(rig=PhoneRigConfig(num_phones=3, width=320, height=180), duration_s=2.0, max_offset_s=0.5, audio=False, seed=2)
    return render_videos(make_sample_head(root / "head"), root / "render", cfg)


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 30.0) -> Path:
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        out.write(f)
    out.release()
    return path


def test_bootstrap_still_subject_keeps_motion_estimate(silent_head: Path, tmp_path: Path) -> None:
    """A subject that does not move: no silhouette changes, a clear warning, the motion estimate's confidence."""
    rng = np.random.default_rng(0)
    videos = []
    for v in sorted((silent_head / "videos").glob("phone*.mp4")):
        first = next(iter_frames(v)).image.astype(np.int16)
        frames = [np.clip(first + rng.integers(-2, 3, first.shape), 0, 255).astype(np.uint8) for _ in range(45)]
        videos.append(_write_video(tmp_path / v.name, frames))
    data = sync.measure_offsets(videos, SyncConfig(method=SyncMethod.VISUAL, bootstrap=True))  # epipolar: the default
    # No trajectory moves: no epipolar delay, one line per phone saying why, the motion estimate stands.
    assert not any(e["used"] for e in data["epipolar"]["pairs"]), data["epipolar"]
    assert data["epipolar"]["path"] == "motion" and all(f"{k}: " in data["epipolar"]["reason"] for k in ("phone2", "phone3"))
    still = [w for w in data["warnings"] if "no confident epipolar delay" in w and "does not move" in w]
    assert len(still) == 2 and all("\n" not in w for w in still), data["warnings"]
    assert data["bootstrap"]["path"] == "still-subject" and not data["bootstrap"]["refined"]
    assert data["low_confidence"]
    assert any("does not change" in w and "\n" not in w for w in data["warnings"]), data["warnings"]
    motion = sync.measure_offsets(videos, SyncConfig(method=SyncMethod.VISUAL, epipolar=False))  # the motion estimate alone
    for k, p in data["phones"].items():
        assert (p["method"], p["offset_s"], p["confidence"]) == tuple(motion["phones"][k][f] for f in ("method", "offset_s", "confidence"))
    assert "silhouette" not in data


def test_bootstrap_backgrounds_share_nothing(silent_head: Path, tmp_path: Path) -> None:
    """Phone 3 films another room: one line saying the phones could not be registered, motion offsets, low confidence."""
    videos = sorted((silent_head / "videos").glob("phone*.mp4"))[:2]
    room = textured_image(7, (320, 180))
    frames = []
    for i in range(60):  # a dark blob crossing another room
        f = room.copy()
        cv2.circle(f, (80 + 3 * i, 90 + int(20 * np.sin(i / 5))), 27, (20, 20, 20), -1)
        frames.append(f)
    videos.append(_write_video(tmp_path / "other_room.mp4", frames))
    data = sync.measure_offsets(videos, SyncConfig(method=SyncMethod.VISUAL, bootstrap=True))
    boot = data["bootstrap"]
    assert boot["path"] == "motion" and not boot["refined"], boot
    msgs = [w for w in data["warnings"] if "could not be registered to each other" in w]
    assert len(msgs) == 1 and "\n" not in msgs[0], data["warnings"]
    assert data["low_confidence"] and "silhouette" not in data
    # The two phones of one room share trajectories (epipolar), the other room's phone shares none: its motion offset
    # stands, with one line saying why.
    assert data["phones"]["phone3"]["method"] == "visual"
    assert [e["used"] for e in data["epipolar"]["pairs"] if "phone3" in (e["a"], e["b"])] == [False, False]
    why = [w for w in data["warnings"] if "other_room.mp4: no confident epipolar delay" in w]
    assert len(why) == 1 and "share too little" in why[0], data["warnings"]


def _rig_tracks(offsets: list[float], *, fps: float = 30.0, duration_s: float = 2.5, noise_px: float = 0.1, nod_deg: float = 8.0,
                seed: int = 0) -> list[epipolar_sync.VideoTracks]:
    """Exact trajectories of static phones 30 degrees apart (960x540, f 800 px) filming a head-sized ellipsoid of
    points that turns and nods (as `sfm-face synth`: yaw -20 cos(pi t / 4), pitch 8 sin(pi t): a nod every 2 s) in front
    of a wall; phone k starts at world time offsets[k]. Every point has one descriptor (SIFT-like, 128 floats) seen by
    every phone with a little noise, so the matching between phones is real and exact."""
    rng = np.random.default_rng(seed)
    head = rng.normal(size=(300, 3))
    head = 0.12 * head / np.linalg.norm(head, axis=1, keepdims=True) * np.array([1.0, 1.3, 1.0])
    wall = np.column_stack([rng.uniform(-1.5, 1.5, 150), rng.uniform(-1.0, 1.0, 150), np.full(150, -1.2)])
    desc = rng.random((450, 128)).astype(np.float32) * 100
    k_px = np.array([[800.0, 0.0, 480.0], [0.0, 800.0, 270.0], [0.0, 0.0, 1.0]])
    times = np.arange(int(duration_s * fps)) / fps
    out = []
    for k, offset in enumerate(offsets):
        a = np.radians(30.0 * k)
        centre = np.array([np.sin(a), 0.0, np.cos(a)])
        z = -centre
        x = np.cross([0.0, 1.0, 0.0], z)
        x /= np.linalg.norm(x)
        cam_from_world = np.stack([x, np.cross(z, x), z])
        pts = np.zeros((450, len(times), 2), np.float32)
        for j, t in enumerate(times):
            yaw, pitch = np.radians(-20.0 * np.cos(np.pi * (offset + t) / 4.0)), np.radians(nod_deg * np.sin(np.pi * (offset + t)))
            r = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]) @ np.array(
                [[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
            world = np.concatenate([head @ r.T, wall])
            q = (k_px @ (cam_from_world @ (world - centre).T)).T
            pts[:, j] = q[:, :2] / q[:, 2:]
        pts[:300] += rng.normal(0.0, noise_px, pts[:300].shape).astype(np.float32)  # tracking noise on the moving head
        out.append(epipolar_sync.VideoTracks(frame_times=times, points=pts, ref_of=np.zeros(450, np.int64), ref_frames=np.zeros(1, np.int64),
                                             descriptors=[desc + rng.random((450, 128)).astype(np.float32)], track_ids=[np.arange(450)], scale=1.0))
    return out


def test_epipolar_delays_subframe() -> None:
    """Three phones, true offsets 0, 0.63 and 0.55 s (never whole frames): trajectories alone, no calibration, give
    every pair's delay within 0.1 frame (3.3 ms), confident; the sub-frame part is the linear interpolation of phone b's
    trajectories between its frames and the parabola through the 0.05-frame costs."""
    true = np.array([0.0, 0.63, 0.55])
    tracks = _rig_tracks(list(true))
    pairs, reasons = epipolar_sync.offsets_from_tracks(tracks, [(0.0, 2.5)] * 3, SyncConfig())
    assert not reasons and len(pairs) == 3
    for p in pairs:
        err_frames = (p.delay_s - (true[p.b] - true[p.a])) * 30.0
        assert abs(err_frames) < 0.1, (p, err_frames)
        assert p.confidence >= 1.0, p


def test_epipolar_still_subject_has_no_delay() -> None:
    """A head that neither turns nor nods: no trajectory moves, no delay, and the reason says so."""
    tracks = _rig_tracks([0.0, 0.3], nod_deg=0.0)
    for t in tracks:  # and no turn either: every frame as the first
        t.points[:] = t.points[:, :1]
    pairs, reasons = epipolar_sync.offsets_from_tracks(tracks, [(0.0, 2.5)] * 2, SyncConfig())
    assert pairs == [] and "does not move" in reasons[(0, 1)], reasons


def test_epipolar_sync_never_claims_what_it_does_not_have(silent_head: Path) -> None:
    """The small test capture (320x180, 2 s): wherever a phone is more than a quarter frame off, the result is flagged
    low-confidence with one line per phone saying why (measured: the views share too few moving trajectories)."""
    import json

    gt = json.loads((silent_head / "gt" / "sync.json").read_text())["phones"]
    videos = sorted((silent_head / "videos").glob("phone*.mp4"))
    data = sync.measure_offsets(videos, SyncConfig())  # what `sfm-face sync VIDEOS -o WS` does: no audio, no --cameras
    assert "epipolar" in data and len(data["epipolar"]["pairs"]) == 3
    # sync.json says which path was taken, each phone's confidence and why a phone fell back to motion.
    epi = data["epipolar"]
    assert epi["path"] in ("epipolar", "partial", "motion") and set(epi["confidence"]) == {"phone2", "phone3"}, epi
    assert all((f"{k}: " in epi["reason"]) == (p["method"] == "visual") for k, p in list(data["phones"].items())[1:]), epi
    for k, p in list(data["phones"].items())[1:]:
        err = abs(p["offset_s"] - (gt[k]["offset_s"] - gt["phone1"]["offset_s"]))
        if err > 0.25 / 30.0:
            assert p["confidence"] < 1.0 and data["low_confidence"], (k, err, p)
    off = [k for k, p in data["phones"].items() if p["method"] == "visual"]
    assert all(sum(f"{k}.mp4: no confident epipolar delay" in w for w in data["warnings"]) == 1 for k in off), data["warnings"]


def test_epipolar_follows_only_shared_keypoints(silent_head: Path) -> None:
    """The keypoints are matched before they are followed, and only the matched ones are followed: each trajectory is the
    same as when every keypoint is followed (so the delays are too), and a still room is never followed."""
    from sfm_face.capture.decode import probe

    video = sorted((silent_head / "videos").glob("phone*.mp4"))[0]
    cfg = SyncConfig()
    kp = epipolar_sync.video_keypoints(video, probe(video), cfg)
    assert kp.static is not None and 0 < int(kp.static.sum()) < len(kp.static)
    everyone = epipolar_sync.follow_keypoints(video, kp, np.ones(len(kp.points), bool), cfg)
    some = np.arange(len(kp.points)) % 3 == 0
    part = epipolar_sync.follow_keypoints(video, kp, some, cfg)
    np.testing.assert_array_equal(part.points[some], everyone.points[some])
    moving = ~some & ~kp.static
    assert np.isnan(part.points[moving]).sum() > np.isnan(everyone.points[moving]).sum()  # the others are not followed
    np.testing.assert_array_equal(part.points[kp.static], everyone.points[kp.static])  # never followed
