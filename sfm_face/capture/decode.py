"""Streaming video and audio decoding with presentation timestamps (PyAV / FFmpeg).

Phones record variable frame rate, so a frame's time is its presentation timestamp (PTS), never
``index / fps``. All times here are *local*: seconds on the recording's own container clock,
``pts * stream.time_base``, for video frames and audio samples alike, so the audio stream's own
start time and the video's first-frame PTS are both respected.

Rotation: portrait phones store landscape pixels plus a display matrix (side data; older files a
``rotate`` tag). Frames are returned rotated the way a player shows them.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np
from numpy.typing import NDArray

from sfm_face.errors import InputError

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class VideoInfo:
    """What a video file holds, read from its packets (no decoding)."""

    path: Path  # the file
    codec: str  # video codec name (h264, hevc, vp9, ...)
    width: int  # displayed width in pixels (after rotation)
    height: int  # displayed height in pixels (after rotation)
    rotation: int  # counter-clockwise degrees applied to the stored pixels (0, 90, 180, 270)
    num_frames: int  # video packets with a timestamp
    start_s: float  # PTS of the first frame, seconds
    end_s: float  # PTS of the last frame, seconds
    fps: float  # median frame rate from the timestamps (1 / median interval)
    has_audio: bool  # an audio stream is present


@dataclass(frozen=True, kw_only=True)
class Frame:
    """One decoded video frame."""

    index: int  # 0-based decode (presentation) order
    time_s: float  # local time: PTS in seconds
    image: NDArray[np.uint8]  # (H, W) grey or (H, W, 3) BGR, displayed orientation


@dataclass(frozen=True, kw_only=True)
class AudioTrack:
    """A mono audio track."""

    samples: NDArray[np.float32]  # (S,) mono (mean of the channels), in [-1, 1]
    rate: int  # sample rate in Hz
    start_s: float  # local time of samples[0] (PTS of the first audio frame), seconds


def _open(path: Path) -> av.container.InputContainer:
    if not path.is_file():
        raise InputError(f"{path}: no such video file; check the path")
    try:
        return av.open(str(path))
    except (av.error.FFmpegError, UnicodeDecodeError, ValueError) as exc:
        raise InputError(
            f"{path}: not a readable video ({type(exc).__name__}); the file is corrupt or truncated, "
            "re-export it from the phone"
        ) from None


def _video_stream(container: av.container.InputContainer, path: Path) -> av.video.stream.VideoStream:
    if not list(container.streams):
        raise InputError(f"{path}: holds no streams (no frames); record or export the clip again")
    if not container.streams.video:
        kinds = ", ".join(sorted({s.type for s in container.streams})) or "nothing"
        raise InputError(f"{path}: has no video stream (only {kinds}); give the phone's video file, not an audio file")
    return container.streams.video[0]


def stream_rotation(stream: av.video.stream.VideoStream, first_frame: av.VideoFrame | None = None) -> int:
    """Counter-clockwise rotation (0/90/180/270 degrees) that shows the stored pixels upright.

    FFmpeg's display matrix angle (``av_display_rotation_get``, as PyAV's ``VideoFrame.rotation``)
    is counter-clockwise; the legacy ``rotate`` tag is clockwise.
    """
    angle: float | None = None
    if first_frame is not None:
        angle = float(getattr(first_frame, "rotation", 0) or 0)
    if not angle:
        tag = stream.metadata.get("rotate")
        if tag:
            try:
                angle = -float(tag)
            except ValueError:
                angle = 0.0
    return int(round((angle or 0.0) / 90.0)) % 4 * 90


def rotate_image(image: NDArray[np.uint8], rotation: int) -> NDArray[np.uint8]:
    """Rotate an (H, W[, C]) image counter-clockwise by ``rotation`` degrees (multiple of 90)."""
    k = (rotation // 90) % 4
    return np.ascontiguousarray(np.rot90(image, k)) if k else image


def probe(path: Path | str) -> VideoInfo:
    """Read a video's codec, size, rotation and timestamps by demuxing (no decoding).

    Raises:
        InputError: unreadable file, no video stream, or no frames.
    """
    path = Path(path)
    with _open(path) as c:
        vs = _video_stream(c, path)
        tb = vs.time_base
        try:
            pts = [p.pts for p in c.demux(vs) if p.pts is not None and p.size > 0]
        except av.error.FFmpegError as exc:
            raise InputError(f"{path}: corrupt video data ({exc}); re-export the file") from None
        if not pts:
            raise InputError(f"{path}: the video stream has no frames; record or export the clip again")
        c.seek(0)
        try:
            first = next(c.decode(vs), None)
        except av.error.FFmpegError as exc:
            raise InputError(f"{path}: its frames cannot be decoded ({exc}); re-export the file") from None
        if first is None:
            raise InputError(f"{path}: the video stream has no decodable frames; record or export the clip again")
        rot = stream_rotation(vs, first)
        times = np.sort(np.asarray(pts, dtype=np.float64)) * float(tb)
        dt = np.diff(times)
        dt = dt[dt > 0]
        fps = 1.0 / float(np.median(dt)) if dt.size else float(vs.average_rate or 0.0)
        w, h = int(vs.codec_context.width), int(vs.codec_context.height)
        if rot in (90, 270):
            w, h = h, w
        return VideoInfo(
            path=path,
            codec=vs.codec_context.name,
            width=w,
            height=h,
            rotation=rot,
            num_frames=len(pts),
            start_s=float(times[0]),
            end_s=float(times[-1]),
            fps=fps,
            has_audio=bool(c.streams.audio),
        )


def analysis_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """(w, h) with the longer side at most ``max_size`` (0: unchanged), even, aspect kept."""
    if max_size <= 0 or max(width, height) <= max_size:
        return width, height
    s = max_size / max(width, height)
    return max(2, int(round(width * s / 2)) * 2), max(2, int(round(height * s / 2)) * 2)


def iter_frames(
    path: Path | str,
    *,
    max_size: int = 0,
    grey: bool = False,
    indices: set[int] | None = None,
    threads: int = 0,
) -> Iterator[Frame]:
    """Decode a video frame by frame (constant memory), in presentation order.

    Downscaling and colour conversion run in FFmpeg's swscale before the pixels reach numpy.

    Args:
        path: Video file (any codec FFmpeg reads: h264, hevc, vp9, av1...).
        max_size: Longest side of the returned images (stored pixels are downscaled); 0: full size.
        grey: Return (H, W) uint8 grey instead of (H, W, 3) uint8 BGR.
        indices: Only convert these frame indices to arrays (the rest are decoded and skipped).
        threads: FFmpeg decoding threads (0: FFmpeg's choice).

    Yields:
        Frame with local PTS time and the upright image.

    Raises:
        InputError: unreadable file or no video stream.
    """
    path = Path(path)
    with _open(path) as c:
        vs = _video_stream(c, path)
        vs.thread_type = "AUTO"
        if threads:
            vs.codec_context.thread_count = threads
        tb = float(vs.time_base)
        rot: int | None = None
        size: tuple[int, int] | None = None
        fmt = "gray" if grey else "bgr24"
        last = -math.inf
        index = 0
        try:
            for f in c.decode(vs):
                if f.pts is None:
                    continue
                t = f.pts * tb
                if t <= last:  # a repeated/out-of-order timestamp (broken muxer): keep the first
                    continue
                last = t
                if indices is not None and index not in indices:
                    index += 1
                    continue
                if rot is None:
                    rot = stream_rotation(vs, f)
                    sw, sh = f.width, f.height
                    if rot in (90, 270):
                        dw, dh = analysis_size(sh, sw, max_size)
                        size = (dh, dw)
                    else:
                        size = analysis_size(sw, sh, max_size)
                assert size is not None  # set together with rot
                img = f.reformat(width=size[0], height=size[1], format=fmt, interpolation="AREA").to_ndarray()
                yield Frame(index=index, time_s=t, image=rotate_image(img, rot))
                index += 1
        except av.error.FFmpegError as exc:
            raise InputError(f"{path}: corrupt video data after frame {index} ({exc}); re-export the file") from None


def frame_times(path: Path | str) -> NDArray[np.float64]:
    """Local PTS seconds of every frame, sorted, from the packets (no decoding).

    Returns:
        (F,) float64.
    """
    path = Path(path)
    with _open(path) as c:
        vs = _video_stream(c, path)
        tb = float(vs.time_base)
        pts = np.unique(np.asarray([p.pts for p in c.demux(vs) if p.pts is not None and p.size > 0], dtype=np.int64))
    if pts.size == 0:
        raise InputError(f"{path}: the video stream has no frames; record or export the clip again")
    return pts * tb


def read_audio(path: Path | str) -> AudioTrack | None:
    """The first audio stream as mono float32 at its own rate, or None when there is none.

    Args:
        path: Media file.

    Returns:
        AudioTrack whose ``start_s`` is the first audio frame's PTS on the container clock.
    """
    path = Path(path)
    with _open(path) as c:
        if not c.streams.audio:
            return None
        st = c.streams.audio[0]
        rate = int(st.rate or st.codec_context.sample_rate)
        chunks: list[NDArray[np.float32]] = []
        start: float | None = None
        resampler = av.AudioResampler(format="fltp", layout="mono", rate=rate)
        try:
            for f in c.decode(st):
                if start is None and f.pts is not None:
                    start = float(f.pts * f.time_base)
                for g in resampler.resample(f):
                    chunks.append(g.to_ndarray().reshape(-1).astype(np.float32, copy=False))
            for g in resampler.resample(None):
                chunks.append(g.to_ndarray().reshape(-1).astype(np.float32, copy=False))
        except av.error.FFmpegError as exc:
            logger.warning("%s: audio is corrupt (%s); ignoring the audio track", path, exc)
            return None
    if not chunks:
        return None
    return AudioTrack(samples=np.concatenate(chunks), rate=rate, start_s=start or 0.0)
