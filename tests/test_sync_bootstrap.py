"""Visual sync with no audio and no calibration: the bootstrap of capture/bootstrap.py (issue 17)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from sfm_face.capture import sync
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
    data = sync.measure_offsets(videos, SyncConfig(method=SyncMethod.VISUAL, bootstrap=True))
    assert data["bootstrap"]["path"] == "still-subject" and not data["bootstrap"]["refined"]
    assert data["low_confidence"]
    assert any("does not change" in w and "\n" not in w for w in data["warnings"]), data["warnings"]
    motion = sync.measure_offsets(videos, SyncConfig(method=SyncMethod.VISUAL))  # the motion estimate alone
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
    assert all(p["method"] == "visual" for p in list(data["phones"].values())[1:])
