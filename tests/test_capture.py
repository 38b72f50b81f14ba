"""Capture stages on synthetic videos with known offsets, and on the real pose2sim videos."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sfm_face.capture import keyframes, sync
from sfm_face.capture.config import KeyframeConfig, SyncConfig, SyncMethod
from sfm_face.capture.decode import iter_frames, probe, read_audio, rotate_image
from sfm_face.capture.signals import (
    aggregate_peak,
    gcc_phat,
    light_events,
    masked_ncc_multi,
    solve_offsets,
)
from sfm_face.evaluate.pose2sim import qualisys_cameras_json, trim_copy
from sfm_face.workspace import Workspace
from tests.conftest import shared_dataset


def _head_videos(root: Path, **overrides: object) -> Path:
    """3 phones, 320x180, 2 s at 30 fps VFR, offsets up to 0.5 s, of the procedural head."""
    from sfm_face.synthetic.camera import PhoneRigConfig
    from sfm_face.synthetic.sample import make_sample_head
    from sfm_face.synthetic.video import VideoConfig, render_videos

    mesh = make_sample_head(root / "head")
    cfg = VideoConfig(
        rig=PhoneRigConfig(num_phones=3, width=320, height=180),
        duration_s=2.0,
        fps=30.0,
        max_offset_s=0.5,
        variable_frame_rate=True,
        **overrides,  # type: ignore[arg-type]
    )
    return render_videos(mesh, root / "render", cfg)


@pytest.fixture(scope="session")
def synthetic_videos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _head_videos(tmp_path_factory.mktemp("capture_synth"), seed=1)


@pytest.fixture(scope="session")
def flash_videos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Like `synthetic_videos` but without audio and with a light switched on and off."""
    return _head_videos(tmp_path_factory.mktemp("capture_flash"), audio=False, flash=True, seed=4)


#: Known trims (frames) of the four pose2sim videos: both pose2sim sync tests read the same copies.
POSE2SIM_TRIMS = [0, 7, 3, 12]


