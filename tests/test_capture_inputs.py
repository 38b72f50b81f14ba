"""Bad inputs of the capture stages: one-line InputErrors naming the file and the fix."""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import pytest
from typer.testing import CliRunner

from sfm_face.capture import keyframes, sync
from sfm_face.capture.config import SyncConfig
from sfm_face.cli import app
from sfm_face.errors import ConfigError, InputError
from sfm_face.workspace import Workspace


def _write_video(path: Path, *, fps: int, n: int, size: tuple[int, int] = (64, 48), seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height = size
        s.pix_fmt = "yuv420p"
        s.time_base = Fraction(1, 90000)
        for j in range(n):
            img = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
            f = av.VideoFrame.from_ndarray(img, format="rgb24")
            f.pts = round(j * 90000 / fps)
            f.time_base = Fraction(1, 90000)
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


@pytest.fixture(scope="module")
def clips(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad_inputs")
    out = {
        "a": _write_video(d / "a.mp4", fps=30, n=30, seed=1),
        "b": _write_video(d / "b.mp4", fps=30, n=30, seed=2),
        "fast": _write_video(d / "fast.mp4", fps=240, n=60, seed=3),
    }
    corrupt = d / "corrupt.mp4"
    corrupt.write_bytes(np.random.default_rng(0).integers(0, 255, 4096, dtype=np.uint8).tobytes())
    out["corrupt"] = corrupt
    trunc = d / "truncated.mp4"
    trunc.write_bytes(out["a"].read_bytes()[:1500])
    out["truncated"] = trunc
    empty = d / "empty.mp4"
    with av.open(str(empty), "w") as c:
        s = c.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
        c.start_encoding()
    out["empty"] = empty
    audio = d / "audio.m4a"
    with av.open(str(audio), "w", format="mp4") as c:
        s = c.add_stream("aac", rate=48000)
        s.layout = "mono"
        for i in range(10):
            f = av.AudioFrame.from_ndarray(np.zeros((1, 1024), np.float32), format="fltp", layout="mono")
            f.sample_rate = 48000
            f.pts = i * 1024
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    out["audio"] = audio
    return out


@pytest.mark.parametrize(
    ("name", "words"),
    [
        ("corrupt", "not a readable video"),
        ("truncated", "corrupt"),
        ("empty", "no frames"),
        ("audio", "no video stream"),
    ],
)
def test_unusable_video(clips: dict[str, Path], tmp_path: Path, name: str, words: str) -> None:
    with pytest.raises(InputError) as exc:
        sync.run([clips["a"], clips[name]], Workspace(tmp_path / "ws"), SyncConfig(offsets_s=(0.0, 0.0)))
    msg = str(exc.value)
    assert str(clips[name]) in msg and words in msg and "\n" not in msg


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such video file"):
        sync.probe_videos([tmp_path / "nope.mp4"], SyncConfig())


def test_frame_rates_too_different(clips: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"fast\.mp4: 240\.0 fps against 30\.0 fps.*re-encode"):
        sync.run([clips["a"], clips["fast"]], Workspace(tmp_path / "ws"))


def test_clips_do_not_overlap(clips: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"b\.mp4: starts at world time 5\.000 s.*do not overlap"):
        sync.run([clips["a"], clips["b"]], Workspace(tmp_path / "ws"), SyncConfig(offsets_s=(0.0, 5.0)))


def test_audio_method_without_audio(clips: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"b\.mp4: no audio in common"):
        sync.run([clips["a"], clips["b"]], Workspace(tmp_path / "ws"), SyncConfig(method="audio"))  # type: ignore[arg-type]


def test_wrong_number_of_offsets(clips: dict[str, Path]) -> None:
    with pytest.raises(ConfigError, match="one offset per video"):
        sync.measure_offsets([clips["a"], clips["b"]], SyncConfig(offsets_s=(0.0,)))


def test_keyframes_refuse_other_videos(clips: dict[str, Path], tmp_path: Path) -> None:
    ws = Workspace(tmp_path / "ws")
    sync.run([clips["a"], clips["b"]], ws, SyncConfig(offsets_s=(0.0, 0.1)))
    with pytest.raises(InputError, match="made for other videos"):
        keyframes.run([clips["b"], clips["a"]], ws)


def test_cli_one_line_error(clips: dict[str, Path], tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["sync", str(clips["a"]), str(clips["audio"]), "-o", str(tmp_path / "ws")])
    assert res.exit_code == InputError.exit_code
    assert "no video stream" in res.output and "Traceback" not in res.output


def test_cli_sync_and_keyframes(clips: dict[str, Path], tmp_path: Path) -> None:
    ws = tmp_path / "ws"
    r1 = CliRunner().invoke(app, ["sync", str(clips["a"]), str(clips["b"]), "-o", str(ws), "--offsets", "0,0.2"])
    assert r1.exit_code == 0, r1.output
    r2 = CliRunner().invoke(app, ["keyframes", str(clips["a"]), str(clips["b"]), "-o", str(ws), "-n", "3"])
    assert r2.exit_code == 0, r2.output
    assert len(list((ws / "images" / "phone2").glob("frame_*.png"))) == 3
