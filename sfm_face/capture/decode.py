"""Streaming video and audio decoding with presentation timestamps (PyAV / FFmpeg).

Phones record variable frame rate, so a frame's time is its presentation timestamp (PTS), never
``index / fps``. All times here are *local*: seconds on the recording's own container clock,
``pts * stream.time_base``, for video frames and audio samples alike, so the audio stream's own
start time and the video's first-frame PTS are both respected.

Rotation: portrait phones store landscape pixels plus a display matrix (side data; older files a
``rotate`` tag). Frames are returned rotated the way a player shows them.

HDR: phones' HDR videos are 10-bit HEVC (``yuv420p10le``) with a PQ (SMPTE ST 2084, HDR10) or HLG
(ARIB STD-B67, iPhones' Dolby Vision 8.4) transfer in BT.2020 primaries. Their frames are tone-mapped
to 8-bit sRGB (:func:`tone_map_hdr`) instead of being cut to 8 bits as they are (which shows PQ's
diffuse white at 58% grey, a flat dim picture). 10-bit SDR frames are converted as they are.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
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


#: BT.2020 -> BT.709 primaries, linear light (ITU-R BT.2087-0, section 2: M = M709^-1 M2020).
BT2020_TO_BT709 = np.array([[1.6605, -0.5876, -0.0728], [-0.1246, 1.1329, -0.0083], [-0.0182, -0.1006, 1.1187]], dtype=np.float32)
#: Diffuse ("reference") white of HDR video, nits: ITU-R BT.2408-7, section 2.2. It maps to 8-bit 191.
HDR_REFERENCE_WHITE_NITS = 203.0
#: The brightest highlight kept (nits): HLG's nominal display peak (BT.2100), what phones grade HDR10 to. It maps to 255.
HDR_PEAK_NITS = 1000.0
#: FFmpeg's AVColorTransferCharacteristic of the HDR transfers: SMPTE ST 2084 (PQ), ARIB STD-B67 (HLG).
_HDR_TRC = {16: "pq", 18: "hlg"}


def hdr_transfer(frame: av.VideoFrame) -> str | None:
    """``"pq"`` or ``"hlg"`` for a frame with an HDR transfer, else None (SDR, or untagged)."""
    return _HDR_TRC.get(int(getattr(frame, "color_trc", 0) or 0))


def tone_map_hdr(rgb: NDArray[np.uint16], transfer: str) -> NDArray[np.uint8]:
    """Tone-map HDR video pixels to 8-bit sRGB BGR, keeping the highlights' gradation.

    1. Signal to display light in nits: PQ's EOTF (SMPTE ST 2084), or HLG's inverse OETF and
       OOTF for a 1000-nit display (gamma 1.2; ITU-R BT.2100-2, table 5).
    2. BT.2020 to BT.709 primaries in linear light (:data:`BT2020_TO_BT709`); out-of-gamut
       negatives clipped to 0.
    3. Extended Reinhard (Reinhard et al. 2002, eq. 4) on max(R, G, B), so hues stay put:
       ``L' = L (1 + L / Lw^2) / (1 + L)`` with L in units of diffuse white (203 nits) and
       ``Lw`` = 1000 nits / 203 nits: diffuse white -> 0.52 (8-bit 191 after the sRGB curve),
       the 1000-nit peak -> exactly 1, and every level between keeps its own value (a straight
       cut at diffuse white would clip everything brighter to 255).
    4. The sRGB curve (IEC 61966-2-1), 8 bits.

    Args:
        rgb: (H, W, 3) uint16 non-linear R'G'B' in BT.2020 primaries, scaled to 0..65535 (swscale's
            ``rgb48le`` of the decoded frame).
        transfer: ``"pq"`` or ``"hlg"`` (:func:`hdr_transfer`).

    Returns:
        (H, W, 3) uint8 BGR.
    """
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint16:
        raise InputError(f"tone_map_hdr expects (H, W, 3) uint16 RGB, got {rgb.shape} {rgb.dtype}; pass rgb48le frames")
    e = _hdr_signal_lut(transfer)[rgb]  # (H, W, 3) float32: display light, nits (PQ) or scene light (HLG, before the OOTF)
    if transfer == "hlg":  # OOTF: F_D = L_W * Y_S^(gamma - 1) * E, gamma 1.2 at L_W = 1000 nits
        y = e @ np.array([0.2627, 0.6780, 0.0593], dtype=np.float32)
        e *= (HDR_PEAK_NITS * np.power(np.maximum(y, 1e-6), 0.2, dtype=np.float32))[..., None]
    lin = np.maximum(e @ BT2020_TO_BT709.T, 0.0) / np.float32(HDR_REFERENCE_WHITE_NITS)
    peak = np.max(lin, axis=2)
    lw2 = np.float32((HDR_PEAK_NITS / HDR_REFERENCE_WHITE_NITS) ** 2)
    mapped = np.minimum(peak * (1.0 + peak / lw2) / (1.0 + peak), 1.0)
    lin *= (mapped / np.maximum(peak, 1e-9))[..., None]
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(np.minimum(lin, 1.0), 1.0 / 2.4, dtype=np.float32) - 0.055)
    return np.ascontiguousarray(np.clip(srgb * 255.0 + 0.5, 0, 255).astype(np.uint8)[..., ::-1])


@functools.cache
def _hdr_signal_lut(transfer: str) -> NDArray[np.float32]:
    """(65536,) float32: 16-bit HDR signal -> PQ display light in nits, or HLG normalised scene light (0..1)."""
    v = np.arange(65536, dtype=np.float64) / 65535.0
    if transfer == "pq":  # SMPTE ST 2084 EOTF
        m1, m2, c1, c2, c3 = 2610 / 16384, 2523 / 4096 * 128, 3424 / 4096, 2413 / 4096 * 32, 2392 / 4096 * 32
        p = np.power(v, 1.0 / m2)
        out = 10000.0 * np.power(np.maximum(p - c1, 0.0) / (c2 - c3 * p), 1.0 / m1)
    elif transfer == "hlg":  # ARIB STD-B67 inverse OETF (BT.2100-2, table 5)
        a, b, c = 0.17883277, 0.28466892, 0.55991073
        out = np.where(v <= 0.5, v * v / 3.0, (np.exp((v - c) / a) + b) / 12.0)
    else:
        raise ValueError(f"unknown HDR transfer {transfer!r}; expected 'pq' or 'hlg'")
    return out.astype(np.float32)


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
        hdr: str | None = None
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
                    hdr = hdr_transfer(f)
                    if hdr:
                        logger.info("%s: HDR video (%s, %s), tone-mapped to 8-bit sRGB", path, hdr.upper(), f.format.name)
                    sw, sh = f.width, f.height
                    if rot in (90, 270):
                        dw, dh = analysis_size(sh, sw, max_size)
                        size = (dh, dw)
                    else:
                        size = analysis_size(sw, sh, max_size)
                assert size is not None  # set together with rot
                if hdr:
                    img = tone_map_hdr(f.reformat(width=size[0], height=size[1], format="rgb48le", interpolation="AREA").to_ndarray(), hdr)
                    if grey:
                        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
                else:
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
        # Samples go straight into one buffer sized from the stream's duration (+1 s), not into
        # a list of chunks concatenated at the end: the track is held once, not twice.
        duration = float(st.duration * st.time_base) if st.duration and st.time_base else (c.duration or 0) / av.time_base
        samples = np.empty(int((duration + 1.0) * rate), np.float32)
        used = 0
        start: float | None = None
        resampler = av.AudioResampler(format="fltp", layout="mono", rate=rate)
        try:
            for f in c.decode(st):
                if start is None and f.pts is not None:
                    start = float(f.pts * f.time_base)
                for g in resampler.resample(f):
                    samples, used = _append(samples, used, g.to_ndarray().reshape(-1))
            for g in resampler.resample(None):
                samples, used = _append(samples, used, g.to_ndarray().reshape(-1))
        except av.error.FFmpegError as exc:
            logger.warning("%s: audio is corrupt (%s); ignoring the audio track", path, exc)
            return None
    if used == 0:
        return None
    return AudioTrack(samples=samples[:used], rate=rate, start_s=start or 0.0)


def _append(buffer: NDArray[np.float32], used: int, chunk: NDArray[np.floating]) -> tuple[NDArray[np.float32], int]:
    """Write ``chunk`` after ``buffer[:used]``, growing the buffer by half when it is full (a duration that lied)."""
    if used + len(chunk) > len(buffer):
        grown = np.empty(max(len(buffer) * 3 // 2, used + len(chunk)), np.float32)
        grown[:used] = buffer[:used]
        buffer = grown
    buffer[used : used + len(chunk)] = chunk
    return buffer, used + len(chunk)