@pytest.fixture(scope="module")
def pose2sim_trimmed(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Copies of the pose2sim videos with the first POSE2SIM_TRIMS frames cut (cam01..cam04)."""
    out = tmp_path_factory.mktemp("pose2sim_trims")
    copies = []
    for v, s in zip(sorted((shared_dataset("pose2sim_demo_singleperson") / "videos").glob("cam0*.mp4")), POSE2SIM_TRIMS, strict=True):
        copies.append(out / v.name)
        trim_copy(v, copies[-1], s)
    return copies


def _gt_offsets(render: Path) -> dict[str, float]:
    gt = json.loads((render / "gt" / "sync.json").read_text())
    o0 = gt["phones"]["phone1"]["offset_s"]
    return {k: v["offset_s"] - o0 for k, v in gt["phones"].items()}


def _videos(render: Path) -> list[Path]:
    return sorted((render / "videos").glob("phone*.mp4"))


def test_gcc_phat_subsample_delay() -> None:
    rng = np.random.default_rng(0)
    rate = 48000
    x = rng.standard_normal(rate) * 0.01
    y = rng.standard_normal(rate) * 0.01
    burst = rng.standard_normal(2000) * np.exp(-np.arange(2000) / 300)
    x[20000:22000] += burst
    y[15000:17000] += burst
    pk = gcc_phat(x, y, min_lag=-rate // 2, max_lag=rate // 2, lobe=100)
    assert abs(pk.lag - 5000) < 0.1
    assert pk.psr > 12


def test_robust_solve_ignores_one_bad_pair() -> None:
    truth = np.array([0.0, 0.3, -0.2, 0.55])
    pairs = np.array([(a, b) for a in range(4) for b in range(a + 1, 4)])
    delays = truth[pairs[:, 1]] - truth[pairs[:, 0]]
    delays[2] += 0.4  # one wrong pair
    sol = solve_offsets(4, pairs, delays, np.ones(len(pairs)), np.full(len(pairs), 1e-3))
    np.testing.assert_allclose(sol.offsets, truth, atol=1e-5)
    assert sol.weights[2] < 1e-3


def test_cell_pair_correlation_finds_common_motion() -> None:
    # Only one cell of each "view" sees the common motion (different gain and offset); the rest is noise.
    rng = np.random.default_rng(3)
    common = np.convolve(rng.standard_normal(400), np.ones(5) / 5, mode="same")
    x = rng.standard_normal((300, 4)) * 0.3
    y = rng.standard_normal((300, 5)) * 0.3
    x[:, 2] += 2.0 * common[50:350] + 1.0
    y[:, 0] += -0.5 + 0.7 * common[80:380]  # x[n] = common[n + 50] = y[n - 30]
    lags, corr, overlap, valid = masked_ncc_multi(x, y, min_lag=-150, max_lag=150, min_overlap=100)
    assert corr.shape == (301, 4, 5) and overlap[lags == 0][0] == 300
    pk = aggregate_peak(corr, lags, overlap, valid, top_k=1, lobe=3)
    assert abs(pk.lag - 30) < 0.5 and pk.value > 0.6 and pk.second_ratio > 1.5


def test_rotate_image_counter_clockwise() -> None:
    img = np.arange(6, dtype=np.uint8).reshape(2, 3)
    assert rotate_image(img, 90).shape == (3, 2)
    assert rotate_image(img, 90)[0, 0] == img[0, 2]  # the right column goes to the top
    assert rotate_image(img, 0) is img


def test_decode_timestamps_and_audio(synthetic_videos: Path) -> None:
    gt = json.loads((synthetic_videos / "gt" / "sync.json").read_text())
    v = _videos(synthetic_videos)[0]
    times = np.array([f.time_s for f in iter_frames(v, max_size=64, grey=True)])
    np.testing.assert_allclose(times, gt["phones"]["phone1"]["frame_times_s"], atol=1e-6)  # VFR PTS kept
    info = probe(v)
    assert (info.width, info.height, info.num_frames, info.has_audio) == (320, 180, 60, True)
    track = read_audio(v)
    assert track is not None and track.rate == 48000 and track.samples.ndim == 1


def test_audio_sync_under_2ms(synthetic_videos: Path, tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws")
    out = sync.run(_videos(synthetic_videos), ws, SyncConfig(method=SyncMethod.AUDIO)).path
    data = json.loads(out.read_text())
    truth = _gt_offsets(synthetic_videos)
    err = {k: abs(p["offset_s"] - truth[k]) for k, p in data["phones"].items()}
    assert max(err.values()) < 0.002, err
    assert data["method"] == "audio" and not data["low_confidence"]
    assert ws.read_report()["stages"]["sync"]["method"] == "audio"


def test_light_events_subframe_exact() -> None:
    """A switch at a known instant, integrated over 360-degree exposures, is timed to < 1% frame."""
    rng = np.random.default_rng(3)
    fps = 30.0
    t = np.arange(40) / fps + rng.uniform(-0.3, 0.3, 40) / fps * (np.arange(40) > 0)
    base = rng.uniform(40, 160, (1, 12, 16))
    for t_on, t_off in ((0.4213, 0.9057), (0.5, 1.0 + 0.5 / fps)):
        e = float(np.median(np.diff(t)))
        lit = np.clip(np.minimum(t + e / 2, t_off) - np.maximum(t - e / 2, t_on), 0, None) / e
        thumbs = base * (1.0 + 0.5 * lit[:, None, None]) + rng.normal(0, 0.3, (40, 12, 16))
        ev = light_events(t, thumbs)
        assert [x.sign for x in ev] == [1, -1]
        assert abs(ev[0].time_s - t_on) < 0.01 / fps and abs(ev[1].time_s - t_off) < 0.01 / fps
    assert light_events(t, base + rng.normal(0, 0.3, (40, 12, 16))) == []


def test_visual_sync_flash_under_quarter_frame(flash_videos: Path) -> None:
    data = sync.measure_offsets(_videos(flash_videos), SyncConfig(method=SyncMethod.VISUAL))
    truth = _gt_offsets(flash_videos)
    err = [abs(p["offset_s"] - truth[k]) for k, p in data["phones"].items()]
    assert max(err) < 0.25 / 30.0, err
    assert {p["method"] for p in data["pairs"]} == {"flash"} and not data["low_confidence"]


def test_visual_sync_motion_only(synthetic_videos: Path) -> None:
    """Without a visual event: the smooth turn/nod gives 1-39 ms, and says it is unsure."""
    data = sync.measure_offsets(_videos(synthetic_videos), SyncConfig(method=SyncMethod.VISUAL, epipolar=False))  # motion on purpose
    truth = _gt_offsets(synthetic_videos)
    err = [abs(p["offset_s"] - truth[k]) for k, p in data["phones"].items()]
    assert max(err) < 1.5 / 30.0, err
    assert {p["method"] for p in data["pairs"]} == {"visual"}
    assert data["low_confidence"] and any("--offsets" in w for w in data["warnings"])


def test_manual_offsets_and_resume(synthetic_videos: Path, tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws")
    vids = _videos(synthetic_videos)
    out = sync.run(vids, ws, SyncConfig(offsets_s=(0.1, 0.3, 0.0))).path
    data = json.loads(out.read_text())
    assert [p["offset_s"] for p in data["phones"].values()] == pytest.approx([0.0, 0.2, -0.1])
    mtime = out.stat().st_mtime_ns
    sync.run(vids, ws, SyncConfig(offsets_s=(0.1, 0.3, 0.0)))
    assert out.stat().st_mtime_ns == mtime  # current: skipped


def test_keyframes_rig_layout(synthetic_videos: Path, tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws")
    vids = _videos(synthetic_videos)
    out = keyframes.run(vids, ws, KeyframeConfig(num_keyframes=5)).path
    data = json.loads(out.read_text())
    assert len(data["keyframes"]) == 5
    names = [k["name"] for k in data["keyframes"]]
    for phone in ("phone1", "phone2", "phone3"):
        assert sorted(p.name for p in (ws.images_dir / phone).iterdir()) == names
    # Every phone's frame is within its own local frame spacing of the instant (VFR jitter 0.3).
    res = [abs(p["residual_s"]) for k in data["keyframes"] for p in k["phones"].values()]
    assert max(res) <= 0.8 / 30.0
    instants = [k["instant_s"] for k in data["keyframes"]]
    assert instants == sorted(instants) and len(set(instants)) == 5
    fig = ws.read_report()["stages"]["keyframes"]
    assert fig["keyframes"] == 5


def test_pose2sim_decode_mixed_codecs() -> None:
    videos = sorted((shared_dataset("pose2sim_demo_singleperson") / "videos").glob("cam0*.mp4"))
    infos = [probe(v) for v in videos]
    assert {i.codec for i in infos} >= {"h264", "vp9"}
    assert {i.width for i in infos} == {1080, 1088}
    for v in videos:
        frames = list(iter_frames(v, max_size=96, grey=True))
        assert len(frames) == 100
        assert frames[0].image.shape[0] > frames[0].image.shape[1]  # portrait


def test_pose2sim_trims_motion_sync(pose2sim_trimmed: list[Path]) -> None:
    """Known trims of the real 60 fps videos, by motion alone (they hold no light switch).

    Measured: 0, 5.1, -2.6, 9.5 frames for trims 0, 7, 3, 12 (cam03 films the other side): not
    frame-exact, so the result must say it is unsure and point to --offsets.
    """
    trims = POSE2SIM_TRIMS
    data = sync.measure_offsets(pose2sim_trimmed, SyncConfig(method=SyncMethod.VISUAL, epipolar=False))  # motion on purpose
    got = np.asarray([p["offset_s"] * 60 for p in data["phones"].values()])
    err = got - np.asarray([t - trims[0] for t in trims])
    assert np.abs(err).max() < 7.0, got
    assert np.median(np.abs(err[1:])) < 3.0, got
    assert data["low_confidence"] and all("--offsets" in w for w in data["warnings"])


def test_pose2sim_trims_silhouette_sync_exact(pose2sim_trimmed: list[Path], tmp_path: Path) -> None:
    """Known trims of the real 60 fps videos, recovered exactly by silhouette coherence with the rig's calibration.

    The Qualisys cameras (scripts/bench_sync_pose2sim.py writes them as a cameras JSON for the videos'
    pixels) refine the motion offsets: measured 6.79, 3.14, 12.16 frames for trims 7, 3, 12, and every
    camera within 0.22 frame on 5 trim sets (docs/capture_sync.md).
    """
    data_dir = shared_dataset("pose2sim_demo_singleperson")
    cams = qualisys_cameras_json(data_dir, tmp_path / "cameras.json")
    trims = POSE2SIM_TRIMS
    data = sync.measure_offsets(pose2sim_trimmed, SyncConfig(method=SyncMethod.VISUAL, cameras=str(cams)))
    got = np.asarray([p["offset_s"] * 60 for p in data["phones"].values()])
    true = np.asarray([t - trims[0] for t in trims], dtype=np.float64)
    assert (np.round(got) == true).all(), got
    assert np.abs(got - true).max() < 0.4, got
    phones = list(data["phones"].values())
    assert all(p["method"] == "silhouette" and p["confidence"] >= 1.0 for p in phones[1:]), phones
    assert not data["low_confidence"] and data["silhouette"]["lattice_frames"] == [0, 7, 3, 12]


def test_interpolate_frame_between_shifted_images() -> None:
    """A textured image moving 4 px between two frames: the synthesized frame sits alpha of the way."""
    from sfm_face.capture.keyframes import bracketing_frames, interpolate_frame

    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.uniform(0, 255, (160, 200)).astype(np.float32), (0, 0), 2.0)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)

    def shifted(dx: float) -> np.ndarray:
        m = np.float32([[1, 0, dx], [0, 1, 0.5 * dx]])
        return cv2.warpAffine(base, m, (200, 160), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT).astype(np.uint8)

    a, b = shifted(0.0), shifted(4.0)
    for alpha in (0.25, 0.5):
        got = interpolate_frame(a, b, alpha).astype(np.float64)
        want = shifted(4.0 * alpha).astype(np.float64)
        inner = (slice(20, -20), slice(20, -20))
        err = np.abs(got - want)[inner].mean()
        assert err < 0.25 * np.abs(a.astype(np.float64) - want)[inner].mean(), (alpha, err)
    other, frac = bracketing_frames(np.array([0.0, 0.1, 0.2, 0.3]), np.array([1, 2, 0, 3]), np.array([0.13, 0.18, 0.0, 0.31]))
    assert other.tolist() == [2, 1, 1, 3] and np.allclose(frac, [0.3, 0.2, 0.0, 0.0])  # at the clip end: itself
